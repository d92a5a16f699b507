"""The learned field's subcommands: ``fuse model.checkpoint=...``, ``render``, ``mesh``, ``demo``.

``uniffield fuse model.checkpoint=<ckpt>`` streams a scene's frames into a
:class:`~uniffield.field.FeatureField` and writes, into the run directory: ``field.uff`` (the
saved field), ``mesh_rgb.ply`` and one mesh per uncertainty (``mesh_u_tsdf.ply``,
``mesh_u_rgb.ply``, ``mesh_u_feature.ply``), ``cameras.json`` (the integrated frames' cameras,
for ``uniffield render``), novel-view panels and ``metrics.json``. ``uniffield render`` and
``uniffield mesh`` work from a saved field file alone.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig

from uniffield.errors import ConfigError, InputError
from uniffield.types import Camera

#: Mesh colourings written by ``fuse``/``demo`` (``u_feature`` only with a feature head).
MESH_COLORINGS = ("rgb", "u_tsdf", "u_rgb", "u_feature")


def shipped_checkpoint() -> Path:
    """The checkpoint shipped with the repository (``checkpoints/synthetic_small/model.ckpt``)."""
    import uniffield

    return (
        Path(uniffield.__file__).resolve().parents[1]
        / "checkpoints"
        / "synthetic_small"
        / ("model.ckpt")
    )


def checkpoint_path(value: Any) -> Path:
    """``model.checkpoint``: a path, or ``shipped`` for the repository's trained checkpoint."""
    p = shipped_checkpoint() if str(value) == "shipped" else Path(str(value))
    if not p.is_file():
        hint = (
            " (the shipped checkpoint lives in the source repository; run from a clone, or pass "
            "model.checkpoint=<your .ckpt>)"
            if str(value) == "shipped"
            else ""
        )
        raise InputError(f"model.checkpoint: {p} not found{hint}")
    return p


def camera_to_dict(cam: Camera) -> dict[str, Any]:
    return {
        "intrinsics": np.asarray(cam.intrinsics).tolist(),
        "width": int(cam.width),
        "height": int(cam.height),
        "pose": np.asarray(cam.pose).tolist(),
    }


def camera_from_dict(d: Any, where: str) -> Camera:
    """A camera from ``{"intrinsics": 3x3, "width", "height", "pose": 4x4 camera-to-world}``."""
    try:
        cam = Camera(
            np.asarray(d["intrinsics"], dtype=np.float64),
            int(d["width"]),
            int(d["height"]),
            np.asarray(d["pose"], dtype=np.float64),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(
            f"{where}: a camera needs intrinsics (3x3), width, height and pose (4x4 "
            f"camera-to-world); {type(e).__name__}: {e}"
        ) from None
    return cam


def load_cameras(spec: Any) -> list[Camera]:
    """``camera=``: a JSON file holding one camera or a list of them (``cameras.json`` of a
    fuse run), optionally ``file.json:<index>`` for one of the list."""
    s = str(spec)
    index = None
    if ":" in s and s.rsplit(":", 1)[1].isdigit():
        s, i = s.rsplit(":", 1)
        index = int(i)
    p = Path(s)
    if not p.is_file():
        raise InputError(f"camera: {p} not found (a JSON camera file, e.g. cameras.json of a run)")
    try:
        data = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"camera: {p} is not readable JSON ({e})") from None
    items = data if isinstance(data, list) else [data]
    if index is not None:
        if not 0 <= index < len(items):
            raise InputError(f"camera: {p} holds {len(items)} cameras, no index {index}")
        items = [items[index]]
    return [camera_from_dict(d, f"camera {p}") for d in items]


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


def _cmap(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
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
            rows.append([gt["rgb"], rgb, _cmap(np.where(valid, rgb_err, 0), 0, 0.5)])
            rows.append(
                [
                    depth_to_rgb(gt["depth"], vmax),
                    depth_to_rgb(depth, vmax),
                    _cmap(np.where(valid, d_err, 0), 0, 0.2),
                ]
            )
        else:
            valid = depth > 0
            rows.append([black, rgb, black])
            rows.append([black, depth_to_rgb(depth), black])
        rows[0].append(_cmap(maps["u_rgb"][..., 0]))
        rows[1].append(_cmap(maps["u_tsdf"][..., 0]))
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
                rows.append([pca_t, pca_o, _cmap(np.where(tvalid, cos_d, 0), 0, 1)])
            else:
                (pca_o,) = feature_pca(feat, valid=[valid])
                rows.append([black, pca_o, black])
            rows[2].append(_cmap(maps["u_feature"][..., 0]))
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


def _extend(value: Any, key: str) -> int:
    """The mesh completion setting ``key`` (``None``: 0), checked."""
    if value is None:
        return 0
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"{key} must be an integer >= 0 (voxels of completion), got {value!r}")
    return value


