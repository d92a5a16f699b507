"""Rendering speed of the synthetic data set (frames per second, no disk cache).

Prints one JSON line: ``{"fps_320x240": ..., "fps_640x480": ..., "fps_320x240_noise": ...}``,
each the median over ``--runs`` runs of ``--frames`` frames, after one warm-up frame (which
builds the mesh and Open3D's BVH).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from uniffield.data.synthetic import SyntheticScene


def measure(width: int, height: int, noise: bool, frames: int, runs: int, scene: int) -> float:
    """Median frames per second of :meth:`SyntheticScene.render_frame` at one setting."""
    s = SyntheticScene(
        split="test",
        scene=scene,
        num_frames=frames,
        width=width,
        height=height,
        noise=noise,
        cache=False,
    )
    s.render_frame(0)  # warm-up: mesh, BVH, ray directions
    rates = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for i in range(frames):
            s.render_frame(i)
        rates.append(frames / (time.perf_counter() - t0))
    return statistics.median(rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--scene", type=int, default=0)
    a = ap.parse_args()
    out = {
        "fps_320x240": measure(320, 240, False, a.frames, a.runs, a.scene),
        "fps_640x480": measure(640, 480, False, a.frames, a.runs, a.scene),
        "fps_320x240_noise": measure(320, 240, True, a.frames, a.runs, a.scene),
    }
    print(json.dumps({k: round(v, 2) for k, v in out.items()}))


if __name__ == "__main__":
    main()
