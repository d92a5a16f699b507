"""Deprecated: the subcommands moved to :mod:`uniffield.commands` (one module per subcommand).

This module re-exports the names it held for one release, so that code importing them keeps
working; import from :mod:`uniffield.commands.common` / ``.fuse`` / ... instead.
"""

from __future__ import annotations

from uniffield.commands.common import (  # noqa: F401
    FrameStream,
    frame_indices,
    log,
    novel_cameras,
    points_in_grid,
    resolve_grid,
    run_dir,
    stream_frames,
)
from uniffield.commands.demo import run as run_demo  # noqa: F401
from uniffield.commands.export import run as run_export  # noqa: F401
from uniffield.commands.fuse import (  # noqa: F401
    FuseResult,
    fuse_scene,
    render_views,
    score_mesh,
)
from uniffield.commands.fuse import run as run_fuse  # noqa: F401
from uniffield.commands.mesh import run as run_mesh  # noqa: F401
from uniffield.commands.render import run as run_render  # noqa: F401
from uniffield.commands.train import run as run_train  # noqa: F401
