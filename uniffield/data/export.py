"""Export any :class:`~uniffield.data.base.Scene` to the on-disk layouts of real data sets.

Six layouts are written, each as its real-data reader expects it:

- ``scannet``: the folder ScanNet's ``SensReader`` produces (``color/N.jpg``, ``depth/N.png``,
  ``pose/N.txt``, ``intrinsic/*.txt``) plus the ground-truth mesh ``<name>_vh_clean_2.ply``.
- ``tum``: a TUM RGB-D sequence (``rgb/``, ``depth/``, ``rgb.txt``, ``depth.txt``,
  ``groundtruth.txt``) plus ``intrinsics.txt``.
- ``sevenscenes``: a Microsoft 7-Scenes sequence (``frame-NNNNNN.{color.png,depth.png,pose.txt}``,
  ``camera-intrinsics.txt``).
- ``redwood``: Open3D's reconstruction-system layout (``image/``, ``depth/``, ``trajectory.log``,
  ``camera_intrinsic.json``).
- ``replica``: a NICE-SLAM Replica scene (``results/frameNNNNNN.jpg``, ``results/depthNNNNNN.png``,
  ``traj.txt``, ``cam_params.json``).
- ``folder``: UniFField's generic folder layout (``rgb/``, ``depth/``, ``poses.txt``,
  ``intrinsics.txt``, ``config.yaml``; see ``docs/data.md``).

Frames keep the scene's frame index in their names (``stride`` skips frames but does not
renumber), so exports of scenes with exactly known poses test the readers. Every export is written
into a hidden temporary sibling folder and moved into place with :func:`os.replace` at the end: an
export that fails or is interrupted leaves no half-written target.

Each layout's writer lives next to its reader (``export_scannet`` in
:mod:`uniffield.data.scannet`, ``export_tum`` in :mod:`uniffield.data.tum`, ...), built from the
pieces in :mod:`uniffield.data.writing`; this module dispatches between them and re-exports them.

Example::

    from uniffield.data.export import export_scene
    export_scene(scene, "exports/scene0", "scannet", stride=2)
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any

from uniffield.data.base import Scene
from uniffield.data.folder import export_folder
from uniffield.data.redwood import export_redwood
from uniffield.data.replica import export_replica
from uniffield.data.scannet import SCANNET_COLOR_SIZE, export_scannet
from uniffield.data.sevenscenes import export_sevenscenes
from uniffield.data.tum import TUM_DEPTH_OFFSET as TUM_DEPTH_OFFSET  # public, not in __all__
from uniffield.data.tum import TUM_DEPTH_SCALE, TUM_START_TIME, export_tum, tum_timestamps
from uniffield.data.tum import TUM_GT_OFFSET as TUM_GT_OFFSET
from uniffield.data.writing import ExportExistsError, depth_to_uint16
from uniffield.errors import InputError

__all__ = [
    "LAYOUTS",
    "SCANNET_COLOR_SIZE",
    "TUM_DEPTH_SCALE",
    "TUM_START_TIME",
    "ExportExistsError",
    "depth_to_uint16",
    "export_folder",
    "export_redwood",
    "export_replica",
    "export_scannet",
    "export_scene",
    "export_sevenscenes",
    "export_tum",
    "tum_timestamps",
]

_ALIASES = {
    "7scenes": "sevenscenes",
    "7-scenes": "sevenscenes",
    "tum_rgbd": "tum",
    "tum-rgbd": "tum",
}

#: Layout name -> export function.
LAYOUTS: dict[str, Callable[..., Path]] = {
    "folder": export_folder,
    "redwood": export_redwood,
    "replica": export_replica,
    "scannet": export_scannet,
    "sevenscenes": export_sevenscenes,
    "tum": export_tum,
}


def export_scene(
    scene: Scene,
    root: str | Path,
    layout: str,
    *,
    stride: int = 1,
    overwrite: bool = False,
    progress: bool = False,
    **options: Any,
) -> Path:
    """Export ``scene`` to ``root`` in one of the :data:`LAYOUTS`.

    Args:
        scene: any :class:`~uniffield.data.base.Scene`.
        root: target folder; written atomically (temporary sibling, then :func:`os.replace`).
        layout: ``"scannet"``, ``"sevenscenes"`` (alias ``"7scenes"``), ``"tum"``,
            ``"redwood"``, ``"replica"`` or ``"folder"``.
        stride: export every ``stride``-th frame; names keep the scene's frame index.
        overwrite: replace an existing non-empty ``root``.
        progress: show a ``rich`` progress bar.
        **options: layout-specific keywords (see :func:`export_scannet`, :func:`export_tum`,
            :func:`export_sevenscenes`, :func:`export_redwood`, :func:`export_replica`,
            :func:`export_folder`).

    Returns:
        The target folder.

    Raises:
        InputError: unknown layout or option, or data the layout cannot represent.
        ExportExistsError: ``root`` is not empty and ``overwrite`` is false.
    """
    key = str(layout).strip().lower()
    key = _ALIASES.get(key, key)
    if key not in LAYOUTS:
        raise InputError(
            f"unknown export layout {layout!r}; available: {', '.join(sorted(LAYOUTS))}"
        )
    fn = LAYOUTS[key]
    params = inspect.signature(fn).parameters
    allowed = sorted(p for p in params if params[p].kind is inspect.Parameter.KEYWORD_ONLY)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise InputError(
            f"export layout {key!r}: unknown option(s) {unknown}; available: {', '.join(allowed)}"
        )
    return fn(scene, root, stride=stride, overwrite=overwrite, progress=progress, **options)
