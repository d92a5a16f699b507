"""A multi-room building floor (issue #15): a large synthetic RGB-D scene with exact ground truth.

World frame: z up, floor at ``z = 0``, metres; the floor's outer rectangle (the inner faces of the
exterior walls) is ``[0, W] x [0, D]`` with ``(W, D) = size``, the ceiling at
:data:`FLOOR_HEIGHT`. Camera poses are camera-to-world, OpenCV axes.

Everything is a deterministic function of ``(seed, rooms, size)``:

* **Plan** (:func:`generate_plan`): the rectangle is cut into rows (south to north) and every row
  into rooms, each at least :data:`MIN_ROOM_SIDE` on a side, by interior walls
  :data:`WALL_THICKNESS` thick (centred on the cut lines). The rooms are visited in a snake
  order (row 0 west to east, row 1 east to west, ...); consecutive rooms of the snake are joined
  by a door opening (:data:`DOOR_WIDTH` x :data:`DOOR_HEIGHT`), so every room is reachable, and
  some other rooms of adjacent rows get an extra door. The exterior walls are closed.
* **Geometry**: the exterior walls, floor and ceiling are the inward-facing shell of
  :func:`~uniffield.data.synthetic.geometry.room_meshes` over the outer rectangle; every interior
  wall is a set of boxes (solid pieces below and above door height, a lintel over each door),
  cut so that neighbouring boxes share whole faces, which are then dropped from the mesh. Every
  room is furnished by the single-room generator's :class:`~uniffield.data.synthetic.layout.
  _Builder` (furniture along the walls and on free floor, small objects on supports, ceiling
  lights; two sets in rooms over :data:`LARGE_ROOM_AREA`), with windows only on exterior walls
  and nothing in front of a door.
* **Scan path** (:class:`ScanPath`): a polyline through waypoints in every room (a start, one
  wandering point per room, an end) that crosses each door straight along its axis through the
  door's centre (from :data:`DOOR_APPROACH` before the wall to as far after it), with its
  corners rounded by circular arcs of up to :data:`TURN_RADIUS` (the arcs leave the middle
  :data:`DOOR_STRAIGHT` on either side of a door straight); at least
  :data:`PATH_WALL_CLEARANCE` from every wall (checked), and the furniture keeps
  :data:`FURNITURE_CLEARANCE` from it. The camera at about :data:`CAMERA_HEIGHT` looks along the
  path (a look-ahead heading) with a sweeping yaw (calmed near the doors) and a slight downward
  pitch; frames are spaced evenly along the path.

Frames are rendered on demand by the Open3D ray caster of
:mod:`uniffield.data.synthetic.render` (the scene is built once, on the first frame).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.synthetic.geometry import SceneMesh, SceneSDF, build_scene_mesh
from uniffield.data.synthetic.layout import (
    CLASS_ID,
    CLASS_NAMES,
    Layout,
    ObjectInfo,
    Rect,
    Room,
    SceneObject,
    _Builder,
    _Mats,
    _rect_overlap,
)
from uniffield.data.synthetic.materials import Material
from uniffield.data.synthetic.paths import look_pose
from uniffield.data.synthetic.primitives import Primitive, box_from_bounds
from uniffield.data.synthetic.scene import (
    BOUNDS_MARGIN,
    DEFAULT_FX,
    DEFAULT_WIDTH,
    _check_int,
    _check_pos_float,
)
from uniffield.errors import ConfigError, InputError
from uniffield.types import Camera, Mesh, RGBDFrame, VoxelGrid

#: Floor-to-ceiling height, metres.
FLOOR_HEIGHT = 2.7
#: Interior wall thickness, metres.
WALL_THICKNESS = 0.1
#: Door opening width and height, metres.
DOOR_WIDTH, DOOR_HEIGHT = 0.9, 2.1
#: Smallest room side (wall face to wall face), metres.
MIN_ROOM_SIDE = 3.0
#: Smallest distance from a door's centre to the corners of the rooms it joins, metres.
DOOR_CORNER_MARGIN = 1.0
#: Waypoints inside a room keep this far from its walls, metres.
WAYPOINT_MARGIN = 1.0
#: The path crosses a door straight from this far before the wall to as far after it, metres.
DOOR_APPROACH = 1.2
#: The middle part of a door crossing that stays straight (this far on either side), metres.
DOOR_STRAIGHT = 0.6
#: Largest radius of the arcs that round the path's corners, metres.
TURN_RADIUS = 1.5
#: Smallest distance from the camera path to any wall, metres (the generator's guarantee).
PATH_WALL_CLEARANCE = 0.3
#: Furniture footprints keep this far from the camera path and door openings, metres.
FURNITURE_CLEARANCE = 0.5
#: The camera heads from the path point this far behind to the one this far ahead, metres.
LOOK_BEHIND, LOOK_AHEAD = 0.5, 1.0
#: Rooms larger than this (square metres) get two sets of furniture.
LARGE_ROOM_AREA = 50.0
#: Nominal camera height, metres.
CAMERA_HEIGHT = 1.4
#: Spacing of the dense path samples, metres.
PATH_STEP = 0.02
#: Faces of the wall boxes whose centroid, moved this far along the face normal, is inside a
#: wall are shared between boxes (never visible) and dropped, metres.
WALL_FACE_OFFSET = 2e-3
#: Bump when the generated content changes.
GENERATOR_VERSION = 1

#: Block size of :class:`FloorSDF` evaluations, metres.
FLOOR_SDF_CELL = 1.0

_PATH_TRIES = 12


# ---------------------------------------------------------------------------------------------
# the floor plan


@dataclass(frozen=True)
class PlanRoom:
    """A rectangular room of the plan.

    Args:
        index: room index (position in :attr:`FloorPlan.rooms`).
        row: row index, south to north.
        col: column index within the row, west to east.
        rect: ``(x0, y0, x1, y1)`` interior (wall faces), metres.
        exterior: whether the south, east, north and west walls are exterior walls (the order of
            :meth:`Room.edges` of :attr:`room`).
        height: floor-to-ceiling height, metres.
    """

    index: int
    row: int
    col: int
    rect: Rect
    exterior: tuple[bool, bool, bool, bool]
    height: float = FLOOR_HEIGHT

    @property
    def room(self) -> Room:
        """The room as a single-room :class:`Room` (CCW polygon from ``(x0, y0)``)."""
        x0, y0, x1, y1 = self.rect
        poly = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)
        return Room(poly, (self.rect,), self.height)

    @property
    def center(self) -> np.ndarray:
        """``(2,)`` centre of the floor rectangle."""
        x0, y0, x1, y1 = self.rect
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])


@dataclass(frozen=True)
class Door:
    """A door opening in an interior wall.

    Args:
        center: ``(x, y)`` on the wall's centre line, metres.
        axis: the axis it is crossed along: 0 (a wall running along y) or 1 (along x).
        rooms: the two rooms it joins ``(a, b)``; ``a`` is on the low side of ``axis``.
        width: opening width, metres.
        height: opening height, metres.
    """

    center: tuple[float, float]
    axis: int
    rooms: tuple[int, int]
    width: float = DOOR_WIDTH
    height: float = DOOR_HEIGHT


@dataclass(frozen=True)
class WallLine:
    """One straight interior wall, with its door openings.

    Args:
        axis: the axis it runs along (0: x, 1: y).
        coord: its centre line's coordinate on the other axis, metres.
        start: first end along ``axis``, metres.
        end: second end, metres.
        gaps: door openings ``(lo, hi)`` along ``axis``.
        breaks: extra cut positions along ``axis`` (where other walls meet its faces).
    """

    axis: int
    coord: float
    start: float
    end: float
    gaps: tuple[tuple[float, float], ...] = ()
    breaks: tuple[float, ...] = ()

    def _pieces(self) -> list[tuple[float, float, bool]]:
        """``(lo, hi, is_gap)`` intervals along the axis between all cut positions."""
        cuts = {self.start, self.end}
        cuts.update(g for gap in self.gaps for g in gap)
        cuts.update(b for b in self.breaks if self.start < b < self.end)
        pts = sorted(cuts)
        out = []
        for u, v in zip(pts[:-1], pts[1:]):
            if v - u > 1e-9:
                gap = any(g0 - 1e-9 <= u and v <= g1 + 1e-9 for g0, g1 in self.gaps)
                out.append((u, v, gap))
        return out

    def _rect(self, u: float, v: float, thickness: float) -> Rect:
        c0, c1 = self.coord - thickness / 2, self.coord + thickness / 2
        return (u, c0, v, c1) if self.axis == 0 else (c0, u, c1, v)

    def boxes(self, thickness: float, height: float, door_height: float) -> list[Primitive]:
        """Axis-aligned boxes of the wall: every solid interval split at door height, a lintel
        over every opening; neighbouring boxes share whole faces."""
        out: list[Primitive] = []
        for u, v, gap in self._pieces():
            x0, y0, x1, y1 = self._rect(u, v, thickness)
            zs = [(door_height, height)] if gap else [(0.0, door_height), (door_height, height)]
            for z0, z1 in zs:
                out.append(box_from_bounds((x0, y0, z0), (x1, y1, z1)))
        return out

    def solid_rects(self, thickness: float) -> list[Rect]:
        """2D footprints ``(x0, y0, x1, y1)`` of the wall at floor level (openings left out)."""
        return [self._rect(u, v, thickness) for u, v, gap in self._pieces() if not gap]


@dataclass
class FloorPlan:
    """Rooms, doors and interior walls of a floor.

    Args:
        size: ``(W, D)`` of the outer rectangle, metres.
        height: floor-to-ceiling height, metres.
        thickness: interior wall thickness, metres.
        rooms: the rooms.
        doors: the door openings.
        walls: the interior walls.
        order: room indices in the scan's (snake) order.
        path_doors: ``len(order) - 1`` door indices; ``path_doors[j]`` joins ``order[j]`` and
            ``order[j + 1]``.
    """

    size: tuple[float, float]
    height: float
    thickness: float
    rooms: list[PlanRoom]
    doors: list[Door]
    walls: list[WallLine]
    order: list[int]
    path_doors: list[int]

    def wall_rects(self) -> list[Rect]:
        """2D footprints of every interior wall at floor level (door openings left out)."""
        return [r for w in self.walls for r in w.solid_rects(self.thickness)]

    def wall_distance(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)`` distance (metres) from ``(N, 2)`` points to the nearest wall at floor level
        (interior walls and the exterior walls); 0 inside a wall or outside the floor."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        w, d = self.size
        out = np.minimum.reduce([p[:, 0], w - p[:, 0], p[:, 1], d - p[:, 1]])
        out = np.maximum(out, 0.0)
        for x0, y0, x1, y1 in self.wall_rects():
            dx = np.maximum.reduce([x0 - p[:, 0], np.zeros(len(p)), p[:, 0] - x1])
            dy = np.maximum.reduce([y0 - p[:, 1], np.zeros(len(p)), p[:, 1] - y1])
            out = np.minimum(out, np.hypot(dx, dy))
        return out

    def free_mask(self, res: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """Floor cells not covered by a wall, at floor level.

        Returns:
            ``(free (X, Y) bool, origin (2,))``; cell ``(i, j)`` has centre
            ``origin + (i + 0.5, j + 0.5) * res``.
        """
        w, d = self.size
        nx, ny = int(math.ceil(w / res)), int(math.ceil(d / res))
        xs, ys = (np.arange(nx) + 0.5) * res, (np.arange(ny) + 0.5) * res
        free = np.ones((nx, ny), dtype=bool)
        free &= (xs <= w)[:, None] & (ys <= d)[None, :]
        for x0, y0, x1, y1 in self.wall_rects():
            ix = (xs >= x0) & (xs <= x1)
            iy = (ys >= y0) & (ys <= y1)
            free[np.ix_(ix, iy)] = False
        return free, np.zeros(2)

    def room_of(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)`` int room index of ``(N, 2)`` points (-1: in a wall, a door or outside)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(p), -1, dtype=np.int64)
        for r in self.rooms:
            x0, y0, x1, y1 = r.rect
            inside = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
            out[inside] = r.index
        return out

    def reachable(self, start: int = 0) -> set[int]:
        """Rooms reachable from room ``start`` through the doors (a graph search)."""
        seen, todo = {start}, [start]
        while todo:
            a = todo.pop()
            for door in self.doors:
                if a in door.rooms:
                    b = door.rooms[1] if door.rooms[0] == a else door.rooms[0]
                    if b not in seen:
                        seen.add(b)
                        todo.append(b)
        return seen


def plan_rows(rooms: int, size: tuple[float, float]) -> list[int]:
    """Rooms per row (south to north) of the most nearly square grid of rooms that fits.

    Raises:
        ConfigError: naming ``dataset.size`` when ``rooms`` rooms of at least
            :data:`MIN_ROOM_SIDE` do not fit.
    """
    w, d = size
    cell = MIN_ROOM_SIDE + WALL_THICKNESS
    best: tuple[float, list[int]] | None = None
    for r in range(1, min(rooms, int(d // cell)) + 1):
        counts = [rooms // r + (1 if i < rooms % r else 0) for i in range(r)]
        if max(counts) * cell > w + 1e-9:
            continue
        score = sum(abs(math.log((w / c) / (d / r))) for c in counts) / r
        if best is None or score < best[0] - 1e-12:
            best = (score, counts)
    if best is None:
        raise ConfigError(
            f"dataset.size: a {w:g} x {d:g} m floor cannot hold {rooms} rooms of at least "
            f"{MIN_ROOM_SIDE:g} m a side (plus {WALL_THICKNESS:g} m walls); enlarge dataset.size "
            "or lower dataset.rooms"
        )
    return best[1]


def _split(rng: np.random.Generator, length: float, n: int, min_len: float) -> np.ndarray:
    """``(n + 1,)`` cut positions from 0 to ``length``, jittered, every piece ``>= min_len``."""
    uniform = np.full(n, length / n)
    weights = 1.0 + rng.uniform(-0.3, 0.3, n)
    dev = length * weights / weights.sum() - uniform
    short = uniform + dev < min_len
    lam = 1.0
    if short.any():
        lam = float(np.clip(np.min((uniform[short] - min_len) / -dev[short]), 0.0, 1.0))
    cuts = np.concatenate([[0.0], np.cumsum(uniform + lam * dev)])
    cuts[-1] = length
    return cuts


def _door_range(lo: float, hi: float, prefer: float = 0.0) -> tuple[float, float]:
    """``[lo + prefer, hi - prefer]`` when not empty, else ``[lo, hi]``."""
    if hi - lo >= 2 * prefer:
        return lo + prefer, hi - prefer
    return lo, hi


def generate_plan(seed: int, rooms: int = 6, size: tuple[float, float] = (30.0, 20.0)) -> FloorPlan:
    """The floor plan of ``seed``: rows of rooms, the snake order, doors and interior walls.

    Args:
        seed: generator seed.
        rooms: number of rooms (``>= 2``).
        size: ``(W, D)`` of the outer rectangle, metres.

    Returns:
        The :class:`FloorPlan`.
    """
    rng = np.random.default_rng([seed, 0xF100])
    w, d = float(size[0]), float(size[1])
    t, m = WALL_THICKNESS, DOOR_CORNER_MARGIN
    counts = plan_rows(rooms, (w, d))
    nr = len(counts)
    cell = MIN_ROOM_SIDE + t
    ys = _split(rng, d, nr, cell)
    xs_rows = [_split(rng, w, c, cell) for c in counts]
    plan_rooms: list[PlanRoom] = []
    grid: list[list[int]] = []
    for k, c in enumerate(counts):
        xs = xs_rows[k]
        y0 = ys[k] + (t / 2 if k > 0 else 0.0)
        y1 = ys[k + 1] - (t / 2 if k < nr - 1 else 0.0)
        grid.append([])
        for i in range(c):
            x0 = xs[i] + (t / 2 if i > 0 else 0.0)
            x1 = xs[i + 1] - (t / 2 if i < c - 1 else 0.0)
            ext = (k == 0, i == c - 1, k == nr - 1, i == 0)
            grid[k].append(len(plan_rooms))
            plan_rooms.append(PlanRoom(len(plan_rooms), k, i, (x0, y0, x1, y1), ext))

    order = [ri for k in range(nr) for ri in (grid[k] if k % 2 == 0 else grid[k][::-1])]
    doors: list[Door] = []
    gaps: dict[tuple[int, ...], list[tuple[float, float]]] = {}

    def add_door(a: PlanRoom, b: PlanRoom, rand_lo: float, rand_hi: float) -> int:
        if a.row == b.row:  # a wall running along y between columns
            lo, hi = (a, b) if a.col < b.col else (b, a)
            x = float(xs_rows[a.row][hi.col])
            y = float(rng.uniform(rand_lo, rand_hi))
            doors.append(Door((x, y), 0, (lo.index, hi.index)))
            key: tuple[int, ...] = (0, a.row, hi.col)
            c = y
        else:  # a wall running along x between rows
            lo, hi = (a, b) if a.row < b.row else (b, a)
            x = float(rng.uniform(rand_lo, rand_hi))
            y = float(ys[hi.row])
            doors.append(Door((x, y), 1, (lo.index, hi.index)))
            key, c = (1, hi.row), x
        gaps.setdefault(key, []).append((c - DOOR_WIDTH / 2, c + DOOR_WIDTH / 2))
        return len(doors) - 1

    path_doors = []
    for p_i, q_i in zip(order[:-1], order[1:]):
        p, q = plan_rooms[p_i], plan_rooms[q_i]
        if p.row == q.row:
            lo, hi = p.rect[1] + m, p.rect[3] - m
        else:  # the rooms at the same end of two rows: keep off their other doors' walls
            o0, o1 = max(p.rect[0], q.rect[0]), min(p.rect[2], q.rect[2])
            lo, hi = _door_range(o0 + m, o1 - m, prefer=1.0)
        path_doors.append(add_door(p, q, lo, hi))
    joined = {frozenset(dr.rooms) for dr in doors}
    for k in range(nr - 1):
        for a_i in grid[k]:
            for b_i in grid[k + 1]:
                a, b = plan_rooms[a_i], plan_rooms[b_i]
                o0, o1 = max(a.rect[0], b.rect[0]) + m, min(a.rect[2], b.rect[2]) - m
                if frozenset((a_i, b_i)) in joined or o1 - o0 < 0.5:
                    continue
                if rng.random() < 0.5:
                    add_door(a, b, o0, o1)

    walls: list[WallLine] = []
    for k in range(1, nr):
        junctions = [float(x) for kk in (k - 1, k) for x in xs_rows[kk][1:-1]]
        breaks = tuple(sorted(x + s * t / 2 for x in junctions for s in (-1, 1)))
        walls.append(WallLine(0, float(ys[k]), 0.0, w, tuple(sorted(gaps.get((1, k), []))), breaks))
    for k in range(nr):
        y0 = float(ys[k]) + t / 2 if k > 0 else 0.0
        y1 = float(ys[k + 1]) - t / 2 if k < nr - 1 else d
        for i in range(1, counts[k]):
            g = tuple(sorted(gaps.get((0, k, i), [])))
            walls.append(WallLine(1, float(xs_rows[k][i]), y0, y1, g))
    return FloorPlan((w, d), FLOOR_HEIGHT, t, plan_rooms, doors, walls, order, path_doors)


# ---------------------------------------------------------------------------------------------
# the scan path


def _line(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    """Points ``(n, 2)`` from ``a`` (excluded) to ``b`` (included), about ``step`` apart."""
    n = max(1, int(math.ceil(float(np.linalg.norm(b - a)) / step)))
    return a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a)


def fillet_polyline(
    pts: np.ndarray, allow: np.ndarray, radius: float = TURN_RADIUS, step: float = PATH_STEP
) -> np.ndarray:
    """Dense points ``(M, 2)``, about ``step`` apart, of a polyline whose corners are rounded by
    circular arcs (tangent to both segments; the curve is G1).

    Args:
        pts: ``(K, 2)`` corner points, metres (consecutive points distinct).
        allow: ``(K - 1,)`` how much of each end of segment ``i`` an arc may take, metres.
        radius: largest arc radius, metres (smaller where the segments are short).
        step: sample spacing, metres.
    """
    p = np.asarray(pts, dtype=np.float64)
    out = [p[:1]]
    cur = p[0]
    for i in range(1, len(p) - 1):
        u1 = p[i] - p[i - 1]
        u2 = p[i + 1] - p[i]
        u1, u2 = u1 / np.linalg.norm(u1), u2 / np.linalg.norm(u2)
        turn = math.atan2(u1[0] * u2[1] - u1[1] * u2[0], float(u1 @ u2))  # signed, radians
        if abs(turn) < 1e-6:
            continue
        half = math.tan(abs(turn) / 2)
        tl = min(radius * half, float(allow[i - 1]), float(allow[i]))
        a, b = p[i] - tl * u1, p[i] + tl * u2
        r = tl / half
        left = np.array([-u1[1], u1[0]]) * math.copysign(1.0, turn)
        centre = a + r * left
        a0 = math.atan2(a[1] - centre[1], a[0] - centre[0])
        n = max(2, int(math.ceil(r * abs(turn) / step)))
        ang = a0 + np.linspace(0.0, turn, n + 1)[1:]
        out.append(_line(cur, a, step))
        out.append(centre + r * np.stack([np.cos(ang), np.sin(ang)], 1))
        cur = b
    out.append(_line(cur, p[-1], step))
    return np.concatenate(out)


@dataclass
class ScanPath:
    """The camera path: a dense 2D curve and the camera's look-around parameters.

    Args:
        xy: ``(M, 2)`` dense floor positions, about :data:`PATH_STEP` apart, metres.
        door_s: arc length (metres) at every door crossing, in path order.
        sweep_period: yaw sweep period along the path, metres.
        sweep_amplitude: yaw sweep amplitude, radians (calmed to 0 at doors).
        phases: ``(3,)`` phases of the yaw sweep, pitch and height oscillations, radians.
    """

    xy: np.ndarray
    door_s: np.ndarray
    sweep_period: float = 7.0
    sweep_amplitude: float = 0.7
    phases: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def s(self) -> np.ndarray:
        """``(M,)`` arc length of every dense point, metres."""
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        """Path length, metres."""
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> np.ndarray:
        """``(N, 2)`` floor positions at arc lengths ``s`` ``(N,)`` (clipped to the path)."""
        arc = self.s
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, arc[-1])
        return np.stack([np.interp(s, arc, self.xy[:, 0]), np.interp(s, arc, self.xy[:, 1])], 1)

    def poses(self, num_frames: int) -> np.ndarray:
        """``(num_frames, 4, 4)`` float64 camera-to-world poses (OpenCV axes), evenly spaced
        along the path from its start to its end; the orientation is a function of the arc
        length only, so the views do not depend on ``num_frames`` beyond where they are."""
        length = self.length
        s = np.linspace(0.0, length, num_frames) if num_frames > 1 else np.zeros(1)
        pos = self.at(s)
        tang = self.at(s + LOOK_AHEAD) - self.at(s - LOOK_BEHIND)
        heading = np.arctan2(tang[:, 1], tang[:, 0])
        if len(self.door_s):
            near = np.min(np.abs(s[:, None] - self.door_s[None, :]), axis=1)
        else:
            near = np.full(len(s), np.inf)
        calm = np.clip((near - 0.3) / 1.5, 0.0, 1.0)
        calm = calm * calm * (3.0 - 2.0 * calm)  # smoothstep: no sweep right at a door
        ph = self.phases
        yaw = heading + self.sweep_amplitude * calm * np.sin(
            2 * math.pi * s / self.sweep_period + ph[0]
        )
        pitch = -0.2 + 0.08 * np.sin(2 * math.pi * s / 9.0 + ph[1])
        z = CAMERA_HEIGHT + 0.05 * np.sin(2 * math.pi * s / 7.0 + ph[2])
        out = np.empty((len(s), 4, 4))
        for f in range(len(s)):
            out[f] = look_pose(np.array([pos[f, 0], pos[f, 1], z[f]]), yaw[f], pitch[f])
        return out


def _inset(rect: Rect, margin: float) -> Rect:
    x0, y0, x1, y1 = rect
    mx = min(margin, (x1 - x0) / 2)
    my = min(margin, (y1 - y0) / 2)
    return (x0 + mx, y0 + my, x1 - mx, y1 - my)


def _door_frame(plan: FloorPlan, door: Door, towards: int) -> tuple[np.ndarray, np.ndarray]:
    """Door centre ``(2,)`` and the unit crossing direction ``(2,)`` into room ``towards``."""
    c = np.asarray(door.center, dtype=np.float64)
    n = np.zeros(2)
    n[door.axis] = 1.0 if plan.rooms[towards].center[door.axis] > c[door.axis] else -1.0
    return c, n


def _far_point(rng: np.random.Generator, inner: Rect, other: np.ndarray) -> np.ndarray:
    """A point of ``inner`` near its corner farthest from ``other``."""
    x0, y0, x1, y1 = inner
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    far = corners[int(np.argmax(np.linalg.norm(corners - other, axis=1)))]
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    return far + rng.uniform(0.2, 0.5) * (centre - far)


def _waypoints(
    plan: FloorPlan, rng: np.random.Generator, wander: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Corner points ``(K, 2)`` of the scan's polyline and how much of each end of every
    segment ``(K - 1,)`` an arc may take: a start and an end point, one wandering point per room
    (when ``wander``) and the two ends of every door crossing of the snake."""
    b = DOOR_APPROACH
    order = plan.order
    crossings = []
    for j, di in enumerate(plan.path_doors):
        c, n = _door_frame(plan, plan.doors[di], order[j + 1])
        crossings.append(np.stack([c - b * n, c + b * n]))
    inner = [_inset(plan.rooms[ri].rect, WAYPOINT_MARGIN) for ri in order]
    start = _far_point(rng, inner[0], crossings[0][0])
    end = _far_point(rng, inner[-1], crossings[-1][-1])
    pts = [start]
    door_seg = []  # index of the first point of every door crossing
    for j in range(len(order)):
        first = pts[-1]
        last = crossings[j][0] if j < len(crossings) else end
        span = last - first
        dist = float(np.linalg.norm(span))
        if wander and dist > 2.0:
            perp = np.array([-span[1], span[0]]) / dist
            mid = (first + last) / 2 + perp * rng.uniform(-1.0, 1.0) * min(1.5, 0.3 * dist)
            x0, y0, x1, y1 = inner[j]
            pts.append(np.clip(mid, [x0, y0], [x1, y1]))
        if j < len(crossings):
            door_seg.append(len(pts))
            pts.extend(crossings[j])
        else:
            pts.append(end)
    wp = np.asarray(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(wp, axis=0), axis=1) > 1e-3])
    is_door = np.zeros(len(wp) - 1, dtype=bool)
    is_door[door_seg] = True
    seg_len = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    allow = np.where(is_door, DOOR_APPROACH - DOOR_STRAIGHT, seg_len / 2)
    # a dropped duplicate point merges two segments; the door crossings never have one
    allow = allow[keep[1:]]
    return wp[keep], allow


