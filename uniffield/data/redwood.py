"""Reader and writer of the layout of Open3D's reconstruction system (Redwood data sets).

Layout::

    scan/
      image/000000.jpg        colour (``image/``, ``rgb/`` or ``color/``; .jpg or .png)
      depth/000000.png        uint16 millimetres, 0 = no measurement
      trajectory.log          Redwood/Open3D .log: per frame "i j k" and a 4x4 camera-to-world
      camera_intrinsic.json   optional Open3D PinholeCameraIntrinsic JSON

Images are sorted numerically by the digits in their names and paired with the ``.log`` blocks by
position, as Open3D's reconstruction system does. :class:`Redwood` reads the layout,
:func:`export_redwood` writes any scene in it.
"""

from __future__ import annotations

import json
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.files import (
    FileScene,
    FrameRecord,
    check_image_size,
    find_calibration,
    natural_key,
    refuse_scene,
    require_root,
    resolve_in_root,
    select,
)
from uniffield.data.writing import (
    MM_PER_M,
    FrameExport,
    atomic_dir,
    fmt_values,
    frame_indices,
    image_ext,
    save_rgb,
    save_uint16,
)
from uniffield.errors import InputError

logger = logging.getLogger(__name__)

#: Open3D's ``PinholeCameraIntrinsicParameters.PrimeSenseDefault``: 640x480, 525/525/319.5/239.5.
PRIMESENSE_DEFAULT = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
PRIMESENSE_SIZE = (640, 480)
#: Colour folder names, in the order Open3D's reconstruction system looks for them.
COLOR_FOLDERS = ("image", "rgb", "color")
COLOR_EXTS = (".jpg", ".jpeg", ".png")
INTRINSIC_FILE = "camera_intrinsic.json"
PRIMESENSE_TEXT = "Open3D PrimeSense calibration (640x480, fx=525 fy=525 cx=319.5 cy=239.5)"
#: Trajectory names tried in this order when ``dataset.trajectory`` is not given; ``{scene}`` is
#: the folder's name. After them, a lone ``*.log`` of another name.
TRAJECTORY_NAMES = ("{scene}.log", "trajectory.log", "traj.log", "*-traj.log")


