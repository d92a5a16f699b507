"""Uncertainty-evaluation metrics (issue #13): sparsification (AUSE, AURG), Spearman rank
correlation with a one-sided significance test, Gaussian negative log-likelihood, calibration of
central intervals (miscalibration area), depth metrics, feature-alignment metrics and a helper
that scores a 3D TSDF uncertainty over the observed and over all voxels.

Conventions shared by every function here (``docs/metrics.md``, "Uncertainty metrics", states
them with the formulas):

- Inputs are numpy arrays (anything :func:`numpy.asarray` takes), computed in float64. A
  *per-pixel* array has the pixel shape ``S`` (``(H, W)``, ``(N,)``, a volume, ...); a
  *per-channel* array has the shape ``S`` or ``S + (C,)`` (its last axis the channels).
- ``valid`` (optional, bool or 0/1 integers) selects the pixels that count; ``None`` selects all.
  Values outside ``valid`` are ignored (they may be NaN); every value inside it must be finite.
- Bad input raises :class:`~uniffield.errors.InputError` naming the argument and the problem:
  shapes that do not match, non-finite values inside ``valid``, a ``valid`` that selects nothing.
- Sparsification (:func:`sparsification`): the NeRF-uncertainty convention (Stochastic NeRF,
  CF-NeRF, Bayes' Rays): 100 fractions ``np.linspace(0, 0.99, 100)``; at a fraction ``f`` the
  ``k(f) = max(1, floor((1 - f) N))`` pixels with the lowest uncertainty (prediction curve) or
  the lowest error (oracle curve) are kept; both curves are divided by their shared maximum;
  ``AUSE = np.trapezoid(prediction - oracle, fractions)``. Ties in the uncertainty are broken by
  a stable sort (``np.argsort(-u, kind="stable")``): of equal uncertainties, the pixel that comes
  first in C order is removed first. ``AURG = np.trapezoid(full - prediction, fractions)``
  (unnormalised; positive: better than a random order, whose curve is the constant full-set
  metric ``full``).
- Calibration (:func:`calibration`): central Gaussian intervals at the levels
  ``np.linspace(0.01, 0.99, 99)``; miscalibration area ``np.trapezoid(|observed - expected|,
  levels)`` (uncertainty-toolbox's ``miscalibration_area`` takes ``np.linspace(0, 1, 100)`` and
  the exact area where the two curves cross inside an interval; with its levels the observed
  coverages are identical and the areas differ only at crossings, by about 1e-5).
- Spearman (:func:`spearman_images`): ``scipy.stats.spearmanr`` per image, the one-sided
  p-value of ``alternative="greater"``; images with fewer than 10 valid pixels or a constant
  uncertainty or error are skipped (and counted).

PSNR and SSIM are not re-implemented: :func:`psnr` (``uniffield.eval.images``),
:func:`masked_psnr` and :func:`masked_ssim` (``uniffield.eval.heldout``) are re-exported here.
``masked_ssim`` is scikit-image's SSIM with the settings of Wang et al. (``data_range=1``, a
Gaussian window of ``sigma=1.5``, no sample covariance), averaged over the masked pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from uniffield.errors import InputError
from uniffield.eval.heldout import masked_psnr, masked_ssim
from uniffield.eval.images import psnr

__all__ = [
    "DEFAULT_FRACTIONS",
    "DEFAULT_LEVELS",
    "METRICS",
    "Calibration",
    "Sparsification",
    "SparsificationSummary",
    "SpearmanSummary",
    "calibration",
    "depth_metrics",
    "feature_metrics",
    "gaussian_nll",
    "masked_psnr",
    "masked_ssim",
    "mean_sparsification",
    "miscalibration_area",
    "psnr",
    "sparsification",
    "sparsification_errors",
    "spearman_image",
    "spearman_images",
    "tsdf_uncertainty",
]

#: The fractions of pixels removed along a sparsification curve.
DEFAULT_FRACTIONS = np.linspace(0.0, 0.99, 100)
#: The expected coverage levels of a calibration curve.
DEFAULT_LEVELS = np.linspace(0.01, 0.99, 99)
DEFAULT_FRACTIONS.flags.writeable = False
DEFAULT_LEVELS.flags.writeable = False
#: The error metrics of a sparsification curve.
METRICS = ("mae", "mse", "rmse")
#: Spearman correlations need at least this many valid pixels (fewer: the image is skipped).
MIN_SPEARMAN_PIXELS = 10


# ----------------------------------------------------------------------------- input checks
def _array(name: str, value: Any) -> np.ndarray:
    """``value`` as a float64 array, or :class:`InputError` naming ``name``."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not a numeric array ({e})") from None
    return a


