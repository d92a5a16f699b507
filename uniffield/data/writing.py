"""What every real-data writer shares: the atomic target folder, the frame loop, the file formats.

Each layout's writer lives in the module of its reader (``export_scannet`` in
:mod:`uniffield.data.scannet`, ``export_tum`` in :mod:`uniffield.data.tum`, ...), and
:func:`uniffield.data.export.export_scene` dispatches between them. A writer is made of these
pieces::

    idx = frame_indices(scene, stride)  # first: the stride check, then the layout's options
    job = FrameExport("sevenscenes", scene, idx, MM_PER_M)
    with atomic_dir(root, overwrite) as tmp:  # a hidden sibling, moved into place at the end
        for i, frame in job.frames(progress):  # each checked against the first's calibration
            save_rgb(tmp / f"frame-{i:06d}.color.png", frame.rgb)
            save_uint16(tmp / f"frame-{i:06d}.depth.png", job.raw_depth(frame))
        write_matrix(tmp / "camera-intrinsics.txt", job.calibration.depth.intrinsics)
    job.finish()  # one warning about depths out of the layout's range

The primitives the readers share are in :mod:`uniffield.data.io`; this module imports no
format module.
"""

from __future__ import annotations

import os
import re
import shutil
import uuid
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from uniffield.data.base import Scene
from uniffield.errors import InputError
from uniffield.types import RGBDFrame

#: Raw depth units per metre of the millimetre layouts.
MM_PER_M = 1000.0
#: Largest value of a uint16 image.
UINT16_MAX = 65535


class ExportExistsError(InputError, FileExistsError):
    """The export target exists, is not empty, and ``overwrite`` was not given."""


# --------------------------------------------------------------------------------------------
# Conversions and small writers
# --------------------------------------------------------------------------------------------


def depth_to_uint16(
    depth: np.ndarray, scale: float, max_raw: int = UINT16_MAX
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


def fmt(x: float) -> str:
    """Shortest text that reads back as exactly ``x`` (``-inf`` for minus infinity)."""
    return repr(float(x))


def fmt_values(values: Iterable[float]) -> str:
    """Numbers separated by single spaces, each written by :func:`fmt`."""
    return " ".join(fmt(v) for v in values)


def write_matrix(path: Path, m: np.ndarray, sci: bool = False) -> None:
    """Write a matrix one row per line; ``sci`` uses numpy's ``%.18e`` (as 7-Scenes' files)."""
    cell: Callable[[float], str] = (lambda x: f"{float(x):.18e}") if sci else fmt
    path.write_text("".join(" ".join(cell(v) for v in row) + "\n" for row in np.asarray(m)))


def save_rgb(path: Path, rgb: np.ndarray, size: tuple[int, int] | None = None) -> None:
    """Save 8-bit colour, resized (bicubic) to ``size`` if given; JPEG files at quality 95."""
    from PIL import Image

    im = Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8))
    if size is not None and im.size != tuple(size):
        im = im.resize(tuple(size), Image.Resampling.BICUBIC)
    if path.suffix.lower() in (".jpg", ".jpeg"):
        im.save(path, quality=95)
    else:
        im.save(path)


def save_uint16(path: Path, raw: np.ndarray) -> None:
    """Save a 16-bit single-channel PNG."""
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(raw, dtype=np.uint16)).save(path)


