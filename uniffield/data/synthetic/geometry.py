"""Scene geometry: the triangle mesh of a layout and its exact signed distance field.

Sign convention (z-up world, metres): the SDF is positive in the room's free space and negative
inside objects and behind walls, floor and ceiling::

    sdf(p) = min(-sdf_interior(p), min_i sdf_primitive_i(p))

It is exact wherever it is positive (free space) and has the exact sign everywhere; inside solids
it is the minimum of exact per-primitive distances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uniffield.data.synthetic.layout import CLASS_ID, Layout, Room
from uniffield.data.synthetic.materials import Material, shade_albedo
from uniffield.data.synthetic.primitives import MeshArrays, Primitive, merge_meshes, quad_grid

#: Instance ids of the room's surfaces.
WALL_INSTANCE, FLOOR_INSTANCE, CEILING_INSTANCE = 0, 1, 2
#: Faces whose vertices and centroid lie deeper than this inside other geometry are dropped.
HIDDEN_FACE_DEPTH = 1e-3


class SceneSDF:
    """Signed distance of a layout, evaluated in spatially coherent blocks.

    Each block of points only evaluates the primitives whose bounding box is near enough to
    change the minimum, so dense grids cost about as much as the surfaces they contain.
    """

    def __init__(self, layout: Layout) -> None:
        self.room: Room = layout.room
        self.prims: list[Primitive] = [p for o in layout.objects for p, _ in o.parts]
        boxes = [p.aabb() for p in self.prims]
        self.lo = np.array([b[0] for b in boxes]).reshape(-1, 3)
        self.hi = np.array([b[1] for b in boxes]).reshape(-1, 3)

    def block(self, p: np.ndarray) -> np.ndarray:
        """SDF of ``(N, 3)`` float64 points that are close together (one block), ``(N,)``."""
        d = -self.room.sdf_interior(p)
        if len(self.prims) == 0 or len(p) == 0:
            return d
        blo, bhi = p.min(axis=0), p.max(axis=0)
        gap = np.maximum(0.0, np.maximum(self.lo - bhi, blo - self.hi))
        bd = np.linalg.norm(gap, axis=1)
        ub = float(d.max())
        for i in np.nonzero((bd == 0.0) | (bd < ub))[0]:
            d = np.minimum(d, self.prims[i].sdf(p))
        return d

    def __call__(self, points: np.ndarray, cell: float = 0.4) -> np.ndarray:
        """SDF of arbitrary ``(N, 3)`` points, metres, as ``(N,)`` float64."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0)
        key = np.floor((p - p.min(axis=0)) / cell).astype(np.int64)
        dims = key.max(axis=0) + 1
        lin = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
        order = np.argsort(lin, kind="stable")
        lin_sorted = lin[order]
        cuts = np.nonzero(np.diff(lin_sorted))[0] + 1
        out = np.empty(len(p))
        for idx in np.split(order, cuts):
            out[idx] = self.block(p[idx])
        return out


@dataclass
class SceneMesh:
    """The renderable mesh of a scene with per-face class, instance and material.

    Args:
        vertices: ``(V, 3)`` float64 world points, metres.
        normals: ``(V, 3)`` float64 unit vertex normals (outward).
        faces: ``(F, 3)`` int64.
        face_class: ``(F,)`` int32 class ids.
        face_instance: ``(F,)`` int32 instance ids.
        face_material: ``(F,)`` int64 index into ``materials``.
        vertex_material: ``(V,)`` int64 index into ``materials``.
        materials: the material table.
    """

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    face_class: np.ndarray
    face_instance: np.ndarray
    face_material: np.ndarray
    vertex_material: np.ndarray
    materials: list[Material]

    def vertex_colors(self) -> np.ndarray:
        """``(V, 3)`` float32 procedural albedo at every vertex, in ``[0, 1]``."""
        return shade_albedo(self.vertices, self.vertex_material, self.materials)


def room_meshes(room: Room) -> list[tuple[MeshArrays, int, int]]:
    """Inward-facing wall, floor and ceiling meshes as ``(mesh, class id, instance id)``."""
    up = np.array([0.0, 0.0, room.height])
    walls = [quad_grid(np.array([*a, 0.0]), up, np.array([*(b - a), 0.0])) for a, b in room.edges()]
    floors, ceilings = [], []
    for x0, y0, x1, y1 in room.rects:
        ex, ey = np.array([x1 - x0, 0.0, 0.0]), np.array([0.0, y1 - y0, 0.0])
        floors.append(quad_grid(np.array([x0, y0, 0.0]), ex, ey))
        ceilings.append(quad_grid(np.array([x0, y0, room.height]), ey, ex))
    return [
        (merge_meshes(walls), CLASS_ID["wall"], WALL_INSTANCE),
        (merge_meshes(floors), CLASS_ID["floor"], FLOOR_INSTANCE),
        (merge_meshes(ceilings), CLASS_ID["ceiling"], CEILING_INSTANCE),
    ]


def build_scene_mesh(layout: Layout, sdf: SceneSDF | None = None) -> SceneMesh:
    """Tessellate a layout; faces hidden inside other geometry are removed.

    Args:
        layout: the scene description.
        sdf: its SDF (built when not given), used to find hidden faces.

    Returns:
        The :class:`SceneMesh`.
    """
    materials: list[Material] = []
    parts: list[MeshArrays] = []
    f_cls: list[np.ndarray] = []
    f_inst: list[np.ndarray] = []
    f_mat: list[np.ndarray] = []
    v_mat: list[np.ndarray] = []

    def push(mesh: MeshArrays, cls: int, inst: int, mat: Material) -> None:
        materials.append(mat)
        k = len(materials) - 1
        parts.append(mesh)
        nf, nv = len(mesh[2]), len(mesh[0])
        f_cls.append(np.full(nf, cls, np.int32))
        f_inst.append(np.full(nf, inst, np.int32))
        f_mat.append(np.full(nf, k, np.int64))
        v_mat.append(np.full(nv, k, np.int64))

    room_mats = (layout.wall_material, layout.floor_material, layout.ceiling_material)
    for (mesh, cls, inst), mat in zip(room_meshes(layout.room), room_mats):
        push(mesh, cls, inst, mat)
    for obj in layout.objects:
        for prim, mat in obj.parts:
            push(prim.mesh(), obj.class_id, obj.instance_id, mat)
    v, n, f = merge_meshes(parts)
    fc, fi, fm = np.concatenate(f_cls), np.concatenate(f_inst), np.concatenate(f_mat)
    vm = np.concatenate(v_mat)
    sdf = sdf or SceneSDF(layout)
    vd = sdf(v)
    cd = sdf(v[f].mean(axis=1))
    hidden = (vd[f] < -HIDDEN_FACE_DEPTH).all(axis=1) & (cd < -HIDDEN_FACE_DEPTH)
    keep = ~hidden
    f, fc, fi, fm = f[keep], fc[keep], fi[keep], fm[keep]
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return SceneMesh(v[used], n[used], remap[f], fc, fi, fm, vm[used], materials)
