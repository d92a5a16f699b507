"""The sample window of the fast renderer: each ray's surface and the window around it.

A stage of :mod:`uniffield.rendering.fast`: from the cheap pass's march, the surface of each ray
(its first crossing, a dip before it, or its lowest cached TSDF) and the window ``[t_a, t_b]``
where the heavy pass puts its samples (:func:`_window`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

#: Slope of the cached TSDF along a ray (metres of SDF per metre of ray) is clamped into this
#: range when it sizes the window behind the surface (grazing rays get at most 4x wider windows).
SLOPE_RANGE = (0.25, 1.0)
#: Window samples sit at ``surface + sign(x) |x|^WINDOW_POWER * (front or back)`` for ``n_samples``
#: evenly spaced ``x`` in ``[-1, 1]``: denser near the surface, where the weights peak.
WINDOW_POWER = 2.0
#: The sample window's smallest (front, back) half-widths, voxels (see
#: :func:`effective_window`).
MIN_WINDOW_VOXELS = (1.0, 0.8)
#: The window starts where the cached TSDF drops below at most this level.
MAX_FRONT_LEVEL = 0.9


def effective_window(
    window: tuple[float, float], beta: float, voxel_size: float
) -> tuple[float, float]:
    """The window's ``(front, back)`` half-widths in betas: ``window``, widened to at least
    :data:`MIN_WINDOW_VOXELS` voxels (the cached TSDF's crossing can be a fraction of a voxel off
    the decoded field's, so a window of a few betas misses the surface when beta is small)."""
    return (
        max(float(window[0]), MIN_WINDOW_VOXELS[0] * voxel_size / beta),
        max(float(window[1]), MIN_WINDOW_VOXELS[1] * voxel_size / beta),
    )


def _first(mask: Tensor) -> tuple[Tensor, Tensor]:
    """Index of the first ``True`` per row, and whether there is one."""
    if mask.shape[1] == 0:
        z = torch.zeros(mask.shape[0], dtype=torch.long, device=mask.device)
        return z, torch.zeros_like(z, dtype=torch.bool)
    return mask.to(torch.uint8).argmax(dim=1), mask.any(dim=1)


def _gather(x: Tensor, idx: Tensor) -> Tensor:
    return x.gather(1, idx.clamp(0, x.shape[1] - 1)[:, None])[:, 0]


def _crossing_at(t: Tensor, c: Tensor, k: Tensor, has: Tensor) -> Tensor:
    """:func:`~uniffield.rendering.volsdf.surface_from_sdf` (the same values) from the first
    crossing's sample ``k`` ``(R,)`` and whether there is one, found once for the window."""
    if c.shape[1] < 2:
        return torch.full_like(t[:, 0], float("nan"))
    i = k[:, None]
    a0, a1 = c.gather(1, i), c.gather(1, i + 1)
    t0, t1 = t.gather(1, i), t.gather(1, i + 1)
    frac = (a0 / (a0 - a1).clamp(min=1e-12)).clamp(0.0, 1.0)
    hit = t0 + frac * (t1 - t0)
    return torch.where(has[:, None], hit, torch.nan)[:, 0]


def _local_minima(c: Tensor, below: float) -> Tensor:
    """``(R, N)`` bool: the samples of ``c`` ``(R, N)`` (``N >= 1``) below ``below`` that are no
    higher than the one before and lower than the one after (+1 outside the row)."""
    out = c < below
    out[:, 1:] &= c[:, 1:] <= c[:, :-1]
    out[:, :1] &= c[:, :1] <= 1.0
    out[:, :-1] &= c[:, :-1] < c[:, 1:]
    out[:, -1:] &= c[:, -1:] < 1.0
    return out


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
    crossing = (c[:, :-1] > 0) & (c[:, 1:] <= 0)
    k, has_cross = _first(crossing)
    surf = _crossing_at(t, c, k, has_cross)
    if dip_level is not None and n >= 2:
        j, has_dip = _first(_local_minima(c, dip_level))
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
