"""A key-frame backend built on uniffield's dense backend."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from uniffield.backends.dense import DenseBackend
from uniffield.errors import ConfigError
from uniffield.types import RGBDFrame


def pose_change(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Translation (metres) and rotation angle (degrees) between two camera-to-world poses."""
    t = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    r = a[:3, :3].T @ b[:3, :3]
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    return t, math.degrees(math.acos(cos))


class KeyframeBackend(DenseBackend):
    """Dense TSDF fusion of key frames only.

    Args:
        min_translation: fuse a frame when the camera moved at least this far (metres) ...
        min_rotation_deg: ... or turned at least this much (degrees) since the last fused frame.
        **kwargs: passed to :class:`uniffield.backends.dense.DenseBackend`.
    """

    def __init__(
        self, min_translation: float = 0.05, min_rotation_deg: float = 5.0, **kwargs: Any
    ) -> None:
        if min_translation < 0 or min_rotation_deg < 0:
            raise ConfigError(
                "backend=example: min_translation and min_rotation_deg must be >= 0, got "
                f"{min_translation}, {min_rotation_deg}"
            )
        super().__init__(**kwargs)
        self.min_translation = float(min_translation)
        self.min_rotation_deg = float(min_rotation_deg)
        self.last_keyframe_pose: np.ndarray | None = None
        #: frames passed over because they were too close to the last key frame
        self.frames_skipped = 0

    def integrate(self, frame: RGBDFrame) -> None:
        pose = frame.camera.pose
        if self.last_keyframe_pose is not None:
            t, r = pose_change(self.last_keyframe_pose, pose)
            if t < self.min_translation and r < self.min_rotation_deg:
                self.frames_skipped += 1
                return
        super().integrate(frame)
        self.last_keyframe_pose = pose.copy()
