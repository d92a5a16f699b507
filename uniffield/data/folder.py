"""Reader and writer of UniFField's generic folder layout: the simplest one to write yourself.

Layout (documented for users in ``docs/data.md``)::

    my_scan/
      rgb/<name>.png|.jpg     colour, 8 bit
      depth/<name>.png        uint16, depth_scale units per metre (default 1000: millimetres)
        or depth/<name>.npy   float32 metres (0 or NaN = no measurement)
      poses.txt               per frame "<name> tx ty tz qx qy qz qw" (or 12 / 16 numbers)
      intrinsics.txt          "fx fy cx cy width height" of the depth images
      config.yaml             optional: depth_scale, pose_convention, pose_type

Frames are the lines of ``poses.txt``, in that order; their images are found by ``<name>``.
:class:`Folder` reads the layout, :func:`export_folder` writes any scene in it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.files import (
    FileScene,
    FrameRecord,
    check_image_size,
    first_readable_size,
    refuse_scene,
    require_root,
    select,
)
from uniffield.data.writing import (
    FrameExport,
    atomic_dir,
    fmt,
    fmt_values,
    frame_indices,
    image_ext,
    save_rgb,
    save_uint16,
)
from uniffield.errors import InputError
from uniffield.geometry.transforms import quaternion_to_rotation, rotation_to_quaternion
from uniffield.types import RGBDFrame, validate_pose

#: Defaults of the keys ``config.yaml`` (and the dataset config) may set.
FOLDER_DEFAULTS: dict[str, Any] = {
    "depth_scale": 1000.0,
    "pose_convention": "opencv",
    "pose_type": "camera_to_world",
}
POSE_CONVENTIONS = ("opencv", "opengl")
POSE_TYPES = ("camera_to_world", "world_to_camera")
#: OpenGL camera axes (x right, y up, z backward) to OpenCV's (x right, y down, z forward).
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
COLOR_EXTS = (".png", ".jpg", ".jpeg")
DEPTH_EXTS = (".png", ".npy")
_POSE_COUNTS = {7: "tx ty tz qx qy qz qw", 12: "3x4 row-major", 16: "4x4 row-major"}
_NAME_EXTS = (*COLOR_EXTS, ".npy")


# --------------------------------------------------------------------------------------------
# Parsing the folder layout
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseLine:
    """One line of ``poses.txt``: the frame name, its camera-to-world OpenCV pose, the line."""

    name: str
    pose: np.ndarray
    line: int


def _frame_name(token: str) -> str:
    """The frame name of a ``poses.txt`` token (a file extension, if written, is dropped)."""
    for ext in _NAME_EXTS:
        if token.lower().endswith(ext) and len(token) > len(ext):
            return token[: -len(ext)]
    return token


def pose_matrix(values: Sequence[float], where: str) -> np.ndarray:
    """7 (translation + quaternion), 12 (3x4) or 16 (4x4) numbers as a 4x4 matrix."""
    v = np.asarray(values, dtype=np.float64)
    m = np.eye(4)
    if v.size == 7:
        try:
            m[:3, :3] = quaternion_to_rotation(v[3:])
        except InputError as e:
            raise InputError(f"{where}: {e}") from None
        m[:3, 3] = v[:3]
    elif v.size == 12:
        m[:3] = v.reshape(3, 4)
    else:
        m = v.reshape(4, 4).copy()
    return m


def to_camera_to_world(m: np.ndarray, convention: str, pose_type: str, where: str) -> np.ndarray:
    """A pose in the layout's convention and type as camera-to-world with OpenCV camera axes."""
    if pose_type == "world_to_camera":
        try:
            m = np.linalg.inv(m)
        except np.linalg.LinAlgError:
            raise InputError(f"{where}: world-to-camera matrix is singular") from None
    if convention == "opengl":
        m = m @ OPENGL_TO_OPENCV
    return m


