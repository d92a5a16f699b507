"""What the subcommands share: the run directory, frame streaming, the grid, cameras, checkpoints.

Every subcommand module (:mod:`uniffield.commands.fuse`, ``demo``, ``render``, ``mesh``,
``export``, ``train``) builds on these; none of them imports another subcommand except through
what it reuses on purpose (``demo`` runs ``fuse``'s pipeline on its own defaults).
"""

from __future__ import annotations

import json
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
from uniffield.shipped import checkpoint_path
from uniffield.types import Camera, RGBDFrame, VoxelGrid

log = logging.getLogger("uniffield")
#: What a subcommand reports: printed plain and kept in the run's log file (``conf/hydra/
#: job_logging/uniffield.yaml``).
report_log = logging.getLogger("uniffield.out")


def say(message: str) -> None:
    """Report ``message`` to the user: on the console and in the run's ``<subcommand>.log``
    (printed when no logging is configured, e.g. a subcommand called from Python)."""
    if report_log.handlers:
        report_log.info(message)
    else:
        print(message)


# ----------------------------------------------------------------------------- run directory
def run_dir(cfg: DictConfig) -> Path:
    """The run directory: Hydra's output folder when run by Hydra, else ``cfg.out``."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # not inside a Hydra run (tests calling us directly)
        p = Path(str(cfg.out))
        p.mkdir(parents=True, exist_ok=True)
        return p


# ----------------------------------------------------------------------------- devices


def check_device(value: Any, key: str = "device") -> str:
    """``device=``: a torch device this machine has (``cpu``, ``cuda``, ``cuda:1``, ``mps``), as a
    string; a :class:`ConfigError` naming the available ones otherwise (instead of torch's
    traceback from deep inside the first allocation)."""
    import torch

    name = str(value)
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as e:
        raise ConfigError(f"{key}={name}: not a torch device ({e}); use cpu or cuda") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "this torch build has no CUDA" if torch.version.cuda is None else "no GPU"
            raise ConfigError(
                f"{key}={name}: {build} (torch {torch.__version__}, CUDA {torch.version.cuda}, "
                f"{torch.cuda.device_count()} GPU(s) visible); use {key}=cpu, or on a machine "
                "with an NVIDIA GPU run ./setup.sh, which installs the CUDA build"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(
                f"{key}={name}: only {torch.cuda.device_count()} GPU(s) visible "
                f"(cuda:0..cuda:{torch.cuda.device_count() - 1})"
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"{key}={name}: MPS is not available on this machine; use {key}=cpu")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"{key}={name}: UniFField runs on cpu, cuda or mps")
    return name


# ----------------------------------------------------------------------------- frames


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


def open_frames(cfg: DictConfig) -> tuple[Scene, FrameStream]:
    """The configured scene (``dataset``, built through the registries) and the stream of its
    frames that ``stride``, ``max_frames`` and ``strict`` select."""
    from uniffield import plugins

    scene = plugins.registries().build("dataset", cfg.dataset)
    indices = frame_indices(scene, int(cfg.stride), cfg.max_frames)
    return scene, FrameStream(scene, indices, cfg.strict)


def summary(metrics: dict[str, Any], keys: Sequence[str]) -> str:
    """``key=value, ...`` of those ``keys`` that ``metrics`` has (4 significant digits)."""
    return ", ".join(f"{k}={metrics[k]:.4g}" for k in keys if k in metrics)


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
    from uniffield import threads

    n, seconds = 0, 0.0
    with _progress(progress) as bar:
        task = bar.add_task(f"{verb} {frames.scene.name}", total=len(frames.indices))
        for frame in frames:
            threads.tick()  # threads=auto: follow the cores other processes leave free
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


# ----------------------------------------------------------------------------- cameras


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


# ----------------------------------------------------------------------------- checkpoints


#: The TSDF gate ``model.prior_weight=auto`` gives checkpoints trained before the gate existed
#: (on the real scans of ``bench/real.py`` it lifts the shipped 8 cm model's mesh F-score above
#: classical fusion's; their colour stays ungated, which keeps their synthetic PSNR).
DEFAULT_PRIOR_WEIGHT = 1.0


def load_learned(mcfg: Any) -> tuple[Path, Any]:
    """The checkpoint of ``model.checkpoint`` and its module, with the inference settings of
    the ``model`` keys applied to the model and written into the module's config (which a saved
    field keeps, so that a reloaded field decodes the same):

    - ``model.image_size``: ``trained`` (what the checkpoint trained on), ``native`` or
      ``[W, H]``: the size the encoder sees frames at (:func:`uniffield.model.resolve_image_size`);
    - ``model.prior_weight`` / ``model.prior_weight_rgb``: the do-no-harm gate of the TSDF /
      the colour (:func:`uniffield.model.gate_outputs`): ``auto`` (the checkpoint's own
      setting; a checkpoint from before the gate existed gets :data:`DEFAULT_PRIOR_WEIGHT` on
      the TSDF and no colour gate), ``null`` (no gate) or a number > 0.
    """
    from omegaconf import OmegaConf

    from uniffield.model import resolve_image_size
    from uniffield.training.checkpoint import load_module

    ckpt = checkpoint_path(mcfg.checkpoint)
    module = load_module(ckpt)
    model, config = module.model, module.config
    if OmegaConf.is_config(config):
        config = OmegaConf.to_container(config, resolve=True)
        module.config = config
    mc = config.setdefault("model", {})
    size = mcfg.get("image_size", "trained")
    model.image_size = resolve_image_size(size, config)
    mc["image_size"] = None if model.image_size is None else list(model.image_size)
    before_gate = "prior_weight" not in mc
    for key, fallback in (("prior_weight", DEFAULT_PRIOR_WEIGHT), ("prior_weight_rgb", None)):
        value = mcfg.get(key, "auto")
        if value == "auto":
            value = fallback if before_gate else getattr(model, key)
        elif value is not None and (isinstance(value, (bool, str)) or not float(value) > 0):
            raise ConfigError(
                f"model.{key} must be auto, null (no gate) or a number > 0, got {value!r}"
            )
        setattr(model, key, None if value is None else float(value))
        mc[key] = getattr(model, key)
    return ckpt, module


def learned(cfg: DictConfig) -> bool:
    """Whether the config selects the learned field (``model.checkpoint`` set)."""
    return cfg.get("model") is not None and cfg.model.get("checkpoint") is not None


def use_uncertainty(field: Any, cfg: DictConfig) -> Any:
    """Set ``uncertainty=<method>`` (the config group; :mod:`uniffield.uncertainty.estimate`) as
    ``field``'s :attr:`~uniffield.field.FeatureField.uncertainty_method`, before any frame is
    integrated (an ensemble's members follow the field from its first frame); returns it.
    ``heteroscedastic`` and ``none`` leave the heads' own log-variances (no method)."""
    from uniffield import plugins

    node = cfg.get("uncertainty")
    name = None if node is None else (node if isinstance(node, str) else node.get("name"))
    if name in (None, "none", "heteroscedastic"):
        return None
    method = plugins.registries().build("uncertainty", node)
    field.uncertainty_method = method
    return method


def load_field(cfg: DictConfig, who: str) -> Any:
    from uniffield.field import FeatureField

    if cfg.field is None:
        raise ConfigError(f"uniffield {who}: field=<file.uff> is required (a saved field)")
    p = Path(str(cfg.field))
    if not p.is_file():
        raise InputError(f"field: {p} not found")
    field = FeatureField.load(p, device=check_device(cfg.device))
    use_uncertainty(field, cfg)
    return field


def mesh_extend(value: Any, key: str) -> int:
    """The mesh completion setting ``key`` (``None``: 0), checked."""
    if value is None:
        return 0
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"{key} must be an integer >= 0 (voxels of completion), got {value!r}")
    return value
