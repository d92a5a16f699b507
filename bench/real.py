"""Real-data evaluation (issue #12): the learned field against classical fusion on real scans.

For each real sequence of ``../shared/data`` (the 7-Scenes kitchen read with ``dataset=
sevenscenes``, the three TUM folders with ``dataset=tum``) and each checkpoint, one learned
``uniffield fuse`` run (in-process, the config composed with Hydra's compose API) with held-out
frames (``eval.holdout_every``): every k-th frame of the stream is not integrated but rendered
by the learned field and by the classical fusion of the same integrated frames at the same voxel
size (the baseline the learned run computes itself, ``eval.baseline``), and both are compared
with the real frame. The mesh reference is the Open3D fusion of all frames of the stream,
held-out ones included, at weight threshold 0.5 (``docs/metrics.md``).

Per sequence and checkpoint: the mesh F-score of the learned field and of the classical mesh
(5 cm), the held-out PSNR of both and its difference (learned minus classical, on the same
pixels), depth L1 (the learned field's surface, the zero crossing its renderer finds and puts
the colour at, as the mesh's ray cast is of the mesh; beside it the composited expected depth)
and SSIM of both, the Spearman correlations of ``u_rgb`` (the
uncertainty of the colour shown: the stored frames' spread where they see the surface, the
colour head's elsewhere) and ``u_rgb_total`` with the colour error, of the colour head's own
``u_rgb`` with its colour's error (``ρ u_rgb head``) and of ``u_tsdf`` (the spread of the stored
frames' TSDF observations where they observe the surface, the TSDF head's elsewhere), the TSDF
head's own (``ρ u_tsdf head``) and ``u_depth`` with the depth error (the propagated
uncertainties, ``docs/uncertainty.md``), the frame counts, the
coverages and the wall time.
Prints a markdown table and writes one JSON line per run to ``<out>/results.jsonl`` (each run's
own outputs, panels included, under ``<out>/<checkpoint>/<sequence>/``). Sequences in
``--train-sequences`` (default: the kitchen and the teddy) are marked ``train``, the others
``val`` (validation only: no checkpoint should have seen them).

Defaults (per sequence: ``--stride``, ``--max-frames``): the kitchen at stride 2 (250 of its 500
frames: 200 integrated, 50 held out), the TUM sequences whole (teddy 95, rpy 80, rpy_b 60
frames); every 5th frame held out; held-out views at half resolution (``eval.image_scale=0.5``,
320x240: a learned view costs 2 to 2.5 s there, against 8 to 9 s at 640x480). Measured with the
shipped checkpoint (8 cm), one torch thread (``OMP_NUM_THREADS=1``), on the 2-core development
machine with other jobs on the second core: 272 s in all (kitchen 128 s, teddy 63 s, rpy 46 s,
rpy_b 34 s); under heavier load (the kitchen at stride 3) 333 s. With torch's default threads on
a machine whose other cores are busy, expect several times that (see ``docs/metrics.md``).

Usage::

    OMP_NUM_THREADS=1 python bench/real.py [--checkpoint shipped [--checkpoint other.ckpt]] \
        [--voxel-size 0.08 ...] [--sequences redkitchen teddy] [--holdout-every 5] \
        [--image-scale 0.5] [--stride redkitchen=2] [--max-frames teddy=40] [--out DIR] \
        [overrides ...]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("UNIFFIELD_SHARED_DATA", REPO.parent / "shared" / "data"))


@dataclass(frozen=True)
class Sequence:
    name: str
    folder: str
    dataset: str
    stride: int = 1
    max_frames: int | None = None


SEQUENCES = (
    Sequence("redkitchen", "7scenes-redkitchen", "sevenscenes", stride=2),
    Sequence("teddy", "rgbd_dataset_freiburg3_teddy", "tum"),
    Sequence("rpy", "rgbd_dataset_freiburg1_rpy", "tum"),
    Sequence("rpy_b", "rgbd_dataset_freiburg1_rpy_b", "tum"),
)


def compose(overrides: list[str]) -> Any:
    """The ``fuse`` config with ``overrides`` (plugins' config search path included)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from uniffield import plugins

    searchpath = plugins.report().searchpath
    extra = ["hydra.searchpath=[" + ",".join(searchpath) + "]"] if searchpath else []
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="uniffield.conf", version_base="1.3"):
        cfg = hydra_compose("fuse", overrides=[*overrides, *extra])
    GlobalHydra.instance().clear()
    return cfg


