"""Mesh metrics (the Atlas protocol) and culling of a reference mesh to what the frames saw.

See ``docs/metrics.md`` for the definitions. In short: both meshes are sampled uniformly (area
weighted, fixed seed), the samples are voxel-down-sampled at ``sample_spacing``, and nearest
neighbour distances in both directions give accuracy (pred -> GT), completeness (GT -> pred),
precision, recall and F-score at ``threshold``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from uniffield.errors import InputError
from uniffield.types import Mesh, RGBDFrame

#: Keys of :func:`mesh_metrics`' result, in order.
METRIC_KEYS = (
    "mesh/accuracy",
    "mesh/completeness",
    "mesh/chamfer",
    "mesh/precision",
    "mesh/recall",
    "mesh/fscore",
    "mesh/num_pred_points",
    "mesh/num_gt_points",
)


def triangle_areas(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``(M,)`` areas of the triangles with corners ``a``, ``b``, ``c`` ``(M, 3)``."""
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def face_areas(mesh: Mesh) -> np.ndarray:
    """``(M,)`` float64 triangle areas, square metres."""
    v = mesh.vertices.astype(np.float64)
    return triangle_areas(*(v[mesh.faces[:, i]] for i in range(3)))


def sample_surface(
    mesh: Mesh, density: float = 1e4, max_points: int = 2_000_000, seed: int = 0
) -> np.ndarray:
    """Points sampled uniformly on a mesh's surface (area weighted), reproducibly: the same
    surface gives the same points whatever the order of its faces and of each face's vertices
    (the faces are put in a canonical order first: each face's corners sorted, the faces sorted by
    their corners), so that meshes built by a multi-threaded fusion (Open3D's, whose triangle
    order varies from run to run) score the same every time.

    Args:
        mesh: the mesh.
        density: samples per square metre (``1e4`` is one per cm^2).
        max_points: cap on the number of samples.
        seed: random seed.

    Returns:
        ``(N, 3)`` float64 points, ``N = clip(round(area * density), 1, max_points)`` (0 for an
        empty mesh or one of zero area).
    """
    if mesh.is_empty:
        return np.zeros((0, 3))
    corners = mesh.vertices.astype(np.float64)[mesh.faces]  # (F, 3 corners, 3)
    # canonical order: corners of each face lexicographically (x, then y, then z), then faces;
    # the areas from the ordered corners, so that not even their rounding depends on the order
    within = np.lexsort((corners[..., 2], corners[..., 1], corners[..., 0]), axis=-1)
    corners = np.take_along_axis(corners, within[..., None], axis=1)
    corners = corners[np.lexsort(corners.reshape(len(corners), 9).T[::-1])]
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    areas = triangle_areas(a, b, c)
    total = float(areas.sum())
    if not total > 0:
        return np.zeros((0, 3))
    n = int(min(max(round(total * density), 1), max_points))
    rng = np.random.default_rng(seed)
    face = rng.choice(len(areas), size=n, p=areas / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    a, b, c = a[face], b[face], c[face]
    return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c


def voxel_down_sample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Average the points falling into each cube of ``voxel_size`` (as Open3D does).

    Args:
        points: ``(N, 3)`` points.
        voxel_size: cube edge, metres; ``<= 0`` returns the points unchanged.

    Returns:
        ``(K, 3)`` float64 points, one per occupied cube, in a deterministic order.
    """
    if voxel_size <= 0 or len(points) == 0:
        return np.asarray(points, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    keys = np.floor(points / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    if float(np.prod(span.astype(np.float64))) < 2.0**62:
        # one int64 per cube, ordered as the rows (x, then y, then z): a 1-d unique is much
        # faster than np.unique(axis=0) and gives the same cubes in the same order
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    else:
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    sums = [np.bincount(inv, weights=points[:, i], minlength=len(counts)) for i in range(3)]
    return np.stack(sums, axis=1) / counts[:, None]


def nearest_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Distance from each query point to its nearest reference point (``inf`` if none)."""
    if len(query) == 0:
        return np.zeros(0)
    if len(reference) == 0:
        return np.full(len(query), math.inf)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(reference).query(query, k=1, workers=-1)
    return d


def point_metrics(pred: np.ndarray, gt: np.ndarray, threshold: float = 0.05) -> dict[str, float]:
    """Atlas metrics between two point sets (see :func:`mesh_metrics`)."""
    d_pred = nearest_distances(pred, gt)  # pred -> GT: accuracy, precision
    d_gt = nearest_distances(gt, pred)  # GT -> pred: completeness, recall
    acc = float(d_pred.mean()) if len(pred) and len(gt) else math.inf
    comp = float(d_gt.mean()) if len(pred) and len(gt) else math.inf
    prec = float((d_pred < threshold).mean()) if len(pred) else 0.0
    rec = float((d_gt < threshold).mean()) if len(gt) else 0.0
    f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {
        "mesh/accuracy": acc,
        "mesh/completeness": comp,
        "mesh/chamfer": 0.5 * (acc + comp),
        "mesh/precision": prec,
        "mesh/recall": rec,
        "mesh/fscore": float(f),
        "mesh/num_pred_points": float(len(pred)),
        "mesh/num_gt_points": float(len(gt)),
    }


def mesh_metrics(
    pred: Mesh,
    gt: Mesh,
    threshold: float = 0.05,
    sample_spacing: float = 0.02,
    density: float = 1e4,
    max_points: int = 2_000_000,
    seed: int = 0,
) -> dict[str, float]:
    """Atlas mesh metrics of a predicted mesh against a reference (ground-truth) mesh.

    Args:
        pred: the reconstruction.
        gt: the reference.
        threshold: distance below which a point counts as correct (precision / recall), metres.
        sample_spacing: voxel size of the down-sampling of both point sets, metres.
        density: surface samples per square metre before down-sampling.
        max_points: cap on the samples per mesh.
        seed: sampling seed (the GT uses ``seed + 1``).

    Returns:
        The :data:`METRIC_KEYS`: ``mesh/accuracy`` (mean pred->GT distance, m),
        ``mesh/completeness`` (mean GT->pred distance, m), ``mesh/chamfer`` (their mean),
        ``mesh/precision`` and ``mesh/recall`` (fractions within ``threshold``),
        ``mesh/fscore`` (``2PR / (P + R)``, 0 when both are 0) and the point counts. An empty
        prediction (or GT) gives distances ``inf`` and precision, recall and F-score 0.
    """
    if threshold <= 0:
        raise InputError(f"mesh_metrics: threshold must be positive, got {threshold}")
    p = voxel_down_sample(sample_surface(pred, density, max_points, seed), sample_spacing)
    g = voxel_down_sample(sample_surface(gt, density, max_points, seed + 1), sample_spacing)
    return point_metrics(p, g, threshold)


def visible_points_mask(
    points: np.ndarray,
    frames: Iterable[RGBDFrame],
    tolerance: float = 0.05,
    depth_max: float = math.inf,
) -> np.ndarray:
    """Which points are seen by at least one frame's depth camera.

    A point is seen by a frame when it projects (nearest pixel) inside the depth image, in front
    of the camera, onto a valid depth measurement ``d <= depth_max``, and is not occluded:
    ``z <= d + tolerance``.

    Args:
        points: ``(N, 3)`` world points, metres.
        frames: the frames.
        tolerance: occlusion tolerance, metres.
        depth_max: measurements beyond this do not count, metres.

    Returns:
        ``(N,)`` bool.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    seen = np.zeros(len(pts), dtype=bool)
    for f in frames:
        cam = f.camera
        wc = cam.world_to_camera
        p = pts @ wc[:3, :3].T + wc[:3, 3]
        z = p[:, 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        u = np.floor(p[:, 0] / zs * cam.fx + cam.cx + 0.5)
        v = np.floor(p[:, 1] / zs * cam.fy + cam.cy + 0.5)
        inside = front & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        ui = np.clip(u, 0, cam.width - 1).astype(np.int64)
        vi = np.clip(v, 0, cam.height - 1).astype(np.int64)
        d = f.depth[vi, ui].astype(np.float64)
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(d) & (d > 0) & (d <= depth_max)
            seen |= inside & valid & (z <= d + tolerance)
    return seen


def cull_mesh_to_observed(
    gt: Mesh,
    frames: Iterable[RGBDFrame],
    tolerance: float = 0.05,
    depth_max: float = math.inf,
    max_edge: float | None = 0.05,
) -> Mesh:
    """The part of a reference mesh that the frames observed.

    Large faces are first split (midpoint subdivision) until no edge exceeds ``max_edge``; then a
    face is kept when its centroid is seen by at least one frame (:func:`visible_points_mask`).
    Vertices no kept face uses are dropped.

    Args:
        gt: the reference mesh.
        frames: the frames the reconstruction was built from.
        tolerance: occlusion tolerance, metres.
        depth_max: measurements beyond this do not count, metres (use the fusion's).
        max_edge: longest edge before the visibility test, metres (``None``: no subdivision).

    Returns:
        The culled mesh (colours and face labels carried along).
    """
    mesh = gt if max_edge is None else subdivide_to_edge(gt, max_edge)
    if mesh.is_empty:
        return mesh
    centroids = mesh.vertices[mesh.faces].astype(np.float64).mean(axis=1)
    keep = visible_points_mask(centroids, frames, tolerance, depth_max)
    return submesh(mesh, keep)


def submesh(mesh: Mesh, face_mask: np.ndarray) -> Mesh:
    """The faces selected by ``face_mask`` ``(M,)`` bool, without unused vertices."""
    faces = mesh.faces[face_mask]
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    colors = None if mesh.vertex_colors is None else mesh.vertex_colors[used]
    labels = None if mesh.face_labels is None else mesh.face_labels[face_mask]
    return Mesh(mesh.vertices[used], remap[faces], colors, labels)


def subdivide_to_edge(mesh: Mesh, max_edge: float, max_iterations: int = 12) -> Mesh:
    """Split faces whose longest edge exceeds ``max_edge`` into four (midpoint), repeatedly.

    Only the long faces are split (their neighbours may get T-junctions, which is harmless for
    sampling and visibility tests). Colours are averaged, face labels copied.
    """
    v = mesh.vertices.astype(np.float64)
    f = mesh.faces.astype(np.int64)
    c = None if mesh.vertex_colors is None else mesh.vertex_colors.astype(np.float64)
    lab = mesh.face_labels
    for _ in range(max_iterations):
        if len(f) == 0:
            break
        e = np.stack(
            [np.linalg.norm(v[f[:, i]] - v[f[:, (i + 1) % 3]], axis=1) for i in range(3)], axis=1
        )
        big = e.max(axis=1) > max_edge
        if not big.any():
            break
        fb = f[big]
        n0 = len(v)
        k = len(fb)
        mids = [0.5 * (v[fb[:, i]] + v[fb[:, (i + 1) % 3]]) for i in range(3)]
        v = np.concatenate([v, *mids])
        if c is not None:
            c = np.concatenate(
                [c, *[0.5 * (c[fb[:, i]] + c[fb[:, (i + 1) % 3]]) for i in range(3)]]
            )
        m01, m12, m20 = (n0 + i * k + np.arange(k) for i in range(3))
        a, b, cc = fb[:, 0], fb[:, 1], fb[:, 2]
        new = np.concatenate(
            [
                np.stack(t, axis=1)
                for t in ((a, m01, m20), (m01, b, m12), (m20, m12, cc), (m01, m12, m20))
            ]
        )
        f = np.concatenate([f[~big], new])
        if lab is not None:
            lab = np.concatenate([lab[~big], np.tile(lab[big], 4)])
    return Mesh(v.astype(np.float32), f, None if c is None else c.astype(np.float32), lab)