def read_log(path: Path) -> list[np.ndarray]:
    """Read a Redwood/Open3D ``.log`` trajectory: blocks of ``i j k`` then four matrix rows.

    Each matrix is the camera-to-world pose (Open3D stores ``extrinsic^-1``), OpenCV camera axes.
    The metadata line's numbers are checked to be integers but not used: blocks pair with frames
    by position.

    Raises:
        InputError: naming the file and line of a malformed block.
    """
    if not path.is_file():
        raise InputError(f"{path}: trajectory file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    lines = [(n, ln.split()) for n, ln in enumerate(text.splitlines(), 1) if ln.strip()]
    if len(lines) % 5:
        n = lines[-1][0] if lines else 0
        raise InputError(
            f"{path}: {len(lines)} non-empty lines, not a multiple of 5 (each block is a line "
            f"'i j k' and four matrix rows); the last block, ending on line {n}, is incomplete"
        )
    poses = []
    for b in range(0, len(lines), 5):
        meta_line, meta = lines[b]
        if len(meta) != 3 or not all(_is_int(v) for v in meta):
            raise InputError(
                f"{path}:{meta_line}: expected a block's metadata line of 3 integers 'i j k', "
                f"got {' '.join(meta)!r}"
            )
        rows = []
        for lineno, vals in lines[b + 1 : b + 5]:
            try:
                row = [float(v) for v in vals]
            except ValueError:
                row = []
            if len(row) != 4:
                raise InputError(
                    f"{path}:{lineno}: expected a matrix row of 4 numbers, got {' '.join(vals)!r}"
                )
            rows.append(row)
        poses.append(np.asarray(rows, dtype=np.float64))
    if not poses:
        raise InputError(f"{path}: empty trajectory")
    return poses


def _is_int(s: str) -> bool:
    try:
        int(s)
    except ValueError:
        return False
    return True


def read_intrinsic_json(path: Path) -> tuple[np.ndarray, tuple[int, int]]:
    """Read an Open3D ``PinholeCameraIntrinsic`` JSON file.

    The format is ``{"width": W, "height": H, "intrinsic_matrix": [9 numbers]}`` with the matrix
    column-major (as Open3D writes it: ``fx 0 0 0 fy 0 cx cy 1``). A row-major matrix is
    recognised (its last row would be ``cx cy 1``) and accepted with a warning.

    Returns:
        The 3x3 matrix and ``(width, height)``.
    """
    if not path.is_file():
        raise InputError(f"dataset.intrinsics: {path} not found")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: cannot read intrinsic JSON ({e})") from None
    if not isinstance(data, dict) or not {"width", "height", "intrinsic_matrix"} <= set(data):
        raise InputError(
            f"{path}: expected Open3D's intrinsic JSON with keys width, height and "
            "intrinsic_matrix (9 numbers, column-major)"
        )
    try:
        w, h = int(data["width"]), int(data["height"])
        values = np.asarray(data["intrinsic_matrix"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise InputError(
            f"{path}: width, height or intrinsic_matrix is not numeric ({e})"
        ) from None
    if values.size != 9:
        raise InputError(f"{path}: intrinsic_matrix must have 9 numbers, got {values.size}")
    k = values.reshape(3, 3, order="F")
    if not np.allclose(k[2], [0.0, 0.0, 1.0]) and np.allclose(k[:, 2], [0.0, 0.0, 1.0]):
        warnings.warn(
            f"{path}: intrinsic_matrix looks row-major; Open3D writes it column-major "
            "(fx 0 0 0 fy 0 cx cy 1). Reading it as row-major.",
            stacklevel=3,
        )
        k = k.T
    return k, (w, h)


def _color_folder(root: Path) -> Path:
    for name in COLOR_FOLDERS:
        if (root / name).is_dir():
            return root / name
    raise InputError(
        f"{root}: no colour folder; the Redwood/Open3D layout has image/ (or rgb/, color/) "
        "next to depth/"
    )


def _images(folder: Path, exts: tuple[str, ...]) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts]
    return sorted(files, key=lambda p: natural_key(p.name))


def _name_matches(name: str, rank: str) -> bool:
    """A file name against a :data:`TRAJECTORY_NAMES` entry: ``*`` prefixes, else exact."""
    if rank.startswith("*"):
        return name.endswith(rank[1:]) and len(name) > len(rank) - 1
    return name == rank


def _trajectory_file(root: Path, trajectory: str | Path | None) -> Path:
    """``dataset.trajectory``, else the first of :data:`TRAJECTORY_NAMES`, else a lone ``.log``.

    Raises:
        InputError: no ``.log`` at all, or several candidates of the same rank (listed).
    """
    if trajectory is not None:
        p = resolve_in_root(trajectory, root)
        if not p.is_file():
            raise InputError(f"dataset.trajectory: {p} not found")
        logger.info("Redwood: trajectory %s (dataset.trajectory)", p)
        return p
    logs = sorted(p for p in root.glob("*.log") if p.is_file())
    if not logs:
        raise InputError(f"{root}: no .log trajectory in the folder; set dataset.trajectory=PATH")
    ranks = [pattern.format(scene=root.name) for pattern in TRAJECTORY_NAMES]
    for rank in [*ranks, "*.log"]:
        hits = [p for p in logs if _name_matches(p.name, rank)]
        if not hits:
            continue
        if len(hits) > 1:
            why = f"match {rank}" if rank != "*.log" else "are .log files of no usual name"
            raise InputError(
                f"{root}: cannot choose the trajectory: {[p.name for p in hits]} all {why} "
                f"(names tried in order: {', '.join(ranks)}, then a lone .log); set "
                "dataset.trajectory=PATH"
            )
        others = [p.name for p in logs if p != hits[0]]
        logger.info(
            "Redwood: trajectory %s (%s)%s",
            hits[0],
            "a lone .log" if rank == "*.log" else f"name {rank}",
            f"; also present, not used: {', '.join(others)}" if others else "",
        )
        return hits[0]
    raise AssertionError("unreachable: '*.log' matches every file found")


class Redwood(FileScene):
    """A scan in the layout of Open3D's reconstruction system (Redwood data sets).

    Args:
        root: folder holding ``image/`` (or ``rgb/``, ``color/``) with ``.jpg`` / ``.png`` colour,
            ``depth/`` with uint16 PNGs, and a ``.log`` trajectory.
        scene: must be ``None`` (the folder holds one sequence).
        stride: use every ``stride``-th frame.
        max_frames: stop after this many frames (``None``: all).
        depth_scale: raw depth units per metre (1000: millimetres).
        intrinsics: Open3D intrinsic JSON file (absolute, or relative to the working folder or to
            ``root``); ``None``: ``camera_intrinsic.json`` in ``root`` if present, else Open3D's
            PrimeSense default (640x480, fx = fy = 525, cx = 319.5, cy = 239.5) with a warning.
        trajectory: the ``.log`` file (same path rules); ``None``: the first of
            ``<root name>.log``, ``trajectory.log``, ``traj.log``, ``*-traj.log`` in ``root``,
            else its only ``.log`` (several candidates of the same rank are an error).
        gt_mesh: optional ground-truth mesh file.
        strict: no intrinsics file (``dataset.intrinsics`` unset and no
            ``camera_intrinsic.json``) is an error instead of a warning and Open3D's PrimeSense
            default.
    """

    def __init__(
        self,
        root: str | Path | None,
        scene: Any = None,
        stride: int = 1,
        max_frames: int | None = None,
        depth_scale: float = 1000.0,
        intrinsics: str | Path | None = None,
        trajectory: str | Path | None = None,
        gt_mesh: str | None = None,
        strict: bool = False,
    ) -> None:
        self.root = require_root(root, "Redwood", "a folder with image/, depth/ and a .log file")
        refuse_scene(scene, "Redwood", self.root)
        colors = _images(_color_folder(self.root), COLOR_EXTS)
        depth_dir = self.root / "depth"
        if not depth_dir.is_dir():
            raise InputError(f"{self.root}: no depth/ folder")
        depths = _images(depth_dir, (".png",))
        self.trajectory_path = _trajectory_file(self.root, trajectory)
        poses = read_log(self.trajectory_path)
        if not len(colors) == len(depths) == len(poses):
            raise InputError(
                f"{self.root}: {len(colors)} colour images, {len(depths)} depth images and "
                f"{len(poses)} poses in {self.trajectory_path.name}; the Redwood layout pairs "
                "them by position, so the three counts must be equal"
            )
        records = [
            FrameRecord(c.stem, c, d, p)
            for c, d, p in select(list(zip(colors, depths, poses, strict=True)), stride, max_frames)
        ]
        k, size, source = self._calibration(intrinsics, bool(strict))
        check_image_size([r.depth for r in records], size, source)
        stem = self.root.name
        super().__init__(
            records,
            k,
            size,
            depth_scale,
            name=stem if stem.lower().startswith("redwood") else f"redwood-{stem}",
            gt_mesh=gt_mesh,
        )

    def _calibration(
        self, intrinsics: str | Path | None, strict: bool
    ) -> tuple[np.ndarray, tuple[int, int], str]:
        path: Path | None
        if intrinsics is not None:
            path = resolve_in_root(intrinsics, self.root)
            logger.info("Redwood: intrinsics from %s (dataset.intrinsics)", path)
        else:
            path = find_calibration(
                [self.root / INTRINSIC_FILE],
                reader="Redwood",
                what=INTRINSIC_FILE,
                default=PRIMESENSE_TEXT,
                hint="set dataset.intrinsics=PATH (Open3D's intrinsic JSON)",
                strict=strict,
            )
        if path is None:
            return (
                PRIMESENSE_DEFAULT.copy(),
                PRIMESENSE_SIZE,
                "Open3D's PrimeSense default; give dataset.intrinsics=camera_intrinsic.json",
            )
        k, size = read_intrinsic_json(path)
        return k, size, str(path)


# --------------------------------------------------------------------------------------------
# The writer
# --------------------------------------------------------------------------------------------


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
    idx = frame_indices(scene, stride)
    ext = image_ext(color_format)
    job = FrameExport("redwood", scene, idx, MM_PER_M)
    log: list[str] = []
    with atomic_dir(root, overwrite) as tmp:
        (tmp / "image").mkdir()
        (tmp / "depth").mkdir()
        for k, (i, frame) in enumerate(job.frames(progress)):
            save_rgb(tmp / "image" / f"{i:06d}.{ext}", frame.rgb)
            save_uint16(tmp / "depth" / f"{i:06d}.png", job.raw_depth(frame))
            log.append(f"{k} {k} {k + 1}\n")
            log.extend(fmt_values(row) + "\n" for row in frame.camera.pose)
        (tmp / "trajectory.log").write_text("".join(log))
        d = job.calibration.depth
        intrinsic = {
            "width": d.width,
            "height": d.height,
            "intrinsic_matrix": [float(v) for v in d.intrinsics.flatten(order="F")],
        }
        (tmp / INTRINSIC_FILE).write_text(json.dumps(intrinsic, indent=4) + "\n")
    job.finish()
    return Path(root)
