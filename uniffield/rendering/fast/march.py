"""The cheap pass of the fast renderer: march the decoded-TSDF cache along the rays.

A stage of :mod:`uniffield.rendering.fast`: clip each ray to the box of the voxel centres and
``[near, far]`` (:func:`_box_clip`), then sample the cached TSDF trilinearly in fixed steps, in
blocks, until the ray's first zero crossing (:func:`_march`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from uniffield.networks.sampling import grid_sample_points
from uniffield.types import VoxelGrid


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
    g = (idx * scale - (dims > 1).to(idx.dtype)).flip(-1)
    return grid_sample_points(vol, g, "bilinear", "border", align_corners=True).reshape(-1)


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
