"""Reader and writer of the Microsoft 7-Scenes layout (``frame-NNNNNN.{color,depth,pose}.*``).

:class:`SevenScenes` reads a sequence folder (or a scene folder of ``seq-NN`` sequences),
:func:`export_sevenscenes` writes any scene as a sequence folder.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.files import (
    FileScene,
    FrameRecord,
    choose_sequence,
    explicit_pinhole,
    find_calibration,
    first_readable_size,
    require_root,
    select,
)
from uniffield.data.io import read_matrix
from uniffield.data.writing import (
    MM_PER_M,
    FrameExport,
    atomic_dir,
    frame_indices,
    image_format,
    save_rgb,
    save_uint16,
    write_matrix,
)
from uniffield.errors import InputError

logger = logging.getLogger(__name__)

#: The Kinect depth camera of 7-Scenes (the data set's documented calibration).
DEFAULT_INTRINSICS = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
DEFAULT_TEXT = "7-Scenes Kinect calibration (fx=585 fy=585 cx=320 cy=240)"
INTRINSICS_FILE = "camera-intrinsics.txt"
_FRAME_RE = re.compile(r"^frame-(\d+)\.pose\.txt$")
#: The raw depth that means "no measurement" in 7-Scenes, besides 0.
_NO_DEPTH = 65535


def _is_sequence(folder: Path) -> bool:
    return any(folder.glob("frame-*.pose.txt"))


def _split_sequences(root: Path, split: str) -> set[str]:
    """The ``seq-NN`` folders ``TrainSplit.txt`` / ``TestSplit.txt`` list (``sequence1``)."""
    if split not in ("train", "test"):
        raise InputError(f"dataset.split must be train, test or null, got {split!r}")
    listing = root / f"{split.capitalize()}Split.txt"
    if not listing.is_file():
        raise InputError(f"dataset.split={split}: {listing} not found")
    text = listing.read_text(errors="replace")
    return {f"seq-{int(m.group(1)):02d}" for m in re.finditer(r"sequence(\d+)", text)}


class SevenScenes(FileScene):
    """A 7-Scenes sequence folder.

    Args:
        root: folder holding ``frame-NNNNNN.color.png`` (or ``.jpg``),
            ``frame-NNNNNN.depth.png`` (uint16 mm, 0 and 65535 = no measurement),
            ``frame-NNNNNN.pose.txt`` (4x4 camera-to-world) and optionally
            ``camera-intrinsics.txt`` (3x3), looked for in the sequence folder, then in its
            parent (the scene folder: the 3DMatch / SUN3D layout); without one the documented
            Kinect calibration is used with a warning.
            ``root`` may also be a scene folder of the original data set, holding ``seq-NN``
            sequence folders (and ``TrainSplit.txt`` / ``TestSplit.txt``); then ``scene`` and
            ``split`` pick the sequence.
        scene: which sequence of a scene folder: an index into the (split's) sorted sequences,
            or a folder name (``seq-01``); ``None`` when ``root`` is a sequence folder.
        split: ``train`` or ``test``: only the sequences ``TrainSplit.txt`` / ``TestSplit.txt``
            list (``sequence1`` means ``seq-01``); ``None``: all sequences.
        stride: use every ``stride``-th frame.
        max_frames: stop after this many frames (``None``: all).
        depth_scale: raw depth units per metre.
        gt_mesh: optional ground-truth mesh file.
        fx: explicit focal length in x, pixels (all four of ``fx``, ``fy``, ``cx``, ``cy`` or
            none); they take precedence over ``camera-intrinsics.txt``.
        fy: explicit focal length in y, pixels.
        cx: explicit principal point x, pixels.
        cy: explicit principal point y, pixels.
        strict: a missing ``camera-intrinsics.txt`` (and no ``fx`` ... ``cy``) is an error
            instead of a warning and the default calibration.

    Attributes:
        intrinsics_source: where the calibration came from (a file, the dataset keys, or the
            default).
    """

    def __init__(
        self,
        root: str | Path,
        scene: int | str | None = None,
        split: str | None = None,
        stride: int = 1,
        max_frames: int | None = None,
        depth_scale: float = 1000.0,
        gt_mesh: str | None = None,
        fx: float | None = None,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        strict: bool = False,
    ) -> None:
        k_explicit = explicit_pinhole({"fx": fx, "fy": fy, "cx": cx, "cy": cy})
        base = require_root(root, "7-Scenes", "a sequence folder (frame-NNNNNN.pose.txt, ...)")
        self.root = choose_sequence(
            base,
            scene,
            split,
            _is_sequence,
            "7-Scenes sequences",
            in_split=_split_sequences,
            neither="a 7-Scenes sequence (frame-NNNNNN.pose.txt files) nor a folder of them "
            "(seq-01/, ...)",
        )
        ids = sorted(
            m.group(1) for f in self.root.iterdir() if (m := _FRAME_RE.match(f.name)) is not None
        )
        if not ids:
            raise InputError(
                f"{self.root}: no frame-NNNNNN.pose.txt files; is this a 7-Scenes folder?"
            )
        records = [self._record(i) for i in select(ids, stride, max_frames)]
        k = self._intrinsics(k_explicit, bool(strict))
        stem = self.root.name
        super().__init__(
            records,
            k,
            first_readable_size([r.depth for r in records], "depth"),
            depth_scale,
            name=stem if stem.lower().startswith("7scenes") else f"7scenes-{stem}",
            invalid_depth=(0, _NO_DEPTH),
            gt_mesh=gt_mesh,
        )

    def _intrinsics(self, explicit: np.ndarray | None, strict: bool) -> np.ndarray:
        """Explicit keys, else the first ``camera-intrinsics.txt`` found, else the default."""
        if explicit is not None:
            self.intrinsics_source = "dataset.fx/fy/cx/cy"
            logger.info("7-Scenes: intrinsics from dataset.fx, fy, cx, cy")
            return explicit
        # the sequence folder, then its parent: 3DMatch / SUN3D keep one file per scene, and a
        # dataset.root that is a scene folder of seq-NN is that parent
        kfile = find_calibration(
            [self.root / INTRINSICS_FILE, self.root.parent / INTRINSICS_FILE],
            reader="7-Scenes",
            what=INTRINSICS_FILE,
            default=DEFAULT_TEXT,
            hint="put camera-intrinsics.txt next to the frames or set dataset.fx, fy, cx, cy",
            strict=strict,
        )
        if kfile is None:
            self.intrinsics_source = "the default " + DEFAULT_TEXT
            return DEFAULT_INTRINSICS.copy()
        self.intrinsics_source = str(kfile)
        return read_matrix(kfile, (3, 3))

    def _record(self, fid: str) -> FrameRecord:
        base = self.root / f"frame-{fid}"
        color = Path(f"{base}.color.png")  # the original data set; the shared copy has .jpg
        if not color.is_file():
            color = Path(f"{base}.color.jpg")
        return FrameRecord(
            f"frame-{fid}", color, Path(f"{base}.depth.png"), Path(f"{base}.pose.txt")
        )


# --------------------------------------------------------------------------------------------
# The writer
# --------------------------------------------------------------------------------------------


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
    :class:`SevenScenes` assumes.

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
    idx = frame_indices(scene, stride)
    ext = image_format(color_format)
    if ext not in ("png", "jpg"):
        raise InputError(f"color_format must be 'png' or 'jpg', got {color_format!r}")
    if idx[-1] > 999_999:
        raise InputError("7-Scenes names frames with 6 digits; the scene has too many frames")
    # 65535 means "no measurement" in 7-Scenes, so the largest depth written is 65534 mm.
    job = FrameExport("sevenscenes", scene, idx, MM_PER_M, _NO_DEPTH - 1, title="7-scenes")
    with atomic_dir(root, overwrite) as tmp:
        for i, frame in job.frames(progress):
            base = f"frame-{i:06d}"
            save_rgb(tmp / f"{base}.color.{ext}", frame.rgb)
            save_uint16(tmp / f"{base}.depth.png", job.raw_depth(frame))
            write_matrix(tmp / f"{base}.pose.txt", frame.camera.pose, sci=True)
        write_matrix(tmp / "camera-intrinsics.txt", job.calibration.depth.intrinsics, sci=True)
    job.finish()
    return Path(root)
