"""Scan-like camera paths: a smooth closed loop through the free floor at hand-held height.

The loop is a closed Catmull-Rom spline through random waypoints of the free floor (inside the
room, away from walls and furniture footprints), resampled at constant speed. The camera looks
inwards across the loop (towards the far walls and their furniture) with a sweeping yaw, a
slight downward pitch and a gently varying height in ``[1.3, 1.7]`` m. Poses are camera-to-world,
OpenCV axes, z-up world.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import distance_transform_edt

from uniffield.data.synthetic.layout import Layout

GRID_RES = 0.05
MIN_CLEARANCE = 0.35
WAYPOINT_CLEARANCE = 0.55


def clearance_map(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Distance (metres) from each floor cell to the nearest wall or furniture footprint.

    Returns:
        ``(clearance (X, Y), origin (2,))``; cell ``(i, j)`` has centre
        ``origin + (i + 0.5, j + 0.5) * GRID_RES``.
    """
    lo, hi = layout.room.bounds()
    nx = int(math.ceil((hi[0] - lo[0]) / GRID_RES))
    ny = int(math.ceil((hi[1] - lo[1]) / GRID_RES))
    xs = lo[0] + (np.arange(nx) + 0.5) * GRID_RES
    ys = lo[1] + (np.arange(ny) + 0.5) * GRID_RES
    g = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)
    free = layout.room.contains_2d(g.reshape(-1, 2)).reshape(nx, ny)
    for x0, y0, x1, y1 in layout.footprints():
        free &= ~((g[..., 0] >= x0) & (g[..., 0] <= x1) & (g[..., 1] >= y0) & (g[..., 1] <= y1))
    free = np.pad(free, 1)  # the border is never free
    dist = distance_transform_edt(free)[1:-1, 1:-1] * GRID_RES
    return dist, lo[:2].copy()


def _lookup(clear: np.ndarray, origin: np.ndarray, xy: np.ndarray) -> np.ndarray:
    ij = np.floor((xy - origin) / GRID_RES).astype(int)
    ok = (ij >= 0).all(axis=1) & (ij[:, 0] < clear.shape[0]) & (ij[:, 1] < clear.shape[1])
    out = np.zeros(len(xy))
    out[ok] = clear[ij[ok, 0], ij[ok, 1]]
    return out


def closed_catmull_rom(pts: np.ndarray, samples_per_seg: int = 40) -> np.ndarray:
    """Dense points ``(K * samples_per_seg, 2)`` of a closed Catmull-Rom spline through ``pts``."""
    k = len(pts)
    t = np.linspace(0.0, 1.0, samples_per_seg, endpoint=False)[:, None]
    out = []
    for i in range(k):
        p0, p1, p2, p3 = pts[(i - 1) % k], pts[i], pts[(i + 1) % k], pts[(i + 2) % k]
        out.append(
            0.5
            * (
                (2 * p1)
                + (-p0 + p2) * t
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3
            )
        )
    return np.concatenate(out)


def _loop(layout: Layout, rng: np.random.Generator) -> np.ndarray:
    """A dense closed loop ``(M, 2)`` with clearance >= :data:`MIN_CLEARANCE` where possible."""
    clear, origin = clearance_map(layout)
    best = float(clear.max())
    wp_clear = min(WAYPOINT_CLEARANCE, 0.8 * best)
    cand = np.argwhere(clear >= wp_clear)
    centres = origin + (cand + 0.5) * GRID_RES
    min_clear = min(MIN_CLEARANCE, 0.6 * best)
    for _ in range(40):
        n = int(rng.integers(4, 8))
        wp = centres[rng.choice(len(centres), size=min(n, len(centres)), replace=False)]
        if len(wp) < 3:
            break
        c = wp.mean(axis=0)
        wp = wp[np.argsort(np.arctan2(wp[:, 1] - c[1], wp[:, 0] - c[0]))]
        dense = closed_catmull_rom(wp)
        seg = np.linalg.norm(np.diff(dense, axis=0, append=dense[:1]), axis=1)
        if seg.sum() < 1.5:
            continue
        if _lookup(clear, origin, dense).min() >= min_clear:
            return dense
    # fallback: a circle around the most open cell
    i, j = np.unravel_index(int(np.argmax(clear)), clear.shape)
    c = origin + (np.array([i, j]) + 0.5) * GRID_RES
    r = 0.4 * best
    a = np.linspace(0, 2 * math.pi, 200, endpoint=False)
    return c + r * np.stack([np.cos(a), np.sin(a)], 1)


def look_pose(position: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at ``position`` looking along yaw/pitch (z-up world)."""
    fwd = np.array(
        [math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)]
    )
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, position
    return pose


def camera_path(layout: Layout, num_frames: int) -> np.ndarray:
    """``(num_frames, 4, 4)`` float64 camera-to-world poses of a scan of the layout.

    Deterministic given ``layout.seed``; the path's shape does not depend on ``num_frames``.
    """
    rng = np.random.default_rng([layout.seed, 777])
    dense = _loop(layout, rng)
    # make the loop counter-clockwise so "inwards" is to the left of the tangent
    area = 0.5 * np.sum(
        dense[:, 0] * np.roll(dense[:, 1], -1) - np.roll(dense[:, 0], -1) * dense[:, 1]
    )
    if area < 0:
        dense = dense[::-1]
    seg = np.linalg.norm(np.roll(dense, -1, axis=0) - dense, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    closed = np.concatenate([dense, dense[:1]])
    start = rng.uniform(0, s[-1])
    target = (start + np.arange(num_frames) / num_frames * s[-1]) % s[-1]
    pos = np.stack([np.interp(target, s, closed[:, 0]), np.interp(target, s, closed[:, 1])], 1)
    ahead = (target + 0.05) % s[-1]
    pos2 = np.stack([np.interp(ahead, s, closed[:, 0]), np.interp(ahead, s, closed[:, 1])], 1)
    tang = pos2 - pos
    h0 = rng.uniform(1.4, 1.6)
    ph = rng.uniform(0, 2 * math.pi, 3)
    sweeps = int(rng.integers(2, 4))
    u = np.arange(num_frames) / num_frames
    poses = np.empty((num_frames, 4, 4))
    for f in range(num_frames):
        yaw = math.atan2(tang[f, 1], tang[f, 0]) + math.pi / 2
        yaw += 0.8 * math.sin(2 * math.pi * sweeps * u[f] + ph[0])
        pitch = -0.22 - 0.1 * math.sin(2 * math.pi * 3 * u[f] + ph[1])
        z = float(np.clip(h0 + 0.1 * math.sin(2 * math.pi * 2 * u[f] + ph[2]), 1.3, 1.7))
        poses[f] = look_pose(np.array([pos[f, 0], pos[f, 1], z]), yaw, pitch)
    return poses