def _write_meshes(field: Any, out: Path, extend: int = 0) -> tuple[Any, dict[str, Any]]:
    from uniffield.geometry.mesh import write_ply

    t0 = time.perf_counter()
    base = field.mesh(color=None, extend=extend)
    metrics: dict[str, Any] = {"mesh/extract_s": time.perf_counter() - t0}
    for name in MESH_COLORINGS:
        if name == "u_feature" and not field.model.feature_dim:
            continue
        write_ply(field.colorize(base, name), out / f"mesh_{name}.ply")
    metrics["mesh/vertices"] = len(base.vertices)
    metrics["mesh/faces"] = len(base.faces)
    return base, metrics


def run_field_fuse(cfg: DictConfig, name: str = "fuse") -> dict[str, Any]:
    """Stream the configured scene into a learned field of ``model.checkpoint``; save it, mesh
    it (coloured by rgb and by each uncertainty), score the mesh, render novel views."""
    import torch

    from uniffield import plugins
    from uniffield.field import FeatureField
    from uniffield.io_utils import atomic_write_text, write_metrics
    from uniffield.pipeline import (
        FrameStream,
        FuseResult,
        frame_indices,
        novel_cameras,
        resolve_grid,
        run_dir,
        score_mesh,
        stream_frames,
    )
    from uniffield.training.checkpoint import load_module

    out = run_dir(cfg)
    mcfg = cfg.model
    ckpt = checkpoint_path(mcfg.checkpoint)
    module = load_module(ckpt)
    model = module.model
    regs = plugins.registries()
    scene = regs.build("dataset", cfg.dataset)
    frames = FrameStream(scene, frame_indices(scene, int(cfg.stride), cfg.max_frames), cfg.strict)
    vs = mcfg.get("voxel_size")
    voxel_size = float(vs) if vs is not None else float(module.config["data"]["voxel_size"])
    gcfg = cfg.grid.copy()
    gcfg.voxel_size = voxel_size
    gcfg.multiple_of = int(getattr(model.refiner, "multiple_of", 1))
    grid = resolve_grid(gcfg, scene, frames, float(model.depth_max))
    dtype = getattr(torch, str(mcfg.get("dtype", "float32")))
    field = FeatureField(
        model,
        grid,
        mode=str(mcfg.get("mode", "lazy")),
        dtype=dtype,
        device=str(cfg.device),
        config=module.config,
    )
    teacher = None
    if model.feature_dim:
        teacher = regs.build("teacher", module.config["teacher"])
        names = scene.class_names()
        if teacher is not None and names and hasattr(teacher, "set_class_names"):
            teacher.set_class_names(names)
    cams: list[dict[str, Any]] = []
    n, t_int = stream_frames(
        frames,
        field.integrate,
        bool(cfg.strict),
        bool(cfg.progress),
        "integrating",
        lambda frame: cams.append(camera_to_dict(frame.color_camera)),
    )
    if n == 0:
        raise InputError(
            f"{scene.name}: no frame could be integrated ({len(frames.skipped)} skipped)"
        )
    t0 = time.perf_counter()
    field.refined()
    t_refine = time.perf_counter() - t0
    metrics: dict[str, Any] = {
        "field/checkpoint": str(ckpt),
        "field/frames": n,
        "field/skipped_frames": len(frames.skipped),
        "field/integrate_s_per_frame": t_int / n,
        "field/refine_s": t_refine,
        "field/observed_fraction": float(field.observed_fraction),
        "field/memory_gb": field.memory_bytes / 1e9,
        "dataset/name": str(cfg.dataset.name),
        "dataset/scene": scene.name,
        "grid/voxel_size": grid.voxel_size,
        "grid/dims_x": grid.dims[0],
        "grid/dims_y": grid.dims[1],
        "grid/dims_z": grid.dims[2],
    }
    t0 = time.perf_counter()
    field.save(out / "field.uff")
    metrics["field/save_s"] = time.perf_counter() - t0
    atomic_write_text(out / "cameras.json", json.dumps(cams))
    mesh, mmetrics = _write_meshes(
        field, out, _extend(cfg.model.get("mesh_extend"), "model.mesh_extend")
    )
    metrics.update(mmetrics)
    # score like the classical fuse (the culled ground truth, or Open3D fusion of the frames)
    holder = type("Fused", (), {"truncation": model.truncation, "depth_max": model.depth_max})()
    res = FuseResult(scene, grid, holder, mesh, frames, metrics, out)
    if not mesh.is_empty:
        score_mesh(cfg, res)
    views = int(cfg.render.views)
    if views > 0:
        cams_novel = novel_cameras(frames, views, int(cfg.seed))
        metrics.update(
            render_panels(
                field, scene, cams_novel, out, teacher, bool(cfg.render.get("fast", True))
            )
        )
    write_metrics(out / "metrics.json", metrics)
    keys = [
        k
        for k in (
            "mesh/fscore",
            "render/psnr",
            "render/depth_l1",
            "render/feature_cos_dist",
            "uncertainty/spearman_u_rgb",
            "uncertainty/spearman_u_tsdf",
            "uncertainty/spearman_u_feature",
            "field/integrate_s_per_frame",
        )
        if k in metrics
    ]
    print(
        f"uniffield {name}: {n} frames of {scene.name} integrated into the learned field "
        f"({len(frames.skipped)} skipped). " + ", ".join(f"{k}={metrics[k]:.4g}" for k in keys)
    )
    files = ["field.uff", "mesh_rgb.ply", "mesh_u_*.ply", "cameras.json", "metrics.json"]
    if views > 0:
        files.append(f"view_00..{views - 1:02d}.png")
    print(f"uniffield {name}: outputs in {out.resolve()} ({', '.join(files)})")
    return metrics


