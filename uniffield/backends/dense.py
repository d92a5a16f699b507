"""Dense torch volume backend: every volume is one ``(C, X, Y, Z)`` tensor."""

from __future__ import annotations

import math

import torch

from uniffield.backends.base import VolumeBackend
from uniffield.errors import InputError
from uniffield.fusion import tsdf as fusion
from uniffield.types import RGBDFrame, VoxelGrid


class DenseBackend(VolumeBackend):
    """Dense tensors; TSDF fusion by surface blocks (fast) or over the whole grid (reference).

    Args:
        grid, truncation, max_weight, depth_min, depth_max, device, dtype: see
            :class:`~uniffield.backends.base.VolumeBackend`.
        culling: ``True`` (default) updates only the ``block_size``\\ :sup:`3` blocks within the
            truncation distance of the frame's depth points, like Open3D's ``VoxelBlockGrid``;
            free space far in front of surfaces stays unobserved (weight 0). ``False`` is the
            exact reference that visits every voxel (free space in view gets ``+1``; slow).
        block_size: block edge in voxels for the culled path.
        tile: pixel tile edge used to find the active blocks.

    >>> from uniffield.types import VoxelGrid
    >>> b = DenseBackend(VoxelGrid((0, 0, 0), 0.04, (16, 16, 16)))
    >>> b.tsdf().shape
    torch.Size([16, 16, 16])
    """

    def __init__(
        self,
        grid: VoxelGrid,
        truncation: float = 3.0,
        max_weight: float = math.inf,
        depth_min: float = 0.1,
        depth_max: float = 5.0,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        culling: bool = True,
        block_size: int = 8,
        tile: int = 8,
    ) -> None:
        super().__init__(grid, truncation, max_weight, depth_min, depth_max, device, dtype)
        if int(block_size) < 1 or int(tile) < 1:
            raise InputError(f"backend: block_size and tile must be >= 1, got {block_size}, {tile}")
        self.culling = bool(culling)
        self.block_size = int(block_size)
        self.tile = int(tile)
        #: voxels updated by the last :meth:`integrate`.
        self.last_updated = 0

    @torch.no_grad()
    def integrate(self, frame: RGBDFrame) -> None:
        fusion.check_frame(frame)
        ff = fusion.prepare_frame(frame, self.device, self.depth_min, self.depth_max)
        tsdf = self.volume("tsdf").view(-1)
        weight = self.volume("weight").view(-1)
        color = self.volume("color").view(3, -1)
        if self.culling:
            n = fusion.integrate_surface_blocks(
                tsdf,
                weight,
                color,
                self.grid,
                ff,
                self.truncation_m,
                self.max_weight,
                self.block_size,
                self.tile,
            )
        else:
            n = fusion.integrate_reference(
                tsdf, weight, color, self.grid, ff, self.truncation_m, self.max_weight
            )
        self.last_updated = n
        self.frames_integrated += 1
