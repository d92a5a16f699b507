"""Queries of a field: relevancy at its surface, the top clusters, relevancy maps of views.

:func:`query_text` (and :meth:`uniffield.field.FeatureField.query_text`) embeds the query with
the text encoder of the field's teacher's space (:mod:`~uniffield.search.space`), scores the
field's features at its surface points (mesh vertices, or voxel centres at the TSDF's zero
crossing) against the negatives (:func:`~uniffield.search.relevancy.relevancy`), weights the
scores by the field's confidence where asked (the uncertainties come from the field's
uncertainty method, so any registered method supplies them), and groups the best points into
clusters (:func:`~uniffield.search.clusters.localise`). :func:`relevancy_map` does the same for
the rendered feature map of a camera.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from uniffield.errors import ConfigError, InputError
from uniffield.search.clusters import Cluster, localise
from uniffield.search.relevancy import (
    DEFAULT_NEGATIVES,
    DISCOUNTS,
    NORMALISATIONS,
    WEIGHTINGS,
    confidence,
    negatives_for,
    normalise,
    relevancy,
    unit,
    weighted,
)

#: where a query is evaluated in 3D
SURFACES = ("auto", "fused", "mesh", "zero_crossing")


@dataclass(frozen=True)
class QuerySettings:
    """How a query is scored and localised (``uniffield query``'s keys of the same names).

    Args:
        negatives: canonical negatives; a negative equal to the query is left out.
        temperature: the softmax temperature ``tau``.
        weighting: ``none``, ``spatial`` (a confidence of 1 over 1 + the normalised TSDF
            uncertainty) or ``product`` (also over 1 + the normalised feature uncertainty).
        discount: what the confidence scales (:func:`~uniffield.search.relevancy.weighted`):
            ``evidence`` (default), the relevancy above chance, or ``relevancy``, all of it.
        normalisation: ``quantile`` (linear between ``quantiles``, clipped) or ``minmax``.
        quantiles: ``[low, high]`` of the quantile normalisation.
        top_k: clusters returned.
        relative: cluster candidates score at least this fraction of the best score.
        min_score: and at least this.
        top_fraction: and are among this fraction of the best-scoring points (``None``: no
            such bound).
        eps: DBSCAN radius, metres; ``None``: two voxels.
        min_points: DBSCAN core size.
        surface: ``fused`` (the centres of the teacher fusion's voxels: the observed surface
            at the fusion's resolution, :mod:`uniffield.field.semantic`), ``mesh`` (vertices
            of the field's mesh), ``zero_crossing`` (the points where the decoded TSDF changes
            sign between neighbouring observed voxel centres, linearly interpolated: marching
            cubes' vertices without the faces); ``auto`` (default): ``fused`` on a field with
            fused teacher features, else ``mesh``. Measured (issue 14, ``bench/query.py``, 2
            scenes, teacher patch 4, M_ref 10): top-1 on names / paraphrases 100 % / 69.1 %
            at the fused voxels against 97.6 % / 65.9 % at the 8 cm mesh's vertices, whose
            small objects are coarse or missing.
        min_component: with ``surface=mesh``, connected pieces of the mesh with fewer
            triangles are left out (specks around single voxels); 1 keeps all.
    """

    negatives: tuple[str, ...] = DEFAULT_NEGATIVES
    temperature: float = 10.0
    weighting: str = "none"
    discount: str = "evidence"
    normalisation: str = "quantile"
    quantiles: tuple[float, float] = (0.05, 0.95)
    top_k: int = 3
    relative: float = 0.8
    min_score: float = 0.0
    top_fraction: float | None = None
    eps: float | None = None
    min_points: int = 3
    surface: str = "auto"
    min_component: int = 20

    def __post_init__(self) -> None:
        object.__setattr__(self, "negatives", tuple(str(n) for n in self.negatives))
        object.__setattr__(self, "quantiles", tuple(float(q) for q in self.quantiles))
        if self.weighting not in WEIGHTINGS:
            raise ConfigError(
                f"query.weighting must be one of {list(WEIGHTINGS)}, got {self.weighting!r}"
            )
        if self.discount not in DISCOUNTS:
            raise ConfigError(
                f"query.discount must be one of {list(DISCOUNTS)}, got {self.discount!r}"
            )
        if self.normalisation not in NORMALISATIONS:
            raise ConfigError(
                f"query.normalisation must be one of {list(NORMALISATIONS)}, got "
                f"{self.normalisation!r}"
            )
        if self.surface not in SURFACES:
            raise ConfigError(
                f"query.surface must be one of {list(SURFACES)}, got {self.surface!r}"
            )
        if not float(self.temperature) > 0:
            raise ConfigError(f"query.temperature must be > 0, got {self.temperature}")
        normalise(np.zeros(2), self.normalisation, self.quantiles)  # checks the quantiles

    @classmethod
    def from_config(cls, node: Mapping[str, Any] | None) -> QuerySettings:
        """The settings of a config node's keys of the same names (others ignored)."""
        if node is None:
            return cls()
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in dict(node).items() if k in names and v is not None})


