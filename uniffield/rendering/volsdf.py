"""VolSDF volume rendering of the learned field: Laplace-CDF density, alpha compositing.

The functional core (nerfacc ``volrend.py`` style) is a handful of pure functions over tensors:

- :func:`laplace_cdf` and :func:`laplace_cdf_density`: VolSDF's density
  ``sigma(x) = alpha * Psi_beta(-sdf(x))`` with ``alpha = 1 / beta`` (Yariv et al., 2021).
- :func:`sample_deltas`, :func:`composite`, :func:`composite_values`,
  :func:`composite_log_variance`: standard alpha compositing.
- :func:`surface_from_sdf`: the first front-to-back zero crossing along each ray;
  :func:`surface_estimate`: where the reference renderer puts its surface samples (the crossing,
  or the nearest approach of a ray whose coarse samples straddle none).

:class:`LearnableBeta` holds VolSDF's learnable ``beta`` and :class:`VolSDFRenderer`
(``renderer=volsdf``) holds ``beta`` and the sampling settings; it renders rays of a field
function and implements the :class:`~uniffield.interfaces.Renderer` protocol.

Sign and units. Our TSDF is positive in observed free space (in front of surfaces), negative
behind them and normalised by the truncation distance to ``[-1, 1]`` (``DESIGN.md``). The density
functions take the SDF in **metres**, ``sdf = tsdf * truncation``: free space (``sdf > 0``) has a
density below ``alpha / 2`` that decays as ``exp(-sdf / beta)``, the surface has ``alpha / 2`` and
the inside tends to ``alpha``. Since the TSDF saturates at ``+-truncation``, ``beta`` should stay
well below the truncation distance (the default 0.1 m initial value shrinks as training sharpens
the surface), or free space keeps a floor density of ``alpha / 2 * exp(-truncation / beta)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uniffield.errors import ConfigError, InputError
from uniffield.rendering.rays import (
    camera_rays_torch,
    merge_samples,
    stratified_samples,
    surface_samples,
)
from uniffield.types import Camera

__all__ = [
    "Composite",
    "LearnableBeta",
    "VolSDFRenderer",
    "composite",
    "composite_log_variance",
    "composite_values",
    "laplace_cdf",
    "laplace_cdf_density",
    "observed_interpolation",
    "sample_deltas",
    "seen_front_tsdf",
    "surface_estimate",
    "surface_from_sdf",
    "tsdf_density",
]

#: Field function: ``(M, 3)`` world points to a dict of ``(M, C)`` outputs (see
#: :meth:`VolSDFRenderer.render_rays`).
FieldFn = Callable[[Tensor], Mapping[str, Tensor]]

#: Suffix of the field outputs that are log-variances; ``X_logvar`` is rendered as ``u_X``.
LOGVAR_SUFFIX = "_logvar"

LOGVAR_MODES = ("logvar", "variance")


# --------------------------------------------------------------------------------------------
# Density
# --------------------------------------------------------------------------------------------


def laplace_cdf(x: Tensor, beta: Tensor | float) -> Tensor:
    """CDF of the zero-mean Laplace distribution with scale ``beta``: ``Psi_beta(x)``.

    ``Psi_beta(x) = 0.5 * exp(x / beta)`` for ``x <= 0`` and ``1 - 0.5 * exp(-x / beta)`` for
    ``x > 0``; evaluated without overflow in either branch, with the exact derivative
    ``exp(-|x| / beta) / (2 beta)`` everywhere (also at 0).

    Args:
        x: ``(...)`` values, metres.
        beta: positive scale, metres (a float or a scalar tensor, e.g. learnable).

    Returns:
        ``(...)`` values in ``[0, 1]``.
    """
    neg = 0.5 * torch.exp(x.clamp(max=0.0) / beta)
    pos = 1.0 - 0.5 * torch.exp(-x.clamp(min=0.0) / beta)
    return torch.where(x <= 0, neg, pos)


def laplace_cdf_density(sdf: Tensor, beta: Tensor | float) -> Tensor:
    """VolSDF density ``sigma = alpha * Psi_beta(-sdf)`` with ``alpha = 1 / beta``.

    Args:
        sdf: ``(...)`` signed distance in **metres**, positive in front of surfaces (free space),
            negative behind; for our normalised TSDF pass ``tsdf * truncation``
            (:func:`tsdf_density`).
        beta: positive Laplace scale, metres.

    Returns:
        ``(...)`` density, 1/metres: ``alpha / 2`` on the surface, tending to 0 in free space and
        to ``alpha`` inside.
    """
    return laplace_cdf(-sdf, beta) / beta


def tsdf_density(tsdf: Tensor, beta: Tensor | float, truncation: float) -> Tensor:
    """:func:`laplace_cdf_density` of a TSDF normalised to ``[-1, 1]`` by ``truncation`` metres."""
    return laplace_cdf_density(tsdf * truncation, beta)


class LearnableBeta(nn.Module):
    """VolSDF's learnable Laplace scale: ``beta = beta_min + softplus(raw)``.

    Args:
        init: initial ``beta``, metres (must exceed ``beta_min``).
        beta_min: lower bound of ``beta``, metres (keeps the density finite).
        learnable: ``False`` keeps ``beta`` fixed at ``init``.
    """

    def __init__(self, init: float = 0.1, beta_min: float = 1e-4, learnable: bool = True) -> None:
        super().__init__()
        if not (beta_min >= 0 and init > beta_min):
            raise ConfigError(
                f"beta: need init > beta_min >= 0, got init={init} and beta_min={beta_min}"
            )
        self.beta_min = float(beta_min)
        raw = math.log(math.expm1(init - beta_min))  # inverse softplus
        self.raw = nn.Parameter(torch.tensor(raw, dtype=torch.float32), requires_grad=learnable)

    def forward(self) -> Tensor:
        """The current ``beta``, a scalar tensor (metres)."""
        return self.beta_min + F.softplus(self.raw)

    def extra_repr(self) -> str:
        return f"beta={float(self().detach()):.4g}, beta_min={self.beta_min:g}"


# --------------------------------------------------------------------------------------------
# Compositing
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Composite:
    """The result of :func:`composite` for ``R`` rays of ``S`` samples.

    Attributes:
        weights: ``(R, S)`` ``T_i * alpha_i``, the probability that the ray ends at sample ``i``.
        transmittance: ``(R, S)`` ``T_i = exp(-sum_{j<i} sigma_j delta_j)``, before sample ``i``.
        opacity: ``(R,)`` sum of the weights (accumulated alpha), in ``[0, 1]``.
        rendered: ``{name: (R, C)}`` weighted sums of the values (not normalised by opacity:
            colour over a black background).
        depth: ``(R,)`` expected ``t`` (metres along the ray); divided by the opacity when
            ``normalize_depth``.
        depth_variance: ``(R,)`` ``sum w (t - depth)^2`` (divided by the opacity when
            ``normalize_depth``), or ``None`` when not asked for.
    """

    weights: Tensor
    transmittance: Tensor
    opacity: Tensor
    rendered: dict[str, Tensor]
    depth: Tensor
    depth_variance: Tensor | None = None


def sample_deltas(t: Tensor, far: Tensor | float | None = None, last_delta: float = 1e10) -> Tensor:
    """Interval lengths ``delta_i = t_{i+1} - t_i`` of sorted samples.

    Sample ``i`` stands for the interval ``[t_i, t_{i+1})``. The last sample's interval ends at
    ``far`` (``far - t_last``, at least 0) when ``far`` is given, so nothing beyond ``far`` is
    integrated; without ``far`` it has length ``last_delta`` (NeRF's 1e10: whatever the ray has
    left is absorbed by the last sample, an opaque far wall).

    Args:
        t: ``(R, S)`` sorted samples, metres along the ray.
        far: ``(R,)`` or scalar end of the ray, or ``None``.
        last_delta: length of the last interval without ``far``, metres.

    Returns:
        ``(R, S)`` non-negative deltas.
    """
    inner = t[:, 1:] - t[:, :-1]
    if far is None:
        last = torch.full_like(t[:, -1:], float(last_delta))
    else:
        f = torch.as_tensor(far, dtype=t.dtype, device=t.device).reshape(-1, 1)
        last = (f - t[:, -1:]).clamp(min=0.0)
    return torch.cat([inner, last], dim=-1).clamp(min=0.0)


def composite_values(weights: Tensor, values: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Weighted sums ``sum_i w_i v_i`` along each ray.

    Args:
        weights: ``(R, S)`` compositing weights.
        values: ``{name: (R, S, C)}`` per-sample values.

    Returns:
        ``{name: (R, C)}``.
    """
    out = {}
    for name, v in values.items():
        if v.shape[:2] != weights.shape or v.ndim != 3:
            raise InputError(
                f"composite: value {name!r} must be (R, S, C) = {tuple(weights.shape)} + (C,), "
                f"got {tuple(v.shape)}"
            )
        out[name] = torch.einsum("rs,rsc->rc", weights.to(v.dtype), v)
    return out