def plan_path(plan: FloorPlan, seed: int) -> ScanPath:
    """The scan path of a plan (deterministic in ``seed``): through every room in the snake
    order, at least :data:`PATH_WALL_CLEARANCE` from every wall.

    Raises:
        RuntimeError: if no path with the clearance is found (a generator bug).
    """
    rng = np.random.default_rng([seed, 0xF200])
    for attempt in range(_PATH_TRIES):
        wp, allow = _waypoints(plan, rng, wander=attempt < _PATH_TRIES - 1)
        dense = fillet_polyline(wp, allow)
        if plan.wall_distance(dense).min() >= PATH_WALL_CLEARANCE:
            break
    else:
        raise RuntimeError(
            f"synthetic floor (seed {seed}): no camera path keeps {PATH_WALL_CLEARANCE} m from "
            "the walls"
        )
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    door_s = []
    for di in plan.path_doors:
        c = np.asarray(plan.doors[di].center)
        door_s.append(arc[int(np.argmin(np.linalg.norm(dense - c, axis=1)))])
    phases = rng.uniform(0.0, 2 * math.pi, 3)
    return ScanPath(
        dense, np.asarray(door_s), float(rng.uniform(6.0, 8.0)), 0.7, np.asarray(phases)
    )


# ---------------------------------------------------------------------------------------------
# furniture and the whole floor


