"""Language queries in 3D (issue 14): top-1 localisation on unseen synthetic test scenes.

For each scene (the evaluation's synthetic test scenes: 60 frames of 160x120 with depth noise,
``uniffield eval``'s ``eval.synthetic``) and each M_ref (reference frames evenly spaced along
the scan, as in ``uniffield eval``): every object class seen in the references is queried by its
name and by three paraphrases (``uniffield.eval.queries.PARAPHRASES``: a synonym, a use, an
appearance). A query succeeds when its top cluster's centre is within 0.5 m of an instance of
that class (the distance to its box). Scored for each uncertainty method (which supplies the
field's features and uncertainties at the mesh vertices) and each weighting, and, as the
no-field baseline, on the teacher's 2D features of the same reference frames back-projected
with their depth. Prints a markdown table; writes ``<out>/rows.jsonl`` (one line per query and
configuration; scenes already there are skipped on a rerun) and ``<out>/table.md``.

The field's features come two ways (column *features*): ``fused``, the field as ``uniffield
fuse`` builds it, with the teacher's features of the references fused onto the observed surface
and blended into the feature head's answers (:mod:`uniffield.field.semantic`); ``learned``, the
feature head alone (the network's prediction from its own image encoder).

The teacher is the checkpoint's label teacher at the grid a real one would have: MaskCLIP
ViT-B/16 gives 40x30 patches on a 640x480 frame, so ``--teacher-reference-width 640`` (the
default) makes its 16-pixel patch 4 pixels on the 160x120 frames (``reference_width`` of
:mod:`uniffield.teachers.label_embedding`; ``uniffield fuse
'model.teacher_fusion.teacher={reference_width:640}'`` does the same).
``--teacher-reference-width 0`` keeps the checkpoint's teacher as it trained (16 frame pixels:
10x8 patches, four times coarser than any real teacher's); ``--teacher-patch N`` sets the
patch. Both change the features fused and the baseline's, not the checkpoint.

Usage::

    OMP_NUM_THREADS=1 python bench/query.py [--scenes 10] [--m-ref 10 50] \
        [--methods heteroscedastic mc_dropout ensemble indicator_only random] \
        [--weightings none spatial product] [--features fused learned] \
        [--learned-methods heteroscedastic] [--teacher-reference-width 640] \
        [--teacher-patch 16] [--checkpoint shipped] \
        [--split test] [--set top_fraction=0.02 ...] [--teacher-fusion subdivide=4] \
        [--out runs/bench_query]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
METHODS = ("heteroscedastic", "mc_dropout", "ensemble", "indicator_only", "random")
WEIGHTINGS = ("none", "spatial", "product")
FEATURES = ("fused", "learned")


def method_of(name: str) -> Any:
    from omegaconf import OmegaConf

    from uniffield import plugins

    if name == "heteroscedastic":
        return None
    node = OmegaConf.to_container(OmegaConf.load(REPO / f"uniffield/conf/uncertainty/{name}.yaml"))
    return plugins.registries().build("uncertainty", node)


def query_rows(
    common: dict[str, Any],
    queries: list[Any],
    embeddings: dict[str, Any],
    objects: list[Any],
    settings: Any,
    voxel: float,
    points: Any,
    features: Any,
    u_tsdf: Any = None,
    u_feature: Any = None,
    weightings: tuple[str, ...] | list[str] | None = None,
) -> list[dict]:
    """One row per query and weighting (default ``settings.weighting``): whether its top
    cluster on ``features`` at ``points`` finds its class, with ``common`` (scene, M_ref,
    method). The relevancy of a query is computed once for all weightings, and the weights
    once for all queries (what :func:`uniffield.search.query.score` discounts it by)."""
    import numpy as np

    from uniffield.eval.queries import success
    from uniffield.search.query import clusters_of
    from uniffield.search.relevancy import confidence, relevancy, unit, weighted

    weightings = [settings.weighting] if weightings is None else list(weightings)
    per = {}
    for w in weightings:
        s_w = dataclasses.replace(settings, weighting=w)
        conf = confidence(w, u_tsdf, u_feature, s_w.normalisation, s_w.quantiles)
        per[w] = (s_w, conf)
    f = unit(np.asarray(features, np.float32))
    rows = []
    for q in queries:
        qv, _, nv = embeddings[q.text]
        rel = relevancy(f, qv, nv, settings.temperature)
        for w, (s_w, conf) in per.items():
            sc = weighted(rel, conf, s_w.discount)
            top = clusters_of(points, sc, rel, None, s_w, voxel)
            hit = success(top[0].centre if top else None, q.targets, objects)
            rows.append({**common, "weighting": w, "query": q.text, "kind": q.kind,
                         "cls": q.cls, "success": hit})  # fmt: skip
    return rows


def teacher_override(args: argparse.Namespace, module: Any) -> dict[str, Any]:
    """``--teacher-patch`` and ``--teacher-reference-width`` as keys over the checkpoint's
    teacher (the reference width only for the label teacher, the one that has it)."""
    over: dict[str, Any] = {}
    if args.teacher_patch is not None:
        over["patch"] = int(args.teacher_patch)
    name = module.config["teacher"].get("name") if module.config.get("teacher") else None
    if name == "label_embedding":
        over["reference_width"] = int(args.teacher_reference_width) or None
    return over


def teacher_label(args: argparse.Namespace) -> str:
    """How the table's header names the teacher's grid."""
    patch = args.teacher_patch or "of the checkpoint"
    if args.teacher_reference_width:
        return f"patch {patch} at a reference width of {args.teacher_reference_width} pixels"
    return f"patch {patch} in frame pixels"


def scene_rows(args: argparse.Namespace, index: int, module: Any, settings: Any) -> list[dict]:
    from uniffield import plugins
    from uniffield.commands.eval import split_frames
    from uniffield.commands.fuse import scene_teacher
    from uniffield.eval.queries import backprojected_features, queries_for, seen_objects
    from uniffield.field import FeatureField
    from uniffield.search.query import embed_query, surface_points
    from uniffield.search.space import text_encoder_for
    from uniffield.training.data import scene_grid

    regs = plugins.registries()
    scene = regs.build(
        "dataset",
        {"name": "synthetic", "split": args.split, "scene": index, "num_frames": 60,
         "width": 160, "height": 120, "noise": True},
    )  # fmt: skip
    teacher = scene_teacher(module, scene, teacher_override(args, module))
    voxel = float(module.config["data"]["voxel_size"])
    grid = scene_grid(scene, voxel, int(getattr(module.model.refiner, "multiple_of", 1)))
    rows: list[dict] = []
    fused = "fused" in args.features and teacher is not None

    def new_field() -> FeatureField:
        field = FeatureField(module.model, grid, config=module.config)
        if fused:
            field.attach_teacher(teacher, **args.fusion)
        return field

    for m_ref in args.m_ref:
        ref_idx, _ = split_frames(len(scene), m_ref, 3)
        frames = [scene.get_frame(i) for i in ref_idx]
        objects = seen_objects(scene.objects(), frames)
        queries = queries_for(o.class_name for o in objects)
        base = new_field()
        for f in frames:
            base.integrate(f)
        encoder = text_encoder_for(base)
        emb = {q.text: embed_query(encoder, q.text, settings.negatives) for q in queries}
        points, _ = surface_points(base, settings.surface, settings.min_component)

        batch = (queries, emb, objects)
        for name in args.methods:
            t0 = time.perf_counter()
            if name == "ensemble":
                field = new_field()
                field.uncertainty_method = method_of(name)
                for f in frames:
                    field.integrate(f)
            else:
                field = base
                field.uncertainty_method = method_of(name)
            sem = field.semantics
            for kind in args.features:
                if kind == "learned" and name not in args.learned_methods:
                    continue
                field.semantics = sem if kind == "fused" else None
                out = field.query(points)
                ut = out["tsdf_logvar"].reshape(-1)
                uf = out["feature_logvar"].reshape(-1)
                common = {"scene": scene.name, "m_ref": m_ref, "method": name, "features": kind}
                rows += query_rows(common, *batch, settings, voxel, points, out["feature"], ut, uf,
                                   args.weightings)  # fmt: skip
            field.semantics = sem
            base.uncertainty_method = None
            print(f"  {scene.name} M_ref {m_ref} {name}: {time.perf_counter() - t0:.1f} s",
                  flush=True)  # fmt: skip
        if teacher is not None:
            bp, bf = backprojected_features(frames, teacher, stride=2)
            common = {"scene": scene.name, "m_ref": m_ref, "method": "no-field baseline",
                      "features": "teacher 2D"}  # fmt: skip
            rows += query_rows(common, *batch, settings, voxel, bp, bf)
    return rows


def table(rows: list[dict]) -> str:
    from uniffield.eval.queries import rates

    keys: dict[tuple, list] = {}
    for r in rows:
        kind = r.get("features", "learned")
        keys.setdefault((r["m_ref"], kind, r["method"], r["weighting"]), []).append(r)
    order = {m: i for i, m in enumerate(["no-field baseline", *METHODS])}
    kinds = {k: i for i, k in enumerate(["teacher 2D", *FEATURES])}
    lines = ["| M_ref | features | method | weighting | names | paraphrases "
             "| queries (names / para.) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip

    def key(kv: tuple) -> tuple:
        m, kind, meth, w = kv[0]
        return m, kinds.get(kind, 99), order.get(meth, 99), WEIGHTINGS.index(w)

    for (m, kind, meth, w), rs in sorted(keys.items(), key=key):
        r = rates(rs)
        lines.append(
            f"| {m} | {kind} | {meth} | {w} | {100 * r['name']:.1f} % "
            f"| {100 * r['paraphrase']:.1f} % | {r['name_n']} / {r['paraphrase_n']} |"
        )
    return "\n".join(lines)


def key_values(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` arguments as a mapping, each value read as YAML (``4``, ``0.02``, ``null``)."""
    import yaml

    return {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in items)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--first-scene", type=int, default=0)
    ap.add_argument("--split", default="test")
    ap.add_argument("--m-ref", type=int, nargs="+", default=[10, 50])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--weightings", nargs="+", default=list(WEIGHTINGS), choices=WEIGHTINGS)
    ap.add_argument("--features", nargs="+", default=list(FEATURES), choices=FEATURES)
    ap.add_argument(
        "--learned-methods",
        nargs="+",
        default=["heteroscedastic"],
        choices=METHODS,
        help="the methods whose learned-only features are also scored (the ablation)",
    )
    ap.add_argument(
        "--teacher-patch",
        type=int,
        default=None,
        help="the label teacher's patch, pixels (default: the checkpoint's)",
    )
    ap.add_argument(
        "--teacher-reference-width",
        type=int,
        default=640,
        help="the width the label teacher's patch is in pixels of (0: the frame's own)",
    )
    ap.add_argument(
        "--teacher-fusion",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="teacher fusion settings (model.teacher_fusion), e.g. subdivide=4",
    )
    ap.add_argument("--checkpoint", default="shipped")
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="uniffield query settings (QuerySettings), e.g. top_fraction=0.05",
    )
    ap.add_argument("--out", type=Path, default=REPO / "runs/bench_query")
    args = ap.parse_args(argv)

    from omegaconf import OmegaConf

    from uniffield.commands.common import load_learned
    from uniffield.search.query import QuerySettings

    over = key_values(args.set)
    args.fusion = key_values(args.teacher_fusion)
    settings = QuerySettings.from_config(over)
    _, module = load_learned(OmegaConf.create({"checkpoint": args.checkpoint}))
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "rows.jsonl"
    rows = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
    done = {r["scene"] for r in rows}
    t0 = time.perf_counter()
    for i in range(args.first_scene, args.first_scene + args.scenes):
        name = f"synthetic-{args.split}-{i:04d}"
        if name in done:
            continue
        new = scene_rows(args, i, module, settings)
        with path.open("a") as f:
            f.writelines(json.dumps(r) + "\n" for r in new)
        rows += new
        print(f"{name}: {len(new)} rows, {time.perf_counter() - t0:.0f} s so far", flush=True)
    md = (
        f"Top-1 success (cluster centre within 0.5 m of an instance), {args.scenes} "
        f"{args.split} scenes, checkpoint {args.checkpoint}, teacher {teacher_label(args)}, "
        f"teacher fusion {args.fusion or 'as configured'}, settings {settings}\n\n" + table(rows)
    )
    (args.out / "table.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