def composite_log_variance(
    weights: Tensor,
    log_variance: Tensor,
    mode: str = "logvar",
    normalize: bool = False,
    eps: float = 1e-10,
) -> Tensor:
    """Render a per-sample log-variance ``u`` along rays.

    Args:
        weights: ``(R, S)`` compositing weights.
        log_variance: ``(R, S, C)`` per-sample log-variances (usually ``C = 1``).
        mode: ``"logvar"`` (the default, as in ``DESIGN.md`` and the paper: "log-variances are
            volume-rendered along rays") composites ``u`` itself, ``sum w u``; ``"variance"``
            composites the variance and takes the log, ``log(sum w exp(u))``, which lets one
            very uncertain sample dominate.
        normalize: divide the weighted sum by the opacity (a weighted mean); otherwise rays of
            low opacity tend to ``u = 0`` (``"logvar"``) or to a tiny variance (``"variance"``).
        eps: floor of the opacity and of the variance before the log.

    Returns:
        ``(R, C)`` rendered log-variances.
    """
    if mode not in LOGVAR_MODES:
        raise ConfigError(
            f"composite_log_variance: mode must be one of {LOGVAR_MODES}, got {mode!r}"
        )
    w = weights.to(log_variance.dtype)
    if normalize:
        w = w / w.sum(dim=-1, keepdim=True).clamp(min=eps)
    if mode == "logvar":
        return torch.einsum("rs,rsc->rc", w, log_variance)
    return torch.log(torch.einsum("rs,rsc->rc", w, torch.exp(log_variance)).clamp(min=eps))


