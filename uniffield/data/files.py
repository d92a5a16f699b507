"""The shared core of every on-disk reader: a list of per-frame file records, read and checked.

A reader parses its layout into :class:`FrameRecord` objects and one calibration; this module
reads the files, converts units, and checks everything a user's data can get wrong. A bad frame
raises :class:`~uniffield.errors.InputError` naming the file and the reason, so that streaming
(:class:`uniffield.pipeline.FrameStream`) can skip and count it, or stop when strict.
"""

from __future__ import annotations

import logging
import re
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.io import image_size, read_depth, read_matrix, read_rgb
from uniffield.errors import InputError
from uniffield.types import Camera, Mesh, RGBDFrame, validate_intrinsics

logger = logging.getLogger(__name__)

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


# --------------------------------------------------------------------------------------------
# Finding the data: roots, sequences inside them, file names
# --------------------------------------------------------------------------------------------


def require_root(root: str | Path | None, reader: str, what: str) -> Path:
    """``root`` as a folder path, or an :class:`InputError` saying what the reader needs.

    Args:
        root: the ``dataset.root`` value.
        reader: the reader's name for messages ("Redwood").
        what: what the folder should hold, for messages.
    """
    if root is None or str(root).strip() == "":
        raise InputError(f"dataset.root: the {reader} reader needs {what}; set dataset.root=PATH")
    p = Path(root).expanduser()
    if not p.is_dir():
        raise InputError(f"dataset.root: {p} is not a folder (the {reader} reader needs {what})")
    return p


def refuse_scene(scene: Any, reader: str, root: Path) -> None:
    """Layouts that hold one sequence accept only ``scene: null``."""
    if scene is not None:
        raise InputError(
            f"dataset.scene={scene!r}: a {reader} folder ({root}) holds one sequence, so "
            "dataset.scene does not apply; leave it null and point dataset.root at the sequence"
        )


def pick_folder(
    root: Path, names: Sequence[str], scene: int | str | None, what: str, where: str = ""
) -> Path:
    """Choose one of the sub-folders ``names`` of ``root`` by index or by name.

    Args:
        root: the folder holding them.
        names: candidate folder names, sorted.
        scene: an index into ``names`` (int or digit string), a folder name, or ``None`` (0).
        what: what the folders are, for messages ("scenes", "sequences").
        where: appended to messages (e.g. " in split val").

    Raises:
        InputError: when the name is not among ``names`` or the index is out of range.
    """
    if not names:
        raise InputError(f"dataset.root: {root} holds no {what}{where}")
    if scene is None:
        scene = 0
    if isinstance(scene, str) and not scene.strip().isdigit():
        if scene not in names:
            shown = list(names[:10]) + (["..."] if len(names) > 10 else [])
            raise InputError(f"dataset.scene: no {scene!r} in {root}{where}; have {shown}")
        return root / scene
    i = int(scene)
    if not 0 <= i < len(names):
        raise InputError(
            f"dataset.scene={i} out of range: {root} has {len(names)} {what}{where} "
            f"(indices 0..{len(names) - 1}: {list(names[:10])})"
        )
    return root / names[i]


def choose_sequence(
    root: Path,
    scene: int | str | None,
    split: str | None,
    is_sequence: Callable[[Path], bool],
    what: str,
    in_split: Callable[[Path, str], set[str]] | None = None,
    neither: str = "",
) -> Path:
    """Resolve ``root`` (one sequence, or a folder of them) with ``scene`` / ``split``.

    Args:
        root: ``dataset.root``, an existing folder.
        scene: index into the (split's) sorted sequences, a folder name, or ``None`` (the first).
        split: a split name, or ``None`` for all sequences.
        is_sequence: whether a folder is one sequence of the layout.
        what: what a sequence is called, for messages ("7-Scenes sequences").
        in_split: the folder names a split lists (``None``: the layout has no splits).
        neither: the message when ``root`` is neither a sequence nor holds any.

    Raises:
        InputError: ``scene`` / ``split`` given for a sequence folder, an unknown split, or a
            sequence that cannot be found.
    """
    if is_sequence(root):
        if scene not in (None, 0, "0") or split is not None:
            raise InputError(
                f"dataset.root: {root} is one sequence folder, so dataset.scene and "
                "dataset.split do not apply; leave them null"
            )
        return root
    names = sorted(p.name for p in root.iterdir() if p.is_dir() and is_sequence(p))
    if not names and neither:
        raise InputError(f"dataset.root: {root} is neither {neither}")
    where = ""
    if split is not None:
        if in_split is None:
            raise InputError(f"dataset.split={split!r}: this layout has no splits; leave it null")
        wanted = in_split(root, split)
        names = [n for n in names if n in wanted]
        where = f" in split {split}"
    return pick_folder(root, names, scene, what, where)


def natural_key(name: str) -> tuple:
    """Sort key comparing runs of digits as numbers (``"img2" < "img10"``)."""
    return tuple(
        (0, int(part), "") if part.isdigit() else (1, 0, part)
        for part in re.split(r"(\d+)", name)
        if part
    )