def parse_poses(path: Path, convention: str, pose_type: str) -> list[PoseLine]:
    """Read ``poses.txt``: ``<name>`` then 7, 12 or 16 numbers per line; ``#`` starts a comment.

    Raises:
        InputError: naming the file and line for a wrong number of values, a non-number, a
            zero quaternion, a singular world-to-camera matrix or a repeated name.
    """
    if not path.is_file():
        raise InputError(
            f"{path}: poses.txt not found; the folder layout needs one line "
            "'<name> tx ty tz qx qy qz qw' per frame (docs/data.md)"
        )
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    out: list[PoseLine] = []
    seen: dict[str, int] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        parts = raw.strip().split()
        if not parts or parts[0].startswith("#"):
            continue
        where = f"{path}:{lineno}"
        name, vals = _frame_name(parts[0]), parts[1:]
        if len(vals) not in _POSE_COUNTS:
            forms = ", ".join(f"{n} ({d})" for n, d in _POSE_COUNTS.items())
            raise InputError(f"{where}: expected '<name>' then {forms} numbers, got {len(vals)}")
        try:
            numbers = [float(x) for x in vals]
        except ValueError as e:
            raise InputError(f"{where}: not a number ({e})") from None
        if name in seen:
            raise InputError(f"{where}: frame {name!r} is already listed on line {seen[name]}")
        seen[name] = lineno
        m = to_camera_to_world(pose_matrix(numbers, where), convention, pose_type, where)
        out.append(PoseLine(name, m, lineno))
    if not out:
        raise InputError(f"{path}: no poses (one line '<name> tx ty tz qx qy qz qw' per frame)")
    return out


def parse_intrinsics(path: Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Read ``intrinsics.txt``: ``fx fy cx cy [width height]`` or a 3x3 matrix (9 numbers).

    Returns:
        The 3x3 matrix and ``(width, height)`` when the file gives it, else ``None``.
    """
    if not path.is_file():
        raise InputError(
            f"{path}: intrinsics.txt not found; write one line 'fx fy cx cy width height' "
            "(pixels, of the depth images)"
        )
    try:
        lines = [ln.split("#", 1)[0] for ln in path.read_text().splitlines()]
        values = [float(v) for v in " ".join(lines).split()]
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{path}: cannot read intrinsics ({e})") from None
    if len(values) == 9:
        return np.asarray(values).reshape(3, 3), None
    if len(values) not in (4, 6):
        raise InputError(
            f"{path}: expected 'fx fy cx cy width height' (6 numbers), 'fx fy cx cy' (4) or a "
            f"3x3 matrix (9), got {len(values)} numbers"
        )
    fx, fy, cx, cy = values[:4]
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if len(values) == 4:
        return k, None
    w, h = values[4:]
    if w != int(w) or h != int(h) or w < 1 or h < 1:
        raise InputError(f"{path}: width and height must be positive integers, got {w} {h}")
    return k, (int(w), int(h))


def read_config(path: Path) -> dict[str, Any]:
    """The keys of an optional ``config.yaml`` (unknown keys are an error: typos)."""
    if not path.is_file():
        return {}
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise InputError(f"{path}: cannot read YAML ({e})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected 'key: value' lines, got {type(data).__name__}")
    unknown = sorted(set(map(str, data)) - set(FOLDER_DEFAULTS))
    if unknown:
        raise InputError(f"{path}: unknown key(s) {unknown}; allowed: {sorted(FOLDER_DEFAULTS)}")
    return data


def _setting(key: str, given: Any, config: dict[str, Any], config_path: Path) -> Any:
    """A dataset key: its given value, else ``config.yaml``'s, else the default; checked."""
    value = given if given is not None else config.get(key, FOLDER_DEFAULTS[key])
    src = f"dataset.{key}" if given is not None else f"{config_path}: {key}"
    if key == "depth_scale":
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise InputError(f"{src} must be a positive number, got {value!r}") from None
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"{src} must be a positive number, got {value!r}")
        return v
    return _choice(src, value, POSE_CONVENTIONS if key == "pose_convention" else POSE_TYPES)


