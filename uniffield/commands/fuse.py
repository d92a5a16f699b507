"""``uniffield fuse``: a scene's frames into a volume, then its mesh, scored, and novel views.

Two paths, chosen by ``model.checkpoint``:

- classical (``model.checkpoint=null``): the frames go into the configured volume ``backend``
  (TSDF and colour fusion); writes ``mesh.ply`` and ``metrics.json`` (and, with
  ``render.views``, ray-cast novel-view panels);
- learned (``model.checkpoint=<ckpt>|shipped``): the frames go into a
  :class:`~uniffield.field.FeatureField`; writes ``field.uff`` (the saved field),
  ``mesh_rgb.ply`` and one mesh per uncertainty (``mesh_u_tsdf.ply``, ``mesh_u_rgb.ply``,
  ``mesh_u_feature.ply``), ``cameras.json`` (the integrated frames' cameras, for ``uniffield
  render``), novel-view panels and ``metrics.json``.

Both score the mesh against the scene's ground truth (culled to what the frames saw) or, where
there is none, an Open3D fusion of the same frames.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig

from uniffield.commands.common import (
    FrameStream,
    camera_to_dict,
    check_device,
    learned,
    load_learned,
    log,
    mesh_extend,
    novel_cameras,
    open_frames,
    points_in_grid,
    resolve_grid,
    run_dir,
    say,
    stream_frames,
    summary,
)
from uniffield.commands.panels import render_panels
from uniffield.data.base import Scene
from uniffield.errors import ConfigError, InputError
from uniffield.types import RGBDFrame, VoxelGrid

#: Mesh colourings written by the learned path (``u_feature`` only with a feature head).
MESH_COLORINGS = ("rgb", "u_tsdf", "u_rgb", "u_feature")


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield fuse``: the learned field with ``model.checkpoint``, else classical fusion."""
    return run_learned(cfg, "fuse") if learned(cfg) else run_classical(cfg, "fuse")


# ----------------------------------------------------------------------------- classical
@dataclass
class FuseResult:
    scene: Scene
    grid: VoxelGrid
    backend: Any
    mesh: Any
    frames: FrameStream
    metrics: dict[str, Any]
    out: Path


def fuse_scene(cfg: DictConfig, out: Path) -> FuseResult:
    """Stream the configured scene into the configured backend and extract the mesh."""
    from uniffield import plugins
    from uniffield.backends.base import check_memory_budget, torch_dtype
    from uniffield.geometry.mesh import write_ply

    device = check_device(cfg.device)
    scene, frames = open_frames(cfg)
    depth_max = float(cfg.backend.get("depth_max", 5.0))
    grid = resolve_grid(cfg.grid, scene, frames, depth_max)
    # The TSDF volumes: tsdf, weight and colour (3) channels in the storage dtype.
    check_memory_budget(
        grid,
        {"tsdf": 1, "weight": 1, "color": 3},
        torch_dtype(cfg.backend.get("dtype", "float32")).itemsize,
        float(cfg.grid.memory_budget_gb),
    )
    backend = plugins.registries().build("backend", cfg.backend, grid=grid, device=device)
    log.info("grid %s at %.3f m, origin %s", grid.dims, grid.voxel_size, grid.origin)

    coverage = np.zeros(2, dtype=np.int64)  # depth points inside the grid, all depth points

    def count_coverage(frame: RGBDFrame) -> None:
        nonlocal coverage
        coverage += points_in_grid(frame, grid, depth_max)

    n, t_fuse = stream_frames(
        frames, backend.integrate, bool(cfg.strict), bool(cfg.progress), "fusing", count_coverage
    )
    if n == 0:
        raise InputError(f"{scene.name}: no frame could be fused ({len(frames.skipped)} skipped)")
    t0 = time.perf_counter()
    mesh = backend.extract_mesh()
    t_mesh = time.perf_counter() - t0
    write_ply(mesh, out / "mesh.ply")
    metrics: dict[str, Any] = {
        "fuse/frames": n,
        "fuse/frames_integrated": int(getattr(backend, "frames_integrated", n)),
        "backend/name": str(cfg.backend.name),
        "dataset/name": str(cfg.dataset.name),
        "dataset/scene": scene.name,
        "fuse/skipped_frames": len(frames.skipped),
        "fuse/ms_per_frame": 1000.0 * t_fuse / n,
        "mesh/extract_s": t_mesh,
        "mesh/vertices": len(mesh.vertices),
        "mesh/faces": len(mesh.faces),
        "grid/voxel_size": grid.voxel_size,
        "bounds/coverage": float(coverage[0] / max(coverage[1], 1)),
        "grid/dims_x": grid.dims[0],
        "grid/dims_y": grid.dims[1],
        "grid/dims_z": grid.dims[2],
    }
    return FuseResult(scene, grid, backend, mesh, frames, metrics, out)


def score_mesh(cfg: DictConfig, res: FuseResult) -> Any:
    """Add mesh metrics against the reference (ground truth or Open3D fusion); return it."""
    from uniffield.eval.mesh_metrics import cull_mesh_to_observed, mesh_metrics

    mode = str(cfg.metrics.reference)
    if mode not in ("auto", "gt", "open3d", "none"):
        raise ConfigError(f"metrics.reference must be auto, gt, open3d or none, got {mode!r}")
    if mode == "none":
        return None
    ref = res.scene.gt_mesh() if mode in ("auto", "gt") else None
    kind = "gt"
    if ref is None:
        if mode == "gt":
            raise ConfigError(
                f"metrics.reference=gt, but {res.scene.name} has no ground-truth mesh"
            )
        from uniffield.fusion.open3d_reference import fuse_open3d

        kind = "open3d"
        b = res.backend
        ref = fuse_open3d(res.frames, res.grid.voxel_size, b.truncation, b.depth_max)
    kw = dict(
        threshold=float(cfg.metrics.threshold), sample_spacing=float(cfg.metrics.sample_spacing)
    )
    res.metrics["mesh/reference"] = kind
    if cfg.metrics.cull and kind == "gt":
        culled = cull_mesh_to_observed(ref, res.frames)
        res.metrics.update(mesh_metrics(res.mesh, culled, **kw))
        full = mesh_metrics(res.mesh, ref, **kw)
        res.metrics.update({k.replace("mesh/", "mesh_uncropped/"): v for k, v in full.items()})
    else:
        res.metrics.update(mesh_metrics(res.mesh, ref, **kw))
    return ref