@dataclass
class FloorLayout:
    """A whole floor: plan, scan path, materials, walls, furniture and lights.

    Args:
        seed: generator seed.
        plan: the :class:`FloorPlan`.
        path: the :class:`ScanPath`.
        shell: the outer rectangle as a :class:`Room` (exterior walls, floor, ceiling).
        wall_material: paint of every wall.
        floor_material: the floor.
        ceiling_material: the ceiling.
        walls: the interior walls as objects of class ``wall`` (instance id 0, like the shell).
        objects: furniture, wall items and small objects of every room.
        light_pos: ``(L, 3)`` point light positions, metres.
        light_power: ``(L,)`` light intensities.
    """

    seed: int
    plan: FloorPlan
    path: ScanPath
    shell: Room
    wall_material: Material
    floor_material: Material
    ceiling_material: Material
    walls: list[SceneObject]
    objects: list[SceneObject]
    light_pos: np.ndarray
    light_power: np.ndarray

    def layout(self, with_objects: bool = True) -> Layout:
        """A single-room :class:`Layout` of the shell whose objects are the interior walls
        first, then (``with_objects``) the furniture (what the mesh and SDF builders take)."""
        objs = self.walls + (self.objects if with_objects else [])
        return Layout(
            self.seed, self.shell, self.wall_material, self.floor_material,
            self.ceiling_material, objs, self.light_pos, self.light_power,
        )  # fmt: skip

    @property
    def num_wall_parts(self) -> int:
        """Number of wall boxes (the first primitives of :meth:`layout`)."""
        return sum(len(o.parts) for o in self.walls)


