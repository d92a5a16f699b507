"""``uniffield mesh field=<file.uff> [color=...] [extend=K]``: the mesh of a saved learned field,
coloured by rgb or an uncertainty."""

from __future__ import annotations

import time
from typing import Any

from omegaconf import DictConfig

from uniffield.commands.common import load_field, mesh_extend, run_dir, say


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield mesh field=<file> [color=rgb|u_tsdf|u_rgb|u_feature] [extend=K]``: the
    decoded-TSDF mesh of a saved field (``extend``: see :meth:`FeatureField.mesh`), coloured by
    rgb or an uncertainty, as ``mesh_<color>.ply``."""
    from uniffield.geometry.mesh import write_ply
    from uniffield.io_utils import write_metrics

    out = run_dir(cfg)
    field = load_field(cfg, "mesh")
    colors = [str(c) for c in (cfg.color if not isinstance(cfg.color, str) else [cfg.color])]
    t0 = time.perf_counter()
    mesh = field.mesh(color=None, extend=mesh_extend(cfg.get("extend"), "extend"))
    metrics: dict[str, Any] = {
        "mesh/extract_s": time.perf_counter() - t0,
        "mesh/vertices": len(mesh.vertices),
    }
    for c in colors:
        t0 = time.perf_counter()
        write_ply(field.colorize(mesh, c), out / f"mesh_{c}.ply")
        metrics[f"mesh/{c}_s"] = time.perf_counter() - t0  # colouring and writing
    write_metrics(out / "metrics.json", metrics)
    say(
        f"uniffield mesh: {metrics.get('mesh/vertices', 0)} vertices from {cfg.field}; "
        f"outputs in {out.resolve()} ({', '.join(f'mesh_{c}.ply' for c in colors)})"
    )
    return metrics
