"""Novel-view panels of a learned field: rendered maps beside the ground truth, their errors and
their uncertainties, with the metrics they yield (PSNR, depth error, feature distance, and the
Spearman correlation of each uncertainty with its error)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.types import Camera


def feature_pca(*maps: np.ndarray, valid: list[np.ndarray] | None = None) -> list[np.ndarray]:
    """Project ``(H, W, D)`` feature maps on the first three principal components of all of them
    together (so that the colours compare), scaled to ``[0, 1]`` by the 1st/99th percentiles."""
    flat = [m.reshape(-1, m.shape[-1]).astype(np.float64) for m in maps]
    masks = [v.reshape(-1) for v in valid] if valid else [np.ones(len(f), bool) for f in flat]
    stack = np.concatenate([f[k] for f, k in zip(flat, masks, strict=True)])
    if len(stack) < 4:
        return [np.zeros((*m.shape[:2], 3), np.float32) for m in maps]
    mu = stack.mean(0)
    _, _, vt = np.linalg.svd(stack[:: max(1, len(stack) // 20000)] - mu, full_matrices=False)
    proj = [(f - mu) @ vt[:3].T for f in flat]
    allp = np.concatenate([p[k] for p, k in zip(proj, masks, strict=True)])
    lo, hi = np.percentile(allp, 1, axis=0), np.percentile(allp, 99, axis=0)
    out = []
    for p, k, m in zip(proj, masks, maps, strict=True):
        img = np.clip((p - lo) / np.maximum(hi - lo, 1e-9), 0, 1)
        img[~k] = 0.0
        out.append(img.reshape(*m.shape[:2], 3).astype(np.float32))
    return out


def _spearman(u: np.ndarray, err: np.ndarray) -> float | None:
    from scipy.stats import spearmanr

    if u.size < 10 or np.ptp(u) == 0 or np.ptp(err) == 0:
        return None
    return float(spearmanr(u, err).statistic)


def colormap_image(
    values: np.ndarray, lo: float | None = None, hi: float | None = None
) -> np.ndarray:
    from uniffield.eval.images import colormap

    return colormap(values.reshape(-1), lo, hi).reshape(*values.shape[:2], 3)


def render_panels(
    field: Any,
    scene: Any,
    cameras: list[Camera],
    out: Path,
    teacher: Any = None,
    fast: bool = True,
) -> dict[str, Any]:
    """Render ``cameras`` and write one PNG panel per view:

    - row 1: ground-truth rgb | rendered rgb | rgb error | ``u_rgb``;
    - row 2: ground-truth depth | rendered depth | depth error | ``u_tsdf``;
    - row 3: teacher feature PCA | rendered feature PCA | feature cosine distance | ``u_feature``

    (rows without ground truth show black). Returns the metrics: PSNR, depth L1, feature cosine
    distance and, per uncertainty, the Spearman correlation of the rendered log-variance with
    the error over the pixels that have ground truth.
    """
    from uniffield.eval.images import depth_to_rgb, psnr, save_png

    has_feat = int(field.model.feature_dim) > 0
    layers = ["rgb", "depth", "u_rgb", "u_tsdf", "opacity"] + (
        ["feature", "u_feature"] if has_feat else []
    )
    acc: dict[str, list[float]] = {}
    pooled: dict[str, list[np.ndarray]] = {}
    t_render = []
    for k, cam in enumerate(cameras):
        t0 = time.perf_counter()
        maps = field.render(cam, layers, fast=fast)
        t_render.append(time.perf_counter() - t0)
        h, w = cam.height, cam.width
        black = np.zeros((h, w, 3), np.float32)
        rgb = np.clip(maps["rgb"], 0, 1)
        depth = maps["depth"][..., 0]
        gt = scene.render_view(cam) if scene is not None else None
        rows = []
        if gt is not None:
            valid = (gt["depth"] > 0) & (depth > 0)
            rgb_err = np.abs(rgb - gt["rgb"]).mean(-1)
            d_err = np.abs(depth - gt["depth"])
            if valid.any():
                acc.setdefault("psnr", []).append(psnr(rgb[valid], gt["rgb"][valid]))
                acc.setdefault("depth_l1", []).append(float(d_err[valid].mean()))
                pooled.setdefault("u_rgb", []).append(
                    np.stack([maps["u_rgb"][..., 0][valid], rgb_err[valid]])
                )
                pooled.setdefault("u_tsdf", []).append(
                    np.stack([maps["u_tsdf"][..., 0][valid], d_err[valid]])
                )
            vmax = float(np.percentile(gt["depth"][gt["depth"] > 0], 99)) if valid.any() else None
            rows.append([gt["rgb"], rgb, colormap_image(np.where(valid, rgb_err, 0), 0, 0.5)])
            rows.append(
                [
                    depth_to_rgb(gt["depth"], vmax),
                    depth_to_rgb(depth, vmax),
                    colormap_image(np.where(valid, d_err, 0), 0, 0.2),
                ]
            )
        else:
            valid = depth > 0
            rows.append([black, rgb, black])
            rows.append([black, depth_to_rgb(depth), black])
        rows[0].append(colormap_image(maps["u_rgb"][..., 0]))
        rows[1].append(colormap_image(maps["u_tsdf"][..., 0]))
        if has_feat:
            feat = maps["feature"]
            labels = gt.get("labels") if gt is not None else None
            if teacher is not None and labels is not None:
                tf = teacher.upsample(teacher.features_from_labels(labels), (h, w))
                tf = np.moveaxis(np.asarray(tf, np.float32), 0, -1)
                tvalid = (np.linalg.norm(tf, axis=-1) > 1e-6) & valid
                num = (feat * tf).sum(-1)
                den = np.linalg.norm(feat, axis=-1) * np.linalg.norm(tf, axis=-1) + 1e-9
                cos_d = 1.0 - num / den
                if tvalid.any():
                    acc.setdefault("feature_cos_dist", []).append(float(cos_d[tvalid].mean()))
                    pooled.setdefault("u_feature", []).append(
                        np.stack([maps["u_feature"][..., 0][tvalid], cos_d[tvalid]])
                    )
                pca_t, pca_o = feature_pca(tf, feat, valid=[tvalid, valid])
                rows.append([pca_t, pca_o, colormap_image(np.where(tvalid, cos_d, 0), 0, 1)])
            else:
                (pca_o,) = feature_pca(feat, valid=[valid])
                rows.append([black, pca_o, black])
            rows[2].append(colormap_image(maps["u_feature"][..., 0]))
        panel = np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)
        save_png(out / f"view_{k:02d}.png", panel)
    metrics: dict[str, Any] = {f"render/{k}": float(np.mean(v)) for k, v in acc.items()}
    for name, parts in pooled.items():
        both = np.concatenate(parts, axis=1)
        rho = _spearman(both[0], both[1])
        if rho is not None:
            metrics[f"uncertainty/spearman_{name}"] = rho
    metrics["render/views"] = len(cameras)
    if t_render:
        metrics["render/s_per_view"] = float(np.median(t_render))
    return metrics
