"""Scale: the multi-room floor fused by the sparse backend, against Open3D's VoxelBlockGrid.

Each method runs in its own child process (so peak memory is its own), which renders the
frames of :class:`~uniffield.data.synthetic.floor.SyntheticFloor` one at a time and fuses them;
only the fusion is timed (for Open3D the conversion to its images is not). One JSON line per
method:

- ``fps`` and ``ms_per_frame`` (median over the frames), ``frames``;
- ``volume_gb``: what the map's storage holds (ours: the block pools at their capacity and the
  hash; Open3D: its hash map's capacity x the bytes of a block's ``tsdf``, ``weight``,
  ``color``), and ``peak_rss_gb`` / ``rss_growth_gb``: the child's peak resident memory
  (``VmHWM``) and its growth during the fusion;
- ``observed_m3`` (voxels with weight > 0) and ``bytes_per_observed_m3``;
- ``mesh/fscore``, ``mesh/accuracy``, ``mesh/completeness`` at 5 cm against the floor's exact
  ground-truth mesh (the parts no frame saw count against completeness alike for both).

A line holds the ratios ours / Open3D (time, volume memory, peak-memory growth) and the
F-score difference. The first line compares the dense and the sparse backend on one synthetic
room (60 frames of test scene 0 at the floor's image size, 4 cm): time per frame (the two
alternate over ``--runs`` runs, medians), volume memory, and the F-score of each mesh against
the room's ground truth (goal: difference <= 0.005). ``--learned`` adds the learned field
(the 4 cm checkpoint by default) on the same frames, dense (``FeatureField``) and on sparse
blocks (``SparseFeatureField``, ``clip=z``: the floor's height bounds the blocks, its extent
does not; ``learned_sparse`` allocates the frustum's blocks, the dense field's voxels, and
``learned_observed`` those the depth observes), a line of ratios for each, and on the room
the two fields on the same voxels (``clip=grid``): the largest difference of ``V_psi`` and of
the queries at the observed voxels, the refinement's time ratio, the mesh F-scores.

Usage::

    python bench/scale.py [--frames 600] [--voxel 0.04] [--width 640 --height 480]
                          [--learned] [--checkpoint shipped_4cm] [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def vm_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return 0


def make_scene(args):
    from uniffield.data.synthetic.floor import SyntheticFloor

    return SyntheticFloor(
        seed=args.seed, num_frames=args.frames, width=args.width, height=args.height
    )


def fuse_timed(scene, integrate, prepare=None) -> list[float]:
    """Render every frame of ``scene``, ``prepare`` it (untimed) and time ``integrate`` on it;
    the seconds per frame. The thread governor re-measures between frames."""
    from uniffield.threads import tick

    times = []
    for i in range(len(scene)):
        frame = scene.get_frame(i)
        item = frame if prepare is None else prepare(frame)
        tick()
        t = time.perf_counter()
        integrate(item)
        times.append(time.perf_counter() - t)
    return times


def child(args) -> None:
    """Runs in a child process: fuse the floor with ``args.child``; one JSON line."""
    import torch

    from uniffield.geometry.mesh import write_ply
    from uniffield.threads import configure_threads
    from uniffield.types import VoxelGrid

    configure_threads("auto")  # as uniffield fuse does: the cores other processes leave free
    scene = make_scene(args)
    lo, hi = scene.bounds()
    vs = args.voxel
    rss0 = vm_kb("VmRSS")
    if args.child == "ours":
        from uniffield.backends.sparse import SparseBackend

        # the grid only anchors the voxel indexing: the sparse map grows where frames look
        origin = tuple(float(v) for v in np.floor(np.asarray(lo) / vs) * vs - vs / 2)
        b = SparseBackend(
            VoxelGrid(origin, vs, (8, 8, 8)),
            truncation=3.0,
            depth_max=args.depth_max,
            max_gb=args.max_gb,
        )
        times = fuse_timed(scene, b.integrate)
        mesh = b.extract_mesh()
        volume = b.memory_bytes()
        observed = int((b.volume_pool("weight") > 0).sum())  # the allocated blocks' voxels
    elif args.child == "open3d":
        from uniffield.fusion.open3d_reference import Open3DFusion

        fusion = Open3DFusion(vs, truncation=3.0, depth_max=args.depth_max, block_count=10000)
        # the conversion to Open3D's images is not timed
        times = fuse_timed(scene, lambda p: fusion.integrate_prepared(*p), fusion.prepare)
        mesh = fusion.extract_mesh()
        hm = fusion.vbg.hashmap()
        block_bytes = 8**3 * (1 + 1 + 3) * 4
        volume = int(hm.capacity()) * (block_bytes + 3 * 4)
        wt = fusion.vbg.attribute("weight").numpy()
        observed = int((wt[: int(hm.size())] > 0).sum()) if wt.size else 0
    elif args.child in ("learned", "learned_sparse", "learned_observed"):
        from uniffield.field import FeatureField
        from uniffield.field.sparse import SparseFeatureField
        from uniffield.model import resolve_image_size
        from uniffield.shipped import checkpoint_path

        sparse = args.child != "learned"
        kind = SparseFeatureField if sparse else FeatureField
        # sparse: the floor's height bounds the blocks (clip=z), its extent does not; the
        # frustum's blocks (the dense field's voxels) or those the depth observes
        extra = {"clip": "z", "max_gb": args.max_gb} if sparse else {}
        if sparse:
            extra["allocate"] = "observed" if args.child == "learned_observed" else "frustum"
        field = kind.from_checkpoint(
            checkpoint_path(args.checkpoint),
            grid=VoxelGrid.from_bounds(tuple(lo), tuple(hi), vs),
            dtype=torch.float16,
            **extra,
        )
        # the encoder at the checkpoint's training size, as uniffield fuse does
        field.model.image_size = resolve_image_size("trained", field.config)
        times = fuse_timed(scene, field.integrate)
        t = time.perf_counter()
        mesh = field.mesh(color=None)
        times_refine = time.perf_counter() - t
        volume = field.memory_bytes
        if sparse:
            st = field.statistics
            observed = int((st.weight[: st.pools.per * field.num_blocks] > 0).sum())
        else:
            observed = int(field.observed().sum())
    else:
        raise SystemExit(f"unknown child {args.child}")
    out = Path(args.out) / f"{args.child}.ply"
    write_ply(mesh, out)
    row = {
        "method": args.child,
        "frames": len(times),
        "ms_per_frame": round(1000 * statistics.median(times), 2),
        "fps": round(1.0 / statistics.median(times), 2),
        "fuse_total_s": round(sum(times), 2),
        "volume_gb": round(volume / 1e9, 4),
        "peak_rss_gb": round(vm_kb("VmHWM") / 1e6, 3),
        "rss_growth_gb": round((vm_kb("VmHWM") - rss0) / 1e6, 3),
        "observed_m3": round(observed * vs**3, 3),
        "bytes_per_observed_m3": round(volume / max(observed * vs**3, 1e-9)),
        "torch_threads": torch.get_num_threads(),
        "mesh": str(out),
    }
    if args.child.startswith("learned"):
        row["refine_and_mesh_s"] = round(times_refine, 2)
    print(json.dumps(row), flush=True)


def run_child(args, method: str, out: str) -> dict:
    cmd = [sys.executable, __file__, "--child", method, "--out", out]
    for k in ("frames", "voxel", "width", "height", "seed", "depth_max", "max_gb", "checkpoint"):
        cmd += [f"--{k.replace('_', '-')}", str(getattr(args, k))]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        return {"method": method, "error": r.stderr[-1500:]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def room_compare(args) -> dict:
    """Dense vs sparse backend on one synthetic room, in this process."""
    from uniffield.backends.dense import DenseBackend
    from uniffield.backends.sparse import SparseBackend
    from uniffield.data.synthetic import SyntheticScene
    from uniffield.eval.mesh_metrics import cull_mesh_to_observed, mesh_metrics
    from uniffield.training.data import scene_grid

    scene = SyntheticScene("test", 0, num_frames=60, width=args.width, height=args.height)
    frames = [scene.get_frame(i) for i in range(len(scene))]
    grid = scene_grid(scene, args.voxel, 8)
    gt = cull_mesh_to_observed(scene.gt_mesh(), frames, tolerance=0.05)
    times: dict[str, list[float]] = {"dense": [], "sparse": []}
    out: dict[str, dict] = {}
    for _ in range(args.runs):
        for name, cls in (("dense", DenseBackend), ("sparse", SparseBackend)):
            b = cls(grid, truncation=3.0, depth_max=args.depth_max)
            t = time.perf_counter()
            for f in frames:
                b.integrate(f)
            times[name].append((time.perf_counter() - t) / len(frames))
            if name not in out:
                m = mesh_metrics(b.extract_mesh(), gt, threshold=0.05)
                out[name] = {"fscore": float(m["mesh/fscore"]), "volume_gb": b.memory_bytes() / 1e9}
    d, s_ = statistics.median(times["dense"]), statistics.median(times["sparse"])
    return {
        "figure": "dense_vs_sparse_room",
        "scene": scene.name,
        "grid": list(grid.dims),
        "dense_ms": round(1000 * d, 2),
        "sparse_ms": round(1000 * s_, 2),
        "time_ratio_sparse_over_dense": round(s_ / d, 3),
        "dense_fscore": round(out["dense"]["fscore"], 4),
        "sparse_fscore": round(out["sparse"]["fscore"], 4),
        "fscore_diff": round(out["sparse"]["fscore"] - out["dense"]["fscore"], 4),
        "dense_volume_gb": round(out["dense"]["volume_gb"], 4),
        "sparse_volume_gb": round(out["sparse"]["volume_gb"], 4),
        "runs": args.runs,
        "goal": "|fscore_diff| <= 0.005",
    }


def learned_room_compare(args) -> dict:
    """The learned field, dense and on sparse blocks (``clip=grid``: the same voxels), on one
    synthetic room, in this process: the same outputs, and the refinement's time ratio."""
    import torch

    from uniffield.data.synthetic import SyntheticScene
    from uniffield.eval.mesh_metrics import cull_mesh_to_observed, mesh_metrics
    from uniffield.field import FeatureField
    from uniffield.field.sparse import SparseFeatureField
    from uniffield.model import resolve_image_size
    from uniffield.shipped import checkpoint_path

    scene = SyntheticScene("test", 0, num_frames=60, width=args.width, height=args.height)
    frames = [scene.get_frame(i) for i in range(len(scene))]
    ckpt = checkpoint_path(args.checkpoint)
    dense = FeatureField.from_checkpoint(ckpt, bounds=scene.bounds(), voxel_size=args.voxel)
    sparse = SparseFeatureField.from_checkpoint(ckpt, grid=dense.grid, clip="grid")
    size = resolve_image_size("trained", dense.config)
    dense.model.image_size = sparse.model.image_size = size
    gt = cull_mesh_to_observed(scene.gt_mesh(), frames, tolerance=0.05)
    fuse: dict[str, list[float]] = {"dense": [], "sparse": []}
    for f in frames:
        for name, field in (("dense", dense), ("sparse", sparse)):
            t = time.perf_counter()
            field.integrate(f)
            fuse[name].append(time.perf_counter() - t)
    refine: dict[str, list[float]] = {"dense": [], "sparse": []}
    for _ in range(args.runs):
        for name, field in (("dense", dense), ("sparse", sparse)):
            field.invalidate()
            t = time.perf_counter()
            field.refined() if name == "dense" else field.refresh()
            refine[name].append(time.perf_counter() - t)
    obs = dense.observed()
    diff = float((dense.refined()[0][:, obs] - sparse.refined()[0][:, obs]).abs().max())
    pts = torch.nonzero(obs).float()[:: max(1, int(obs.sum()) // 20000)]
    pts = torch.as_tensor(dense.grid.origin) + (pts + 0.5) * dense.grid.voxel_size
    qd, qs = dense.query(pts.numpy()), sparse.query(pts.numpy())
    qdiff = max(float(np.abs(qd[k] - qs[k]).max()) for k in qd)
    fs = {
        name: float(mesh_metrics(field.mesh(color=None), gt, threshold=0.05)["mesh/fscore"])
        for name, field in (("dense", dense), ("sparse", sparse))
    }
    med = {k: statistics.median(v) for k, v in refine.items()}
    return {
        "figure": "learned_dense_vs_sparse_room",
        "scene": scene.name,
        "grid": list(dense.grid.dims),
        "checkpoint": args.checkpoint,
        "integrate_ms": {k: round(1000 * statistics.median(v), 1) for k, v in fuse.items()},
        "refine_s": {k: round(v, 3) for k, v in med.items()},
        "refine_ratio_sparse_over_dense": round(med["sparse"] / med["dense"], 3),
        "memory_mb": {
            "dense": round(dense.memory_bytes / 1e6, 1),
            "sparse": round(sparse.memory_bytes / 1e6, 1),
        },
        "v_psi_max_abs_diff_observed": diff,
        "query_max_abs_diff": qdiff,
        "fscore": {k: round(v, 4) for k, v in fs.items()},
        "fscore_diff": round(fs["sparse"] - fs["dense"], 4),
        "runs": args.runs,
    }


def main() -> None:
    from uniffield.threads import tune_allocator

    tune_allocator()  # as the commands do (uniffield/threads.py)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--voxel", type=float, default=0.04)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--depth-max", type=float, default=5.0)
    ap.add_argument("--max-gb", type=float, default=8.0, help="the sparse backend's budget")
    ap.add_argument(
        "--learned", action="store_true", help="also the learned field, dense and sparse"
    )
    ap.add_argument("--checkpoint", default="shipped_4cm")
    ap.add_argument("--runs", type=int, default=3, help="runs of the dense vs sparse room")
    ap.add_argument("--skip-room", action="store_true", help="no dense vs sparse room figure")
    ap.add_argument("--quick", action="store_true", help="120 frames at 320x240")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    if args.quick:
        args.frames, args.width, args.height = 120, 320, 240
    from uniffield.eval.mesh_metrics import mesh_metrics
    from uniffield.geometry.mesh import read_mesh

    if not args.skip_room:
        print(json.dumps(room_compare(args)), flush=True)
        if args.learned:
            print(json.dumps(learned_room_compare(args)), flush=True)
    scene = make_scene(args)
    gt = scene.gt_mesh()
    lo, hi = scene.bounds()
    print(
        json.dumps(
            {
                "scene": scene.name,
                "size_m": [round(float(v), 2) for v in np.asarray(hi) - np.asarray(lo)],
                "frames": len(scene),
                "image": [args.width, args.height],
                "voxel_size": args.voxel,
            }
        ),
        flush=True,
    )
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        learned = ["learned", "learned_sparse", "learned_observed"]
        methods = ["ours", "open3d"] + (learned if args.learned else [])
        for method in methods:
            row = run_child(args, method, tmp)
            if "error" not in row:
                m = mesh_metrics(read_mesh(row.pop("mesh")), gt, threshold=0.05)
                row.update({k: round(float(v), 4) for k, v in m.items() if k.startswith("mesh/")})
            rows[method] = row
            print(json.dumps(row), flush=True)
    ours, o3d = rows.get("ours", {}), rows.get("open3d", {})
    if "error" not in ours and "error" not in o3d:
        print(
            json.dumps(
                {
                    "ratio": "ours / open3d",
                    "time": round(ours["ms_per_frame"] / o3d["ms_per_frame"], 3),
                    "volume_memory": round(ours["volume_gb"] / o3d["volume_gb"], 3),
                    "rss_growth": round(ours["rss_growth_gb"] / max(o3d["rss_growth_gb"], 1e-6), 3),
                    "fscore_diff": round(ours["mesh/fscore"] - o3d["mesh/fscore"], 4),
                    "goal": "volume_memory <= 2",
                }
            ),
            flush=True,
        )
    dense = rows.get("learned", {})
    for name in ("learned_sparse", "learned_observed"):
        sp = rows.get(name, {})
        if not dense or not sp or "error" in dense or "error" in sp:
            continue
        print(
            json.dumps(
                {
                    "ratio": f"{name} / learned (dense)",
                    "time": round(sp["ms_per_frame"] / dense["ms_per_frame"], 3),
                    "refine_and_mesh": round(
                        sp["refine_and_mesh_s"] / dense["refine_and_mesh_s"], 3
                    ),
                    "volume_memory": round(sp["volume_gb"] / dense["volume_gb"], 3),
                    "peak_rss": round(sp["peak_rss_gb"] / dense["peak_rss_gb"], 3),
                    "fscore_diff": round(sp["mesh/fscore"] - dense["mesh/fscore"], 4),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
