"""The shipped checkpoints (checkpoints/synthetic_small/, 8 cm; checkpoints/mixed_4cm/, 4 cm): they
load safely and build a field."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from .conftest import REPO

CKPT = REPO / "checkpoints" / "synthetic_small" / "model.ckpt"
pytestmark = pytest.mark.skipif(not CKPT.exists(), reason=f"no shipped checkpoint at {CKPT}")


CKPT_4CM = REPO / "checkpoints" / "mixed_4cm" / "model.ckpt"


@pytest.mark.parametrize("ckpt", [CKPT, CKPT_4CM], ids=["8cm", "4cm"])
def test_shipped_checkpoint_is_small_and_documented(ckpt) -> None:
    assert ckpt.stat().st_size < 20e6
    folder = ckpt.parent
    for name in ("config.yaml", "metrics.json", "training_log.csv", "README.md", "quality.jsonl"):
        assert (folder / name).exists(), name
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["val/feature_cos_dist"] <= 0.325  # the paper's MaskCLIP figure on ScanNet


@pytest.mark.parametrize("name", ["ensemble_1", "ensemble_2", "no_guidance"])
def test_ensemble_members_are_small_documented_and_of_the_same_architecture(name) -> None:
    """The members of ``uncertainty=ensemble`` (``checkpoints/ensemble_*``) and the
    depth-guidance ablation (``checkpoints/no_guidance``): shipped by name, small, documented,
    and of the 8 cm checkpoint's architecture and voxel size (members build fields on its
    grid); the ablation differs in ``model.depth_guidance`` alone."""
    from uniffield.shipped import checkpoint_path
    from uniffield.training.checkpoint import read_checkpoint

    path = checkpoint_path(name)
    assert path.stat().st_size < 20e6
    folder = path.parent
    for f in ("config.yaml", "metrics.json", "training_log.csv"):
        assert (folder / f).exists(), f
    readme = "README.md" if name == "no_guidance" else "../ensemble_1/README.md"
    assert (folder / readme).exists()
    member = read_checkpoint(path)["hyper_parameters"]["config"]
    base = read_checkpoint(CKPT)["hyper_parameters"]["config"]
    for key in ("encoder", "refiner", "head", "renderer"):
        assert member[key] == base[key], key
    assert member["data"]["voxel_size"] == base["data"]["voxel_size"]
    if name == "no_guidance":
        assert member["model"]["depth_guidance"] is False and base["model"]["depth_guidance"]
    else:
        assert member["seed"] != base["seed"]


def test_shipped_4cm_is_selected_by_name_with_its_settings() -> None:
    """``model.checkpoint=shipped_4cm``: the 4 cm checkpoint, trained on synthetic and real scans
    at 160x120 with the gate; ``auto`` / ``trained`` give it its own settings, and the 8 cm one
    both gates too (its TSDF head was fine-tuned under them, stage 4 of its README)."""
    from omegaconf import OmegaConf

    from uniffield.commands.common import checkpoint_path, load_learned

    assert checkpoint_path("shipped_4cm") == CKPT_4CM.resolve()
    _, module = load_learned(OmegaConf.create({"checkpoint": "shipped_4cm"}))
    m = module.model
    assert module.config["data"]["voxel_size"] == pytest.approx(0.04)
    assert module.config["data"]["real"], "trained on real scans"
    assert m.image_size == (160, 120) and (m.prior_weight, m.prior_weight_rgb) == (1.0, 1.0)
    _, old = load_learned(OmegaConf.create({"checkpoint": "shipped"}))
    assert (old.model.prior_weight, old.model.prior_weight_rgb) == (1.0, 1.0)
    assert old.model.image_size == (160, 120)
    off = OmegaConf.create({"checkpoint": "shipped", "prior_weight": None, "image_size": "native"})
    _, plain = load_learned(off)
    assert plain.model.prior_weight is None and plain.model.image_size is None
    with pytest.raises(Exception, match="prior_weight"):
        load_learned(OmegaConf.create({"checkpoint": "shipped", "prior_weight": -1}))


def test_shipped_checkpoint_builds_a_field(scene) -> None:
    from uniffield.networks.unet3d import UNet3D
    from uniffield.training.checkpoint import load_module
    from uniffield.training.data import frames_tensors, scene_grid

    module = load_module(CKPT)
    model = module.model
    assert model.feature_dim == 384 and model.depth_guidance and model.guidance_prior
    assert isinstance(model.refiner, UNet3D)
    assert any(isinstance(m, torch.nn.Dropout3d) and m.p > 0 for m in model.refiner.modules())
    frames = [scene.get_frame(i) for i in range(0, len(scene), 2)]
    t = frames_tensors(frames)
    grid = scene_grid(scene, 0.08, model.refiner.multiple_of)
    with torch.no_grad():
        v_psi = model(t["rgb"], t["depth"], t["K"], t["pose"], grid)
        centres = torch.from_numpy(grid.voxel_centers().reshape(-1, 3)).float()
        out = model.field(v_psi, grid)(centres)
    tsdf = out["tsdf"].numpy()
    assert np.isfinite(tsdf).all() and (tsdf < 0).mean() > 0.05 and (tsdf > 0).mean() > 0.05
    assert torch.isfinite(out["feature"]).all() and torch.isfinite(out["rgb_logvar"]).all()


@pytest.mark.slow
def test_learned_completion_beats_fusion_where_the_scan_saw_more() -> None:
    """Issue 4's mesh criterion on one unseen val scene through the user-facing API: 10 of 40
    frames integrated, the ground truth and every mesh culled to what all 40 saw. The mesh with
    one voxel of learned completion beats classical fusion of the same 10 frames (measured
    +0.009 F-score; required > +0.002), and beats the field's own observed-voxel mesh."""
    from uniffield.backends.dense import DenseBackend
    from uniffield.data.synthetic import SyntheticScene
    from uniffield.eval.mesh_metrics import cull_mesh_to_observed, mesh_metrics
    from uniffield.field import FeatureField
    from uniffield.training.data import scene_grid

    scene = SyntheticScene("val", 0, num_frames=40, width=160, height=120, noise=True)
    frames = [scene.get_frame(i) for i in range(40)]
    refs = [frames[i] for i in np.linspace(0, 39, 10).round().astype(int)]
    grid = scene_grid(scene, 0.08, 4)
    field = FeatureField.from_checkpoint(CKPT, grid=grid)
    m = field.model
    fusion = DenseBackend(grid, truncation=m.truncation, depth_max=m.depth_max)
    for f in refs:
        field.integrate(f)
        fusion.integrate(f)
    gt = cull_mesh_to_observed(scene.gt_mesh(), frames)

    def fscore(mesh) -> float:
        return mesh_metrics(cull_mesh_to_observed(mesh, frames), gt)["mesh/fscore"]

    base, ours = fscore(fusion.extract_mesh()), fscore(field.mesh(None))
    ext = fscore(field.mesh(None, extend=1))
    assert ext > base + 0.002, (ext, base)
    assert ext > ours, (ext, ours)
