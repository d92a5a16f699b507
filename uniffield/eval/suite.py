"""The scoring of ``uniffield eval``: one target view at a time, then the summary of a run.

:func:`score_view` scores one rendered target view against its ground truth, per modality
(``rgb``: the colour against ``u_rgb``; ``feature``: the L2-normalised feature against
``u_feature``; ``tsdf``: the rendered depth against ``u_tsdf``), with the metrics of
:mod:`uniffield.eval.uncertainty_metrics`: AUSE (MAE, MSE, RMSE) and AURG per view, Spearman's
rho with its one-sided p-value per view, the Gaussian NLL and the calibration curve. Its result is
a plain JSON-able dict (lists, floats), so a scene's views are written to disk as they finish
and an interrupted run resumes without recomputing them. :func:`score_volume` scores the 3D TSDF
uncertainty of a scene; :func:`summarize` turns the rows of every scene into the flat
``metrics.json`` keys (``docs/evaluation.md`` lists them) and the mean curves.

Conventions (``docs/metrics.md``, "Uncertainty metrics"):

- the pixels scored in a view have a ground-truth depth and a surface in the render (opacity
  above one half, or the fast renderer's surface); features also need a teacher feature;
- view metrics are averaged over all views of all scenes; per-scene metrics (mesh F-score, the
  3D TSDF) over the scenes;
- ``spearman/<m>`` is the mean per-view rho, ``spearman_significant/<m>`` the share of the views
  scored whose rho is positive with a one-sided p below 0.05;
- the NLL of ``tsdf`` is that of the 3D TSDF at the observed voxels under ``tsdf_logvar`` (the
  rendered ``u_tsdf`` of a single-pass method is in TSDF units, of a sampling method in m^2:
  the ranks are comparable, a likelihood of the depth is not);
- ``rgb_total`` and ``depth``: the propagated ``u_rgb_total`` and ``u_depth``
  (:mod:`uniffield.uncertainty.propagation`) against the colour and depth errors, where the
  render has them (``eval.propagated``);
- ``corr/u_rgb_u_tsdf``: the mean per-view Spearman correlation of the two rendered maps with
  each other (how much of each is specific to its modality); ``corr/u_rgb_total_u_depth`` the
  same of the propagated pair.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from uniffield.eval import uncertainty_metrics as um
from uniffield.eval.heldout import masked_psnr, masked_ssim

__all__ = ["MODALITIES", "score_view", "score_volume", "summarize"]

#: The modalities an uncertainty is scored for, and the rendered layer of each.
MODALITIES = {"rgb": "u_rgb", "feature": "u_feature", "tsdf": "u_tsdf"}
#: The propagated uncertainties (:mod:`uniffield.uncertainty.propagation`), scored against the
#: same errors as ``rgb`` and ``tsdf``: ``rgb_total`` (``u_rgb_total``) and ``depth``
#: (``u_depth``), where the render has them.
PROPAGATED = {"rgb_total": "u_rgb_total", "depth": "u_depth"}
#: Curves kept per view (MAE, normalised), for the mean sparsification plots.
CURVE_METRIC = "mae"


def _finite(a: np.ndarray) -> np.ndarray:
    return np.isfinite(a).all(axis=-1) if a.ndim == 3 else np.isfinite(a)


def _uncertainty_scores(
    pred: np.ndarray, gt: np.ndarray, u: np.ndarray, valid: np.ndarray, err: np.ndarray
) -> dict[str, Any]:
    """The uncertainty metrics of one modality of one view."""
    out: dict[str, Any] = {"pixels": int(valid.sum())}
    for metric in um.METRICS:
        s = um.sparsification(pred, gt, u, metric=metric, valid=valid)
        out[f"ause_{metric}"] = s.ause
        out[f"area_{metric}"] = s.area
        out[f"aurg_{metric}"] = s.aurg
        if metric == CURVE_METRIC:
            oracle, prediction = s.normalised()
            out["curve_oracle"] = oracle.tolist()
            out["curve_prediction"] = prediction.tolist()
    r = um.spearman_image(u, err, valid)
    out["rho"], out["p"] = (math.nan, math.nan) if r is None else (float(r[0]), float(r[1]))
    out["nll"] = um.gaussian_nll(gt, pred, u, valid)
    # mean of the squared standardised error over the NLL's elements (what a variance scale
    # needs: summarize's calibrated NLL)
    uu = np.clip(u, -60.0, 60.0)
    z2 = (gt - pred) ** 2 / np.exp(uu if pred.ndim == u.ndim else uu[..., None])
    out["z2"] = float(z2[valid].mean())
    out["elements"] = int(z2[valid].size)
    sigma = np.exp(uu / 2.0)
    cal = um.calibration(gt, pred, sigma, valid)
    out["miscalibration"] = cal.area
    out["calibration"] = cal.observed.tolist()
    return out


def score_view(
    maps: Mapping[str, np.ndarray],
    rgb: np.ndarray,
    depth: np.ndarray,
    hit: np.ndarray,
    feature: np.ndarray | None = None,
) -> dict[str, Any]:
    """The scores of one target view.

    Args:
        maps: the render (``FeatureField.render``): ``rgb`` ``(H, W, 3)``, ``depth``
            ``(H, W, 1)`` and those of ``u_rgb``, ``u_tsdf``, ``feature``, ``u_feature`` it has.
        rgb: ``(H, W, 3)`` ground-truth colour in ``[0, 1]``.
        depth: ``(H, W)`` ground-truth z-depth, metres (0: none).
        hit: ``(H, W)`` bool, the render has a surface there.
        feature: ``(H, W, D)`` the teacher's features (zero vectors: none), or ``None``.

    Returns:
        ``psnr``, ``ssim``, ``depth_l1``, the depth metrics (``depth_abs_rel``, ``depth_rmse``,
        ``depth_delta1``), the feature metrics (``feature_cosine``, ``feature_mae``...), ``corr``
        and per modality a dict (:data:`MODALITIES`) of its uncertainty scores; ``pixels``.
    """
    pred = np.clip(np.asarray(maps["rgb"], np.float64), 0.0, 1.0)
    d = np.asarray(maps["depth"], np.float64)[..., 0]
    valid = np.asarray(hit, bool) & (np.asarray(depth) > 0) & np.isfinite(d)
    out: dict[str, Any] = {"pixels": int(valid.sum())}
    if not valid.any():
        return out
    out["psnr"] = masked_psnr(pred, rgb, valid)
    out["ssim"] = masked_ssim(pred, rgb, valid)
    out["depth_l1"] = float(np.abs(d - depth)[valid].mean())
    dm = um.depth_metrics(d, depth, valid)
    out["depth_abs_rel"], out["depth_rmse"], out["depth_delta1"] = (
        dm["abs_rel"],
        dm["rmse"],
        dm["delta"],
    )
    mods: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
    if "u_rgb" in maps:
        u = np.asarray(maps["u_rgb"], np.float64)[..., 0]
        m = valid & np.isfinite(u)
        mods["rgb"] = (pred, np.asarray(rgb, np.float64), u, m)
    if "u_tsdf" in maps:
        u = np.asarray(maps["u_tsdf"], np.float64)[..., 0]
        m = valid & np.isfinite(u)
        mods["tsdf"] = (d, np.asarray(depth, np.float64), u, m)
    for name, layer in PROPAGATED.items():
        if layer not in maps:
            continue
        u = np.asarray(maps[layer], np.float64)[..., 0]
        m = valid & np.isfinite(u)
        if name == "depth":
            mods[name] = (d, np.asarray(depth, np.float64), u, m)
        else:
            mods[name] = (pred, np.asarray(rgb, np.float64), u, m)
    if feature is not None and "feature" in maps:
        f = np.asarray(maps["feature"], np.float64)
        g = np.asarray(feature, np.float64)
        fv = valid & (np.linalg.norm(g, axis=-1) > 1e-6) & (np.linalg.norm(f, axis=-1) > 1e-12)
        if fv.any():
            fm = um.feature_metrics(f, g, fv)
            for k in ("mae", "mse", "rmse"):
                out[f"feature_{k}"] = fm[k]
            out["feature_cosine"] = fm["cosine_distance"]
            if "u_feature" in maps:
                a = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
                b = g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
                u = np.asarray(maps["u_feature"], np.float64)[..., 0]
                mods["feature"] = (a, b, u, fv & np.isfinite(u))
    for name, (p, g, u, m) in mods.items():
        if int(m.sum()) < um.MIN_SPEARMAN_PIXELS:
            continue
        err = np.abs(p - g).mean(axis=-1) if p.ndim == 3 else np.abs(p - g)
        out[name] = _uncertainty_scores(p, g, u, m, err)
    for key, a, b in (("corr", "rgb", "tsdf"), ("corr_total", "rgb_total", "depth")):
        if a in mods and b in mods:
            both = valid & np.isfinite(mods[a][2]) & np.isfinite(mods[b][2])
            r = um.spearman_image(mods[a][2], mods[b][2], both)
            out[key] = math.nan if r is None else float(r[0])
    return out


def score_volume(
    pred: np.ndarray,
    gt: np.ndarray,
    logvar: np.ndarray,
    observed: np.ndarray,
) -> dict[str, float]:
    """The 3D TSDF uncertainty of a scene (:func:`uncertainty_metrics.tsdf_uncertainty`, over
    the observed and over all voxels) and the NLL of the TSDF at the observed voxels."""
    out = {f"tsdf3d_{k}": v for k, v in um.tsdf_uncertainty(pred, gt, logvar, observed).items()}
    out["nll_tsdf3d"] = um.gaussian_nll(gt, pred, logvar, observed)
    return out


def _mean(values: Sequence[float]) -> float:
    v = [float(x) for x in values if x is not None and not math.isnan(float(x))]
    return float(np.mean(v)) if v else math.nan


def _calibrated_nll(scenes: Sequence[Mapping[str, Any]], mod: str) -> dict[str, float]:
    """The NLL of ``mod`` after one scale ``a`` of its variances, fitted on the *other* scenes
    (leave one scene out; the maximum-likelihood scale is the mean squared standardised error
    ``z^2``): ``nll_calibrated/<mod>`` (mean over views) and ``variance_scale/<mod>`` (the scale
    fitted on all scenes). ``NLL(u + log a) = NLL(u) + 0.5 log a + 0.5 (1 / a - 1) z^2`` per
    view, exact. Empty with fewer than two scenes."""
    per = []
    for s in scenes:
        rows = [v[mod] for v in s.get("views", []) if mod in v and "z2" in v[mod]]
        per.append(rows)
    if sum(1 for rows in per if rows) < 2:
        return {}
    tot = [
        (sum(r["z2"] * r["elements"] for r in rows), sum(r["elements"] for r in rows))
        for rows in per
    ]
    all_z, all_n = sum(t[0] for t in tot), sum(t[1] for t in tot)
    values = []
    for (z, n), rows in zip(tot, per):
        if not rows or all_n - n <= 0:
            continue
        a = max((all_z - z) / (all_n - n), 1e-12)
        values += [r["nll"] + 0.5 * math.log(a) + 0.5 * (1.0 / a - 1.0) * r["z2"] for r in rows]
    return {
        f"nll_calibrated/{mod}": _mean(values),
        f"variance_scale/{mod}": all_z / max(all_n, 1),
    }


def summarize(scenes: Sequence[Mapping[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The flat metrics and the mean curves of a run.

    Args:
        scenes: one dict per scene: ``views`` (the :func:`score_view` results), optionally
            ``mesh`` (``fscore``, ``precision``, ``recall``), ``volume`` (:func:`score_volume`)
            and ``cost`` (per-scene figures, averaged).

    Returns:
        ``(metrics, curves)``: ``metrics`` with the keys of ``docs/evaluation.md`` (``psnr``,
        ``ause_mae/rgb``, ``spearman/tsdf``, ...; NaN-free: a metric nothing scored is left
        out); ``curves``: per modality ``fractions``, the mean normalised ``oracle`` and
        ``prediction`` curves (MAE) and their ``ause``.
    """
    views = [v for s in scenes for v in s.get("views", [])]
    metrics: dict[str, Any] = {"views": len(views), "scenes": len(scenes)}
    for k in (
        "psnr",
        "ssim",
        "depth_l1",
        "depth_abs_rel",
        "depth_rmse",
        "depth_delta1",
        "feature_cosine",
        "feature_mae",
        "feature_mse",
        "feature_rmse",
        "corr",
        "corr_total",
    ):
        name = {"corr": "corr/u_rgb_u_tsdf", "corr_total": "corr/u_rgb_total_u_depth"}.get(k, k)
        metrics[name] = _mean([v.get(k) for v in views])
    curves: dict[str, Any] = {}
    for mod in [*MODALITIES, *PROPAGATED]:
        rows = [v[mod] for v in views if mod in v]
        if not rows:
            continue
        for metric in um.METRICS:
            for what in ("ause", "aurg", "area"):
                key = f"{what}_{metric}"
                name = f"{what}_{metric}/{mod}" if what != "area" else f"ause_{metric}_raw/{mod}"
                metrics[name] = _mean([r[key] for r in rows])
        scored = [r for r in rows if not math.isnan(r["rho"])]
        metrics[f"spearman/{mod}"] = _mean([r["rho"] for r in scored])
        if scored:
            sig = sum(1 for r in scored if r["rho"] > 0 and r["p"] < 0.05)
            metrics[f"spearman_significant/{mod}"] = sig / len(scored)
        metrics[f"spearman_views/{mod}"] = len(scored)
        metrics[f"miscalibration/{mod}"] = _mean([r["miscalibration"] for r in rows])
        if mod != "tsdf":  # u_depth is a depth variance (m^2): its NLL is the depth's
            metrics[f"nll/{mod}"] = _mean([r["nll"] for r in rows])
        else:
            metrics["nll_depth/tsdf"] = _mean([r["nll"] for r in rows])
        metrics.update(_calibrated_nll(scenes, mod))
        oracle = np.mean([r["curve_oracle"] for r in rows], axis=0)
        prediction = np.mean([r["curve_prediction"] for r in rows], axis=0)
        fractions = um.DEFAULT_FRACTIONS
        curves[mod] = {
            "fractions": fractions.tolist(),
            "oracle": oracle.tolist(),
            "prediction": prediction.tolist(),
            "ause": float(np.trapezoid(prediction - oracle, fractions)),
        }
    for part in ("mesh", "volume", "cost"):
        rows = [s[part] for s in scenes if s.get(part)]
        for k in sorted({k for r in rows for k in r}):
            metrics[k] = _mean([r.get(k) for r in rows])
    if "nll_tsdf3d" in metrics:
        metrics["nll/tsdf"] = metrics.pop("nll_tsdf3d")
    return {
        k: v for k, v in metrics.items() if not (isinstance(v, float) and math.isnan(v))
    }, curves
