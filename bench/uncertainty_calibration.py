"""Choose the weights of the network's variances in the propagated uncertainties (issue #12).

``u_depth`` and ``u_rgb_total`` (:mod:`uniffield.uncertainty.propagation`) add the network's
predicted variances to the propagated position error with two weights, ``model.uncertainty.
tsdf_scale`` and ``rgb_scale``. This script picks them the way a user would on their own data:
it runs ``uniffield fuse`` with held-out frames on calibration sequences (the same runs as
``bench/real.py``), records at every held-out pixel with a surface and a real depth the
field's propagation terms (:func:`~uniffield.uncertainty.propagation.propagation_terms`) and the
colour and depth errors, and then scores every pair of weights of a grid without rendering
again (:func:`~uniffield.uncertainty.propagation.combine`): the pooled Spearman correlation of
``u_depth`` with the depth error and of ``u_rgb_total`` with the colour error, per sequence.
It prints both tables, ``bench/real.py``'s table of its runs (``<out>/results.jsonl``), what
each term adds (:data:`ABLATION`) and the weights with the best mean over the sequences, and
keeps the recorded pixels (and the settings) in ``<out>/<sequence>/pixels.npz``.

Calibrate on sequences the checkpoint has not trained on: a network's variance is informative on
its own training scans (it was fitted there) and says much less elsewhere, so training scans
favour a larger weight than unseen scans reward (``docs/uncertainty.md`` has the measurements).

Usage::

    OMP_NUM_THREADS=1 python bench/uncertainty_calibration.py [--checkpoint shipped] \
        [--sequences redkitchen teddy] [--holdout-every 5] [--image-scale 0.5] [overrides ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import real  # noqa: E402  (bench/real.py: the sequences and the fuse runs)

TSDF_SCALES = (0.0, 0.001, 0.003, 0.01, 0.03, 0.1, 1.0)
RGB_SCALES = (0.0, 1e-4, 1e-3, 1e-2, 0.1, 1.0)
#: Pixels per sequence kept for the rank correlations (evenly spaced).
MAX_PIXELS = 200_000


class Recorder:
    """Wraps ``panels.render_learned_view`` and ``HeldoutScores.add``: the first keeps the field
    and camera of the view being rendered, the second computes the propagation terms and the
    errors at that view's scored pixels."""

    def __init__(self) -> None:
        self.parts: list[dict[str, np.ndarray]] = []
        self._last: tuple[Any, Any] | None = None
        self.settings: dict[str, float] = {}
        self.base: Any = None

    def install(self) -> None:
        from uniffield.commands import panels
        from uniffield.eval import heldout

        render, add = panels.render_learned_view, heldout.HeldoutScores.add
        rec = self

        def render_hook(field: Any, camera: Any, fast: bool = True, **options: Any) -> Any:
            rec._last = (field, camera)
            return render(field, camera, fast, **options)

        def add_hook(scores: Any, view: Any, renders: Any) -> Any:
            rec.record(view, renders[scores.methods[0]])
            return add(scores, view, renders)

        panels.render_learned_view = render_hook
        heldout.HeldoutScores.add = add_hook

    def record(self, view: Any, r: Any) -> None:
        assert self._last is not None, "a held-out view was scored before it was rendered"
        field, camera = self._last
        own = view.valid & r.hit  # the pixels the held-out Spearman ranks
        # the terms the render's u_depth / u_rgb_total were made of (at the cheap pass's surface)
        terms = field.propagation_terms(camera, r.surface_depth, r.hit, select=own)
        terms["err_rgb"] = np.abs(np.clip(r.rgb, 0, 1) - view.rgb).mean(-1)[own]
        terms["err_depth"] = np.abs(r.depth - view.depth)[own]
        terms["u_rgb"], terms["u_tsdf"] = r.u_rgb[own], r.u_tsdf[own]
        self.parts.append(terms)
        self.settings = {"voxel_size": field.grid.voxel_size, "truncation": field.truncation}
        self.base = field.uncertainty

    def take(self) -> dict[str, np.ndarray]:
        out = {k: np.concatenate([p[k] for p in self.parts]) for k in self.parts[0]}
        self.parts = []
        step = max(1, -(-len(out["z"]) // MAX_PIXELS))
        return {k: v[::step] for k, v in out.items()}


def rhos(data: dict[str, np.ndarray], geometry: dict[str, float], settings: Any) -> tuple:
    """Spearman of ``u_depth`` with the depth error and of ``u_rgb_total`` with the colour
    error, the recorded pixels combined with ``settings``."""
    from scipy.stats import spearmanr

    from uniffield.uncertainty.propagation import combine

    u = combine(data, settings=settings, **geometry)
    return (
        spearmanr(u["u_depth"], data["err_depth"]).statistic,
        spearmanr(u["u_rgb_total"], data["err_rgb"]).statistic,
    )


def score(data: dict[str, np.ndarray], geometry: dict[str, float], base: Any) -> np.ndarray:
    """``(len(TSDF_SCALES), len(RGB_SCALES), 2)``: Spearman of ``u_depth`` and ``u_rgb_total``."""
    from dataclasses import replace

    out = np.zeros((len(TSDF_SCALES), len(RGB_SCALES), 2))
    for i, ts in enumerate(TSDF_SCALES):
        for j, rs in enumerate(RGB_SCALES):
            out[i, j] = rhos(data, geometry, replace(base, tsdf_scale=ts, rgb_scale=rs))
    return out


#: What each term of ``u_depth`` and ``u_rgb_total`` adds: (label, settings overrides); a
#: ``min_slope`` of 1 leaves the slope out (every ray counts as one along the normal).
ABLATION = (
    ("sensor noise", {"min_slope": 1.0, "curvature_scale": 0.0, "view_error_deg": 0.0}),
    ("+ slope", {"curvature_scale": 0.0, "view_error_deg": 0.0}),
    ("+ sagitta", {"view_error_deg": 0.0}),
    ("+ view term (the default)", {}),
    ("default + network TSDF variance", {"tsdf_scale": 1.0}),
    ("default + network colour variance", {"rgb_scale": 1.0}),
)


def ablation(data: dict[str, np.ndarray], geometry: dict[str, float], base: Any) -> list[tuple]:
    """Rows ``(label, rho u_depth, rho u_rgb_total)`` of :data:`ABLATION`, then the network's
    own rendered ``u_tsdf`` and ``u_rgb``."""
    from dataclasses import replace

    from scipy.stats import spearmanr

    rows = [(label, *rhos(data, geometry, replace(base, **over))) for label, over in ABLATION]
    rows.append(
        (
            "the network's rendered u_tsdf / u_rgb",
            spearmanr(data["u_tsdf"], data["err_depth"]).statistic,
            spearmanr(data["u_rgb"], data["err_rgb"]).statistic,
        )
    )
    return rows


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="shipped")
    ap.add_argument("--sequences", nargs="+", default=["redkitchen", "teddy"])
    ap.add_argument("--holdout-every", type=int, default=5)
    ap.add_argument("--image-scale", type=float, default=0.5)
    ap.add_argument("--data", type=Path, default=real.DATA)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--pixels",
        type=Path,
        default=None,
        help="score the pixels.npz of an earlier run (DIR/<sequence>/pixels.npz), no fuse runs",
    )
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    names = {s.name: s for s in real.SEQUENCES}
    unknown = sorted(set(args.sequences) - set(names))
    if unknown:
        raise SystemExit(f"bench/uncertainty_calibration.py: unknown sequence(s) {unknown}")
    if args.pixels is None and not args.data.is_dir():
        raise SystemExit(f"bench/uncertainty_calibration.py: no real data at {args.data}")
    from uniffield.uncertainty.propagation import Propagation

    args.stride_by, args.max_frames_by, args.panels = {}, {}, 0
    args.train_sequences = ["redkitchen", "teddy"]  # the table's split column, as bench/real.py
    out = args.out or real.REPO / "runs" / "uncertainty_calibration" / time.strftime(
        "%Y%m%d_%H%M%S"
    )
    rec = Recorder()
    if args.pixels is None:
        rec.install()
    tables, ablations = {}, {}
    rows: list[dict[str, Any]] = []
    for name in args.sequences:
        if args.pixels is not None:
            saved = dict(np.load(args.pixels / name / "pixels.npz"))
            geometry = {k: float(saved.pop(k)) for k in ("voxel_size", "truncation")}
            base = Propagation.from_config(json.loads(str(saved.pop("settings"))))
            data = saved
        else:
            print(f"bench/uncertainty_calibration.py: {name} ...", file=sys.stderr, flush=True)
            rows.append(real.run_one(names[name], args.checkpoint, None, args, out / name))
            with (out / "results.jsonl").open("a") as f:
                f.write(json.dumps(rows[-1]) + "\n")
            data, geometry, base = rec.take(), rec.settings, rec.base
            settings = json.dumps(base.to_dict())
            np.savez_compressed(out / name / "pixels.npz", **data, **geometry, settings=settings)
        tables[name] = score(data, geometry, base)
        ablations[name] = ablation(data, geometry, base)
    mean = np.mean([t for t in tables.values()], axis=0)
    for k, what in (
        (0, "u_depth vs depth error: rows tsdf_scale"),
        (1, "u_rgb_total vs colour error: rows tsdf_scale"),
    ):
        print(
            f"\n{what}, columns rgb_scale {list(RGB_SCALES)}; per sequence "
            f"{list(tables)} and their mean"
        )
        for i, ts in enumerate(TSDF_SCALES):
            cells = [
                "/".join(f"{t[i, j, k]:+.3f}" for t in tables.values()) + f" ({mean[i, j, k]:+.3f})"
                for j in range(len(RGB_SCALES))
            ]
            print(f"  {ts:<6g} " + "  ".join(cells))
    print(f"\nwhat each term adds (rho u_depth / rho u_rgb_total), per sequence {list(ablations)}:")
    for k, (label, _, _) in enumerate(next(iter(ablations.values()))):
        cells = "  ".join(f"{a[k][1]:+.3f} / {a[k][2]:+.3f}" for a in ablations.values())
        print(f"  {label:40s} {cells}")
    if rows:  # the runs' bench/real.py table
        print("\n" + real.table(rows))
    total = mean.sum(-1)
    i, j = np.unravel_index(np.argmax(total), total.shape)
    best = {"tsdf_scale": TSDF_SCALES[i], "rgb_scale": RGB_SCALES[j]}
    print(
        f"\nbest mean: model.uncertainty.tsdf_scale={best['tsdf_scale']} "
        f"model.uncertainty.rgb_scale={best['rgb_scale']} (rho u_depth {mean[i, j, 0]:+.3f}, "
        f"u_rgb_total {mean[i, j, 1]:+.3f})"
    )
    return best


if __name__ == "__main__":
    main()