def _same_shape(name: str, a: np.ndarray, other: str, b: np.ndarray) -> None:
    if a.shape != b.shape:
        raise InputError(f"{name}: shape {a.shape} does not match the shape {b.shape} of {other}")


def _mask(valid: Any, shape: tuple[int, ...], name: str = "valid") -> np.ndarray:
    """``valid`` as a bool array of ``shape`` (all ``True`` for ``None``)."""
    if valid is None:
        return np.ones(shape, bool)
    m = np.asarray(valid)
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.integer) or not np.isin(m, (0, 1)).all():
            raise InputError(f"{name}: must be a bool mask (or 0/1 integers), got dtype {m.dtype}")
        m = m.astype(bool)
    if m.shape != tuple(shape):
        raise InputError(f"{name}: shape {m.shape} does not match the pixel shape {tuple(shape)}")
    return m


def _nonempty(mask: np.ndarray, name: str = "valid") -> None:
    if not mask.any():
        raise InputError(f"{name}: selects no pixel (an empty mask)")


def _finite(name: str, a: np.ndarray, mask: np.ndarray) -> None:
    """``a`` finite wherever ``mask`` (broadcast to ``a``'s shape) is set."""
    bad = ~np.isfinite(a) & np.broadcast_to(mask, a.shape)
    if bad.any():
        raise InputError(f"{name}: {int(bad.sum())} non-finite value(s) inside the valid mask")


def _per_pixel_or_channel(name: str, a: np.ndarray, full: tuple[int, ...]) -> np.ndarray:
    """``a`` of shape ``full`` or ``full[:-1]`` (one value shared by a pixel's channels),
    broadcast to ``full``."""
    if a.shape == full:
        return a
    if len(full) >= 1 and a.shape == full[:-1]:
        return np.broadcast_to(a[..., None], full)
    raise InputError(f"{name}: shape {a.shape} must be {full} or, one value per pixel, {full[:-1]}")


def _channel_mask(valid: Any, full: tuple[int, ...]) -> np.ndarray:
    """``valid`` of shape ``full`` or ``full[:-1]`` as a bool mask of shape ``full``."""
    if valid is None:
        return np.ones(full, bool)
    m = _mask(valid, np.shape(valid))
    return _per_pixel_or_channel("valid", m, full)


def _fractions(fractions: Any) -> np.ndarray:
    f = DEFAULT_FRACTIONS if fractions is None else _array("fractions", fractions)
    if f.ndim != 1 or f.size < 2:
        raise InputError(f"fractions: must be 1-d with at least 2 values, got shape {f.shape}")
    if not np.isfinite(f).all() or f.min() < 0.0 or f.max() >= 1.0:
        raise InputError("fractions: every fraction must be finite and in [0, 1)")
    if (np.diff(f) <= 0).any():
        raise InputError("fractions: must be strictly increasing")
    return f


# ----------------------------------------------------------------------------- sparsification
@dataclass(frozen=True)
class Sparsification:
    """The sparsification curves of one view and their areas.

    ``oracle`` and ``prediction`` are the curves *before* normalisation (in the units of the
    metric); ``scale`` is their shared maximum, by which :attr:`ause` normalises them
    (:meth:`normalised`). ``area`` is the same difference unnormalised and ``aurg`` the area under
    the random-gain curve, ``np.trapezoid(full - prediction, fractions)``, unnormalised (positive:
    the uncertainty ranks the errors better than a random order).
    """

    fractions: np.ndarray
    oracle: np.ndarray
    prediction: np.ndarray
    ause: float
    area: float
    aurg: float
    metric: str
    full: float
    scale: float
    pixels: int

    def normalised(self) -> tuple[np.ndarray, np.ndarray]:
        """``(oracle, prediction)`` divided by :attr:`scale` (zeros when it is 0)."""
        if self.scale == 0.0:
            return np.zeros_like(self.oracle), np.zeros_like(self.prediction)
        return self.oracle / self.scale, self.prediction / self.scale


