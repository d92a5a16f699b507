"""The reference for real data without ground truth: Open3D's ``VoxelBlockGrid`` TSDF fusion.

Open3D's legacy ``ScalableTSDFVolume`` returns empty meshes with open3d 0.20 on some machines, so
the tensor pipeline is the reference.

The mesh is extracted at a weight threshold of :data:`DEFAULT_WEIGHT_THRESHOLD` (0.5, the
``metrics.reference_weight_threshold`` of ``uniffield fuse``): open3d 0.20's
``extract_triangle_mesh`` keeps only voxels whose weight is *above* the threshold, so a threshold
of 1 drops every voxel that only one frame saw (each frame adds weight 1), and a sparse capture's
single-view surfaces (the edges of the views, anything seen once) are missing from the
reference; 0.5 keeps every observed voxel, as the classical fusion's own mesh does.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from uniffield.types import Mesh, RGBDFrame

#: Weight threshold of the reference mesh: below one frame's weight (1), so that voxels seen by
#: a single frame are kept (see the module docstring).
DEFAULT_WEIGHT_THRESHOLD = 0.5


class Open3DFusion:
    """Open3D ``VoxelBlockGrid`` with ``tsdf``, ``weight`` and ``color`` attributes.

    Args:
        voxel_size: metres.
        truncation: truncation distance in voxels (Open3D's ``trunc_voxel_multiplier``).
        depth_max: depths beyond this are ignored, metres.
        block_resolution: voxels per block edge.
        block_count: initial number of blocks (the hash map grows as needed).
        device: Open3D device string (``CPU:0``, ``CUDA:0``).
    """

    def __init__(
        self,
        voxel_size: float,
        truncation: float = 3.0,
        depth_max: float = 5.0,
        block_resolution: int = 8,
        block_count: int = 50000,
        device: str = "CPU:0",
    ) -> None:
        import open3d as o3d

        self.o3d = o3d
        self.device = o3d.core.Device(device)
        self.voxel_size = float(voxel_size)
        self.truncation = float(truncation)
        self.depth_max = float(depth_max)
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3d.core.float32, o3d.core.float32, o3d.core.float32),
            attr_channels=((1,), (1,), (3,)),
            voxel_size=self.voxel_size,
            block_resolution=block_resolution,
            block_count=block_count,
            device=self.device,
        )

    def prepare(self, frame: RGBDFrame) -> tuple[Any, ...]:
        """Convert a frame to Open3D tensors (separate from :meth:`integrate` for timing)."""
        o3d = self.o3d
        depth_mm = np.where(frame.valid_depth, np.round(frame.depth * 1000.0), 0.0)
        depth = o3d.t.geometry.Image(o3d.core.Tensor(depth_mm.astype(np.uint16))).to(self.device)
        rgb = frame.rgb
        if rgb.shape[:2] != frame.depth.shape:  # Open3D expects colour registered to depth
            from PIL import Image

            h, w = frame.depth.shape
            rgb = np.asarray(Image.fromarray(rgb).resize((w, h), Image.BILINEAR))
        color = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(rgb))).to(self.device)
        k = o3d.core.Tensor(frame.camera.intrinsics, o3d.core.float64)
        extrinsic = o3d.core.Tensor(frame.camera.world_to_camera, o3d.core.float64)
        return depth, color, k, extrinsic

    def integrate_prepared(self, depth: Any, color: Any, k: Any, extrinsic: Any) -> None:
        blocks = self.vbg.compute_unique_block_coordinates(
            depth, k, extrinsic, 1000.0, self.depth_max, self.truncation
        )
        self.vbg.integrate(
            blocks, depth, color, k, k, extrinsic, 1000.0, self.depth_max, self.truncation
        )

    def integrate(self, frame: RGBDFrame) -> None:
        self.integrate_prepared(*self.prepare(frame))

    def extract_mesh(self, weight_threshold: float = DEFAULT_WEIGHT_THRESHOLD) -> Mesh:
        """The zero crossing of voxels whose fusion weight exceeds ``weight_threshold`` (Open3D's
        default is 3; each frame adds 1, so 0.5 keeps every observed voxel, like
        :meth:`uniffield.backends.base.VolumeBackend.extract_mesh`, and 1 drops the voxels only
        one frame saw)."""
        m = self.vbg.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
        return Mesh.from_open3d(m)


def fuse_open3d(
    frames: Iterable[RGBDFrame],
    voxel_size: float,
    truncation: float = 3.0,
    depth_max: float = 5.0,
    weight_threshold: float = DEFAULT_WEIGHT_THRESHOLD,
) -> Mesh:
    """Fuse ``frames`` with Open3D's ``VoxelBlockGrid`` and extract its mesh.

    Args:
        frames: the frames.
        voxel_size: metres.
        truncation: in voxels.
        depth_max: metres.
        weight_threshold: see :meth:`Open3DFusion.extract_mesh`.
    """
    fusion = Open3DFusion(voxel_size, truncation=truncation, depth_max=depth_max)
    for frame in frames:
        fusion.integrate(frame)
    return fusion.extract_mesh(weight_threshold)
