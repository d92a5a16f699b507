"""The shared core of every on-disk reader: a list of per-frame file records, read and checked.

A reader parses its layout into :class:`FrameRecord` objects and one calibration; this module
reads the files, converts units, and checks everything a user's data can get wrong. A bad frame
raises :class:`~uniffield.errors.InputError` naming the file and the reason, so that streaming
(:class:`uniffield.pipeline.FrameStream`) can skip and count it, or stop when strict.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.io import read_depth_png, read_matrix, read_rgb
from uniffield.errors import InputError
from uniffield.types import Camera, Mesh, RGBDFrame, validate_intrinsics

#: Median depths outside this range (metres) are implausible for indoor RGB-D: a unit mistake.
PLAUSIBLE_MEDIAN_DEPTH = (0.1, 15.0)


@dataclass(frozen=True)
class FrameRecord:
    """Where one frame's data lives.

    Args:
        frame_id: the frame's name in messages and outputs.
        color: colour image file.
        depth: 16-bit depth PNG file.
        pose: 4x4 camera-to-world matrix, or a text file holding one.
    """

    frame_id: str
    color: Path
    depth: Path
    pose: np.ndarray | Path


def select(records: Sequence[FrameRecord], stride: int, max_frames: int | None) -> list:
    """Every ``stride``-th record, at most ``max_frames`` of them (config errors named)."""
    if int(stride) < 1:
        raise InputError(f"dataset.stride must be >= 1, got {stride}")
    out = list(records)[:: int(stride)]
    if max_frames is not None:
        if int(max_frames) < 1:
            raise InputError(f"dataset.max_frames must be >= 1 or null, got {max_frames}")
        out = out[: int(max_frames)]
    return out


def check_counts(root: Path, n_color: int, n_depth: int, what: str = "") -> None:
    """Colour and depth streams must have the same number of frames."""
    if n_color != n_depth:
        raise InputError(
            f"{root}: {n_color} colour images but {n_depth} depth images{what}; every frame needs "
            "both (remove the extra files, or use a layout with explicit associations)"
        )


class FileScene(Scene):
    """A scene read from per-frame files.

    Args:
        records: the frames, in order.
        intrinsics: 3x3 depth-camera intrinsics, pixels.
        depth_size: ``(width, height)`` the depth images must have.
        depth_scale: raw depth units per metre.
        name: the scene's name.
        color_intrinsics: 3x3 colour intrinsics when colour is not the depth camera scaled to
            the colour image's size (ScanNet); ``None`` otherwise.
        color_size: ``(width, height)`` the colour images must have; ``None``: any size.
        invalid_depth: raw depth values that mean "no measurement".
        gt_mesh: optional ground-truth mesh file (PLY, OBJ, ...).
    """

    def __init__(
        self,
        records: Sequence[FrameRecord],
        intrinsics: np.ndarray,
        depth_size: tuple[int, int],
        depth_scale: float,
        name: str,
        color_intrinsics: np.ndarray | None = None,
        color_size: tuple[int, int] | None = None,
        invalid_depth: tuple[int, ...] = (0,),
        gt_mesh: str | Path | None = None,
    ) -> None:
        if not records:
            raise InputError(f"{name}: no frames found")
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise InputError(f"dataset.depth_scale must be a positive number, got {depth_scale}")
        w, h = depth_size
        self.intrinsics = validate_intrinsics(intrinsics, w, h, f"{name}: depth intrinsics")
        self.color_intrinsics = color_intrinsics
        if color_intrinsics is not None and color_size is not None:
            self.color_intrinsics = validate_intrinsics(
                color_intrinsics, *color_size, f"{name}: colour intrinsics"
            )
        self.records = list(records)
        self.depth_size = (int(w), int(h))
        self.color_size = color_size
        self.depth_scale = float(depth_scale)
        self.invalid_depth = tuple(invalid_depth)
        self.name = name
        self.gt_mesh_path = Path(gt_mesh).expanduser() if gt_mesh else None
        if self.gt_mesh_path is not None and not self.gt_mesh_path.is_file():
            raise InputError(f"dataset.gt_mesh: {self.gt_mesh_path} not found")
        self._unit_warned = False

    def __len__(self) -> int:
        return len(self.records)

    def get_frame(self, index: int) -> RGBDFrame:
        rec = self.records[index]
        if isinstance(rec.pose, Path):
            pose = read_matrix(rec.pose, (4, 4))
            pose_src = str(rec.pose)
        else:
            pose = np.asarray(rec.pose, dtype=np.float64)
            pose_src = f"{rec.frame_id} pose"
        depth = read_depth_png(rec.depth, self.depth_scale, self.invalid_depth)
        h, w = depth.shape
        if (w, h) != self.depth_size:
            raise InputError(
                f"{rec.depth}: depth image is {w}x{h}, expected {self.depth_size[0]}x"
                f"{self.depth_size[1]} like the calibration"
            )
        valid = depth > 0
        if not valid.any():
            raise InputError(f"{rec.depth}: no valid depth pixel (all zero)")
        self._check_unit(rec.depth, float(np.median(depth[valid])))
        rgb = read_rgb(rec.color)
        if self.color_size is not None and (rgb.shape[1], rgb.shape[0]) != tuple(self.color_size):
            raise InputError(
                f"{rec.color}: colour image is {rgb.shape[1]}x{rgb.shape[0]}, expected "
                f"{self.color_size[0]}x{self.color_size[1]}"
            )
        try:
            camera = Camera(self.intrinsics, w, h, pose)
        except InputError as e:
            raise InputError(f"{pose_src}: {e}") from None
        return RGBDFrame(
            rgb=rgb,
            depth=depth,
            camera=camera,
            frame_id=rec.frame_id,
            color_intrinsics=self.color_intrinsics,
        )

    def _check_unit(self, path: Path, median: float) -> None:
        lo, hi = PLAUSIBLE_MEDIAN_DEPTH
        if self._unit_warned or lo <= median <= hi:
            return
        self._unit_warned = True
        warnings.warn(
            f"{path}: median depth is {median:.4g} m, implausible for an indoor RGB-D scan; is "
            f"dataset.depth_scale={self.depth_scale:g} right (raw units per metre: 1000 for "
            "millimetres, 5000 for TUM, 6553.5 for Replica)?",
            stacklevel=3,
        )

    def gt_mesh(self) -> Mesh | None:
        if self.gt_mesh_path is None:
            return None
        from uniffield.geometry.mesh import read_mesh

        return read_mesh(self.gt_mesh_path)
