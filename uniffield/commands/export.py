"""``uniffield export layout=<scannet|tum|sevenscenes|redwood|replica|folder>``: write a scene
(default: a synthetic one) in a real-data layout, with its ground-truth mesh."""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig

from uniffield.commands.common import run_dir, say
from uniffield.errors import ConfigError


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield export``: write the configured scene in ``layout`` under ``out/<layout>``."""
    from omegaconf import OmegaConf

    from uniffield import plugins
    from uniffield.data.export import export_scene
    from uniffield.geometry.mesh import write_ply

    out = run_dir(cfg)
    scene = plugins.registries().build("dataset", cfg.dataset)
    options = OmegaConf.to_container(cfg.options, resolve=True) if cfg.options else {}
    if not isinstance(options, dict):
        raise ConfigError(f"options must be a mapping of layout keywords, got {options!r}")
    target = export_scene(
        scene,
        out / str(cfg.layout),
        str(cfg.layout),
        stride=int(cfg.stride),
        progress=bool(cfg.progress),
        **{str(k): v for k, v in options.items()},
    )
    mesh = scene.gt_mesh() if cfg.gt_mesh else None
    if mesh is not None:
        write_ply(mesh, out / "gt_mesh.ply")
    say(f"uniffield export: {scene.name} written as {cfg.layout} to {target.resolve()}")
    if mesh is not None:
        say(f"uniffield export: ground-truth mesh in {(out / 'gt_mesh.ply').resolve()}")
    return {"export/frames": len(range(0, len(scene), int(cfg.stride)))}