def composite(
    t: Tensor,
    density: Tensor,
    values: Mapping[str, Tensor] | None = None,
    *,
    far: Tensor | float | None = None,
    last_delta: float = 1e10,
    normalize_depth: bool = False,
    depth_variance: bool = False,
    eps: float = 1e-10,
) -> Composite:
    """Alpha compositing (the NeRF quadrature) of per-sample densities and values.

    ``alpha_i = 1 - exp(-sigma_i delta_i)``, ``T_i = exp(-sum_{j<i} sigma_j delta_j)``,
    ``w_i = T_i alpha_i``; deltas as in :func:`sample_deltas`.

    Args:
        t: ``(R, S)`` sorted samples, metres along the ray (unit directions).
        density: ``(R, S)`` non-negative density at the samples, 1/metres.
        values: ``{name: (R, S, C)}`` per-sample values to render (colour, features, ...).
        far: ``(R,)`` or scalar end of the rays: the last interval ends there (recommended);
            ``None`` uses ``last_delta``.
        last_delta: length of the last interval when ``far`` is ``None``, metres.
        normalize_depth: divide the expected depth (and its variance) by the opacity.
        depth_variance: also compute the variance of the termination distance.
        eps: floor of the opacity in the normalisation.

    Returns:
        :class:`Composite`.

    >>> t = torch.linspace(0, 1, 5)[None]
    >>> c = composite(t, torch.full_like(t, 1e3), far=1.0)
    >>> round(float(c.opacity[0]), 4), round(float(c.depth[0]), 4)
    (1.0, 0.0)
    """
    if t.ndim != 2 or density.shape != t.shape:
        raise InputError(
            f"composite: t and density must both be (R, S), got {tuple(t.shape)} and "
            f"{tuple(density.shape)}"
        )
    deltas = sample_deltas(t, far, last_delta)
    tau = density * deltas
    alpha = 1.0 - torch.exp(-tau)
    shifted = torch.cat([torch.zeros_like(tau[:, :1]), torch.cumsum(tau, dim=-1)[:, :-1]], dim=-1)
    transmittance = torch.exp(-shifted)
    weights = transmittance * alpha
    opacity = weights.sum(dim=-1)
    depth = (weights * t).sum(dim=-1)
    denom = opacity.clamp(min=eps) if normalize_depth else None
    if denom is not None:
        depth = depth / denom
    var = None
    if depth_variance:
        var = (weights * (t - depth[:, None]) ** 2).sum(dim=-1)
        if denom is not None:
            var = var / denom
    rendered = composite_values(weights, values or {})
    return Composite(weights, transmittance, opacity, rendered, depth, var)


