"""``uniffield eval``: the paper's evaluation of a checkpoint and an uncertainty method.

On ``eval.scenes`` unseen synthetic test scenes: ``eval.m_ref`` reference frames (evenly spaced
along the scan) are integrated into a :class:`~uniffield.field.FeatureField` with the method of
``uncertainty=<name>`` (:mod:`uniffield.uncertainty.estimate`); ``eval.targets`` of the other
frames are rendered and scored against their ground truth (colour, exact depth, the teacher's
features) by :mod:`uniffield.eval.suite`; the mesh is scored against the scene's mesh culled to
what the references saw, and the decoded TSDF and its uncertainty at every voxel against the
exact TSDF (observed voxels and all voxels). The depth-guidance ablation is a checkpoint trained
without it (``model.checkpoint=no_guidance``).

On a recorded scan (any other ``dataset``: ``sevenscenes``, ``tum``, ``scannet``, ``folder``...;
no labels, no exact geometry) the run is one scene, :func:`evaluate_real`: the frames of the
stream (``stride``, ``max_frames``) are split by ``eval.holdout_every`` as ``uniffield fuse``
splits them; the integrated frames go into the field, at most ``eval.targets_real`` of the
held-out frames (evenly spaced) are rendered at ``eval.image_scale`` and scored against their
real colour and depth (no features); the mesh is scored against the Open3D fusion of all frames
of the stream (``metrics.reference_weight_threshold``), and the classical fusion of the same
integrated frames at the same voxel size (``eval.baseline``) is scored beside it
(``classical_*`` keys). There is no 3D TSDF score on real data (no exact TSDF).

Outputs in ``out``: ``scenes/<name>.json`` (one per scene, written as it finishes: a run started
again skips the scenes done), ``metrics.json`` (flat keys, ``docs/evaluation.md``),
``curves.json`` (the mean sparsification curves), ``tables.md`` and the CSVs of
:func:`uniffield.eval.report.write_report`, and pictures: ``sparsification.png``,
``error_uncertainty.png`` (the first scene's views), ``tsdf_slice.png``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from uniffield.commands.common import (
    check_device,
    load_learned,
    run_dir,
    say,
)
from uniffield.errors import ConfigError, InputError

#: The render layers of a target view (those the model has).
LAYERS = ("rgb", "depth", "opacity", "u_rgb", "u_tsdf", "feature", "u_feature")


class ViewProgress:
    """The progress bar of the target views of the scene being evaluated (a second task under
    the scenes' bar of :func:`run`)."""

    def __init__(self, bar: Any) -> None:
        self.bar = bar
        self.task = bar.add_task("  target views", total=None)

    def start(self, total: int | None) -> None:
        self.bar.reset(self.task, total=total)

    def advance(self) -> None:
        self.bar.advance(self.task)


def _int(e: Any, key: str, default: int, minimum: int) -> int:
    v = e.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise ConfigError(f"eval.{key} must be an integer >= {minimum}, got {v!r}")
    return int(v)


def _optional_int(e: Any, key: str, default: int | None, minimum: int) -> int | None:
    if e.get(key, default) is None:
        return None
    return _int(e, key, 0 if default is None else default, minimum)


def settings(cfg: DictConfig) -> dict[str, Any]:
    """The checked ``eval.*`` settings of ``uniffield eval`` (the real-data ones, ``holdout_every``
    ... ``baseline``, checked as ``uniffield fuse`` checks them; the synthetic path ignores
    them)."""
    from uniffield.eval.heldout import (
        check_holdout_every,
        check_image_scale,
        check_reference_every,
    )

    e = cfg.get("eval") or {}
    real = {
        "holdout_every": check_holdout_every(e.get("holdout_every", 5)),
        "image_scale": check_image_scale(e.get("image_scale", 0.5)),
        "targets_real": _optional_int(e, "targets_real", 20, 1),
        "reference_every": check_reference_every(e.get("reference_every", 0)),
        "baseline": bool(e.get("baseline", True)),
    }
    return {
        "scenes": _int(e, "scenes", 10, 1),
        "first_scene": _int(e, "first_scene", 0, 0),
        "m_ref": _int(e, "m_ref", 10, 1),
        "targets": _int(e, "targets", 3, 1),
        "pictures": _int(e, "pictures", 3, 0),
        "fast": bool(e.get("fast", True)),
        "resume": bool(e.get("resume", True)),
        "volume": bool(e.get("volume", True)),
        "propagated": bool(e.get("propagated", True)),
        **real,
    }


def _command_line_keys() -> set[str]:
    """The ``dataset.*`` keys given on the command line (they win over ``eval.synthetic``)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        task = HydraConfig.get().overrides.task
    except Exception:  # not run through Hydra (tests calling run() directly)
        return set()
    keys = set()
    for o in task:
        k = str(o).split("=", 1)[0].lstrip("+~")
        if k.startswith("dataset."):
            keys.add(k.split(".", 1)[1])
    return keys


def scene_configs(cfg: DictConfig, ev: dict[str, Any]) -> list[dict[str, Any]]:
    """The dataset config of each scene evaluated: synthetic scenes ``first_scene`` ..
    ``first_scene + scenes - 1`` of ``dataset.split`` with ``eval.synthetic`` applied (keys not
    given on the command line)."""
    base = OmegaConf.to_container(cfg.dataset, resolve=True)
    assert isinstance(base, dict)
    if base.get("name") != "synthetic":
        raise ConfigError(
            f"uniffield eval: dataset={base.get('name')}: only synthetic scenes have scene "
            "configs; a recorded scan is one scene with held-out targets (real_scene, "
            "evaluate_real)"
        )
    syn = OmegaConf.to_container(cfg.eval.get("synthetic") or {}, resolve=True)
    given = _command_line_keys()
    assert isinstance(syn, dict)
    base.update({k: v for k, v in syn.items() if k not in given})
    first = ev["first_scene"]
    return [{**base, "scene": first + i} for i in range(ev["scenes"])]


def split_frames(n: int, m_ref: int, targets: int) -> tuple[list[int], list[int]]:
    """Reference and target frame indices of a scene of ``n`` frames: ``m_ref`` evenly spaced
    references (``linspace(0, n - 1)`` rounded) and ``targets`` evenly spaced among the rest.

    Raises:
        ConfigError: when the scene has too few frames.
    """
    if m_ref + targets > n:
        raise ConfigError(
            f"eval.m_ref={m_ref} + eval.targets={targets} frames exceed the scene's {n} "
            "(set dataset.num_frames higher)"
        )
    ref = sorted({int(i) for i in np.linspace(0, n - 1, m_ref).round()})
    free = [i for i in range(n) if i not in set(ref)]
    tgt = sorted({free[int(k)] for k in np.linspace(0, len(free) - 1, targets).round()})
    return ref, tgt


def _ground_truth_scene(regs: Any, dcfg: dict[str, Any]) -> Any:
    """The scene with exact depth for the targets (the same scene without sensor noise)."""
    if not (dcfg.get("noise") or dcfg.get("sensor")):
        return None
    return regs.build("dataset", {**dcfg, "noise": False, "sensor": None})


def evaluate_scene(
    cfg: DictConfig,
    ev: dict[str, Any],
    module: Any,
    dcfg: dict[str, Any],
    regs: Any,
    pictures: Path | None = None,
    progress: ViewProgress | None = None,
) -> dict[str, Any]:
    """Every score of one scene (:mod:`uniffield.eval.suite`), JSON-able; ``progress`` follows
    the target views."""
    import torch

    from uniffield.commands.fuse import (
        attach_fused_teacher,
        learned_field,
        learned_voxel_size,
        scene_teacher,
    )
    from uniffield.eval.mesh_metrics import cull_mesh_to_observed, mesh_metrics
    from uniffield.eval.suite import score_view, score_volume
    from uniffield.training.data import scene_grid

    device = check_device(cfg.device)
    model = module.model
    scene = regs.build("dataset", dcfg)
    truth = _ground_truth_scene(regs, dcfg)
    ref_idx, tgt_idx = split_frames(len(scene), ev["m_ref"], ev["targets"])
    voxel = learned_voxel_size(cfg, module)
    grid = scene_grid(scene, voxel, int(getattr(model.refiner, "multiple_of", 1)))
    field = learned_field(cfg, module, grid)
    teacher = scene_teacher(module, scene, (cfg.model.get("teacher_fusion") or {}).get("teacher"))
    attach_fused_teacher(field, cfg.model, teacher, scene)
    refs = [scene.get_frame(i) for i in ref_idx]
    t0 = time.perf_counter()
    for f in refs:
        field.integrate(f)
    field.refined()
    integrate_s = time.perf_counter() - t0
    layers = _layers(ev, bool(model.feature_dim))
    views: list[dict[str, Any]] = []
    shown: list[dict[str, Any]] = []
    render_s = []
    if progress is not None:
        progress.start(len(tgt_idx))
    for i in tgt_idx:
        frame = (truth or scene).get_frame(i)
        cam = frame.camera
        t0 = time.perf_counter()
        maps = field.render(cam, layers, fast=ev["fast"])
        render_s.append(time.perf_counter() - t0)
        hit = maps["opacity"][..., 0] > 0.5  # the render has a surface there
        rgb = frame.rgb.astype(np.float32) / 255.0
        feat = None
        if teacher is not None and frame.labels is not None:
            t = teacher.upsample(teacher.features(frame), (cam.height, cam.width))
            feat = np.moveaxis(np.asarray(t, np.float32), 0, -1)
        row = score_view(maps, rgb, frame.depth, hit, feat)
        row["frame"] = int(i)
        views.append(row)
        if progress is not None:
            progress.advance()
        if pictures is not None and len(shown) < ev["pictures"]:
            shown.append(_shown(maps, rgb, hit & (frame.depth > 0)))
    out: dict[str, Any] = {
        "scene": scene.name,
        "references": ref_idx,
        "targets": tgt_idx,
        "views": views,
    }
    mesh = field.mesh(color=None)
    if hasattr(scene, "gt_mesh"):
        m = cfg.metrics
        gt = cull_mesh_to_observed(scene.gt_mesh(), refs)
        mm = mesh_metrics(mesh, gt, float(m.threshold), float(m.sample_spacing))
        out["mesh"] = {k: mm[f"mesh/{k}"] for k in ("fscore", "precision", "recall")}
    if ev["volume"] and hasattr(scene, "gt_tsdf"):
        centres = torch.from_numpy(grid.voxel_centers().reshape(-1, 3)).float().to(device)
        q = field.query(centres)
        pred = q["tsdf"].reshape(grid.dims).cpu().numpy()
        logvar = q["tsdf_logvar"].reshape(grid.dims).cpu().numpy()
        exact = scene.gt_tsdf(grid, field.truncation)
        observed = field.observed().cpu().numpy()
        out["volume"] = score_volume(pred, exact, logvar, observed)
        if pictures is not None:
            _tsdf_picture(pictures / "tsdf_slice.png", pred, exact, logvar, observed, voxel)
    out["cost"] = _finish(field, integrate_s, render_s, shown, pictures)
    return out


def _layers(ev: dict[str, Any], features: bool) -> list[str]:
    """The render layers of a target view: :data:`LAYERS` (less the feature ones without
    ``features``) and, with ``eval.propagated``, ``u_depth`` and ``u_rgb_total``."""
    layers = [k for k in LAYERS if features or "feature" not in k]
    return layers + (["u_depth", "u_rgb_total"] if ev["propagated"] else [])


def _finish(
    field: Any,
    integrate_s: float,
    render_s: list[float],
    shown: list[dict[str, Any]],
    pictures: Path | None,
) -> dict[str, float]:
    """A scene's ``cost`` part (integration, median render and the method's figures), after
    drawing ``error_uncertainty.png`` of its ``shown`` views into ``pictures``."""
    if pictures is not None and shown:
        from uniffield.eval.plots import plot_error_uncertainty

        plot_error_uncertainty(shown, pictures / "error_uncertainty.png")
    cost = {"cost/integrate_s": integrate_s, "cost/render_s": float(np.median(render_s))}
    method = field.uncertainty_method
    if method is not None:
        cost.update({f"cost/{k}": v for k, v in method.stats().items()})
    return cost


def _shown(maps: dict[str, np.ndarray], rgb: np.ndarray, valid: np.ndarray) -> dict[str, Any]:
    """One view of ``error_uncertainty.png`` (:func:`uniffield.eval.plots.
    plot_error_uncertainty`)."""
    pred = np.clip(maps["rgb"], 0, 1)
    return {
        "target": rgb,
        "rgb": pred,
        "error": np.abs(pred - rgb).mean(-1),
        "uncertainty": maps["u_rgb"][..., 0],
        "valid": valid,
    }


# ----------------------------------------------------------------------------- real scans
#: Keys of :meth:`uniffield.eval.heldout.HeldoutScores.metrics` (learned ``learned`` and
#: ``classical`` methods) kept in a real scene's ``classical`` part, and their names there.
#: All are on the common pixels (a real depth and a surface in both renders), so
#: ``psnr_common`` is the learned field's PSNR on the pixels ``classical_psnr`` is of;
#: ``coverage``: the share of the real depth pixels a method renders a surface at.
HELDOUT_KEYS = {
    "heldout/psnr": "psnr_common",
    "heldout/ssim": "ssim_common",
    "heldout/depth_l1": "depth_l1_common",
    "heldout/coverage": "coverage",
    "heldout/classical_psnr": "classical_psnr",
    "heldout/classical_ssim": "classical_ssim",
    "heldout/classical_depth_l1": "classical_depth_l1",
    "heldout/classical_coverage": "classical_coverage",
}


def real_data(cfg: DictConfig) -> bool:
    """Whether ``dataset`` is a recorded scan (any reader but ``synthetic``), evaluated as one
    scene with held-out targets (:func:`evaluate_real`)."""
    return str(cfg.dataset.get("name")) != "synthetic"


def scene_file(name: str) -> str:
    """The ``scenes/`` file name of a scene: its name with anything but letters, digits, ``.``,
    ``-`` and ``_`` as ``_``."""
    safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in name).strip(".")
    return f"{safe or 'scene'}.json"


def check_real(ev: dict[str, Any]) -> None:
    """Refuse real-data settings that leave no target (before a checkpoint is loaded).

    Raises:
        ConfigError: ``eval.holdout_every=0`` without ``eval.reference_every``.
    """
    if ev["holdout_every"] == 0 and not ev["reference_every"]:
        raise ConfigError(
            "uniffield eval: eval.holdout_every=0 holds out no frame of a recorded scan, and "
            "its targets are held-out frames; set eval.holdout_every=k >= 2 (default 5)"
        )


def real_scene(cfg: DictConfig) -> tuple[Any, Any]:
    """``(scene, frames)``: the reader ``dataset`` builds and the frames of its stream
    (``stride``, ``max_frames``; :func:`uniffield.commands.common.open_frames`)."""
    from uniffield.commands.common import open_frames

    return open_frames(cfg)


def pick_targets(indices: list[int], count: int | None) -> list[int]:
    """At most ``count`` of ``indices`` (all when ``None``), evenly spaced (the first and the
    last among them)."""
    if count is None or count >= len(indices):
        return list(indices)
    return [indices[int(k)] for k in np.unique(np.linspace(0, len(indices) - 1, count).round())]


def _indexed(frames: Any) -> Iterator[tuple[int, Any]]:
    """``(index, frame)`` of each readable frame of a :class:`~uniffield.commands.common.
    FrameStream` (a bad one is skipped and recorded as the stream skips it, or raises when
    strict)."""
    from uniffield.commands.common import FrameStream

    for i in frames.indices:
        for frame in FrameStream(frames.scene, [i], frames.strict, frames.skipped):
            yield int(i), frame


def evaluate_real(
    cfg: DictConfig,
    ev: dict[str, Any],
    module: Any,
    scene: Any,
    frames: Any,
    out: Path,
    pictures: Path | None = None,
    progress: ViewProgress | None = None,
) -> dict[str, Any]:
    """Every score of a recorded scan (the module docstring), JSON-able: the ``views`` of the
    targets (:func:`~uniffield.eval.suite.score_view` against the real colour and depth, plus
    the ``classical_*`` scores of the classical mesh's ray-cast on the common pixels), the
    ``mesh`` F-score against the Open3D fusion of all frames, the ``classical`` part
    (:data:`HELDOUT_KEYS`, ``classical_fscore`` ...) and the ``cost``.

    Raises:
        ConfigError: ``eval.holdout_every`` (or ``eval.reference_every``) holds out no frame.
        InputError: no frame could be integrated.
    """
    from uniffield.commands.common import FrameStream, stream_frames
    from uniffield.commands.fuse import (
        FuseResult,
        _baseline_backend,
        learned_field,
        learned_grid,
        score_mesh,
        split_holdout,
    )
    from uniffield.commands.panels import render_mesh_view
    from uniffield.eval.heldout import HeldoutScores, Render, target_view
    from uniffield.eval.suite import score_view

    check_real(ev)
    device = check_device(cfg.device)
    model = module.model
    integrated, held = split_holdout(frames, ev["holdout_every"], ev["reference_every"])
    assert held is not None
    grid = learned_grid(cfg, module, scene, integrated)
    field = learned_field(cfg, module, grid)
    baseline = _baseline_backend(cfg, model, grid, device) if ev["baseline"] else None
    t_base = [0.0]

    def classical(frame: Any) -> None:
        if baseline is not None:
            t0 = time.perf_counter()
            baseline.integrate(frame)
            t_base[0] += time.perf_counter() - t0

    n, integrate_s = stream_frames(
        integrated, field.integrate, bool(cfg.strict), False, "integrating", classical
    )
    if n == 0:
        raise InputError(
            f"{scene.name}: no frame could be integrated ({len(integrated.skipped)} skipped)"
        )
    t0 = time.perf_counter()
    field.refined()
    integrate_s += time.perf_counter() - t0
    mesh = field.mesh(color=None)
    classical_mesh = baseline.extract_mesh() if baseline is not None else None
    caster = None
    if classical_mesh is not None and not classical_mesh.is_empty:
        from uniffield.rendering.mesh_raycast import MeshRaycaster

        caster = MeshRaycaster(classical_mesh)

    tgt_idx = pick_targets(list(held.indices), ev["targets_real"])
    targets = FrameStream(scene, tgt_idx, held.strict, {})
    layers = _layers(ev, False)  # real frames have no teacher features
    methods = ["learned"] + (["classical"] if baseline is not None else [])
    scores = HeldoutScores(methods)
    views: list[dict[str, Any]] = []
    shown: list[dict[str, Any]] = []
    render_s = []
    if progress is not None:
        progress.start(len(getattr(targets, "indices", [])) or None)
    for i, frame in _indexed(targets):
        view = target_view(frame, ev["image_scale"])
        t0 = time.perf_counter()
        maps = field.render(view.camera, layers, fast=ev["fast"])
        render_s.append(time.perf_counter() - t0)
        hit = maps["opacity"][..., 0] > 0.5  # the render has a surface there
        row = score_view(maps, view.rgb, view.depth, hit)
        renders = {"learned": Render(np.clip(maps["rgb"], 0, 1), maps["depth"][..., 0], hit)}
        if baseline is not None:
            renders["classical"] = render_mesh_view(caster, view.camera)
        both = scores.add(view, renders)
        row.update({HELDOUT_KEYS[k]: v for k, v in both.items() if k in HELDOUT_KEYS})
        row["frame"], row["frame_id"] = int(i), view.frame_id
        views.append(row)
        if progress is not None:
            progress.advance()
        if pictures is not None and len(shown) < ev["pictures"]:
            shown.append(_shown(maps, view.rgb, hit & view.valid))
    if not views:
        raise InputError(f"{scene.name}: no held-out target frame could be read")

    # the reference is fused (fuse's _reference) at the model's truncation and depth range
    fused = SimpleNamespace(truncation=model.truncation, depth_max=model.depth_max)
    res = FuseResult(scene, grid, fused, mesh, integrated, {}, out, held)
    if not mesh.is_empty:
        score_mesh(cfg, res)
    if classical_mesh is not None and not classical_mesh.is_empty:
        score_mesh(cfg, res, classical_mesh, prefix="classical_")
    m = res.metrics
    result: dict[str, Any] = {
        "scene": scene.name,
        "references": [int(i) for i in integrated.indices if i not in integrated.skipped],
        "targets": [int(v["frame"]) for v in views],
        "integrated": n,
        "heldout": len(held.indices),
        "image_scale": ev["image_scale"],
        "views": views,
        "reference": {
            "kind": m.get("mesh/reference"),
            "frames": m.get("mesh/reference_frames"),
            "weight_threshold": m.get("mesh/reference_weight_threshold"),
        },
    }
    if "mesh/fscore" in m:
        result["mesh"] = {k: m[f"mesh/{k}"] for k in ("fscore", "precision", "recall")}
    if baseline is not None:
        hs = scores.metrics()
        part = {HELDOUT_KEYS[k]: v for k, v in hs.items() if k in HELDOUT_KEYS}
        for k in ("fscore", "precision", "recall"):
            if f"mesh/classical_{k}" in m:
                part[f"classical_{k}"] = m[f"mesh/classical_{k}"]
        result["classical"] = part
    result["cost"] = _finish(field, integrate_s, render_s, shown, pictures)
    if baseline is not None:
        result["cost"]["cost/classical_integrate_s"] = t_base[0]
    return result


def _tsdf_picture(
    path: Path,
    pred: np.ndarray,
    exact: np.ndarray,
    logvar: np.ndarray,
    observed: np.ndarray,
    voxel: float,
) -> None:
    from uniffield.eval.plots import plot_tsdf_slice

    plot_tsdf_slice(np.abs(pred - exact), logvar, path, observed=observed, voxel_size=voxel)


def meta(
    cfg: DictConfig,
    ev: dict[str, Any],
    module: Any,
    results: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The ``meta/*`` keys of ``metrics.json`` (what :mod:`uniffield.eval.report` groups by).
    On a recorded scan (``results``: its one scene) ``meta/m_ref`` is the number of frames
    integrated, ``meta/targets`` the number scored, and ``meta/holdout_every``,
    ``meta/image_scale`` say how the targets were chosen and rendered."""
    node = cfg.get("uncertainty")
    name = "heteroscedastic" if node is None else str(node.get("name"))
    if node is not None and node.get("include_aleatoric") is False:
        name += "_epistemic"  # a sampling method's spread alone: its own rows in the report
    split = cfg.dataset.get("split")
    out = {
        "meta/uncertainty": name,
        "meta/m_ref": ev["m_ref"],
        "meta/depth_guidance": bool(module.model.depth_guidance),
        "meta/checkpoint": str(cfg.model.checkpoint),
        "meta/dataset": str(cfg.dataset.name),
        "meta/split": "" if split is None else str(split),
        "meta/scenes": ev["scenes"],
        "meta/targets": ev["targets"],
        "meta/fast": ev["fast"],
    }
    if real_data(cfg):
        first = (results or [{}])[0]
        out.update(
            {
                "meta/m_ref": first.get("integrated"),
                "meta/scenes": len(results or []),
                "meta/targets": len(first.get("targets", [])),
                "meta/scene": first.get("scene"),
                "meta/holdout_every": ev["holdout_every"],
                "meta/image_scale": ev["image_scale"],
            }
        )
        if ev["reference_every"]:
            out["meta/reference_every"] = ev["reference_every"]
    return out


def _part_means(results: list[dict[str, Any]], part: str) -> dict[str, float]:
    """The mean over the scenes that have it of each key of their ``part`` (NaNs left out, as
    :func:`uniffield.eval.suite.summarize` does for ``mesh``)."""
    rows = [r[part] for r in results if r.get(part)]
    out = {}
    for k in sorted({k for r in rows for k in r}):
        v = [float(r[k]) for r in rows if isinstance(r.get(k), int | float)]
        v = [x for x in v if np.isfinite(x)]
        if v:
            out[k] = float(np.mean(v))
    return out


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield eval``: see the module docstring."""
    from rich.progress import Progress

    from uniffield import plugins
    from uniffield.eval.suite import summarize
    from uniffield.io_utils import atomic_write_text, write_metrics

    if cfg.model.get("checkpoint") is None:
        raise ConfigError("uniffield eval: model.checkpoint=<.ckpt or shipped> is required")
    ev = settings(cfg)
    if real_data(cfg):
        check_real(ev)
    out = run_dir(cfg)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    _, module = load_learned(cfg.model)
    regs = plugins.registries()
    scenes: list[tuple[str, Callable[..., dict[str, Any]]]]
    if real_data(cfg):  # one recorded scan, held-out targets
        scene, frames = real_scene(cfg)
        scenes = [
            (
                scene_file(scene.name),
                partial(evaluate_real, cfg, ev, module, scene, frames, out),
            )
        ]
    else:
        scenes = [
            (
                f"{dcfg['split']}-{dcfg['scene']:04d}.json",
                partial(evaluate_scene, cfg, ev, module, dcfg, regs),
            )
            for dcfg in scene_configs(cfg, ev)
        ]
    results = []
    with Progress(disable=not bool(cfg.get("progress", True))) as bar:
        task = bar.add_task("uniffield eval: scenes", total=len(scenes))
        view_bar = ViewProgress(bar)
        for k, (name, evaluate) in enumerate(scenes):
            path = out / "scenes" / name
            if ev["resume"] and path.is_file():
                try:
                    results.append(json.loads(path.read_text()))
                    bar.advance(task)
                    continue
                except json.JSONDecodeError:
                    say(f"uniffield eval: {path} is unreadable; evaluating the scene again")
            pictures = out if k == 0 else None
            res = evaluate(pictures, progress=view_bar)
            atomic_write_text(path, json.dumps(res, allow_nan=True))
            results.append(res)
            bar.advance(task)
    metrics, curves = summarize(results)
    metrics = {**meta(cfg, ev, module, results), **metrics, **_part_means(results, "classical")}
    write_metrics(out / "metrics.json", metrics)
    atomic_write_text(out / "curves.json", json.dumps(curves, indent=1))
    _pictures_and_tables(out, metrics, curves)
    keys = (
        "psnr",
        "classical_psnr",
        "depth_l1",
        "classical_depth_l1",
        "fscore",
        "classical_fscore",
        "ause_mae/rgb",
        "spearman/rgb",
        "spearman/tsdf",
        "spearman/feature",
    )
    shown = ", ".join(f"{k}={metrics[k]:.4g}" for k in keys if k in metrics)
    say(f"uniffield eval: {metrics['meta/uncertainty']}, {len(results)} scenes: {shown}")
    say(f"uniffield eval: outputs in {out.resolve()}")
    return metrics


def _pictures_and_tables(out: Path, metrics: dict[str, Any], curves: dict[str, Any]) -> None:
    """``sparsification.png`` (oracle against the method, per modality) and the tables."""
    if curves:
        from uniffield.eval.plots import plot_sparsification

        name = str(metrics["meta/uncertainty"])
        plot_sparsification(
            {mod: {name: c} for mod, c in curves.items()},
            out / "sparsification.png",
            title=f"{name}, M_ref {metrics['meta/m_ref']}",
        )
    try:
        from uniffield.eval.report import write_report
    except ImportError:  # pragma: no cover - the report module ships with the package
        return
    rows = [{**metrics, "meta/run": "."}]
    write_report(rows, out)