def _kept(n: int, fractions: np.ndarray) -> np.ndarray:
    """``k(f) = max(1, floor((1 - f) n))`` pixels kept at each fraction; ``(1 - f) n`` is rounded
    to 6 decimals first, so that round-off in ``f`` (``0.57`` is not exact) drops no pixel."""
    k = np.floor(np.round((1.0 - fractions) * n, 6)).astype(np.int64)
    return np.clip(k, 1, n)


def _curve(e_removal_order: np.ndarray, kept: np.ndarray, metric: str) -> np.ndarray:
    """The metric over the last ``kept`` values of ``e`` in removal order (those kept)."""
    tail = np.cumsum(e_removal_order[::-1])[kept - 1] / kept
    return np.sqrt(tail) if metric == "rmse" else tail


def sparsification_errors(
    errors: Any,
    u: Any,
    *,
    metric: str = "mae",
    valid: Any = None,
    fractions: Any = None,
) -> Sparsification:
    """The sparsification curves and AUSE of per-pixel ``errors`` ranked by ``u``.

    Args:
        errors: per-pixel errors ``e >= 0`` as the metric averages them: the absolute error for
            ``"mae"``, the squared error for ``"mse"`` and ``"rmse"`` (already averaged over the
            channels).
        u: per-pixel uncertainty, same shape; larger: less certain.
        metric: ``"mae"`` / ``"mse"``: the curve is the mean of ``e`` over the kept pixels;
            ``"rmse"``: its square root.
        valid: the pixels that count (default all).
        fractions: the removed fractions (default ``np.linspace(0, 0.99, 100)``), strictly
            increasing in ``[0, 1)``.
    """
    if metric not in METRICS:
        raise InputError(f"metric: must be one of {', '.join(METRICS)}, got {metric!r}")
    e, uu = _array("errors", errors), _array("u", u)
    _same_shape("u", uu, "errors", e)
    m = _mask(valid, e.shape)
    _nonempty(m)
    _finite("errors", e, m)
    _finite("u", uu, m)
    e, uu = e[m], uu[m]
    if (e < 0).any():
        raise InputError(f"errors: {int((e < 0).sum())} negative value(s); errors must be >= 0")
    f = _fractions(fractions)
    kept = _kept(e.size, f)
    prediction = _curve(e[np.argsort(-uu, kind="stable")], kept, metric)
    oracle = _curve(e[np.argsort(-e, kind="stable")], kept, metric)
    full = float(np.sqrt(e.mean()) if metric == "rmse" else e.mean())
    scale = float(max(oracle.max(), prediction.max()))
    area = float(np.trapezoid(prediction - oracle, f))
    ause = 0.0 if scale == 0.0 else float(np.trapezoid(prediction / scale - oracle / scale, f))
    aurg = float(np.trapezoid(full - prediction, f))
    return Sparsification(f, oracle, prediction, ause, area, aurg, metric, full, scale, e.size)


