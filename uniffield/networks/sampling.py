"""Trilinear sampling of ``(B, C, X, Y, Z)`` volumes at continuous voxel coordinates.

Voxel centres are at integer coordinates: voxel ``(i, j, k)`` is the point ``(i, j, k)``, and a
world point ``p`` has voxel coordinates ``(p - origin) / voxel_size - 0.5`` (``VoxelGrid.origin``
is the corner of voxel 0). :func:`sample_volume` wraps ``torch.nn.functional.grid_sample`` with
``align_corners=True``; the axis order is the usual trap: ``grid_sample`` reads a
``(B, C, D, H, W)`` input with grid coordinates ordered ``(x -> W, y -> H, z -> D)``, so our
``(X, Y, Z)`` tensor axes (``D = X``, ``H = Y``, ``W = Z``) need the coordinates reversed.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from uniffield.errors import InputError


class VolumeSample(NamedTuple):
    """Values sampled from a volume, and where they are defined."""

    values: torch.Tensor  # [B, N, C]
    valid: torch.Tensor  # [B, N] bool: inside [0, dim - 1] on every axis


def sample_volume(
    volume: torch.Tensor,
    points_idx: torch.Tensor,
    padding_mode: str = "zeros",
    eps: float = 1e-5,
) -> VolumeSample:
    """Trilinearly interpolate a volume at continuous voxel coordinates.

    Args:
        volume: ``(B, C, X, Y, Z)`` values at voxel centres.
        points_idx: ``(B, N, 3)`` continuous voxel coordinates ``(x, y, z)`` along ``(X, Y, Z)``,
            voxel centres at integers.
        padding_mode: ``"zeros"``: points outside the centres' box ``[0, dim - 1]^3`` give
            exactly zero (not a blend with zeros); ``"border"``: they are clamped into it.
        eps: tolerance, in voxels, of the inside test.

    Returns:
        :class:`VolumeSample` ``(values (B, N, C), valid (B, N) bool)``; differentiable with
        respect to ``volume`` and ``points_idx``.

    >>> v = torch.arange(8.0).view(1, 1, 2, 2, 2)
    >>> sample_volume(v, torch.tensor([[[1.0, 0.0, 0.5]]])).values
    tensor([[[4.5000]]])
    """
    if volume.ndim != 5:
        raise InputError(
            f"sample_volume: expected volume (B, C, X, Y, Z), got {tuple(volume.shape)}"
        )
    b = volume.shape[0]
    if points_idx.ndim != 3 or points_idx.shape[-1] != 3 or points_idx.shape[0] != b:
        raise InputError(
            f"sample_volume: expected points_idx ({b}, N, 3) for a volume of batch {b}, "
            f"got {tuple(points_idx.shape)}"
        )
    if padding_mode not in ("zeros", "border"):
        raise InputError(
            f"sample_volume: padding_mode must be 'zeros' or 'border', got {padding_mode!r}"
        )
    pts = points_idx.to(volume.dtype)
    dims = torch.tensor(volume.shape[2:], dtype=pts.dtype, device=pts.device)  # [3] = (X, Y, Z)
    valid = ((pts >= -eps) & (pts <= dims - 1 + eps)).all(dim=-1)  # [B, N]
    # align_corners=True: -1 and 1 are the centres of the first and last voxels. A size-1 axis
    # has one centre; any normalised coordinate reads it.
    grid = torch.where(dims > 1, 2.0 * pts / (dims - 1).clamp(min=1) - 1.0, torch.zeros_like(pts))
    grid = grid.flip(-1)  # (x, y, z) -> (z, y, x) = (W, H, D)
    if b == 1:  # one thread per batch entry on a CPU: grid_sample_points splits the points
        values = grid_sample_points(volume, grid[0], "bilinear", padding_mode, True)[None]
    else:
        out = F.grid_sample(
            volume, grid.view(b, -1, 1, 1, 3), "bilinear", padding_mode, align_corners=True
        )
        values = out.view(b, volume.shape[1], -1).transpose(1, 2)  # [B, N, C]
    if padding_mode == "zeros":
        values = values * valid.unsqueeze(-1).to(values.dtype)
    return VolumeSample(values, valid)


#: Fewest points per batch of :func:`grid_sample_points` worth a thread of their own.
POINTS_PER_THREAD = 4096


def grid_sample_points(
    inp: torch.Tensor,
    points: torch.Tensor,
    mode: str = "bilinear",
    padding_mode: str = "border",
    align_corners: bool = False,
) -> torch.Tensor:
    """``grid_sample`` of a ``(1, C, H, W)`` or ``(1, C, D, H, W)`` input at ``(N, 2)`` or
    ``(N, 3)`` normalised grid coordinates; the ``(N, C)`` samples (contiguous).

    On a CPU ``grid_sample`` runs one thread per batch entry: the points are split into one
    batch per torch thread (the input expanded, not copied). The values are the same as one
    batch's, bit for bit; a 640x480 feature render's march ran 2.4x faster on 2 cores.
    """
    n, d = points.shape
    c = inp.shape[1]
    if n == 0:
        return inp.new_zeros((0, c))
    b = 1
    if inp.device.type == "cpu" and inp.shape[0] == 1:
        b = max(1, min(torch.get_num_threads(), n // POINTS_PER_THREAD))
    per = -(-n // b)
    g = points.to(inp.dtype)
    if per * b != n:
        g = torch.cat([g, g.new_zeros((per * b - n, d))])
    g = g.view(b, 1, per, 2) if d == 2 else g.view(b, per, 1, 1, 3)
    expand = (b, *inp.shape[1:])
    out = F.grid_sample(
        inp.expand(expand), g, mode=mode, padding_mode=padding_mode, align_corners=align_corners
    )
    return out.reshape(b, c, per).transpose(1, 2).reshape(b * per, c)[:n]


def voxel_of(
    points: torch.Tensor, lower: torch.Tensor, voxel_size: float, dims: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ijk, inside)``: the ``(P, 3)`` long index of the voxel holding each world point,
    clamped into the grid, and ``(P,)`` whether the point lies inside it (``lower`` the grid's
    lower corner, ``dims`` its ``(3,)`` long dims, on the points' device)."""
    ijk = ((points.float() - lower) / voxel_size).floor().long()
    inside = ((ijk >= 0) & (ijk < dims)).all(dim=-1)
    return torch.minimum(ijk.clamp(min=0), dims - 1), inside
