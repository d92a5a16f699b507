"""What the subcommands do, as functions of a composed config (the CLI is a thin layer on top)."""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig

from uniffield.data.base import Scene
from uniffield.errors import ConfigError, InputError
from uniffield.types import Camera, RGBDFrame, VoxelGrid

log = logging.getLogger("uniffield")


def run_dir(cfg: DictConfig) -> Path:
    """The run directory: Hydra's output folder when run by Hydra, else ``cfg.out``."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # not inside a Hydra run (tests calling us directly)
        p = Path(str(cfg.out))
        p.mkdir(parents=True, exist_ok=True)
        return p


@dataclass
class FrameStream:
    """Reads a scene's frames, skipping (or, when strict, raising on) bad ones."""

    scene: Scene
    indices: Sequence[int]
    strict: bool = False
    #: frame (index or id) -> why it was skipped
    skipped: dict[int | str, str] = field(default_factory=dict)

    def __iter__(self) -> Iterator[RGBDFrame]:
        for i in self.indices:
            try:
                frame = self.scene.get_frame(i)
            except InputError as e:
                if self.strict:
                    raise InputError(f"{self.scene.name} frame {i}: {e}") from None
                if i not in self.skipped:
                    warnings.warn(f"skipping frame {i} of {self.scene.name}: {e}", stacklevel=2)
                self.skipped[i] = str(e)
                continue
            yield frame


def frame_indices(scene: Scene, stride: int, max_frames: int | None) -> list[int]:
    if stride < 1:
        raise ConfigError(f"stride must be >= 1, got {stride}")
    idx = list(range(0, len(scene), stride))
    if max_frames is not None:
        if max_frames < 1:
            raise ConfigError(f"max_frames must be >= 1 or null, got {max_frames}")
        idx = idx[: int(max_frames)]
    if not idx:
        raise InputError(f"{scene.name}: the scene has no frames")
    return idx


def resolve_grid(
    gcfg: DictConfig, scene: Scene, frames: FrameStream, depth_max: float = 5.0
) -> VoxelGrid:
    """The voxel grid: given by ``grid.origin`` + ``grid.dims``, else fitted to the bounds."""
    vs = float(gcfg.voxel_size)
    if gcfg.origin is not None and gcfg.dims is not None:
        return VoxelGrid(tuple(gcfg.origin), vs, tuple(gcfg.dims))
    bounds = scene.bounds()
    if bounds is None:
        from uniffield.geometry.projection import estimate_bounds

        n = len(frames.indices)
        step = max(1, n // int(gcfg.bounds_frames))
        sub = FrameStream(frames.scene, list(frames.indices)[::step], frames.strict, frames.skipped)
        bounds = estimate_bounds(
            sub, percentile=float(gcfg.percentile), margin=0.0, depth_max=depth_max
        )
    lower = np.asarray(bounds[0], dtype=np.float64) - float(gcfg.margin)
    upper = np.asarray(bounds[1], dtype=np.float64) + float(gcfg.margin)
    grid = VoxelGrid.from_bounds(lower, upper, vs, multiple_of=int(gcfg.multiple_of), align=True)
    if gcfg.dims is not None:  # dims given without an origin: centred on the bounds
        dims = np.asarray(gcfg.dims, dtype=int)
        origin = (lower + upper) / 2.0 - dims * vs / 2.0
        grid = VoxelGrid(tuple(origin), vs, tuple(dims))
    return grid


def points_in_grid(frame: RGBDFrame, grid: VoxelGrid, depth_max: float, stride: int = 8) -> Any:
    """``[inside, total]``: the frame's valid depth points (every ``stride``-th pixel, up to
    ``depth_max``) that lie inside the grid, and all of them."""
    import torch

    from uniffield.geometry.projection import backproject_depth

    pts = backproject_depth(
        torch.from_numpy(frame.depth),
        torch.from_numpy(frame.camera.intrinsics).float(),
        torch.from_numpy(frame.camera.pose).float(),
        stride,
        0.0,
        depth_max,
    ).numpy()
    inside = np.all((pts >= grid.lower) & (pts <= grid.upper), axis=1)
    return np.array([int(inside.sum()), len(pts)], dtype=np.int64)


def _progress(enabled: bool) -> Any:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        disable=not enabled,
        transient=False,
    )


