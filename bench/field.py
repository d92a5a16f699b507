"""FeatureField speed and fast-render accuracy, each figure against a reference in the same run.

Speed figures use 640x480 input frames of a synthetic scene into a 240x240x96 grid at 4 cm, and
the shipped checkpoint's architecture with 32-channel image features (``encoder.out_channels=32``,
weights random: speed does not depend on them). One JSON line per figure: ``ours``, ``reference``
(the straightforward path computing the same thing), ``ratio = ours / reference``, medians of
``--runs`` runs (the slow references may run fewer times, said in ``reference_runs``):

- ``integrate_s``: one frame: encoder, back-projection into the running statistics, TSDF fusion,
  indicators (no refiner); frustum-culled and chunked. Reference: the model's batch path
  (``UniFFieldModel.input_volumes``) for that one frame over the whole grid.
- ``refine_full_s``: the refiner over the whole grid (chunked windows with the receptive halo).
  Reference: one call of the refiner over the whole volume.
- ``refine_after_frame_s``: lazy refinement after one new frame. Reference: the full refine.
- ``mesh_s``: from a refined field whose TSDF cache is stale (as after new frames), the TSDF head
  at the centres of the voxels the mesh may use (the observed ones) + marching cubes. Reference:
  every head decoded at every voxel (``query``) + marching cubes.
- ``render_rgb_s`` / ``render_feature_s``: one 640x480 map, surface-guided (feature: composite
  then decode). Reference: the full VolSDF renderer (``n_stratified + n_surface`` samples).
- ``peak_gb_400x400x104``: peak resident memory (``VmHWM``) of a child process that builds a
  400x400x104 field (float16 storage), integrates frames, refines, meshes and renders.

Accuracy of the fast renderer (``fast_render_accuracy``): with the trained shipped checkpoint on
an unseen test scene (and with its beta scaled by ``--sharper``, a sharper density), PSNR of
fast and full renders against the ground truth, their gap view by view (``psnr_gap_db`` the
median, ``psnr_gap_max_db`` the largest in magnitude), and the feature cosine distance between
them.

Usage::

    python bench/field.py [--runs 3] [--frames 5] [--quick] [--skip-peak] [--skip-accuracy]
                          [--image-size trained|native]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
CKPT = REPO / "checkpoints" / "synthetic_small" / "model.ckpt"
PAPER_GPU_S = {"integrate_s": 0.04, "mesh_s": 1.26, "render_feature_s": 7.70}


def emit(name: str, ours: list[float], ref: list[float] | None, **extra) -> None:
    row = {"figure": name, "ours": round(statistics.median(ours), 4), "runs": len(ours)}
    if ref:
        r = statistics.median(ref)
        row.update(reference=round(r, 4), reference_runs=len(ref), ratio=round(row["ours"] / r, 4))
    if name in PAPER_GPU_S:
        row["paper_gpu"] = PAPER_GPU_S[name]
    row.update(extra)
    print(json.dumps(row), flush=True)


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def build_model(channels: int = 32, ckpt: Path = CKPT, image_size: str = "trained"):
    """The checkpoint's architecture with ``channels`` image features (random weights), its
    encoder seeing frames at ``image_size`` (``trained``, what ``uniffield fuse`` uses by
    default, or ``native``)."""
    from uniffield.model import build_model as build
    from uniffield.model import resolve_image_size
    from uniffield.training.checkpoint import read_checkpoint

    cfg = read_checkpoint(ckpt)["hyper_parameters"]["config"]
    cfg["encoder"] = {**cfg["encoder"], "out_channels": channels}
    torch.manual_seed(0)
    model = build(cfg, 384).eval()
    model.image_size = resolve_image_size(image_size, cfg)
    return model, cfg


def scene_frames(n, width=640, height=480, split="test", index=0, noise=False):
    from uniffield.data.synthetic import SyntheticScene

    scene = SyntheticScene(
        split, index, num_frames=max(n, 10) * 4, width=width, height=height, noise=noise
    )
    step = len(scene) // n
    return scene, [scene.get_frame(i * step) for i in range(n)]


def centred_grid(scene, dims, voxel: float):
    from uniffield.types import VoxelGrid

    lo, hi = scene.bounds()
    centre = (np.asarray(lo) + np.asarray(hi)) / 2
    origin = np.round((centre - np.asarray(dims) * voxel / 2) / voxel) * voxel
    return VoxelGrid(tuple(origin), voxel, tuple(dims))


def speed(args) -> None:
    from uniffield.field import FeatureField
    from uniffield.geometry.mesh import extract_mesh
    from uniffield.training.data import frames_tensors

    model, cfg = build_model(32, args.checkpoint, args.image_size)
    scene, frames = scene_frames(args.frames + args.runs + 1)
    grid = centred_grid(scene, (240, 240, 96), 0.04)
    field = FeatureField(model, grid, config=cfg)
    field.integrate(frames[0])  # warm-up
    ours = [timed(lambda f=f: field.integrate(f)) for f in frames[1 : 1 + args.frames]]
    ref = []
    for f in frames[:2]:
        t = frames_tensors([f])
        with torch.no_grad():
            ref.append(
                timed(
                    lambda t=t: model.input_volumes(t["rgb"], t["depth"], t["K"], t["pose"], grid)
                )
            )
    emit(
        "integrate_s",
        ours,
        ref[1:],
        threads=torch.get_num_threads(),
        grid=list(grid.dims),
        image=[640, 480],
        encoder_image=list(model.image_size or (640, 480)),
        channels=32,
    )

    if args.quick:
        return
    full = []
    for _ in range(max(1, args.runs - 1)):
        field.invalidate()  # everything changed: a full (chunked) refinement
        full.append(timed(field.refined))
    n_chunks = field.last_refined_chunks
    vols = field.input_volumes()
    with torch.no_grad():
        ref_full = [timed(lambda v=vols: model.refine(v))]
    del vols
    emit("refine_full_s", full, ref_full, chunks=n_chunks)

    lazy, counts = [], []
    for f in frames[1 + args.frames : 1 + args.frames + args.runs]:
        field.integrate(f)
        lazy.append(timed(field.refined))
        counts.append(field.last_refined_chunks)
    emit("refine_after_frame_s", lazy, full, chunks=counts, of_chunks=field.num_chunks)

    meshes = []
    for _ in range(args.runs):
        field._tsdf_cache = None  # decode the TSDF again (the refined field stays)
        meshes.append(timed(lambda: field.mesh(color=None)))
    obs = field.observed().float()

    def reference_mesh():
        centres = grid.voxel_centers().reshape(-1, 3)
        tsdf = np.concatenate([field.query(c)["tsdf"][:, 0] for c in np.array_split(centres, 64)])
        extract_mesh(torch.from_numpy(tsdf.reshape(grid.dims)), obs, grid)

    emit("mesh_s", meshes, [timed(reference_mesh)], vertices=len(field.mesh(color=None).vertices))

    cam = frames[-1].color_camera
    for name, layers, opts in (
        ("render_rgb_s", ("rgb", "depth"), {}),
        ("render_feature_s", ("feature",), {"mode": "composite_then_decode"}),
    ):
        ours = [
            timed(lambda ly=layers, o=opts: field.render(cam, ly, fast=True, **o))
            for _ in range(args.runs)
        ]
        with torch.no_grad():
            ref = [timed(lambda: model.renderer.render(field, cam))]
        emit(name, ours, ref, size=[cam.width, cam.height])


def set_beta(field, beta: float) -> None:
    """Set the renderer's VolSDF beta (``beta_min + softplus(raw)``), metres."""
    import math

    bm = field.model.renderer.beta_module
    with torch.no_grad():
        bm.raw.fill_(math.log(math.expm1(beta - bm.beta_min)))


