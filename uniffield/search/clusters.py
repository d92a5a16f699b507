"""The top-k 3D clusters of high relevancy: where the thing asked for most likely is."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from uniffield.errors import ConfigError


@dataclass(frozen=True)
class Cluster:
    """One answer to a query: a connected group of surface points of high relevancy.

    Args:
        centre: ``(3,)`` the score-weighted mean of its points, metres.
        box_min: ``(3,)`` axis-aligned box of its points, lower corner.
        box_max: ``(3,)`` upper corner.
        score: the mean score (weighted relevancy) of its points; clusters rank by it.
        peak: the largest score among them.
        relevancy: the mean raw relevancy (before weighting).
        uncertainty: the mean normalised uncertainty of its points in ``[0, 1]`` (that of the
            weighting; the TSDF's without weighting), ``None`` without uncertainties.
        points: how many points it has.
    """

    centre: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    score: float
    peak: float
    relevancy: float
    uncertainty: float | None
    points: int

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("centre", "box_min", "box_max"):
            d[k] = [round(float(v), 4) for v in np.asarray(d[k])]
        for k in ("score", "peak", "relevancy", "uncertainty"):
            if d[k] is not None:
                d[k] = round(float(d[k]), 5)
        return d


def candidates(
    scores: np.ndarray, relative: float, min_score: float, top_fraction: float | None = None
) -> np.ndarray:
    """Indices of the points whose score is at least ``relative`` times the best score, at
    least ``min_score`` and, with ``top_fraction``, among that fraction of the best scores."""
    s = np.asarray(scores, np.float32)
    if len(s) == 0:
        return np.zeros(0, np.int64)
    keep = (s >= relative * float(np.max(s))) & (s >= min_score)
    if top_fraction is not None:
        k = max(1, int(np.ceil(top_fraction * len(s))))
        keep &= s >= np.partition(s, len(s) - k)[len(s) - k]
    return np.flatnonzero(keep)


def localise(
    points: np.ndarray,
    scores: np.ndarray,
    relevancy: np.ndarray | None = None,
    uncertainty: np.ndarray | None = None,
    *,
    top_k: int = 3,
    relative: float = 0.8,
    min_score: float = 0.0,
    eps: float = 0.16,
    min_points: int = 3,
    top_fraction: float | None = None,
) -> list[Cluster]:
    """The ``top_k`` clusters of the candidate points (:func:`candidates`), grouped by
    Open3D's DBSCAN (``eps`` metres, ``min_points``), best mean score first.

    Args:
        points: ``(N, 3)`` surface points.
        scores: ``(N,)`` weighted relevancy.
        relevancy: ``(N,)`` raw relevancy (reported; default ``scores``).
        uncertainty: ``(N,)`` normalised uncertainty in ``[0, 1]`` (reported) or ``None``.
        top_k: clusters returned at most.
        relative: candidates score at least this fraction of the best score.
        min_score: and at least this.
        eps: DBSCAN's neighbourhood radius, metres (about two voxels).
        min_points: DBSCAN's core size; smaller groups are noise.
        top_fraction: candidates are also among this fraction of the best-scoring points
            (``None``: no such bound).
    """
    if (
        top_k < 1
        or min_points < 1
        or not eps > 0
        or not 0.0 <= relative <= 1.0
        or (top_fraction is not None and not 0.0 < top_fraction <= 1.0)
    ):
        raise ConfigError(
            "query: top_k >= 1, min_points >= 1, eps > 0, relative in [0, 1] and top_fraction "
            f"in (0, 1] needed; got {top_k}, {min_points}, {eps}, {relative}, {top_fraction}"
        )
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    s = np.asarray(scores, np.float32).reshape(-1)
    rel = s if relevancy is None else np.asarray(relevancy, np.float32).reshape(-1)
    idx = candidates(s, relative, min_score, top_fraction)
    if len(idx) == 0:
        return []
    labels = dbscan(pts[idx], eps, min_points)
    out = []
    for lab in np.unique(labels[labels >= 0]):
        members = idx[labels == lab]
        w = np.maximum(s[members].astype(np.float64), 1e-12)
        p = pts[members]
        unc = None if uncertainty is None else float(np.mean(uncertainty[members]))
        out.append(
            Cluster(
                centre=(p * w[:, None]).sum(0) / w.sum(),
                box_min=p.min(0),
                box_max=p.max(0),
                score=float(s[members].mean()),
                peak=float(s[members].max()),
                relevancy=float(rel[members].mean()),
                uncertainty=unc,
                points=len(members),
            )
        )
    out.sort(key=lambda c: (-c.score, -c.points))
    return out[:top_k]


def dbscan(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """Open3D's DBSCAN labels of ``points`` (``-1``: noise)."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0, np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points)))
    labels = pcd.cluster_dbscan(eps=float(eps), min_points=int(min_points), print_progress=False)
    return np.asarray(labels, dtype=np.int64)
