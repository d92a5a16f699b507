"""Export any :class:`~uniffield.data.base.Scene` to the on-disk layouts of real data sets.

Six layouts are written, each as its real-data reader expects it:

- ``scannet``: the folder ScanNet's ``SensReader`` produces (``color/N.jpg``, ``depth/N.png``,
  ``pose/N.txt``, ``intrinsic/*.txt``) plus the ground-truth mesh ``<name>_vh_clean_2.ply``.
- ``tum``: a TUM RGB-D sequence (``rgb/``, ``depth/``, ``rgb.txt``, ``depth.txt``,
  ``groundtruth.txt``) plus ``intrinsics.txt``.
- ``sevenscenes``: a Microsoft 7-Scenes sequence (``frame-NNNNNN.{color.png,depth.png,pose.txt}``,
  ``camera-intrinsics.txt``).
- ``redwood``: Open3D's reconstruction-system layout (``image/``, ``depth/``, ``trajectory.log``,
  ``camera_intrinsic.json``).
- ``replica``: a NICE-SLAM Replica scene (``results/frameNNNNNN.jpg``, ``results/depthNNNNNN.png``,
  ``traj.txt``, ``cam_params.json``).
- ``folder``: UniFField's generic folder layout (``rgb/``, ``depth/``, ``poses.txt``,
  ``intrinsics.txt``, ``config.yaml``; see ``docs/data.md``).

Frames keep the scene's frame index in their names (``stride`` skips frames but does not
renumber), so exports of scenes with exactly known poses test the readers. Every export is written
into a hidden temporary sibling folder and moved into place with :func:`os.replace` at the end: an
export that fails or is interrupted leaves no half-written target.

Example::

    from uniffield.data.export import export_scene
    export_scene(scene, "exports/scene0", "scannet", stride=2)
"""

from __future__ import annotations

import inspect
import json
import math
import os
import re
import shutil
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.data.base import Scene
from uniffield.errors import InputError
from uniffield.geometry.transforms import (
    rotation_to_quaternion,
    slerp,
)
from uniffield.types import Camera, RGBDFrame

__all__ = [
    "LAYOUTS",
    "SCANNET_COLOR_SIZE",
    "TUM_DEPTH_SCALE",
    "TUM_START_TIME",
    "ExportExistsError",
    "depth_to_uint16",
    "export_folder",
    "export_redwood",
    "export_replica",
    "export_scannet",
    "export_scene",
    "export_sevenscenes",
    "export_tum",
    "tum_timestamps",
]

#: Colour resolution of ScanNet's sensor (width, height), for ``export_scannet(color_size=...)``.
SCANNET_COLOR_SIZE = (1296, 968)
#: Raw TUM depth units per metre (a value of 5000 is 1 m).
TUM_DEPTH_SCALE = 5000.0
#: First rgb timestamp of TUM exports (that of ``rgbd_dataset_freiburg1_xyz``), seconds.
TUM_START_TIME = 1305031102.175304
#: Depth timestamps are rgb timestamps plus this many seconds (TUM's streams are not synchronous).
TUM_DEPTH_OFFSET = 0.0040
#: The ground-truth sample holding frame ``i``'s exact pose is at rgb time plus this many seconds.
TUM_GT_OFFSET = 0.0015

_MM_PER_M = 1000.0
_UINT16_MAX = 65535
_ALIASES = {
    "7scenes": "sevenscenes",
    "7-scenes": "sevenscenes",
    "tum_rgbd": "tum",
    "tum-rgbd": "tum",
}


class ExportExistsError(InputError, FileExistsError):
    """The export target exists, is not empty, and ``overwrite`` was not given."""


# --------------------------------------------------------------------------------------------
# Conversions
# --------------------------------------------------------------------------------------------


def depth_to_uint16(
    depth: np.ndarray, scale: float, max_raw: int = _UINT16_MAX
) -> tuple[np.ndarray, int]:
    """Convert float metres to raw uint16 depth units, rounding to the nearest unit.

    Args:
        depth: ``(H, W)`` depth in metres; 0, negative or non-finite values mean no measurement.
        scale: raw units per metre (1000 for millimetres, 5000 for TUM).
        max_raw: largest raw value to write; larger ones become 0 (no measurement).

    Returns:
        The ``(H, W)`` uint16 image (0 = no measurement) and the number of valid depths that were
        out of range and written as 0.
    """
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    raw = np.zeros(d.shape, dtype=np.float64)
    raw[valid] = np.rint(d[valid] * scale)
    over = valid & (raw > max_raw)
    raw[over] = 0
    return raw.astype(np.uint16), int(over.sum())


# --------------------------------------------------------------------------------------------
# Small writers
# --------------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    """Shortest text that reads back as exactly ``x`` (``-inf`` for minus infinity)."""
    return repr(float(x))


def _write_matrix(path: Path, m: np.ndarray, sci: bool = False) -> None:
    """Write a matrix one row per line; ``sci`` uses numpy's ``%.18e`` (as 7-Scenes' files)."""
    fmt: Callable[[float], str] = (lambda x: f"{float(x):.18e}") if sci else _fmt
    path.write_text("".join(" ".join(fmt(v) for v in row) + "\n" for row in np.asarray(m)))


