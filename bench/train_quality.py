"""Quality of a trained checkpoint on unseen synthetic test scenes, against classical fusion.

For each test scene and each number of reference frames ``M_ref``: the model builds ``V_psi`` from
the reference frames and renders held-out target views (VolSDF, surface found from the field
itself); its TSDF decoded at the voxel centres gives a mesh. The classical baseline fuses the same
reference frames (depth and colour) into a TSDF at the same voxel size; its mesh, ray-cast at the
target views, gives the baseline's colour (``base_psnr``). A second, stronger classical baseline
volume-renders the same fused TSDF and colour with the model's own VolSDF renderer and settings
(``base_vr_psnr``; no network), so that the comparison of rendering methods is separated from the
comparison of what the network adds.

Meshes (precision, recall and F-score at 5 cm):

- ``base``: the fused TSDF over the voxels the reference frames observed.
- ``ours``: the decoded TSDF over the same observed voxels.
- ``ours_ext``: the decoded TSDF also ``--extend`` voxels beyond them into voxels no reference
  view saw (``FeatureField.mesh(extend=...)``): the learned completion at the edges of the views.
- ``ours_ext_occ``: the extension also into voxels a view saw but no depth reached (behind
  observed surfaces), for comparison; it adds surfaces inside solids.
- ``exact``: the scene's exact TSDF at the same voxel centres over the observed voxels, what a
  perfect TSDF at this voxel size would score there.

Two protocols, both reported:

- ``ref_*``: the ground truth culled to what the reference frames saw, meshes as they are. What
  the sparse views missed is not in the ground truth, so completing it cannot count (and counts
  against precision).
- ``seq_*``: the ground truth culled to what the whole sequence (every frame of the scene) saw,
  and each mesh culled to the same visibility, as in the TransformerFusion / NeuralRecon /
  FineRecon evaluations: what the reference frames missed but the sequence saw counts, what no
  frame saw is not scored.
- ``sequncut_*``: the same ground truth, the meshes not culled: every surface a method outputs is
  scored, also where no frame of the sequence looked (stricter on completion).

Prints one JSON line per scene and ``M_ref``, then the medians (``--summarize`` prints the medians
of JSON lines written by several runs, e.g. over parts of the scenes).

Usage::

    python bench/train_quality.py --checkpoint checkpoints/synthetic_small/model.ckpt \
        [--scenes 10] [--m-ref 10 50] [--targets 3] [--extend 1] \
        [--prior-weight auto|none|w0] [--prior-weight-rgb auto|none|w0] [--view-colour 8]
    python bench/train_quality.py --summarize part1.jsonl part2.jsonl
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import torch


class FieldSource:
    """What :meth:`VolSDFRenderer.render` needs: a field function and the truncation."""

    def __init__(self, field_fn, truncation: float) -> None:
        self.field_fn = field_fn
        self.truncation = truncation


def classical_field(backend, grid):
    """The fused TSDF and colour of ``backend`` as a field function (trilinear; +1 outside)."""
    from uniffield.networks.sampling import sample_volume

    vol = torch.cat([backend.tsdf().float()[None], backend.color().float()], 0)[None]
    lower = torch.as_tensor(grid.lower, dtype=torch.float32)

    def fn(points):
        idx = (points.float() - lower) / grid.voxel_size - 0.5
        s = sample_volume(vol, idx[None])
        v = s.values[0]
        tsdf = torch.where(s.valid[0][:, None], v[:, :1], torch.ones_like(v[:, :1]))
        return {"tsdf": tsdf, "rgb": v[:, 1:4].clamp(0, 1)}

    return fn


def in_view_mask(frames, grid, depth_min: float, depth_max: float) -> np.ndarray:
    """``(X, Y, Z)`` bool: the voxels inside some frame's frustum (between the depth limits)."""
    from uniffield.fusion.features import project_voxels

    seen = np.zeros(grid.dims, dtype=bool)
    for f in frames:
        cam = f.camera
        proj = project_voxels(grid, cam, (cam.height, cam.width), None, depth_min, depth_max, "cpu")
        seen |= proj.valid.reshape(grid.dims).numpy()
    return seen


