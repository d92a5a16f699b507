"""What the propagated uncertainties cost: a render with and without ``u_depth``, ``u_rgb_total``.

Loads a saved field (``field.uff`` of a ``uniffield fuse`` run with the learned model) and renders
its held-out cameras (``heldout_cameras.json`` beside it, else ``cameras.json``) with the fast
renderer, once with the layers of the held-out evaluation without the propagated ones
(``rgb``, ``depth``, ``u_rgb``, ``u_tsdf``, ``opacity``) and once with them, alternating, and
prints the median seconds per view of each and their ratio, at each ``--size``.

Usage::

    OMP_NUM_THREADS=1 python bench/uncertainty_cost.py RUN/field.uff [--views 3] \
        [--repeats 3] [--size 320x240 --size 640x480]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

BASE = ("rgb", "depth", "u_rgb", "u_tsdf", "opacity")
PROPAGATED = ("u_depth", "u_rgb_total")


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("field", type=Path)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size", action="append", default=None, help="WxH (default 320x240, 640x480)")
    args = ap.parse_args(argv)
    from uniffield.commands.common import load_cameras
    from uniffield.field import FeatureField

    field = FeatureField.load(args.field)
    cams_file = args.field.parent / "heldout_cameras.json"
    if not cams_file.is_file() or not json.loads(cams_file.read_text()):
        cams_file = args.field.parent / "cameras.json"
    cams = load_cameras(str(cams_file))
    step = max(1, len(cams) // args.views)
    cams = cams[::step][: args.views]
    field.render(cams[0].scaled(64, 48), BASE + PROPAGATED, fast=True)  # refine, build caches
    out = {}
    for size in args.size or ["320x240", "640x480"]:
        w, h = (int(v) for v in size.lower().split("x"))
        times: dict[str, list[float]] = {"base": [], "with": []}
        for _ in range(args.repeats):
            for cam in cams:
                c = cam.scaled(w, h)
                for name, layers in (("base", BASE), ("with", BASE + PROPAGATED)):
                    t0 = time.perf_counter()
                    field.render(c, layers, fast=True)
                    times[name].append(time.perf_counter() - t0)
        a, b = statistics.median(times["base"]), statistics.median(times["with"])
        out[size] = b / a
        print(
            f"{size}: {a:.2f} s a view without, {b:.2f} s with u_depth and u_rgb_total "
            f"(ratio {b / a:.2f}; medians of {len(times['base'])} renders)"
        )
    return out


if __name__ == "__main__":
    main()
