"""The dataset interface: a dataset yields :class:`Scene` objects; a scene yields frames."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from typing import Any

import numpy as np

from uniffield.errors import InputError
from uniffield.types import Camera, Mesh, RGBDFrame


class Scene(ABC):
    """One scan: an indexable sequence of posed RGB-D frames and what is known about it.

    Subclasses implement :meth:`__len__` and :meth:`get_frame`; the rest has defaults.
    """

    #: A short, file-name-safe name ("synthetic-test-0000", "7scenes-redkitchen").
    name: str = "scene"

    @abstractmethod
    def __len__(self) -> int:
        """Number of frames."""

    @abstractmethod
    def get_frame(self, index: int) -> RGBDFrame:
        """Frame ``index`` (0-based). Raises :class:`uniffield.errors.InputError` on bad data."""

    def check_index(self, index: Any) -> int:
        """``index`` as an ``int`` in ``[0, len(self))``.

        Raises:
            InputError: naming the scene, for a non-integer or out-of-range index.
        """
        if isinstance(index, bool) or not isinstance(index, int | np.integer):
            raise InputError(f"{self.name}: frame index must be an integer, got {index!r}")
        if not 0 <= index < len(self):
            raise InputError(f"{self.name}: frame index {index} out of range [0, {len(self)})")
        return int(index)

    def __iter__(self) -> Iterator[RGBDFrame]:
        for i in range(len(self)):
            yield self.get_frame(i)

    def gt_mesh(self) -> Mesh | None:
        """Ground-truth mesh, when the data set has one."""
        return None

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Axis-aligned scene bounds ``(lower, upper)`` in metres, when the data set knows them."""
        return None

    def render_view(self, camera: Camera) -> dict[str, np.ndarray] | None:
        """Ground truth at any camera, when the data set can render it (synthetic scenes).

        Returns:
            ``rgb`` (H, W, 3) float32 in [0, 1] and ``depth`` (H, W) float32 z-depth in metres
            (0 = no surface), or ``None``.
        """
        return None

    def class_names(self) -> list[str] | None:
        """Names of the class ids used in frame labels and mesh face labels, when labelled."""
        return None
