"""Deprecated: the learned field's subcommands moved to :mod:`uniffield.commands` (``fuse``,
``render``, ``mesh``, ``demo``; cameras and checkpoints in ``commands.common``, panels in
``commands.panels``). This module re-exports the names it held for one release."""

from __future__ import annotations

from uniffield.commands.common import (  # noqa: F401
    camera_from_dict,
    camera_to_dict,
    checkpoint_path,
    load_cameras,
    shipped_checkpoint,
)
from uniffield.commands.fuse import MESH_COLORINGS  # noqa: F401
from uniffield.commands.fuse import run_learned as run_field_fuse  # noqa: F401
from uniffield.commands.mesh import run as run_mesh  # noqa: F401
from uniffield.commands.panels import feature_pca, render_panels  # noqa: F401
from uniffield.commands.render import run as run_render  # noqa: F401