def _choice(key: str, value: str, allowed: tuple[str, ...]) -> str:
    """``value`` in lower case without surrounding blanks, checked to be one of ``allowed``."""
    v = str(value).strip().lower()
    if v not in allowed:
        raise InputError(f"{key} must be one of {list(allowed)}, got {value!r}")
    return v


def _find(folder: Path, name: str, exts: tuple[str, ...]) -> Path:
    """``folder/name.<ext>`` for the first existing extension, else the first candidate."""
    for ext in exts:
        p = folder / f"{name}{ext}"
        if p.is_file():
            return p
    return folder / f"{name}{exts[0]}"


# --------------------------------------------------------------------------------------------
# The reader
# --------------------------------------------------------------------------------------------


class Folder(FileScene):
    """A scan in UniFField's generic folder layout (see ``docs/data.md``).

    Args:
        root: the folder holding ``rgb/``, ``depth/``, ``poses.txt``, ``intrinsics.txt`` and
            optionally ``config.yaml``.
        scene: must be ``None`` (the folder holds one sequence).
        stride: use every ``stride``-th frame (of the ``poses.txt`` lines).
        max_frames: stop after this many frames (``None``: all).
        depth_scale: raw units per metre of the uint16 depth PNGs (and integer ``.npy``);
            ``None``: ``config.yaml``'s, else 1000 (millimetres).
        pose_convention: camera axes of ``poses.txt``: ``opencv`` (x right, y down, z forward)
            or ``opengl`` (x right, y up, z backward: ARKit, Blender, NeRF); ``None``:
            ``config.yaml``'s, else ``opencv``.
        pose_type: ``camera_to_world`` or ``world_to_camera``; ``None``: ``config.yaml``'s, else
            ``camera_to_world``.
        gt_mesh: optional ground-truth mesh file.
    """

    def __init__(
        self,
        root: str | Path | None,
        scene: Any = None,
        stride: int = 1,
        max_frames: int | None = None,
        depth_scale: float | None = None,
        pose_convention: str | None = None,
        pose_type: str | None = None,
        gt_mesh: str | None = None,
    ) -> None:
        self.root = require_root(root, "folder", "a folder with rgb/, depth/ and poses.txt")
        refuse_scene(scene, "folder-layout", self.root)
        cfg_path = self.root / "config.yaml"
        cfg = read_config(cfg_path)
        scale = _setting("depth_scale", depth_scale, cfg, cfg_path)
        self.pose_convention = _setting("pose_convention", pose_convention, cfg, cfg_path)
        self.pose_type = _setting("pose_type", pose_type, cfg, cfg_path)
        self.poses_path = self.root / "poses.txt"
        lines = parse_poses(self.poses_path, self.pose_convention, self.pose_type)
        chosen = select(lines, stride, max_frames)
        self.lines = {p.name: p.line for p in chosen}
        records = [self._record(p) for p in chosen]
        k, size = parse_intrinsics(self.root / "intrinsics.txt")
        depths = [r.depth for r in records]
        if size is None:
            size = first_readable_size(depths, "depth")
        else:
            check_image_size(depths, size, f"{self.root / 'intrinsics.txt'}")
        super().__init__(records, k, size, scale, name=self.root.name, gt_mesh=gt_mesh)

    def _record(self, p: PoseLine) -> FrameRecord:
        color = _find(self.root / "rgb", p.name, COLOR_EXTS)
        depth = _find(self.root / "depth", p.name, DEPTH_EXTS)
        return FrameRecord(p.name, color, depth, p.pose)

    def get_frame(self, index: int) -> RGBDFrame:
        rec = self.records[index]
        where = f"{self.poses_path}:{self.lines[rec.frame_id]} (frame {rec.frame_id!r})"
        if not rec.depth.is_file():
            raise InputError(
                f"{rec.depth.with_suffix('')}.png|.npy: depth not found for frame "
                f"{rec.frame_id!r} listed in {where}"
            )
        if not rec.color.is_file():
            raise InputError(
                f"{rec.color.with_suffix('')}.png|.jpg: colour image not found for frame "
                f"{rec.frame_id!r} listed in {where}"
            )
        validate_pose(rec.pose, where)
        return super().get_frame(index)