def render_views(cfg: DictConfig, res: FuseResult, ref: Any) -> None:
    """Render novel views of the result next to the ground truth; write PNG panels and metrics.

    The ground truth at a view is the data set's own rendering when it has one (synthetic
    scenes: shaded, textured), else the reference mesh ray-cast at that view.
    """
    from uniffield import plugins
    from uniffield.eval.images import depth_to_rgb, psnr, save_png
    from uniffield.rendering.mesh_raycast import MeshRaycaster

    count = int(cfg.render.views)
    if count <= 0 or res.mesh.is_empty:
        return
    renderer = plugins.registries().build("renderer", cfg.renderer)
    if renderer is None:
        return
    ref_caster = MeshRaycaster(ref) if ref is not None and not ref.is_empty else None
    psnrs, depth_l1 = [], []
    for k, cam in enumerate(novel_cameras(res.frames, count, int(cfg.seed))):
        ours = renderer.render(res.mesh, cam)
        gt = res.scene.render_view(cam)
        if gt is None and ref_caster is not None:
            gt = ref_caster.render(cam)
        panels = [ours["rgb"], depth_to_rgb(ours["depth"])]
        if gt is not None:
            valid = (gt["depth"] > 0) & (ours["depth"] > 0)
            if valid.any():
                psnrs.append(psnr(ours["rgb"][valid], gt["rgb"][valid]))
                depth_l1.append(float(np.abs(ours["depth"] - gt["depth"])[valid].mean()))
            err = np.where(valid, np.abs(ours["depth"] - gt["depth"]), 0.0)
            vmax = float(np.percentile(gt["depth"][gt["depth"] > 0], 99)) if valid.any() else None
            panels = [
                gt["rgb"],
                ours["rgb"],
                depth_to_rgb(gt["depth"], vmax),
                depth_to_rgb(ours["depth"], vmax),
                depth_to_rgb(err, vmax=0.1),
            ]
        save_png(res.out / f"view_{k:02d}.png", np.concatenate(panels, axis=1))
    if psnrs:
        res.metrics["render/psnr"] = float(np.mean(psnrs))
        res.metrics["render/depth_l1"] = float(np.mean(depth_l1))
    res.metrics["render/views"] = count


def _finish(cfg: DictConfig, res: FuseResult, name: str) -> dict[str, Any]:
    from uniffield.io_utils import write_metrics

    write_metrics(res.out / "metrics.json", res.metrics)
    keys = (
        "mesh/fscore",
        "mesh_uncropped/fscore",
        "mesh/accuracy",
        "mesh/completeness",
        "render/psnr",
        "fuse/ms_per_frame",
    )
    say(
        f"uniffield {name}: {res.metrics['fuse/frames']} frames fused "
        f"({res.metrics['fuse/skipped_frames']} skipped) from {res.scene.name}. "
        + summary(res.metrics, keys)
    )
    say(f"uniffield {name}: outputs in {res.out.resolve()} (mesh.ply, metrics.json)")
    return res.metrics


def run_classical(cfg: DictConfig, name: str = "fuse") -> dict[str, Any]:
    """Fuse, extract ``mesh.ply``, score it, render the novel views, write ``metrics.json``."""
    res = fuse_scene(cfg, run_dir(cfg))
    ref = score_mesh(cfg, res)
    render_views(cfg, res, ref)
    return _finish(cfg, res, name)


# ----------------------------------------------------------------------------- learned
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


def run_learned(cfg: DictConfig, name: str = "fuse") -> dict[str, Any]:
    """Stream the configured scene into a learned field of ``model.checkpoint``; save it, mesh
    it (coloured by rgb and by each uncertainty), score the mesh, render novel views."""
    import torch

    from uniffield import plugins
    from uniffield.field import FeatureField
    from uniffield.io_utils import atomic_write_text, write_metrics

    device = check_device(cfg.device)
    out = run_dir(cfg)
    mcfg = cfg.model
    ckpt, module = load_learned(mcfg)
    model = module.model
    regs = plugins.registries()
    scene, frames = open_frames(cfg)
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
        device=device,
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
        field, out, mesh_extend(cfg.model.get("mesh_extend"), "model.mesh_extend")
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
    keys = (
        "mesh/fscore",
        "render/psnr",
        "render/depth_l1",
        "render/feature_cos_dist",
        "uncertainty/spearman_u_rgb",
        "uncertainty/spearman_u_tsdf",
        "uncertainty/spearman_u_feature",
        "field/integrate_s_per_frame",
    )
    say(
        f"uniffield {name}: {n} frames of {scene.name} integrated into the learned field "
        f"({len(frames.skipped)} skipped). " + summary(metrics, keys)
    )
    files = ["field.uff", "mesh_rgb.ply", "mesh_u_*.ply", "cameras.json", "metrics.json"]
    if views > 0:
        files.append(f"view_00..{views - 1:02d}.png")
    say(f"uniffield {name}: outputs in {out.resolve()} ({', '.join(files)})")
    return metrics
