"""Reader and writer of the ScanNet export layout (what ScanNet's ``SensReader`` writes).

Layout of one scene folder (``N`` is the frame number, not zero-padded)::

    scene0000_00/
      color/N.jpg                      colour (1296x968 in ScanNet)
      depth/N.png                      uint16 millimetres (640x480 in ScanNet), 0 = none
      pose/N.txt                       4x4 camera-to-world; all "-inf" where tracking was lost
      intrinsic/intrinsic_color.txt    4x4, the colour camera's 3x3 pinhole in the top-left
      intrinsic/intrinsic_depth.txt    4x4, the depth camera's 3x3 pinhole in the top-left
      scene0000_00_vh_clean_2.ply      optional: the reconstructed mesh (ground truth)

:class:`ScanNet` reads the layout, :func:`export_scannet` writes any scene in it.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.files import (
    FileScene,
    FrameRecord,
    check_counts,
    choose_sequence,
    first_readable_size,
    select,
)
from uniffield.data.io import read_matrix
from uniffield.data.writing import (
    MM_PER_M,
    UINT16_MAX,
    FrameExport,
    atomic_dir,
    fmt,
    fmt_values,
    frame_indices,
    save_rgb,
    save_uint16,
    write_matrix,
)
from uniffield.errors import InputError
from uniffield.types import Camera, RGBDFrame

#: Sub-folders that make a folder a ScanNet scene export.
SCENE_SUBFOLDERS = ("color", "depth", "pose")
#: ScanNet's scene folder names (``scene0000_00``).
SCENE_NAME_RE = re.compile(r"^scene\d{4}_\d{2}$")
#: Splits and their list files (ScanNet's ``Tasks/Benchmark/scannetv2_<split>.txt``).
SPLITS = ("train", "val", "test")
#: Colour resolution of ScanNet's sensor (width, height), for ``export_scannet(color_size=...)``.
SCANNET_COLOR_SIZE = (1296, 968)
_COLOR_EXT = (".jpg", ".jpeg", ".png")
_LOST_POSE = "pose is -inf/NaN (ScanNet marks frames the tracker lost this way)"


def is_scene_folder(path: Path) -> bool:
    """Whether ``path`` holds a ScanNet export (any of ``color/``, ``depth/``, ``pose/``)."""
    return any((path / sub).is_dir() for sub in SCENE_SUBFOLDERS)


def _split_scenes(root: Path, split: str) -> set[str]:
    """Scene names listed in ``scannetv2_<split>.txt`` (in ``root`` or its parent)."""
    if split not in SPLITS:
        raise InputError(f"dataset.split must be one of {', '.join(SPLITS)} or null, got {split!r}")
    fname = f"scannetv2_{split}.txt"
    for folder in (root, root.parent):
        listing = folder / fname
        if listing.is_file():
            return {ln.strip() for ln in listing.read_text(errors="replace").split() if ln.strip()}
    raise InputError(
        f"dataset.split={split}: {fname} not found in {root} or {root.parent} (copy it from "
        "ScanNet's Tasks/Benchmark/ folder, or leave dataset.split null)"
    )


def scene_folder(root: Path, scene: int | str | None, split: str | None) -> Path:
    """Resolve ``root`` (a scene folder or a ``scans/`` folder of scenes) to one scene folder."""
    if not root.is_dir():
        raise InputError(f"dataset.root: {root} is not a folder")
    return choose_sequence(
        root,
        scene,
        split,
        is_scene_folder,
        "scenes",
        in_split=_split_scenes,
        neither="a ScanNet scene export (color/, depth/, pose/, intrinsic/) nor a folder of "
        "them (scene0000_00/, ...)",
    )


def numbered_files(folder: Path, suffixes: Sequence[str]) -> dict[int, Path]:
    """``{N: path}`` of the files ``N<suffix>`` in ``folder`` (other files are ignored).

    Raises:
        InputError: when ``folder`` does not exist.
    """
    if not folder.is_dir():
        raise InputError(f"{folder}: folder not found; is this a ScanNet export?")
    out: dict[int, Path] = {}
    for p in folder.iterdir():
        if p.stem.isdigit() and p.suffix.lower() in suffixes and p.is_file():
            out.setdefault(int(p.stem), p)
    return out


def read_intrinsics(path: Path) -> np.ndarray:
    """A 3x3 pinhole matrix from ScanNet's 4x4 intrinsics file (a plain 3x3 file is accepted).

    Raises:
        InputError: naming the file when it is missing or holds neither 16 nor 9 numbers.
    """
    if not path.is_file():
        raise InputError(
            f"{path}: intrinsics file not found; a ScanNet export has intrinsic/"
            "intrinsic_color.txt and intrinsic/intrinsic_depth.txt (SensReader "
            "--export_intrinsics)"
        )
    n = len(path.read_text(errors="replace").split())
    if n == 9:
        return read_matrix(path, (3, 3))
    return read_matrix(path, (4, 4))[:3, :3].copy()


def pose_is_lost(path: Path) -> bool:
    """Whether the pose file holds a matrix with ``-inf`` / NaN entries (unreadable: ``False``).

    Unreadable or malformed files are left to :meth:`FileScene.get_frame`, which names them.
    """
    try:
        pose = read_matrix(path, (4, 4))
    except InputError:
        return False
    return not bool(np.all(np.isfinite(pose)))


def default_gt_mesh(folder: Path) -> Path | None:
    """``<scene>_vh_clean_2.ply`` in ``folder`` (or the only ``*_vh_clean_2.ply``), if any."""
    own = folder / f"{folder.name}_vh_clean_2.ply"
    if own.is_file():
        return own
    found = sorted(folder.glob("*_vh_clean_2.ply"))
    return found[0] if len(found) == 1 else None


class ScanNet(FileScene):
    """A scene of the ScanNet export layout (``color/``, ``depth/``, ``pose/``, ``intrinsic/``).

    Colour and depth keep their own resolutions and calibrations (``intrinsic_color.txt`` goes to
    ``RGBDFrame.color_intrinsics``); they share the pose. Frames are sorted by number (``10``
    after ``9``). Frames whose pose is ``-inf`` / NaN (ScanNet's mark of lost tracking) stay in
    the scene: :meth:`get_frame` raises :class:`InputError` for them, so that streaming skips and
    counts them, and :attr:`invalid_pose_frames` lists them from the start.

    Args:
        root: a scene folder (holding ``color/``, ``depth/``, ``pose/``, ``intrinsic/``), or a
            folder of scene folders (ScanNet's ``scans/``), from which ``scene`` picks one.
        scene: in a folder of scenes: an index into the sorted (split's) scene names, or a name
            (``scene0000_00``); ``None`` (or 0) when ``root`` is a scene folder.
        split: ``train``, ``val`` or ``test``: only the scenes ``scannetv2_<split>.txt`` (in
            ``root`` or its parent) lists; ``None``: all.
        stride: use every ``stride``-th frame.
        max_frames: stop after this many frames (``None``: all).
        depth_scale: raw depth units per metre (ScanNet: millimetres).
        gt_mesh: ground-truth mesh file; ``None``: ``<scene>_vh_clean_2.ply`` in the scene
            folder when it exists.

    Attributes:
        invalid_pose_frames: ids (frame numbers as text) of the selected frames whose pose is
            ``-inf`` / NaN.

    Raises:
        InputError: ``root`` missing or not a folder, colour and depth counts that differ,
            missing intrinsics files, no frames, or every frame with an invalid pose.
    """

    def __init__(
        self,
        root: str | Path,
        scene: int | str | None = None,
        split: str | None = None,
        stride: int = 1,
        max_frames: int | None = None,
        depth_scale: float = 1000.0,
        gt_mesh: str | Path | None = None,
    ) -> None:
        if root is None:
            raise InputError("dataset.root: the ScanNet reader needs the scene (or scans/) folder")
        self.root = scene_folder(Path(root).expanduser(), scene, split)
        records = select(self._find_records(), stride, max_frames)
        k_depth = read_intrinsics(self.root / "intrinsic" / "intrinsic_depth.txt")
        k_color = read_intrinsics(self.root / "intrinsic" / "intrinsic_color.txt")
        self.invalid_pose_frames: list[str] = self._invalid_poses(records)
        stem = self.root.name
        super().__init__(
            records,
            k_depth,
            first_readable_size([r.depth for r in records], "depth"),
            depth_scale,
            name=stem if stem.lower().startswith("scannet") else f"scannet-{stem}",
            color_intrinsics=k_color,
            color_size=first_readable_size([r.color for r in records], "colour"),
            gt_mesh=gt_mesh if gt_mesh else default_gt_mesh(self.root),
        )
        self._lost = set(self.invalid_pose_frames)

    def _find_records(self) -> list[FrameRecord]:
        """One record per colour image, in numeric order; counts of colour and depth checked."""
        colors = numbered_files(self.root / "color", _COLOR_EXT)
        depths = numbered_files(self.root / "depth", (".png",))
        check_counts(self.root, len(colors), len(depths))
        if not colors:
            raise InputError(f"{self.root}: no frames (color/ has no N.jpg files)")
        pose_dir = self.root / "pose"
        if not pose_dir.is_dir():
            raise InputError(f"{pose_dir}: folder not found; is this a ScanNet export?")
        return [
            FrameRecord(
                str(n),
                colors[n],
                depths.get(n, self.root / "depth" / f"{n}.png"),
                pose_dir / f"{n}.txt",
            )
            for n in sorted(colors)
        ]

    def _invalid_poses(self, records: list[FrameRecord]) -> list[str]:
        """Ids of ``records`` whose pose is lost; warns once with the count; all lost: error."""
        lost = [r.frame_id for r in records if isinstance(r.pose, Path) and pose_is_lost(r.pose)]
        if lost and len(lost) == len(records):
            raise InputError(
                f"{self.root}: all {len(records)} frames have invalid (-inf/NaN) poses; nothing "
                "can be fused"
            )
        if lost:
            shown = ", ".join(lost[:10]) + (", ..." if len(lost) > 10 else "")
            warnings.warn(
                f"{self.root}: {len(lost)} of {len(records)} frames have invalid poses and will "
                f"be skipped (pose is -inf/NaN: ScanNet's mark of lost tracking): frames {shown}",
                UserWarning,
                stacklevel=3,
            )
        return lost

    def get_frame(self, index: int) -> RGBDFrame:
        """Frame ``index``; :class:`InputError` naming the pose file when its pose is lost."""
        rec = self.records[index]
        if rec.frame_id in self._lost:
            raise InputError(f"{rec.pose}: {_LOST_POSE}")
        return super().get_frame(index)


# --------------------------------------------------------------------------------------------
# The writer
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
    idx = frame_indices(scene, stride)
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
    job = FrameExport("scannet", scene, idx, MM_PER_M, registered=False)
    with atomic_dir(root, overwrite) as tmp:
        for sub in ("color", "depth", "pose", "intrinsic"):
            (tmp / sub).mkdir()
        has_labels = False
        for i, frame in job.frames(progress):
            save_rgb(tmp / "color" / f"{i}.jpg", frame.rgb, color_size)
            save_uint16(tmp / "depth" / f"{i}.png", job.raw_depth(frame))
            pose = np.full((4, 4), -np.inf) if i in invalid else frame.camera.pose
            write_matrix(tmp / "pose" / f"{i}.txt", pose)
            if write_labels and frame.labels is not None:
                _save_labels(tmp / "label", i, frame.labels)
                has_labels = True
        calib = job.calibration
        color_cam = calib.color
        if color_size is not None:
            color_cam = color_cam.scaled(*color_size)
        intr = tmp / "intrinsic"
        write_matrix(intr / "intrinsic_color.txt", _pad4(color_cam.intrinsics))
        write_matrix(intr / "intrinsic_depth.txt", _pad4(calib.depth.intrinsics))
        write_matrix(intr / "extrinsic_color.txt", np.eye(4))
        write_matrix(intr / "extrinsic_depth.txt", np.eye(4))
        _write_scannet_info(tmp / f"{job.name}.txt", color_cam, calib.depth, len(scene))
        names = scene.class_names()
        if has_labels and names:
            (tmp / "label" / "classes.txt").write_text(
                "# value name (label/N.png holds class id + 1; 0 = unlabelled)\n"
                + "".join(f"{k + 1} {n}\n" for k, n in enumerate(names))
            )
        mesh = scene.gt_mesh()
        if mesh is not None and not mesh.is_empty:
            import open3d as o3d

            ply = tmp / f"{job.name}_vh_clean_2.ply"
            if not o3d.io.write_triangle_mesh(str(ply), mesh.to_open3d(), write_ascii=False):
                raise InputError(f"{ply}: open3d could not write the ground-truth mesh")
    job.finish()
    return Path(root)


def _save_labels(folder: Path, index: int, labels: np.ndarray) -> None:
    """``folder/<index>.png``: uint16 class id + 1 (0 = unlabelled, from id -1)."""
    lab = np.asarray(labels).astype(np.int64)
    if lab.min(initial=0) < -1 or lab.max(initial=0) >= UINT16_MAX:
        raise InputError(
            f"scannet export, frame {index}: class ids must lie in [-1, "
            f"{UINT16_MAX - 1}) to be written as uint16 id + 1"
        )
    folder.mkdir(exist_ok=True)
    save_uint16(folder / f"{index}.png", np.maximum(lab + 1, 0))


def _pad4(k: np.ndarray) -> np.ndarray:
    """A 3x3 intrinsics matrix in the top-left of a 4x4 identity (ScanNet's format)."""
    out = np.eye(4)
    out[:3, :3] = k
    return out


def _write_scannet_info(path: Path, color: Camera, depth: Camera, n_frames: int) -> None:
    """ScanNet's ``<scene>.txt`` ("key = value" lines), with an identity axis alignment."""
    rows = {
        "axisAlignment": fmt_values(np.eye(4).reshape(-1)),
        "colorHeight": str(color.height),
        "colorToDepthExtrinsics": fmt_values(np.eye(4).reshape(-1)),
        "colorWidth": str(color.width),
        "depthHeight": str(depth.height),
        "depthWidth": str(depth.width),
        "fx_color": fmt(color.fx),
        "fx_depth": fmt(depth.fx),
        "fy_color": fmt(color.fy),
        "fy_depth": fmt(depth.fy),
        "mx_color": fmt(color.cx),
        "mx_depth": fmt(depth.cx),
        "my_color": fmt(color.cy),
        "my_depth": fmt(depth.cy),
        "numColorFrames": str(n_frames),
        "numDepthFrames": str(n_frames),
        "numIMUmeasurements": "0",
        "sceneType": "Synthetic",
    }
    path.write_text("".join(f"{k} = {v}\n" for k, v in rows.items()))
