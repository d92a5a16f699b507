"""The passes and entry points of the fast renderer: heavy samples, compositing, images.

The last stage of :mod:`uniffield.rendering.fast`: :func:`render_rays_surface_guided` runs the
cheap pass (:mod:`~uniffield.rendering.fast.march`, :mod:`~uniffield.rendering.fast.window`), then
the heavy pass (:func:`_heavy_pass`: the heads at the window's and the free space's samples, the
optical depths of :mod:`~uniffield.rendering.fast.optical_depth`, VolSDF compositing);
:func:`render_surface_guided` renders a camera image in chunks of rays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import ConfigError, InputError
from uniffield.rendering.fast.field import SplitField
from uniffield.rendering.fast.march import _box_clip, _march
from uniffield.rendering.fast.optical_depth import (
    _chain_optical_depth,
    _curve_masses,
    _exponential_centroid,
    _interp_rows,
    _optical_depth_curve,
)
from uniffield.rendering.fast.window import WINDOW_POWER, _Window, _window, effective_window
from uniffield.rendering.rays import camera_rays_torch
from uniffield.rendering.volsdf import (
    LOGVAR_MODES,
    LOGVAR_SUFFIX,
    composite,
    composite_values,
    image_maps,
    laplace_cdf_density,
)
from uniffield.types import Camera

__all__ = ["MODES", "render_rays_surface_guided", "render_surface_guided"]

#: Decoding modes of :func:`render_surface_guided`.
MODES = ("per_sample", "composite_then_decode")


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
    window: tuple[float, float] = (7.0, 6.0),
    step: float = 0.5,
    block: int = 24,
    dip_level: float | None | str = "auto",
    logvar_mode: str = "logvar",
    normalize_depth: bool = False,
) -> dict[str, Tensor]:
    """Surface-guided VolSDF rendering of ``R`` rays (see :mod:`uniffield.rendering.fast`).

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
            background; see :mod:`uniffield.rendering.fast`).
        window: ``(front, back)`` half-widths of the window in betas, at least
            :data:`~uniffield.rendering.fast.window.MIN_WINDOW_VOXELS` voxels (see
            :mod:`uniffield.rendering.fast`).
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
    vs = field.grid.voxel_size
    step_m = step * vs
    vol = field.tsdf_volume
    t, c, written = _march(
        vol, field.grid, origins, directions, t_in, t_out, step_m, block, field.observed
    )
    # past the columns the march wrote every cached TSDF is +1: the window reads the rest only
    w = _window_width(t.shape[1], written)
    win = _window(t[:, :w], c[:, :w], lo, hi, t_in, b, trunc, effective_window(window, b, vs), dip)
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


def _window_width(n: int, written: int) -> int:
    """The columns of an ``n``-column march that :func:`_window` needs when the march wrote the
    first ``written`` (the rest +1): those and one more. Its results are the same on them as on
    all ``n``: no crossing, dip or minimum below the front level lies in a run of +1s at the
    end, and it reads at most one column past a candidate."""
    return min(n, written + 1)