def sparsification(
    pred: Any,
    gt: Any,
    u: Any,
    *,
    metric: str = "mae",
    valid: Any = None,
    fractions: Any = None,
) -> Sparsification:
    """The sparsification curves and AUSE of one view.

    Args:
        pred, gt: the prediction and its ground truth, per-channel (pixel shape ``S`` or
            ``S + (C,)``), same shape.
        u: per-pixel uncertainty, shape ``S`` (e.g. a rendered log-variance; only its order
            matters).
        metric: ``"mae"``: per-pixel error ``|pred - gt|`` averaged over the channels, the curve
            its mean over the kept pixels; ``"mse"``: the squared error averaged over the
            channels, the curve its mean; ``"rmse"``: the square root of that mean.
        valid: per-pixel mask, shape ``S``.
        fractions: see :func:`sparsification_errors`.
    """
    if metric not in METRICS:
        raise InputError(f"metric: must be one of {', '.join(METRICS)}, got {metric!r}")
    p, g, uu = _array("pred", pred), _array("gt", gt), _array("u", u)
    _same_shape("gt", g, "pred", p)
    if p.shape != uu.shape and p.shape[:-1] != uu.shape:
        raise InputError(
            f"u: shape {uu.shape} must be the pixel shape of pred {p.shape}: {p.shape} or "
            f"{p.shape[:-1]}"
        )
    m = _mask(valid, uu.shape)
    _nonempty(m)
    _finite("pred", p, m if p.shape == uu.shape else m[..., None])
    _finite("gt", g, m if p.shape == uu.shape else m[..., None])
    with np.errstate(invalid="ignore"):  # NaN outside the mask
        d = np.abs(p - g) if metric == "mae" else (p - g) ** 2
    e = d if p.shape == uu.shape else d.mean(axis=-1)
    e = np.where(m, e, 0.0)
    return sparsification_errors(e, uu, metric=metric, valid=m, fractions=fractions)


@dataclass(frozen=True)
class SparsificationSummary:
    """The mean over views of :class:`Sparsification` results: ``ause``, ``area`` and ``aurg``
    the means of the views' values; ``oracle`` and ``prediction`` the means of the views'
    *normalised* curves (so ``ause == np.trapezoid(prediction - oracle, fractions)``)."""

    fractions: np.ndarray
    oracle: np.ndarray
    prediction: np.ndarray
    ause: float
    area: float
    aurg: float
    metric: str
    views: int


def mean_sparsification(views: Sequence[Sparsification]) -> SparsificationSummary:
    """Average per-view sparsification results (same metric and fractions) over the views, each
    view weighing the same whatever its pixel count."""
    views = list(views)
    if not views:
        raise InputError("views: no view to average")
    first = views[0]
    for i, v in enumerate(views):
        if not isinstance(v, Sparsification):
            raise InputError(f"views[{i}]: not a Sparsification, got {type(v).__name__}")
        if v.metric != first.metric:
            raise InputError(f"views[{i}]: metric {v.metric!r} differs from {first.metric!r}")
        if v.fractions.shape != first.fractions.shape or not np.array_equal(
            v.fractions, first.fractions
        ):
            raise InputError(f"views[{i}]: its fractions differ from those of views[0]")
    curves = [v.normalised() for v in views]
    return SparsificationSummary(
        fractions=first.fractions,
        oracle=np.mean([c[0] for c in curves], axis=0),
        prediction=np.mean([c[1] for c in curves], axis=0),
        ause=float(np.mean([v.ause for v in views])),
        area=float(np.mean([v.area for v in views])),
        aurg=float(np.mean([v.aurg for v in views])),
        metric=first.metric,
        views=len(views),
    )


# ----------------------------------------------------------------------------- Spearman
def spearman_image(
    u: Any, err: Any, valid: Any = None, *, min_pixels: int = MIN_SPEARMAN_PIXELS
) -> tuple[float, float] | None:
    """``(rho, p)`` of one image: Spearman's rank correlation (``scipy.stats.spearmanr``) of the
    per-pixel ``u`` with ``err`` over ``valid`` and the one-sided p-value of ``rho > 0``
    (``alternative="greater"``); ``None`` (skipped) with fewer than ``min_pixels`` valid pixels
    or a constant ``u`` or ``err`` there."""
    from scipy.stats import spearmanr

    uu, e = _array("u", u), _array("err", err)
    _same_shape("err", e, "u", uu)
    m = _mask(valid, uu.shape)
    _finite("u", uu, m)
    _finite("err", e, m)
    uu, e = uu[m], e[m]
    if uu.size < min_pixels or np.ptp(uu) == 0 or np.ptp(e) == 0:
        return None
    res = spearmanr(uu, e, alternative="greater")
    return float(res.statistic), float(res.pvalue)


@dataclass(frozen=True)
class SpearmanSummary:
    """Per-image Spearman correlations and their summary.

    ``rho`` and ``pvalue`` hold one value per image (NaN for a skipped one); ``mean_rho`` is the
    mean of ``rho`` over the scored images, ``significant`` the number of scored images with
    ``rho > 0`` and ``p < alpha`` (one-sided) and ``significant_share = significant / scored``
    (NaN when no image was scored)."""

    rho: tuple[float, ...]
    pvalue: tuple[float, ...]
    mean_rho: float
    significant_share: float
    significant: int
    scored: int
    skipped: int