def surface_from_sdf(t: Tensor, sdf: Tensor) -> Tensor:
    """Distance of the first front-to-back zero crossing (``sdf > 0`` to ``sdf <= 0``) per ray.

    Args:
        t: ``(R, S)`` sorted samples, metres.
        sdf: ``(R, S)`` signed distance (any positive scale, e.g. the normalised TSDF).

    Returns:
        ``(R,)`` linearly interpolated crossing distance, NaN on rays without a crossing.
    """
    s0, s1 = sdf[:, :-1], sdf[:, 1:]
    cross = (s0 > 0) & (s1 <= 0)
    if cross.shape[1] == 0:
        return torch.full_like(t[:, 0], float("nan"))
    idx = cross.to(torch.uint8).argmax(dim=-1, keepdim=True)  # the first crossing
    a0, a1 = s0.gather(1, idx), s1.gather(1, idx)
    t0, t1 = t[:, :-1].gather(1, idx), t[:, 1:].gather(1, idx)
    frac = (a0 / (a0 - a1).clamp(min=1e-12)).clamp(0.0, 1.0)
    hit = t0 + frac * (t1 - t0)
    return torch.where(cross.any(dim=-1, keepdim=True), hit, torch.nan)[:, 0]


#: :func:`surface_estimate`: a ray whose coarse samples straddle no zero crossing but come
#: nearer a surface than this (normalised TSDF) is taken to pass one near its nearest sample.
NEAR_SURFACE_TSDF = 0.9


def surface_estimate(t: Tensor, tsdf: Tensor, truncation: float) -> Tensor:
    """Where to put a ray's surface samples, from coarse samples ``t`` ``(R, S)`` of the
    normalised ``tsdf`` ``(R, S)``: the first zero crossing (:func:`surface_from_sdf`); on rays
    without one whose smallest sample lies inside the band (below :data:`NEAR_SURFACE_TSDF`),
    that sample's distance plus the distance its TSDF puts the surface away (``tsdf *
    truncation``, exact for a ray along the surface normal); NaN elsewhere.

    The coarse samples (64 over 6 m: 9 cm apart) can step over the whole negative part of a thin
    band (4 cm voxels: a 12 cm truncation; a wall at the grid's edge has no voxels behind it),
    and a ray that finds no crossing gets its fine samples spread over the whole ray: measured
    on a synthetic test room seen face-on at 1.6 m (``bench/train_quality.py`` scene 5, 4 cm), a
    dark disc and rings in the render, 11 % of the pixels below half opacity.
    """
    surf = surface_from_sdf(t, tsdf)
    lost = ~torch.isfinite(surf)
    if not bool(lost.any()):
        return surf
    low, at = tsdf.min(dim=-1)
    near = t.gather(1, at[:, None])[:, 0] + low.clamp(min=0.0) * truncation
    return torch.where(lost & (low < NEAR_SURFACE_TSDF), near, surf)


#: A sample counts as observed where at least this share of the trilinear weight of its value
#: lies on observed voxels (:func:`seen_front_tsdf`). Measured on held-out views of the real
#: scans (8 cm kitchen and teddy): at 1 (every voxel observed) real surfaces at the edges of
#: what was observed are dropped (the kitchen's depth L1 4 mm worse), at 0.5 the teddy's depth
#: gap to the mesh closes by a third only (at 0.75: all of it).
SUPPORT_LEVEL = 0.75


