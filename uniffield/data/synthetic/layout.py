"""Room and furniture layout: a deterministic function of a seed.

World frame: z up, floor at ``z = 0``, the room's floor polygon in the first quadrant with a corner
at the origin, metres. A room is a vertical prism over a rectilinear polygon (a rectangle or an L),
closed by floor and ceiling. Furniture is built from analytic primitives in a local frame (x along
the wall, y pointing into the room / the front, z up, origin on the floor at the footprint centre)
and placed by rejection sampling: along walls or on free floor, never overlapping, never inside
walls. Small objects stand on support surfaces (table tops, desk tops, shelf boards, beds...).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from uniffield.data.synthetic.materials import Material
from uniffield.data.synthetic.primitives import Box, Cone, Cylinder, Primitive, Sphere

#: Class names; the index is the class id used in labels and mesh face labels.
CLASS_NAMES: list[str] = [
    "wall", "floor", "ceiling", "door", "window", "table", "chair", "sofa", "bed", "shelf",
    "cabinet", "desk", "lamp", "monitor", "plant", "bottle", "cup", "book", "box", "picture",
    "pillow", "bin", "bowl", "vase", "ball", "radiator",
]  # fmt: skip
CLASS_ID: dict[str, int] = {n: i for i, n in enumerate(CLASS_NAMES)}

#: Gap between furniture backs and the wall, metres (wall items protrude less than this).
WALL_GAP = 0.05

Rect = tuple[float, float, float, float]  # x0, y0, x1, y1


@dataclass(frozen=True)
class ObjectInfo:
    """One object instance of a scene.

    Args:
        class_name: entry of :data:`CLASS_NAMES`.
        class_id: its index.
        instance_id: the per-pixel instance id of the object (unique in the scene).
        bbox_min: ``(3,)`` world axis-aligned bounding box minimum, metres.
        bbox_max: ``(3,)`` maximum, metres.
        support_instance: instance id of the object it stands on (-1: floor, wall or none).
    """

    class_name: str
    class_id: int
    instance_id: int
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    support_instance: int = -1


@dataclass
class SceneObject:
    """An object: primitives with one material each, a class and an instance id."""

    class_id: int
    instance_id: int
    parts: list[tuple[Primitive, Material]]
    support_instance: int = -1

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounds ``(lower (3,), upper (3,))`` of all parts."""
        los, his = zip(*(p.aabb() for p, _ in self.parts))
        return np.min(los, axis=0), np.max(his, axis=0)

    def info(self) -> ObjectInfo:
        lo, hi = self.aabb()
        return ObjectInfo(
            CLASS_NAMES[self.class_id], self.class_id, self.instance_id, lo, hi,
            self.support_instance,
        )  # fmt: skip


@dataclass(frozen=True)
class Room:
    """A prism room: floor polygon (CCW, ``(K, 2)``), its rectangle decomposition and height."""

    polygon: np.ndarray
    rects: tuple[Rect, ...]
    height: float

    @property
    def is_l_shaped(self) -> bool:
        return len(self.polygon) == 6

    def edges(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Wall edges ``(a, b)`` in CCW order; the room lies to the left of ``a -> b``."""
        k = len(self.polygon)
        return [(self.polygon[i], self.polygon[(i + 1) % k]) for i in range(k)]

    def contains_2d(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``(N,)`` bool: points ``(N, 2)`` inside the floor polygon, at least ``margin`` inside."""
        return self.sdf_2d(xy) <= -margin

    def sdf_2d(self, xy: np.ndarray) -> np.ndarray:
        """Exact signed distance to the floor polygon (negative inside), ``(N,)``."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        d = np.full(len(xy), np.inf)
        for a, b in self.edges():
            ab = b - a
            t = np.clip(((xy - a) @ ab) / (ab @ ab), 0.0, 1.0)
            d = np.minimum(d, np.linalg.norm(xy - (a + t[:, None] * ab), axis=1))
        inside = np.zeros(len(xy), dtype=bool)
        for x0, y0, x1, y1 in self.rects:
            inside |= (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
        return np.where(inside, -d, d)

    def sdf_interior(self, p: np.ndarray) -> np.ndarray:
        """Exact signed distance to the room's interior prism (negative inside), ``(N,)``."""
        d2 = self.sdf_2d(p[:, :2])
        h = self.height / 2.0
        dz = np.abs(p[:, 2] - h) - h
        w = np.stack([d2, dz], axis=1)
        return np.minimum(w.max(axis=1), 0.0) + np.linalg.norm(np.maximum(w, 0.0), axis=1)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([*self.polygon.min(axis=0), 0.0])
        hi = np.array([*self.polygon.max(axis=0), self.height])
        return lo, hi


@dataclass
class Layout:
    """A whole scene description: room, its materials, objects and lights."""

    seed: int
    room: Room
    wall_material: Material
    floor_material: Material
    ceiling_material: Material
    objects: list[SceneObject] = field(default_factory=list)
    #: ``(L, 3)`` point light positions and ``(L,)`` intensities.
    light_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    light_power: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def footprints(self) -> list[Rect]:
        """2D axis-aligned footprints of every floor-standing object (for camera paths)."""
        out = []
        for o in self.objects:
            lo, hi = o.aabb()
            if lo[2] < 1.0 and CLASS_NAMES[o.class_id] not in ("picture", "window", "door"):
                out.append((float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))
        return out


# ---------------------------------------------------------------------------------------------
# transforms and small helpers


def _rot2(yaw: float, xy: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]])