def spearman_images(
    u: Sequence[Any],
    err: Sequence[Any],
    valid: Sequence[Any] | None = None,
    *,
    alpha: float = 0.05,
    min_pixels: int = MIN_SPEARMAN_PIXELS,
) -> SpearmanSummary:
    """Spearman's rho of each image's uncertainty with its error (:func:`spearman_image`), the
    share of scored images with a positive rho significant at ``p < alpha`` (one-sided), and
    the mean rho.

    Args:
        u, err: one per-pixel array per image (images may differ in size), ``err[i]`` the shape
            of ``u[i]``.
        valid: ``None`` or one mask (or ``None``) per image.
    """
    us, es = list(u), list(err)
    if not us:
        raise InputError("u: no image")
    if len(es) != len(us):
        raise InputError(f"err: {len(es)} images, but u has {len(us)}")
    vs = [None] * len(us) if valid is None else list(valid)
    if len(vs) != len(us):
        raise InputError(f"valid: {len(vs)} masks, but u has {len(us)} images")
    if not 0.0 < alpha < 1.0:
        raise InputError(f"alpha: must be in (0, 1), got {alpha!r}")
    rho: list[float] = []
    pval: list[float] = []
    for i, (ui, ei, vi) in enumerate(zip(us, es, vs, strict=True)):
        try:
            r = spearman_image(ui, ei, vi, min_pixels=min_pixels)
        except InputError as e:
            raise InputError(f"image {i}: {e}") from None
        rho.append(float("nan") if r is None else r[0])
        pval.append(float("nan") if r is None else r[1])
    ok = ~np.isnan(rho)
    scored = int(ok.sum())
    sig = int(sum(1 for r, p in zip(rho, pval, strict=True) if r > 0 and p < alpha))
    return SpearmanSummary(
        rho=tuple(rho),
        pvalue=tuple(pval),
        mean_rho=float(np.mean(np.asarray(rho)[ok])) if scored else float("nan"),
        significant_share=sig / scored if scored else float("nan"),
        significant=sig,
        scored=scored,
        skipped=len(rho) - scored,
    )


# ----------------------------------------------------------------------------- Gaussian NLL
def gaussian_nll(x: Any, mu: Any, logvar: Any, valid: Any = None) -> float:
    """Mean Gaussian negative log-likelihood (nats) of ``x`` under ``N(mu, exp(logvar))``:
    the mean over the valid elements of ``0.5 (log(2 pi) + logvar + (x - mu)^2 / exp(logvar))``
    (``torch.nn.GaussianNLLLoss(full=True)`` with ``var = exp(logvar)``).

    ``x`` and ``mu`` have the same shape; ``logvar`` and ``valid`` that shape or, one per pixel
    shared by its channels, the shape without the last axis.
    """
    xx, mm, lv = _array("x", x), _array("mu", mu), _array("logvar", logvar)
    _same_shape("mu", mm, "x", xx)
    lv = _per_pixel_or_channel("logvar", lv, xx.shape)
    m = _channel_mask(valid, xx.shape)
    _nonempty(m)
    for name, a in (("x", xx), ("mu", mm), ("logvar", lv)):
        _finite(name, a, m)
    xx, mm, lv = xx[m], mm[m], lv[m]
    return float(np.mean(0.5 * (math.log(2.0 * math.pi) + lv + (xx - mm) ** 2 * np.exp(-lv))))


# ----------------------------------------------------------------------------- calibration
@dataclass(frozen=True)
class Calibration:
    """A calibration curve of central Gaussian intervals: at each expected coverage
    ``expected[i]`` the share ``observed[i]`` of samples inside their interval; ``area`` the
    miscalibration area ``np.trapezoid(|observed - expected|, expected)``."""

    expected: np.ndarray
    observed: np.ndarray
    area: float
    samples: int