def _door_edge(room: PlanRoom, door: Door) -> tuple[int, float] | None:
    """The edge index of ``room`` a door is in and the door centre's position along it."""
    x0, y0, x1, y1 = room.rect
    cx, cy = door.center
    tol = WALL_THICKNESS
    if door.axis == 0 and y0 <= cy <= y1:
        if abs(cx - x1) <= tol:
            return 1, cy - y0
        if abs(cx - x0) <= tol:
            return 3, y1 - cy
    if door.axis == 1 and x0 <= cx <= x1:
        if abs(cy - y0) <= tol:
            return 0, cx - x0
        if abs(cy - y1) <= tol:
            return 2, x1 - cx
    return None


def _wall_decor(b: _Builder, room: PlanRoom) -> None:
    """Windows (some with a radiator below) on the room's exterior walls and pictures on any
    wall, in the single-room generator's style (``_Builder.wall_items`` without its door)."""
    rng, r = b.rng, room.room
    ext = [k for k in range(4) if room.exterior[k]]
    for _ in range(int(rng.integers(1, 4)) if ext else 0):
        b.window(r, edges=ext)
    for _ in range(int(rng.integers(1, 4))):
        b.picture(r)


def _keep_out(plan: FloorPlan, path: ScanPath) -> list[Rect]:
    """Rectangles furniture must not overlap: the path's neighbourhood (chunks of about
    0.4 m grown by :data:`FURNITURE_CLEARANCE`) and the floor in front of every door."""
    out: list[Rect] = []
    g = FURNITURE_CLEARANCE
    chunk = max(1, int(round(0.4 / PATH_STEP)))
    for i in range(0, len(path.xy), chunk):
        seg = path.xy[i : i + chunk + 1]
        lo, hi = seg.min(axis=0), seg.max(axis=0)
        out.append((lo[0] - g, lo[1] - g, hi[0] + g, hi[1] + g))
    for door in plan.doors:
        c = np.asarray(door.center)
        half = np.full(2, door.width / 2 + 0.3)
        half[door.axis] = plan.thickness / 2 + 1.0
        out.append((c[0] - half[0], c[1] - half[1], c[0] + half[0], c[1] + half[1]))
    return out