@dataclass
class QueryResult:
    """A query's answer at the field's surface.

    Args:
        query: the text (or ``example@x,y,z``).
        points: ``(N, 3)`` surface points.
        relevancy: ``(N,)`` raw relevancy.
        score: ``(N,)`` the relevancy discounted by the confidence
            (:func:`~uniffield.search.relevancy.weighted`; the relevancy without weighting).
        confidence: ``(N,)`` the weighting's confidence in ``[0, 1]`` (``None``: none).
        uncertainty: ``(N,)`` the normalised uncertainty reported per cluster (that of the
            weighting; the TSDF's without weighting), ``None`` without one.
        clusters: the top clusters, best first.
        negatives: the negatives used.
        embedding: ``(D,)`` the query's unit embedding (its maps score against it).
        negative_embeddings: ``(K, D)`` the negatives' embeddings.
        settings: the settings it was scored with.
        mesh: the mesh whose vertices are ``points`` (``surface=mesh``).
    """

    query: str
    points: np.ndarray
    relevancy: np.ndarray
    score: np.ndarray
    confidence: np.ndarray | None
    uncertainty: np.ndarray | None
    clusters: list[Cluster]
    negatives: list[str]
    embedding: np.ndarray
    negative_embeddings: np.ndarray
    settings: QuerySettings
    mesh: Any = None

    @property
    def best(self) -> Cluster | None:
        return self.clusters[0] if self.clusters else None

    def to_json(self) -> dict[str, Any]:
        return {
            "query": self.query,
            "negatives": list(self.negatives),
            "points": int(len(self.points)),
            "max_relevancy": float(self.relevancy.max()) if len(self.relevancy) else None,
            "clusters": [c.to_dict() for c in self.clusters],
        }


def check_query_text(text: Any) -> str:
    """The query, stripped; an :class:`InputError` for an empty or non-string one."""
    if not isinstance(text, str) or not text.strip():
        raise InputError(f"query: the text to search for is empty (got {text!r})")
    return " ".join(text.split())


def drop_small_components(mesh: Any, min_triangles: int) -> Any:
    """``mesh`` without its connected pieces of fewer than ``min_triangles`` triangles (specks
    around single voxels, whose features are no one's), via Open3D."""
    import open3d as o3d

    from uniffield.types import Mesh

    if len(mesh.faces) == 0:
        return mesh
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
    )
    labels, sizes, _ = m.cluster_connected_triangles()
    labels, sizes = np.asarray(labels), np.asarray(sizes)
    keep_faces = sizes[labels] >= min_triangles
    faces = np.asarray(mesh.faces)[keep_faces]
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    colors = None if mesh.vertex_colors is None else np.asarray(mesh.vertex_colors)[used]
    return Mesh(np.asarray(mesh.vertices)[used], remap[faces].astype(np.int32), colors)