def transform(prim: Primitive, yaw: float, t: np.ndarray) -> Primitive:
    """Rotate a primitive about the z axis by ``yaw`` and translate it by ``t`` ``(3,)``."""

    def move(c: tuple[float, float, float]) -> tuple[float, float, float]:
        xy = _rot2(yaw, np.asarray(c[:2]))
        return (float(xy[0] + t[0]), float(xy[1] + t[1]), float(c[2] + t[2]))

    if isinstance(prim, Box):
        return Box(move(prim.center), prim.half, prim.yaw + yaw)
    if isinstance(prim, Cone):
        return Cone(move(prim.base), prim.height, prim.r0, prim.r1)
    return Sphere(move(prim.center), prim.radius)


def _box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float) -> Box:
    return Box(
        ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), ((x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2)
    )


def _rect_overlap(a: Rect, b: Rect, gap: float = 0.0) -> bool:
    return not (
        a[2] + gap <= b[0] or b[2] + gap <= a[0] or a[3] + gap <= b[1] or b[3] + gap <= a[1]
    )


def _local_rect_to_world(r: Rect, yaw: float, t: np.ndarray) -> Rect:
    pts = (
        np.array(
            [
                _rot2(yaw, np.array(c))
                for c in ((r[0], r[1]), (r[2], r[3]), (r[0], r[3]), (r[2], r[1]))
            ]
        )
        + t[:2]
    )
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


# ---------------------------------------------------------------------------------------------
# materials

_PALETTE = {
    "wood": [(0.55, 0.36, 0.2), (0.7, 0.5, 0.3), (0.4, 0.25, 0.12), (0.8, 0.65, 0.45)],
    "paint": [(0.9, 0.88, 0.82), (0.78, 0.84, 0.88), (0.88, 0.8, 0.7), (0.75, 0.82, 0.72)],
    "fabric": [(0.3, 0.35, 0.55), (0.6, 0.2, 0.2), (0.35, 0.5, 0.35), (0.5, 0.5, 0.5)],
    "bright": [
        (0.85, 0.2, 0.15),
        (0.15, 0.45, 0.8),
        (0.95, 0.8, 0.15),
        (0.2, 0.7, 0.35),
        (0.9, 0.5, 0.1),
        (0.6, 0.3, 0.7),
    ],
    "metal": [(0.6, 0.6, 0.62), (0.2, 0.2, 0.22), (0.8, 0.8, 0.78)],
    "green": [(0.15, 0.45, 0.15), (0.25, 0.55, 0.2), (0.1, 0.35, 0.2)],
}