def calibration(
    x: Any, mu: Any, sigma: Any, valid: Any = None, *, levels: Any = None
) -> Calibration:
    """The calibration curve of Gaussian predictions ``N(mu, sigma^2)`` of ``x``.

    At each expected coverage ``p`` of ``levels`` (default ``np.linspace(0.01, 0.99, 99)``),
    the observed coverage is the share of valid samples with ``|x - mu| <= z sigma``,
    ``z = scipy.stats.norm.ppf((1 + p) / 2)`` (the central interval of probability ``p``). The
    miscalibration area is ``np.trapezoid(|observed - expected|, levels)``: 0 for a calibrated
    predictor; over ``[0.01, 0.99]`` it is at most about 0.49.

    ``x`` and ``mu`` have the same shape; ``sigma`` (``> 0``; ``exp(logvar / 2)``) and ``valid``
    that shape or the shape without the last axis (one per pixel, shared by its channels).
    ``levels`` must be strictly increasing in ``[0, 1]``.
    """
    from scipy.stats import norm

    xx, mm, ss = _array("x", x), _array("mu", mu), _array("sigma", sigma)
    _same_shape("mu", mm, "x", xx)
    ss = _per_pixel_or_channel("sigma", ss, xx.shape)
    m = _channel_mask(valid, xx.shape)
    _nonempty(m)
    for name, a in (("x", xx), ("mu", mm), ("sigma", ss)):
        _finite(name, a, m)
    xx, mm, ss = xx[m], mm[m], ss[m]
    if (ss <= 0).any():
        raise InputError(f"sigma: {int((ss <= 0).sum())} value(s) <= 0; sigma must be > 0")
    p = DEFAULT_LEVELS if levels is None else _array("levels", levels)
    if p.ndim != 1 or p.size < 2 or not np.isfinite(p).all():
        raise InputError(f"levels: must be 1-d, finite, at least 2 values, got shape {p.shape}")
    if p.min() < 0.0 or p.max() > 1.0 or (np.diff(p) <= 0).any():
        raise InputError("levels: must be strictly increasing in [0, 1]")
    z = norm.ppf((1.0 + p) / 2.0)
    t = np.sort(np.abs(xx - mm) / ss)
    observed = np.searchsorted(t, z, side="right") / t.size  # share with |x - mu| / sigma <= z
    area = float(np.trapezoid(np.abs(observed - p), p))
    return Calibration(p, observed, area, int(t.size))


def miscalibration_area(
    x: Any, mu: Any, sigma: Any, valid: Any = None, *, levels: Any = None
) -> float:
    """The miscalibration area of :func:`calibration`."""
    return calibration(x, mu, sigma, valid, levels=levels).area


# ----------------------------------------------------------------------------- depth
def depth_metrics(
    pred: Any, gt: Any, valid: Any = None, *, threshold: float = 1.25
) -> dict[str, float]:
    """Depth metrics over the pixels of ``valid`` with ``gt > 0`` and ``pred > 0``:

    - ``abs_rel``: mean of ``|pred - gt| / gt``;
    - ``rmse``: ``sqrt(mean((pred - gt)^2))`` (the units of the depths);
    - ``delta``: share with ``max(pred / gt, gt / pred) < threshold`` (1.25, strictly less);
    - ``pixels``: the number of pixels scored.
    """
    p, g = _array("pred", pred), _array("gt", gt)
    _same_shape("gt", g, "pred", p)
    m = _mask(valid, p.shape)
    _finite("pred", p, m)
    _finite("gt", g, m)
    with np.errstate(invalid="ignore"):
        m = m & (g > 0) & (p > 0)
    if not m.any():
        raise InputError("valid: no pixel has gt > 0 and pred > 0 (nothing to score)")
    p, g = p[m], g[m]
    ratio = np.maximum(p / g, g / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "rmse": float(np.sqrt(np.mean((p - g) ** 2))),
        "delta": float(np.mean(ratio < threshold)),
        "pixels": int(p.size),
    }


