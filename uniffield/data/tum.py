"""Reader and writer of TUM RGB-D sequences (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``).

Layout of one sequence folder (``rgbd_dataset_freiburg1_xyz/`` in the data set)::

    rgb.txt           "# ..." comment lines, then "timestamp rgb/<timestamp>.png"
    depth.txt         "# ..." comment lines, then "timestamp depth/<timestamp>.png"
    groundtruth.txt   "# ..." comment lines, then "timestamp tx ty tz qx qy qz qw"
    rgb/, depth/      the images (depth: uint16, 5000 units per metre, 0 = no measurement)
    intrinsics.txt    optional (UniFField's exports): "fx fy cx cy" of the depth images

The streams are not synchronous: colour and depth are paired by timestamp as TUM's
``associate.py`` does (greedy nearest pairs closer than ``max_time_diff``, each used once), and
each pair gets the ground-truth pose at its depth timestamp. :class:`TUM` reads the layout,
:func:`export_tum` writes any scene in it.
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.files import (
    FileScene,
    FrameRecord,
    choose_sequence,
    first_readable_size,
    select,
)
from uniffield.data.writing import (
    FrameExport,
    atomic_dir,
    fmt_values,
    frame_indices,
    save_rgb,
    save_uint16,
)
from uniffield.errors import InputError
from uniffield.geometry.transforms import pose_matrix, rotation_to_quaternion, slerp

#: The documented calibrations of TUM's Kinects (``fx fy cx cy`` for 640x480), and ROS' default.
CAMERAS: dict[str, tuple[float, float, float, float]] = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
    "ros": (525.0, 525.0, 319.5, 239.5),
}
#: The image size the documented calibrations are for.
CAMERA_SIZE = (640, 480)
#: Pose look-up modes: nearest ground-truth sample, or interpolation between the two neighbours.
POSE_INTERPOLATION = ("nearest", "linear")
_CAMERA_ALIASES = {
    "freiburg1": "fr1",
    "freiburg2": "fr2",
    "freiburg3": "fr3",
    "default": "ros",
    "kinect": "ros",
}
_FREIBURG_RE = re.compile(r"freiburg([123])")
_LISTS = ("rgb.txt", "depth.txt", "groundtruth.txt")
#: Raw TUM depth units per metre (a value of 5000 is 1 m).
TUM_DEPTH_SCALE = 5000.0
#: First rgb timestamp of TUM exports (that of ``rgbd_dataset_freiburg1_xyz``), seconds.
TUM_START_TIME = 1305031102.175304
#: Depth timestamps are rgb timestamps plus this many seconds (TUM's streams are not synchronous).
TUM_DEPTH_OFFSET = 0.0040
#: The ground-truth sample holding frame ``i``'s exact pose is at rgb time plus this many seconds.
TUM_GT_OFFSET = 0.0015


@dataclass(frozen=True)
class Trajectory:
    """Ground-truth samples sorted by time.

    Args:
        times: ``(N,)`` seconds.
        translations: ``(N, 3)`` camera positions, metres.
        quaternions: ``(N, 4)`` unit Hamilton quaternions ``(x, y, z, w)``.
    """

    times: np.ndarray
    translations: np.ndarray
    quaternions: np.ndarray


# --------------------------------------------------------------------------------------------
# Text files
# --------------------------------------------------------------------------------------------


def read_table(path: Path, columns: int, what: str) -> list[tuple[int, list[str]]]:
    """The non-comment lines of a TUM list file, as ``(line number, values)``.

    Args:
        path: the file (``#`` starts a comment line; blank lines are skipped).
        columns: the number of whitespace-separated values each line must have.
        what: the expected line format, for messages.

    Raises:
        InputError: naming the file and line number when a line has another number of values.
    """
    if not path.is_file():
        raise InputError(f"{path}: not found; a TUM RGB-D sequence has {', '.join(_LISTS)}")
    rows = []
    for no, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        values = s.split()
        if len(values) != columns:
            raise InputError(
                f"{path}:{no}: expected {columns} values ({what}), found {len(values)}: {s[:80]!r}"
            )
        rows.append((no, values))
    return rows


def _floats(path: Path, no: int, values: list[str]) -> list[float]:
    """``values`` as finite floats; :class:`InputError` naming file and line otherwise."""
    try:
        out = [float(v) for v in values]
    except ValueError as e:
        raise InputError(f"{path}:{no}: not a number ({e})") from None
    if not all(math.isfinite(v) for v in out):
        raise InputError(f"{path}:{no}: NaN or inf value in {' '.join(values)}")
    return out


def read_image_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """``rgb.txt`` / ``depth.txt``: timestamps ``(N,)`` and file names, in file order."""
    rows = read_table(path, 2, "timestamp filename")
    times = [_floats(path, no, v[:1])[0] for no, v in rows]
    return np.asarray(times, dtype=np.float64), [v[1] for _, v in rows]


def read_groundtruth(path: Path) -> Trajectory:
    """``groundtruth.txt`` as a :class:`Trajectory` (quaternions normalised, sorted by time).

    Raises:
        InputError: naming the file and line for a wrong number of values, a non-number, or a
            quaternion of (nearly) zero norm.
    """
    rows = read_table(path, 8, "timestamp tx ty tz qx qy qz qw")
    if not rows:
        raise InputError(f"{path}: no ground-truth samples")
    data = np.array([_floats(path, no, v) for no, v in rows], dtype=np.float64)
    norms = np.linalg.norm(data[:, 4:], axis=1)
    bad = np.flatnonzero(norms < 1e-9)
    if bad.size:
        raise InputError(
            f"{path}:{rows[int(bad[0])][0]}: quaternion qx qy qz qw has zero norm; a rotation "
            "needs a non-zero quaternion"
        )
    order = np.argsort(data[:, 0], kind="stable")
    data = data[order]
    return Trajectory(data[:, 0], data[:, 1:4], data[:, 4:] / norms[order, None])


def read_intrinsics_file(path: Path) -> tuple[float, float, float, float]:
    """``fx fy cx cy`` from an ``intrinsics.txt`` (one line of 4 numbers; ``#`` comments)."""
    rows = read_table(path, 4, "fx fy cx cy")
    if len(rows) != 1:
        raise InputError(f"{path}: expected one line 'fx fy cx cy', found {len(rows)}")
    no, values = rows[0]
    fx, fy, cx, cy = _floats(path, no, values)
    return fx, fy, cx, cy


# --------------------------------------------------------------------------------------------
# Association and poses
# --------------------------------------------------------------------------------------------


def associate(first: np.ndarray, second: np.ndarray, max_diff: float) -> list[tuple[int, int]]:
    """Pair timestamps as TUM's ``associate.py``: greedy nearest pairs, each index used once.

    All pairs with ``|first[i] - second[j]| < max_diff`` are visited by increasing difference;
    a pair is kept when neither side is used yet.

    Args:
        first: ``(N,)`` timestamps, seconds.
        second: ``(M,)`` timestamps, seconds.
        max_diff: the tolerance, seconds (strict).

    Returns:
        ``(i, j)`` index pairs sorted by ``i``.
    """
    order = np.argsort(second, kind="stable")
    s = second[order]
    candidates = []
    for i, t in enumerate(first):
        lo = int(np.searchsorted(s, t - max_diff, side="left"))
        hi = int(np.searchsorted(s, t + max_diff, side="right"))
        for k in range(lo, hi):
            d = abs(float(t) - float(s[k]))
            if d < max_diff:
                candidates.append((d, float(t), float(s[k]), i, int(order[k])))
    candidates.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for _, _, _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def pose_at(traj: Trajectory, t: float, max_diff: float, mode: str) -> np.ndarray | None:
    """The camera-to-world pose at time ``t``, or ``None`` when no sample is close enough.

    Args:
        traj: the ground truth.
        t: seconds.
        max_diff: tolerance, seconds (strict).
        mode: ``nearest``: the nearest sample within ``max_diff``; ``linear``: linear
            interpolation of the translation and slerp of the rotation between the samples just
            before and after ``t`` when both are within ``max_diff`` (else as ``nearest``).
    """
    times = traj.times
    j = int(np.searchsorted(times, t, side="left"))  # times[j - 1] < t <= times[j]
    before, after = j - 1, j
    if mode == "linear" and before >= 0 and after < len(times):
        t0, t1 = float(times[before]), float(times[after])
        if t - t0 < max_diff and t1 - t < max_diff and t1 > t0:
            a = (t - t0) / (t1 - t0)
            trans = (1 - a) * traj.translations[before] + a * traj.translations[after]
            quat = slerp(traj.quaternions[before], traj.quaternions[after], a)
            return pose_matrix(trans, quat)
    near = [k for k in (before, after) if 0 <= k < len(times)]
    k = min(near, key=lambda k: abs(float(times[k]) - t))
    if abs(float(times[k]) - t) >= max_diff:
        return None
    return pose_matrix(traj.translations[k], traj.quaternions[k])


# --------------------------------------------------------------------------------------------
# Folders and calibration
# --------------------------------------------------------------------------------------------


def sequence_folder(root: Path, scene: int | str | None) -> Path:
    """Resolve ``root`` (a sequence, or a folder of sequences) with ``scene`` to a sequence."""
    if not root.is_dir():
        raise InputError(f"dataset.root: {root} is not a folder")
    return choose_sequence(
        root,
        scene,
        None,
        lambda p: (p / "rgb.txt").is_file(),
        "sequences",
        neither="a TUM RGB-D sequence (no rgb.txt) nor a folder of sequences "
        "(rgbd_dataset_freiburg1_xyz/, ...)",
    )


def _named_camera(camera: str, root: Path) -> str | None:
    """The key into :data:`CAMERAS` that ``camera`` selects; ``None`` for ``auto`` undecided."""
    key = str(camera).strip().lower()
    key = _CAMERA_ALIASES.get(key, key)
    if key in CAMERAS or key == "file":
        return key
    if key != "auto":
        raise InputError(
            f"dataset.camera: unknown camera {camera!r}; use auto, fr1, fr2, fr3, ros (525/525/"
            "319.5/239.5), file (intrinsics.txt), or set dataset.fx, fy, cx, cy"
        )
    m = _FREIBURG_RE.search(root.name.lower())
    if m is not None:
        return f"fr{m.group(1)}"
    return "file" if (root / "intrinsics.txt").is_file() else None


def resolve_intrinsics(
    root: Path,
    camera: str,
    explicit: tuple[float | None, ...],
    depth_size: tuple[int, int],
) -> tuple[np.ndarray, str]:
    """The 3x3 depth intrinsics and a description of where they came from.

    Args:
        root: the sequence folder.
        camera: ``auto``, ``fr1``, ``fr2``, ``fr3``, ``ros`` or ``file``.
        explicit: ``(fx, fy, cx, cy)``, all ``None`` unless given.
        depth_size: ``(width, height)`` of the depth images.

    Raises:
        InputError: for an unknown camera, partial explicit values, both a named camera and
            explicit values, ``auto`` that cannot decide, or a documented calibration used with
            images of another size than 640x480.
    """
    given = [v is not None for v in explicit]
    if any(given):
        if not all(given):
            raise InputError("dataset.fx, fy, cx, cy: give all four (pixels) or none of them")
        if str(camera).strip().lower() != "auto":
            raise InputError(
                f"dataset.camera={camera} and dataset.fx..cy are both set; set camera=auto to "
                "use the explicit intrinsics"
            )
        fx, fy, cx, cy = (float(v) for v in explicit)  # type: ignore[arg-type]
        return _k(fx, fy, cx, cy), "dataset.fx/fy/cx/cy"
    key = _named_camera(camera, root)
    if key is None:
        raise InputError(
            f"{root}: cannot tell the camera (the folder name has no freiburg1/2/3 and there is "
            "no intrinsics.txt); set dataset.camera=fr1|fr2|fr3|ros or dataset.fx, fy, cx, cy"
        )
    if key == "file":
        return _k(*read_intrinsics_file(root / "intrinsics.txt")), str(root / "intrinsics.txt")
    if tuple(depth_size) != CAMERA_SIZE:
        raise InputError(
            f"{root}: the documented {key} calibration is for 640x480 images but the depth "
            f"images are {depth_size[0]}x{depth_size[1]}; set dataset.fx, fy, cx, cy"
        )
    return _k(*CAMERAS[key]), f"camera {key}"


def _k(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


# --------------------------------------------------------------------------------------------
# The reader
# --------------------------------------------------------------------------------------------


class TUM(FileScene):
    """A TUM RGB-D sequence, colour and depth associated by timestamp.

    Colour is registered to depth (TUM's depth images are registered to the colour camera), so
    one calibration serves both; lens distortion is ignored. Poses are ``groundtruth.txt``'s
    camera-to-world transforms (the colour camera's optical frame, OpenCV axes), looked up at each
    pair's depth timestamp. Frames that find no partner or no pose within ``max_time_diff`` are
    dropped at construction and counted in :attr:`unassociated` (with one warning).

    Args:
        root: a sequence folder (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, images), or a
            folder of sequence folders, from which ``scene`` picks one.
        scene: in a folder of sequences: an index into the sorted names, or a name; ``None``
            (or 0) when ``root`` is a sequence folder.
        camera: ``auto`` (``fr1``/``fr2``/``fr3`` from a folder name
            ``rgbd_dataset_freiburg{1,2,3}_*``, else ``intrinsics.txt`` in the folder, else an
            error), ``fr1``, ``fr2``, ``fr3`` (TUM's documented calibrations), ``ros``
            (525/525/319.5/239.5) or ``file`` (``intrinsics.txt``).
        fx: explicit focal length in x, pixels (with ``fy``, ``cx``, ``cy``; ``camera=auto``).
        fy: explicit focal length in y, pixels.
        cx: explicit principal point x, pixels.
        cy: explicit principal point y, pixels.
        max_time_diff: association tolerance, seconds (TUM's ``associate.py``: 0.02).
        pose_interpolation: ``nearest``: the ground-truth sample nearest the depth timestamp;
            ``linear``: interpolate (translation linearly, rotation by slerp) between the samples
            before and after it when both are within ``max_time_diff``.
        stride: use every ``stride``-th associated frame.
        max_frames: stop after this many frames (``None``: all).
        depth_scale: raw depth units per metre (TUM: 5000).
        gt_mesh: optional ground-truth mesh file.

    Attributes:
        unassociated: number of frames dropped: colour without depth, depth without colour, and
            pairs without a ground-truth pose.
        dropped: the same count by reason (``rgb_without_depth``, ``depth_without_rgb``,
            ``without_pose``).
        intrinsics_source: where the calibration came from (for messages and reports).
    """

    def __init__(
        self,
        root: str | Path,
        scene: int | str | None = None,
        camera: str = "auto",
        fx: float | None = None,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        max_time_diff: float = 0.02,
        pose_interpolation: str = "nearest",
        stride: int = 1,
        max_frames: int | None = None,
        depth_scale: float = TUM_DEPTH_SCALE,
        gt_mesh: str | Path | None = None,
    ) -> None:
        if root is None:
            raise InputError("dataset.root: the TUM reader needs the sequence folder")
        if not (math.isfinite(float(max_time_diff)) and float(max_time_diff) > 0):
            raise InputError(f"dataset.max_time_diff must be > 0 seconds, got {max_time_diff}")
        if pose_interpolation not in POSE_INTERPOLATION:
            raise InputError(
                f"dataset.pose_interpolation must be nearest or linear, got {pose_interpolation!r}"
            )
        self.root = sequence_folder(Path(root).expanduser(), scene)
        self.max_time_diff = float(max_time_diff)
        self.pose_interpolation = pose_interpolation
        records = select(self._associate(), stride, max_frames)
        depth_size = first_readable_size([r.depth for r in records], "depth")
        k, self.intrinsics_source = resolve_intrinsics(
            self.root, camera, (fx, fy, cx, cy), depth_size
        )
        stem = self.root.name
        short = stem.removeprefix("rgbd_dataset_")
        super().__init__(
            records,
            k,
            depth_size,
            depth_scale,
            name=stem if stem.lower().startswith("tum") else f"tum-{short}",
            gt_mesh=gt_mesh,
        )

    def _associate(self) -> list[FrameRecord]:
        """Records of the colour/depth pairs that have a pose; drops counted and warned."""
        rgb_t, rgb_f = read_image_list(self.root / "rgb.txt")
        depth_t, depth_f = read_image_list(self.root / "depth.txt")
        traj = read_groundtruth(self.root / "groundtruth.txt")
        pairs = associate(rgb_t, depth_t, self.max_time_diff)
        records = []
        for i, j in pairs:
            pose = pose_at(traj, float(depth_t[j]), self.max_time_diff, self.pose_interpolation)
            if pose is not None:
                name = Path(rgb_f[i]).stem
                records.append(
                    FrameRecord(name, self.root / rgb_f[i], self.root / depth_f[j], pose)
                )
        self.dropped = {
            "rgb_without_depth": len(rgb_t) - len(pairs),
            "depth_without_rgb": len(depth_t) - len(pairs),
            "without_pose": len(pairs) - len(records),
        }
        self.unassociated = sum(self.dropped.values())
        if not records:
            raise InputError(
                f"{self.root}: no frame has colour, depth and a ground-truth pose within "
                f"max_time_diff={self.max_time_diff:g} s ({len(rgb_t)} rgb, {len(depth_t)} "
                f"depth, {len(traj.times)} ground-truth lines); raise dataset.max_time_diff?"
            )
        if self.unassociated:
            d = self.dropped
            warnings.warn(
                f"{self.root}: {self.unassociated} frames dropped, not associated within "
                f"max_time_diff={self.max_time_diff:g} s ({d['rgb_without_depth']} rgb without "
                f"depth, {d['depth_without_rgb']} depth without rgb, {d['without_pose']} "
                f"without a ground-truth pose); {len(records)} frames kept",
                UserWarning,
                stacklevel=3,
            )
        return records


# --------------------------------------------------------------------------------------------
# The writer
# --------------------------------------------------------------------------------------------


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
    idx = frame_indices(scene, stride)
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be a positive number, got {fps}")
    if not isinstance(gt_per_frame, int) or gt_per_frame < 1:
        raise InputError(f"gt_per_frame must be an integer >= 1, got {gt_per_frame!r}")
    job = FrameExport("tum", scene, idx, TUM_DEPTH_SCALE)
    header = f"# file: '{job.name}' (exported by uniffield)\n# timestamp filename\n"
    rgb_lines = [f"# color images\n{header}"]
    depth_lines = [f"# depth maps\n{header}"]
    gt_lines = [
        f"# ground truth trajectory\n# file: '{job.name}' (exported by uniffield)\n"
        "# timestamp tx ty tz qx qy qz qw\n"
    ]
    with atomic_dir(root, overwrite) as tmp:
        (tmp / "rgb").mkdir()
        (tmp / "depth").mkdir()
        prev: tuple[float, np.ndarray, np.ndarray] | None = None  # time, t, q
        for i, frame in job.frames(progress):
            ts_rgb, ts_depth = tum_timestamps(i, fps, start_time)
            save_rgb(tmp / "rgb" / f"{ts_rgb}.png", frame.rgb)
            save_uint16(tmp / "depth" / f"{ts_depth}.png", job.raw_depth(frame))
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
        (tmp / "rgb.txt").write_text("".join(rgb_lines))
        (tmp / "depth.txt").write_text("".join(depth_lines))
        (tmp / "groundtruth.txt").write_text("".join(gt_lines))
        d, c = job.calibration.depth, job.calibration.color
        (tmp / "intrinsics.txt").write_text(
            f"# pinhole intrinsics of depth/*.png ({d.width}x{d.height}), pixels; rgb/*.png is "
            f"registered to depth ({c.width}x{c.height}, intrinsics scaled)\n"
            f"# fx fy cx cy\n{fmt_values((d.fx, d.fy, d.cx, d.cy))}\n"
        )
    job.finish()
    return Path(root)


def _gt_line(t: float, trans: np.ndarray, quat: np.ndarray) -> str:
    return f"{t:.6f} {fmt_values((*trans, *quat))}\n"
