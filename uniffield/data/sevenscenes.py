"""Reader for the Microsoft 7-Scenes layout (``frame-NNNNNN.{color.png,depth.png,pose.txt}``)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.io import read_depth_png, read_matrix, read_rgb
from uniffield.errors import InputError
from uniffield.types import Camera, RGBDFrame

#: The Kinect depth camera of 7-Scenes (the data set's documented calibration).
DEFAULT_INTRINSICS = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
_FRAME_RE = re.compile(r"^frame-(\d+)\.pose\.txt$")


class SevenScenes(Scene):
    """A 7-Scenes sequence folder.

    Args:
        root: folder holding ``frame-NNNNNN.color.png`` (or ``.jpg``),
            ``frame-NNNNNN.depth.png`` (uint16 mm, 0 and 65535 = no measurement),
            ``frame-NNNNNN.pose.txt`` (4x4 camera-to-world) and
            optionally ``camera-intrinsics.txt`` (3x3; the documented Kinect calibration otherwise).
        stride: use every ``stride``-th frame.
        max_frames: stop after this many frames (``None``: all).
        depth_scale: raw depth units per metre.
    """

    def __init__(
        self,
        root: str | Path,
        stride: int = 1,
        max_frames: int | None = None,
        depth_scale: float = 1000.0,
        **_: object,
    ) -> None:
        if root is None:
            raise InputError("dataset.root: the 7-Scenes reader needs the sequence folder")
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise InputError(f"dataset.root: {self.root} is not a folder")
        if stride < 1:
            raise InputError(f"dataset.stride must be >= 1, got {stride}")
        ids = sorted(
            m.group(1) for f in self.root.iterdir() if (m := _FRAME_RE.match(f.name)) is not None
        )
        if not ids:
            raise InputError(
                f"{self.root}: no frame-NNNNNN.pose.txt files; is this a 7-Scenes folder?"
            )
        ids = ids[::stride]
        if max_frames is not None:
            ids = ids[: int(max_frames)]
        self.ids = ids
        self.depth_scale = float(depth_scale)
        stem = self.root.name
        self.name = stem if stem.lower().startswith("7scenes") else f"7scenes-{stem}"
        kfile = self.root / "camera-intrinsics.txt"
        self.intrinsics = read_matrix(kfile, (3, 3)) if kfile.exists() else DEFAULT_INTRINSICS

    def __len__(self) -> int:
        return len(self.ids)

    def get_frame(self, index: int) -> RGBDFrame:
        fid = self.ids[index]
        base = self.root / f"frame-{fid}"
        pose_file = Path(f"{base}.pose.txt")
        pose = read_matrix(pose_file, (4, 4))
        depth = read_depth_png(f"{base}.depth.png", self.depth_scale, invalid=(0, 65535))
        color = Path(f"{base}.color.png")  # the original data set; the shared copy has .jpg
        rgb = read_rgb(color if color.is_file() else f"{base}.color.jpg")
        h, w = depth.shape
        try:
            camera = Camera(self.intrinsics, w, h, pose)
            return RGBDFrame(rgb=rgb, depth=depth, camera=camera, frame_id=f"frame-{fid}")
        except InputError as e:
            raise InputError(f"{pose_file.parent / ('frame-' + fid)}: {e}") from None