def observed_interpolation(filled: Tensor, observed: Tensor) -> Tensor:
    """The trilinear interpolation of the observed voxels' values alone, from that of a volume
    filled with +1 where unobserved (``filled``) and that of the observed mask (``observed``):
    the fill contributes ``1 - observed``, so the observed voxels' normalised share is
    ``(filled - 1 + observed) / observed``; +1 where ``observed < SUPPORT_LEVEL``. (The fill's
    own interpolation crosses zero between an unobserved voxel and a negative observed one: the
    edge of the band behind a surface.)"""
    support = observed >= SUPPORT_LEVEL
    share = (filled - 1.0 + observed) / observed.clamp(min=SUPPORT_LEVEL)
    return torch.where(support, share, torch.ones_like(filled))


def seen_front_tsdf(tsdf: Tensor, observed: Tensor) -> Tensor:
    """The TSDF along rays with only the surfaces a ray reaches through observed free space.

    The rule of :func:`uniffield.geometry.mesh.extract_mesh` (a face only where the sign changes
    between two observed voxels) and of Open3D's TSDF ray casting: a surface is drawn where the
    observed voxels' TSDF crosses from positive to negative between two samples that are both
    observed (``observed >= SUPPORT_LEVEL``; the others are +1). Before each ray's first such
    crossing, samples that are negative or not observed become +1 (free), and so does the
    rising TSDF right after them (the ramp out of a band's back face): a ray that meets the
    negative band behind a surface seen from elsewhere (entering it through unobserved space,
    at a silhouette or from inside the grid) passes on to the surface behind, instead of
    drawing the band's edge as a wall. From the crossing on, the TSDF is kept (+1 where not
    observed).

    Args:
        tsdf: ``(R, S)`` the TSDF of the observed voxels at sorted samples along each ray
            (:func:`observed_interpolation`, or a decoded TSDF).
        observed: ``(R, S)`` the observed mask at the samples, interpolated trilinearly (1 where
            every voxel a value comes from was observed).

    Returns:
        ``(R, S)``, the same dtype as ``tsdf``.
    """
    if tsdf.shape != observed.shape or tsdf.ndim != 2:
        raise InputError(
            f"seen_front_tsdf: tsdf and observed must both be (R, S), got {tuple(tsdf.shape)} "
            f"and {tuple(observed.shape)}"
        )
    s = tsdf.shape[1]
    support = observed >= SUPPORT_LEVEL
    c = torch.where(support, tsdf, torch.ones_like(tsdf))
    if s < 2:
        return torch.where(c > 0, c, torch.ones_like(c))
    valid = (c[:, :-1] > 0) & (c[:, 1:] <= 0) & support[:, :-1] & support[:, 1:]
    has = valid.any(dim=1)
    first = torch.where(has, valid.to(torch.uint8).argmax(dim=1), s - 1)
    cols = torch.arange(s, device=tsdf.device)
    before = cols[None, :] <= first[:, None]
    drop = before & ((c <= 0) | ~support)
    # the ramp out of a dropped band (the TSDF rising behind its back face) goes with it: a
    # surface the ray leaves, not one it meets
    rising = torch.zeros_like(drop)
    rising[:, 1:] = c[:, 1:] >= c[:, :-1]
    breaks = ~(drop | rising)
    # a sample is in a ramp when a drop came after the last break: the drops counted up to it
    # exceed those counted up to the last break (the counts never fall, so a running maximum
    # of the counts at the breaks is the count at the last one)
    drops = drop.to(torch.int32).cumsum(dim=1, dtype=torch.int32)
    at_break = torch.where(breaks, drops, torch.zeros_like(drops)).cummax(dim=1).values
    drop |= before & (drops > at_break)
    return torch.where(drop, torch.ones_like(c), c)


# --------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------


def image_maps(parts: Mapping[str, list[Tensor]], camera: Camera) -> dict[str, np.ndarray]:
    """Per-ray outputs of a whole image, rendered in chunks (``name -> [(R_i, C) ...]`` in pixel
    order), as ``(H, W)`` maps for scalars (``u_*``, depth, opacity) and ``(H, W, C)`` otherwise
    (``feature`` always keeps its channel axis); one part is used as it is (no copy when it
    is a float32 CPU tensor)."""
    h, w = camera.height, camera.width
    maps = {}
    for k, vs in parts.items():
        vs = list(vs)
        v = (vs[0] if len(vs) == 1 else torch.cat(vs, dim=0)).float().cpu()
        if v.ndim == 2 and (k.startswith("u_") or (v.shape[1] == 1 and k != "feature")):
            v = v[:, 0]
        maps[k] = v.reshape(h, w, *v.shape[1:]).numpy()
    return maps