def evaluate_scene(
    module,
    scene,
    m_ref: int,
    n_tgt: int,
    teacher,
    render: bool = True,
    extend: int = 1,
    view_colour: int = 0,
) -> dict[str, float]:
    from uniffield.backends.dense import DenseBackend
    from uniffield.eval.images import psnr
    from uniffield.eval.mesh_metrics import cull_mesh_to_observed, mesh_metrics
    from uniffield.geometry.mesh import completion_mask, extract_mesh
    from uniffield.rendering.mesh_raycast import MeshRaycaster
    from uniffield.training.data import frames_tensors, scene_grid

    model = module.model
    n = len(scene)
    ref_idx = np.linspace(0, n - 1, m_ref).round().astype(int)
    free = [i for i in range(n) if i not in set(ref_idx.tolist())]
    tgt_idx = [free[int(k)] for k in np.linspace(0, len(free) - 1, n_tgt).round()]
    frames = [scene.get_frame(i) for i in range(n)]
    refs = [frames[int(i)] for i in ref_idx]
    tgts = [frames[int(i)] for i in tgt_idx]
    grid = scene_grid(
        scene,
        float(module.config["data"]["voxel_size"]),
        int(getattr(model.refiner, "multiple_of", 1)),
    )
    t = frames_tensors(refs)
    with torch.no_grad():
        v_psi = model(t["rgb"], t["depth"], t["K"], t["pose"], grid)
        field = model.field(v_psi, grid)
        centres = torch.from_numpy(grid.voxel_centers().reshape(-1, 3)).float()
        tsdf = torch.cat([field(c)["tsdf"] for c in centres.split(65536)]).reshape(grid.dims)
    trunc_m = model.truncation * grid.voxel_size
    backend = DenseBackend(grid, truncation=model.truncation, depth_max=model.depth_max)
    for f in refs:
        backend.integrate(f)
    observed = backend.weight() > 0
    in_view = in_view_mask(refs, grid, model.depth_min, model.depth_max)
    base_mesh = backend.extract_mesh()
    out = {"m_ref": m_ref}
    # ``exact``: the scene's exact TSDF at the same voxel centres over the observed voxels
    exact = torch.from_numpy(scene.gt_tsdf(grid, trunc_m))
    meshes = {
        "ours": extract_mesh(tsdf, observed.float(), grid),
        "ours_ext": extract_mesh(tsdf, completion_mask(observed, extend, in_view), grid),
        "ours_ext_occ": extract_mesh(tsdf, completion_mask(observed, extend), grid),
        "base": base_mesh,
        "exact": extract_mesh(exact, observed.float(), grid),
    }
    gt = scene.gt_mesh()
    gt_seq = cull_mesh_to_observed(gt, frames)
    protocols = {
        "ref": (cull_mesh_to_observed(gt, refs), lambda m: m),
        "seq": (gt_seq, lambda m: cull_mesh_to_observed(m, frames)),
        "sequncut": (gt_seq, lambda m: m),
    }
    for proto, (gt_p, cull) in protocols.items():
        for key, mesh in meshes.items():
            m = mesh_metrics(cull(mesh), gt_p)
            for k in ("precision", "recall", "fscore"):
                out[f"{proto}_{key}_{k}"] = m[f"mesh/{k}"]
    if not render:
        return out
    source = FieldSource(field, trunc_m)
    base_source = FieldSource(classical_field(backend, grid), trunc_m)
    caster = MeshRaycaster(base_mesh) if not base_mesh.is_empty else None
    ps_ours, ps_base, ps_vr, cos = [], [], [], []
    ps_views: dict[str, list[float]] = {"ours": [], "base": []}
    views = None
    if view_colour:
        from uniffield.rendering.views import ViewColour

        views = ViewColour(views=view_colour)
        for f in refs:
            views.add(f)
    for f in tgts:
        target = f.rgb.astype(np.float32) / 255.0
        maps = model.renderer.render(source, f.camera)
        ps_ours.append(psnr(np.clip(maps["rgb"], 0, 1), target))
        base_r = caster.render(f.camera) if caster else None
        base_rgb = base_r["rgb"] if base_r else np.zeros_like(target)
        ps_base.append(psnr(base_rgb, target))
        if views is not None:
            from uniffield.field import FeatureField

            shape = target.shape[:2]
            surface, hit = FeatureField.surface_of(maps, False, shape)
            ours_v = views.paint(f.camera, np.clip(maps["rgb"], 0, 1), surface, hit)[0]
            ps_views["ours"].append(psnr(ours_v, target))
            if base_r is not None:
                d = base_r["depth"]
                base_v = views.paint(f.camera, base_rgb, d, d > 0)[0]
                ps_views["base"].append(psnr(base_v, target))
        with torch.no_grad():
            vr = model.renderer.render(base_source, f.camera)["rgb"]
        ps_vr.append(psnr(np.clip(vr, 0, 1), target))
        if teacher is not None and "feature" in maps:
            teach = teacher.upsample(teacher.features(f), target.shape[:2])  # (D, H, W)
            pred = torch.from_numpy(maps["feature"]).permute(2, 0, 1)
            tt = torch.as_tensor(teach)
            valid = tt.norm(dim=0) > 1e-6
            c = torch.nn.functional.cosine_similarity(pred, tt, dim=0)[valid]
            cos.append(float((1 - c).mean()))
    out["ours_psnr"], out["base_psnr"] = float(np.mean(ps_ours)), float(np.mean(ps_base))
    out["base_vr_psnr"] = float(np.mean(ps_vr))
    for key, values in ps_views.items():
        if values:
            out[f"{key}_views_psnr"] = float(np.mean(values))
    if cos:
        out["ours_feature_cos_dist"] = float(np.mean(cos))
    return out


