"""``uniffield query "bottle on the shelf" field=<file.uff>``: where is it in the field?

Writes to ``out``: ``results.json`` (the query, its negatives and settings, the top clusters:
centre, box, score, uncertainty), ``relevancy.ply`` (the field's mesh coloured by the score),
``relevancy_<k>.png`` / ``.npy`` (2D relevancy maps of the given cameras, or one automatic view
per cluster, with ``cameras.json``), and prints the top answers.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from uniffield.commands.common import camera_to_dict, load_cameras, load_field, run_dir, say
from uniffield.errors import ConfigError


def settings_of(cfg: DictConfig) -> Any:
    from uniffield.search.query import QuerySettings

    node = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(node, dict)
    return QuerySettings.from_config({str(k): v for k, v in node.items()})


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield query "<text>" field=<file>`` (or ``example=[x, y, z]``): the answer's files
    (:func:`write_answer`) and the top clusters printed."""
    from uniffield.search.query import check_query_text, query_example, query_text
    from uniffield.search.space import check_teacher, field_teacher, space_of

    if cfg.text is None and cfg.example is None:
        raise ConfigError('uniffield query: give the query, uniffield query "a red mug" field=...')
    if cfg.text is not None and cfg.example is not None:
        raise ConfigError("uniffield query: give either the text or example=[x, y, z], not both")
    settings = settings_of(cfg)
    where = f"field {cfg.field}"
    text = check_query_text(str(cfg.text)) if cfg.text is not None else None
    field = load_field(cfg, "query")
    check_teacher(field, cfg.get("teacher"), where)
    teacher = field_teacher(field, where)
    t0 = time.perf_counter()
    if text is not None:
        spec = cfg.get("text_encoder")
        spec = OmegaConf.to_container(spec, resolve=True) if OmegaConf.is_config(spec) else spec
        result = query_text(field, text, text_encoder=spec, settings=settings, where=where)
    else:
        point = list(OmegaConf.to_container(cfg.example, resolve=True))  # type: ignore[arg-type]
        result = query_example(field, point, settings=settings, where=where)
    query_s = time.perf_counter() - t0
    out = run_dir(cfg)
    cameras = load_cameras(cfg.camera) if cfg.camera is not None else None
    about = {
        "field": str(cfg.field),
        "teacher": getattr(teacher, "name", None) or type(teacher).__name__,
        "space": space_of(teacher),
        "uncertainty": (cfg.uncertainty or {}).get("name") if cfg.get("uncertainty") else None,
    }
    results = write_answer(
        field, result, out, cameras=cameras, size=(int(cfg.width), int(cfg.height)),
        fast=bool(cfg.fast), about=about, seconds={"query": round(query_s, 3)},
    )  # fmt: skip
    say(f"uniffield query: {result.query!r} in {cfg.field} ({len(result.points)} surface points)")
    say(answers(result))
    say(f"  outputs in {out.resolve()} (results.json, relevancy.ply, relevancy_*.png)")
    return results


def answers(result: Any) -> str:
    """The top clusters as printed lines."""
    if not result.clusters:
        return "  no cluster of high relevancy (try min_points=1 or relative=0.6)"
    lines = []
    for i, c in enumerate(result.clusters, 1):
        unc = "" if c.uncertainty is None else f", uncertainty {c.uncertainty:.2f}"
        lines.append(
            f"  {i}. score {c.score:.3f} at ({c.centre[0]:.2f}, {c.centre[1]:.2f}, "
            f"{c.centre[2]:.2f}) m, box {np.round(c.box_max - c.box_min, 2).tolist()} m, "
            f"{c.points} points{unc}"
        )
    return "\n".join(lines)


def write_answer(
    field: Any,
    result: Any,
    out: Path,
    cameras: list[Any] | None = None,
    size: tuple[int, int] = (320, 240),
    fast: bool = True,
    about: dict[str, Any] | None = None,
    seconds: dict[str, float] | None = None,
) -> dict[str, Any]:
    """A query's files in ``out``: ``relevancy.ply`` (the mesh coloured by the score),
    ``relevancy_<k>.png`` / ``.npy`` (the 2D maps of ``cameras``, default one automatic view per
    cluster: :func:`~uniffield.search.query.automatic_cameras`), ``cameras.json`` and
    ``results.json`` (the result, its settings, ``about`` and the ``seconds`` spent, the maps'
    included); returns what ``results.json`` holds."""
    from uniffield.eval.images import colormap, save_png
    from uniffield.geometry.mesh import write_ply
    from uniffield.io_utils import atomic_write_text
    from uniffield.search.query import automatic_cameras, relevancy_map
    from uniffield.types import Mesh

    out.mkdir(parents=True, exist_ok=True)
    mesh = result.mesh
    if mesh is None and len(result.points):  # scored at points (fused voxels): a point cloud
        mesh = Mesh(result.points, np.zeros((0, 3), np.int32))
    if mesh is not None and len(mesh.vertices):
        top = float(result.score.max()) if len(result.score) else 1.0
        write_ply(Mesh(mesh.vertices, mesh.faces, colormap(result.score, 0.0, max(top, 1e-6))),
                  out / "relevancy.ply")  # fmt: skip
    if cameras is None:
        cameras = automatic_cameras(field, result.clusters, size[0], size[1])
    t0 = time.perf_counter()
    for k, cam in enumerate(cameras):
        maps = relevancy_map(
            field, cam, result.embedding, result.negative_embeddings, result.settings, fast=fast
        )
        np.save(out / f"relevancy_{k:02d}.npy", maps["score"].astype(np.float32))
        heat = colormap(maps["score"].reshape(-1), 0.0, max(float(maps["score"].max()), 1e-6))
        heat = heat.reshape(*maps["score"].shape, 3)
        blend = np.where(maps["hit"][..., None], 0.35 * maps["rgb"] + 0.65 * heat, maps["rgb"])
        save_png(out / f"relevancy_{k:02d}.png", np.concatenate([maps["rgb"], blend], axis=1))
    maps_s = time.perf_counter() - t0
    atomic_write_text(
        out / "cameras.json", json.dumps([camera_to_dict(c) for c in cameras], indent=1) + "\n"
    )
    results = {
        **result.to_json(),
        **(about or {}),
        "settings": {
            k: (list(v) if isinstance(v, tuple) else v) for k, v in result.settings.__dict__.items()
        },
        "views": len(cameras),
        "seconds": {**(seconds or {}), "maps": round(maps_s, 3)},
    }
    atomic_write_text(out / "results.json", json.dumps(results, indent=1) + "\n")
    return results
