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
there is none, an Open3D fusion of the same frames (extracted at
``metrics.reference_weight_threshold``). The learned path also fuses the same frames classically
at the same voxel size on the same grid (``eval.baseline``: ``mesh_classical.ply``, the
``mesh/classical_*`` metrics), the fair baseline of the learned field.

With ``eval.holdout_every=k`` the frames at stream positions ``k-1, 2k-1, ...`` are not
integrated but kept as target views: the field (and the classical mesh) are rendered at their
cameras and compared with the real frames (``heldout/*`` metrics, ``heldout_XX.png`` panels,
``heldout.jsonl``), and the mesh reference is built from all frames of the stream, held-out ones
included (see ``docs/metrics.md``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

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
    use_uncertainty,
)
from uniffield.commands.panels import render_panels
from uniffield.data.base import Scene
from uniffield.errors import ConfigError, InputError
from uniffield.types import RGBDFrame, VoxelGrid
from uniffield.uncertainty.propagation import Propagation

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
    #: the held-out frames (``eval.holdout_every``), or ``None``
    heldout: FrameStream | None = None
    #: ``(kind, reference, culled reference or None)`` once :func:`score_mesh` has built it
    reference: tuple[str, Any, Any] | None = dc_field(default=None, repr=False)

    @property
    def all_frames(self) -> FrameStream:
        """The frames the mesh reference is built from: the whole stream, held-out frames
        included (the integrated frames when nothing is held out)."""
        if self.heldout is None:
            return self.frames
        indices = sorted({*self.frames.indices, *self.heldout.indices})
        return FrameStream(self.frames.scene, indices, self.frames.strict, {})


def eval_settings(cfg: DictConfig) -> dict[str, Any]:
    """The checked ``eval:`` settings (defaults where a config has no ``eval`` section)."""
    from uniffield.eval.heldout import (
        check_holdout_every,
        check_image_scale,
        check_reference_every,
    )

    e = cfg.get("eval") or {}
    panels = e.get("panels", 8)
    if isinstance(panels, bool) or not isinstance(panels, int) or panels < 0:
        raise ConfigError(f"eval.panels must be an integer >= 0, got {panels!r}")
    return {
        "holdout_every": check_holdout_every(e.get("holdout_every", 0)),
        "reference_every": check_reference_every(e.get("reference_every", 0)),
        "image_scale": check_image_scale(e.get("image_scale", 1.0)),
        "panels": int(panels),
        "baseline": bool(e.get("baseline", True)),
    }


def _holdout(ev: dict[str, Any]) -> tuple[int, int]:
    return ev["holdout_every"], ev["reference_every"]


def split_holdout(
    frames: FrameStream, every: int, reference_every: int = 0
) -> tuple[FrameStream, FrameStream | None]:
    """``(integrated, held_out)`` streams of ``frames``: with ``every = k > 0`` the frames at
    stream positions ``k-1, 2k-1, ...`` are held out, with ``reference_every = r > 0`` all but
    positions ``0, r, 2r, ...`` (:func:`uniffield.eval.heldout.holdout_positions`); ``None`` for
    no held-out frame (both 0)."""
    from uniffield.eval.heldout import holdout_positions

    if every == 0 and reference_every == 0:
        return frames, None
    idx = list(frames.indices)
    kept, held = holdout_positions(len(idx), every, reference_every)
    if not held and reference_every:
        raise ConfigError(
            f"eval.reference_every={reference_every} holds out no frame of a stream of "
            f"{len(idx)} frames; lower it or use more frames"
        )
    if not held:
        raise ConfigError(
            f"eval.holdout_every={every} holds out no frame of a stream of {len(idx)} frames "
            "(the k-th, 2k-th, ... are held out); lower it or use more frames"
        )
    scene, strict = frames.scene, frames.strict
    return (
        FrameStream(scene, [idx[p] for p in kept], strict, frames.skipped),
        FrameStream(scene, [idx[p] for p in held], strict, {}),
    )


def fuse_scene(cfg: DictConfig, out: Path) -> FuseResult:
    """Stream the configured scene into the configured backend and extract the mesh."""
    from uniffield import plugins
    from uniffield.backends.base import check_memory_budget, torch_dtype
    from uniffield.geometry.mesh import write_ply

    device = check_device(cfg.device)
    scene, frames = open_frames(cfg)
    frames, held = split_holdout(frames, *_holdout(eval_settings(cfg)))
    depth_max = float(cfg.backend.get("depth_max", 5.0))
    grid = resolve_grid(cfg.grid, scene, frames, depth_max)
    # The TSDF volumes: tsdf, weight and colour (3) channels in the storage dtype (a sparse
    # backend allocates blocks as frames arrive and checks its own backend.max_gb).
    if "max_gb" not in cfg.backend:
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
        "backend/memory_gb": backend.memory_bytes() / 1e9,
    }
    if hasattr(backend, "num_blocks"):
        metrics["backend/blocks"] = int(backend.num_blocks)
    return FuseResult(scene, grid, backend, mesh, frames, metrics, out, held)


def reference_weight_threshold(cfg: DictConfig) -> float:
    """``metrics.reference_weight_threshold`` (default 0.5), checked."""
    v = cfg.metrics.get("reference_weight_threshold", 0.5)
    try:
        t = float(v)
    except (TypeError, ValueError):
        t = float("nan")
    if not t >= 0:
        raise ConfigError(f"metrics.reference_weight_threshold must be a number >= 0, got {v!r}")
    return t


def _reference(cfg: DictConfig, res: FuseResult) -> tuple[str, Any, Any] | None:
    """``(kind, reference, culled or None)``: the scene's ground truth (culled to what all frames
    of the stream saw, with ``metrics.cull``), else the Open3D fusion of all frames of the
    stream; ``None`` for ``metrics.reference=none``. Built once per result."""
    from uniffield.eval.mesh_metrics import cull_mesh_to_observed

    if res.reference is not None:
        return res.reference
    mode = str(cfg.metrics.reference)
    if mode not in ("auto", "gt", "open3d", "none"):
        raise ConfigError(f"metrics.reference must be auto, gt, open3d or none, got {mode!r}")
    if mode == "none":
        return None
    ref = res.scene.gt_mesh() if mode in ("auto", "gt") else None
    kind = "gt"
    frames = res.all_frames
    if ref is None:
        if mode == "gt":
            raise ConfigError(
                f"metrics.reference=gt, but {res.scene.name} has no ground-truth mesh"
            )
        from uniffield.fusion.open3d_reference import fuse_open3d

        kind = "open3d"
        b = res.backend
        threshold = reference_weight_threshold(cfg)
        ref = fuse_open3d(
            frames, res.grid.voxel_size, b.truncation, b.depth_max, weight_threshold=threshold
        )
        # the default changed from 1.0 (which drops surfaces only one frame saw): say it
        res.metrics["mesh/reference_weight_threshold"] = threshold
    culled = cull_mesh_to_observed(ref, frames) if cfg.metrics.cull and kind == "gt" else None
    res.reference = (kind, ref, culled)
    res.metrics["mesh/reference"] = kind
    res.metrics["mesh/reference_frames"] = len(frames.indices)
    return res.reference


def score_mesh(cfg: DictConfig, res: FuseResult, mesh: Any = None, prefix: str = "") -> Any:
    """Add mesh metrics of ``mesh`` (default ``res.mesh``) against the reference (ground truth
    or Open3D fusion, :func:`_reference`) as ``mesh/{prefix}*``; return the reference."""
    from uniffield.eval.mesh_metrics import mesh_metrics

    ref = _reference(cfg, res)
    if ref is None:
        return None
    _, full, culled = ref
    mesh = res.mesh if mesh is None else mesh
    kw = dict(
        threshold=float(cfg.metrics.threshold), sample_spacing=float(cfg.metrics.sample_spacing)
    )

    def put(values: dict[str, Any], group: str) -> None:
        res.metrics.update({k.replace("mesh/", f"{group}/{prefix}"): v for k, v in values.items()})

    if culled is not None:
        put(mesh_metrics(mesh, culled, **kw), "mesh")
        put(mesh_metrics(mesh, full, **kw), "mesh_uncropped")
    else:
        put(mesh_metrics(mesh, full, **kw), "mesh")
    return full


def evaluate_heldout(
    cfg: DictConfig, res: FuseResult, field: Any = None, mesh: Any = None
) -> list[dict[str, Any]]:
    """Render the held-out frames of ``res`` with the learned ``field`` and the classical
    ``mesh`` (either may be ``None``) and score them (:func:`~uniffield.commands.panels.
    render_heldout`): the ``heldout/*`` metrics into ``res.metrics``, ``heldout_XX.png``
    panels, ``heldout.jsonl`` (one row per held-out frame) and ``heldout_cameras.json`` (their
    cameras, for ``uniffield render``) into the run directory."""
    from uniffield.commands.panels import render_heldout
    from uniffield.io_utils import atomic_write_text

    if res.heldout is None:
        return []
    ev = eval_settings(cfg)
    t0 = time.perf_counter()
    metrics, rows = render_heldout(
        res.heldout,
        res.out,
        field=field,
        mesh=mesh,
        fast=bool(cfg.render.get("fast", True)),
        image_scale=ev["image_scale"],
        max_panels=ev["panels"],
    )
    metrics["heldout/eval_s"] = time.perf_counter() - t0
    metrics["heldout/skipped_frames"] = len(res.heldout.skipped)
    res.metrics.update(metrics)
    cams = [camera_to_dict(r.pop("camera")) for r in rows]
    atomic_write_text(res.out / "heldout_cameras.json", json.dumps(cams))
    text = "".join(json.dumps({k: _json_value(v) for k, v in r.items()}) + "\n" for r in rows)
    atomic_write_text(res.out / "heldout.jsonl", text)
    return rows


def _json_value(v: Any) -> Any:
    if isinstance(v, float | np.floating) and not np.isfinite(v):
        return None if np.isnan(v) else ("inf" if v > 0 else "-inf")
    return v.item() if isinstance(v, np.generic) else v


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
        "heldout/psnr",
        "heldout/depth_l1",
        "heldout/coverage",
        "fuse/ms_per_frame",
    )
    say(
        f"uniffield {name}: {res.metrics['fuse/frames']} frames fused "
        f"({res.metrics['fuse/skipped_frames']} skipped"
        + (f", {len(res.heldout.indices)} held out" if res.heldout is not None else "")
        + f") from {res.scene.name}. "
        + summary(res.metrics, keys)
    )
    files = "mesh.ply, metrics.json" + (", heldout_*.png, heldout.jsonl" if res.heldout else "")
    say(f"uniffield {name}: outputs in {res.out.resolve()} ({files})")
    return res.metrics


def run_classical(cfg: DictConfig, name: str = "fuse") -> dict[str, Any]:
    """Fuse, extract ``mesh.ply``, score it, render the novel views, write ``metrics.json``."""
    res = fuse_scene(cfg, run_dir(cfg))
    ref = score_mesh(cfg, res)
    render_views(cfg, res, ref)
    evaluate_heldout(cfg, res, mesh=res.mesh)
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


def _baseline_backend(cfg: DictConfig, model: Any, grid: VoxelGrid, device: str) -> Any:
    """The classical baseline of a learned run: the configured ``backend`` on the field's grid
    (the same voxel size and voxels), with the model's truncation, depth range."""
    from uniffield import plugins

    bcfg = cfg.backend.copy()
    for key, value in (
        ("truncation", model.truncation),
        ("depth_min", model.depth_min),
        ("depth_max", model.depth_max),
    ):
        if key in bcfg:
            bcfg[key] = float(value)
    return plugins.registries().build("backend", bcfg, grid=grid, device=device)


def learned_voxel_size(cfg: DictConfig, module: Any) -> float:
    """``model.voxel_size``, or (null) the checkpoint's training voxel size, metres."""
    vs = cfg.model.get("voxel_size")
    return float(vs) if vs is not None else float(module.config["data"]["voxel_size"])


def learned_grid(cfg: DictConfig, module: Any, scene: Scene, frames: Any) -> VoxelGrid:
    """The learned field's grid: ``grid`` fitted to the frames (:func:`resolve_grid`) at
    :func:`learned_voxel_size`, dims a multiple of the refiner's down-sampling, depth to the
    model's ``depth_max``."""
    model = module.model
    gcfg = cfg.grid.copy()
    gcfg.voxel_size = learned_voxel_size(cfg, module)
    gcfg.multiple_of = int(getattr(model.refiner, "multiple_of", 1))
    return resolve_grid(gcfg, scene, frames, float(model.depth_max))


def learned_field(cfg: DictConfig, module: Any, grid: VoxelGrid) -> Any:
    """A :class:`~uniffield.field.FeatureField` of the checkpoint's model on ``grid`` with the
    ``model`` settings (``mode``, ``dtype``, ``mesh_extend``, the propagated uncertainties'
    ``model.uncertainty``) and the ``uncertainty=<method>`` set before any frame."""
    import torch

    from uniffield.field import FeatureField

    mcfg = cfg.model
    kind: Any = FeatureField
    extra: dict[str, Any] = {}
    if str(cfg.backend.get("name", "dense")) == "sparse":  # the learned field on blocks too
        from uniffield.field.sparse import SparseFeatureField

        kind = SparseFeatureField
        extra["max_gb"] = float(cfg.backend.get("max_gb", 8.0))
        extra["clip"] = str(mcfg.get("clip", "z"))
        extra["allocate"] = str(mcfg.get("allocate", "frustum"))
    field = kind(
        module.model,
        grid,
        mode=str(mcfg.get("mode", "lazy")),
        dtype=getattr(torch, str(mcfg.get("dtype", "float32"))),
        device=check_device(cfg.device),
        config=module.config,
        **extra,
    )
    field.extend = mesh_extend(mcfg.get("mesh_extend"), "model.mesh_extend")
    field.uncertainty = Propagation.from_config(mcfg.get("uncertainty"))
    views = view_colour(mcfg.get("view_colour"), check_device(cfg.device))
    if views is not None:
        field.attach_views(views)
    use_uncertainty(field, cfg)
    return field


def view_colour(node: Any, device: Any = "cpu") -> Any:
    """The :class:`~uniffield.rendering.views.ViewColour` of ``model.view_colour`` (``views:
    0`` or a null node: ``None``, the colour head's colour alone)."""
    from uniffield.rendering.views import ViewColour, check_settings

    if node is None:
        return None
    s = check_settings(OmegaConf.to_container(node) if OmegaConf.is_config(node) else node)
    return ViewColour(**s, device=device) if s["views"] else None


def attach_fused_teacher(field: Any, mcfg: Any, teacher: Any, scene: Scene) -> bool:
    """Attach ``teacher`` to ``field`` for teacher fusion as ``model.teacher_fusion`` says
    (``enabled``: auto, true, false; ``subdivide``, ``prior_count``, ``stride``); auto attaches
    where the teacher runs on the scene's frames (the label teacher needs labelled frames: a
    scene with class names). Returns whether it attached.

    Raises:
        ConfigError: ``enabled: true`` without a teacher that can run, or a bad ``enabled``.
    """
    node = dict(mcfg.get("teacher_fusion") or {})
    node.pop("teacher", None)  # chose ``teacher`` (:func:`scene_teacher`)
    enabled = node.pop("enabled", "auto")
    if enabled not in ("auto", True, False):
        raise ConfigError(
            f"model.teacher_fusion.enabled must be auto, true or false, got {enabled!r}"
        )
    runs = teacher is not None and (
        not getattr(teacher, "needs_labels", False) or bool(scene.class_names())
    )
    if enabled is False or (enabled == "auto" and not runs):
        return False
    if enabled == "auto" and not getattr(field, "live_volumes", True):
        return False  # a sparse field has no fused teacher features yet
    if not runs:
        why = "the model has no feature head" if teacher is None else "its frames have no labels"
        raise ConfigError(
            f"model.teacher_fusion.enabled=true: the teacher cannot run on {scene.name} ({why})"
        )
    field.attach_teacher(teacher, **node)
    return True


def teacher_config(module: Any, override: Any = None) -> dict[str, Any]:
    """The checkpoint's teacher config with ``override``'s keys over it
    (``model.teacher_fusion.teacher``): ``None`` or ``{}`` keep it; a mapping with another
    ``name`` replaces it (another teacher's keys do not apply).

    Raises:
        ConfigError: an override that is not a mapping.
    """
    from omegaconf import DictConfig

    base = module.config["teacher"]
    base = OmegaConf.to_container(base, resolve=True) if isinstance(base, DictConfig) else base
    base = {"name": base} if isinstance(base, str) else dict(base or {})
    if override is None:
        return base
    if isinstance(override, DictConfig):
        override = OmegaConf.to_container(override, resolve=True)
    if not isinstance(override, dict):
        raise ConfigError(
            "model.teacher_fusion.teacher must be a mapping of teacher keys (e.g. "
            f"{{reference_width: 640}}) or null, got {override!r}"
        )
    if override.get("name", base.get("name")) != base.get("name"):
        return dict(override)
    return {**base, **override}


def scene_teacher(module: Any, scene: Scene, override: Any = None) -> Any:
    """The checkpoint's teacher (with ``override``'s keys, :func:`teacher_config`) with the
    scene's class names; ``None`` without a feature head.

    Raises:
        ConfigError: an override whose embedding space is not the checkpoint teacher's (its
            features would blend with the feature head's and answer the field's text queries).
    """
    from uniffield import plugins

    if not module.model.feature_dim:
        return None
    regs = plugins.registries()
    teacher = regs.build("teacher", teacher_config(module, override))
    if override and teacher is not None:
        from uniffield.search.space import space_of

        own = regs.build("teacher", teacher_config(module))
        if own is not None and space_of(own) != space_of(teacher):
            raise ConfigError(
                f"model.teacher_fusion.teacher: its features are in space {space_of(teacher)!r}, "
                f"the checkpoint's teacher's in {space_of(own)!r}; the fused features blend "
                "with the feature head's and answer the checkpoint teacher's text queries, so "
                "they must share its space"
            )
    names = scene.class_names()
    if teacher is not None and names and hasattr(teacher, "set_class_names"):
        teacher.set_class_names(names)
    return teacher


def run_learned(cfg: DictConfig, name: str = "fuse", out: Path | None = None) -> dict[str, Any]:
    """Stream the configured scene into a learned field of ``model.checkpoint``; save it, mesh
    it (coloured by rgb and by each uncertainty), score the mesh, render novel views; into
    ``out`` (default: the run directory)."""
    from uniffield.io_utils import atomic_write_text, write_metrics

    device = check_device(cfg.device)
    if out is None:
        out = run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    mcfg = cfg.model
    ckpt, module = load_learned(mcfg)
    model = module.model
    ev = eval_settings(cfg)
    scene, frames = open_frames(cfg)
    frames, held = split_holdout(frames, *_holdout(ev))
    grid = learned_grid(cfg, module, scene, frames)
    field = learned_field(cfg, module, grid)
    teacher = scene_teacher(module, scene, (mcfg.get("teacher_fusion") or {}).get("teacher"))
    fused_teacher = attach_fused_teacher(field, mcfg, teacher, scene)
    cams: list[dict[str, Any]] = []
    baseline = _baseline_backend(cfg, model, grid, device) if ev["baseline"] else None
    t_base = [0.0]

    def on_integrated(frame: RGBDFrame) -> None:
        cams.append(camera_to_dict(frame.color_camera))
        if baseline is not None:
            t0 = time.perf_counter()
            baseline.integrate(frame)
            t_base[0] += time.perf_counter() - t0

    n, t_int = stream_frames(
        frames,
        field.integrate,
        bool(cfg.strict),
        bool(cfg.progress),
        "integrating",
        on_integrated,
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
        "field/encoder_image_size": "native"
        if model.image_size is None
        else "{}x{}".format(*model.image_size),
        "field/prior_weight": model.prior_weight,
        "field/prior_weight_rgb": model.prior_weight_rgb,
        "field/frames": n,
        "field/teacher_fusion": fused_teacher,
        # colour from the views: the integrated frames kept (held-out ones never are)
        "field/view_frames": len(field.views) if field.views is not None else 0,
        "field/view_memory_mb": field.views.memory_bytes / 1e6 if field.views is not None else 0.0,
        # u_tsdf with the views: the TSDF spread of this many stored frames nearest each view
        "field/view_tsdf_views": field.views.tsdf_views if field.views is not None else 0,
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
    mesh, mmetrics = _write_meshes(field, out, field.extend)
    metrics.update(mmetrics)
    # score like the classical fuse (the culled ground truth, or Open3D fusion of the frames)
    holder = type("Fused", (), {"truncation": model.truncation, "depth_max": model.depth_max})()
    res = FuseResult(scene, grid, holder, mesh, frames, metrics, out, held)
    if not mesh.is_empty:
        score_mesh(cfg, res)
    classical = None
    if baseline is not None:
        from uniffield.geometry.mesh import write_ply

        t0 = time.perf_counter()
        classical = baseline.extract_mesh()
        metrics["mesh/classical_extract_s"] = time.perf_counter() - t0
        metrics["fuse/classical_ms_per_frame"] = 1000.0 * t_base[0] / n
        metrics["mesh/classical_vertices"] = len(classical.vertices)
        write_ply(classical, out / "mesh_classical.ply")
        if not classical.is_empty:
            score_mesh(cfg, res, classical, prefix="classical_")
    evaluate_heldout(cfg, res, field=field, mesh=classical)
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
        "mesh/classical_fscore",
        "heldout/psnr",
        "heldout/classical_psnr",
        "heldout/depth_l1",
        "heldout/classical_depth_l1",
        "heldout/spearman_u_rgb",
        "heldout/spearman_u_tsdf",
        "heldout/spearman_u_rgb_total",
        "heldout/spearman_u_depth",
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
        f"({len(frames.skipped)} skipped"
        + (f", {len(held.indices)} held out" if held is not None else "")
        + "). "
        + summary(metrics, keys)
    )
    files = ["field.uff", "mesh_rgb.ply", "mesh_u_*.ply", "cameras.json", "metrics.json"]
    if baseline is not None:
        files.append("mesh_classical.ply")
    if views > 0:
        files.append(f"view_00..{views - 1:02d}.png")
    if held is not None:
        files += ["heldout_*.png", "heldout.jsonl", "heldout_cameras.json"]
    say(f"uniffield {name}: outputs in {out.resolve()} ({', '.join(files)})")
    return metrics
