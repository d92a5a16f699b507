"""Open3D ray-casting renderer: RGB with solid textures and Lambertian shading, z-depth, labels.

Pixel convention: pixel ``(u, v)`` (column, row) looks along ``((u - cx) / fx, (v - cy) / fy, 1)``
in the OpenCV camera frame, i.e. integer pixel coordinates are pixel centres. Ray directions are
not normalised, so Open3D's ``t_hit`` is directly the depth along the optical axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from uniffield.data.synthetic.geometry import SceneMesh
from uniffield.data.synthetic.materials import AlbedoShader

#: Ambient light level (fraction of albedo).
AMBIENT = 0.25
#: Strength of the headlight-like fill term (light from the camera direction).
FILL = 0.2
#: sRGB-like gamma (1/2.2) as a look-up table from linear intensity codes to uint8.
_LUT_SIZE = 4096
_GAMMA_LUT = (np.linspace(0.0, 1.0, _LUT_SIZE) ** (1.0 / 2.2) * 255.0 + 0.5).astype(np.uint8)


@dataclass
class RenderOutput:
    """One rendered view.

    Args:
        rgb: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` float32 z-depth in metres, 0 where nothing was hit.
        labels: ``(H, W)`` int32 class ids, -1 where nothing was hit.
        instances: ``(H, W)`` int32 instance ids, -1 where nothing was hit.
        cos_view: ``(H, W)`` float32 ``|n . view direction|`` (0 where nothing was hit).
    """

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    instances: np.ndarray
    cos_view: np.ndarray


def pixel_directions(k: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(H*W, 3)`` float64 camera-frame ray directions with unit z, row-major pixel order."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    x = (u - k[0, 2]) / k[0, 0]
    y = (v - k[1, 2]) / k[1, 1]
    return np.stack([x.ravel(), y.ravel(), np.ones(width * height)], axis=1)


class Renderer:
    """Ray-casts a :class:`SceneMesh` with point lights.

    Args:
        mesh: the scene mesh (world frame, metres).
        light_pos: ``(L, 3)`` point light positions.
        light_power: ``(L,)`` light intensities.
    """

    def __init__(self, mesh: SceneMesh, light_pos: np.ndarray, light_power: np.ndarray) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.mesh = mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)),
            o3d.core.Tensor(mesh.faces.astype(np.uint32)),
        )
        self.light_pos = np.asarray(light_pos, dtype=np.float32).reshape(-1, 3)
        self.light_power = np.asarray(light_power, dtype=np.float32).reshape(-1)
        tn = mesh.normals[mesh.faces].astype(np.float32)  # (F, 3 vertices, 3)
        # n(u, v) = n0 + u (n1 - n0) + v (n2 - n0), Open3D's barycentric convention
        self._n0 = np.ascontiguousarray(tn[:, 0])
        self._n1 = np.ascontiguousarray(tn[:, 1] - tn[:, 0])
        self._n2 = np.ascontiguousarray(tn[:, 2] - tn[:, 0])
        self._dirs_cache: dict[tuple[Any, ...], np.ndarray] = {}
        self._shade = AlbedoShader(mesh.materials)

    def _dirs(self, k: np.ndarray, width: int, height: int) -> np.ndarray:
        key = (width, height, *np.round(k.ravel(), 9).tolist())
        if key not in self._dirs_cache:
            self._dirs_cache = {key: pixel_directions(k, width, height).astype(np.float32)}
        return self._dirs_cache[key]

    def render(
        self, k: np.ndarray, pose: np.ndarray, width: int, height: int, depth_max: float = 10.0
    ) -> RenderOutput:
        """Render one view.

        Args:
            k: ``(3, 3)`` intrinsics in pixels.
            pose: ``(4, 4)`` camera-to-world, OpenCV axes.
            width: image width, pixels.
            height: image height, pixels.
            depth_max: hits farther than this (z, metres) count as no hit.

        Returns:
            A :class:`RenderOutput`.
        """
        o3d = self._o3d
        d_cam = self._dirs(k, width, height)
        r, t = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
        rays = np.empty((len(d_cam), 6), dtype=np.float32)
        rays[:, :3] = t
        np.matmul(d_cam, r.T, out=rays[:, 3:])
        out = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        z = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy()
        hit = (z <= depth_max) & (prim < len(self.mesh.faces))  # inf and invalid ids fail
        idx = np.nonzero(hit)[0]
        pid = prim[idx].astype(np.int64)
        zh = z[idx]
        n_pix = width * height

        depth = np.zeros(n_pix, dtype=np.float32)
        depth[idx] = zh
        labels = np.full(n_pix, -1, dtype=np.int32)
        labels[idx] = self.mesh.face_class[pid]
        inst = np.full(n_pix, -1, dtype=np.int32)
        inst[idx] = self.mesh.face_instance[pid]

        # smooth normal: barycentric interpolation of the triangle's vertex normals
        uv = out["primitive_uvs"].numpy()[idx]
        nrm = self._n0[pid]
        nrm += self._n1[pid] * uv[:, :1]
        nrm += self._n2[pid] * uv[:, 1:]
        dw = rays[idx, 3:]
        inv_len = 1.0 / np.sqrt(np.einsum("ij,ij->i", dw, dw))
        n_len = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))
        cos_v = np.einsum("ij,ij->i", nrm, dw) * inv_len / np.maximum(n_len, 1e-8)
        sign = np.where(cos_v > 0, -1.0, 1.0).astype(np.float32) / np.maximum(n_len, 1e-8)
        nrm *= sign[:, None]  # unit length, facing the viewer
        cos_v = np.abs(cos_v)
        pts = dw * zh[:, None]
        pts += t

        albedo = self._shade(pts, self.mesh.face_material[pid])
        light = AMBIENT + FILL * cos_v
        for lp, lw in zip(self.light_pos, self.light_power):
            to_l = lp - pts
            dist2 = np.einsum("ij,ij->i", to_l, to_l)
            lam = np.einsum("ij,ij->i", nrm, to_l) / np.sqrt(dist2)
            light += lw * np.maximum(lam, 0.0) / (1.0 + 0.08 * dist2)
        lin = albedo * light[:, None]
        code = np.minimum(lin * (_LUT_SIZE - 1), _LUT_SIZE - 1).astype(np.int32)
        rgb = np.zeros((n_pix, 3), dtype=np.uint8)
        rgb[idx] = _GAMMA_LUT[code]
        cv = np.zeros(n_pix, dtype=np.float32)
        cv[idx] = cos_v
        shape = (height, width)
        return RenderOutput(
            rgb.reshape(height, width, 3),
            depth.reshape(shape),
            labels.reshape(shape),
            inst.reshape(shape),
            cv.reshape(shape),
        )
