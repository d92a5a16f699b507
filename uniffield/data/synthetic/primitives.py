"""Analytic primitives: a triangle mesh and an exact signed distance for each.

All primitives live in the z-up world frame (metres). Boxes may be rotated about the vertical axis
(``yaw``, radians); cylinders, cones and spheres are vertical / rotation invariant. The signed
distance is negative inside, positive outside and exact for every single primitive.

Meshes are returned as ``(vertices (V, 3) float64, normals (V, 3) float64, faces (F, 3) int64)``
with counter-clockwise winding seen from outside; normals are the analytic (smooth) normals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MeshArrays = tuple[np.ndarray, np.ndarray, np.ndarray]

#: Segments around a cylinder / cone / sphere; keeps the facet error below ~1.5 mm at r = 0.3 m.
RADIAL_SEGMENTS = 32
#: Largest edge length of the grid used to tessellate flat faces (for vertex colours), metres.
FACE_CELL = 0.25


def quad_grid(
    origin: np.ndarray, u: np.ndarray, v: np.ndarray, cell: float = FACE_CELL
) -> MeshArrays:
    """Tessellate the parallelogram ``origin + a*u + b*v`` (a, b in [0, 1]) into a grid.

    Args:
        origin: ``(3,)`` corner.
        u: ``(3,)`` first edge vector.
        v: ``(3,)`` second edge vector; the face normal is ``u x v`` (normalised).
        cell: largest cell edge length, metres.

    Returns:
        ``(vertices, normals, faces)``.
    """
    nu = max(1, math.ceil(float(np.linalg.norm(u)) / cell))
    nv = max(1, math.ceil(float(np.linalg.norm(v)) / cell))
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    verts = origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    n = np.cross(u, v)
    n = n / np.linalg.norm(n)
    normals = np.broadcast_to(n, verts.shape).copy()
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    v00 = (i * (nv + 1) + j).reshape(-1)
    v10 = v00 + (nv + 1)
    v01 = v00 + 1
    v11 = v10 + 1
    faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return verts, normals, faces


def merge_meshes(parts: list[MeshArrays]) -> MeshArrays:
    """Concatenate meshes, offsetting face indices."""
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    verts = np.concatenate([p[0] for p in parts])
    norms = np.concatenate([p[1] for p in parts])
    faces = np.concatenate([p[2] + o for p, o in zip(parts, offsets)])
    return verts, norms, faces.astype(np.int64)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Box:
    """A box with centre ``center``, half extents ``half`` (local x, y, z) rotated by ``yaw``."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float = 0.0

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Exact signed distance of ``(N, 3)`` points, ``(N,)``."""
        q = p - np.asarray(self.center)
        if self.yaw:
            q = q @ _rot_z(self.yaw)  # world -> local (R^T q as row vectors)
        q = np.abs(q) - np.asarray(self.half)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        return outside + inside

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds ``(lower (3,), upper (3,))``."""
        r = np.abs(_rot_z(self.yaw))
        ext = r @ np.asarray(self.half)
        c = np.asarray(self.center)
        return c - ext, c + ext

    def mesh(self) -> MeshArrays:
        """Six tessellated faces with outward normals."""
        h = np.asarray(self.half)
        r = _rot_z(self.yaw)
        parts = []
        for axis in range(3):
            a1, a2 = (axis + 1) % 3, (axis + 2) % 3
            for sign in (-1.0, 1.0):
                e1 = np.zeros(3)
                e2 = np.zeros(3)
                e1[a1] = 2 * h[a1]
                e2[a2] = 2 * h[a2]
                if sign < 0:
                    e1, e2 = e2, e1
                corner = -h.copy()
                corner[axis] = sign * h[axis]
                parts.append(quad_grid(corner, e1, e2))
        v, n, f = merge_meshes(parts)
        return v @ r.T + np.asarray(self.center), n @ r.T, f