def stream_frames(
    frames: FrameStream,
    integrate: Callable[[RGBDFrame], None],
    strict: bool,
    progress: bool,
    verb: str,
    on_integrated: Callable[[RGBDFrame], None] | None = None,
) -> tuple[int, float]:
    """Feed every frame of ``frames`` to ``integrate`` under a progress bar.

    A frame that ``integrate`` refuses (:class:`InputError`) is warned about and recorded in
    ``frames.skipped``, or, when ``strict``, re-raised. ``on_integrated(frame)`` runs after each
    accepted frame. Returns the number of frames integrated and the seconds spent in
    ``integrate`` on them.
    """
    n, seconds = 0, 0.0
    with _progress(progress) as bar:
        task = bar.add_task(f"{verb} {frames.scene.name}", total=len(frames.indices))
        for frame in frames:
            t0 = time.perf_counter()
            try:
                integrate(frame)
            except InputError as e:
                if strict:
                    raise
                warnings.warn(f"skipping {frame.frame_id}: {e}", stacklevel=1)
                frames.skipped[frame.frame_id] = str(e)
            else:
                n += 1
                seconds += time.perf_counter() - t0
                if on_integrated is not None:
                    on_integrated(frame)
            bar.advance(task)
        bar.update(task, completed=len(frames.indices))
    return n, seconds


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
    from uniffield.backends.base import check_memory_budget
    from uniffield.geometry.mesh import write_ply

    regs = plugins.registries()
    scene = regs.build("dataset", cfg.dataset)
    frames = FrameStream(scene, frame_indices(scene, int(cfg.stride), cfg.max_frames), cfg.strict)
    depth_max = float(cfg.backend.get("depth_max", 5.0))
    grid = resolve_grid(cfg.grid, scene, frames, depth_max)
    # The TSDF volumes: tsdf, weight and colour (3) channels in the storage dtype.
    from uniffield.builtin import torch_dtype

    check_memory_budget(
        grid,
        {"tsdf": 1, "weight": 1, "color": 3},
        torch_dtype(cfg.backend.get("dtype", "float32")).itemsize,
        float(cfg.grid.memory_budget_gb),
    )
    backend = regs.build("backend", cfg.backend, grid=grid, device=str(cfg.device))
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


def novel_cameras(frames: FrameStream, count: int, seed: int) -> list[Camera]:
    """``count`` cameras near, but not at, the scene's input poses (shifted and turned)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    idx = np.linspace(0, len(frames.indices) - 1, count + 2)[1:-1].round().astype(int)
    cams = []
    for i in idx:
        cam = frames.scene.get_frame(frames.indices[i]).camera
        pose = cam.pose.copy()
        turn = Rotation.from_euler("y", rng.uniform(-15, 15), degrees=True).as_matrix()
        pose[:3, :3] = pose[:3, :3] @ turn
        pose[:3, 3] -= 0.3 * pose[:3, 2]  # step back along the optical axis
        cams.append(cam.with_pose(pose))
    return cams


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
    keys = [
        k
        for k in (
            "mesh/fscore",
            "mesh_uncropped/fscore",
            "mesh/accuracy",
            "mesh/completeness",
            "render/psnr",
            "fuse/ms_per_frame",
        )
        if k in res.metrics
    ]
    summary = ", ".join(f"{k}={res.metrics[k]:.4g}" for k in keys)
    print(
        f"uniffield {name}: {res.metrics['fuse/frames']} frames fused "
        f"({res.metrics['fuse/skipped_frames']} skipped) from {res.scene.name}. {summary}"
    )
    print(f"uniffield {name}: outputs in {res.out.resolve()} (mesh.ply, metrics.json)")
    return res.metrics


def _fuse_score_render(cfg: DictConfig, name: str) -> dict[str, Any]:
    res = fuse_scene(cfg, run_dir(cfg))
    ref = score_mesh(cfg, res)
    render_views(cfg, res, ref)
    return _finish(cfg, res, name)


def _learned(cfg: DictConfig) -> bool:
    return cfg.get("model") is not None and cfg.model.get("checkpoint") is not None


def run_fuse(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield fuse``: fuse, extract ``mesh.ply``, score it, write ``metrics.json``; with
    ``model.checkpoint`` the learned field instead (``field_pipeline.run_field_fuse``)."""
    if _learned(cfg):
        from uniffield.field_pipeline import run_field_fuse

        return run_field_fuse(cfg, "fuse")
    return _fuse_score_render(cfg, "fuse")