def generate_floor(
    seed: int, rooms: int = 6, size: tuple[float, float] = (30.0, 20.0)
) -> FloorLayout:
    """The whole floor of ``seed``: plan, path, materials, walls, furniture and lights.

    Args:
        seed: generator seed (``>= 0``).
        rooms: number of rooms (``>= 2``).
        size: ``(W, D)`` of the outer rectangle, metres.

    Returns:
        The :class:`FloorLayout`.
    """
    plan = generate_plan(seed, rooms, size)
    path = plan_path(plan, seed)
    b = _Builder(seed)
    b.rng = np.random.default_rng([seed, 0xF300])
    b.mats = _Mats(b.rng)
    wall_mat = b.mats.make("paint", str(b.rng.choice(["noise", "plain", "stripes"])), 0.06, 3.0)
    floor_mat = b.mats.wood() if b.rng.random() < 0.6 else b.mats.make("paint", "tiles", 0.3, 2.0)
    ceiling = Material("noise", (0.93, 0.93, 0.9), (0.85, 0.85, 0.83), 5.0, int(b.rng.integers(99)))
    w, d = plan.size
    shell_poly = np.array([[0.0, 0.0], [w, 0.0], [w, d], [0.0, d]])
    shell = Room(shell_poly, ((0.0, 0.0, w, d),), plan.height)
    wall_dims = (plan.thickness, plan.height, DOOR_HEIGHT)
    walls = [
        SceneObject(CLASS_ID["wall"], 0, [(p, wall_mat) for p in wl.boxes(*wall_dims)])
        for wl in plan.walls
    ]
    keep_out = _keep_out(plan, path)
    lights_p, lights_w = [], []
    for room in plan.rooms:
        r = room.room
        grown = (room.rect[0] - 1, room.rect[1] - 1, room.rect[2] + 1, room.rect[3] + 1)
        b.footprints = [k for k in keep_out if _rect_overlap(k, grown)]
        b.supports = []
        b.wall_used = {}
        for door in plan.doors:
            at = _door_edge(room, door)
            if at is not None:
                k, s = at
                half = door.width / 2 + 0.2
                b.wall_used.setdefault(k, []).append((s - half, s + half, 0.0, plan.height))
        _wall_decor(b, room)
        x0, y0, x1, y1 = room.rect
        for _ in range(2 if (x1 - x0) * (y1 - y0) > LARGE_ROOM_AREA else 1):
            b.furniture(r)
        b.small_objects()
        lp, lw = b.lights(r)
        lights_p.append(lp)
        lights_w.append(lw)
    return FloorLayout(
        seed, plan, path, shell, wall_mat, floor_mat, ceiling, walls, b.objects,
        np.concatenate(lights_p), np.concatenate(lights_w),
    )  # fmt: skip