def resolve_in_root(path: str | Path, root: Path) -> Path:
    """A user-given path: absolute, relative to the working folder, or else relative to ``root``."""
    p = Path(path).expanduser()
    if p.is_absolute() or p.exists():
        return p
    return root / p


def first_readable_size(paths: Sequence[Path], what: str) -> tuple[int, int]:
    """``(width, height)`` of the first readable image among ``paths`` (broken ones skipped)."""
    errors = []
    for p in list(paths)[:20]:
        try:
            return image_size(p)
        except InputError as e:
            errors.append(str(e))
    raise InputError(f"no readable {what} image among the first frames: {'; '.join(errors[:3])}")


def check_image_size(paths: Sequence[Path], expected: tuple[int, int], hint: str) -> None:
    """The first readable depth image among ``paths`` must be ``expected`` ``(width, height)``.

    Raises:
        InputError: naming the file, both sizes and ``hint`` (where the calibration came from).
    """
    for p in list(paths)[:20]:
        try:
            size = image_size(p)
        except InputError:
            continue
        if size != tuple(expected):
            raise InputError(
                f"{p}: depth image is {size[0]}x{size[1]} but the calibration is "
                f"{expected[0]}x{expected[1]} ({hint})"
            )
        return


# --------------------------------------------------------------------------------------------
# Calibration: explicit keys, files searched in order, documented defaults
# --------------------------------------------------------------------------------------------


def explicit_pinhole(values: dict[str, float | None]) -> np.ndarray | None:
    """The 3x3 matrix of explicit ``fx``, ``fy``, ``cx``, ``cy`` dataset keys, or ``None``.

    Args:
        values: ``{"fx": ..., "fy": ..., "cx": ..., "cy": ...}``, ``None`` where not given.

    Raises:
        InputError: when only some of the four are given (the message names the missing ones),
            or one is not a positive / finite number.
    """
    names = ("fx", "fy", "cx", "cy")
    given = [n for n in names if values.get(n) is not None]
    if not given:
        return None
    missing = [n for n in names if n not in given]
    if missing:
        raise InputError(
            f"dataset.fx, fy, cx, cy: give all four (pixels) or none; missing "
            f"{', '.join(f'dataset.{n}' for n in missing)}"
        )
    try:
        fx, fy, cx, cy = (float(values[n]) for n in names)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(
            f"dataset.fx, fy, cx, cy must be numbers, got {[values[n] for n in names]}"
        ) from None
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise InputError(f"dataset.fx, fy must be positive and cx, cy finite, got {fx, fy, cx, cy}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def unique_paths(paths: Sequence[Path]) -> list[Path]:
    """``paths`` without repeats (compared resolved), in order."""
    out: list[Path] = []
    seen: set[Path] = set()
    for p in paths:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            out.append(p)
    return out


def find_calibration(
    candidates: Sequence[Path],
    *,
    reader: str,
    what: str,
    default: str,
    hint: str,
    strict: bool,
    needed: bool = True,
) -> Path | None:
    """The first existing file among ``candidates``; when none exists, warn or (strict) raise.

    The file used is logged (``logger.info``). Without one the reader falls back on a documented
    default calibration: a :class:`UserWarning` names every path searched and the values used,
    or, with ``strict``, an :class:`InputError` names the paths searched.

    Args:
        candidates: the files to try, in order (repeats are dropped).
        reader: the reader's name, for messages ("7-Scenes").
        what: the file's name, for messages ("camera-intrinsics.txt").
        default: the default and its values, for messages ("7-Scenes Kinect calibration (fx=585
            fy=585 cx=320 cy=240)").
        hint: how to give the calibration instead ("set dataset.fx, fy, cx, cy").
        strict: ``dataset.strict``: a missing calibration is an error instead of a warning.
        needed: ``False`` when dataset keys already give the whole calibration: a missing file
            is then neither warned about nor an error.

    Returns:
        The file, or ``None`` when the caller should use its default.
    """
    paths = unique_paths(candidates)
    for p in paths:
        if p.is_file():
            logger.info("%s: %s read from %s", reader, what, p)
            return p
    if not needed:
        return None
    searched = ", ".join(str(p) for p in paths)
    if strict:
        raise InputError(
            f"{reader}: no {what} file found (searched {searched}) and dataset.strict=true; "
            f"{hint}, or set dataset.strict=false to use the default {default}"
        )
    warnings.warn(
        f"{reader}: no {what} file found (searched {searched}); using the default {default}. "
        f"If that is not your camera, {hint} (dataset.strict=true makes this an error)",
        UserWarning,
        stacklevel=4,
    )
    return None


# --------------------------------------------------------------------------------------------
# Reading frames
# --------------------------------------------------------------------------------------------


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
        depth = read_depth(rec.depth, self.depth_scale, self.invalid_depth)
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