def _load_field(cfg: DictConfig, who: str) -> Any:
    from uniffield.field import FeatureField

    if cfg.field is None:
        raise ConfigError(f"uniffield {who}: field=<file.uff> is required (a saved field)")
    p = Path(str(cfg.field))
    if not p.is_file():
        raise InputError(f"field: {p} not found")
    return FeatureField.load(p, device=str(cfg.device))


def run_render(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield render field=<file> camera=<json>``: render layers of a saved field at one or
    more cameras; writes ``<layer>_<k>.png`` (colour-mapped) and ``<layer>_<k>.npy`` (raw)."""
    from uniffield.eval.images import depth_to_rgb, save_png
    from uniffield.pipeline import run_dir

    out = run_dir(cfg)
    field = _load_field(cfg, "render")
    if cfg.camera is None:
        raise ConfigError("uniffield render: camera=<cameras.json[:index]> is required")
    cameras = load_cameras(cfg.camera)
    layers = [str(x) for x in cfg.layers]
    if not field.model.feature_dim:
        layers = [x for x in layers if x not in ("feature", "u_feature")]
    times = []
    for k, cam in enumerate(cameras):
        if cfg.width is not None and cfg.height is not None:
            cam = cam.scaled(int(cfg.width), int(cfg.height))
        t0 = time.perf_counter()
        maps = field.render(cam, layers, fast=bool(cfg.fast))
        times.append(time.perf_counter() - t0)
        for name, m in maps.items():
            np.save(out / f"{name}_{k:02d}.npy", m)
            if name == "rgb":
                img = np.clip(m, 0, 1)
            elif name == "depth":
                img = depth_to_rgb(m[..., 0])
            elif name == "feature":
                (img,) = feature_pca(
                    m, valid=[maps["depth"][..., 0] > 0] if "depth" in maps else None
                )
            else:
                img = _cmap(m[..., 0])
            save_png(out / f"{name}_{k:02d}.png", img)
    metrics = {"render/views": len(cameras), "render/s_per_view": float(np.median(times))}
    from uniffield.io_utils import write_metrics

    write_metrics(out / "metrics.json", metrics)
    print(
        f"uniffield render: {len(cameras)} view(s) of {cfg.field} ({', '.join(layers)}), "
        f"{metrics['render/s_per_view']:.3g} s per view; outputs in {out.resolve()}"
    )
    return metrics


def run_mesh(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield mesh field=<file> [color=rgb|u_tsdf|u_rgb|u_feature] [extend=K]``: the
    decoded-TSDF mesh of a saved field (``extend``: see :meth:`FeatureField.mesh`), coloured by
    rgb or an uncertainty, as ``mesh_<color>.ply``."""
    from uniffield.geometry.mesh import write_ply
    from uniffield.io_utils import write_metrics
    from uniffield.pipeline import run_dir

    out = run_dir(cfg)
    field = _load_field(cfg, "mesh")
    colors = [str(c) for c in (cfg.color if not isinstance(cfg.color, str) else [cfg.color])]
    t0 = time.perf_counter()
    mesh = field.mesh(color=None, extend=_extend(cfg.get("extend"), "extend"))
    metrics: dict[str, Any] = {
        "mesh/extract_s": time.perf_counter() - t0,
        "mesh/vertices": len(mesh.vertices),
    }
    for c in colors:
        t0 = time.perf_counter()
        write_ply(field.colorize(mesh, c), out / f"mesh_{c}.ply")
        metrics[f"mesh/{c}_s"] = time.perf_counter() - t0  # colouring and writing
    write_metrics(out / "metrics.json", metrics)
    print(
        f"uniffield mesh: {metrics.get('mesh/vertices', 0)} vertices from {cfg.field}; "
        f"outputs in {out.resolve()} ({', '.join(f'mesh_{c}.ply' for c in colors)})"
    )
    return metrics