# --------------------------------------------------------------------------------------------
# The writer
# --------------------------------------------------------------------------------------------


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
    idx = frame_indices(scene, stride)
    cext = image_ext(color_format)
    dext = _choice("depth_format", depth_format, ("png", "npy"))
    pfmt = _choice("pose_format", pose_format, ("quaternion", "matrix"))
    conv = _choice("pose_convention", pose_convention, POSE_CONVENTIONS)
    ptype = _choice("pose_type", pose_type, POSE_TYPES)
    if not (math.isfinite(float(depth_scale)) and float(depth_scale) > 0):
        raise InputError(f"depth_scale must be a positive number, got {depth_scale!r}")
    job = FrameExport("folder", scene, idx, float(depth_scale))
    poses = [f"# {job.name} (exported by uniffield): {ptype}, {conv} camera axes, metres\n"]
    poses.append(
        "# name tx ty tz qx qy qz qw\n" if pfmt == "quaternion" else "# name m00 m01 ... m33\n"
    )
    with atomic_dir(root, overwrite) as tmp:
        (tmp / "rgb").mkdir()
        (tmp / "depth").mkdir()
        for i, frame in job.frames(progress):
            stem = f"{i:06d}"
            save_rgb(tmp / "rgb" / f"{stem}.{cext}", frame.rgb)
            if dext == "npy":
                metres = np.where(frame.valid_depth, frame.depth, 0).astype(np.float32)
                np.save(tmp / "depth" / f"{stem}.npy", metres)
            else:
                save_uint16(tmp / "depth" / f"{stem}.png", job.raw_depth(frame))
            pose = _folder_pose(frame.camera.pose, conv, ptype)
            poses.append(f"{stem} {_folder_pose_values(pose, pfmt)}\n")
        (tmp / "poses.txt").write_text("".join(poses))
        d = job.calibration.depth
        (tmp / "intrinsics.txt").write_text(
            "# fx fy cx cy width height of depth/ (pixels); rgb/ is registered to depth\n"
            f"{fmt_values((d.fx, d.fy, d.cx, d.cy))} {d.width} {d.height}\n"
        )
        (tmp / "config.yaml").write_text(
            f"depth_scale: {fmt(depth_scale)}  # raw depth PNG units per metre\n"
            f"pose_convention: {conv}  # camera axes of poses.txt: opencv or opengl\n"
            f"pose_type: {ptype}  # camera_to_world or world_to_camera\n"
        )
    job.finish()
    return Path(root)


def _folder_pose(pose: np.ndarray, convention: str, pose_type: str) -> np.ndarray:
    """A camera-to-world OpenCV pose in the folder layout's ``convention`` and ``pose_type``."""
    p = np.asarray(pose, dtype=np.float64)
    if convention == "opengl":
        p = p @ OPENGL_TO_OPENCV  # flip the camera's y and z axes (the matrix is its own inverse)
    if pose_type == "world_to_camera":
        inv = np.eye(4)
        inv[:3, :3] = p[:3, :3].T
        inv[:3, 3] = -p[:3, :3].T @ p[:3, 3]
        p = inv
    return p


def _folder_pose_values(pose: np.ndarray, pose_format: str) -> str:
    if pose_format == "matrix":
        return fmt_values(pose.reshape(-1))
    quat = rotation_to_quaternion(pose[:3, :3])
    return fmt_values((*pose[:3, 3], *quat))
