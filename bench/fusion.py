"""Per-frame TSDF + colour fusion time: UniFField's DenseBackend against Open3D's VoxelBlockGrid.

Prints one JSON line. Frames are read into memory first; the timed loop is only fusion (for
Open3D: ``compute_unique_block_coordinates`` + ``integrate``, colour included; for us:
``DenseBackend.integrate``, which validates the frame, moves it to the device and fuses depth and
colour). Both use 4 cm voxels, truncation 3 voxels, 8^3 blocks and the same depth range; our
volume is a dense 240 x 240 x 96 grid centred on the scene. Runs of the two alternate (so machine
noise hits both alike), each run on a fresh volume after one warm-up run; the reported times are
medians over the runs.

Two cases, one JSON line each: ``idle`` (nothing else running) and ``loaded`` (a child process
spinning on one core throughout, as when a robot's other software or a training job shares the
machine). Our torch thread count follows ``--threads`` (default ``auto``: the
:class:`~uniffield.threads.ThreadGovernor` the commands use, updated once per frame inside the
timed loop, so its cost is measured); Open3D uses its own thread pool as it would for a user.

Usage::

    python bench/fusion.py [--frames 50] [--stride 5] [--runs 5] [--device cpu]
                           [--threads auto|N] [--cases idle loaded]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

DATA = (
    Path(
        os.environ.get(
            "UNIFFIELD_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"
        )
    )
    / "7scenes-redkitchen"
)


def load_frames(root: Path, n: int, stride: int) -> list:
    from uniffield.data.sevenscenes import SevenScenes

    scene = SevenScenes(root, stride=stride, max_frames=n)
    return [scene.get_frame(i) for i in range(len(scene))]


def make_grid(frames: list, voxel_size: float, dims: tuple[int, int, int]):
    from uniffield.geometry.projection import estimate_bounds
    from uniffield.types import VoxelGrid

    lo, hi = estimate_bounds(frames, percentile=1.0, margin=0.2)
    centre = (lo + hi) / 2
    origin = centre - np.asarray(dims) * voxel_size / 2
    return VoxelGrid(tuple(origin), voxel_size, dims)


def run_ours(frames: list, grid, trunc: float, depth_max: float, device: str, gov=None) -> float:
    from uniffield.backends.dense import DenseBackend

    b = DenseBackend(grid, truncation=trunc, depth_max=depth_max, device=device)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t = time.perf_counter()
    for f in frames:
        if gov is not None:
            gov.update()
        b.integrate(f)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / len(frames)


def run_open3d(frames: list, voxel_size: float, trunc: float, depth_max: float) -> float:
    from uniffield.fusion.open3d_reference import Open3DFusion

    fusion = Open3DFusion(voxel_size, truncation=trunc, depth_max=depth_max)
    inputs = [fusion.prepare(f) for f in frames]  # conversion to Open3D images is not timed
    t = time.perf_counter()
    for args in inputs:
        fusion.integrate_prepared(*args)
    return (time.perf_counter() - t) / len(inputs)


def spin_one_core() -> subprocess.Popen:
    """A child process that keeps one core busy until it is killed."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def measure(frames, grid, vs, trunc, depth_max, args, threads_setting) -> dict:
    from uniffield.threads import ThreadGovernor

    gov = None
    if threads_setting == "auto":
        gov = ThreadGovernor(interval_s=0.5)
    else:
        torch.set_num_threads(int(threads_setting))
    run_ours(frames, grid, trunc, depth_max, args.device, gov)  # warm-up
    run_open3d(frames, vs, trunc, depth_max)
    ours, o3d_t, used = [], [], []
    for _ in range(args.runs):
        ours.append(run_ours(frames, grid, trunc, depth_max, args.device, gov))
        used.append(torch.get_num_threads())
        o3d_t.append(run_open3d(frames, vs, trunc, depth_max))
    ours_ms = 1000 * statistics.median(ours)
    o3d_ms = 1000 * statistics.median(o3d_t)
    return {
        "ours_ms": round(ours_ms, 3),
        "open3d_ms": round(o3d_ms, 3),
        "ratio": round(ours_ms / o3d_ms, 3),
        "threads": threads_setting,
        "torch_threads": sorted(set(used)),
        "others_busy_cores": round(gov.others_busy, 2) if gov is not None else None,
        "ours_runs_ms": [round(1000 * t, 3) for t in ours],
        "open3d_runs_ms": [round(1000 * t, 3) for t in o3d_t],
    }


def main() -> None:
    from uniffield.threads import tune_allocator

    tune_allocator()  # as the commands do (uniffield/threads.py)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", default="auto", help="auto or a number of torch threads")
    ap.add_argument("--cases", nargs="+", default=["idle", "loaded"], choices=["idle", "loaded"])
    args = ap.parse_args()
    if not args.data.is_dir():
        raise SystemExit(f"bench/fusion.py: 7-Scenes data not found at {args.data}")
    vs, trunc, depth_max, dims = 0.04, 3.0, 5.0, (240, 240, 96)
    frames = load_frames(args.data, args.frames, args.stride)
    grid = make_grid(frames, vs, dims)
    for case in args.cases:
        load = spin_one_core() if case == "loaded" else None
        try:
            if load is not None:
                time.sleep(0.5)  # let it start spinning
            row = measure(frames, grid, vs, trunc, depth_max, args, args.threads)
        finally:
            if load is not None:
                load.kill()
                load.wait()
        print(
            json.dumps(
                {
                    "bench": "fusion",
                    "case": case,
                    **row,
                    "frames": len(frames),
                    "runs": args.runs,
                    "grid": list(dims),
                    "voxel_size": vs,
                    "truncation_voxels": trunc,
                    "depth_max": depth_max,
                    "device": args.device,
                    "cores": os.cpu_count(),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
