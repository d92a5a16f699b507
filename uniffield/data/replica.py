"""Reader and writer of the Replica renders of NICE-SLAM (``Datasets/Replica/<scene>/``).

Layout::

    Replica/                     the data set folder (dataset.scene picks a scene), or
      cam_params.json            optional: {"camera": {"w","h","fx","fy","cx","cy","scale"}}
      room0/                     a scene folder (dataset.root may point here directly)
        results/frame000000.jpg  colour
        results/depth000000.png  uint16, 6553.5 units per metre (0 = no measurement)
        traj.txt                 per frame one line: 4x4 camera-to-world, 16 numbers row-major

Frames are sorted by number and paired with the lines of ``traj.txt`` by position (as NICE-SLAM
does: image i <-> line i); extra trajectory lines after the last image are ignored with a
warning. ``width`` / ``height`` are the size of the images on disk (part of the calibration, not
a resize). :class:`Replica` reads the layout, :func:`export_replica` writes any scene as a scene
folder.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.files import (
    FileScene,
    FrameRecord,
    check_image_size,
    choose_sequence,
    find_calibration,
    require_root,
    select,
)
from uniffield.data.writing import (
    FrameExport,
    atomic_dir,
    fmt_values,
    frame_indices,
    image_ext,
    save_rgb,
    save_uint16,
)
from uniffield.errors import InputError

#: Raw Replica depth units per metre (65535 = 10 m).
REPLICA_DEPTH_SCALE = 6553.5
#: NICE-SLAM's Replica camera (``configs/Replica/replica.yaml``).
NICE_SLAM_CAMERA: dict[str, float] = {
    "width": 1200,
    "height": 680,
    "fx": 600.0,
    "fy": 600.0,
    "cx": 599.5,
    "cy": 339.5,
}
CAM_PARAMS = "cam_params.json"
#: ``cam_params.json`` key -> reader key.
_CAM_KEYS = {"w": "width", "h": "height", "fx": "fx", "fy": "fy", "cx": "cx", "cy": "cy"}


def _is_scene_folder(p: Path) -> bool:
    return (p / "traj.txt").is_file() or (p / "results").is_dir()


def read_traj(path: Path) -> list[np.ndarray]:
    """Read ``traj.txt``: one 4x4 camera-to-world matrix per line, 16 numbers row-major.

    Blank lines and lines starting with ``#`` are skipped.

    Raises:
        InputError: naming the file and line of a line without exactly 16 numbers.
    """
    if not path.is_file():
        raise InputError(f"{path}: trajectory not found (traj.txt: one 4x4 pose per line)")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    poses = []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            values = [float(v) for v in parts]
        except ValueError as e:
            raise InputError(f"{path}:{lineno}: not a number ({e})") from None
        if len(values) != 16:
            raise InputError(
                f"{path}:{lineno}: expected 16 numbers (a 4x4 camera-to-world matrix, row-major), "
                f"got {len(values)}"
            )
        poses.append(np.asarray(values, dtype=np.float64).reshape(4, 4))
    return poses


def read_cam_params(path: Path) -> dict[str, float]:
    """The camera of a Replica ``cam_params.json``, as reader keys (``width``, ..., ``scale``)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    cam = data.get("camera") if isinstance(data, dict) else None
    if not isinstance(cam, dict):
        raise InputError(f"{path}: expected {{'camera': {{'w', 'h', 'fx', 'fy', 'cx', 'cy'}}}}")
    out: dict[str, float] = {}
    for key, name in (*_CAM_KEYS.items(), ("scale", "depth_scale")):
        if key in cam:
            try:
                out[name] = float(cam[key])
            except (TypeError, ValueError):
                raise InputError(f"{path}: camera.{key} is not a number: {cam[key]!r}") from None
    return out


def _frames(results: Path) -> tuple[dict[int, Path], dict[int, Path]]:
    """Colour and depth files of ``results/`` keyed by frame number."""
    colors: dict[int, Path] = {}
    depths: dict[int, Path] = {}
    for p in results.iterdir():
        stem, ext = p.stem, p.suffix.lower()
        if stem.startswith("frame") and stem[5:].isdigit() and ext in (".jpg", ".jpeg", ".png"):
            colors.setdefault(int(stem[5:]), p)
        elif stem.startswith("depth") and stem[5:].isdigit() and ext == ".png":
            depths[int(stem[5:])] = p
    return colors, depths