def surface_points(
    field: Any, surface: str = "mesh", min_component: int = 1
) -> tuple[np.ndarray, Any]:
    """The points a query is scored at: ``(N, 3)`` and the mesh (``None`` for ``fused`` and
    ``zero_crossing``); ``min_component``: mesh pieces of fewer triangles are left out."""
    semantics = getattr(field, "semantics", None)
    if surface == "auto":
        surface = "fused" if semantics is not None and len(semantics) else "mesh"
    if surface == "fused":
        if semantics is None:
            raise ConfigError(
                "query.surface=fused needs a field with fused teacher features "
                "(model.teacher_fusion in uniffield fuse, FeatureField.attach_teacher)"
            )
        return semantics.centres().cpu().numpy(), None
    if surface == "mesh":
        mesh = field.mesh(color=None, extend=int(getattr(field, "extend", 0) or 0))
        if min_component > 1:
            mesh = drop_small_components(mesh, min_component)
        return np.asarray(mesh.vertices, np.float64), mesh
    if surface != "zero_crossing":
        raise ConfigError(f"query.surface must be one of {list(SURFACES)}, got {surface!r}")
    tsdf = field.decoded_tsdf().cpu().numpy().astype(np.float64)
    observed = field.observed().cpu().numpy().astype(bool)
    centres = field.grid.voxel_centers().astype(np.float64)
    found = []
    for ax in range(3):
        n = tsdf.shape[ax]
        a_sl = tuple(slice(0, n - 1) if i == ax else slice(None) for i in range(3))
        b_sl = tuple(slice(1, n) if i == ax else slice(None) for i in range(3))
        ta, tb = tsdf[a_sl], tsdf[b_sl]
        edge = ((ta < 0) != (tb < 0)) & observed[a_sl] & observed[b_sl]
        t = ta[edge] / (ta[edge] - tb[edge])
        ca, cb = centres[a_sl][edge], centres[b_sl][edge]
        found.append(ca + t[:, None] * (cb - ca))
    return np.concatenate(found) if found else np.zeros((0, 3)), None


def embed_query(
    encoder: Any, text: str, negatives: Sequence[str]
) -> tuple[np.ndarray, list[str], np.ndarray]:
    """``(query (D,), negatives used, their embeddings (K, D))``."""
    neg = negatives_for(text, negatives)
    emb = np.asarray(encoder.encode([text, *neg]), np.float32)
    return unit(emb[0]), neg, unit(emb[1:]).reshape(len(neg), emb.shape[1])


def score(
    features: np.ndarray,
    u_tsdf: np.ndarray | None,
    u_feature: np.ndarray | None,
    query: np.ndarray,
    negatives: np.ndarray,
    settings: QuerySettings,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray | None]:
    """``(relevancy, confidence or None, score, normalised uncertainty or None)`` per point."""
    if features.shape[-1] != query.shape[0]:
        raise InputError(
            f"query: the field's features are {features.shape[-1]}-d but the query embedding is "
            f"{query.shape[0]}-d (a text encoder of another space?)"
        )
    rel = relevancy(features, query, negatives, settings.temperature)
    conf = confidence(
        settings.weighting, u_tsdf, u_feature, settings.normalisation, settings.quantiles
    )
    s = weighted(rel, conf, settings.discount)
    unc = None
    if u_tsdf is not None:
        unc = normalise(u_tsdf, settings.normalisation, settings.quantiles)
        if settings.weighting == "product" and u_feature is not None:
            nf = normalise(u_feature, settings.normalisation, settings.quantiles)
            unc = 1.0 - (1.0 - unc) * (1.0 - nf)
    return rel, conf, s.astype(np.float32), unc