# ----------------------------------------------------------------------------- features
def feature_metrics(pred: Any, gt: Any, valid: Any = None) -> dict[str, float]:
    """Alignment of ``(..., D)`` feature maps after L2-normalising each pixel's vector
    (``a = pred / |pred|``, ``b = gt / |gt|``), over the pixels of ``valid`` (shape ``(...)``):

    - ``cosine_distance``: mean over pixels of ``1 - a . b``;
    - ``mae``: mean over pixels and the ``D`` channels of ``|a - b|``;
    - ``mse``: mean over pixels and channels of ``(a - b)^2``;
    - ``rmse``: ``sqrt(mean over pixels of |a - b|^2)``, the root mean square of the per-pixel
      Euclidean distance (in ``[0, 2]``, independent of ``D``): ``rmse^2 = D mse =
      2 cosine_distance``;
    - ``pixels``: the number of pixels scored.

    A zero vector (which has no direction) inside ``valid`` is an :class:`InputError`.
    """
    p, g = _array("pred", pred), _array("gt", gt)
    _same_shape("gt", g, "pred", p)
    if p.ndim < 1 or p.shape[-1] < 1:
        raise InputError(f"pred: must have a feature axis last, got shape {p.shape}")
    m = _mask(valid, p.shape[:-1])
    _nonempty(m)
    _finite("pred", p, m[..., None])
    _finite("gt", g, m[..., None])
    p, g = p[m], g[m]
    out: dict[str, float] = {}
    for name, a in (("pred", p), ("gt", g)):
        n = np.linalg.norm(a, axis=-1)
        if (n == 0).any():
            raise InputError(f"{name}: {int((n == 0).sum())} zero feature vector(s) in valid")
    a = p / np.linalg.norm(p, axis=-1, keepdims=True)
    b = g / np.linalg.norm(g, axis=-1, keepdims=True)
    d = a - b
    out["cosine_distance"] = float(np.mean(1.0 - np.sum(a * b, axis=-1)))
    out["mae"] = float(np.mean(np.abs(d)))
    out["mse"] = float(np.mean(d**2))
    out["rmse"] = float(np.sqrt(np.mean(np.sum(d**2, axis=-1))))
    out["pixels"] = int(p.shape[0])
    return out


# ----------------------------------------------------------------------------- 3D TSDF
def tsdf_uncertainty(
    pred_tsdf: Any,
    gt_tsdf: Any,
    logvar: Any,
    observed: Any,
    valid: Any = None,
    *,
    fractions: Any = None,
) -> dict[str, float]:
    """How well a TSDF log-variance volume ranks the TSDF error ``|pred_tsdf - gt_tsdf|``, over
    the observed voxels and over all voxels, separately.

    For each set ``s`` of voxels (``observed``: ``valid & observed``; ``all``: ``valid``):
    ``s/spearman`` (rho of :func:`spearman_image`, NaN when skipped), ``s/spearman_p`` (its
    one-sided p-value), ``s/ause_mae`` (:func:`sparsification_errors` with ``metric="mae"``) and
    ``s/voxels``. All four volumes have the same shape; ``valid`` (default all) the voxels that
    have a ground truth.
    """
    p, g, lv = _array("pred_tsdf", pred_tsdf), _array("gt_tsdf", gt_tsdf), _array("logvar", logvar)
    _same_shape("gt_tsdf", g, "pred_tsdf", p)
    _same_shape("logvar", lv, "pred_tsdf", p)
    obs = _mask(observed, p.shape, "observed")
    m = _mask(valid, p.shape)
    _nonempty(m)
    for name, a in (("pred_tsdf", p), ("gt_tsdf", g), ("logvar", lv)):
        _finite(name, a, m)
    if not (m & obs).any():
        raise InputError("observed: selects no valid voxel")
    with np.errstate(invalid="ignore"):
        err = np.where(m, np.abs(p - g), 0.0)
    out: dict[str, float] = {}
    for key, sel in (("observed", m & obs), ("all", m)):
        r = spearman_image(lv, err, sel)
        s = sparsification_errors(err, lv, metric="mae", valid=sel, fractions=fractions)
        out[f"{key}/spearman"] = float("nan") if r is None else r[0]
        out[f"{key}/spearman_p"] = float("nan") if r is None else r[1]
        out[f"{key}/ause_mae"] = s.ause
        out[f"{key}/voxels"] = int(sel.sum())
    return out