class Replica(FileScene):
    """A NICE-SLAM Replica scene.

    Calibration: an explicit key wins; otherwise ``cam_params.json`` (in the scene folder, else in
    its parent, the Replica folder) gives it; otherwise NICE-SLAM's camera (1200x680,
    fx = fy = 600, cx = 599.5, cy = 339.5) and depth scale 6553.5, with a warning naming the
    paths searched (an error with ``strict``) unless the six keys ``fx`` ... ``height`` are all
    given. The calibration describes the images as they are on disk: nothing is resized, and
    depth images of another size than ``width`` x ``height`` are an error.

    Frames pair with the lines of ``traj.txt`` by position, as NICE-SLAM does. A trajectory
    longer than the image sequence (a partial download, a cut-down copy) is accepted: the lines
    after the last image are ignored, with one warning. Fewer lines than images is an error.

    Args:
        root: a scene folder (``results/``, ``traj.txt``) or the Replica folder holding them.
        scene: with the Replica folder: a scene name (``room0``) or an index into the sorted
            scene folders; ``None`` when ``root`` is a scene folder.
        stride: use every ``stride``-th frame.
        max_frames: stop after this many frames (``None``: all).
        depth_scale: raw depth units per metre (``None``: ``cam_params.json``'s ``scale``, else
            6553.5).
        fx: focal length in pixels (``None``: ``cam_params.json`` or 600).
        fy: vertical focal length (``None``: ``cam_params.json`` or 600).
        cx: principal point x (``None``: ``cam_params.json`` or 599.5).
        cy: principal point y (``None``: ``cam_params.json`` or 339.5).
        width: width in pixels of the depth (and colour) images on disk, the size the
            calibration is for; not a resize (``None``: ``cam_params.json`` or 1200).
        height: height in pixels of the images on disk (``None``: ``cam_params.json`` or 680).
        gt_mesh: optional ground-truth mesh file (NICE-SLAM ships ``Replica/<scene>_mesh.ply``).
        strict: no ``cam_params.json`` (and not all six calibration keys given) is an error
            instead of a warning and NICE-SLAM's camera.

    Attributes:
        ignored_poses: the number of ``traj.txt`` lines after the last image (not used).
    """

    def __init__(
        self,
        root: str | Path | None,
        scene: int | str | None = None,
        stride: int = 1,
        max_frames: int | None = None,
        depth_scale: float | None = None,
        fx: float | None = None,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        width: int | None = None,
        height: int | None = None,
        gt_mesh: str | None = None,
        strict: bool = False,
    ) -> None:
        base = require_root(root, "Replica", "a scene folder (results/, traj.txt)")
        self.root = choose_sequence(
            base,
            scene,
            None,
            _is_scene_folder,
            "Replica scenes",
            neither="a Replica scene folder (results/, traj.txt) nor a folder of them",
        )
        given = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "width": width, "height": height}
        calib, source = self._calibration({**given, "depth_scale": depth_scale}, bool(strict))
        records = select(self._records(), stride, max_frames)
        k = np.array(
            [[calib["fx"], 0.0, calib["cx"]], [0.0, calib["fy"], calib["cy"]], [0.0, 0.0, 1.0]]
        )
        size = (int(calib["width"]), int(calib["height"]))
        check_image_size([r.depth for r in records], size, source)
        super().__init__(
            records,
            k,
            size,
            float(calib["depth_scale"]),
            name=f"replica-{self.root.name}",
            gt_mesh=gt_mesh,
        )

    def _calibration(self, given: dict[str, Any], strict: bool) -> tuple[dict[str, float], str]:
        """Merge explicit keys, ``cam_params.json`` and NICE-SLAM's defaults; name the source."""
        calib: dict[str, float] = {**NICE_SLAM_CAMERA, "depth_scale": REPLICA_DEPTH_SCALE}
        source = "NICE-SLAM's Replica camera; set dataset.width/height/fx/fy/cx/cy"
        explicit = {k: v for k, v in given.items() if v is not None}
        fallback = {**calib, **explicit}
        used = " ".join(f"{k}={fallback[k]}" for k in (*NICE_SLAM_CAMERA, "depth_scale"))
        mixed = f", with dataset keys {sorted(explicit)}" if explicit else ""
        path = find_calibration(
            [self.root / CAM_PARAMS, self.root.parent / CAM_PARAMS],
            reader="Replica",
            what=CAM_PARAMS,
            default=f"NICE-SLAM Replica camera{mixed} ({used})",
            hint="copy NICE-SLAM's Replica/cam_params.json next to the scene folders or set "
            "dataset.width, height, fx, fy, cx, cy",
            strict=strict,
            needed=not set(NICE_SLAM_CAMERA) <= set(explicit),
        )
        if path is not None:
            calib.update(read_cam_params(path))
            source = str(path)
        if explicit:
            source += f", with dataset keys {sorted(explicit)}"
        calib.update(explicit)
        for key in ("width", "height"):
            if float(calib[key]) != int(calib[key]):
                raise InputError(f"Replica camera {key} must be an integer, got {calib[key]}")
        return calib, source

    def _records(self) -> list[FrameRecord]:
        results = self.root / "results"
        if not results.is_dir():
            raise InputError(f"{self.root}: no results/ folder (frameNNNNNN.jpg, depthNNNNNN.png)")
        colors, depths = _frames(results)
        traj_path = self.root / "traj.txt"
        poses = read_traj(traj_path)
        if len(colors) != len(depths):
            raise InputError(
                f"{self.root}: {len(colors)} colour images, {len(depths)} depth images and "
                f"{len(poses)} poses in traj.txt; every frameNNNNNN.jpg needs its "
                "depthNNNNNN.png"
            )
        if sorted(colors) != sorted(depths):
            odd = sorted(set(colors) ^ set(depths))[:5]
            raise InputError(
                f"{results}: colour and depth frame numbers differ (e.g. {odd}); every "
                "frameNNNNNN.jpg needs its depthNNNNNN.png"
            )
        numbers = sorted(colors)
        if not numbers:
            raise InputError(f"{results}: no frameNNNNNN.jpg / depthNNNNNN.png images")
        if len(numbers) > len(poses):
            raise InputError(
                f"{results}: {len(numbers)} frames (frameNNNNNN.jpg + depthNNNNNN.png) but only "
                f"{len(poses)} poses in {traj_path}; frames pair with traj.txt lines by position "
                "(image i <-> line i), so every image needs a line"
            )
        self.ignored_poses = len(poses) - len(numbers)
        if self.ignored_poses:
            gaps = ""
            if numbers[-1] != len(numbers) - 1:
                gaps = (
                    f"; note the frame numbers are not 0..{len(numbers) - 1} (they run "
                    f"{numbers[0]}..{numbers[-1]}), so check that image i is line i's frame"
                )
            warnings.warn(
                f"{traj_path}: {len(poses)} poses for {len(numbers)} frames in {results}; pairing "
                f"by position (image i <-> line i, as NICE-SLAM does) and ignoring the last "
                f"{self.ignored_poses} trajectory lines{gaps}",
                UserWarning,
                stacklevel=3,
            )
        return [
            FrameRecord(f"frame{n:06d}", colors[n], depths[n], pose)
            for n, pose in zip(numbers, poses[: len(numbers)], strict=True)
        ]


# --------------------------------------------------------------------------------------------
# The writer
# --------------------------------------------------------------------------------------------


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
    idx = frame_indices(scene, stride)
    ext = image_ext(color_format)
    job = FrameExport("replica", scene, idx, REPLICA_DEPTH_SCALE)
    traj: list[str] = []
    with atomic_dir(root, overwrite) as tmp:
        res = tmp / "results"
        res.mkdir()
        for i, frame in job.frames(progress):
            save_rgb(res / f"frame{i:06d}.{ext}", frame.rgb)
            save_uint16(res / f"depth{i:06d}.png", job.raw_depth(frame))
            traj.append(fmt_values(frame.camera.pose.reshape(-1)) + "\n")
        (tmp / "traj.txt").write_text("".join(traj))
        d = job.calibration.depth
        cam = {"w": d.width, "h": d.height, "fx": d.fx, "fy": d.fy, "cx": d.cx, "cy": d.cy}
        cam["scale"] = REPLICA_DEPTH_SCALE
        (tmp / CAM_PARAMS).write_text(json.dumps({"camera": cam}, indent=4) + "\n")
    job.finish()
    return Path(root)
