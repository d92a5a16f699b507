"""Open3D ray-casting renderer: RGB with solid textures and Lambertian shading, z-depth, labels.

Two appearances: ``basic`` (the default and the original look: ambient, a headlight-like fill
and point lights without shadows) and ``rich`` (issue #12, closer to real indoor photographs:
the albedo of :class:`~uniffield.data.synthetic.materials.AlbedoShader` with ``rich=True``, a
hemispherical ambient term, stronger light falloff and soft shadows of every point light, ray
cast with Open3D's occlusion test towards a point jittered per pixel on a small sphere around the
light and box-filtered in the image).

Pixel convention: pixel ``(u, v)`` (column, row) looks along ``((u - cx) / fx, (v - cy) / fy, 1)``
in the OpenCV camera frame, i.e. integer pixel coordinates are pixel centres. Ray directions are
not normalised, so Open3D's ``t_hit`` is directly the depth along the optical axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from uniffield.data.synthetic.geometry import SceneMesh
from uniffield.data.synthetic.layout import CLASS_NAMES
from uniffield.data.synthetic.materials import RICH_DARK_CLASSES, AlbedoShader

#: Ambient light level (fraction of albedo).
AMBIENT = 0.25
#: Strength of the headlight-like fill term (light from the camera direction).
FILL = 0.2
#: ``appearance="rich"``: ambient level, its fraction that follows the normal's up component
#: (light bounced off the floor and walls vs. from the ceiling lights), fill strength, light
#: falloff distance (metres; intensity ``1 / (1 + (d / falloff)^2)``), light radius (metres) and
#: the shadow filter's width (pixels at 640 px image width; shadow rays are cast from a quarter
#: of the pixels and filtered).
RICH_AMBIENT = 0.2
RICH_AMBIENT_UP = 0.35
RICH_FILL = 0.12
RICH_FALLOFF = 2.2
RICH_LIGHT_RADIUS = 0.25
RICH_SHADOW_FILTER = 5
#: Appearances of the renderer.
APPEARANCES: tuple[str, ...] = ("basic", "rich")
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
        albedo: ``(H, W)`` float32 luminance of the surface's albedo (0 where nothing was hit).
    """

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    instances: np.ndarray
    cos_view: np.ndarray
    albedo: np.ndarray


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
        appearance: ``"basic"`` or ``"rich"`` (see the module docstring).
    """

    def __init__(
        self,
        mesh: SceneMesh,
        light_pos: np.ndarray,
        light_power: np.ndarray,
        appearance: str = "basic",
    ) -> None:
        import open3d as o3d

        if appearance not in APPEARANCES:
            raise ValueError(f"unknown appearance {appearance!r}; choose from {APPEARANCES}")
        self.appearance = appearance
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
        rich = appearance == "rich"
        dark = np.isin(material_classes(mesh), [CLASS_NAMES.index(c) for c in RICH_DARK_CLASSES])
        self._shade = AlbedoShader(mesh.materials, rich=rich, always_dark=dark)
        self._jitter: dict[int, np.ndarray] = {}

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

        albedo = self._shade(pts, self.mesh.face_material[pid], nrm)
        if self.appearance == "rich":
            light = self._rich_light(pts, nrm, cos_v, idx, width, height)
        else:
            light = AMBIENT + FILL * cos_v
            for lp, lw in zip(self.light_pos, self.light_power):
                to_l = lp - pts
                dist2 = np.einsum("ij,ij->i", to_l, to_l)
                lam = np.einsum("ij,ij->i", nrm, to_l) / np.sqrt(dist2)
                light += lw * np.maximum(lam, 0.0) / (1.0 + 0.08 * dist2)
        alb = np.zeros(n_pix, dtype=np.float32)
        alb[idx] = albedo @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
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
            alb.reshape(shape),
        )

    def _rich_light(
        self,
        pts: np.ndarray,
        nrm: np.ndarray,
        cos_v: np.ndarray,
        idx: np.ndarray,
        width: int,
        height: int,
    ) -> np.ndarray:
        """Irradiance ``(N,)`` of the hit points for ``appearance="rich"``: hemispherical
        ambient, fill, and every light with falloff and soft shadows.

        Shadow rays are cast from every second pixel of every second row (a quarter of the
        pixels); the visibility is their box-filtered average, so the shadows are soft."""
        from scipy.ndimage import uniform_filter

        o3d = self._o3d
        n_pix = width * height
        light = RICH_AMBIENT * (1.0 - RICH_AMBIENT_UP + RICH_AMBIENT_UP * nrm[:, 2]) + (
            RICH_FILL * cos_v
        )
        size = max(2, int(round(RICH_SHADOW_FILTER * width / 640)))
        grid = np.zeros((height, width), dtype=np.float32)
        grid[::2, ::2] = 1.0
        sel = np.nonzero(grid.reshape(-1)[idx] > 0)[0]  # hit points that cast shadow rays
        origin = pts[sel] + 0.01 * nrm[sel]  # off the surface, on the viewer's side
        weight = uniform_filter(grid, size=size).reshape(-1)[idx]
        for k, (lp, lw) in enumerate(zip(self.light_pos, self.light_power)):
            to_l = lp - pts
            dist2 = np.einsum("ij,ij->i", to_l, to_l)
            lam = np.einsum("ij,ij->i", nrm, to_l) / np.sqrt(dist2)
            lit = np.maximum(lam, 0.0) / (1.0 + dist2 / RICH_FALLOFF**2)
            rays = np.empty((len(sel), 6), dtype=np.float32)
            rays[:, :3] = origin
            rays[:, 3:] = lp + self._light_jitter(k, len(sel)) - origin
            occ = self.scene.test_occlusions(
                o3d.core.Tensor.from_numpy(rays), tnear=0.0, tfar=0.999
            ).numpy()
            vis = np.zeros(n_pix, dtype=np.float32)
            vis[idx[sel]] = ~occ
            vis = uniform_filter(vis.reshape(height, width), size=size).reshape(-1)[idx]
            light += lw * lit * np.where(weight > 0, vis / np.maximum(weight, 1e-6), 1.0)
        return light

    def _light_jitter(self, k: int, n: int) -> np.ndarray:
        """``(n, 3)`` fixed offsets in a ball of :data:`RICH_LIGHT_RADIUS` for light ``k``."""
        have = self._jitter.get(k)
        if have is None or len(have) < n:
            rng = np.random.default_rng([0x11, k])
            m = max(n, 1)
            v = rng.standard_normal((m, 3))
            v *= (rng.random(m) ** (1 / 3) / np.linalg.norm(v, axis=1))[:, None]
            self._jitter[k] = (RICH_LIGHT_RADIUS * v).astype(np.float32)
        return self._jitter[k][:n]


def material_classes(mesh: SceneMesh) -> np.ndarray:
    """``(M,)`` int64 class id of each material of the mesh (-1 for a material no face uses)."""
    out = np.full(len(mesh.materials), -1, dtype=np.int64)
    out[mesh.face_material] = mesh.face_class
    return out