def run_demo(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield demo``: an unseen synthetic test scene into the shipped checkpoint's learned
    field (meshes, novel-view panels with uncertainties and errors, the saved field, metrics);
    with ``model.checkpoint=null`` the classical fusion pipeline."""
    if _learned(cfg):
        from uniffield.field_pipeline import run_field_fuse

        return run_field_fuse(cfg, "demo")
    return _fuse_score_render(cfg, "demo")


def run_render(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield render``: see :func:`uniffield.field_pipeline.run_render`."""
    from uniffield.field_pipeline import run_render as run

    return run(cfg)


def run_mesh(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield mesh``: see :func:`uniffield.field_pipeline.run_mesh`."""
    from uniffield.field_pipeline import run_mesh as run

    return run(cfg)


def run_export(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield export``: write the configured scene in ``layout`` under ``out/<layout>``."""
    from omegaconf import OmegaConf

    from uniffield import plugins
    from uniffield.data.export import export_scene
    from uniffield.geometry.mesh import write_ply

    out = run_dir(cfg)
    scene = plugins.registries().build("dataset", cfg.dataset)
    options = OmegaConf.to_container(cfg.options, resolve=True) if cfg.options else {}
    if not isinstance(options, dict):
        raise ConfigError(f"options must be a mapping of layout keywords, got {options!r}")
    target = export_scene(
        scene,
        out / str(cfg.layout),
        str(cfg.layout),
        stride=int(cfg.stride),
        progress=bool(cfg.progress),
        **{str(k): v for k, v in options.items()},
    )
    mesh = scene.gt_mesh() if cfg.gt_mesh else None
    if mesh is not None:
        write_ply(mesh, out / "gt_mesh.ply")
    print(f"uniffield export: {scene.name} written as {cfg.layout} to {target.resolve()}")
    if mesh is not None:
        print(f"uniffield export: ground-truth mesh in {(out / 'gt_mesh.ply').resolve()}")
    return {"export/frames": len(range(0, len(scene), int(cfg.stride)))}


def run_train(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield train``: fit the model with Lightning; checkpoints, CSV and TensorBoard logs.

    Writes ``checkpoints/last.ckpt`` (resumable with ``resume=<path>``) and the best by
    ``val/loss``, ``logs/``, and ``metrics.json`` with the last validation metrics.
    """
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
    from omegaconf import OmegaConf

    from uniffield import plugins
    from uniffield.training.datamodule import SceneDataModule
    from uniffield.training.module import UniFFieldModule

    out = run_dir(cfg)
    L.seed_everything(int(cfg.seed), workers=True)
    config = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(config, dict)
    config.pop("hydra", None)
    teacher = plugins.registries().build("teacher", cfg.teacher)
    feature_dim = int(teacher.dim) if teacher is not None else 0
    module = UniFFieldModule(config, feature_dim)
    if cfg.get("init_from"):
        from uniffield.training.checkpoint import init_weights

        init_weights(module, cfg.init_from)
    multiple = int(getattr(module.model.refiner, "multiple_of", 1))
    data = SceneDataModule(
        config["dataset"],
        config["data"],
        teacher,
        float(cfg.model.truncation),
        multiple,
        int(cfg.seed),
    )
    ckpt = ModelCheckpoint(
        dirpath=out / "checkpoints",
        save_last=True,
        monitor="val/loss",
        mode="min",
        save_top_k=1,
        filename="best",
    )
    trainer_kw = OmegaConf.to_container(cfg.trainer, resolve=True)
    assert isinstance(trainer_kw, dict)
    callbacks: list[Any] = [ckpt]
    every = int(cfg.get("checkpoint_every") or 0)
    if every > 0:  # a resumable checkpoint every N steps (long CPU runs can stop at any time)
        callbacks.append(
            ModelCheckpoint(
                dirpath=out / "checkpoints",
                filename="step-{step:06d}",
                auto_insert_metric_name=False,
                every_n_train_steps=every,
                save_top_k=1,
                monitor="step",
                mode="max",
            )
        )
    ema = float(cfg.get("ema_decay") or 0.0)
    if not 0 <= ema < 1:
        raise ConfigError(f"ema_decay must lie in [0, 1), got {ema}")
    if ema > 0:  # validate and save an exponential moving average of the weights
        from lightning.pytorch.callbacks import EMAWeightAveraging

        callbacks.append(EMAWeightAveraging(decay=ema))
    if cfg.get("debug_weight_digest"):
        from uniffield.training.callbacks import WeightDigest

        callbacks.append(WeightDigest(out))
    trainer = L.Trainer(
        **trainer_kw,
        default_root_dir=str(out),
        callbacks=callbacks,
        logger=[CSVLogger(str(out), name="csv"), TensorBoardLogger(str(out), name="tensorboard")],
        enable_progress_bar=bool(cfg.progress),
    )
    trainer.fit(module, datamodule=data, ckpt_path=cfg.resume)
    metrics: dict[str, Any] = {
        k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")
    }
    metrics.update({"train/steps": int(trainer.global_step), "train/feature_dim": feature_dim})
    from uniffield.io_utils import write_metrics

    write_metrics(out / "metrics.json", metrics)
    print(
        f"uniffield train: {trainer.global_step} steps; checkpoints in "
        f"{(out / 'checkpoints').resolve()}"
    )
    return metrics