def per_sequence(values: list[str], flag: str, kind: type) -> dict[str, Any]:
    """``NAME=VALUE`` pairs of a per-sequence option (``VALUE`` may be ``none``)."""
    out: dict[str, Any] = {}
    names = {s.name for s in SEQUENCES}
    for item in values:
        name, sep, value = item.partition("=")
        if not sep or name not in names:
            raise SystemExit(f"bench/real.py: {flag} takes NAME=VALUE with NAME in {sorted(names)}")
        out[name] = None if value.lower() in ("none", "null") else kind(value)
    return out


def checkpoint_label(spec: str) -> str:
    p = Path(spec)
    return spec if p.suffix != ".ckpt" else (p.parent.name if p.name == "model.ckpt" else p.stem)


def run_one(
    seq: Sequence, checkpoint: str, voxel_size: float | None, args: argparse.Namespace, out: Path
) -> dict[str, Any]:
    from uniffield.commands import fuse

    stride = args.stride_by.get(seq.name, seq.stride)
    max_frames = args.max_frames_by.get(seq.name, seq.max_frames)
    overrides = [
        f"model.checkpoint={checkpoint}",
        f"dataset={seq.dataset}",
        f"dataset.root={args.data / seq.folder}",
        f"stride={stride}",
        f"max_frames={'null' if max_frames is None else max_frames}",
        f"eval.holdout_every={args.holdout_every}",
        f"eval.image_scale={args.image_scale}",
        f"eval.panels={args.panels}",
        f"out={out}",
        "progress=false",
        *([f"model.voxel_size={voxel_size}"] if voxel_size is not None else []),
        *args.overrides,
    ]
    cfg = compose(overrides)
    t0 = time.perf_counter()
    m = fuse.run(cfg)
    wall = time.perf_counter() - t0

    def g(key: str) -> Any:
        v = m.get(key)
        return float(v) if isinstance(v, int | float) else v

    row = {
        "sequence": seq.name,
        "split": "train" if seq.name in args.train_sequences else "val",
        "checkpoint": checkpoint,
        "voxel_size": g("grid/voxel_size"),
        "stride": stride,
        "frames_integrated": m.get("field/frames"),
        "frames_heldout": m.get("heldout/frames"),
        "fscore": g("mesh/fscore"),
        "classical_fscore": g("mesh/classical_fscore"),
        "psnr": g("heldout/psnr"),
        "classical_psnr": g("heldout/classical_psnr"),
        "field_colour_psnr": g("heldout/field_colour_psnr"),
        "classical_views_psnr": g("heldout/classical_views_psnr"),
        "depth_l1": g("heldout/depth_l1"),
        "expected_depth_l1": g("heldout/expected_depth_l1"),
        "classical_depth_l1": g("heldout/classical_depth_l1"),
        "ssim": g("heldout/ssim"),
        "classical_ssim": g("heldout/classical_ssim"),
        "spearman_u_rgb": g("heldout/spearman_u_rgb"),
        "spearman_u_tsdf": g("heldout/spearman_u_tsdf"),
        "spearman_u_rgb_total": g("heldout/spearman_u_rgb_total"),
        "spearman_u_depth": g("heldout/spearman_u_depth"),
        "spearman_u_rgb_views": g("heldout/spearman_u_rgb_views"),
        "spearman_u_rgb_field": g("heldout/spearman_u_rgb_field"),
        "spearman_u_tsdf_field": g("heldout/spearman_u_tsdf_field"),
        "spearman_u_rgb_frame_median": g("heldout/spearman_u_rgb_frame_median"),
        "spearman_u_tsdf_frame_median": g("heldout/spearman_u_tsdf_frame_median"),
        "coverage": g("heldout/coverage"),
        "classical_coverage": g("heldout/classical_coverage"),
        "s_per_view": g("heldout/s_per_view"),
        "image_scale": args.image_scale,
        "wall_s": wall,
        "out": str(out),
    }
    a, b = row["psnr"], row["classical_psnr"]
    row["psnr_gain"] = a - b if isinstance(a, float) and isinstance(b, float) else None
    return row


