"""The learned field's model and training: back-projection, depth guidance, a training run,
checkpoints, and DDP on two CPU processes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from uniffield.backends.dense import DenseBackend
from uniffield.fusion.features import FeatureFusion
from uniffield.model import backproject
from uniffield.types import Camera, VoxelGrid

from .test_cli import run


def _cameras(n: int, w: int = 32, h: int = 24) -> list[Camera]:
    from scipy.spatial.transform import Rotation

    cams = []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("xyz", [0.1 * i, -0.2 * i, 0.05]).as_matrix()
        pose[:3, 3] = [0.1 * i, -0.05 * i, -1.5]
        cams.append(Camera(Camera.from_fov(w, h, 30.0), w, h, pose))
    return cams


def test_batch_backprojection_equals_incremental_fusion() -> None:
    """The differentiable batch path (training) and the incremental one (inference) agree."""
    grid = VoxelGrid((-0.6, -0.5, -0.4), 0.1, (12, 10, 8))
    cams = _cameras(3)
    feats = torch.randn(3, 5, 6, 8, generator=torch.Generator().manual_seed(0))
    mean, var, count = backproject(feats, cams, grid)
    fusion = FeatureFusion(DenseBackend(grid), 5)
    for f, cam in zip(feats, cams):
        fusion.integrate(f, cam)
    torch.testing.assert_close(count, fusion.count().reshape(count.shape), atol=0, rtol=0)
    seen = count > 0
    assert seen.float().mean() > 0.3 and not seen.all()  # some voxels are out of view
    torch.testing.assert_close(mean[:, seen], fusion.mean()[:, seen], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(var[:, seen], fusion.variance()[:, seen], atol=1e-5, rtol=1e-4)
    assert torch.all(mean[:, ~seen] == 0) and torch.all(var[:, ~seen] == 0)


def test_backprojection_is_differentiable() -> None:
    grid = VoxelGrid((-0.6, -0.5, -0.4), 0.1, (6, 5, 4))
    feats = torch.randn(2, 3, 6, 8, requires_grad=True)
    mean, var, _ = backproject(feats, _cameras(2), grid)
    (mean.sum() + var.sum()).backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0


def test_backprojection_in_frame_groups_equals_one_stack(monkeypatch) -> None:
    """Merging the moments of groups of frames (bounded memory for many frames) gives what
    stacking every frame at once gives, values and gradients, also when a group is partial."""
    import uniffield.model as model_mod

    grid = VoxelGrid((-0.6, -0.5, -0.4), 0.1, (12, 10, 8))
    cams = _cameras(7)
    base = torch.randn(7, 4, 6, 8, generator=torch.Generator().manual_seed(1))
    results = []
    for group in (100, 3, 1):
        monkeypatch.setattr(model_mod, "BACKPROJECT_FRAMES", group)
        feats = base.clone().requires_grad_(True)
        mean, var, count = backproject(feats, cams, grid)
        (mean.square().sum() + var.sum()).backward()
        results.append((mean.detach(), var.detach(), count, feats.grad))
    ref = results[0]
    assert (ref[2] >= 3).sum() > 50  # voxels that several groups observe
    for other in results[1:]:
        torch.testing.assert_close(other[2], ref[2], atol=0, rtol=0)
        for a, b in zip(other[:2] + other[3:], ref[:2] + ref[3:]):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="no frames"):
        backproject(base[:0], [], grid)


def _train(tmp_path: Path, *extra: str) -> tuple[dict, Path]:
    out = tmp_path / "train"
    teacher = [] if "teacher=none" in extra else ["teacher.text_encoder=hashing"]
    r = run(
        [
            "train",
            "experiment=synthetic_small",
            "debug=fast",
            *teacher,
            f"out={out}",
            "progress=false",
            *extra,
        ]
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return json.loads((out / "metrics.json").read_text()), out


def test_train_debug_fast_writes_a_loadable_checkpoint(tmp_path: Path) -> None:
    """Learned-field issue, acceptance 1 (with the hashing text encoder to keep it quick)."""
    from uniffield.training.checkpoint import load_module, read_checkpoint

    metrics, out = _train(tmp_path)
    assert metrics["train/steps"] == 2
    assert np.isfinite(metrics["val/loss"]) and "val/psnr" in metrics
    ckpt = out / "checkpoints" / "last.ckpt"
    module = load_module(ckpt)
    assert module.model.depth_guidance and module.model.feature_dim == 64
    config = read_checkpoint(ckpt)["hyper_parameters"]["config"]
    config["model"]["depth_guidance"] = False
    with pytest.raises(Exception, match=r"differing: model.depth_guidance: True != False"):
        load_module(ckpt, config)
    # resumable: one more step from the last checkpoint
    metrics2, _ = _train(tmp_path / "again", f"resume={ckpt}", "trainer.max_steps=3")
    assert metrics2["train/steps"] == 3


def test_fine_tune_with_weight_averaging(tmp_path: Path) -> None:
    """``init_from`` starts from a checkpoint's weights (settings may differ where shapes do not);
    ``ema_decay`` saves the moving average as the checkpoint's weights, the raw ones beside it;
    a checkpoint of another architecture is refused, naming the weights that do not fit."""
    from uniffield.training.checkpoint import read_checkpoint

    _, first = _train(tmp_path / "a", "teacher=none")
    src = first / "checkpoints" / "last.ckpt"
    _, out = _train(
        tmp_path / "b", "teacher=none", f"init_from={src}", "ema_decay=0.5", "optim.lr=0.01"
    )
    start = read_checkpoint(src)["state_dict"]
    ckpt = read_checkpoint(out / "checkpoints" / "last.ckpt")
    assert ckpt["global_step"] == 2
    avg, raw = ckpt["state_dict"], ckpt["current_model_state"]
    key = "model.heads.tsdf.trunk.0.weight"
    assert key in avg and key in start
    # trained on from the start weights; the average is neither the start nor the last weights
    assert (raw[key] - start[key]).abs().max() > 1e-4
    assert (avg[key] - start[key]).abs().max() > 1e-6
    assert (avg[key] - raw[key]).abs().max() > 1e-6
    bad = run(
        [
            "train",
            "experiment=synthetic_small",
            "debug=fast",
            "teacher=none",
            "refiner.out_channels=4",
            f"init_from={src}",
            f"out={tmp_path / 'c'}",
        ]
    )
    assert bad.returncode != 0
    assert "init_from" in bad.stderr and "other shapes" in bad.stderr


def test_depth_guidance_is_one_override(tmp_path: Path) -> None:
    _, out = _train(tmp_path, "model.depth_guidance=false", "teacher=none")
    from uniffield.training.checkpoint import load_module

    module = load_module(out / "checkpoints" / "last.ckpt")
    assert not module.model.depth_guidance and module.model.feature_dim == 0
    assert module.model.in_channels == module.model.encoder.out_channels + 2


def test_corrupt_checkpoint_refused(tmp_path: Path) -> None:
    from uniffield.errors import InputError
    from uniffield.training.checkpoint import read_checkpoint

    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(InputError, match="not a loadable UniFField checkpoint"):
        read_checkpoint(bad)
    with pytest.raises(InputError, match="not found"):
        read_checkpoint(tmp_path / "none.ckpt")


@pytest.mark.slow
def test_ddp_cpu_ranks_end_with_identical_weights(tmp_path: Path) -> None:
    """Learned-field issue, acceptance 5: two CPU processes, gradients all-reduced."""
    _, out = _train(tmp_path, "trainer=ddp_cpu", "debug_weight_digest=true")
    digests = {p.name: p.read_text() for p in out.glob("weights_rank*.sha256")}
    assert sorted(digests) == ["weights_rank0.sha256", "weights_rank1.sha256"]
    assert len(set(digests.values())) == 1, digests


def test_guidance_prior_starts_as_classical_fusion(compose, scene) -> None:
    """With ``guidance_prior`` the zero-initialised residual heads decode exactly the fused TSDF
    and colour (clipped to PRIOR_CLIP) before training, so the learned field starts as good as
    classical fusion; without depth guidance there is no prior."""
    from omegaconf import OmegaConf

    from uniffield.backends.dense import DenseBackend
    from uniffield.model import PRIOR_CLIP, build_model
    from uniffield.training.data import frames_tensors, scene_grid

    cfg = OmegaConf.to_container(
        compose("train", ["experiment=synthetic_small", "teacher=none", "model.occluded_tsdf=-1"]),
        resolve=True,
    )
    model = build_model(cfg, 0).eval()
    assert model.guidance_prior and model.prior_channels == 4
    frames = [scene.get_frame(i) for i in range(0, len(scene), 2)]
    grid = scene_grid(scene, 0.16, model.refiner.multiple_of)
    t = frames_tensors(frames)
    with torch.no_grad():
        v_psi = model(t["rgb"], t["depth"], t["K"], t["pose"], grid)
        # the refiner's channels, the prior [tsdf, r, g, b], the fusion weight and the observed
        # prior and indicator (for the gate)
        assert v_psi.shape[1] == model.field_channels == model.refiner.out_channels + 4 + 1 + 5
        assert model.head_channels == model.refiner.out_channels + 4
        h = model.head_channels
        seen = (v_psi[:, h : h + 1] > 0).float()
        assert 0 < float(seen.mean()) < 1
        torch.testing.assert_close(v_psi[:, h + 1 : h + 5], seen * v_psi[:, h - 4 : h])
        torch.testing.assert_close(v_psi[:, h + 5 :], seen)
        centres = torch.from_numpy(grid.voxel_centers().reshape(-1, 3)).float()
        out = model.field(v_psi, grid)(centres)
    backend = DenseBackend(
        grid, truncation=model.truncation, depth_max=model.depth_max, culling=False
    )
    for f in frames:
        backend.integrate(f)
    seen = (backend.weight() > 0).reshape(-1)
    assert 0.2 < seen.float().mean() < 0.95
    # observed voxels: the fused TSDF; voxels a frame looked at that no depth reached (behind
    # surfaces): "solid"; the others: "unknown"
    assert (model.unobserved_tsdf, model.occluded_tsdf) == (0.5, -1.0)
    with torch.no_grad():
        inputs = model.input_volumes(t["rgb"], t["depth"], t["K"], t["pose"], grid)
    c = model.encoder.out_channels + model.guidance_channels  # log1p(count) channel
    in_view = (inputs[0, c] > 0).reshape(-1)
    behind = in_view & ~seen
    assert behind.float().mean() > 0.01
    fused = torch.where(seen, backend.tsdf().float().reshape(-1), torch.tensor(0.5))
    fused = torch.where(behind, torch.tensor(-1.0), fused).clamp(-PRIOR_CLIP, PRIOR_CLIP)
    torch.testing.assert_close(out["tsdf"][:, 0], fused, atol=1e-4, rtol=0)
    colour = backend.color().float().reshape(3, -1).T.clamp(1 - PRIOR_CLIP, PRIOR_CLIP)
    torch.testing.assert_close(out["rgb"][seen], colour[seen], atol=1e-4, rtol=0)
    # the fusion weight rides along unchanged, after the heads' channels
    weight = v_psi[0, model.head_channels].reshape(-1)
    torch.testing.assert_close(weight, backend.weight().float().reshape(-1))

    cfg["model"]["depth_guidance"] = False
    plain = build_model(cfg, 0)
    assert not plain.guidance_prior and plain.prior_channels == 0
    assert plain.field_channels == plain.refiner.out_channels


def test_voxel_samples_lie_in_observed_voxels_half_near_the_surface() -> None:
    from uniffield.training.module import voxel_samples

    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (6, 5, 4))
    gt = torch.ones(grid.dims)
    gt[2, :, :] = 0.3  # the truncation band: one slab
    observed = torch.zeros(grid.dims, dtype=torch.bool)
    observed[:4] = True
    g = torch.Generator().manual_seed(0)
    pts = voxel_samples(gt, observed, grid, 1000, g)
    assert pts is not None and pts.shape == (1000, 3)
    ijk = torch.floor(pts / 0.1).long()
    assert bool((ijk >= 0).all()) and bool((ijk[:, 0] < 4).all())  # observed voxels only
    in_band = (ijk[:, 0] == 2).float().mean()
    assert 0.5 <= float(in_band) <= 0.5 + 0.5 * 0.25 + 0.05  # half + the band's share of the rest
    assert voxel_samples(gt, torch.zeros_like(observed), grid, 10, g) is None


def test_gate_blends_the_network_with_the_fused_prior_by_observation_count() -> None:
    """x = (W x_fused + w0 x_net) / (W + w0); the log-variances stay the network's; seen free
    space stays free."""
    from uniffield.model import PRIOR_CLIP, gate_outputs

    prior = torch.tensor([[0.2, 0.5, 0.5, 0.5], [0.2, 0.5, 0.5, 0.5], [1.0, 0.1, 0.2, 0.3]])
    weight = torch.tensor([[0.0], [3.0], [1.0]])
    out = {
        "tsdf": torch.tensor([[-0.6], [-0.6], [-1.0]]),
        "tsdf_logvar": torch.zeros(3, 1),
        "rgb": torch.full((3, 3), 0.9),
        "rgb_logvar": torch.ones(3, 1),
        "feature": torch.ones(3, 2),
    }
    res = gate_outputs(out, prior, weight, prior_weight=1.0, prior_weight_rgb=1.0)
    # no observation: the network alone
    assert res["tsdf"][0, 0] == pytest.approx(-0.6)
    assert res["rgb"][0].tolist() == pytest.approx([0.9] * 3)
    # three observations against one for the network
    assert res["tsdf"][1, 0] == pytest.approx((3 * 0.2 - 0.6) / 4)
    assert res["rgb"][1, 0] == pytest.approx((3 * 0.5 + 0.9) / 4)
    assert torch.equal(res["tsdf_logvar"], out["tsdf_logvar"])
    assert torch.equal(res["rgb_logvar"], out["rgb_logvar"])
    # seen as free space (fused TSDF at the truncation): free, whatever the network says
    assert res["tsdf"][2, 0] == pytest.approx(PRIOR_CLIP)
    assert torch.equal(res["feature"], out["feature"])
    # the TSDF gated alone: the colour and its log-variance are the network's
    tsdf_only = gate_outputs(out, prior, weight, prior_weight=1.0)
    assert torch.equal(tsdf_only["rgb"], out["rgb"])
    assert torch.equal(tsdf_only["rgb_logvar"], out["rgb_logvar"])
    assert torch.equal(tsdf_only["tsdf"], res["tsdf"])


def test_gate_reads_the_observed_corners_prior_between_voxel_centres() -> None:
    """Half-way between an observed voxel (fused TSDF 0.2) and an unobserved one (the
    placeholder 0.5), the gate blends with 0.2, not with the interpolated 0.35; between two
    observed voxels it is the plain interpolation, whatever their weights; with (almost) no
    observed corner the prior is returned as interpolated."""
    from uniffield.model import OBSERVED_PRIOR_MIN_SHARE, gate_outputs, observed_prior

    def at_midpoint(corners: torch.Tensor, w_corners: torch.Tensor):
        seen = (w_corners > 0).float()
        prior = corners.mean(0, keepdim=True)  # trilinear half-way: what the heads read
        observed = torch.cat([seen * corners, seen], 1).mean(0, keepdim=True)
        return prior, w_corners.mean(0, keepdim=True), observed

    corners = torch.tensor([[0.2, 0.1, 0.2, 0.3], [0.5, 0.5, 0.5, 0.5]])
    prior, weight, observed = at_midpoint(corners, torch.tensor([[3.0], [0.0]]))
    torch.testing.assert_close(observed_prior(prior, observed), corners[:1])
    out = {"tsdf": torch.tensor([[-0.4]]), "tsdf_logvar": torch.zeros(1, 1)}
    g = 1.0 / (1.0 + 1.5)  # the network against the interpolated weight 1.5
    res = gate_outputs(out, observed_prior(prior, observed), weight, prior_weight=1.0)
    assert res["tsdf"][0, 0] == pytest.approx(g * -0.4 + (1 - g) * 0.2)
    # both observed, 1 and 50 observations: the plain interpolation, not weighted by counts
    prior, _, observed = at_midpoint(corners, torch.tensor([[1.0], [50.0]]))
    torch.testing.assert_close(observed_prior(prior, observed), prior)
    tiny = torch.cat([corners[:1], torch.ones(1, 1)], 1) * OBSERVED_PRIOR_MIN_SHARE / 2
    assert torch.equal(observed_prior(prior, tiny), prior)
    assert observed_prior(prior, None) is prior


def test_image_size_resizes_what_the_encoder_sees_only(compose, scene) -> None:
    """A model with ``image_size`` sees frames 2x larger than it was built for exactly as the
    small frames (area resize of a 2x2-block image, intrinsics scaled by the resize); the TSDF
    still fuses the large depth. Settings parse with clear errors."""
    from omegaconf import OmegaConf

    from uniffield.errors import ConfigError
    from uniffield.model import build_model, resize_images, resolve_image_size
    from uniffield.training.data import frames_tensors, scene_grid

    cfg = OmegaConf.to_container(compose("train", ["experiment=synthetic_small", "teacher=none"]))
    model = build_model(cfg, 0).eval()
    frames = [scene.get_frame(i) for i in range(0, len(scene), 4)]
    t = frames_tensors(frames)
    h, w = t["rgb"].shape[-2:]
    big_rgb = t["rgb"].repeat_interleave(2, dim=2).repeat_interleave(2, dim=3)
    big_depth = t["depth"].repeat_interleave(2, dim=1).repeat_interleave(2, dim=2)
    big_k = torch.stack(
        [torch.from_numpy(f.color_camera.scaled(2 * w, 2 * h).intrinsics).float() for f in frames]
    )
    assert torch.equal(resize_images(big_rgb, (w, h)), t["rgb"])
    assert resize_images(big_rgb, None) is big_rgb
    grid = scene_grid(scene, 0.16, model.refiner.multiple_of)
    c = model.encoder.out_channels
    with torch.no_grad():
        small = model.input_volumes(t["rgb"], t["depth"], t["K"], t["pose"], grid)
        model.image_size = (w, h)
        big = model.input_volumes(big_rgb, big_depth, big_k, t["pose"], grid)
        model.image_size = None
        native = model.input_volumes(big_rgb, big_depth, big_k, t["pose"], grid)
    torch.testing.assert_close(big[0, :c], small[0, :c], atol=1e-5, rtol=0)
    assert (native[0, :c] - small[0, :c]).abs().max() > 1e-3  # the full-size frames differ
    # settings
    trained = {"data": {"scene_overrides": {"width": 160, "height": 120}}}
    assert resolve_image_size("trained", trained) == (160, 120)
    assert resolve_image_size("trained", {"data": {"image_size": [80, 60]}}) == (80, 60)
    assert resolve_image_size("trained", {}) is None
    assert resolve_image_size("native", trained) is None
    assert resolve_image_size([64, 48]) == (64, 48)
    with pytest.raises(ConfigError, match="image_size"):
        resolve_image_size("half")
    with pytest.raises(ConfigError, match="at least 8"):
        resolve_image_size([4, 3])
    cfg["model"]["prior_weight"] = 0.0
    with pytest.raises(ValueError, match="prior_weight must be > 0"):
        build_model(cfg, 0)


def test_fine_tuning_one_head_leaves_the_rest_exactly_as_it_was(tmp_path: Path) -> None:
    """``optim.trainable=[heads.tsdf]``: after steps of fitting, every other weight and every
    batch-norm statistic of the frozen encoder and refiner is bit for bit the start's (they
    stay in eval mode through the fit), and the TSDF head has moved."""
    from uniffield.training.checkpoint import read_checkpoint

    _, first = _train(tmp_path / "a", "teacher=none")
    src = first / "checkpoints" / "last.ckpt"
    _, out = _train(
        tmp_path / "b",
        "teacher=none",
        f"init_from={src}",
        "optim.trainable=[heads.tsdf]",
        "optim.lr=0.01",
        "trainer.max_steps=3",
    )
    start = read_checkpoint(src)["state_dict"]
    end = read_checkpoint(out / "checkpoints" / "last.ckpt")["state_dict"]
    moved = sorted(k for k in start if not torch.equal(start[k], end[k]))
    assert moved and all(k.startswith("model.heads.tsdf.") for k in moved), moved
    assert any("running_var" in k for k in start)  # there are batch-norm statistics to keep