def accuracy(args, beta_scale: float = 1.0) -> None:
    """Fast vs full rendering of the trained checkpoint on an unseen scene (its training size);
    ``beta_scale < 1``: the same weights with a sharper density (beta scaled)."""
    from uniffield.eval.images import psnr
    from uniffield.field import FeatureField
    from uniffield.training.data import scene_grid

    scene, frames = scene_frames(30, 160, 120, "test", 1, noise=True)
    field = FeatureField.from_checkpoint(args.checkpoint, grid=scene_grid(scene, 0.08, 4))
    if beta_scale != 1.0:
        set_beta(field, float(field.model.renderer.beta.detach()) * beta_scale)
    for f in frames[::2]:
        field.integrate(f)
    rows = []
    for f in frames[1::5][:3]:
        cam = f.color_camera.scaled(320, 240)
        gt = scene.render_view(cam)["rgb"]
        full = field.render(cam, ("rgb", "feature"))
        for mode in ("per_sample", "composite_then_decode"):
            fast = field.render(cam, ("rgb", "feature"), fast=True, mode=mode)
            a, b = torch.from_numpy(fast["feature"]), torch.from_numpy(full["feature"])
            cos = 1 - torch.nn.functional.cosine_similarity(a, b, dim=-1, eps=1e-6)
            rows.append(
                {
                    "mode": mode,
                    "psnr_full": psnr(np.clip(full["rgb"], 0, 1), gt),
                    "psnr_fast": psnr(np.clip(fast["rgb"], 0, 1), gt),
                    "feature_cos_fast_vs_full": float(cos.mean()),
                }
            )
    for mode in ("per_sample", "composite_then_decode"):
        sel = [r for r in rows if r["mode"] == mode]
        med = {k: statistics.median(r[k] for r in sel) for k in sel[0] if k != "mode"}
        gaps = [r["psnr_full"] - r["psnr_fast"] for r in sel]  # paired, view by view
        med["psnr_gap_db"] = statistics.median(gaps)
        med["psnr_gap_max_db"] = max(gaps, key=abs)
        print(
            json.dumps(
                {
                    "figure": "fast_render_accuracy",
                    "mode": mode,
                    "views": len(sel),
                    "size": [320, 240],
                    **{k: round(v, 4) for k, v in med.items()},
                    "beta": round(float(field.model.renderer.beta.detach()), 5),
                    "beta_scale": beta_scale,
                    "goal": "|psnr_gap| <= 0.5 dB on every view, feature_cos <= 0.01",
                }
            ),
            flush=True,
        )


