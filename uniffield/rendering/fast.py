"""Fast rendering of a learned field for a whole camera image: surface-guided sampling.

The reference :meth:`~uniffield.rendering.volsdf.VolSDFRenderer.render` evaluates every head
(colour, the 384-d semantic feature, TSDF, log-variances) at ``n_stratified + n_surface`` samples
per ray. Here a ray costs one cheap march and a handful of heavy evaluations.

1. **Cheap pass.** A *decoded-TSDF cache* ``(X, Y, Z)`` (the TSDF head at the voxel centres,
   :func:`decode_tsdf_volume`, computed once per refined ``V_psi``) is trilinearly sampled along
   each ray, clipped to the box of the voxel centres and to ``[near, far]``, in steps of
   ``step`` voxels (half a voxel), in blocks of steps: a ray stops marching after its first zero
   crossing. The *surface* of a ray is that crossing (linearly interpolated,
   :func:`~uniffield.rendering.volsdf.surface_from_sdf`), or a "dip" before it (a local minimum
   below ``dip_level``, 2 betas: a surface the field approaches without crossing zero, e.g. a
   wall on the last voxel of the grid: half the rays of the shipped checkpoint's scenes end on
   one, with nearly all of their density), or, on rays with neither, the lowest cached TSDF if
   it is below the window's front level (5 betas: VolSDF's halo around silhouettes). Rays with
   no surface have only free space (below).
2. **Heavy pass.** Every head runs at only ``n_samples`` samples of a window around the surface:
   from where the cached TSDF last rises above ``min(window[0] * beta / truncation, 0.9)``
   before it (about ``window[0]`` betas, or the truncation band when beta is large; between
   ``1x`` and ``4x`` that distance at slope 1) to ``window[1] * beta / g`` behind it (``g`` the
   cached TSDF's slope along the ray at the crossing, clamped into ``[0.25, 1]``), denser near
   the surface (:data:`WINDOW_POWER`).
3. **Compositing** with VolSDF weights (:func:`~uniffield.rendering.volsdf.composite`): each
   interval between two window samples gets the exact optical depth of the Laplace-CDF density
   along a linear SDF (:func:`segment_optical_depth`: a few samples integrate a plane exactly),
   its weight shared by its two samples' values (trapezoid). The interval after the last sample
   runs to ``far``: behind a crossing at that sample's density, as in the reference (whatever
   the ray has left is absorbed there, its depth at the mean of that constant density's mass);
   behind a dip with the cheap pass's optical depth (the ray goes on through free space).
4. **Free space** (``n_free > 0``, the default 2): the density floor of VolSDF in free space,
   ``exp(-truncation / beta) / (2 beta)`` per metre, is not negligible when beta is not small
   against the truncation (the shipped checkpoint: beta 0.09 m, truncation 0.24 m, 0.39 / m,
   about a quarter of the weights before the window). The optical depth of ``[near, t_a]``
   comes from the cheap pass (the same exact integral over the march steps, ``tsdf = +1``
   outside the grid), its values from ``n_free`` heavy samples at the mass medians of
   ``n_free`` segments of equal mass, its depth moments from the march steps. With
   ``n_free = 0`` the ray starts at the window with full transmittance and rays without a
   surface are background (``rgb``, ``depth``, ``opacity`` 0): right when beta is small.

Two decoding modes: ``"per_sample"`` decodes every head at every heavy sample and composites the
outputs (the reference's order); ``"composite_then_decode"`` runs only the TSDF head at the
window samples (for the weights), composites the unified feature ``z`` (prior channels included)
with the weights, and decodes the heads once per pixel (``decode(sum w z / sum w) * sum w``,
colour and feature over a black background as in the reference; log-variances likewise); the
``n_free`` free-space samples, metres apart, are decoded one by one in both modes. Much cheaper
for the 384-d feature head; an approximation where the heads are far from linear over the
window.

The field comes as a :class:`SplitField` (trilinear features, decoders, the cache), e.g.
:meth:`SplitField.from_model` for a :class:`~uniffield.model.UniFFieldModel`::

    field = SplitField.from_model(model, v_psi, grid)  # the cache: once per V_psi
    maps = render_surface_guided(field, camera, renderer=model.renderer)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from uniffield.errors import ConfigError, InputError
from uniffield.rendering.rays import camera_rays_torch
from uniffield.rendering.volsdf import (
    LOGVAR_MODES,
    LOGVAR_SUFFIX,
    composite,
    composite_values,
    image_maps,
    laplace_cdf,
    laplace_cdf_density,
    surface_from_sdf,
)
from uniffield.types import Camera, VoxelGrid

__all__ = [
    "MODES",
    "SplitField",
    "decode_tsdf_volume",
    "render_rays_surface_guided",
    "render_surface_guided",
    "segment_optical_depth",
    "tsdf_volume",
]

#: Decoding modes of :func:`render_surface_guided`.
MODES = ("per_sample", "composite_then_decode")

#: ``points (P, 3) -> (z (P, C), inside (P,) bool)``.
FeaturesFn = Callable[[Tensor], tuple[Tensor, Tensor]]
#: ``(z (P, C), inside (P,) bool or None) -> {name: (P, C')}`` (``tsdf`` included).
DecodeFn = Callable[[Tensor, Tensor | None], dict[str, Tensor]]
#: ``(z (P, C), inside (P,) bool or None) -> tsdf (P, 1)``.
DecodeTsdfFn = Callable[[Tensor, Tensor | None], Tensor]

#: Slope of the cached TSDF along a ray (metres of SDF per metre of ray) is clamped into this
#: range when it sizes the window behind the surface (grazing rays get at most 4x wider windows).
SLOPE_RANGE = (0.25, 1.0)
#: Window samples sit at ``surface + sign(x) |x|^WINDOW_POWER * (front or back)`` for ``n_samples``
#: evenly spaced ``x`` in ``[-1, 1]``: denser near the surface, where the weights peak.
WINDOW_POWER = 2.0
#: The window starts where the cached TSDF drops below at most this level.
MAX_FRONT_LEVEL = 0.9


@dataclass(frozen=True)
class SplitField:
    """A learned field split into cheap trilinear features and the decoders, with a TSDF cache.

    Attributes:
        features: ``points (P, 3) -> (z (P, C), inside (P,) bool)`` (world points, metres).
        decode: ``(z, inside) -> {name: (P, C')}``: the heads; ``tsdf`` (P, 1) in ``[-1, 1]``
            (+1 where ``inside`` is ``False``), ``rgb``, ``feature`` and ``X_logvar`` outputs.
        decode_tsdf: ``(z, inside) -> tsdf (P, 1)``, the TSDF of ``decode`` from the TSDF head
            alone.
        tsdf_volume: ``(X, Y, Z)`` the decoded TSDF at the voxel centres (the cache).
        grid: the voxel grid of ``tsdf_volume`` (and of the features).
        truncation: the TSDF's truncation distance, metres.

    ``field_fn`` and ``truncation`` also make it a source for the reference
    :meth:`~uniffield.rendering.volsdf.VolSDFRenderer.render`.
    """

    features: FeaturesFn
    decode: DecodeFn
    decode_tsdf: DecodeTsdfFn
    tsdf_volume: Tensor
    grid: VoxelGrid
    truncation: float

    def __post_init__(self) -> None:
        if tuple(self.tsdf_volume.shape) != tuple(self.grid.dims):
            raise InputError(
                f"SplitField: tsdf_volume must be {tuple(self.grid.dims)}, got "
                f"{tuple(self.tsdf_volume.shape)}"
            )
        if not self.truncation > 0:
            raise InputError(f"SplitField: truncation must be > 0 metres, got {self.truncation}")

    def field_fn(self, points: Tensor) -> dict[str, Tensor]:
        """The full field at world points ``(P, 3)``: ``decode(*features(points))``."""
        z, inside = self.features(points)
        return self.decode(z, inside)

    @classmethod
    def from_model(
        cls,
        model: Any,
        v_psi: Tensor,
        grid: VoxelGrid,
        tsdf_cache: Tensor | None = None,
        band: Tensor | np.ndarray | None = None,
        chunk: int = 65536,
    ) -> SplitField:
        """The split field of a :class:`~uniffield.model.UniFFieldModel` and its ``V_psi``.

        Args:
            model: the model (``field_features``, ``decode``, ``decode_tsdf``, ``truncation``
                in voxels).
            v_psi: ``(1, C, X, Y, Z)`` refined volume.
            grid: its grid.
            tsdf_cache: a decoded TSDF ``(X, Y, Z)`` computed before for this ``v_psi``;
                ``None`` computes it with :func:`decode_tsdf_volume`.
            band: passed to :func:`decode_tsdf_volume` when the cache is computed here.
            chunk: voxels per batch of the cache.
        """
        if tsdf_cache is None:
            tsdf_cache = decode_tsdf_volume(model, v_psi, grid, band=band, chunk=chunk)
        return cls(
            features=model.field_features(v_psi, grid),
            decode=model.decode,
            decode_tsdf=model.decode_tsdf,
            tsdf_volume=tsdf_cache,
            grid=grid,
            truncation=float(model.truncation) * grid.voxel_size,
        )


# --------------------------------------------------------------------------------------------
# The decoded-TSDF cache
# --------------------------------------------------------------------------------------------


def _band_tensor(band: Tensor | np.ndarray, grid: VoxelGrid, device: torch.device) -> Tensor:
    b = torch.as_tensor(np.asarray(band) if not isinstance(band, Tensor) else band)
    if tuple(b.shape) != tuple(grid.dims):
        raise InputError(f"band must be a bool {tuple(grid.dims)} array, got {tuple(b.shape)}")
    return b.to(device=device, dtype=torch.bool)


def tsdf_volume(
    features: FeaturesFn,
    decode_tsdf: DecodeTsdfFn,
    grid: VoxelGrid,
    band: Tensor | np.ndarray | None = None,
    fill: Tensor | float = 1.0,
    chunk: int = 65536,
    device: str | torch.device = "cpu",
) -> Tensor:
    """The decoded TSDF at the voxel centres of ``grid``, optionally only inside a band.

    Args:
        features: ``points (P, 3) -> (z, inside)``.
        decode_tsdf: ``(z, inside) -> (P, 1)``.
        grid: the voxel grid.
        band: optional bool ``(X, Y, Z)``: decode only there.
        fill: the value outside the band: a float or an ``(X, Y, Z)`` volume (e.g. the prior).
        chunk: voxels per batch (bounds memory).
        device: device of the points and of the result.

    Returns:
        ``(X, Y, Z)`` float32 TSDF, no gradients.
    """
    if chunk < 1:
        raise ConfigError(f"tsdf_volume: chunk must be >= 1, got {chunk}")
    dev = torch.device(device)
    dims = tuple(grid.dims)
    if band is None:
        flat = torch.arange(grid.num_voxels, device=dev)
    else:
        flat = torch.nonzero(_band_tensor(band, grid, dev).reshape(-1))[:, 0]
    if isinstance(fill, Tensor):
        if tuple(fill.shape) != dims:
            raise InputError(f"tsdf_volume: fill must be {dims}, got {tuple(fill.shape)}")
        out = fill.detach().to(device=dev, dtype=torch.float32).reshape(-1).clone()
    else:
        out = torch.full((grid.num_voxels,), float(fill), dtype=torch.float32, device=dev)
    lower = torch.as_tensor(grid.lower, dtype=torch.float64)
    yz = dims[1] * dims[2]
    with torch.no_grad():
        for idx in flat.split(chunk):
            ijk = torch.stack([idx // yz, (idx // dims[2]) % dims[1], idx % dims[2]], dim=-1)
            # centres in float64 (as VoxelGrid.voxel_centers), then float32 on the device
            centres = lower + (ijk.cpu().double() + 0.5) * grid.voxel_size
            points = centres.to(device=dev, dtype=torch.float32)
            z, inside = features(points)
            out[idx] = decode_tsdf(z, inside).reshape(-1).float()
    return out.reshape(dims)


def decode_tsdf_volume(
    model: Any,
    v_psi: Tensor,
    grid: VoxelGrid,
    band: Tensor | np.ndarray | None = None,
    chunk: int = 65536,
    fill: str | float = "auto",
) -> Tensor:
    """The decoded-TSDF cache of a model's ``V_psi``: the TSDF head at the voxel centres.

    Compute it once per refined state (it only changes with ``V_psi``); it costs one TSDF-head
    evaluation per voxel (per band voxel with ``band``).

    Args:
        model: a :class:`~uniffield.model.UniFFieldModel`.
        v_psi: ``(1, C, X, Y, Z)``.
        grid: its grid.
        band: optional bool ``(X, Y, Z)``: decode only there (e.g. from
            :func:`uniffield.geometry.mesh.tsdf_band` of a prior).
        chunk: voxels per batch.
        fill: the value outside the band: ``"auto"`` is the fused prior TSDF when the model has
            prior channels (the residual heads start there) and +1 (free) otherwise; ``"prior"``
            or a number.

    Returns:
        ``(X, Y, Z)`` float32 on ``v_psi``'s device.
    """
    n_prior = int(getattr(model, "prior_channels", 0))
    fill_value: Tensor | float
    if fill in ("auto", "prior"):
        if n_prior:
            fill_value = v_psi[0, -n_prior].detach()
        elif fill == "prior":
            raise InputError("decode_tsdf_volume: fill='prior' needs a model with prior channels")
        else:
            fill_value = 1.0
    elif isinstance(fill, str):
        raise ConfigError(f"decode_tsdf_volume: fill must be 'auto', 'prior' or a number: {fill!r}")
    else:
        fill_value = float(fill)
    return tsdf_volume(
        model.field_features(v_psi, grid),
        model.decode_tsdf,
        grid,
        band=band,
        fill=fill_value,
        chunk=chunk,
        device=v_psi.device,
    )


# --------------------------------------------------------------------------------------------
# Optical depth of linear SDF segments
# --------------------------------------------------------------------------------------------


def _laplace_cdf_integral(x: Tensor, beta: Tensor | float) -> Tensor:
    """``G(x) = integral of Psi_beta from -inf to x``: ``beta/2 exp(x/beta)`` for ``x <= 0``,
    ``x + beta/2 exp(-x/beta)`` above."""
    neg = 0.5 * beta * torch.exp(x.clamp(max=0.0) / beta)
    xp = x.clamp(min=0.0)
    pos = xp + 0.5 * beta * torch.exp(-xp / beta)
    return torch.where(x <= 0, neg, pos)


def segment_optical_depth(
    sdf0: Tensor, sdf1: Tensor, length: Tensor, beta: Tensor | float
) -> Tensor:
    """Exact optical depth of VolSDF's density over segments along which the SDF is linear.

    ``tau = integral over the segment of Psi_beta(-sdf(t)) / beta dt`` with ``sdf`` going
    linearly from ``sdf0`` to ``sdf1``: ``length / beta * (G(-sdf1) - G(-sdf0)) / (sdf0 -
    sdf1)``, ``G`` the integral of the Laplace CDF (the midpoint density times the length when
    the ends are within ``1e-3 beta`` of each other).

    Args:
        sdf0: ``(...)`` SDF at the segment starts, metres.
        sdf1: ``(...)`` SDF at the ends, metres.
        length: ``(...)`` segment lengths, metres (>= 0).
        beta: the Laplace scale, metres.

    Returns:
        ``(...)`` non-negative optical depths.
    """
    x0, x1 = -sdf0, -sdf1
    dx = x1 - x0
    small = dx.abs() < 1e-3 * beta
    safe = torch.where(small, torch.ones_like(dx), dx)
    mean_psi = (_laplace_cdf_integral(x1, beta) - _laplace_cdf_integral(x0, beta)) / safe
    mean_psi = torch.where(small, laplace_cdf(0.5 * (x0 + x1), beta), mean_psi)
    return (length * mean_psi.clamp(min=0.0) / beta).clamp(min=0.0)


# --------------------------------------------------------------------------------------------
# The cheap pass
# --------------------------------------------------------------------------------------------


def _box_clip(
    origins: Tensor, directions: Tensor, lo: Tensor, hi: Tensor, grid: VoxelGrid
) -> tuple[Tensor, Tensor, Tensor]:
    """``[t_in, t_out]`` of the rays inside the box of the voxel centres and ``[lo, hi]``."""
    vs = grid.voxel_size
    lower = torch.as_tensor(grid.lower, dtype=origins.dtype, device=origins.device)
    dims = torch.as_tensor(grid.dims, dtype=origins.dtype, device=origins.device)
    bmin, bmax = lower + 0.5 * vs, lower + (dims - 0.5) * vs
    par = directions.abs() < 1e-12
    safe = torch.where(par, torch.ones_like(directions), directions)
    t1, t2 = (bmin - origins) / safe, (bmax - origins) / safe
    inside_slab = (origins >= bmin) & (origins <= bmax)
    big = torch.full_like(t1, float("inf"))
    tmin = torch.where(par, torch.where(inside_slab, -big, big), torch.minimum(t1, t2))
    tmax = torch.where(par, torch.where(inside_slab, big, -big), torch.maximum(t1, t2))
    t_in = torch.maximum(tmin.max(dim=-1).values, lo)
    t_out = torch.minimum(tmax.min(dim=-1).values, hi)
    hit = t_in < t_out
    t_in = torch.where(hit, t_in, hi)
    t_out = torch.where(hit, t_out, hi)
    return t_in, t_out, hit


def _sample_cache(vol: Tensor, idx: Tensor) -> Tensor:
    """Trilinear samples ``(M,)`` of a ``(1, 1, X, Y, Z)`` volume at voxel coordinates ``(M, 3)``
    (centres at integers), clamped to the border: :func:`~uniffield.networks.sampling.
    sample_volume`'s convention without its inside test (the march stays inside)."""
    dims = torch.tensor(vol.shape[2:], dtype=idx.dtype, device=idx.device)
    scale = torch.where(dims > 1, 2.0 / (dims - 1).clamp(min=1), torch.zeros_like(dims))
    g = (idx * scale - (dims > 1).to(idx.dtype)).flip(-1).view(1, -1, 1, 1, 3)
    out = F.grid_sample(vol, g, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(-1)


def _march(
    cache: Tensor,
    grid: VoxelGrid,
    origins: Tensor,
    directions: Tensor,
    t_in: Tensor,
    t_out: Tensor,
    step: float,
    block: int,
) -> tuple[Tensor, Tensor]:
    """Sample the cached TSDF at ``t_in + i * step`` (the last sample at ``t_out``).

    Marches in blocks of ``block`` steps and stops a ray at its first zero crossing (rays without
    one march to their end, for the dips and their tails); samples past a ray's end or after its
    stop are +1.

    Returns:
        ``t`` ``(R, N)`` sorted (clamped to ``t_out``) and ``tsdf`` ``(R, N)``.
    """
    r = origins.shape[0]
    dev, dt = origins.device, origins.dtype
    n_i = torch.ceil((t_out - t_in) / step).long() + 1  # samples per ray (1 for a miss)
    n_i = torch.where(t_out > t_in, n_i.clamp(min=2), torch.ones_like(n_i))
    n_max = int(n_i.max()) if r else 1
    steps = torch.arange(n_max, device=dev, dtype=dt)
    t = torch.minimum(t_in[:, None] + steps * step, t_out[:, None])
    t[torch.arange(r, device=dev), n_i - 1] = t_out
    c = torch.ones(r, n_max, device=dev, dtype=dt)
    lower = torch.as_tensor(grid.lower, dtype=dt, device=dev)
    vol = cache.to(device=dev, dtype=dt)[None, None]
    active = n_i > 1
    for start in range(0, n_max, block):
        rows = torch.nonzero(active)[:, 0]
        if rows.numel() == 0:
            break
        stop = min(start + block, n_max)
        tb = t[rows, start:stop]
        pts = origins[rows, None, :] + tb[..., None] * directions[rows, None, :]
        idx = (pts.reshape(-1, 3) - lower) / grid.voxel_size - 0.5
        vals = _sample_cache(vol, idx)
        cols = torch.arange(start, stop, device=dev)
        valid = cols[None, :] < n_i[rows, None]
        c[rows, start:stop] = torch.where(valid, vals.reshape(len(rows), -1), 1.0)
        # stop the rays whose first crossing is now known
        seg = c[rows, max(start - 1, 0) : stop]
        found = ((seg[:, :-1] > 0) & (seg[:, 1:] <= 0)).any(dim=1)
        active[rows] = active[rows] & ~found & (stop < n_i[rows])
    return t, c


def _first(mask: Tensor) -> tuple[Tensor, Tensor]:
    """Index of the first ``True`` per row, and whether there is one."""
    if mask.shape[1] == 0:
        z = torch.zeros(mask.shape[0], dtype=torch.long, device=mask.device)
        return z, torch.zeros_like(z, dtype=torch.bool)
    return mask.to(torch.uint8).argmax(dim=1), mask.any(dim=1)


def _gather(x: Tensor, idx: Tensor) -> Tensor:
    return x.gather(1, idx.clamp(0, x.shape[1] - 1)[:, None])[:, 0]


@dataclass
class _Window:
    """Per ray: the surface, the window ``[t_a, t_b]`` and whether there is a surface."""

    surface: Tensor  # (R,) NaN where none
    t_a: Tensor  # (R,)
    t_b: Tensor  # (R,)
    has: Tensor  # (R,) bool
    dip: Tensor  # (R,) bool: the surface is a dip or a minimum, not a crossing


def _window(
    t: Tensor,
    c: Tensor,
    lo: Tensor,
    hi: Tensor,
    t_in: Tensor,
    beta: float,
    truncation: float,
    window: tuple[float, float],
    dip_level: float | None,
) -> _Window:
    """The surface of each ray and the sample window around it.

    The surface is the first crossing, or a dip (a local minimum below ``dip_level``) before it;
    on rays without either, the lowest cached TSDF when it is below the window's front level (a
    ray passing within a few betas of a surface, e.g. near a silhouette, still gathers density
    there)."""
    r, n = t.shape
    dev = t.device
    surf = surface_from_sdf(t, c)
    crossing = (c[:, :-1] > 0) & (c[:, 1:] <= 0)
    k, has_cross = _first(crossing)
    if dip_level is not None and n >= 2:
        ones = torch.ones_like(c[:, :1])
        prev = torch.cat([ones, c[:, :-1]], dim=1)
        nxt = torch.cat([c[:, 1:], ones], dim=1)
        j, has_dip = _first((c < dip_level) & (c <= prev) & (c < nxt))
    else:
        j = torch.zeros(r, dtype=torch.long, device=dev)
        has_dip = torch.zeros(r, dtype=torch.bool, device=dev)
    level = min(window[0] * beta / truncation, MAX_FRONT_LEVEL)
    c_min, g = c.min(dim=1)
    use_dip = has_dip & (~has_cross | (j <= k))
    use_min = ~has_cross & ~use_dip & (c_min < level) & (dip_level is not None)
    has = has_cross | use_dip | use_min
    j = torch.where(use_dip, j, g)
    use_dip = use_dip | use_min
    idx = torch.where(use_dip, j, k)  # the candidate's sample (the one before a crossing)
    t_dip = _gather(t, j)
    surface = torch.where(use_dip, t_dip, surf)
    surface = torch.where(has, surface, torch.full_like(surface, float("nan")))
    s0 = torch.where(has, surface, hi)

    # front: where the cached TSDF last rises above the level before the candidate
    cols = torch.arange(n, device=dev)[None, :]
    above = (c >= level) & (cols <= idx[:, None])
    last = torch.where(above, cols, torch.full_like(cols, -1)).max(dim=1).values
    i0 = last.clamp(min=0)
    ca, cb = _gather(c, i0), _gather(c, i0 + 1)
    ta, tb = _gather(t, i0), _gather(t, i0 + 1)
    frac = ((ca - level) / (ca - cb).clamp(min=1e-12)).clamp(0.0, 1.0)
    t_level = torch.where(last >= 0, ta + frac * (tb - ta), t_in)
    g_min, g_max = SLOPE_RANGE
    front = level * truncation  # the front's distance at slope 1
    t_a = torch.minimum(torch.maximum(t_level, s0 - front / g_min), s0 - front / g_max)
    t_a = torch.maximum(t_a, lo)

    # back: window[1] betas over the slope of the cached TSDF at the crossing
    c0, c1 = _gather(c, k), _gather(c, k + 1)
    dt = (_gather(t, k + 1) - _gather(t, k)).clamp(min=1e-9)
    slope = ((c0 - c1) * truncation / dt).clamp(g_min, g_max)
    back_cross = window[1] * beta / slope
    back_dip = torch.clamp(s0 - t_a, min=window[1] * beta)
    t_b = s0 + torch.where(use_dip, back_dip, back_cross)
    t_b = torch.minimum(t_b, hi)
    t_a = torch.where(has, torch.minimum(t_a, t_b), hi)
    t_b = torch.where(has, t_b, hi)
    return _Window(surface, t_a, t_b, has, has & use_dip)


def _optical_depth_curve(
    t: Tensor,
    c: Tensor,
    lo: Tensor,
    hi: Tensor,
    t_in: Tensor,
    t_out: Tensor,
    beta: float,
    truncation: float,
) -> tuple[Tensor, Tensor]:
    """The optical depth from ``lo`` along each ray, from the cheap pass, as ``(R, N + 2)`` knots
    ``(t, tau)`` of a piecewise-linear non-decreasing function: ``tsdf = +1`` before ``t_in``
    and after ``t_out``, the cached TSDF (linear between march samples) in between."""
    s = c * truncation
    tau = segment_optical_depth(s[:, :-1], s[:, 1:], t[:, 1:] - t[:, :-1], beta)
    free = float(laplace_cdf_density(torch.tensor(truncation), beta))
    c_in = free * (t_in - lo).clamp(min=0.0)
    cum = c_in[:, None] + torch.cat([torch.zeros_like(t[:, :1]), torch.cumsum(tau, dim=1)], 1)
    c_hi = cum[:, -1] + free * (hi - t_out).clamp(min=0.0)
    knots_t = torch.cat([lo[:, None], t, hi[:, None]], dim=1)
    knots_c = torch.cat([torch.zeros_like(lo[:, None]), cum, c_hi[:, None]], dim=1)
    return knots_t, knots_c


def _exponential_centroid(sigma: Tensor, length: Tensor) -> Tensor:
    """Mean offset of the mass of a constant density ``sigma`` over ``[0, length]``:
    ``1 / sigma - length / (exp(sigma length) - 1)`` (``length / 2`` as ``sigma -> 0``)."""
    x = sigma * length
    small = x < 1e-3
    xs = torch.where(small, torch.ones_like(x), x)
    frac = torch.where(small, 0.5 - x / 12.0, 1.0 / xs - 1.0 / torch.expm1(xs.clamp(max=80.0)))
    return length * frac


def _curve_masses(kt: Tensor, kc: Tensor, t0: Tensor, t1: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The mass of the cheap pass's optical depth curve between ``t0`` and ``t1`` ``(R,)``
    (entered with full transmittance), per knot interval.

    Returns:
        ``(R, K - 1)`` masses and where each sits (the mean of its interval's mass), and the
        optical depth ``(R,)`` from ``t0`` to ``t1``.
    """
    c0 = _interp_rows(t0[:, None], kt, kc)
    c1 = _interp_rows(t1[:, None], kt, kc)
    tk = torch.minimum(torch.maximum(kt, t0[:, None]), t1[:, None])
    ck = torch.where(kt <= t0[:, None], c0, torch.where(kt >= t1[:, None], c1, kc))
    m = -torch.expm1(-(ck - c0))
    # the density is constant on each knot interval: its mass sits at an exponential's mean
    length = (tk[:, 1:] - tk[:, :-1]).clamp(min=0.0)
    sigma = (ck[:, 1:] - ck[:, :-1]).clamp(min=0.0) / length.clamp(min=1e-12)
    centre = tk[:, :-1] + _exponential_centroid(sigma, length)
    return m[:, 1:] - m[:, :-1], centre, (c1 - c0)[:, 0].clamp(min=0.0)


def _interp_rows(xq: Tensor, xk: Tensor, yk: Tensor) -> Tensor:
    """Per-row piecewise-linear interpolation of knots ``(xk, yk)`` ``(R, K)`` (``xk``
    non-decreasing) at ``xq`` ``(R, Q)``, clamped to the end knots."""
    i = torch.searchsorted(xk.contiguous(), xq.contiguous(), right=True)
    i = i.clamp(1, xk.shape[1] - 1) - 1
    x0, x1 = xk.gather(1, i), xk.gather(1, i + 1)
    y0, y1 = yk.gather(1, i), yk.gather(1, i + 1)
    frac = ((xq - x0) / (x1 - x0).clamp(min=1e-12)).clamp(0.0, 1.0)
    return y0 + frac * (y1 - y0)


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------


def _beta_value(beta: Any, renderer: Any) -> float:
    if beta is None:
        if renderer is None:
            raise InputError("render_surface_guided: give beta or a renderer (with a beta)")
        beta = renderer.beta
    if isinstance(beta, Tensor):
        beta = float(beta.detach())
    if not float(beta) > 0:
        raise InputError(f"render_surface_guided: beta must be > 0 metres, got {beta}")
    return float(beta)


def _check(mode: str, n_samples: int, n_free: int, step: float, window: Any, logvar: str) -> None:
    if mode not in MODES:
        raise ConfigError(f"render_surface_guided: mode must be one of {MODES}, got {mode!r}")
    if n_samples < 2 or n_free < 0:
        raise ConfigError(
            f"render_surface_guided: need n_samples >= 2 and n_free >= 0, got {n_samples} and "
            f"{n_free}"
        )
    if not step > 0 or len(window) != 2 or not all(w > 0 for w in window):
        raise ConfigError(
            f"render_surface_guided: need step > 0 and two positive window sizes, got {step} "
            f"and {window}"
        )
    if logvar not in LOGVAR_MODES:
        raise ConfigError(f"render_surface_guided: logvar_mode must be one of {LOGVAR_MODES}")


def render_rays_surface_guided(
    field: SplitField,
    origins: Tensor,
    directions: Tensor,
    *,
    beta: float | Tensor,
    near: Tensor | float = 0.05,
    far: Tensor | float = 8.0,
    mode: str = "per_sample",
    n_samples: int = 8,
    n_free: int = 2,
    window: tuple[float, float] = (5.0, 4.0),
    step: float = 0.5,
    block: int = 24,
    dip_level: float | None | str = "auto",
    logvar_mode: str = "logvar",
    normalize_depth: bool = False,
) -> dict[str, Tensor]:
    """Surface-guided VolSDF rendering of ``R`` rays (see the module docstring).

    Args:
        field: the :class:`SplitField`.
        origins: ``(R, 3)`` ray origins, metres.
        directions: ``(R, 3)`` unit directions.
        beta: VolSDF's Laplace scale, metres.
        near: ``(R,)`` or scalar start of the rays, metres along the ray.
        far: ``(R,)`` or scalar end (the last interval ends there).
        mode: ``"per_sample"`` or ``"composite_then_decode"``.
        n_samples: heavy samples in the window around the surface (>= 2).
        n_free: heavy samples for the free space before the window (0: none; the ray then
            starts at the window with full transmittance, and rays without a surface are
            background; see the module docstring).
        window: ``(front, back)`` half-widths of the window in betas (see the module docstring).
        step: march step of the cheap pass, voxels.
        block: march steps per block (rays stop marching after their first crossing).
        dip_level: cached TSDF below which a local minimum without a crossing counts as a
            surface; ``"auto"``: ``min(2 beta / truncation, 0.5)``; ``None``: crossings only.
        logvar_mode: see :func:`~uniffield.rendering.volsdf.composite_log_variance`.
        normalize_depth: divide the depth (and its variance) by the opacity.

    Returns:
        Per ray: ``rgb`` (R, 3), ``feature`` (R, D) and any other decoded output; ``u_rgb``,
        ``u_feature``, ``u_tsdf`` (R, 1); ``depth`` (R,) expected distance along the ray (0 for
        background), ``depth_variance`` (R,), ``opacity`` (R,); ``surface_t`` (R,) the cheap
        pass's surface distance (NaN where none).
    """
    _check(mode, n_samples, n_free, step, window, logvar_mode)
    if origins.ndim != 2 or origins.shape[1] != 3 or directions.shape != origins.shape:
        raise InputError(
            "render_rays_surface_guided: origins and directions must both be (R, 3), got "
            f"{tuple(origins.shape)} and {tuple(directions.shape)}"
        )
    b = _beta_value(beta, None)
    trunc = float(field.truncation)
    r = origins.shape[0]
    lo = torch.as_tensor(near, dtype=origins.dtype, device=origins.device).reshape(-1).expand(r)
    hi = torch.as_tensor(far, dtype=origins.dtype, device=origins.device).reshape(-1).expand(r)
    if dip_level == "auto":
        dip: float | None = min(2.0 * b / trunc, 0.5)
    elif isinstance(dip_level, str):
        raise ConfigError("render_surface_guided: dip_level must be 'auto', None or a number")
    else:
        dip = None if dip_level is None else float(dip_level)

    # cheap pass
    t_in, t_out, _ = _box_clip(origins, directions, lo, hi, field.grid)
    step_m = step * field.grid.voxel_size
    vol = field.tsdf_volume
    t, c = _march(vol, field.grid, origins, directions, t_in, t_out, step_m, block)
    win = _window(t, c, lo, hi, t_in, b, trunc, window, dip)
    cheap = _Cheap(t, c, t_in, t_out, win)

    args = (field, b, mode, logvar_mode, normalize_depth)
    fog = ~win.has
    if n_free == 0 or not bool(fog.any()):
        return _heavy_pass(*args, origins, directions, lo, hi, cheap, n_samples, n_free)
    # rays without a surface spend the window's samples on their free space too
    out: dict[str, Tensor] = {}
    for sel, n in ((~fog, n_free), (fog, n_free + n_samples)):
        rows = torch.nonzero(sel)[:, 0]
        if rows.numel() == 0:
            continue
        part = _heavy_pass(
            *args,
            origins[rows],
            directions[rows],
            lo[rows],
            hi[rows],
            cheap.rows(rows),
            n_samples,
            n,
        )
        for k, v in part.items():
            if k not in out:
                out[k] = torch.zeros((r, *v.shape[1:]), dtype=v.dtype, device=v.device)
            out[k][rows] = v
    return out


@dataclass
class _Cheap:
    """The cheap pass of ``R`` rays: march samples, clip range and window."""

    t: Tensor
    c: Tensor
    t_in: Tensor
    t_out: Tensor
    win: _Window

    def rows(self, rows: Tensor) -> _Cheap:
        w = self.win
        win = _Window(w.surface[rows], w.t_a[rows], w.t_b[rows], w.has[rows], w.dip[rows])
        return _Cheap(self.t[rows], self.c[rows], self.t_in[rows], self.t_out[rows], win)


def _heavy_pass(
    field: SplitField,
    b: float,
    mode: str,
    logvar_mode: str,
    normalize_depth: bool,
    origins: Tensor,
    directions: Tensor,
    lo: Tensor,
    hi: Tensor,
    cheap: _Cheap,
    n_samples: int,
    n_free: int,
) -> dict[str, Tensor]:
    """The heavy samples, compositing and outputs of :func:`render_rays_surface_guided`."""
    t, c, t_in, t_out, win = cheap.t, cheap.c, cheap.t_in, cheap.t_out, cheap.win
    trunc = float(field.truncation)
    r = origins.shape[0]
    # heavy samples: the window (rays with a surface), then the free space
    x = torch.linspace(-1.0, 1.0, n_samples, dtype=t.dtype, device=t.device)
    u = torch.sign(x) * x.abs() ** WINDOW_POWER
    centre = torch.where(win.has, win.surface, win.t_a)
    front = (centre - win.t_a)[:, None]
    back = (win.t_b - centre)[:, None]
    tw = centre[:, None] + torch.where(u < 0, u * front, u * back)
    rows = torch.nonzero(win.has)[:, 0]
    pts = origins[rows, None, :] + tw[rows, :, None] * directions[rows, None, :]
    zw, inw = field.features(pts.reshape(-1, 3))
    per_sample = mode == "per_sample"
    if per_sample:
        dec = field.decode(zw, inw)
        tsdf_w = dec["tsdf"]
    else:
        dec = {}
        tsdf_w = field.decode_tsdf(zw, inw)
    sdf = torch.ones(r, n_samples, dtype=t.dtype, device=t.device) * trunc
    sdf[rows] = tsdf_w.reshape(len(rows), n_samples).to(t.dtype) * trunc
    tau_w = segment_optical_depth(sdf[:, :-1], sdf[:, 1:], tw[:, 1:] - tw[:, :-1], b)
    tau_w = torch.where(win.has[:, None], tau_w, torch.zeros_like(tau_w))
    # the tail [last sample, far]: behind a crossing, the last sample's density (inside the
    # surface, whatever is left is absorbed, as in the reference); behind a dip the ray goes on
    # through free space: the cheap pass's optical depth
    tail_len = (hi - tw[:, -1]).clamp(min=0.0)
    tail_sigma = laplace_cdf_density(sdf[:, -1], b)
    tail = torch.where(win.has & ~win.dip, tail_len * tail_sigma, torch.zeros_like(tail_len))
    curve = None
    if n_free > 0 or bool(win.dip.any()):
        curve = _optical_depth_curve(t, c, lo, hi, t_in, t_out, b, trunc)
        dip_tail = _curve_masses(*curve, tw[:, -1], hi)
        tail = torch.where(win.dip, dip_tail[2], tail)

    starts = [tw[:, :-1], tw[:, -1:]]
    taus = [tau_w, tail[:, None]]
    free_vals: dict[str, Tensor] = {}
    if n_free > 0:
        # free space [near, t_a]: n_free segments of equal cached mass, each sampled at its
        # mass median (the optical depth from the cheap pass, the values from heavy samples)
        assert curve is not None
        kt, kc = curve
        tau_a = _interp_rows(win.t_a[:, None], kt, kc)  # (R, 1)
        mass_a = -torch.expm1(-tau_a)
        q = torch.arange(2 * n_free + 1, dtype=t.dtype, device=t.device) / (2 * n_free)
        tq = _interp_rows(-torch.log1p(-(q * mass_a).clamp(max=1 - 1e-7)), kc, kt)
        tq = torch.minimum(torch.maximum(tq, lo[:, None]), win.t_a[:, None])
        edges = torch.cat([lo[:, None], tq[:, 2:-1:2], win.t_a[:, None]], dim=1)
        mids = tq[:, 1::2]  # (R, n_free)
        od = _interp_rows(edges, kt, kc)
        fpts = origins[:, None, :] + mids[..., None] * directions[:, None, :]
        # decoded per sample in both modes: free-space samples lie far apart in z
        fdec = field.decode(*field.features(fpts.reshape(-1, 3)))
        free_vals = {k: v.reshape(r, n_free, v.shape[-1]) for k, v in fdec.items() if k != "tsdf"}
        starts.insert(0, edges[:, :-1])
        taus.insert(0, (od[:, 1:] - od[:, :-1]).clamp(min=0.0))
    t_start = torch.cat(starts, dim=1)
    tau = torch.cat(taus, dim=1)

    # VolSDF compositing of the intervals (density = tau / length, so sigma * delta = tau)
    length = torch.cat([t_start[:, 1:], hi[:, None]], dim=1) - t_start
    density = torch.where(length > 0, tau / length.clamp(min=1e-12), torch.zeros_like(tau))
    comp = composite(t_start, density, None, far=hi)
    w, opacity = comp.weights, comp.opacity

    # depth moments: the window's intervals at their midpoints; the tail behind a crossing at
    # the mean of its (constant-density) mass; free space and tails behind dips from the cheap
    # pass (the mass of each march step at its midpoint), more exact than the few samples
    w_tail = w[:, -1:]
    cross_tail = win.has & ~win.dip
    tail_rep = tw[:, -1] + _exponential_centroid(tail_sigma, tail_len)
    w_parts = [w[:, n_free:-1], torch.where(cross_tail[:, None], w_tail, 0.0)]
    t_parts = [0.5 * (tw[:, :-1] + tw[:, 1:]), tail_rep[:, None]]
    if curve is not None:
        m_dip, t_dip, _ = dip_tail
        t_enter = comp.transmittance[:, -1:]  # transmittance at the start of the tail
        w_parts.append(torch.where(win.dip[:, None], t_enter * m_dip, 0.0))
        t_parts.append(t_dip)
    if n_free > 0:
        m_free, t_free, _ = _curve_masses(kt, kc, lo, win.t_a)
        w_parts.append(m_free)
        t_parts.append(t_free)
    w_depth = torch.cat(w_parts, dim=1)
    t_depth = torch.cat(t_parts, dim=1)
    depth = (w_depth * t_depth).sum(dim=-1)
    eps = 1e-10
    if normalize_depth:
        depth = depth / opacity.clamp(min=eps)
    var = (w_depth * (t_depth - depth[:, None]) ** 2).sum(dim=-1)
    if normalize_depth:
        var = var / opacity.clamp(min=eps)

    # sample weights: each window interval's weight is shared by its two samples (trapezoid),
    # the tail's goes to the last sample; the free samples keep their intervals' weights
    w_free, w_int = w[:, :n_free], w[:, n_free:]
    w_win = torch.zeros_like(tw)
    w_win[:, :-1] += 0.5 * w_int[:, : n_samples - 1]
    w_win[:, 1:] += 0.5 * w_int[:, : n_samples - 1]
    w_win[:, -1] += w_int[:, -1]
    w_win_rows = w_win[rows]

    out: dict[str, Tensor] = {}

    def add(name: str, ww: Tensor, v: Tensor) -> None:
        """Add the composite of ``v`` ``(R', S, C)`` with weights ``ww`` ``(R', S)`` (all rays
        or the rows with a surface) to ``out``; log-variances ``X_logvar`` go to ``u_X`` (in
        the variance domain for ``logvar_mode="variance"``, logged at the end)."""
        key = name
        if name.endswith(LOGVAR_SUFFIX):
            key = f"u_{name[: -len(LOGVAR_SUFFIX)]}"
            if logvar_mode == "variance":
                v = torch.exp(v)
        part = composite_values(ww, {key: v})[key]
        if key not in out:
            out[key] = torch.zeros(r, v.shape[-1], dtype=v.dtype, device=v.device)
        if ww.shape[0] == r:
            out[key] += part
        else:
            out[key][rows] += part

    def add_decoded_mean(ww: Tensor, z: Tensor) -> None:
        """Decode the weighted mean of ``z`` ``(R', S, C)`` once per ray, weighted by the mass."""
        mass = ww.sum(dim=-1, keepdim=True)
        zbar = composite_values(ww, {"z": z})["z"] / mass.clamp(min=eps)
        for k, v in field.decode(zbar, None).items():
            if k != "tsdf":
                add(k, mass, v[:, None, :])

    for k, v in free_vals.items():
        add(k, w_free, v)
    if per_sample:
        for k, v in dec.items():
            if k != "tsdf":
                add(k, w_win_rows, v.reshape(len(rows), n_samples, v.shape[-1]))
    else:
        add_decoded_mean(w_win_rows, zw.reshape(len(rows), n_samples, zw.shape[-1]))
    if logvar_mode == "variance":
        for k in [k for k in out if k.startswith("u_")]:
            out[k] = torch.log(out[k].clamp(min=eps))
    out.update(depth=depth, depth_variance=var, opacity=opacity, surface_t=win.surface)
    return out


def render_surface_guided(
    field: SplitField,
    camera: Camera,
    *,
    renderer: Any = None,
    beta: float | Tensor | None = None,
    near: float | None = None,
    far: float | None = None,
    mode: str = "per_sample",
    n_samples: int = 8,
    n_free: int = 2,
    window: tuple[float, float] = (5.0, 4.0),
    step: float = 0.5,
    dip_level: float | None | str = "auto",
    chunk: int = 4096,
    logvar_mode: str | None = None,
    normalize_depth: bool | None = None,
    surface_depth: bool = False,
) -> dict[str, np.ndarray]:
    """Render a :class:`SplitField` at a camera, surface-guided (see the module docstring).

    Args:
        field: the field (:meth:`SplitField.from_model`).
        camera: the camera; one ray per pixel centre.
        renderer: a :class:`~uniffield.rendering.volsdf.VolSDFRenderer` whose ``beta``,
            ``near``, ``far``, ``logvar_mode`` and ``normalize_depth`` are the defaults of the
            arguments below (e.g. ``model.renderer``).
        beta: Laplace scale, metres (default: the renderer's).
        near: start of the rays, metres along the ray (default: the renderer's, else 0.05).
        far: end of the rays (default: the renderer's, else 8).
        mode: ``"per_sample"`` (every head at every heavy sample) or
            ``"composite_then_decode"`` (the TSDF head per sample, the heads once per pixel).
        n_samples: heavy samples near the surface per ray.
        n_free: heavy samples of the free space before the window per ray (0: none, and rays
            without a surface are background; see the module docstring).
        window: ``(front, back)`` window half-widths, betas.
        step: march step of the cheap pass, voxels.
        dip_level: see :func:`render_rays_surface_guided`.
        chunk: rays per batch (bounds memory: ``chunk * (n_samples + n_free)`` heavy samples and
            ``chunk`` x the march's steps of cheap ones at a time).
        logvar_mode: ``"logvar"`` or ``"variance"`` (default: the renderer's, else ``"logvar"``).
        normalize_depth: default: the renderer's, else ``False``.
        surface_depth: also return ``surface_depth`` (H, W), the z-depth of the cheap pass's
            surface (0 where none).

    Returns:
        The maps of :meth:`~uniffield.rendering.volsdf.VolSDFRenderer.render`, float32 numpy:
        ``depth`` (H, W) z-depth in metres (0 for background), ``opacity`` (H, W),
        ``depth_variance`` (H, W), ``rgb`` (H, W, 3), ``feature`` (H, W, D) and other decoded
        outputs, ``u_*`` (H, W) rendered log-variances.
    """
    if chunk < 1:
        raise ConfigError(f"render_surface_guided: chunk must be >= 1, got {chunk}")
    b = _beta_value(beta, renderer)
    lo = near if near is not None else float(getattr(renderer, "near", 0.05))
    hi = far if far is not None else float(getattr(renderer, "far", 8.0))
    lv = logvar_mode or str(getattr(renderer, "logvar_mode", "logvar"))
    nd = (
        normalize_depth
        if normalize_depth is not None
        else bool(getattr(renderer, "normalize_depth", False))
    )
    if not 0 <= lo < hi:
        raise ConfigError(f"render_surface_guided: need 0 <= near < far, got {lo} and {hi}")
    rays = camera_rays_torch(camera, device=field.tsdf_volume.device)
    parts: dict[str, list[Tensor]] = {}
    with torch.no_grad():
        for start in range(0, rays.origins.shape[0], chunk):
            sl = slice(start, start + chunk)
            out = render_rays_surface_guided(
                field,
                rays.origins[sl],
                rays.directions[sl],
                beta=b,
                near=lo,
                far=hi,
                mode=mode,
                n_samples=n_samples,
                n_free=n_free,
                window=window,
                step=step,
                dip_level=dip_level,
                logvar_mode=lv,
                normalize_depth=nd,
            )
            zs = rays.z_scale[sl]
            out["depth"] = out["depth"] * zs
            st = out.pop("surface_t")
            if surface_depth:
                out["surface_depth"] = torch.nan_to_num(st * zs, nan=0.0)
            for k, v in out.items():
                parts.setdefault(k, []).append(v)
    return image_maps(parts, camera)