class _Mats:
    """Draws materials from palettes with one generator."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def _col(self, palette: str) -> np.ndarray:
        opts = _PALETTE[palette]
        c = np.asarray(opts[int(self.rng.integers(len(opts)))])
        return np.clip(c + self.rng.normal(0, 0.04, 3), 0.02, 0.98)

    def make(
        self, palette: str, pattern: str, contrast: float = 0.35, scale: float = 4.0
    ) -> Material:
        c = self._col(palette)
        c2 = np.clip(c * (1.0 - contrast) + (contrast * 0.5 if palette == "paint" else 0.0), 0, 1)
        return Material(
            pattern,
            tuple(float(x) for x in c),
            tuple(float(x) for x in c2),
            float(scale * self.rng.uniform(0.7, 1.4)),
            int(self.rng.integers(1 << 20)),
        )

    def wood(self) -> Material:
        return self.make("wood", "wood", 0.35, 2.5)


# ---------------------------------------------------------------------------------------------
# furniture builders: local frame, return (parts, local footprint rect, supports)
# a support is (local rect, top z, clearance above)

Built = tuple[list[tuple[Primitive, Material]], Rect, list[tuple[Rect, float, float]]]


def build_table(rng: np.random.Generator, m: _Mats, w: float, d: float, h: float) -> Built:
    """Top + four legs."""
    top_t = 0.04
    wood = m.wood()
    leg = m.wood() if rng.random() < 0.5 else wood
    parts: list[tuple[Primitive, Material]] = [
        (_box(-w / 2, -d / 2, h - top_t, w / 2, d / 2, h), wood)
    ]
    r = 0.025
    for sx in (-1, 1):
        for sy in (-1, 1):
            base = (sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), 0.0)
            if rng.random() < 0.5:
                parts.append((Cylinder(base, h - top_t + 0.005, r), leg))
            else:
                parts.append(
                    (
                        _box(
                            base[0] - r, base[1] - r, 0, base[0] + r, base[1] + r, h - top_t + 0.005
                        ),
                        leg,
                    )
                )
    return parts, (-w / 2, -d / 2, w / 2, d / 2), [((-w / 2, -d / 2, w / 2, d / 2), h, 1.0)]


def build_desk(rng: np.random.Generator, m: _Mats) -> Built:
    """Top + two side panels + a drawer block."""
    w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.55, 0.75), rng.uniform(0.72, 0.78)
    mat = m.wood() if rng.random() < 0.6 else m.make("paint", "noise", 0.1, 8.0)
    t = 0.03
    parts: list[tuple[Primitive, Material]] = [
        (_box(-w / 2, -d / 2, h - t, w / 2, d / 2, h), mat),
        (_box(-w / 2, -d / 2, 0, -w / 2 + t, d / 2, h - t + 0.002), mat),
        (_box(w / 2 - t, -d / 2, 0, w / 2, d / 2, h - t + 0.002), mat),
        (
            _box(
                w / 2 - t - 0.4,
                -d / 2 + 0.02,
                h - 0.2,
                w / 2 - t + 0.002,
                d / 2 - 0.02,
                h - t + 0.002,
            ),
            mat,
        ),
    ]
    return parts, (-w / 2, -d / 2, w / 2, d / 2), [((-w / 2, -d / 2, w / 2, d / 2), h, 1.0)]


def build_chair(rng: np.random.Generator, m: _Mats) -> Built:
    """Seat + back + four legs; the sitter faces local +y."""
    s = rng.uniform(0.4, 0.5)
    sh = rng.uniform(0.43, 0.48)
    mat = m.wood() if rng.random() < 0.6 else m.make("bright", "plain")
    parts: list[tuple[Primitive, Material]] = [
        (_box(-s / 2, -s / 2, sh - 0.04, s / 2, s / 2, sh), mat),
        (_box(-s / 2, -s / 2, sh - 0.001, s / 2, -s / 2 + 0.04, sh + rng.uniform(0.35, 0.5)), mat),
    ]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(
                (Cylinder((sx * (s / 2 - 0.03), sy * (s / 2 - 0.03), 0.0), sh - 0.039, 0.018), mat)
            )
    return parts, (-s / 2, -s / 2, s / 2, s / 2), []


def build_sofa(rng: np.random.Generator, m: _Mats) -> Built:
    """Base, back, two arms; the seat is a support (for pillows)."""
    w, d = rng.uniform(1.6, 2.3), rng.uniform(0.8, 0.95)
    mat = m.make("fabric", "noise", 0.25, 10.0)
    seat_h, arm = 0.42, 0.18
    parts: list[tuple[Primitive, Material]] = [
        (_box(-w / 2 + arm, -d / 2 + 0.2, 0.08, w / 2 - arm, d / 2, seat_h), mat),
        (_box(-w / 2, -d / 2, 0.08, w / 2, -d / 2 + 0.2, 0.85), mat),
        (_box(-w / 2, -d / 2 + 0.199, 0.08, -w / 2 + arm, d / 2, 0.62), mat),
        (_box(w / 2 - arm, -d / 2 + 0.199, 0.08, w / 2, d / 2, 0.62), mat),
        (
            _box(-w / 2 + 0.05, -d / 2 + 0.05, 0.0, w / 2 - 0.05, d / 2 - 0.05, 0.081),
            m.make("metal", "plain"),
        ),
    ]
    seat = (-w / 2 + arm, -d / 2 + 0.2, w / 2 - arm, -d / 2 + 0.45)
    return parts, (-w / 2, -d / 2, w / 2, d / 2), [(seat, seat_h, 0.6)]


def build_bed(rng: np.random.Generator, m: _Mats) -> Built:
    """Frame, mattress, headboard at local -y; the mattress head end is a support."""
    w, d = rng.choice([0.9, 1.4, 1.6]) + rng.uniform(0, 0.1), rng.uniform(1.95, 2.1)
    frame = m.wood()
    sheet = m.make("fabric", "stripes", 0.3, 5.0)
    mh = 0.55
    parts: list[tuple[Primitive, Material]] = [
        (_box(-w / 2, -d / 2, 0.0, w / 2, d / 2, 0.3), frame),
        (_box(-w / 2 + 0.02, -d / 2 + 0.06, 0.299, w / 2 - 0.02, d / 2 - 0.02, mh), sheet),
        (_box(-w / 2, -d / 2, 0.0, w / 2, -d / 2 + 0.06, 1.0), frame),
    ]
    head = (-w / 2 + 0.05, -d / 2 + 0.08, w / 2 - 0.05, -d / 2 + 0.5)
    return parts, (-w / 2, -d / 2, w / 2, d / 2), [(head, mh, 0.5)]


def build_shelf(rng: np.random.Generator, m: _Mats) -> Built:
    """Two sides, top, bottom, back panel and boards; every board is a support."""
    w, d = rng.uniform(0.7, 1.3), rng.uniform(0.3, 0.42)
    h = rng.uniform(1.4, 2.0)
    mat = m.wood() if rng.random() < 0.7 else m.make("paint", "plain")
    t = 0.025
    n_boards = int(rng.integers(3, 6))
    parts: list[tuple[Primitive, Material]] = [
        (_box(-w / 2, -d / 2, 0, -w / 2 + t, d / 2, h), mat),
        (_box(w / 2 - t, -d / 2, 0, w / 2, d / 2, h), mat),
        (_box(-w / 2 + t - 0.001, -d / 2, h - t, w / 2 - t + 0.001, d / 2, h), mat),
        (_box(-w / 2 + t - 0.001, -d / 2, 0.0, w / 2 - t + 0.001, -d / 2 + 0.012, h - t), mat),
    ]
    levels = np.linspace(0.05, h - t, n_boards + 1)[:-1]
    supports = []
    for i, z in enumerate(levels):
        parts.append(
            (_box(-w / 2 + t - 0.001, -d / 2 + 0.011, z, w / 2 - t + 0.001, d / 2, z + t), mat)
        )
        nxt = levels[i + 1] if i + 1 < len(levels) else h - t
        supports.append(((-w / 2 + t, -d / 2 + 0.012, w / 2 - t, d / 2), z + t, nxt - z - t))
    # the top of the shelf is a support too
    supports.append(((-w / 2, -d / 2, w / 2, d / 2), h, 0.6))
    return parts, (-w / 2, -d / 2, w / 2, d / 2), supports


def build_cabinet(rng: np.random.Generator, m: _Mats) -> Built:
    """Body, door fronts and handles; the top is a support."""
    w, d, h = rng.uniform(0.6, 1.4), rng.uniform(0.4, 0.55), rng.uniform(0.7, 1.1)
    body = m.make("paint", "noise", 0.08, 6.0) if rng.random() < 0.5 else m.wood()
    front = m.make("paint", "plain")
    handle = m.make("metal", "plain")
    parts: list[tuple[Primitive, Material]] = [
        (_box(-w / 2, -d / 2, 0.05, w / 2, d / 2, h), body),
        (_box(-w / 2 + 0.02, -d / 2 + 0.02, 0.0, w / 2 - 0.02, d / 2 - 0.02, 0.051), handle),
    ]
    n_doors = 2 if w > 0.8 else 1
    dw = (w - 0.04) / n_doors
    for k in range(n_doors):
        x0 = -w / 2 + 0.02 + k * dw
        parts.append(
            (_box(x0 + 0.005, d / 2 - 0.001, 0.08, x0 + dw - 0.005, d / 2 + 0.015, h - 0.03), front)
        )
        hx = x0 + dw - 0.06 if k == 0 else x0 + 0.06
        parts.append(
            (_box(hx - 0.01, d / 2 + 0.014, h - 0.25, hx + 0.01, d / 2 + 0.035, h - 0.1), handle)
        )
    return parts, (-w / 2, -d / 2, w / 2, d / 2 + 0.035), [((-w / 2, -d / 2, w / 2, d / 2), h, 0.8)]


def build_floor_lamp(rng: np.random.Generator, m: _Mats) -> Built:
    """Base disc, pole and a conical shade."""
    h = rng.uniform(1.4, 1.8)
    metal = m.make("metal", "plain")
    shade = m.make("paint", "noise", 0.15, 12.0)
    parts: list[tuple[Primitive, Material]] = [
        (Cylinder((0, 0, 0), 0.03, 0.16), metal),
        (Cylinder((0, 0, 0.029), h - 0.3, 0.015), metal),
        (Cone((0, 0, h - 0.3), 0.3, 0.22, 0.12), shade),
    ]
    return parts, (-0.22, -0.22, 0.22, 0.22), []


def build_floor_plant(rng: np.random.Generator, m: _Mats) -> Built:
    """A pot (frustum) and foliage spheres."""
    r = rng.uniform(0.15, 0.25)
    ph = rng.uniform(0.25, 0.4)
    pot = m.make("bright", "noise", 0.2, 8.0)
    leaf = m.make("green", "noise", 0.4, 15.0)
    parts: list[tuple[Primitive, Material]] = [(Cone((0, 0, 0), ph, r * 0.75, r), pot)]
    fr = r * rng.uniform(1.0, 1.4)
    parts.append((Sphere((0, 0, ph + fr * 0.8), fr), leaf))
    parts.append((Sphere((fr * 0.4, 0.0, ph + fr * 1.6), fr * 0.6), leaf))
    rr = max(r, fr)
    return parts, (-rr, -rr, rr, rr), []


def build_bin(rng: np.random.Generator, m: _Mats) -> Built:
    r, h = rng.uniform(0.12, 0.2), rng.uniform(0.3, 0.5)
    return [(Cone((0, 0, 0), h, r * 0.85, r), m.make("bright", "plain"))], (-r, -r, r, r), []


def build_ball(rng: np.random.Generator, m: _Mats) -> Built:
    r = rng.uniform(0.1, 0.16)
    return [(Sphere((0, 0, r), r), m.make("bright", "stripes", 0.6, 8.0))], (-r, -r, r, r), []


# small objects: local frame with the bottom centre at the origin; return parts, half size xy

Small = tuple[list[tuple[Primitive, Material]], float, float, float]  # parts, hx, hy, height


def small_bottle(rng: np.random.Generator, m: _Mats) -> Small:
    r, h = rng.uniform(0.03, 0.045), rng.uniform(0.18, 0.3)
    glass = m.make("bright", "plain")
    parts: list[tuple[Primitive, Material]] = [
        (Cylinder((0, 0, 0), h * 0.65, r), glass),
        (Cone((0, 0, h * 0.65 - 0.001), h * 0.2, r, r * 0.4), glass),
        (Cylinder((0, 0, h * 0.85 - 0.002), h * 0.15 + 0.002, r * 0.4), m.make("metal", "plain")),
    ]
    return parts, r, r, h


def small_cup(rng: np.random.Generator, m: _Mats) -> Small:
    r, h = rng.uniform(0.035, 0.05), rng.uniform(0.07, 0.11)
    mat = m.make("bright", "plain")
    parts: list[tuple[Primitive, Material]] = [
        (Cylinder((0, 0, 0), h, r), mat),
        (_box(r - 0.002, -0.006, h * 0.25, r + 0.025, 0.006, h * 0.8), mat),
    ]
    return parts, r + 0.025, r, h


def small_book(rng: np.random.Generator, m: _Mats) -> Small:
    w, t, h = rng.uniform(0.14, 0.22), rng.uniform(0.02, 0.06), rng.uniform(0.18, 0.28)
    mat = m.make("bright", "noise", 0.15, 20.0)
    if rng.random() < 0.6:  # upright
        return [(_box(-t / 2, -w / 2, 0, t / 2, w / 2, h), mat)], t / 2, w / 2, h
    return [(_box(-h / 2, -w / 2, 0, h / 2, w / 2, t), mat)], h / 2, w / 2, t


def small_box(rng: np.random.Generator, m: _Mats) -> Small:
    sx, sy, sz = rng.uniform(0.08, 0.3, 3)
    mat = m.make("wood", "noise", 0.2, 10.0) if rng.random() < 0.5 else m.make("bright", "plain")
    return [(_box(-sx / 2, -sy / 2, 0, sx / 2, sy / 2, sz), mat)], sx / 2, sy / 2, sz


def small_bowl(rng: np.random.Generator, m: _Mats) -> Small:
    r, h = rng.uniform(0.07, 0.12), rng.uniform(0.05, 0.08)
    return [(Cone((0, 0, 0), h, r * 0.55, r), m.make("bright", "marble", 0.4, 6.0))], r, r, h


def small_vase(rng: np.random.Generator, m: _Mats) -> Small:
    r, h = rng.uniform(0.05, 0.08), rng.uniform(0.15, 0.3)
    mat = m.make("bright", "marble", 0.5, 5.0)
    parts: list[tuple[Primitive, Material]] = [
        (Sphere((0, 0, r), r), mat),
        (Cylinder((0, 0, r), h - r, r * 0.45), mat),
    ]
    return parts, r, r, h


def small_plant(rng: np.random.Generator, m: _Mats) -> Small:
    r, ph = rng.uniform(0.05, 0.08), rng.uniform(0.08, 0.12)
    fr = r * 1.3
    parts: list[tuple[Primitive, Material]] = [
        (Cone((0, 0, 0), ph, r * 0.75, r), m.make("bright", "noise", 0.2, 10.0)),
        (Sphere((0, 0, ph + fr * 0.85), fr), m.make("green", "noise", 0.4, 25.0)),
    ]
    return parts, fr, fr, ph + 1.85 * fr


def small_lamp(rng: np.random.Generator, m: _Mats) -> Small:
    h = rng.uniform(0.3, 0.45)
    metal = m.make("metal", "plain")
    parts: list[tuple[Primitive, Material]] = [
        (Cylinder((0, 0, 0), 0.02, 0.07), metal),
        (Cylinder((0, 0, 0.019), h - 0.15, 0.008), metal),
        (Cone((0, 0, h - 0.15), 0.15, 0.12, 0.07), m.make("paint", "noise", 0.1, 15.0)),
    ]
    return parts, 0.12, 0.12, h


def small_monitor(rng: np.random.Generator, m: _Mats) -> Small:
    w = rng.uniform(0.45, 0.65)
    h = w * 0.6
    black = m.make("metal", "plain")
    parts: list[tuple[Primitive, Material]] = [
        (_box(-0.1, -0.08, 0, 0.1, 0.08, 0.015), black),
        (_box(-0.02, -0.03, 0.014, 0.02, -0.01, 0.12), black),
        (_box(-w / 2, -0.01, 0.1, w / 2, 0.02, 0.1 + h), black),
    ]
    return parts, w / 2, 0.08, 0.1 + h


SMALL_BUILDERS: dict[str, Callable[[np.random.Generator, _Mats], Small]] = {
    "bottle": small_bottle, "cup": small_cup, "book": small_book, "box": small_box,
    "bowl": small_bowl, "vase": small_vase, "plant": small_plant, "lamp": small_lamp,
}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# the generator


class _Builder:
    """Accumulates objects, footprints and wall intervals while a layout is generated."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.rng = np.random.default_rng([seed, 12345])
        self.mats = _Mats(self.rng)
        self.objects: list[SceneObject] = []
        self.footprints: list[Rect] = []
        self.wall_used: dict[int, list[tuple[float, float, float, float]]] = {}
        self.supports: list[tuple[Rect, float, float, int, str]] = []
        self.next_instance = 3  # 0 wall, 1 floor, 2 ceiling

    def add(self, cls: str, parts: list[tuple[Primitive, Material]], support: int = -1) -> int:
        iid = self.next_instance
        self.next_instance += 1
        self.objects.append(SceneObject(CLASS_ID[cls], iid, parts, support))
        return iid

    # -- room ------------------------------------------------------------------------------

    def room(self) -> Room:
        rng = self.rng
        w, d = rng.uniform(3.5, 7.0), rng.uniform(3.2, 6.0)
        h = rng.uniform(2.5, 3.0)
        if rng.random() < 0.45:
            cw, cd = w * rng.uniform(0.3, 0.5), d * rng.uniform(0.3, 0.5)
            poly = np.array([[0, 0], [w, 0], [w, d - cd], [w - cw, d - cd], [w - cw, d], [0, d]])
            rects: tuple[Rect, ...] = ((0.0, 0.0, w, d - cd), (0.0, d - cd, w - cw, d))
        else:
            poly = np.array([[0, 0], [w, 0], [w, d], [0, d]])
            rects = ((0.0, 0.0, w, d),)
        return Room(poly.astype(np.float64), rects, float(h))

    # -- wall items ------------------------------------------------------------------------

    def _wall_slot(
        self, room: Room, width: float, z0: float, z1: float, edge: int | None = None
    ) -> tuple[int, float] | None:
        """A free position (edge index, centre along the edge) for a wall item."""
        edges = room.edges()
        for _ in range(40):
            k = int(self.rng.integers(len(edges))) if edge is None else edge
            a, b = edges[k]
            length = float(np.linalg.norm(b - a))
            if length < width + 0.5:
                continue
            s = self.rng.uniform(0.25 + width / 2, length - 0.25 - width / 2)
            used = self.wall_used.setdefault(k, [])
            if any(
                s - width / 2 < u1 + 0.1 and u0 - 0.1 < s + width / 2 and z0 < v1 and v0 < z1
                for u0, u1, v0, v1 in used
            ):
                continue
            used.append((s - width / 2, s + width / 2, z0, z1))
            return k, s
        return None

    @staticmethod
    def _edge_frame(room: Room, k: int, s: float) -> tuple[float, np.ndarray]:
        a, b = room.edges()[k]
        e = (b - a) / np.linalg.norm(b - a)
        return math.atan2(e[1], e[0]), np.array([*(a + e * s), 0.0])

    def wall_items(self, room: Room) -> None:
        rng, m = self.rng, self.mats
        # door: a thin box set into the wall (half in the wall), with a handle
        slot = self._wall_slot(room, 0.9, 0.0, 2.05)
        if slot is not None:
            yaw, t = self._edge_frame(room, *slot)
            mat = m.wood() if rng.random() < 0.6 else m.make("paint", "plain")
            parts: list[tuple[Primitive, Material]] = [
                (transform(_box(-0.45, -0.03, 0.0, 0.45, 0.03, 2.05), yaw, t), mat),
                (transform(Sphere((0.36, 0.06, 1.0), 0.03), yaw, t), m.make("metal", "plain")),
            ]
            self.add("door", parts)
            self.footprints.append(_local_rect_to_world((-0.55, 0.0, 0.55, 1.0), yaw, t))
        # windows (with a sill and sometimes a radiator below)
        for _ in range(int(rng.integers(1, 3))):
            self.window(room)
        # pictures
        for _ in range(int(rng.integers(1, 4))):
            self.picture(room)

    def window(self, room: Room, edges: list[int] | None = None) -> None:
        """One try at a window (glass, sill, and 60 % of the time a radiator below it) on a free
        stretch of wall (of a wall drawn from ``edges`` when given)."""
        rng, m = self.rng, self.mats
        ww = rng.uniform(0.8, 1.5)
        z1 = min(2.2, room.height - 0.25)
        edge = None if edges is None else edges[int(rng.integers(len(edges)))]
        slot = self._wall_slot(room, ww + 0.1, 0.0, z1, edge=edge)
        if slot is None:
            return
        yaw, t = self._edge_frame(room, *slot)
        frame = m.make("paint", "plain")
        glass = Material(
            "noise", (0.55, 0.7, 0.85), (0.8, 0.9, 1.0), 3.0, int(rng.integers(1 << 20))
        )
        parts: list[tuple[Primitive, Material]] = [
            (transform(_box(-ww / 2, -0.02, 0.9, ww / 2, 0.02, z1), yaw, t), glass),
            (transform(_box(-ww / 2 - 0.05, -0.02, 0.86, ww / 2 + 0.05, 0.08, 0.9), yaw, t), frame),
        ]
        self.add("window", parts)
        if rng.random() < 0.6:
            rad = _box(-ww / 2 + 0.05, 0.0, 0.15, ww / 2 - 0.05, 0.1, 0.65)
            self.add("radiator", [(transform(rad, yaw, t), m.make("paint", "stripes", 0.1, 20.0))])
            self.footprints.append(_local_rect_to_world((-ww / 2, 0.0, ww / 2, 0.12), yaw, t))

    def picture(self, room: Room) -> None:
        """One try at a picture on a free stretch of wall, 1.4 to 1.7 m high at its centre."""
        rng, m = self.rng, self.mats
        pw, ph = rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.7)
        zc = rng.uniform(1.4, 1.7)
        if zc + ph / 2 > room.height - 0.1:
            return
        slot = self._wall_slot(room, pw, zc - ph / 2, zc + ph / 2)
        if slot is None:
            return
        yaw, t = self._edge_frame(room, *slot)
        pat = str(rng.choice(["marble", "stripes", "noise"]))
        pic = _box(-pw / 2, -0.01, zc - ph / 2, pw / 2, 0.02, zc + ph / 2)
        self.add("picture", [(transform(pic, yaw, t), m.make("bright", pat, 0.6, 6.0))])

    # -- furniture -------------------------------------------------------------------------

    def _fits(self, room: Room, r: Rect, gap: float = 0.05) -> bool:
        xs = np.linspace(r[0], r[2], 6)
        ys = np.linspace(r[1], r[3], 6)
        g = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
        if not room.contains_2d(g, margin=0.01).all():
            return False
        return not any(_rect_overlap(r, f, gap) for f in self.footprints)

    def _commit(self, cls: str, built: Built, yaw: float, t: np.ndarray) -> int:
        parts, _, supports = built
        iid = self.add(cls, [(transform(p, yaw, t), mt) for p, mt in parts])
        for rect, z, clear in supports:
            self.supports.append((_local_rect_to_world(rect, yaw, t), z, clear, iid, cls))
        return iid

    def place_against_wall(self, room: Room, cls: str, built: Built, tries: int = 60) -> bool:
        """Place a built piece with its back (local -y) to a random wall."""
        edges = room.edges()
        fp = built[1]
        w, d = fp[2] - fp[0], fp[3] - fp[1]
        for _ in range(tries):
            k = int(self.rng.integers(len(edges)))
            a, b = edges[k]
            length = float(np.linalg.norm(b - a))
            if length < w + 0.1:
                continue
            s = self.rng.uniform(w / 2 + 0.02, length - w / 2 - 0.02)
            yaw, t = self._edge_frame(room, k, s)
            t = t + np.array(
                [*_rot2(yaw, np.array([0.0, WALL_GAP + d / 2 - (fp[1] + fp[3]) / 2])), 0.0]
            )
            world = _local_rect_to_world(fp, yaw, t)
            if self._fits(room, world):
                self.footprints.append(world)
                self._commit(cls, built, yaw, t)
                return True
        return False

    def place_free(
        self, room: Room, cls: str, built: Built, tries: int = 60, margin: float = 0.5
    ) -> tuple[float, np.ndarray] | None:
        """Place a built piece on free floor, ``margin`` from the walls, at a 90-degree yaw."""
        lo, hi = room.bounds()
        fp = built[1]
        for _ in range(tries):
            yaw = float(self.rng.integers(4)) * math.pi / 2
            t = np.array([self.rng.uniform(lo[0], hi[0]), self.rng.uniform(lo[1], hi[1]), 0.0])
            world = _local_rect_to_world(fp, yaw, t)
            grown = (world[0] - margin, world[1] - margin, world[2] + margin, world[3] + margin)
            if self._fits(room, grown, gap=0.0) and self._fits(room, world, gap=margin):
                self.footprints.append(world)
                self._commit(cls, built, yaw, t)
                return yaw, t
        return None

    def dining_set(self, room: Room) -> None:
        """A table on free floor with chairs around it, facing it."""
        rng = self.rng
        w, d = rng.uniform(0.8, 1.6), rng.uniform(0.7, 1.0)
        table = build_table(rng, self.mats, w, d, rng.uniform(0.72, 0.78))
        chairs = [build_chair(rng, self.mats) for _ in range(4)]
        # total footprint including chairs pulled out 0.1 m under the table edge
        cs = max(c[1][2] - c[1][0] for c in chairs)
        full = (-w / 2, -d / 2 - cs + 0.1, w / 2, d / 2 + cs - 0.1)
        placed = self.place_free(room, "table", (table[0], full, table[2]), margin=0.45)
        if placed is None:
            return
        yaw, t = placed
        for ch, (lx, ly, lyaw) in zip(
            chairs,
            (
                (0.0, -d / 2 - cs / 2 + 0.1, 0.0),
                (0.0, d / 2 + cs / 2 - 0.1, math.pi),
                (-w / 2 + cs / 2, -d / 2 - cs / 2 + 0.1, 0.0),
                (w / 2 - cs / 2, d / 2 + cs / 2 - 0.1, math.pi),
            ),
        ):
            if (lx != 0.0 and w < 1.3) or rng.random() < 0.15:
                continue
            off = np.array([*_rot2(yaw, np.array([lx, ly])), 0.0])
            self._commit("chair", (ch[0], ch[1], []), yaw + lyaw, t + off)

    def desk_set(self, room: Room) -> None:
        """A desk against a wall with a chair in front and a monitor on it."""
        rng = self.rng
        desk = build_desk(rng, self.mats)
        chair = build_chair(rng, self.mats)
        fp = desk[1]
        dw, dd = fp[2] - fp[0], fp[3] - fp[1]
        cs = chair[1][2] - chair[1][0]
        # footprint includes the chair in front of the desk (local +y)
        full = (fp[0], fp[1], fp[2], fp[3] + cs * 0.7)
        n_before = len(self.objects)
        if not self.place_against_wall(room, "desk", (desk[0], full, desk[2])):
            return
        desk_obj = self.objects[n_before]
        lo, hi = desk_obj.aabb()
        top_part = desk_obj.parts[0][0]
        yaw = float(top_part.yaw) if isinstance(top_part, Box) else 0.0
        centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
        back = centre - np.array([*_rot2(yaw, np.array([0.0, dd / 2 - 0.12])), 0.0])
        mon = small_monitor(rng, self.mats)
        top = hi[2]
        self.add(
            "monitor",
            [(transform(p, yaw, back + [0, 0, top]), mt) for p, mt in mon[0]],
            desk_obj.instance_id,
        )
        # shrink the desk's support so small objects keep clear of the monitor
        for i, sup in enumerate(self.supports):
            if sup[3] == desk_obj.instance_id:
                r = _local_rect_to_world((-dw / 2, -dd / 2 + 0.25, dw / 2, dd / 2), yaw, centre)
                self.supports[i] = (r, sup[1], sup[2], sup[3], sup[4])
        front = centre + np.array(
            [*_rot2(yaw, np.array([rng.uniform(-0.2, 0.2) * dw, dd / 2 + cs / 2 - 0.15])), 0.0]
        )
        self._commit("chair", (chair[0], chair[1], []), yaw + math.pi, front)

    def furniture(self, room: Room) -> None:
        rng, m = self.rng, self.mats
        area = float(sum((r[2] - r[0]) * (r[3] - r[1]) for r in room.rects))
        self.place_against_wall(room, "shelf", build_shelf(rng, m))
        if rng.random() < 0.5:
            self.place_against_wall(room, "shelf", build_shelf(rng, m))
        if area > 14 and rng.random() < 0.5:
            self.place_against_wall(room, "bed", build_bed(rng, m))
        else:
            self.place_against_wall(room, "sofa", build_sofa(rng, m))
        self.desk_set(room)
        for _ in range(int(rng.integers(1, 3))):
            self.place_against_wall(room, "cabinet", build_cabinet(rng, m))
        self.dining_set(room)
        if rng.random() < 0.7:
            self.place_against_wall(room, "lamp", build_floor_lamp(rng, m))
        for _ in range(int(rng.integers(1, 3))):
            self.place_against_wall(room, "plant", build_floor_plant(rng, m))
        self.place_against_wall(room, "bin", build_bin(rng, m))
        if rng.random() < 0.5:
            self.place_against_wall(room, "ball", build_ball(rng, m))

    # -- small objects on supports ----------------------------------------------------------

    def small_objects(self) -> None:
        rng = self.rng
        for rect, z, clear, sid, scls in list(self.supports):
            if scls in ("sofa", "bed"):
                choices, counts = ["pillow"], int(rng.integers(1, 3))
            elif scls == "shelf":
                choices, counts = ["book", "bottle", "box", "vase", "cup", "plant", "bowl"], 3
            else:
                choices = ["bottle", "cup", "book", "box", "bowl", "vase", "plant", "lamp"]
                counts = int(rng.integers(1, 4))
            taken: list[Rect] = []
            for _ in range(counts):
                cls = str(rng.choice(choices))
                if cls == "pillow":
                    pw = rng.uniform(0.35, 0.5)
                    mat = self.mats.make("fabric", "noise", 0.3, 12.0)
                    sm: Small = (
                        [(_box(-pw / 2, -0.07, 0, pw / 2, 0.07, 0.3), mat)],
                        pw / 2,
                        0.07,
                        0.3,
                    )
                else:
                    sm = SMALL_BUILDERS[cls](rng, self.mats)
                parts, hx, hy, h = sm
                if h > clear - 0.02:
                    continue
                for _ in range(15):
                    yaw = float(rng.integers(4)) * math.pi / 2
                    ex, ey = (hx, hy) if yaw in (0.0, math.pi) else (hy, hx)
                    if rect[2] - rect[0] < 2 * ex + 0.04 or rect[3] - rect[1] < 2 * ey + 0.04:
                        break
                    cx = rng.uniform(rect[0] + ex + 0.02, rect[2] - ex - 0.02)
                    cy = rng.uniform(rect[1] + ey + 0.02, rect[3] - ey - 0.02)
                    fp = (cx - ex, cy - ey, cx + ex, cy + ey)
                    if any(_rect_overlap(fp, o, 0.01) for o in taken):
                        continue
                    taken.append(fp)
                    t = np.array([cx, cy, z])
                    self.add(cls, [(transform(p, yaw, t), mt) for p, mt in parts], sid)
                    break

    def lights(self, room: Room) -> tuple[np.ndarray, np.ndarray]:
        n = int(self.rng.integers(2, 4))
        pts = []
        for i in range(n):
            r = room.rects[i % len(room.rects)]
            pts.append(
                [
                    self.rng.uniform(r[0] + 0.5, r[2] - 0.5)
                    if r[2] - r[0] > 1
                    else (r[0] + r[2]) / 2,
                    self.rng.uniform(r[1] + 0.5, r[3] - 0.5)
                    if r[3] - r[1] > 1
                    else (r[1] + r[3]) / 2,
                    room.height - 0.3,
                ]
            )
        return np.asarray(pts, dtype=np.float64), self.rng.uniform(0.35, 0.6, n)


def generate_layout(seed: int) -> Layout:
    """The layout of the scene with ``seed``: room, wall items, furniture, small objects, lights."""
    b = _Builder(seed)
    room = b.room()
    wall = b.mats.make("paint", str(b.rng.choice(["noise", "plain", "stripes"])), 0.06, 3.0)
    floor = b.mats.wood() if b.rng.random() < 0.6 else b.mats.make("paint", "tiles", 0.3, 2.0)
    ceiling = Material("noise", (0.93, 0.93, 0.9), (0.85, 0.85, 0.83), 5.0, int(b.rng.integers(99)))
    b.wall_items(room)
    b.furniture(room)
    b.small_objects()
    lp, lw = b.lights(room)
    return Layout(seed, room, wall, floor, ceiling, b.objects, lp, lw)