def peak_child(args) -> None:
    """Runs in a child process: a 400x400x104 field, float16 storage, a few frames."""
    from uniffield.field import FeatureField

    model, cfg = build_model(32, args.checkpoint)
    scene, frames = scene_frames(3)
    grid = centred_grid(scene, (400, 400, 104), 0.04)
    field = FeatureField(model, grid, config=cfg, dtype=torch.float16)
    for f in frames:
        field.integrate(f)
    field.refined()
    field.mesh(color=None)
    field.render(frames[-1].color_camera.scaled(320, 240), ("rgb", "feature"), fast=True)
    # VmHWM: this process image's own peak (ru_maxrss would count the parent's pages that the
    # fork before exec mapped, i.e. everything the bench held at that moment)
    status = Path("/proc/self/status").read_text().splitlines()
    hwm_kb = next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))
    print(json.dumps({"bytes": field.memory_bytes, "peak_bytes": hwm_kb * 1024}))


def peak(args) -> None:
    cmd = [sys.executable, __file__, "--peak-child", "--checkpoint", str(args.checkpoint)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        print(json.dumps({"figure": "peak_gb_400x400x104", "error": r.stderr[-500:]}))
        return
    got = json.loads(r.stdout.strip().splitlines()[-1])
    held, peak_b = got["bytes"], got["peak_bytes"]
    print(
        json.dumps(
            {
                "figure": "peak_gb_400x400x104",
                "ours": round(peak_b / 1e9, 3),
                "volumes_gb": round(held / 1e9, 3),
                "dtype": "float16",
                "goal": 4.0,
            }
        ),
        flush=True,
    )


def main() -> None:
    from uniffield.threads import tune_allocator

    tune_allocator()  # as the commands do (uniffield/threads.py)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument(
        "--checkpoint",
        type=Path,
        default=CKPT,
        help="trained checkpoint (accuracy); its architecture, 32 channels, for the speed figures",
    )
    ap.add_argument("--frames", type=int, default=5, help="frames timed for integrate_s")
    ap.add_argument(
        "--image-size",
        default="trained",
        choices=["trained", "native"],
        help="the size the encoder sees frames at (uniffield fuse's model.image_size)",
    )
    ap.add_argument(
        "--quick",
        action="store_true",
        help="only integrate_s (a minute): no refinement, mesh, render, accuracy or peak figures",
    )
    ap.add_argument(
        "--sharper",
        type=float,
        default=0.25,
        help="also the accuracy with the checkpoint's beta scaled by this (0: not)",
    )
    ap.add_argument("--skip-peak", action="store_true")
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--peak-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.peak_child:
        peak_child(args)
        return
    print(
        json.dumps(
            {"machine": f"{torch.get_num_threads()} torch threads, torch {torch.__version__}"}
        )
    )
    if not args.skip_speed:
        speed(args)
    if not (args.skip_accuracy or args.quick):
        accuracy(args)
        if args.sharper:
            accuracy(args, args.sharper)
    if not (args.skip_peak or args.quick):
        peak(args)


if __name__ == "__main__":
    main()
