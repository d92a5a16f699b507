"""Quality of a trained checkpoint on unseen synthetic test scenes, against classical fusion.

For each test scene and each number of reference frames ``M_ref``: the model builds ``V_psi`` from
the reference frames and renders held-out target views (VolSDF, surface found from the field
itself); its TSDF decoded at the voxel centres gives a mesh. The classical baseline fuses the same
reference frames (depth and colour) into a TSDF at the same voxel size; its mesh, ray-cast at the
target views, gives the baseline's colour (``base_psnr``). A second, stronger classical baseline
volume-renders the same fused TSDF and colour with the model's own VolSDF renderer and settings
(``base_vr_psnr``; no network), so that the comparison of rendering methods is separated from the
comparison of what the network adds. ``exact_fscore`` meshes the scene's exact TSDF at the same
voxel centres and over the same observed voxels: the F-score of a perfect TSDF at this voxel
size, a ceiling for both. Prints one JSON line per scene and ``M_ref``, then the medians.

Usage::

    python bench/train_quality.py --checkpoint checkpoints/synthetic_small/model.ckpt \
        [--scenes 10] [--m-ref 10 50] [--targets 3]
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


def evaluate_scene(
    module, scene, m_ref: int, n_tgt: int, teacher, render: bool = True
) -> dict[str, float]:
    from uniffield.backends.dense import DenseBackend
    from uniffield.eval.images import psnr
    from uniffield.eval.mesh_metrics import cull_mesh_to_observed, mesh_metrics
    from uniffield.geometry.mesh import extract_mesh
    from uniffield.rendering.mesh_raycast import MeshRaycaster
    from uniffield.training.data import frames_tensors, scene_grid

    model = module.model
    n = len(scene)
    ref_idx = np.linspace(0, n - 1, m_ref).round().astype(int)
    free = [i for i in range(n) if i not in set(ref_idx.tolist())]
    tgt_idx = [free[int(k)] for k in np.linspace(0, len(free) - 1, n_tgt).round()]
    refs = [scene.get_frame(int(i)) for i in ref_idx]
    tgts = [scene.get_frame(int(i)) for i in tgt_idx]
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
    observed = (backend.weight() > 0).float()
    base_mesh = backend.extract_mesh()
    gt = cull_mesh_to_observed(scene.gt_mesh(), refs)
    out = {"m_ref": m_ref}
    # all meshes over the voxels the reference frames observed; ``exact``: the scene's exact
    # TSDF at the same voxel centres, what a perfect TSDF at this voxel size would score
    exact = torch.from_numpy(scene.gt_tsdf(grid, trunc_m))
    meshes = {
        "ours": extract_mesh(tsdf, observed, grid),
        "base": base_mesh,
        "exact": extract_mesh(exact, observed, grid),
    }
    for key, mesh in meshes.items():
        m = mesh_metrics(mesh, gt)
        for k in ("precision", "recall", "fscore"):
            out[f"{key}_{k}"] = m[f"mesh/{k}"]
    if not render:
        return out
    source = FieldSource(field, trunc_m)
    base_source = FieldSource(classical_field(backend, grid), trunc_m)
    caster = MeshRaycaster(base_mesh) if not base_mesh.is_empty else None
    ps_ours, ps_base, ps_vr, cos = [], [], [], []
    for f in tgts:
        target = f.rgb.astype(np.float32) / 255.0
        maps = model.renderer.render(source, f.camera)
        ps_ours.append(psnr(np.clip(maps["rgb"], 0, 1), target))
        base_rgb = caster.render(f.camera)["rgb"] if caster else np.zeros_like(target)
        ps_base.append(psnr(base_rgb, target))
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
    if cos:
        out["ours_feature_cos_dist"] = float(np.mean(cos))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--first-scene", type=int, default=0)
    ap.add_argument("--m-ref", type=int, nargs="+", default=[10, 50])
    ap.add_argument("--targets", type=int, default=3)
    ap.add_argument("--frames", type=int, default=80, help="frames per test scene")
    ap.add_argument(
        "--split",
        default="test",
        choices=["test", "val"],
        help="synthetic split (choose checkpoints and settings on val, report test)",
    )
    ap.add_argument("--mesh-only", action="store_true", help="F-scores only (no rendering)")
    args = ap.parse_args()

    from uniffield import plugins
    from uniffield.data.synthetic import SyntheticScene
    from uniffield.training.checkpoint import load_module

    module = load_module(args.checkpoint)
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
                **evaluate_scene(module, scene, m, args.targets, teacher, not args.mesh_only),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    for m in args.m_ref:
        sel = [r for r in rows if r["m_ref"] == m]
        med = {
            k: statistics.median(r[k] for r in sel) for k in sel[0] if k not in ("scene", "m_ref")
        }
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


if __name__ == "__main__":
    main()