def _f(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| sequence | split | checkpoint | voxel | frames int / held | F learned | F classical "
        "| PSNR learned | PSNR classical | ΔPSNR | PSNR field colour | PSNR classical + views "
        "| depth L1 learned (surface / expected) | depth L1 classical "
        "| SSIM learned | SSIM classical | ρ u_rgb | ρ u_rgb head | ρ u_tsdf | ρ u_tsdf head "
        "| ρ u_rgb_total "
        "| ρ u_depth "
        "| coverage learned / classical "
        "| wall s |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            "| "
            + " | ".join(
                [
                    r["sequence"],
                    r["split"],
                    checkpoint_label(r["checkpoint"]),
                    _f(r["voxel_size"], 2),
                    f"{r['frames_integrated']} / {r['frames_heldout']}",
                    _f(r["fscore"]),
                    _f(r["classical_fscore"]),
                    _f(r["psnr"], 2),
                    _f(r["classical_psnr"], 2),
                    _f(r["psnr_gain"], 2),
                    _f(r.get("field_colour_psnr"), 2),
                    _f(r.get("classical_views_psnr"), 2),
                    f"{_f(r['depth_l1'], 4)} / {_f(r.get('expected_depth_l1'), 4)}",
                    _f(r["classical_depth_l1"], 4),
                    _f(r["ssim"]),
                    _f(r["classical_ssim"]),
                    _f(r["spearman_u_rgb"]),
                    _f(r.get("spearman_u_rgb_field")),
                    _f(r["spearman_u_tsdf"]),
                    _f(r.get("spearman_u_tsdf_field")),
                    _f(r["spearman_u_rgb_total"]),
                    _f(r["spearman_u_depth"]),
                    f"{_f(r['coverage'], 2)} / {_f(r['classical_coverage'], 2)}",
                    _f(r["wall_s"], 0),
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", default=None, help="repeatable; shipped")
    ap.add_argument(
        "--voxel-size",
        action="append",
        type=float,
        default=None,
        help="per --checkpoint, in order (default: each checkpoint's training voxel size)",
    )
    ap.add_argument("--sequences", nargs="+", default=None, help="names (default: all)")
    ap.add_argument("--train-sequences", nargs="*", default=["redkitchen", "teddy"])
    ap.add_argument("--holdout-every", type=int, default=5)
    ap.add_argument("--image-scale", type=float, default=0.5)
    ap.add_argument("--panels", type=int, default=4, help="heldout_XX.png per run")
    ap.add_argument("--stride", action="append", default=[], help="NAME=K, per sequence")
    ap.add_argument("--max-frames", action="append", default=[], help="NAME=N, per sequence")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--out", type=Path, default=None, help="default runs/bench_real/<time>")
    ap.add_argument("--data", type=Path, default=DATA, help="the shared data folder")
    ap.add_argument("overrides", nargs="*", help="fuse overrides, e.g. device=cuda")
    args = ap.parse_args(argv)
    data = args.data
    checkpoints = args.checkpoint or ["shipped"]
    voxels = args.voxel_size or []
    if len(voxels) > len(checkpoints):
        raise SystemExit("bench/real.py: more --voxel-size than --checkpoint values")
    voxels = voxels + [None] * (len(checkpoints) - len(voxels))
    args.stride_by = per_sequence(args.stride, "--stride", int)
    args.max_frames_by = per_sequence(args.max_frames, "--max-frames", int)
    names = [s.name for s in SEQUENCES]
    chosen = args.sequences or names
    unknown = sorted(set(chosen) - set(names)) + sorted(set(args.train_sequences) - set(names))
    if unknown:
        raise SystemExit(f"bench/real.py: unknown sequence(s) {unknown}; choose from {names}")
    seqs = [s for s in SEQUENCES if s.name in chosen]
    if not data.is_dir():
        raise SystemExit(
            f"bench/real.py: the shared real data is not at {data} (a clone has no ../shared; "
            "set UNIFFIELD_SHARED_DATA or --data to the folder of 7scenes-redkitchen and the "
            "rgbd_dataset_freiburg* folders)"
        )
    missing = [s.folder for s in seqs if not (data / s.folder).is_dir()]
    if missing:
        raise SystemExit(f"bench/real.py: sequence folder(s) {missing} not found in {data}")
    out = args.out or REPO / "runs" / "bench_real" / time.strftime("%Y-%m-%d_%H-%M-%S")
    out.mkdir(parents=True, exist_ok=True)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for ckpt, vs in zip(checkpoints, voxels, strict=True):
        for seq in seqs:
            print(f"bench/real.py: {seq.name} with {ckpt} ...", file=sys.stderr, flush=True)
            row = run_one(seq, ckpt, vs, args, out / checkpoint_label(ckpt) / seq.name)
            row["torch_threads"] = torch.get_num_threads()
            rows.append(row)
            with (out / "results.jsonl").open("a") as f:
                f.write(json.dumps(row) + "\n")
    total = time.perf_counter() - t0
    text = table(rows)
    (out / "table.md").write_text(text + "\n")
    print(text)
    print(f"\nbench/real.py: {len(rows)} runs in {total:.0f} s; results in {out}")
    return rows


if __name__ == "__main__":
    main()