def safe_name(name: str) -> str:
    """``name`` as a file name: runs of characters other than ``A-Za-z0-9._-`` become ``_``."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip("._")
    return s or "scene"


def image_format(color_format: str) -> str:
    """A colour format name normalised: lower case, no dot, ``"jpeg"`` is ``"jpg"``."""
    ext = str(color_format).lower().lstrip(".")
    return "jpg" if ext == "jpeg" else ext


def image_ext(color_format: str, allowed: tuple[str, ...] = ("png", "jpg")) -> str:
    """:func:`image_format` of ``color_format``, checked to be ``allowed``."""
    ext = image_format(color_format)
    if ext not in allowed:
        raise InputError(f"color_format must be one of {list(allowed)}, got {color_format!r}")
    return ext


# --------------------------------------------------------------------------------------------
# Frame selection, calibration, progress: one export's frame loop
# --------------------------------------------------------------------------------------------


def frame_indices(scene: Scene, stride: int) -> list[int]:
    """The scene frame indices an export with ``stride`` writes (checked: at least one)."""
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
        raise InputError(f"stride must be an integer >= 1, got {stride!r}")
    n = len(scene)
    if n == 0:
        raise InputError(f"scene {scene.name!r} has no frames; nothing to export")
    return list(range(0, n, int(stride)))


class Calibration:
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
def progress_bar(enabled: bool, description: str, total: int) -> Iterator[Callable[[], None]]:
    """Yield an ``advance()`` callback; shows a ``rich`` progress bar when ``enabled``."""
    if not enabled:
        yield lambda: None
        return
    from rich.progress import Progress

    with Progress(transient=False) as bar:
        task = bar.add_task(description, total=total)
        yield lambda: bar.advance(task)


class FrameExport:
    """The frame loop of one export: frames read and checked against one calibration, depth
    converted to the layout's uint16 units and out-of-range values counted.

    Args:
        layout: the layout's name, in messages.
        scene: the scene to export.
        indices: its frames to write (:func:`frame_indices`).
        depth_scale: raw depth units per metre of the layout.
        max_raw: largest raw depth the layout can hold; larger depths are written as 0.
        registered: the layout has one intrinsics file, so colour must be the depth camera scaled
            (:meth:`Calibration.require_registered`).
        title: the progress bar's label (default ``layout``).
    """

    def __init__(
        self,
        layout: str,
        scene: Scene,
        indices: Sequence[int],
        depth_scale: float,
        max_raw: int = UINT16_MAX,
        *,
        registered: bool = True,
        title: str | None = None,
    ) -> None:
        self.layout, self.scene, self.indices = layout, scene, list(indices)
        self.depth_scale, self.max_raw, self.registered = depth_scale, max_raw, registered
        self.title = title or layout
        self.name = safe_name(scene.name)
        self.over_pixels = 0
        self.over_frames = 0
        self._calib: Calibration | None = None

    def frames(self, progress: bool) -> Iterator[tuple[int, RGBDFrame]]:
        """Yield ``(scene index, frame)`` of each frame to write, each checked against the first
        frame's calibration; advances a ``rich`` progress bar (when ``progress``)."""
        description = f"{self.title}: {self.name}"
        with progress_bar(progress, description, len(self.indices)) as advance:
            for i in self.indices:
                frame = self.scene.get_frame(i)
                if self._calib is None:
                    self._calib = Calibration(self.layout, frame)
                    if self.registered:
                        self._calib.require_registered()
                self._calib.check(frame, i)
                yield i, frame
                advance()

    @property
    def calibration(self) -> Calibration:
        """The calibration of the frames written (after :meth:`frames`)."""
        assert self._calib is not None
        return self._calib

    def raw_depth(self, frame: RGBDFrame) -> np.ndarray:
        """The frame's depth in the layout's uint16 units (0 = none); counts those out of range."""
        raw, n = depth_to_uint16(frame.depth, self.depth_scale, self.max_raw)
        if n:
            self.over_pixels += n
            self.over_frames += 1
        return raw

    def finish(self) -> None:
        """Warn once (at the writer's caller) if depths were out of the layout's range."""
        if self.over_pixels:
            warnings.warn(
                f"{self.layout} export: {self.over_pixels} depth values in {self.over_frames} "
                f"frame(s) exceed the layout's range (max {self.max_raw / self.depth_scale:.4g} "
                "m) and were written as 0 (no measurement)",
                UserWarning,
                stacklevel=3,
            )


# --------------------------------------------------------------------------------------------
# The atomic target folder
# --------------------------------------------------------------------------------------------


def check_target(root: Path, overwrite: bool) -> None:
    """Refuse an existing non-empty ``root`` (or a file) unless ``overwrite``."""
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
def atomic_dir(root: str | Path, overwrite: bool) -> Iterator[Path]:
    """Yield a temporary sibling of ``root``; move it to ``root`` when the block succeeds.

    On any exception (including ``KeyboardInterrupt``) the temporary folder is removed and
    ``root`` is left as it was. With ``overwrite`` an existing target is moved aside first and
    deleted only once the new folder is in place.
    """
    target = Path(root).expanduser().absolute()
    check_target(target, overwrite)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.{uuid.uuid4().hex[:12]}.partial"
    tmp.mkdir()  # not mkdtemp: the folder gets the usual permissions, not 0700
    try:
        yield tmp
        check_target(target, overwrite)  # something may have appeared meanwhile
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
