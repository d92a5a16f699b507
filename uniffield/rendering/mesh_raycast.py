"""Rendering a triangle mesh at a camera with Open3D ray casting (depth, colour, normals).

Used to render the classical baseline (a fused TSDF mesh) and ground-truth meshes at the same
views, so that they can be compared pixel by pixel.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uniffield.errors import InputError
from uniffield.types import Camera, Mesh


def camera_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """World-space ray origins and unit directions for every pixel centre (pixel ``(u, v)`` is
    at integer coordinates, the convention of the synthetic renderer and of fusion).

    Returns:
        ``(H, W, 3)`` origins and ``(H, W, 3)`` unit directions (float32).
    """
    u, v = np.meshgrid(  # integer pixel coordinates are pixel centres (as everywhere here)
        np.arange(camera.width, dtype=np.float64),
        np.arange(camera.height, dtype=np.float64),
    )
    d_cam = np.stack(
        [(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1
    )
    d_world = d_cam @ camera.pose[:3, :3].T
    d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
    origins = np.broadcast_to(camera.pose[:3, 3], d_world.shape)
    return origins.astype(np.float32), d_world.astype(np.float32)


class MeshRaycaster:
    """Holds an Open3D ray-casting scene of one mesh; renders it at any number of cameras."""

    def __init__(self, mesh: Mesh) -> None:
        import open3d as o3d

        if mesh.is_empty:
            raise InputError("renderer: cannot ray-cast an empty mesh")
        self.mesh = mesh
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)),
            o3d.core.Tensor(mesh.faces.astype(np.uint32)),
        )

    def render(self, camera: Camera) -> dict[str, np.ndarray]:
        """Render at ``camera``.

        Returns:
            ``depth`` (H, W) float32 z-depth in metres (0 = no hit), ``rgb`` (H, W, 3) float32 in
            ``[0, 1]`` (vertex colours interpolated; grey without colours), ``normal`` (H, W, 3)
            world-space unit normals, ``face`` (H, W) int64 face index (-1 = no hit).
        """
        import open3d as o3d

        origins, dirs = camera_rays(camera)
        rays = np.concatenate([origins, dirs], axis=-1).reshape(-1, 6)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        face = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
        uv = ans["primitive_uvs"].numpy()
        normal = ans["primitive_normals"].numpy()
        # z-depth: distance along the optical axis of the hit point.
        z_axis = camera.pose[:3, 2].astype(np.float32)
        depth = np.where(hit, np.nan_to_num(t, posinf=0.0) * (dirs.reshape(-1, 3) @ z_axis), 0.0)
        rgb = np.full((len(t), 3), 0.7, dtype=np.float32)
        if self.mesh.vertex_colors is not None and hit.any():
            tri = self.mesh.faces[face[hit]]
            w = np.stack([1.0 - uv[hit, 0] - uv[hit, 1], uv[hit, 0], uv[hit, 1]], axis=-1)
            cols = self.mesh.vertex_colors[tri]  # [n, 3 vertices, 3 channels]
            rgb[hit] = np.einsum("nk,nkc->nc", w, cols)
        rgb[~hit] = 0.0
        h, w_ = camera.height, camera.width
        return {
            "depth": depth.reshape(h, w_).astype(np.float32),
            "rgb": np.clip(rgb, 0.0, 1.0).reshape(h, w_, 3),
            "normal": normal.reshape(h, w_, 3).astype(np.float32),
            "face": face.reshape(h, w_),
        }


class MeshRenderer:
    """Renderer ``mesh``: renders a :class:`~uniffield.types.Mesh` (or anything with
    ``extract_mesh()``, such as a volume backend) by ray casting. Scenes are cached per mesh."""

    def __init__(self) -> None:
        self._cache: dict[int, MeshRaycaster] = {}

    def render(self, source: Any, camera: Camera) -> dict[str, np.ndarray]:
        mesh = source if isinstance(source, Mesh) else source.extract_mesh()
        key = id(mesh)
        if key not in self._cache or self._cache[key].mesh is not mesh:
            self._cache = {key: MeshRaycaster(mesh)}
        return self._cache[key].render(camera)