class FloorSDF(SceneSDF):
    """:class:`SceneSDF` of a large scene (the same values, much faster with hundreds of
    primitives): the shell term is evaluated for all points at once, and each block of points
    evaluates the primitives in order of their bounding boxes' distance, stopping once no
    remaining one can lower the minimum."""

    def __call__(self, points: np.ndarray, cell: float = FLOOR_SDF_CELL) -> np.ndarray:
        """SDF of arbitrary ``(N, 3)`` points, metres, as ``(N,)`` float64."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0)
        shell = -self.room.sdf_interior(p)
        key = np.floor((p - p.min(axis=0)) / cell).astype(np.int64)
        dims = key.max(axis=0) + 1
        lin = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
        order = np.argsort(lin, kind="stable")
        cuts = np.nonzero(np.diff(lin[order]))[0] + 1
        out = np.empty(len(p))
        for idx in np.split(order, cuts):
            out[idx] = self._prims_min(p[idx], shell[idx])
        return out

    def block(self, p: np.ndarray) -> np.ndarray:
        """SDF of ``(N, 3)`` float64 points that are close together (one block), ``(N,)``."""
        return self._prims_min(p, -self.room.sdf_interior(p))

    def _prims_min(self, p: np.ndarray, d: np.ndarray) -> np.ndarray:
        """``min(d, every primitive's SDF)`` for one block ``p`` ``(N, 3)``."""
        if len(self.prims) == 0 or len(p) == 0:
            return d
        blo, bhi = p.min(axis=0), p.max(axis=0)
        gap = np.maximum(0.0, np.maximum(self.lo - bhi, blo - self.hi))
        bd = np.einsum("ij,ij->i", gap, gap)  # squared bounding-box distances
        ub = float(d.max())
        lim = ub * ub if ub > 0.0 else 0.0
        cand = np.nonzero((bd == 0.0) | (bd < lim))[0]
        for i in cand[np.argsort(bd[cand], kind="stable")]:
            if bd[i] > 0.0 and bd[i] >= lim:
                break
            d = np.minimum(d, self.prims[i].sdf(p))
            ub = float(d.max())
            lim = ub * ub if ub > 0.0 else 0.0
        return d


def build_floor_mesh(floor: FloorLayout, sdf: SceneSDF | None = None) -> SceneMesh:
    """Tessellate a floor: :func:`build_scene_mesh` of :meth:`FloorLayout.layout`, then the
    faces that neighbouring wall boxes share (and the wall faces against the shell) dropped.

    Args:
        floor: the floor.
        sdf: its SDF (a :class:`FloorSDF` is built when not given).

    Returns:
        The :class:`SceneMesh`; its material table starts with the shell's wall, floor and
        ceiling, then one entry per wall box.
    """
    layout = floor.layout()
    mesh = build_scene_mesh(layout, sdf or FloorSDF(layout))
    first = 3  # the shell's materials come first
    sel = np.nonzero(
        (mesh.face_material >= first) & (mesh.face_material < first + floor.num_wall_parts)
    )[0]
    tri = mesh.vertices[mesh.faces[sel]]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    probe = tri.mean(axis=1) + WALL_FACE_OFFSET * nrm
    inside = FloorSDF(floor.layout(with_objects=False))(probe) < -WALL_FACE_OFFSET / 2
    keep = np.ones(len(mesh.faces), dtype=bool)
    keep[sel[inside]] = False
    faces = mesh.faces[keep]
    used = np.zeros(len(mesh.vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return SceneMesh(
        mesh.vertices[used], mesh.normals[used], remap[faces], mesh.face_class[keep],
        mesh.face_instance[keep], mesh.face_material[keep], mesh.vertex_material[used],
        mesh.materials,
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# the data set


def _check_size(size: Any) -> tuple[float, float]:
    try:
        vals = [float(v) for v in size]
    except (TypeError, ValueError):
        raise ConfigError(
            f"dataset.size: expected two numbers [width, depth] in metres, got {size!r}"
        ) from None
    if len(vals) != 2 or not all(np.isfinite(v) and v > 0 for v in vals):
        raise ConfigError(
            f"dataset.size: expected two positive numbers [width, depth] in metres, got {size!r}"
        )
    return vals[0], vals[1]


class SyntheticFloor(Scene):
    """A scan through a procedurally generated multi-room building floor (issue #15).

    Args:
        seed: generator seed (``>= 0``).
        rooms: number of rooms (``>= 2``).
        size: ``(W, D)`` of the floor's outer rectangle, metres (each at least 3.1 m per room
            along it).
        num_frames: number of frames along the scan path (evenly spaced; about 10 cm apart for
            600 frames of the default floor).
        width: image width, pixels.
        height: image height, pixels.
        fx: focal length in pixels (square pixels); ``None`` means ``577 * width / 640``.
        depth_max: hits farther than this (metres, along the optical axis) have no depth,
            labels or colour.
        **ignored: other dataset config keys (e.g. ``name``), ignored.

    Raises:
        ConfigError: naming the key, for a bad argument.
    """

    def __init__(
        self,
        seed: int = 0,
        rooms: int = 6,
        size: Sequence[float] = (30.0, 20.0),
        num_frames: int = 600,
        width: int = 640,
        height: int = 480,
        fx: float | None = None,
        depth_max: float = 10.0,
        **ignored: Any,
    ) -> None:
        self.seed = _check_int("seed", seed, 0)
        self.rooms = _check_int("rooms", rooms, 2)
        self.size = _check_size(size)
        plan_rows(self.rooms, self.size)  # raises naming dataset.size when they do not fit
        self.num_frames = _check_int("num_frames", num_frames, 1)
        self.width = _check_int("width", width, 1)
        self.height = _check_int("height", height, 1)
        self.fx = (
            DEFAULT_FX * self.width / DEFAULT_WIDTH if fx is None else _check_pos_float("fx", fx)
        )
        self.depth_max = _check_pos_float("depth_max", depth_max)
        self.name = f"synthetic-floor-{self.seed:04d}"
        self.intrinsics = Camera.from_fov(self.width, self.height, self.fx)
        self.floor: FloorLayout = generate_floor(self.seed, self.rooms, self.size)
        self.plan: FloorPlan = self.floor.plan
        self.path: ScanPath = self.floor.path
        self.poses: np.ndarray = self.path.poses(self.num_frames)
        self._sdf: FloorSDF | None = None
        self._mesh: SceneMesh | None = None
        self._renderer: Any = None

    def params(self) -> dict[str, Any]:
        """Every parameter that changes generated content."""
        return {
            "version": GENERATOR_VERSION, "seed": self.seed, "rooms": self.rooms,
            "size": list(self.size), "num_frames": self.num_frames, "width": self.width,
            "height": self.height, "fx": self.fx, "depth_max": self.depth_max,
        }  # fmt: skip

    # -- Scene API -----------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.num_frames

    def get_frame(self, index: int) -> RGBDFrame:
        """Frame ``index``, rendered: uint8 RGB, float32 z-depth in metres (0 = no hit),
        class and instance labels, the camera with its camera-to-world pose (OpenCV axes).

        Raises:
            InputError: when ``index`` is out of range.
        """
        index = self.check_index(index)
        pose = self.poses[index]
        out = self.renderer().render(self.intrinsics, pose, self.width, self.height, self.depth_max)
        cam = Camera(self.intrinsics.copy(), self.width, self.height, pose.copy())
        return RGBDFrame(
            out.rgb,
            out.depth,
            cam,
            frame_id=f"{self.name}/{index:05d}",
            labels=out.labels,
            instances=out.instances,
        )

    def gt_mesh(self) -> Mesh:
        """The whole floor (walls with door openings, floor, ceiling, furniture) as a mesh with
        per-vertex procedural colour and per-face class ids; the very mesh frames are rendered
        from."""
        m = self.scene_mesh()
        return Mesh(
            m.vertices.astype(np.float32),
            m.faces.astype(np.int32),
            m.vertex_colors(),
            m.face_class.astype(np.int32),
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Floor box ``(lower (3,), upper (3,))`` (exterior wall faces, floor, ceiling) + 5 cm."""
        lo = np.zeros(3)
        hi = np.array([self.size[0], self.size[1], self.plan.height])
        return lo - BOUNDS_MARGIN, hi + BOUNDS_MARGIN

    def class_names(self) -> list[str]:
        return list(CLASS_NAMES)

    def objects(self) -> list[ObjectInfo]:
        """Every object instance (not walls, floor, ceiling) with its world bounding box."""
        return [o.info() for o in self.floor.objects]

    def render_view(self, camera: Camera) -> dict[str, np.ndarray]:
        """Ground truth at any camera: ``rgb`` float32 in [0, 1], ``depth`` metres, ``labels``
        ``(H, W)`` class ids (-1 = none)."""
        out = self.renderer().render(
            camera.intrinsics, camera.pose, camera.width, camera.height, self.depth_max
        )
        return {"rgb": out.rgb.astype(np.float32) / 255.0, "depth": out.depth, "labels": out.labels}

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (metres) of ``(N, 3)`` world points, ``(N,)`` float32: positive in
        free space (exact there), negative inside walls, objects and outside the floor."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise InputError(f"{self.name}: sdf points must be (N, 3), got shape {p.shape}")
        return self.scene_sdf()(p).astype(np.float32)

    def gt_tsdf(self, grid: VoxelGrid, truncation: float, block: int = 32) -> np.ndarray:
        """``clip(sdf(voxel centres) / truncation, -1, 1)`` as ``(X, Y, Z)`` float32."""
        if not (np.isfinite(truncation) and truncation > 0):
            raise InputError(f"{self.name}: truncation must be positive, got {truncation}")
        sdf = self.scene_sdf()
        dims = grid.dims
        out = np.empty(dims, dtype=np.float32)
        axes = [grid.origin[a] + (np.arange(dims[a]) + 0.5) * grid.voxel_size for a in range(3)]
        bz = max(1, block // 2)
        for i in range(0, dims[0], block):
            for j in range(0, dims[1], block):
                for k in range(0, dims[2], bz):
                    ax = [axes[0][i : i + block], axes[1][j : j + block], axes[2][k : k + bz]]
                    pts = np.stack(np.meshgrid(*ax, indexing="ij"), -1)
                    d = sdf.block(pts.reshape(-1, 3)).reshape(pts.shape[:3])
                    out[i : i + block, j : j + block, k : k + bz] = np.clip(d / truncation, -1, 1)
        return out

    # -- geometry and rendering ----------------------------------------------------------------

    def scene_sdf(self) -> FloorSDF:
        """The exact SDF of walls, shell and furniture (built once)."""
        if self._sdf is None:
            self._sdf = FloorSDF(self.floor.layout())
        return self._sdf

    def scene_mesh(self) -> SceneMesh:
        """The renderable mesh (built once)."""
        if self._mesh is None:
            self._mesh = build_floor_mesh(self.floor, self.scene_sdf())
        return self._mesh

    def renderer(self) -> Any:
        """The Open3D ray-casting renderer (built once; imports Open3D)."""
        if self._renderer is None:
            from uniffield.data.synthetic.render import Renderer

            self._renderer = Renderer(
                self.scene_mesh(), self.floor.light_pos, self.floor.light_power
            )
        return self._renderer