def _free_width(t: Tensor, t_a: Tensor) -> int:
    """The columns of the march ``t`` ``(R, N)`` (sorted rows) that the free space ``[near,
    t_a]`` reads: up to the first sample at or past ``t_a`` on every row (all ``N`` when a row
    ends before its ``t_a``)."""
    n = t.shape[1]
    if t.shape[0] == 0:
        return n
    need = torch.searchsorted(t, t_a[:, None].contiguous())
    return min(n, int(need.max()) + 1)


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

        def sel(x: Tensor) -> Tensor:
            return x.index_select(0, rows)

        win = _Window(sel(w.surface), sel(w.t_a), sel(w.t_b), sel(w.has), sel(w.dip))
        return _Cheap(sel(self.t), sel(self.c), sel(self.t_in), sel(self.t_out), win)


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
    tau_w = _chain_optical_depth(sdf, tw[:, 1:] - tw[:, :-1], b)
    tau_w = torch.where(win.has[:, None], tau_w, torch.zeros_like(tau_w))
    # the tail [last sample, far]: behind a crossing, the last sample's density (inside the
    # surface, whatever is left is absorbed, as in the reference); behind a dip the ray goes on
    # through free space: the cheap pass's optical depth
    tail_len = (hi - tw[:, -1]).clamp(min=0.0)
    tail_sigma = laplace_cdf_density(sdf[:, -1], b)
    tail = torch.where(win.has & ~win.dip, tail_len * tail_sigma, torch.zeros_like(tail_len))
    # behind a dip: the cheap pass's optical depth curve over the whole ray (its dip rows only)
    dips = torch.nonzero(win.dip)[:, 0]
    if dips.numel():

        def at_dips(x: Tensor) -> Tensor:
            return x.index_select(0, dips)

        curve_dip = _optical_depth_curve(
            at_dips(t),
            at_dips(c),
            at_dips(lo),
            at_dips(hi),
            at_dips(t_in),
            at_dips(t_out),
            b,
            trunc,
        )
        m_dip, t_dip, tau_dip = _curve_masses(*curve_dip, at_dips(tw[:, -1]), at_dips(hi))
        tail = tail.index_copy(0, dips, tau_dip)

    starts = [tw[:, :-1], tw[:, -1:]]
    taus = [tau_w, tail[:, None]]
    free_vals: dict[str, Tensor] = {}
    if n_free > 0:
        # free space [near, t_a]: n_free segments of equal cached mass, each sampled at its
        # mass median (the optical depth from the cheap pass, the values from heavy samples)
        # the curve up to t_a only (the columns past it hold no free-space mass)
        width = _free_width(t, win.t_a)
        end = t_out if width == t.shape[1] else t[:, width - 1]
        kt, kc = _optical_depth_curve(t[:, :width], c[:, :width], lo, hi, t_in, end, b, trunc)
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
    if n_free > 0:
        m_free, t_free, _ = _curve_masses(kt, kc, lo, win.t_a)
        w_parts.append(m_free)
        t_parts.append(t_free)
    w_depth = torch.cat(w_parts, dim=1)
    t_depth = torch.cat(t_parts, dim=1)
    depth = (w_depth * t_depth).sum(dim=-1)
    if dips.numel():
        # the dip rows' tails, entered at the transmittance at the start of the tail
        w_dip = comp.transmittance.index_select(0, dips)[:, -1:] * m_dip
        depth = depth.index_add(0, dips, (w_dip * t_dip).sum(dim=-1))
    eps = 1e-10
    if normalize_depth:
        depth = depth / opacity.clamp(min=eps)
    var = (w_depth * (t_depth - depth[:, None]) ** 2).sum(dim=-1)
    if dips.numel():
        d_dip = depth.index_select(0, dips)[:, None]
        var = var.index_add(0, dips, (w_dip * (t_dip - d_dip) ** 2).sum(dim=-1))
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
    window: tuple[float, float] = (7.0, 6.0),
    step: float = 0.5,
    dip_level: float | None | str = "auto",
    chunk: int = 4096,
    logvar_mode: str | None = None,
    normalize_depth: bool | None = None,
    surface_depth: bool = False,
) -> dict[str, np.ndarray]:
    """Render a :class:`SplitField` at a camera, surface-guided (:mod:`uniffield.rendering.fast`).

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
            without a surface are background; see :mod:`uniffield.rendering.fast`).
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
    n = rays.origins.shape[0]
    # each chunk's outputs go straight into the image's (a 640x480 feature map is 470 MB: no
    # list of chunks concatenated at the end)
    maps: dict[str, Tensor] = {}
    with torch.no_grad():
        for start in range(0, n, chunk):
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
            if start == 0:
                maps = {k: v.new_empty((n, *v.shape[1:])) for k, v in out.items()}
            if out.keys() != maps.keys():
                raise InputError(
                    f"render_surface_guided: the field's outputs changed between chunks: "
                    f"{sorted(maps)} then {sorted(out)}"
                )
            for k, v in out.items():
                maps[k][sl] = v
    return image_maps({k: [v] for k, v in maps.items()}, camera)
