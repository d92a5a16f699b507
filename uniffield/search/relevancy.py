"""Relevancy of features to a query against negatives, and its uncertainty weighting.

Relevancy (LERF, Kerr et al. 2023; GeFF): for a feature ``f``, the query embedding ``q`` and
negatives ``n_1..n_K`` (all unit vectors, cosine similarities ``c_q`` and ``c_i``),

    rel(f) = min_i softmax(tau * [c_q, c_i])[0] = min_i 1 / (1 + exp(tau * (c_i - c_q)))

so 0.5 means "no closer to the query than to some negative". Uncertainty weighting
(:func:`weighted`) scales by a confidence in ``[0, 1]`` (:func:`confidence`: the inverse of the
normalised TSDF uncertainty, or the product of the TSDF's and the feature's inverses, normalised
min-max or between quantiles, clipped) the relevancy's evidence for the query, what it has above
chance (0.5), or with ``discount=relevancy`` the relevancy itself.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from uniffield.errors import ConfigError, InputError

#: LERF's canonical negatives plus scene-level ones
DEFAULT_NEGATIVES: tuple[str, ...] = (
    "object", "things", "stuff", "texture", "wall", "floor", "ceiling",
)  # fmt: skip
#: uncertainty weightings: none; the TSDF's confidence; the TSDF's times the feature's
WEIGHTINGS: tuple[str, ...] = ("none", "spatial", "product")
#: what a confidence scales: the evidence above chance, or the whole relevancy
DISCOUNTS: tuple[str, ...] = ("evidence", "relevancy")
#: the relevancy of a point no closer to the query than to some negative
CHANCE = 0.5
#: normalisations of an uncertainty to [0, 1]
NORMALISATIONS: tuple[str, ...] = ("minmax", "quantile")


def unit(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """``x`` scaled to unit length along ``axis`` (zero vectors stay zero)."""
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(n, 1e-12)


def negatives_for(query: str, negatives: Sequence[str]) -> list[str]:
    """The negatives less any equal to the query (case and spacing ignored): a query for
    "wall" is not scored against "wall"."""
    key = " ".join(query.lower().split())
    return [n for n in negatives if " ".join(str(n).lower().split()) != key]


def relevancy(
    features: np.ndarray, query: np.ndarray, negatives: np.ndarray, temperature: float = 10.0
) -> np.ndarray:
    """Relevancy of each feature (module docstring).

    Args:
        features: ``(N, D)`` features (normalised here).
        query: ``(D,)`` query embedding.
        negatives: ``(K, D)`` negative embeddings; ``K = 0``: ``sigmoid(tau * c_q)``.
        temperature: ``tau`` > 0.

    Returns:
        ``(N,)`` float32 in ``(0, 1)``.
    """
    if not temperature > 0:
        raise ConfigError(f"query.temperature must be > 0, got {temperature}")
    f = unit(features)
    if f.ndim != 2:
        raise InputError(f"relevancy: features must be (N, D), got {f.shape}")
    q = unit(np.asarray(query, np.float32).reshape(-1))
    neg = unit(np.asarray(negatives, np.float32).reshape(-1, f.shape[1]))
    if q.shape[0] != f.shape[1]:
        raise InputError(
            f"relevancy: the query is {q.shape[0]}-d but the features are {f.shape[1]}-d"
        )
    cq = f @ q
    if len(neg) == 0:
        return (1.0 / (1.0 + np.exp(-temperature * cq))).astype(np.float32)
    cn = f @ neg.T
    p = 1.0 / (1.0 + np.exp(np.clip(temperature * (cn - cq[:, None]), -60, 60)))
    return p.min(axis=1).astype(np.float32)


def normalise(
    values: np.ndarray, mode: str = "quantile", quantiles: Sequence[float] = (0.05, 0.95)
) -> np.ndarray:
    """``values`` mapped to ``[0, 1]``: min-max, or linearly between two quantiles and
    clipped. Non-finite values count as the largest. A constant array maps to 0."""
    if mode not in NORMALISATIONS:
        raise ConfigError(
            f"query.normalisation must be one of {list(NORMALISATIONS)}, got {mode!r}"
        )
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    finite = np.isfinite(v)
    if not finite.any():
        return np.ones(v.shape, np.float32)
    if mode == "minmax":
        lo, hi = float(v[finite].min()), float(v[finite].max())
    else:
        q = [float(x) for x in quantiles]
        if len(q) != 2 or not 0.0 <= q[0] < q[1] <= 1.0:
            raise ConfigError(f"query.quantiles must be [low, high] in [0, 1], low < high; got {q}")
        lo, hi = (float(x) for x in np.quantile(v[finite], q))
    out = np.where(finite, (v - lo) / (hi - lo) if hi > lo else 0.0, 1.0)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def confidence(
    weighting: str,
    u_tsdf: np.ndarray | None,
    u_feature: np.ndarray | None,
    normalisation: str = "quantile",
    quantiles: Sequence[float] = (0.05, 0.95),
) -> np.ndarray | None:
    """The weight of each point's relevancy (``None`` for ``none``): the inverse
    ``1 / (1 + n(u_tsdf))`` (``spatial``) or ``1 / ((1 + n(u_tsdf)) (1 + n(u_feature)))``
    (``product``), ``n`` the normalisation of a log-variance to ``[0, 1]``: the most certain
    points keep their relevancy, the least certain half of it (a quarter for ``product``).

    Measured (issue 14, ``bench/query.py``, 2 scenes, fused features): the complement
    ``1 - n(u)`` zeroes the least certain points, which are the objects themselves (their TSDF
    and the features fused at their boundaries vary most), and cut top-1 success on names from
    97.6 % (none) to 58.5 % (spatial) and 41.5 % (product); the inverse to 90.2 % and 65.9 %."""
    if weighting not in WEIGHTINGS:
        raise ConfigError(f"query.weighting must be one of {list(WEIGHTINGS)}, got {weighting!r}")
    if weighting == "none":
        return None
    if u_tsdf is None:
        raise InputError(f"query.weighting={weighting} needs the TSDF uncertainty (u_tsdf)")
    w = 1.0 / (1.0 + normalise(u_tsdf, normalisation, quantiles))
    if weighting == "product":
        if u_feature is None:
            raise InputError("query.weighting=product needs the feature uncertainty (u_feature)")
        w = w / (1.0 + normalise(u_feature, normalisation, quantiles))
    return w.astype(np.float32)


def weighted(rel: np.ndarray, conf: np.ndarray | None, discount: str = "evidence") -> np.ndarray:
    """The score of each point: its relevancy ``rel`` discounted by its confidence ``conf``.

    ``evidence`` (default): ``0.5 + conf (rel - 0.5)`` where ``rel > 0.5``, else ``rel``: an
    uncertain point's evidence for the query counts less, and a point no closer to the query
    than to some negative keeps its relevancy, so uncertainty neither creates evidence nor
    turns a confident answer into a non-answer. ``relevancy``: ``conf rel`` (LERF-style), which
    reads the least certain points as irrelevant: on the synthetic test scenes those are the
    objects themselves (their TSDF and the features fused at their boundaries vary most), and
    it lowered top-1 success against no weighting (``docs/queries.md``).

    Args:
        rel: ``(N,)`` relevancy in ``(0, 1)``.
        conf: ``(N,)`` confidence in ``[0, 1]`` (``None``: ``rel`` unchanged).
        discount: ``evidence`` or ``relevancy``.
    """
    if discount not in DISCOUNTS:
        raise ConfigError(f"query.discount must be one of {list(DISCOUNTS)}, got {discount!r}")
    r = np.asarray(rel, np.float32)
    if conf is None:
        return r
    c = np.asarray(conf, np.float32)
    if discount == "relevancy":
        return (r * c).astype(np.float32)
    return np.where(r > CHANCE, CHANCE + c * (r - CHANCE), r).astype(np.float32)