def _per_ray(x: Tensor | float, r: int, like: Tensor) -> Tensor:
    """``x`` (scalar or ``(R,)``) as an ``(R,)`` tensor of ``like``'s dtype and device."""
    v = torch.as_tensor(x, dtype=like.dtype, device=like.device).reshape(-1)
    if v.numel() not in (1, r):
        raise InputError(f"volsdf: near/far must be a scalar or ({r},), got {tuple(v.shape)}")
    return v.expand(r)


def _evaluate(
    field_fn: FieldFn, origins: Tensor, directions: Tensor, t: Tensor
) -> dict[str, Tensor]:
    """The field at the samples ``o + t d``: ``{name: (R, S, C)}``, plus ``points`` (R, S, 3)."""
    r, s = t.shape
    points = origins[:, None, :] + t[..., None] * directions[:, None, :]
    raw = field_fn(points.reshape(-1, 3))
    if "tsdf" not in raw:
        raise InputError(
            f"volsdf: the field function must return 'tsdf' (M, 1); it returned {sorted(raw)}"
        )
    out = {}
    for name, v in raw.items():
        if v.shape[0] != r * s or v.ndim > 2:
            raise InputError(
                f"volsdf: field output {name!r} must be (M, C) with M = {r * s} points, got "
                f"{tuple(v.shape)}"
            )
        out[name] = v.reshape(r, s, -1)
    out["points"] = points
    return out


def _admitted(out: Mapping[str, Tensor]) -> Tensor:
    """``out["tsdf"]`` ``(R, S, 1)`` under :func:`seen_front_tsdf` where the field function also
    returned ``observed``; as it is otherwise."""
    if "observed" not in out:
        return out["tsdf"]
    return seen_front_tsdf(out["tsdf"][..., 0], out["observed"][..., 0].to(out["tsdf"]))[..., None]