def summarize(rows: list[dict]) -> None:
    """Print the medians of ``rows`` per ``M_ref``."""
    for m in sorted({r["m_ref"] for r in rows}):
        sel = [r for r in rows if r["m_ref"] == m]
        keys = [k for k in sel[0] if k not in ("scene", "m_ref")]
        med = {k: statistics.median(r[k] for r in sel) for k in keys}
        print(
            json.dumps(
                {
                    "summary": "median",
                    "m_ref": m,
                    "scenes": len(sel),
                    **{k: round(v, 4) for k, v in med.items()},
                }
            ),
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--first-scene", type=int, default=0)
    ap.add_argument("--m-ref", type=int, nargs="+", default=[10, 50])
    ap.add_argument("--targets", type=int, default=3)
    ap.add_argument("--frames", type=int, default=80, help="frames per test scene")
    ap.add_argument("--extend", type=int, default=1, help="voxels of learned completion (ours_ext)")
    ap.add_argument(
        "--split",
        default="test",
        choices=["test", "val"],
        help="synthetic split (choose checkpoints and settings on val, report test)",
    )
    ap.add_argument("--mesh-only", action="store_true", help="F-scores only (no rendering)")
    ap.add_argument(
        "--view-colour",
        type=int,
        default=0,
        metavar="K",
        help="also score the colour from the K nearest reference frames at each render's "
        "surface (ours_views_psnr, base_views_psnr; uniffield.rendering.views); 0: off",
    )
    for key in ("prior_weight", "prior_weight_rgb"):
        ap.add_argument(
            "--" + key.replace("_", "-"),
            default="auto",
            help=f"the do-no-harm gate (model.{key}) as uniffield fuse sets it: auto, none or w0",
        )
    ap.add_argument(
        "--summarize",
        type=Path,
        nargs="+",
        metavar="JSONL",
        help="print the medians of the per-scene lines in these files (no evaluation)",
    )
    args = ap.parse_args()
    if args.summarize:
        rows = []
        for path in args.summarize:
            for line in path.read_text().splitlines():
                row = json.loads(line) if line.startswith("{") else {}
                if "scene" in row:
                    rows.append(row)
        if not rows:
            ap.error(f"--summarize: no per-scene lines in {[str(p) for p in args.summarize]}")
        summarize(rows)
        return
    if args.checkpoint is None:
        ap.error("--checkpoint is required (unless --summarize)")

    from omegaconf import OmegaConf

    from uniffield import plugins
    from uniffield.commands.common import load_learned
    from uniffield.data.synthetic import SyntheticScene

    def setting(v: str):
        return None if v.lower() in ("none", "null") else v if v == "auto" else float(v)

    mcfg = OmegaConf.create(
        {
            "checkpoint": str(args.checkpoint),
            "prior_weight": setting(args.prior_weight),
            "prior_weight_rgb": setting(args.prior_weight_rgb),
        }
    )
    _, module = load_learned(mcfg)
    print(
        f"# gate: prior_weight={module.model.prior_weight}, "
        f"prior_weight_rgb={module.model.prior_weight_rgb}",
        flush=True,
    )
    cfg = module.config
    ov = cfg["data"].get("scene_overrides") or {}
    teacher = (
        plugins.registries().build("teacher", cfg["teacher"]) if module.model.feature_dim else None
    )
    rows: list[dict[str, float]] = []
    for i in range(args.first_scene, args.first_scene + args.scenes):
        scene = SyntheticScene(
            args.split,
            i,
            num_frames=max(args.frames, max(args.m_ref) + 5),
            width=int(ov.get("width", 160)),
            height=int(ov.get("height", 120)),
            noise=bool(ov.get("noise", False)),
        )
        if teacher is not None:
            teacher.set_class_names(scene.class_names())
        for m in args.m_ref:
            row = {
                "scene": scene.name,
                **evaluate_scene(
                    module,
                    scene,
                    m,
                    args.targets,
                    teacher,
                    not args.mesh_only,
                    args.extend,
                    args.view_colour,
                ),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    summarize(rows)


if __name__ == "__main__":
    main()
