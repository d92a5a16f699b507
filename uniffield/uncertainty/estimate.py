"""The inference role of an uncertainty method: a mean and a variance per output, per modality.

An uncertainty method has two roles (``docs/uncertainty.md``, "Methods"): the training loss
(:meth:`loss`, e.g. :class:`~uniffield.uncertainty.heteroscedastic.Heteroscedastic`) and the
estimate at inference (:meth:`Estimator.estimate`). :class:`~uniffield.field.FeatureField`
routes every :meth:`~uniffield.field.FeatureField.query` (3D points) and
:meth:`~uniffield.field.FeatureField.render` (2D maps) through the method it holds
(:attr:`~uniffield.field.FeatureField.uncertainty_method`), so a method chosen with one override
(``uncertainty=mc_dropout``) works everywhere the field is used.

Outputs keep their names whatever the method, so every consumer reads the same keys: at points
``rgb`` / ``rgb_logvar``, ``feature`` / ``feature_logvar``, ``tsdf`` / ``tsdf_logvar``; in
renders ``rgb`` / ``u_rgb``, ``feature`` / ``u_feature``, ``depth`` / ``u_tsdf`` (and the
propagated ``u_depth``, ``u_rgb_total``). Every uncertainty is a natural log-variance.

- :class:`Estimator`: one realisation (the field itself), its outputs as they are: the
  heteroscedastic heads' log-variances. The base of every method.
- :class:`SamplingEstimator`: several realisations of the field (T passes with dropout on, K
  ensemble members); the mean of each output over them, and per uncertainty the log of the
  variance of its output over them (the epistemic part, averaged over the output's channels),
  plus, with ``include_aleatoric``, the mean over the realisations of their own predicted
  variance (total = epistemic + aleatoric). The rendered ``u_tsdf`` of a sampling method is the
  variance of the rendered depth, in m^2; its aleatoric part is the realisations' rendered TSDF
  variance times the truncation distance squared (a TSDF error ``e`` is a distance error
  ``e * truncation`` along the surface normal). A single-pass method's ``u_tsdf`` stays in
  normalised-TSDF units; rank metrics (AUSE, Spearman) do not see the difference.

A third-party method subclasses :class:`Estimator` (or :class:`SamplingEstimator` and its
:meth:`~SamplingEstimator.realisations`), or implements :meth:`loss` and :meth:`estimate` itself
(:class:`uniffield.interfaces.UncertaintyMethod`); ``docs/plugins.md`` shows one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import ConfigError

__all__ = [
    "POINT_PAIRS",
    "RENDER_PAIRS",
    "Estimator",
    "Request",
    "SamplingEstimator",
    "aggregate",
]

#: The uncertainty of each output at 3D points: ``log-variance key -> value key``.
POINT_PAIRS: dict[str, str] = {
    "rgb_logvar": "rgb",
    "feature_logvar": "feature",
    "tsdf_logvar": "tsdf",
}
#: The uncertainty of each rendered map: ``layer -> the layer whose spread it measures``.
RENDER_PAIRS: dict[str, str] = {
    "u_rgb": "rgb",
    "u_feature": "feature",
    "u_tsdf": "depth",
    "u_depth": "depth",
    "u_rgb_total": "rgb",
}
#: Smallest variance of a log (keeps ``log`` finite where every realisation agrees exactly).
MIN_VARIANCE = 1e-12


@dataclass
class Request:
    """What an estimate is asked for: one realisation's outputs, and where.

    Attributes:
        kind: ``"points"`` (:meth:`FeatureField.query`) or ``"render"``.
        run: ``(field, keys) -> outputs`` of one realisation (a :class:`FeatureField` without
            a method: its heads' outputs as they are); ``keys`` the render layers to produce
            (``None`` for points: every output).
        keys: the layers asked for (render), ``None`` for points.
        points: ``(P, 3)`` the world points (points).
        camera: the camera (render).
        fast: whether the render is surface-guided (render).
    """

    kind: str
    run: Callable[[Any, Sequence[str] | None], dict[str, Any]]
    keys: Sequence[str] | None = None
    points: Tensor | None = None
    camera: Any = None
    fast: bool = False

    @property
    def pairs(self) -> dict[str, str]:
        """:data:`POINT_PAIRS` or :data:`RENDER_PAIRS`."""
        return POINT_PAIRS if self.kind == "points" else RENDER_PAIRS


def _exp(x: Any) -> Any:
    return torch.exp(x) if isinstance(x, Tensor) else np.exp(x)


def _log(x: Any) -> Any:
    if isinstance(x, Tensor):
        return torch.log(x.clamp(min=MIN_VARIANCE))
    return np.log(np.maximum(x, MIN_VARIANCE)).astype(np.float32)


def _channel_mean(x: Any) -> Any:
    if isinstance(x, Tensor):
        return x.mean(dim=-1, keepdim=True)
    return x.mean(axis=-1, keepdims=True)


def aggregate(
    outputs: Iterator[dict[str, Any]],
    pairs: dict[str, str],
    *,
    include_aleatoric: bool,
    aleatoric_scale: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Mean and spread over realisations, streamed (one realisation in memory at a time).

    Args:
        outputs: the realisations' outputs (same keys and shapes; numpy arrays or tensors).
        pairs: ``uncertainty key -> value key`` (:data:`POINT_PAIRS`, :data:`RENDER_PAIRS`).
        include_aleatoric: add the mean of the realisations' own ``exp(uncertainty)``.
        aleatoric_scale: per uncertainty key, a factor of its aleatoric variance (units).

    Returns:
        Every value key: its mean. Every uncertainty key whose value key is present: the log
        of the population variance of the value over the realisations, averaged over its
        channels (``(..., 1)``), plus the mean aleatoric variance when asked.
    """
    scale = aleatoric_scale or {}
    n = 0
    mean: dict[str, Any] = {}
    m2: dict[str, Any] = {}
    alea: dict[str, Any] = {}
    for out in outputs:
        n += 1
        for k, v in out.items():
            if k in pairs:
                a = _exp(v) * scale.get(k, 1.0)
                alea[k] = a if k not in alea else alea[k] + a
                continue
            if k not in mean:
                mean[k] = v * 1.0
                m2[k] = v * 0.0
                continue
            delta = v - mean[k]
            mean[k] = mean[k] + delta / n
            m2[k] = m2[k] + delta * (v - mean[k])
    if n == 0:
        raise ConfigError("uncertainty estimate: no realisation of the field was evaluated")
    result = dict(mean)
    for k, value in pairs.items():
        if value not in mean:
            continue
        var = _channel_mean(m2[value] / n)
        if include_aleatoric and k in alea:
            var = var + alea[k] / n
        result[k] = _log(var)
    return result


class Estimator:
    """One realisation: the field's outputs as its heads give them (the base of every method).

    Subclasses override :meth:`estimate` (post-process one pass, e.g. replace the
    uncertainties) or derive from :class:`SamplingEstimator`. :meth:`bind` is called when the
    method is set on a field, :meth:`integrate` after each frame the field integrates.
    """

    #: the registry name (also ``meta/uncertainty`` of ``uniffield eval``)
    name = "heteroscedastic"

    def bind(self, field: Any) -> None:
        """Check that ``field`` can serve this method (raise ``ConfigError`` naming why)."""

    def integrate(self, field: Any, frame: Any) -> None:
        """Called after ``field`` integrated ``frame`` (members of an ensemble follow it)."""

    def estimate(self, field: Any, request: Request) -> dict[str, Any]:
        """The outputs at ``request`` (:class:`Request`): one pass of ``field``."""
        return request.run(field, request.keys)

    def stats(self) -> dict[str, float]:
        """Figures of the last estimate (passes, seconds and bytes per pass); empty here."""
        return {}


class SamplingEstimator(Estimator):
    """Several realisations of the field: their mean, and the spread as the uncertainty.

    Args:
        include_aleatoric: add the realisations' mean predicted variance (total uncertainty).
    """

    name = "sampling"

    def __init__(self, include_aleatoric: bool = True) -> None:
        if not isinstance(include_aleatoric, bool):
            raise ConfigError(
                f"uncertainty.include_aleatoric must be true or false, got {include_aleatoric!r}"
            )
        self.include_aleatoric = include_aleatoric
        self._stats: dict[str, float] = {}

    def realisations(self, field: Any) -> Iterator[Any]:
        """The realisations (fields without a method) of ``field``; one at a time."""
        raise NotImplementedError

    def bytes_per_realisation(self, field: Any) -> int:
        """Memory a realisation holds beyond the field itself (its ``V_psi``)."""
        return 0

    def estimate(self, field: Any, request: Request) -> dict[str, Any]:
        """The mean and spread of ``request``'s outputs over :meth:`realisations`."""
        keys = request.keys
        if keys is not None:  # a render: each pass also makes the maps the spreads are of
            extra = [request.pairs[k] for k in keys if k in request.pairs]
            keys = list(dict.fromkeys([*keys, *extra]))
        trunc2 = float(field.truncation) ** 2
        scale = {"u_tsdf": trunc2} if request.kind == "render" else {}
        seconds: list[float] = []

        def passes() -> Iterator[dict[str, Any]]:
            it = iter(self.realisations(field))
            while True:
                t0 = time.perf_counter()
                try:
                    member = next(it)
                except StopIteration:
                    return
                out = request.run(member, keys)
                seconds.append(time.perf_counter() - t0)
                yield out

        out = aggregate(
            passes(),
            request.pairs,
            include_aleatoric=self.include_aleatoric,
            aleatoric_scale=scale,
        )
        self._stats = {
            "passes": float(len(seconds)),
            "seconds_per_pass": float(np.median(seconds)) if seconds else math.nan,
            "bytes_per_pass": float(self.bytes_per_realisation(field)),
        }
        if request.keys is not None:
            out = {k: v for k, v in out.items() if k in request.keys}
        return out

    def stats(self) -> dict[str, float]:
        """``passes``, ``seconds_per_pass`` (median, realisation and evaluation) and
        ``bytes_per_pass`` of the last :meth:`estimate`."""
        return dict(self._stats)