class VolSDFRenderer(nn.Module):
    """Renderer ``volsdf``: VolSDF volume rendering of a field, with a learnable ``beta``.

    Samples per ray: ``n_stratified`` stratified samples over ``[near, far]`` plus
    ``n_surface`` samples around the surface (Gaussian, std ``surface_sigma``). The surface
    distance comes from ``surface_t`` (e.g. the input depth) or, without it, from the first
    zero crossing of the TSDF at the stratified samples (rays without one get stratified
    samples instead).

    Args:
        beta_init: initial Laplace scale ``beta``, metres.
        beta_min: lower bound of ``beta``, metres.
        learn_beta: train ``beta`` (it is this module's only parameter).
        n_stratified: stratified samples per ray.
        n_surface: surface samples per ray (0 for none).
        surface_sigma: std of the surface samples, metres.
        near: default start of the rays, metres along the ray.
        far: default end of the rays, metres.
        chunk: rays per batch in :meth:`render` (bounds memory: ``chunk * (n_stratified +
            n_surface)`` field evaluations at a time).
        logvar_mode: how log-variances are rendered, see :func:`composite_log_variance`
            (``"logvar"``, the default, follows ``DESIGN.md``).
        normalize_depth: divide the rendered depth by the opacity.
    """

    def __init__(
        self,
        beta_init: float = 0.1,
        beta_min: float = 1e-4,
        learn_beta: bool = True,
        n_stratified: int = 64,
        n_surface: int = 32,
        surface_sigma: float = 0.05,
        near: float = 0.05,
        far: float = 8.0,
        chunk: int = 4096,
        logvar_mode: str = "logvar",
        normalize_depth: bool = False,
    ) -> None:
        super().__init__()
        if n_stratified < 2:
            raise ConfigError(f"renderer.n_stratified must be >= 2, got {n_stratified}")
        if n_surface < 0 or surface_sigma <= 0:
            raise ConfigError(
                f"renderer: need n_surface >= 0 and surface_sigma > 0, got {n_surface} and "
                f"{surface_sigma}"
            )
        if not 0 <= near < far:
            raise ConfigError(f"renderer: need 0 <= near < far, got near={near}, far={far}")
        if chunk < 1:
            raise ConfigError(f"renderer.chunk must be >= 1, got {chunk}")
        if logvar_mode not in LOGVAR_MODES:
            raise ConfigError(
                f"renderer.logvar_mode must be one of {LOGVAR_MODES}, got {logvar_mode!r}"
            )
        self.beta_module = LearnableBeta(beta_init, beta_min, learn_beta)
        self.n_stratified = int(n_stratified)
        self.n_surface = int(n_surface)
        self.surface_sigma = float(surface_sigma)
        self.near = float(near)
        self.far = float(far)
        self.chunk = int(chunk)
        self.logvar_mode = logvar_mode
        self.normalize_depth = bool(normalize_depth)

    @property
    def beta(self) -> Tensor:
        """The current Laplace scale, a scalar tensor (metres)."""
        return self.beta_module()

    def render_rays(
        self,
        field_fn: FieldFn,
        origins: Tensor,
        directions: Tensor,
        near: Tensor | float | None = None,
        far: Tensor | float | None = None,
        surface_t: Tensor | None = None,
        *,
        truncation: float,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """Volume-render ``R`` rays of a field.

        Args:
            field_fn: maps ``(M, 3)`` world points to a dict of ``(M, C)`` tensors: ``tsdf``
                ``(M, 1)`` in ``[-1, 1]`` (required), and optionally ``tsdf_logvar`` (M, 1),
                ``rgb`` (M, 3), ``rgb_logvar`` (M, 1), ``feature`` (M, C), ``feature_logvar``
                (M, 1) or any other outputs. Every ``X_logvar`` is rendered as ``u_X`` with
                :func:`composite_log_variance`; every other output but ``tsdf`` is composited
                as a value under its own name, but ``observed`` (M, 1): where the function
                returns it (the observed mask at the points, trilinear), the TSDF is drawn
                under :func:`seen_front_tsdf` (only surfaces reached through observed space;
                +1 where ``observed < SUPPORT_LEVEL``).
            origins: ``(R, 3)`` ray origins, metres.
            directions: ``(R, 3)`` unit directions.
            near: ``(R,)`` or scalar start of the rays; ``None`` uses ``self.near``.
            far: ``(R,)`` or scalar end; ``None`` uses ``self.far``.
            surface_t: ``(R,)`` surface distance along each ray (e.g. ``depth / z_scale``);
                non-finite or 0 where unknown. ``None``: found from the stratified samples.
            truncation: the TSDF's truncation distance, metres (``sdf = tsdf * truncation``).
            generator: a generator for random (training) samples; ``None`` gives deterministic
                samples (stratified midpoints, Gaussian quantiles).

        Returns:
            Per ray: ``rgb`` (R, 3), ``feature`` (R, C) and any other composited outputs;
            ``u_rgb``, ``u_feature``, ``u_tsdf`` (R, 1) rendered log-variances (where the field
            gives them); ``depth`` (R,) expected distance along the ray (metres; z-depth is
            ``depth * z_scale``), ``depth_variance`` (R,), ``opacity`` (R,); per sample:
            ``weights`` (R, S), ``t`` (R, S), ``points`` (R, S, 3), ``sample_tsdf`` (R, S) and,
            when given, ``sample_tsdf_logvar`` (R, S) (for the TSDF loss at ray samples).
        """
        if origins.ndim != 2 or origins.shape[1] != 3 or directions.shape != origins.shape:
            raise InputError(
                "volsdf: origins and directions must both be (R, 3), got "
                f"{tuple(origins.shape)} and {tuple(directions.shape)}"
            )
        r = origins.shape[0]
        lo = _per_ray(self.near if near is None else near, r, origins)
        hi = _per_ray(self.far if far is None else far, r, origins)
        t = stratified_samples(lo, hi, self.n_stratified, generator)
        if self.n_surface > 0 and surface_t is not None:
            ts = surface_samples(
                surface_t.to(t).reshape(-1), self.n_surface, self.surface_sigma, lo, hi, generator
            )
            t = merge_samples(t, ts)
            out = _evaluate(field_fn, origins, directions, t)
        elif self.n_surface > 0:
            coarse = _evaluate(field_fn, origins, directions, t)
            surf = surface_estimate(t, _admitted(coarse)[..., 0].detach(), truncation)
            ts = surface_samples(surf, self.n_surface, self.surface_sigma, lo, hi, generator)
            fine = _evaluate(field_fn, origins, directions, ts)
            t, order = torch.sort(torch.cat([t, ts], dim=-1), dim=-1)
            out = {}
            for name, v in coarse.items():
                both = torch.cat([v, fine[name]], dim=1)
                out[name] = both.gather(1, order[..., None].expand(-1, -1, both.shape[-1]))
        else:
            out = _evaluate(field_fn, origins, directions, t)
        if "observed" in out:
            out["tsdf"] = _admitted(out)
            del out["observed"]

        beta = self.beta.to(t)
        density = tsdf_density(out["tsdf"][..., 0].to(t.dtype), beta, truncation)
        values = {
            k: v
            for k, v in out.items()
            if k not in ("tsdf", "points") and not k.endswith(LOGVAR_SUFFIX)
        }
        comp = composite(
            t,
            density,
            values,
            far=hi,
            normalize_depth=self.normalize_depth,
            depth_variance=True,
        )
        assert comp.depth_variance is not None  # asked for above
        result: dict[str, Tensor] = dict(comp.rendered)
        for k, v in out.items():
            if k.endswith(LOGVAR_SUFFIX):
                base = k[: -len(LOGVAR_SUFFIX)]
                result[f"u_{base}"] = composite_log_variance(comp.weights, v, self.logvar_mode)
        result.update(
            depth=comp.depth,
            depth_variance=comp.depth_variance,
            opacity=comp.opacity,
            weights=comp.weights,
            t=t,
            points=out["points"],
            sample_tsdf=out["tsdf"][..., 0],
        )
        if "tsdf_logvar" in out:
            result["sample_tsdf_logvar"] = out["tsdf_logvar"][..., 0]
        return result

    #: Per-sample outputs of :meth:`render_rays` that :meth:`render` leaves out of its maps.
    PER_SAMPLE = ("weights", "t", "points", "sample_tsdf", "sample_tsdf_logvar")

    def render(self, source: Any, camera: Camera) -> dict[str, np.ndarray]:
        """Render a field at a camera (the :class:`~uniffield.interfaces.Renderer` protocol).

        Args:
            source: anything with a ``field_fn`` (see :meth:`render_rays`) and a ``truncation``
                attribute (metres), e.g. a ``FeatureField``.
            camera: the camera; one ray per pixel centre, in chunks of ``self.chunk`` rays,
                without gradients and with deterministic samples.

        Returns:
            ``(H, W, ...)`` float32 maps: ``depth`` (H, W) z-depth in metres (along the optical
            axis, like the mesh renderer), ``opacity`` (H, W), ``depth_variance`` (H, W) of the
            distance along the ray, ``rgb`` (H, W, 3), ``feature`` (H, W, C) and other
            composited outputs, and ``u_*`` (H, W) rendered log-variances.
        """
        field_fn = getattr(source, "field_fn", None)
        truncation = getattr(source, "truncation", None)
        if field_fn is None or truncation is None:
            raise InputError(
                f"renderer=volsdf renders a source with 'field_fn' and 'truncation' attributes "
                f"(a FeatureField); got a {type(source).__name__}"
            )
        device = self.beta_module.raw.device
        rays = camera_rays_torch(camera, device=device)
        parts: dict[str, list[Tensor]] = {}
        with torch.no_grad():
            for start in range(0, rays.origins.shape[0], self.chunk):
                sl = slice(start, start + self.chunk)
                out = self.render_rays(
                    field_fn, rays.origins[sl], rays.directions[sl], truncation=float(truncation)
                )
                out["depth"] = out["depth"] * rays.z_scale[sl]
                for k, v in out.items():
                    if k not in self.PER_SAMPLE:
                        parts.setdefault(k, []).append(v)
        return image_maps(parts, camera)