def query_embedding(
    field: Any,
    name: str,
    query: np.ndarray,
    negatives: list[str],
    negative_embeddings: np.ndarray,
    settings: QuerySettings | None = None,
    points: np.ndarray | None = None,
) -> QueryResult:
    """The answer to an embedded query (see :func:`query_text`)."""
    settings = settings or QuerySettings()
    mesh = None
    if points is None:
        points, mesh = surface_points(field, settings.surface, settings.min_component)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    embedded = (query, negative_embeddings, settings)
    if len(points) == 0:
        empty = np.zeros(0, np.float32)
        return QueryResult(name, points, empty, empty, None, None, [], negatives, *embedded, mesh)
    out = field.query(points)
    if out.get("feature") is None:
        raise InputError("query: the field has no feature output (no feature head)")
    rel, conf, s, unc = score(
        out["feature"], _flat(out.get("tsdf_logvar")), _flat(out.get("feature_logvar")),
        query, negative_embeddings, settings,
    )  # fmt: skip
    clusters = clusters_of(points, s, rel, unc, settings, float(field.grid.voxel_size))
    return QueryResult(name, points, rel, s, conf, unc, clusters, negatives, *embedded, mesh)


def clusters_of(
    points: np.ndarray,
    scores: np.ndarray,
    relevancy: np.ndarray | None,
    uncertainty: np.ndarray | None,
    settings: QuerySettings,
    voxel_size: float,
) -> list[Cluster]:
    """:func:`~uniffield.search.clusters.localise` with ``settings``' clustering keys (``eps``
    ``None``: two voxels)."""
    eps = settings.eps if settings.eps is not None else 2.0 * float(voxel_size)
    return localise(
        points, scores, relevancy, uncertainty, top_k=settings.top_k, relative=settings.relative,
        min_score=settings.min_score, eps=eps, min_points=settings.min_points,
        top_fraction=settings.top_fraction,
    )  # fmt: skip


def _flat(a: Any) -> np.ndarray | None:
    return None if a is None else np.asarray(a, np.float32).reshape(-1)


def query_text(
    field: Any,
    text: str,
    *,
    text_encoder: Any = None,
    settings: QuerySettings | None = None,
    points: np.ndarray | None = None,
    where: str = "field",
) -> QueryResult:
    """Where in ``field`` is ``text``?

    Args:
        field: a :class:`~uniffield.field.FeatureField` with a feature head.
        text: the query ("bottle on the shelf").
        text_encoder: an encoder (object with ``encode``), a registered name or config node,
            or ``None``: the teacher's own (:func:`~uniffield.search.space.text_encoder_for`);
            its space must be the teacher's.
        settings: :class:`QuerySettings`.
        points: ``(N, 3)`` points to score instead of the surface.
        where: how messages name the field (its file).

    Raises:
        InputError: an empty query; a field without a feature head; a visual-only teacher.
        ConfigError: a text encoder of another space.
    """
    from uniffield.search.space import check_space, field_teacher, text_encoder_for

    text = check_query_text(text)
    settings = settings or QuerySettings()
    if text_encoder is None or isinstance(text_encoder, str | Mapping):
        encoder = text_encoder_for(field, text_encoder or "auto", where)
    else:
        encoder = text_encoder
        check_space(field_teacher(field, where), encoder, where, type(encoder).__name__)
    q, neg, neg_emb = embed_query(encoder, text, settings.negatives)
    return query_embedding(field, text, q, neg, neg_emb, settings, points)


def query_example(
    field: Any,
    point: Sequence[float],
    *,
    settings: QuerySettings | None = None,
    points: np.ndarray | None = None,
    negatives: np.ndarray | None = None,
    where: str = "field",
) -> QueryResult:
    """Where else in ``field`` is what is at ``point``? The field's feature at the point is the
    query (for any teacher, visual-only ones included); the negatives are ``negatives`` (``(K,
    D)`` embeddings) or, by default, none (relevancy ``sigmoid(tau * cos)``)."""
    from uniffield.search.space import field_teacher

    field_teacher(field, where)  # a feature head and a teacher
    p = np.asarray(point, np.float64).reshape(-1)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise InputError(f"query: example must be a finite point [x, y, z], got {point!r}")
    feature = np.asarray(field.query(p[None])["feature"], np.float32)[0]
    settings = settings or QuerySettings()
    dim = feature.shape[0]
    neg = np.zeros((0, dim), np.float32) if negatives is None else unit(negatives)
    name = "example@" + ",".join(f"{v:.3f}" for v in p)
    return query_embedding(field, name, unit(feature), [], neg, settings, points)