@dataclass(frozen=True)
class Cone:
    """A vertical capped cone (frustum) from ``base`` (bottom centre) up by ``height``.

    ``r0`` is the bottom radius and ``r1`` the top radius; ``r0 == r1`` is a cylinder.
    """

    base: tuple[float, float, float]
    height: float
    r0: float
    r1: float

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Exact signed distance of ``(N, 3)`` points, ``(N,)``."""
        b = np.asarray(self.base)
        hh = self.height / 2.0
        qx = np.hypot(p[:, 0] - b[0], p[:, 1] - b[1])
        qy = p[:, 2] - (b[2] + hh)  # relative to the mid-height
        r_bot, r_top = self.r0, self.r1
        # Distance to the caps (2D, in the (radial, axial) half-plane).
        cap_r = np.where(qy < 0.0, r_bot, r_top)
        cax = qx - np.minimum(qx, cap_r)
        cay = np.abs(qy) - hh
        # Distance to the slanted side segment from (r_bot, -hh) to (r_top, hh).
        kx, ky = r_top - r_bot, 2.0 * hh
        k2 = kx * kx + ky * ky
        t = np.clip(((r_bot - qx) * (-kx) + (-hh - qy) * (-ky)) / k2, 0.0, 1.0)
        # point on segment: (r_bot + t*kx, -hh + t*ky)
        cbx = qx - (r_bot + t * kx)
        cby = qy - (-hh + t * ky)
        # inside test: below top/above bottom and inside the slanted side
        side = (qx - r_bot) * ky - (qy + hh) * kx  # > 0 outside the side line
        inside = (cay < 0.0) & (side < 0.0)
        d = np.sqrt(np.minimum(cax * cax + cay * cay, cbx * cbx + cby * cby))
        return np.where(inside, -d, d)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds ``(lower (3,), upper (3,))``."""
        r = max(self.r0, self.r1)
        b = np.asarray(self.base)
        return b - [r, r, 0.0], b + [r, r, self.height]

    def mesh(self) -> MeshArrays:
        """Side, bottom cap and top cap with outward normals."""
        n = RADIAL_SEGMENTS
        ang = np.arange(n) * (2 * math.pi / n)
        c, s = np.cos(ang), np.sin(ang)
        b = np.asarray(self.base)
        z0, z1 = b[2], b[2] + self.height
        bot = np.stack([b[0] + self.r0 * c, b[1] + self.r0 * s, np.full(n, z0)], 1)
        top = np.stack([b[0] + self.r1 * c, b[1] + self.r1 * s, np.full(n, z1)], 1)
        slope = (self.r0 - self.r1) / self.height
        sn = np.stack([c, s, np.full(n, slope)], 1)
        sn /= np.linalg.norm(sn, axis=1, keepdims=True)
        i = np.arange(n)
        j = (i + 1) % n
        side_f = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
        side = (np.concatenate([bot, top]), np.concatenate([sn, sn]), side_f)
        parts = [side]
        for z, ring, sign in ((z0, bot, -1.0), (z1, top, 1.0)):
            centre = np.array([[b[0], b[1], z]])
            verts = np.concatenate([centre, ring])
            norms = np.tile([0.0, 0.0, sign], (n + 1, 1))
            if sign > 0:
                f = np.stack([np.zeros(n, int), 1 + i, 1 + j], 1)
            else:
                f = np.stack([np.zeros(n, int), 1 + j, 1 + i], 1)
            parts.append((verts, norms, f))
        return merge_meshes(parts)


def Cylinder(base: tuple[float, float, float], height: float, radius: float) -> Cone:  # noqa: N802
    """A vertical cylinder: a :class:`Cone` with equal radii."""
    return Cone(base, height, radius, radius)


@dataclass(frozen=True)
class Sphere:
    """A sphere of ``radius`` around ``center``."""

    center: tuple[float, float, float]
    radius: float

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Exact signed distance of ``(N, 3)`` points, ``(N,)``."""
        return np.linalg.norm(p - np.asarray(self.center), axis=1) - self.radius

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds ``(lower (3,), upper (3,))``."""
        c = np.asarray(self.center)
        return c - self.radius, c + self.radius

    def mesh(self) -> MeshArrays:
        """A UV sphere."""
        nl, na = RADIAL_SEGMENTS // 2, RADIAL_SEGMENTS
        th = np.linspace(0, math.pi, nl + 1)
        ph = np.arange(na) * (2 * math.pi / na)
        t, p = np.meshgrid(th, ph, indexing="ij")
        n = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
        verts = np.asarray(self.center) + self.radius * n
        i, j = np.meshgrid(np.arange(nl), np.arange(na), indexing="ij")
        jn = (j + 1) % na
        a = i * na + j
        b = (i + 1) * na + j
        c = (i + 1) * na + jn
        d = i * na + jn
        faces = np.concatenate(
            [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
        )
        # drop degenerate triangles at the poles
        vv = verts[faces]
        area = np.linalg.norm(np.cross(vv[:, 1] - vv[:, 0], vv[:, 2] - vv[:, 0]), axis=1)
        return verts, n, faces[area > 1e-12]


Primitive = Box | Cone | Sphere


def box_from_bounds(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> Box:
    """An axis-aligned :class:`Box` spanning ``lo`` to ``hi``."""
    lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    c = (lo_a + hi_a) / 2
    h = (hi_a - lo_a) / 2
    return Box(tuple(float(x) for x in c), tuple(float(x) for x in h))
