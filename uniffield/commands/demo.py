"""``uniffield demo``: the main job on an unseen synthetic test scene.

The scene's frames stream into the learned field of the shipped checkpoint (``conf/demo.yaml``
sets the scene, its resolution and noise, and three novel views); the outputs are those of
``uniffield fuse`` with a checkpoint (:func:`uniffield.commands.fuse.run_learned`): meshes
coloured by rgb and by each uncertainty, novel-view panels, the saved field, ``metrics.json``.
``model.checkpoint=null`` runs the classical fusion pipeline instead.
"""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig

from uniffield.commands.common import learned
from uniffield.commands.fuse import run_classical, run_learned


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield demo``: the learned field of ``model.checkpoint`` (default ``shipped``), or
    with ``model.checkpoint=null`` classical fusion."""
    return run_learned(cfg, "demo") if learned(cfg) else run_classical(cfg, "demo")
