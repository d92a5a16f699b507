"""The cheap pass of the fast renderer: march the decoded-TSDF cache along the rays.

A stage of :mod:`uniffield.rendering.fast`: clip each ray to the box of the voxel centres and
``[near, far]`` (:func:`_box_clip`), then sample the cached TSDF trilinearly in fixed steps, in
blocks, until the ray's first zero crossing (:func:`_march`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from uniffield.networks.sampling import grid_sample_points
from uniffield.rendering.volsdf import SUPPORT_LEVEL, observed_interpolation, seen_front_tsdf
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


def _march(
    cache: Tensor,
    grid: VoxelGrid,
    origins: Tensor,
    directions: Tensor,
    t_in: Tensor,
    t_out: Tensor,
    step: float,
    block: int,
    observed: Tensor | None = None,
) -> tuple[Tensor, Tensor, int]:
    """Sample the cached TSDF at ``t_in + i * step`` (the last sample at ``t_out``).

    Marches in blocks of ``block`` steps and stops a ray at its first zero crossing (rays without
    one march to their end, for the dips and their tails); samples past a ray's end or after its
    stop are +1. With ``observed`` (the ``(X, Y, Z)`` bool mask of the voxels the cache's values
    were observed at; the cache +1 elsewhere), the mask is sampled with the cache, the TSDF is
    that of the observed voxels (:func:`~uniffield.rendering.volsdf.observed_interpolation`),
    a crossing counts only between two observed samples, and the TSDF is returned under
    :func:`~uniffield.rendering.volsdf.seen_front_tsdf`. The cache is sampled trilinearly at
    voxel coordinates ``(p - lower) / voxel - 0.5`` (centres at integers), clamped to the
    border: :func:`~uniffield.networks.sampling.sample_volume`'s convention without its inside
    test (the march stays inside); the points are built in ``grid_sample``'s axis order
    ``(z, y, x)`` from the start (the same values as reversing them after).

    Returns:
        ``t`` ``(R, N)`` sorted (clamped to ``t_out``), ``tsdf`` ``(R, N)`` and the number of
        columns the march wrote (every later ``tsdf`` is +1).
    """
    r = origins.shape[0]
    dev, dt = origins.device, origins.dtype
    n_i = torch.ceil((t_out - t_in) / step).long() + 1  # samples per ray (1 for a miss)
    n_i = torch.where(t_out > t_in, n_i.clamp(min=2), torch.ones_like(n_i))
    n_max = int(n_i.max()) if r else 1
    steps = torch.arange(n_max, device=dev, dtype=dt)
    t = torch.minimum(t_in[:, None] + steps * step, t_out[:, None])
    t.scatter_(1, (n_i - 1)[:, None], t_out[:, None])
    c = torch.ones(r, n_max, device=dev, dtype=dt)
    vol = cache.to(device=dev, dtype=dt)[None, None]
    o = mask = None
    if observed is not None:
        # the observed mask is read only where the cache is below +1 (near a surface or a band)
        # and at the sample before such a run: elsewhere the observed voxels' own TSDF is +1
        # whatever the mask is, and no crossing can start there
        o = torch.ones(r, n_max, device=dev, dtype=dt)
        mask = observed.to(device=dev, dtype=dt)[None, None]
    # grid_sample's normalised coordinates (align_corners: -1 and 1 the end centres), (z, y, x)
    lower = torch.as_tensor(grid.lower, dtype=dt, device=dev).flip(0)
    dims = torch.tensor(vol.shape[2:], dtype=dt, device=dev).flip(0)
    scale = torch.where(dims > 1, 2.0 / (dims - 1).clamp(min=1), torch.zeros_like(dims))
    shift = (dims > 1).to(dt)
    o_zyx, d_zyx = origins.flip(-1), directions.flip(-1)
    rows = torch.nonzero(n_i > 1)[:, 0]
    written = 0
    for start in range(0, n_max, block):
        if rows.numel() == 0:
            break
        stop = min(start + block, n_max)
        written = stop
        first = max(start - 1, 0)
        tb = t[:, first:stop].index_select(0, rows)
        g = tb[..., None] * d_zyx.index_select(0, rows)[:, None, :]
        g.add_(o_zyx.index_select(0, rows)[:, None, :]).sub_(lower).div_(grid.voxel_size)
        g = g.sub_(0.5).mul_(scale).sub_(shift)
        lead = start - first  # 1: the block's first column is the previous block's last
        vals = grid_sample_points(vol, g[:, lead:].reshape(-1, 3), "bilinear", "border", True)
        vals = vals.view(len(rows), -1)
        n_rows = n_i.index_select(0, rows)
        cols = torch.arange(start, stop, device=dev)
        past = cols[None, :] >= n_rows[:, None]
        vals.masked_fill_(past, 1.0)
        c[:, start:stop].index_copy_(0, rows, vals)
        # stop the rays whose first crossing is now known
        if start > 0:
            vals = torch.cat([c[:, start - 1].index_select(0, rows)[:, None], vals], dim=1)
        if o is not None and mask is not None:
            need = vals < 1.0
            need[:, :-1] |= need[:, 1:].clone()
            if lead:  # the previous block's last column: read there already when it was below 1
                need[:, 0] &= vals[:, 0] >= 1.0
            obs = torch.ones_like(vals)
            if bool(need.any()):
                at = g[need]
                obs[need] = grid_sample_points(mask, at, "bilinear", "border", True)[:, 0]
            if lead:
                done = ~need[:, 0]
                obs[:, 0] = torch.where(done, o[:, start - 1].index_select(0, rows), obs[:, 0])
            obs[:, lead:].masked_fill_(past, 1.0)
            o[:, first:stop].index_copy_(0, rows, obs)
            seen = obs >= SUPPORT_LEVEL
            vals = observed_interpolation(vals, obs)
        cross = (vals[:, :-1] > 0) & (vals[:, 1:] <= 0)
        if o is not None:
            cross &= seen[:, :-1] & seen[:, 1:]
        found = cross.any(dim=1)
        rows = rows[~found & (stop < n_rows)]
    if o is not None and written:
        # only rays that touch unobserved voxels or start inside a band change
        touch = torch.nonzero((o[:, :written] < 1.0).any(dim=1) | (c[:, 0] <= 0))[:, 0]
        if touch.numel():
            cc, oo = c[touch, :written], o[touch, :written]
            c[touch, :written] = seen_front_tsdf(observed_interpolation(cc, oo), oo)
    return t, c, written
