"""``uniffield demo``: what the learned field is for, beside classical fusion of the same frames.

On an unseen synthetic test scene (``conf/demo.yaml``), the learned field of the shipped
checkpoint runs twice through :func:`uniffield.commands.fuse.run_learned`, each run with the
classical fusion of the same frames on the same grid (``eval.baseline``) and both scored on
held-out views (``eval``, ``docs/metrics.md``):

- ``sparse/``: few reference views (``demo.reference_every``: every r-th frame integrated, all
  the others held out as novel views): where the network completes what fusion misses;
- ``dense/``: every frame but each ``demo.holdout_every``-th: where the field must at least
  match classical fusion (the do-no-harm gate, ``model.prior_weight``).

Each run writes the outputs of ``uniffield fuse`` with a checkpoint (meshes coloured by rgb and
by each uncertainty, ``mesh_classical.ply``, held-out panels, the saved field, ``metrics.json``)
into its folder; the demo prints the two side by side and writes ``summary.json``.
``model.checkpoint=null`` runs the classical fusion pipeline instead.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf, open_dict

from uniffield.commands.common import learned, run_dir, say
from uniffield.commands.fuse import run_classical, run_learned
from uniffield.errors import ConfigError

#: (label, metric of the learned field, metric of classical fusion or None, format)
ROWS = (
    ("mesh F-score", "mesh/fscore", "mesh/classical_fscore", "{:.3f}"),
    ("held-out PSNR (dB)", "heldout/psnr", "heldout/classical_psnr", "{:.2f}"),
    # with view colour (model.view_colour, on by default): the colour head's own colour, and
    # the classical mesh coloured by the same frames (what of the gain is the views')
    (
        "held-out PSNR (dB): learned with the head's colour, classical with the views'",
        "heldout/field_colour_psnr",
        "heldout/classical_views_psnr",
        "{:.2f}",
    ),
    ("held-out SSIM", "heldout/ssim", "heldout/classical_ssim", "{:.3f}"),
    ("held-out depth L1 (m)", "heldout/depth_l1", "heldout/classical_depth_l1", "{:.3f}"),
    ("coverage", "heldout/coverage", "heldout/classical_coverage", "{:.2f}"),
    # the uncertainties (classical fusion has none): rank correlation with the held-out errors
    ("Spearman u_rgb_total / colour error", "heldout/spearman_u_rgb_total", None, "{:.2f}"),
    ("Spearman u_depth / depth error", "heldout/spearman_u_depth", None, "{:.2f}"),
)


def settings(cfg: DictConfig) -> list[tuple[str, dict[str, int]]]:
    """The demo's two runs: ``(name, eval overrides)``; the dense run also renders the
    ``render.views`` novel-view panels (every head, the feature's PCA and each uncertainty
    beside its error)."""
    d = cfg.get("demo") or {}
    r, k = d.get("reference_every", 6), d.get("holdout_every", 5)
    for key, v in (("demo.reference_every", r), ("demo.holdout_every", k)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 2:
            raise ConfigError(f"{key} must be an integer >= 2, got {v!r}")
    return [
        ("sparse", {"reference_every": int(r), "holdout_every": 0}),
        ("dense", {"holdout_every": int(k), "reference_every": 0}),
    ]


def demo_query(cfg: DictConfig, out: Path) -> dict[str, Any]:
    """The language query of the dense field (``demo.query``: a text, ``auto``: the class of
    the scene's largest object, ``null``: none): its files in ``out/query`` and the top answer,
    with whether it lies within 0.5 m of an instance of that class
    (:func:`uniffield.eval.queries.success`)."""
    from uniffield import plugins
    from uniffield.commands.query import answers, write_answer
    from uniffield.eval.queries import STRUCTURE, success
    from uniffield.field import FeatureField

    text = (cfg.get("demo") or {}).get("query", "auto")
    path = out / "dense" / "field.uff"
    if text in (None, "none") or not path.is_file():
        return {}
    field = FeatureField.load(path)
    if not field.model.feature_dim:
        return {}
    scene = plugins.registries().build("dataset", OmegaConf.to_container(cfg.dataset, resolve=True))
    objects = [o for o in getattr(scene, "objects", list)() if o.class_name not in STRUCTURE]
    if text == "auto":
        if not objects:
            return {}
        text = max(objects, key=lambda o: float(np.prod(o.bbox_max - o.bbox_min))).class_name
    result = field.query_text(str(text), where=str(path))
    write_answer(field, result, out / "query")
    best = result.best
    hit = success(None if best is None else best.centre, (str(text),), objects)
    say(f"uniffield demo: where is the {text}? (the dense field, query/)\n{answers(result)}")
    if objects:
        say(f"  the top answer is {'within' if hit else 'not within'} 0.5 m of a {text}")
    return {"text": str(text), "top": best.to_dict() if best else None, "success": hit}


def _fmt(fmt: str, v: Any) -> str:
    return fmt.format(v) if isinstance(v, (int, float)) else "-"


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield demo``: the learned field of ``model.checkpoint`` (default ``shipped``) on
    sparse and dense views beside classical fusion, or with ``model.checkpoint=null`` classical
    fusion alone."""
    if not learned(cfg):
        return run_classical(cfg, "demo")
    out = run_dir(cfg)
    results: dict[str, dict[str, Any]] = {}
    for name, ev in settings(cfg):
        sub = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
        with open_dict(sub):
            sub.eval = {**(sub.get("eval") or {}), **ev}
            if name != "dense":
                sub.render.views = 0
        results[name] = run_learned(sub, f"demo ({name})", out / name)
    lines = [
        "| | " + " | ".join(f"{n} learned | {n} classical" for n in results) + " |",
        "|---|" + "---|---|" * len(results),
    ]
    for label, ours, base, fmt in ROWS:
        cells = [
            f"{_fmt(fmt, r.get(ours))} | {_fmt(fmt, r.get(base) if base else None)}"
            for r in results.values()
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    frames = ", ".join(
        f"{n}: {r.get('field/frames')} frames integrated, {r.get('heldout/frames')} held out"
        for n, r in results.items()
    )
    say(f"uniffield demo: the learned field beside classical fusion of the same frames ({frames})")
    say("\n".join(lines))
    keys = [k for _, a, b, _ in ROWS for k in (a, b) if k]
    summary = {n: {k: r.get(k) for k in keys} for n, r in results.items()}
    from uniffield.io_utils import atomic_write_text

    found = demo_query(cfg, out)
    if found:
        summary["query"] = found
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    say(f"uniffield demo: outputs in {out.resolve()} (sparse/, dense/, query/, summary.json)")
    return {f"{n}/{k}": v for n, r in results.items() for k, v in r.items()}