def relevancy_map(
    field: Any,
    camera: Any,
    query: np.ndarray,
    negative_embeddings: np.ndarray,
    settings: QuerySettings | None = None,
    fast: bool = True,
) -> dict[str, np.ndarray]:
    """The query's relevancy seen from ``camera``: the rendered feature map scored per pixel.

    Returns:
        ``rgb`` (H, W, 3), ``relevancy`` and ``score`` (H, W) (0 where nothing is rendered),
        ``hit`` (H, W) bool (the render found a surface).
    """
    settings = settings or QuerySettings()
    layers = ["rgb", "feature", "opacity"]
    if settings.weighting != "none":
        layers.append("u_tsdf")
    if settings.weighting == "product":
        layers.append("u_feature")
    maps = field.render(camera, layers, fast=fast)
    h, w = camera.height, camera.width
    hit = maps["opacity"][..., 0] > 0.5
    feats = maps["feature"].reshape(h * w, -1)
    sel = hit.reshape(-1)
    rel = np.zeros(h * w, np.float32)
    sc = np.zeros(h * w, np.float32)
    if sel.any():
        ut = maps["u_tsdf"].reshape(-1)[sel] if "u_tsdf" in maps else None
        uf = maps["u_feature"].reshape(-1)[sel] if "u_feature" in maps else None
        r, _, s, _ = score(feats[sel], ut, uf, query, negative_embeddings, settings)
        rel[sel], sc[sel] = r, s
    return {
        "rgb": np.clip(maps["rgb"], 0, 1),
        "relevancy": rel.reshape(h, w),
        "score": sc.reshape(h, w),
        "hit": hit,
    }


def look_at(
    position: np.ndarray, target: np.ndarray, up: Sequence[float] = (0, 0, 1)
) -> np.ndarray:
    """A camera-to-world pose (OpenCV axes: x right, y down, z forward) at ``position`` looking
    at ``target``, ``up`` the world's up (another axis when looking along it)."""
    fwd = np.asarray(target, np.float64) - np.asarray(position, np.float64)
    n = np.linalg.norm(fwd)
    if n < 1e-9:
        raise InputError("look_at: the camera sits on its target")
    fwd /= n
    up_v = np.asarray(up, np.float64)
    if abs(float(fwd @ up_v)) > 0.99:
        up_v = np.array([0.0, 1.0, 0.0]) if abs(fwd[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = np.cross(fwd, up_v)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, position
    return pose


def automatic_cameras(
    field: Any,
    clusters: Sequence[Cluster],
    width: int = 320,
    height: int = 240,
    fov_deg: float = 70.0,
    distance: float = 1.5,
) -> list[Any]:
    """One camera per cluster: from the middle of the observed space (z up) towards the
    cluster's centre, stepped back to at least ``distance`` metres from it."""
    from uniffield.types import Camera

    obs = field.observed().cpu().numpy().astype(bool)
    centres = field.grid.voxel_centers()[obs]
    middle = centres.mean(0) if len(centres) else np.asarray(field.grid.origin, np.float64)
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    k = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], np.float64)
    cams = []
    for c in clusters:
        target = np.asarray(c.centre, np.float64)
        d = middle - target
        if np.linalg.norm(d) < distance:
            d = d if np.linalg.norm(d) > 1e-6 else np.array([1.0, 0.0, 0.5])
            d = d / np.linalg.norm(d) * distance
        cams.append(Camera(k, int(width), int(height), look_at(target + d, target)))
    return cams