def _pad4(k: np.ndarray) -> np.ndarray:
    """A 3x3 intrinsics matrix in the top-left of a 4x4 identity (ScanNet's format)."""
    out = np.eye(4)
    out[:3, :3] = k
    return out


def _save_rgb(path: Path, rgb: np.ndarray, size: tuple[int, int] | None = None) -> None:
    from PIL import Image

    im = Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8))
    if size is not None and im.size != tuple(size):
        im = im.resize(tuple(size), Image.Resampling.BICUBIC)
    if path.suffix.lower() in (".jpg", ".jpeg"):
        im.save(path, quality=95)
    else:
        im.save(path)


def _save_uint16(path: Path, raw: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(raw, dtype=np.uint16)).save(path)


def _safe_name(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip("._")
    return s or "scene"


class _DepthCounter:
    """Counts out-of-range depths over an export and warns once at the end."""

    def __init__(self, layout: str, scale: float, max_raw: int) -> None:
        self.layout, self.scale, self.max_raw = layout, scale, max_raw
        self.pixels = 0
        self.frames = 0

    def convert(self, depth: np.ndarray) -> np.ndarray:
        raw, n = depth_to_uint16(depth, self.scale, self.max_raw)
        if n:
            self.pixels += n
            self.frames += 1
        return raw

    def warn(self) -> None:
        if self.pixels:
            warnings.warn(
                f"{self.layout} export: {self.pixels} depth values in {self.frames} frame(s) "
                f"exceed the layout's range (max {self.max_raw / self.scale:.4g} m) and were "
                "written as 0 (no measurement)",
                UserWarning,
                stacklevel=3,
            )


# --------------------------------------------------------------------------------------------
# Frame selection, consistency checks, progress, atomic target
# --------------------------------------------------------------------------------------------


def _indices(scene: Scene, stride: int) -> list[int]:
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
        raise InputError(f"stride must be an integer >= 1, got {stride!r}")
    n = len(scene)
    if n == 0:
        raise InputError(f"scene {scene.name!r} has no frames; nothing to export")
    return list(range(0, n, int(stride)))


class _Calibration:
    """The one depth and colour calibration a layout can store; checks every frame against it."""

    def __init__(self, layout: str, frame: RGBDFrame) -> None:
        self.layout = layout
        self.depth = frame.camera
        self.color = frame.color_camera

    def check(self, frame: RGBDFrame, index: int) -> None:
        who = f"{self.layout} export, frame {index} ({frame.frame_id!r})"
        for name, ref, cam in (
            ("depth", self.depth, frame.camera),
            ("colour", self.color, frame.color_camera),
        ):
            if (cam.width, cam.height) != (ref.width, ref.height) or not np.allclose(
                cam.intrinsics, ref.intrinsics, rtol=0, atol=1e-9
            ):
                raise InputError(
                    f"{who}: {name} camera {cam.width}x{cam.height} {cam.intrinsics.tolist()} "
                    f"differs from the first frame's {ref.width}x{ref.height} "
                    f"{ref.intrinsics.tolist()}; the layout stores one calibration per scene"
                )

    def require_registered(self) -> None:
        """Colour must be the depth camera scaled to the colour size (one intrinsics file)."""
        expect = self.depth.scaled(self.color.width, self.color.height).intrinsics
        if not np.allclose(self.color.intrinsics, expect, rtol=0, atol=1e-6):
            raise InputError(
                f"{self.layout} export: the layout has one intrinsics file, so colour must be "
                f"registered to depth (colour intrinsics = depth intrinsics scaled to "
                f"{self.color.width}x{self.color.height} = {expect.tolist()}), got "
                f"{self.color.intrinsics.tolist()}; use the scannet layout for separate "
                "colour calibration"
            )


@contextmanager
def _progress(enabled: bool, description: str, total: int) -> Iterator[Callable[[], None]]:
    """Yield an ``advance()`` callback; shows a ``rich`` progress bar when ``enabled``."""
    if not enabled:
        yield lambda: None
        return
    from rich.progress import Progress

    with Progress(transient=False) as bar:
        task = bar.add_task(description, total=total)
        yield lambda: bar.advance(task)


def _check_target(root: Path, overwrite: bool) -> None:
    if root.exists() or root.is_symlink():
        if not root.is_dir() or root.is_symlink():
            if not overwrite:
                raise ExportExistsError(
                    f"{root}: exists and is not a folder; pass overwrite=True to replace it"
                )
        elif any(root.iterdir()) and not overwrite:
            raise ExportExistsError(
                f"{root}: folder exists and is not empty; pass overwrite=True to replace it, or "
                "choose another target"
            )


@contextmanager
def _atomic_dir(root: str | Path, overwrite: bool) -> Iterator[Path]:
    """Yield a temporary sibling of ``root``; move it to ``root`` when the block succeeds.

    On any exception (including ``KeyboardInterrupt``) the temporary folder is removed and
    ``root`` is left as it was. With ``overwrite`` an existing target is moved aside first and
    deleted only once the new folder is in place.
    """
    target = Path(root).expanduser().absolute()
    _check_target(target, overwrite)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.{uuid.uuid4().hex[:12]}.partial"
    tmp.mkdir()  # not mkdtemp: the folder gets the usual permissions, not 0700
    try:
        yield tmp
        _check_target(target, overwrite)  # something may have appeared meanwhile
        old: Path | None = None
        if target.is_symlink() or (target.exists() and not target.is_dir()):
            target.unlink()
        elif target.is_dir():
            if any(target.iterdir()):
                old = target.parent / f".{target.name}.{uuid.uuid4().hex[:12]}.old"
                os.replace(target, old)
            else:
                target.rmdir()
        try:
            os.replace(tmp, target)
        except BaseException:
            if old is not None:
                os.replace(old, target)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------------------------
# Layouts
# --------------------------------------------------------------------------------------------


def export_scannet(
    scene: Scene,
    root: str | Path,
    *,
    stride: int = 1,
    overwrite: bool = False,
    progress: bool = False,
    color_size: tuple[int, int] | None = None,
    invalid_pose_frames: Sequence[int] = (),
    write_labels: bool = True,
) -> Path:
    """Write ``scene`` in the layout of ScanNet's ``SensReader`` export.

    Layout (``N`` is the scene's frame index, not renumbered by ``stride``)::

        root/
          color/N.jpg             colour, JPEG quality 95, the frame's resolution (or color_size)
          depth/N.png             uint16 millimetres, 0 = no measurement
          pose/N.txt              4x4 camera-to-world (all -inf for invalid_pose_frames)
          label/N.png             uint16 class id + 1 (0 = unlabelled), depth resolution;
                                  only when frames have labels
          intrinsic/intrinsic_color.txt, intrinsic_depth.txt   4x4, 3x3 pinhole top-left
          intrinsic/extrinsic_color.txt, extrinsic_depth.txt   4x4 identity
          <name>.txt              ScanNet scene metadata (sizes, intrinsics, frame counts)
          <name>_vh_clean_2.ply   ground-truth mesh with vertex colours (if scene.gt_mesh())

    Args:
        scene: the scene to export.
        root: target folder (created; its parent too).
        stride: export every ``stride``-th frame.
        overwrite: replace an existing non-empty ``root``.
        progress: show a ``rich`` progress bar.
        color_size: ``(width, height)`` to resize colour to (e.g. :data:`SCANNET_COLOR_SIZE`);
            ``None`` keeps each frame's colour resolution. ``intrinsic_color.txt`` is scaled to
            match.
        invalid_pose_frames: scene frame indices whose pose file is written as sixteen ``-inf``
            (as ScanNet does for frames its tracking lost).
        write_labels: write ``label/`` when frames carry class labels.

    Returns:
        The target folder.

    Raises:
        InputError: bad arguments, frames whose calibration differs from the first frame's,
            labels out of the uint16 range.
        ExportExistsError: ``root`` is not empty and ``overwrite`` is false.
    """
    idx = _indices(scene, stride)
    invalid = {int(i) for i in invalid_pose_frames}
    bad = sorted(i for i in invalid if not 0 <= i < len(scene))
    if bad:
        raise InputError(
            f"invalid_pose_frames: indices {bad} are outside the scene's {len(scene)} frames"
        )
    if color_size is not None:
        cw, ch = (int(v) for v in color_size)
        if cw < 1 or ch < 1:
            raise InputError(f"color_size must be two positive integers, got {color_size}")
        color_size = (cw, ch)
    name = _safe_name(scene.name)
    depth_out = _DepthCounter("scannet", _MM_PER_M, _UINT16_MAX)
    with _atomic_dir(root, overwrite) as tmp:
        for sub in ("color", "depth", "pose", "intrinsic"):
            (tmp / sub).mkdir()
        calib: _Calibration | None = None
        has_labels = False
        with _progress(progress, f"scannet: {name}", len(idx)) as advance:
            for i in idx:
                frame = scene.get_frame(i)
                if calib is None:
                    calib = _Calibration("scannet", frame)
                calib.check(frame, i)
                _save_rgb(tmp / "color" / f"{i}.jpg", frame.rgb, color_size)
                _save_uint16(tmp / "depth" / f"{i}.png", depth_out.convert(frame.depth))
                pose = np.full((4, 4), -np.inf) if i in invalid else frame.camera.pose
                _write_matrix(tmp / "pose" / f"{i}.txt", pose)
                if write_labels and frame.labels is not None:
                    lab = np.asarray(frame.labels).astype(np.int64)
                    if lab.min(initial=0) < -1 or lab.max(initial=0) >= _UINT16_MAX:
                        raise InputError(
                            f"scannet export, frame {i}: class ids must lie in [-1, "
                            f"{_UINT16_MAX - 1}) to be written as uint16 id + 1"
                        )
                    (tmp / "label").mkdir(exist_ok=True)
                    _save_uint16(tmp / "label" / f"{i}.png", np.maximum(lab + 1, 0))
                    has_labels = True
                advance()
        assert calib is not None
        color_cam = calib.color
        if color_size is not None:
            color_cam = color_cam.scaled(*color_size)
        intr = tmp / "intrinsic"
        _write_matrix(intr / "intrinsic_color.txt", _pad4(color_cam.intrinsics))
        _write_matrix(intr / "intrinsic_depth.txt", _pad4(calib.depth.intrinsics))
        _write_matrix(intr / "extrinsic_color.txt", np.eye(4))
        _write_matrix(intr / "extrinsic_depth.txt", np.eye(4))
        _write_scannet_info(tmp / f"{name}.txt", color_cam, calib.depth, len(scene))
        names = scene.class_names()
        if has_labels and names:
            (tmp / "label" / "classes.txt").write_text(
                "# value name (label/N.png holds class id + 1; 0 = unlabelled)\n"
                + "".join(f"{k + 1} {n}\n" for k, n in enumerate(names))
            )
        mesh = scene.gt_mesh()
        if mesh is not None and not mesh.is_empty:
            import open3d as o3d

            ply = tmp / f"{name}_vh_clean_2.ply"
            if not o3d.io.write_triangle_mesh(str(ply), mesh.to_open3d(), write_ascii=False):
                raise InputError(f"{ply}: open3d could not write the ground-truth mesh")
    depth_out.warn()
    return Path(root)


def _write_scannet_info(path: Path, color: Camera, depth: Camera, n_frames: int) -> None:
    """ScanNet's ``<scene>.txt`` ("key = value" lines), with an identity axis alignment."""
    rows = {
        "axisAlignment": " ".join(_fmt(v) for v in np.eye(4).reshape(-1)),
        "colorHeight": str(color.height),
        "colorToDepthExtrinsics": " ".join(_fmt(v) for v in np.eye(4).reshape(-1)),
        "colorWidth": str(color.width),
        "depthHeight": str(depth.height),
        "depthWidth": str(depth.width),
        "fx_color": _fmt(color.fx),
        "fx_depth": _fmt(depth.fx),
        "fy_color": _fmt(color.fy),
        "fy_depth": _fmt(depth.fy),
        "mx_color": _fmt(color.cx),
        "mx_depth": _fmt(depth.cx),
        "my_color": _fmt(color.cy),
        "my_depth": _fmt(depth.cy),
        "numColorFrames": str(n_frames),
        "numDepthFrames": str(n_frames),
        "numIMUmeasurements": "0",
        "sceneType": "Synthetic",
    }
    path.write_text("".join(f"{k} = {v}\n" for k, v in rows.items()))


def tum_timestamps(index: int, fps: float = 30.0, start: float = TUM_START_TIME) -> tuple[str, str]:
    """The rgb and depth timestamps of scene frame ``index`` in a TUM export, as written.

    Args:
        index: the scene's frame index.
        fps: the export's frame rate.
        start: the export's ``start_time``.

    Returns:
        ``(rgb, depth)`` timestamps formatted ``%.6f`` (also the image file stems).
    """
    t = start + index / fps
    return f"{t:.6f}", f"{t + TUM_DEPTH_OFFSET:.6f}"


def export_tum(
    scene: Scene,
    root: str | Path,
    *,
    stride: int = 1,
    overwrite: bool = False,
    progress: bool = False,
    fps: float = 30.0,
    start_time: float = TUM_START_TIME,
    gt_per_frame: int = 3,
) -> Path:
    """Write ``scene`` as a TUM RGB-D sequence.

    Layout::

        root/
          rgb/<t>.png        colour, lossless PNG, the frame's colour resolution
          depth/<t'>.png     uint16, 5000 units per metre (0.2 mm), 0 = no measurement
          rgb.txt            "# ..." header lines, then "timestamp rgb/<t>.png"
          depth.txt          "# ..." header lines, then "timestamp depth/<t'>.png"
          groundtruth.txt    "# ..." header lines, then "timestamp tx ty tz qx qy qz qw"
          intrinsics.txt     "# ..." header lines, then "fx fy cx cy" of the depth camera

    Timing: frame ``i`` (the scene's index) has rgb time ``start_time + i / fps`` and depth time
    ``TUM_DEPTH_OFFSET`` (4 ms) later, both written ``%.6f``. ``groundtruth.txt`` holds, per
    exported frame, one sample with the frame's exact pose at rgb time + ``TUM_GT_OFFSET``
    (1.5 ms), and between consecutive exported frames ``gt_per_frame - 1`` samples interpolated
    (slerp, linear translation) at evenly spaced times, so the ground truth runs at
    ``gt_per_frame`` times the frame rate. The exact sample is the nearest ground truth to both
    the rgb and the depth timestamp (with the default rate and offsets), so a reader that
    associates by nearest timestamp within a tolerance recovers the pose exactly.

    Poses are camera-to-world (OpenCV camera axes, as every UniFField pose), quaternions Hamilton
    ``qx qy qz qw`` with ``qw >= 0``. Colour may have another resolution than depth; it must then
    be the depth camera scaled (the layout has one intrinsics file, for the depth images).

    Args:
        scene: the scene to export.
        root: target folder.
        stride: export every ``stride``-th frame (timestamps keep the scene's timing).
        overwrite: replace an existing non-empty ``root``.
        progress: show a ``rich`` progress bar.
        fps: frame rate of the rgb stream.
        start_time: rgb timestamp of scene frame 0, seconds.
        gt_per_frame: ground-truth samples per exported frame interval (>= 1).

    Returns:
        The target folder.

    Raises:
        InputError: bad arguments or frames the layout cannot represent.
        ExportExistsError: ``root`` is not empty and ``overwrite`` is false.
    """
    idx = _indices(scene, stride)
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be a positive number, got {fps}")
    if not isinstance(gt_per_frame, int) or gt_per_frame < 1:
        raise InputError(f"gt_per_frame must be an integer >= 1, got {gt_per_frame!r}")
    name = _safe_name(scene.name)
    depth_out = _DepthCounter("tum", TUM_DEPTH_SCALE, _UINT16_MAX)
    header = f"# file: '{name}' (exported by uniffield)\n# timestamp filename\n"
    rgb_lines = [f"# color images\n{header}"]
    depth_lines = [f"# depth maps\n{header}"]
    gt_lines = [
        f"# ground truth trajectory\n# file: '{name}' (exported by uniffield)\n"
        "# timestamp tx ty tz qx qy qz qw\n"
    ]
    with _atomic_dir(root, overwrite) as tmp:
        (tmp / "rgb").mkdir()
        (tmp / "depth").mkdir()
        calib: _Calibration | None = None
        prev: tuple[float, np.ndarray, np.ndarray] | None = None  # time, t, q
        with _progress(progress, f"tum: {name}", len(idx)) as advance:
            for i in idx:
                frame = scene.get_frame(i)
                if calib is None:
                    calib = _Calibration("tum", frame)
                    calib.require_registered()
                calib.check(frame, i)
                ts_rgb, ts_depth = tum_timestamps(i, fps, start_time)
                _save_rgb(tmp / "rgb" / f"{ts_rgb}.png", frame.rgb)
                _save_uint16(tmp / "depth" / f"{ts_depth}.png", depth_out.convert(frame.depth))
                rgb_lines.append(f"{ts_rgb} rgb/{ts_rgb}.png\n")
                depth_lines.append(f"{ts_depth} depth/{ts_depth}.png\n")
                t_gt = start_time + i / fps + TUM_GT_OFFSET
                trans = frame.camera.pose[:3, 3].copy()
                quat = rotation_to_quaternion(frame.camera.pose[:3, :3])
                if prev is not None:
                    t0, tr0, q0 = prev
                    for k in range(1, gt_per_frame):
                        a = k / gt_per_frame
                        gt_lines.append(
                            _gt_line(
                                t0 + a * (t_gt - t0), (1 - a) * tr0 + a * trans, slerp(q0, quat, a)
                            )
                        )
                gt_lines.append(_gt_line(t_gt, trans, quat))
                prev = (t_gt, trans, quat)
                advance()
        assert calib is not None
        (tmp / "rgb.txt").write_text("".join(rgb_lines))
        (tmp / "depth.txt").write_text("".join(depth_lines))
        (tmp / "groundtruth.txt").write_text("".join(gt_lines))
        d = calib.depth
        (tmp / "intrinsics.txt").write_text(
            f"# pinhole intrinsics of depth/*.png ({d.width}x{d.height}), pixels; rgb/*.png is "
            f"registered to depth ({calib.color.width}x{calib.color.height}, intrinsics scaled)\n"
            f"# fx fy cx cy\n{_fmt(d.fx)} {_fmt(d.fy)} {_fmt(d.cx)} {_fmt(d.cy)}\n"
        )
    depth_out.warn()
    return Path(root)


def _gt_line(t: float, trans: np.ndarray, quat: np.ndarray) -> str:
    return f"{t:.6f} " + " ".join(_fmt(v) for v in (*trans, *quat)) + "\n"


def export_sevenscenes(
    scene: Scene,
    root: str | Path,
    *,
    stride: int = 1,
    overwrite: bool = False,
    progress: bool = False,
    color_format: str = "png",
) -> Path:
    """Write ``scene`` as a Microsoft 7-Scenes sequence folder.

    Layout (``NNNNNN`` is the scene's frame index, zero-padded to 6 digits)::

        root/
          frame-NNNNNN.color.png   colour, lossless PNG (``color_format="jpg"``: .color.jpg, q 95)
          frame-NNNNNN.depth.png   uint16 millimetres, 0 = no measurement (never 65535)
          frame-NNNNNN.pose.txt    4x4 camera-to-world, metres
          camera-intrinsics.txt    3x3 pinhole matrix of the depth camera

    Colour may have another resolution than depth; it must then be the depth camera scaled, as
    :class:`uniffield.data.sevenscenes.SevenScenes` assumes.

    Args:
        scene: the scene to export.
        root: target folder.
        stride: export every ``stride``-th frame.
        overwrite: replace an existing non-empty ``root``.
        progress: show a ``rich`` progress bar.
        color_format: ``"png"`` (the original data set's ``.color.png``, lossless) or ``"jpg"``
            (the ``.color.jpg`` of the tsdf-fusion redistribution in ``../shared/data``).

    Returns:
        The target folder.

    Raises:
        InputError: bad arguments or frames the layout cannot represent.
        ExportExistsError: ``root`` is not empty and ``overwrite`` is false.
    """
    idx = _indices(scene, stride)
    ext = str(color_format).lower().lstrip(".")
    if ext == "jpeg":
        ext = "jpg"
    if ext not in ("png", "jpg"):
        raise InputError(f"color_format must be 'png' or 'jpg', got {color_format!r}")
    if idx[-1] > 999_999:
        raise InputError("7-Scenes names frames with 6 digits; the scene has too many frames")
    name = _safe_name(scene.name)
    # 65535 means "no measurement" in 7-Scenes, so the largest depth written is 65534 mm.
    depth_out = _DepthCounter("sevenscenes", _MM_PER_M, _UINT16_MAX - 1)
    with _atomic_dir(root, overwrite) as tmp:
        calib: _Calibration | None = None
        with _progress(progress, f"7-scenes: {name}", len(idx)) as advance:
            for i in idx:
                frame = scene.get_frame(i)
                if calib is None:
                    calib = _Calibration("sevenscenes", frame)
                    calib.require_registered()
                calib.check(frame, i)
                base = f"frame-{i:06d}"
                _save_rgb(tmp / f"{base}.color.{ext}", frame.rgb)
                _save_uint16(tmp / f"{base}.depth.png", depth_out.convert(frame.depth))
                _write_matrix(tmp / f"{base}.pose.txt", frame.camera.pose, sci=True)
                advance()
        assert calib is not None
        _write_matrix(tmp / "camera-intrinsics.txt", calib.depth.intrinsics, sci=True)
    depth_out.warn()
    return Path(root)


def _image_ext(color_format: str, allowed: tuple[str, ...] = ("png", "jpg")) -> str:
    """Normalise a colour format name (``"jpeg"`` is ``"jpg"``) and check it is allowed."""
    ext = str(color_format).lower().lstrip(".")
    ext = "jpg" if ext == "jpeg" else ext
    if ext not in allowed:
        raise InputError(f"color_format must be one of {list(allowed)}, got {color_format!r}")
    return ext


def _choice(key: str, value: str, allowed: tuple[str, ...]) -> str:
    v = str(value).strip().lower()
    if v not in allowed:
        raise InputError(f"{key} must be one of {list(allowed)}, got {value!r}")
    return v


def export_redwood(
    scene: Scene,
    root: str | Path,
    *,
    stride: int = 1,
    overwrite: bool = False,
    progress: bool = False,
    color_format: str = "png",
) -> Path:
    """Write ``scene`` in the layout of Open3D's reconstruction system (Redwood data sets).

    Layout (``NNNNNN`` is the scene's frame index, zero-padded to 6 digits)::

        root/
          image/NNNNNN.png        colour, lossless PNG (``color_format="jpg"``: .jpg, quality 95)
          depth/NNNNNN.png        uint16 millimetres, 0 = no measurement
          trajectory.log          Redwood/Open3D .log: per frame a line "k k k+1" (k counts the
                                  exported frames from 0) and 4 rows of the 4x4 camera-to-world
          camera_intrinsic.json   Open3D PinholeCameraIntrinsic JSON of the depth camera:
                                  {"width", "height", "intrinsic_matrix": 9 values column-major}

    The ``.log`` file is what ``open3d.io.write_pinhole_camera_trajectory`` writes (it stores
    ``extrinsic^-1``, the camera-to-world pose, OpenCV camera axes). Colour is registered to depth;
    if its resolution differs, its intrinsics are the depth intrinsics scaled to its size.

    Args:
        scene: the scene to export.
        root: target folder.
        stride: export every ``stride``-th frame.
        overwrite: replace an existing non-empty ``root``.
        progress: show a ``rich`` progress bar.
        color_format: ``"png"`` (lossless) or ``"jpg"`` (as the Redwood data sets ship).

    Returns:
        The target folder.

    Raises:
        InputError: bad arguments or frames the layout cannot represent.
        ExportExistsError: ``root`` is not empty and ``overwrite`` is false.
    """
    idx = _indices(scene, stride)
    ext = _image_ext(color_format)
    name = _safe_name(scene.name)
    depth_out = _DepthCounter("redwood", _MM_PER_M, _UINT16_MAX)
    log: list[str] = []
    with _atomic_dir(root, overwrite) as tmp:
        (tmp / "image").mkdir()
        (tmp / "depth").mkdir()
        calib: _Calibration | None = None
        with _progress(progress, f"redwood: {name}", len(idx)) as advance:
            for k, i in enumerate(idx):
                frame = scene.get_frame(i)
                if calib is None:
                    calib = _Calibration("redwood", frame)
                    calib.require_registered()
                calib.check(frame, i)
                _save_rgb(tmp / "image" / f"{i:06d}.{ext}", frame.rgb)
                _save_uint16(tmp / "depth" / f"{i:06d}.png", depth_out.convert(frame.depth))
                log.append(f"{k} {k} {k + 1}\n")
                log.extend(" ".join(_fmt(v) for v in row) + "\n" for row in frame.camera.pose)
                advance()
        assert calib is not None
        (tmp / "trajectory.log").write_text("".join(log))
        d = calib.depth
        intrinsic = {
            "width": d.width,
            "height": d.height,
            "intrinsic_matrix": [float(v) for v in d.intrinsics.flatten(order="F")],
        }
        (tmp / "camera_intrinsic.json").write_text(json.dumps(intrinsic, indent=4) + "\n")
    depth_out.warn()
    return Path(root)


def export_replica(
    scene: Scene,
    root: str | Path,
    *,
    stride: int = 1,
    overwrite: bool = False,
    progress: bool = False,
    color_format: str = "jpg",
) -> Path:
    """Write ``scene`` as a NICE-SLAM Replica scene folder.

    Layout (``NNNNNN`` is the scene's frame index, zero-padded to 6 digits)::

        root/
          results/frameNNNNNN.jpg   colour, JPEG quality 95 (``color_format="png"``: .png)
          results/depthNNNNNN.png   uint16, 6553.5 units per metre (max 10 m), 0 = no measurement
          traj.txt                  one line per exported frame, in order: the 4x4
                                    camera-to-world, 16 numbers row-major
          cam_params.json           {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}: the
                                    depth camera of the scene (not NICE-SLAM's fixed 1200x680 one)

    Colour is registered to depth (one calibration for both, as in Replica).

    Args:
        scene: the scene to export.
        root: target folder.
        stride: export every ``stride``-th frame.
        overwrite: replace an existing non-empty ``root``.
        progress: show a ``rich`` progress bar.
        color_format: ``"jpg"`` (as NICE-SLAM's renders, lossy) or ``"png"`` (lossless).

    Returns:
        The target folder.

    Raises:
        InputError: bad arguments or frames the layout cannot represent.
        ExportExistsError: ``root`` is not empty and ``overwrite`` is false.
    """
    from uniffield.data.replica import REPLICA_DEPTH_SCALE

    idx = _indices(scene, stride)
    ext = _image_ext(color_format)
    name = _safe_name(scene.name)
    depth_out = _DepthCounter("replica", REPLICA_DEPTH_SCALE, _UINT16_MAX)
    traj: list[str] = []
    with _atomic_dir(root, overwrite) as tmp:
        res = tmp / "results"
        res.mkdir()
        calib: _Calibration | None = None
        with _progress(progress, f"replica: {name}", len(idx)) as advance:
            for i in idx:
                frame = scene.get_frame(i)
                if calib is None:
                    calib = _Calibration("replica", frame)
                    calib.require_registered()
                calib.check(frame, i)
                _save_rgb(res / f"frame{i:06d}.{ext}", frame.rgb)
                _save_uint16(res / f"depth{i:06d}.png", depth_out.convert(frame.depth))
                traj.append(" ".join(_fmt(v) for v in frame.camera.pose.reshape(-1)) + "\n")
                advance()
        assert calib is not None
        (tmp / "traj.txt").write_text("".join(traj))
        d = calib.depth
        cam = {"w": d.width, "h": d.height, "fx": d.fx, "fy": d.fy, "cx": d.cx, "cy": d.cy}
        cam["scale"] = REPLICA_DEPTH_SCALE
        (tmp / "cam_params.json").write_text(json.dumps({"camera": cam}, indent=4) + "\n")
    depth_out.warn()
    return Path(root)


def export_folder(
    scene: Scene,
    root: str | Path,
    *,
    stride: int = 1,
    overwrite: bool = False,
    progress: bool = False,
    color_format: str = "png",
    depth_format: str = "png",
    depth_scale: float = 1000.0,
    pose_format: str = "quaternion",
    pose_convention: str = "opencv",
    pose_type: str = "camera_to_world",
) -> Path:
    """Write ``scene`` in UniFField's documented generic folder layout (``docs/data.md``).

    Layout (``NNNNNN`` is the scene's frame index, zero-padded to 6 digits)::

        root/
          rgb/NNNNNN.png     colour, lossless PNG (``color_format="jpg"``: .jpg, quality 95)
          depth/NNNNNN.png   uint16, ``depth_scale`` units per metre, 0 = no measurement
                             (``depth_format="npy"``: depth/NNNNNN.npy, float32 metres, 0 = none)
          poses.txt          "# ..." header, then per frame "NNNNNN tx ty tz qx qy qz qw"
                             (``pose_format="matrix"``: "NNNNNN" and 16 numbers row-major)
          intrinsics.txt     "# ..." header, then "fx fy cx cy width height" of the depth images
          config.yaml        depth_scale, pose_convention, pose_type

    Args:
        scene: the scene to export.
        root: target folder.
        stride: export every ``stride``-th frame.
        overwrite: replace an existing non-empty ``root``.
        progress: show a ``rich`` progress bar.
        color_format: ``"png"`` or ``"jpg"``.
        depth_format: ``"png"`` (uint16) or ``"npy"`` (float32 metres).
        depth_scale: raw units per metre of the uint16 PNGs (1000: millimetres).
        pose_format: ``"quaternion"`` (translation + Hamilton ``qx qy qz qw``) or ``"matrix"``.
        pose_convention: camera axes of the written poses: ``"opencv"`` (x right, y down,
            z forward) or ``"opengl"`` (x right, y up, z backward; ARKit, Blender).
        pose_type: ``"camera_to_world"`` or ``"world_to_camera"``.

    Returns:
        The target folder.

    Raises:
        InputError: bad arguments or frames the layout cannot represent.
        ExportExistsError: ``root`` is not empty and ``overwrite`` is false.
    """
    idx = _indices(scene, stride)
    cext = _image_ext(color_format)
    dext = _choice("depth_format", depth_format, ("png", "npy"))
    pfmt = _choice("pose_format", pose_format, ("quaternion", "matrix"))
    conv = _choice("pose_convention", pose_convention, ("opencv", "opengl"))
    ptype = _choice("pose_type", pose_type, ("camera_to_world", "world_to_camera"))
    if not (math.isfinite(float(depth_scale)) and float(depth_scale) > 0):
        raise InputError(f"depth_scale must be a positive number, got {depth_scale!r}")
    name = _safe_name(scene.name)
    depth_out = _DepthCounter("folder", float(depth_scale), _UINT16_MAX)
    poses = [f"# {name} (exported by uniffield): {ptype}, {conv} camera axes, metres\n"]
    poses.append(
        "# name tx ty tz qx qy qz qw\n" if pfmt == "quaternion" else "# name m00 m01 ... m33\n"
    )
    with _atomic_dir(root, overwrite) as tmp:
        (tmp / "rgb").mkdir()
        (tmp / "depth").mkdir()
        calib: _Calibration | None = None
        with _progress(progress, f"folder: {name}", len(idx)) as advance:
            for i in idx:
                frame = scene.get_frame(i)
                if calib is None:
                    calib = _Calibration("folder", frame)
                    calib.require_registered()
                calib.check(frame, i)
                stem = f"{i:06d}"
                _save_rgb(tmp / "rgb" / f"{stem}.{cext}", frame.rgb)
                if dext == "npy":
                    d = np.where(frame.valid_depth, frame.depth, 0).astype(np.float32)
                    np.save(tmp / "depth" / f"{stem}.npy", d)
                else:
                    _save_uint16(tmp / "depth" / f"{stem}.png", depth_out.convert(frame.depth))
                pose = _folder_pose(frame.camera.pose, conv, ptype)
                poses.append(f"{stem} {_folder_pose_values(pose, pfmt)}\n")
                advance()
        assert calib is not None
        (tmp / "poses.txt").write_text("".join(poses))
        d = calib.depth
        (tmp / "intrinsics.txt").write_text(
            "# fx fy cx cy width height of depth/ (pixels); rgb/ is registered to depth\n"
            f"{_fmt(d.fx)} {_fmt(d.fy)} {_fmt(d.cx)} {_fmt(d.cy)} {d.width} {d.height}\n"
        )
        (tmp / "config.yaml").write_text(
            f"depth_scale: {_fmt(depth_scale)}  # raw depth PNG units per metre\n"
            f"pose_convention: {conv}  # camera axes of poses.txt: opencv or opengl\n"
            f"pose_type: {ptype}  # camera_to_world or world_to_camera\n"
        )
    depth_out.warn()
    return Path(root)


def _folder_pose(pose: np.ndarray, convention: str, pose_type: str) -> np.ndarray:
    """A camera-to-world OpenCV pose in the folder layout's ``convention`` and ``pose_type``."""
    p = np.asarray(pose, dtype=np.float64)
    if convention == "opengl":
        p = p @ np.diag([1.0, -1.0, -1.0, 1.0])  # flip the camera's y and z axes
    if pose_type == "world_to_camera":
        inv = np.eye(4)
        inv[:3, :3] = p[:3, :3].T
        inv[:3, 3] = -p[:3, :3].T @ p[:3, 3]
        p = inv
    return p


def _folder_pose_values(pose: np.ndarray, pose_format: str) -> str:
    if pose_format == "matrix":
        return " ".join(_fmt(v) for v in pose.reshape(-1))
    quat = rotation_to_quaternion(pose[:3, :3])
    return " ".join(_fmt(v) for v in (*pose[:3, 3], *quat))


#: Layout name -> export function.
LAYOUTS: dict[str, Callable[..., Path]] = {
    "folder": export_folder,
    "redwood": export_redwood,
    "replica": export_replica,
    "scannet": export_scannet,
    "sevenscenes": export_sevenscenes,
    "tum": export_tum,
}


def export_scene(
    scene: Scene,
    root: str | Path,
    layout: str,
    *,
    stride: int = 1,
    overwrite: bool = False,
    progress: bool = False,
    **options: Any,
) -> Path:
    """Export ``scene`` to ``root`` in one of the :data:`LAYOUTS`.

    Args:
        scene: any :class:`~uniffield.data.base.Scene`.
        root: target folder; written atomically (temporary sibling, then :func:`os.replace`).
        layout: ``"scannet"``, ``"sevenscenes"`` (alias ``"7scenes"``), ``"tum"``,
            ``"redwood"``, ``"replica"`` or ``"folder"``.
        stride: export every ``stride``-th frame; names keep the scene's frame index.
        overwrite: replace an existing non-empty ``root``.
        progress: show a ``rich`` progress bar.
        **options: layout-specific keywords (see :func:`export_scannet`, :func:`export_tum`,
            :func:`export_sevenscenes`, :func:`export_redwood`, :func:`export_replica`,
            :func:`export_folder`).

    Returns:
        The target folder.

    Raises:
        InputError: unknown layout or option, or data the layout cannot represent.
        ExportExistsError: ``root`` is not empty and ``overwrite`` is false.
    """
    key = str(layout).strip().lower()
    key = _ALIASES.get(key, key)
    if key not in LAYOUTS:
        raise InputError(
            f"unknown export layout {layout!r}; available: {', '.join(sorted(LAYOUTS))}"
        )
    fn = LAYOUTS[key]
    params = inspect.signature(fn).parameters
    allowed = sorted(p for p in params if params[p].kind is inspect.Parameter.KEYWORD_ONLY)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise InputError(
            f"export layout {key!r}: unknown option(s) {unknown}; available: {', '.join(allowed)}"
        )
    return fn(scene, root, stride=stride, overwrite=overwrite, progress=progress, **options)
