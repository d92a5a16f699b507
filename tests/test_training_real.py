"""Training on real scans (issue #12): resized frames, fused targets, masked feature loss, and
real samples mixed with synthetic ones."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from uniffield.data.export import export_scene
from uniffield.data.synthetic import SyntheticScene
from uniffield.training.data import (
    SampleConfig,
    interleave,
    make_sample,
    nearest_indices,
    real_sample_count,
    resize_frame,
)
from uniffield.training.datamodule import SceneDataModule

from .conftest import shared_data_dir
from .test_cli import run

#: The debug=fast data keys (synthetic scenes of 64x48, 6 frames).
DATA = {
    "train_scenes": 2,
    "val_scenes": 1,
    "samples_per_scene": 2,
    "m_ref": 4,
    "m_tgt": 1,
    "n_rays": 64,
    "voxel_size": 0.16,
    "crop": [16, 16, 16],
    "num_workers": 0,
    "scene_overrides": {"num_frames": 6, "width": 64, "height": 48},
}


@pytest.fixture(scope="module")
def real_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fake real scan: a synthetic scene written in the 7-Scenes layout at 128x96 (read back it
    has no labels, no class names and no exact geometry)."""
    tmp = tmp_path_factory.mktemp("real")
    scene = SyntheticScene("test", 5, num_frames=10, width=128, height=96, root=tmp / "render")
    return export_scene(scene, tmp / "scan", "sevenscenes")


def _teacher():
    from uniffield import plugins

    return plugins.registries().build(
        "teacher", {"name": "label_embedding", "text_encoder": "hashing"}
    )


def _module(data: dict, teacher, **extra) -> SceneDataModule:
    return SceneDataModule({"name": "synthetic"}, {**DATA, **data}, teacher, 3.0, 4, 0, **extra)


def test_resize_frame_scales_intrinsics_exactly(real_root: Path) -> None:
    from uniffield.data.sevenscenes import SevenScenes

    frame = SevenScenes(real_root).get_frame(3)
    assert resize_frame(frame, (128, 96)) is frame  # already at the size: untouched
    rng = np.random.default_rng(0)
    for size in [(64, 48), (50, 37), (200, 150)]:
        small = resize_frame(frame, size)
        assert small.rgb.shape == (size[1], size[0], 3) and small.depth.shape == size[::-1]
        assert (small.camera.width, small.camera.height) == size
        # a world point projects to the scaled pixel: u' = (u + 0.5) * sx - 0.5
        cam, cam2 = frame.camera, small.color_camera
        pts_cam = np.c_[rng.uniform(-1, 1, (20, 2)), rng.uniform(1, 3, 20)]
        world = (cam.pose @ np.c_[pts_cam, np.ones(20)].T).T[:, :3]

        def project(c, x):
            p = (c.world_to_camera @ np.c_[x, np.ones(len(x))].T).T[:, :3]
            q = (c.intrinsics @ p.T).T
            return q[:, :2] / q[:, 2:]

        s = np.array(size) / np.array([cam.width, cam.height])
        np.testing.assert_allclose(
            project(cam2, world), (project(cam, world) + 0.5) * s - 0.5, atol=1e-4
        )
        # depth: nearest, every value a measured one (no averaging across edges)
        rows, cols = nearest_indices(96, size[1]), nearest_indices(128, size[0])
        np.testing.assert_array_equal(small.depth, frame.depth[rows[:, None], cols[None, :]])
    # colour: area average (2x2 blocks at half size)
    half = resize_frame(frame, (64, 48)).rgb.astype(float)
    blocks = frame.rgb.astype(float).reshape(48, 2, 64, 2, 3).mean(axis=(1, 3))
    assert np.abs(half - blocks).max() <= 1.0


def test_interleave_and_counts() -> None:
    for n_syn, n_real in [(4, 4), (6, 2), (5, 1), (0, 3), (3, 0)]:
        real = interleave(n_syn, n_real)
        assert len(real) == n_syn + n_real and real.sum() == n_real
    assert real_sample_count(48, 0.5, 2, 8) == 48
    assert real_sample_count(48, 0.25, 2, 8) == 16
    assert real_sample_count(0, 0.5, 2, 8) == 16 and real_sample_count(48, 1.0, 2, 8) == 16
    assert real_sample_count(48, 0.0, 2, 8) == 0


def test_mixed_data_module_ratio_sizes_and_targets(real_root: Path) -> None:
    teacher = _teacher()
    real = [{"name": "sevenscenes", "root": str(real_root)}]
    dm = _module(
        {"real": real, "real_fraction": 0.5, "image_size": [64, 48], "val_real": real}, teacher
    )
    ds = dm.train_dataset()
    samples = [ds[i] for i in range(len(ds))]
    flags = [bool(s["real"]) for s in samples]
    assert len(ds) == 8 and sum(flags) == 4  # 2 scenes x 2 samples synthetic, as many real
    for s in samples:
        assert s["ref_rgb"].shape[-2:] == (48, 64) and s["tgt_depth"].shape[-2:] == (48, 64)
        if bool(s["real"]):
            # no labels: no teacher features (zero channels), marked invalid
            assert s["tgt_feature"].shape[1] == 0 and not s["tgt_feature_valid"].any()
            assert s["gt_observed"].any() and tuple(s["grid_dims"].tolist()) == (16, 16, 16)
            k = s["ref_K"][0]  # 7-Scenes export at 128x96 -> 64x48: halved about pixel centres
            assert torch.isclose(k[0, 0], torch.tensor(0.5 * 128 / 640 * 577.0), rtol=1e-4)
        else:
            assert s["tgt_feature"].shape[1] == teacher.dim and s["tgt_feature_valid"].all()
    quarter = _module({"real": real, "real_fraction": 0.25}, teacher).train_dataset()
    assert len(quarter) == 5 and int(quarter.is_real.sum()) == 1
    # validation: the synthetic val scene, then one full-grid sample of the real scan
    val = dm.val_dataset()
    assert len(val) == 2 and not bool(val[0]["real"]) and bool(val[1]["real"])
    only_real = _module({"val_scenes": 0, "val_real": real}, teacher).val_dataset()
    assert len(only_real) == 1


def test_synthetic_samples_are_unchanged(real_root: Path) -> None:
    """Without real scans the data set is the synthetic one, sample ``i`` drawn with the seed
    ``(seed, epoch, i)`` exactly as before; mixed in, the synthetic positions hold the same
    samples."""
    from uniffield import plugins

    teacher = _teacher()
    plain = _module({}, teacher).train_dataset()
    assert type(plain).__name__ == "SceneSampleDataset" and len(plain) == 4
    cfg = SampleConfig(m_ref=4, m_tgt=1, voxel_size=0.16, truncation=3.0, crop=(16, 16, 16))
    real = [{"name": "sevenscenes", "root": str(real_root)}]
    mixed = _module({"real": real, "real_fraction": 0.5}, teacher).train_dataset()
    synthetic_positions = [i for i in range(len(mixed)) if not mixed.is_real[i]]
    for i in range(len(plain)):
        scene = plugins.registries().build(
            "dataset",
            {"name": "synthetic", **DATA["scene_overrides"], "split": "train", "scene": i % 2},
        )
        expect = make_sample(scene, cfg, np.random.default_rng([0, 0, i]), teacher)
        for got in (plain[i], mixed[synthetic_positions[i]]):
            assert set(got) == set(expect)
            for key in expect:
                assert torch.equal(got[key], expect[key]), key


def test_real_sample_feature_loss_is_masked(compose, real_root: Path) -> None:
    from omegaconf import OmegaConf

    from uniffield.training.module import UniFFieldModule

    cfg = compose(
        "train", ["experiment=synthetic_small", "debug=fast", "teacher.text_encoder=hashing"]
    )
    config = OmegaConf.to_container(cfg, resolve=True)
    config.pop("hydra", None)
    teacher = _teacher()
    torch.manual_seed(0)
    module = UniFFieldModule(config, teacher.dim)
    real = [{"name": "sevenscenes", "root": str(real_root)}]
    ds = _module({"real": real, "real_fraction": 1.0, "image_size": [64, 48]}, teacher)
    ds = ds.train_dataset()
    syn = _module({}, teacher).train_dataset()

    def grads(sample: dict) -> tuple[dict, dict[str, float]]:
        module.zero_grad(set_to_none=True)
        stats = module.scene_losses(sample, torch.Generator().manual_seed(0))
        stats["loss"].backward()
        norms: dict[str, float] = {}
        for name, p in module.named_parameters():
            head = name.split(".")[2] if name.startswith("model.heads.") else None
            if head is not None:
                g = 0.0 if p.grad is None else float(p.grad.abs().sum())
                norms[head] = norms.get(head, 0.0) + g
        return stats, norms

    stats, norms = None, None
    for i in range(len(ds)):  # a real sample whose crop the target rays hit
        stats, norms = grads(ds[i])
        if "rgb" in stats:
            break
    assert stats is not None and norms is not None and "rgb" in stats
    assert "feature" not in stats and "cos_dist" not in stats  # the feature term adds exactly 0
    w = module.weights
    expect = sum(w[k] * stats[k] for k in ("rgb", "tsdf", "tsdf_voxels") if k in stats)
    torch.testing.assert_close(stats["loss"], expect)
    assert norms["feature"] == 0.0  # nor a gradient: the mean and its log-variance untouched
    assert norms["rgb"] > 0 and norms["tsdf"] > 0
    s_stats, s_norms = grads(syn[0])  # a synthetic sample trains the feature head
    assert "feature" in s_stats and s_norms["feature"] > 0


def test_train_debug_fast_with_real_scans(tmp_path: Path, real_root: Path) -> None:
    out = tmp_path / "train"
    real = f"[{{name:sevenscenes,root:'{real_root}'}}]"
    r = run(
        [
            "train",
            "experiment=synthetic_small",
            "debug=fast",
            "teacher.text_encoder=hashing",
            f"data.real={real}",
            "data.real_fraction=0.5",
            f"data.val_real={real}",
            "data.image_size=[64,48]",
            "trainer.max_steps=4",
            "trainer.val_check_interval=4",
            "trainer.limit_val_batches=2",
            f"out={out}",
            "progress=false",
        ]
    )
    assert r.returncode == 0, r.stderr[-4000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["train/steps"] == 4
    assert np.isfinite(metrics["val/loss"]) and "val/real_psnr" in metrics
    (log,) = (out / "csv").glob("*/metrics.csv")
    rows = list(csv.DictReader(log.open()))
    counts = [float(r["train/real_samples"]) for r in rows if r.get("train/real_samples")]
    assert counts and max(counts) >= 1


def test_real_mixed_4cm_composes(compose) -> None:
    cfg = compose("train", ["experiment=real_mixed_4cm"])
    d = cfg.data
    assert d.voxel_size == 0.04 and d.real_fraction == 0.5 and list(d.image_size) == [160, 120]
    assert [c.name for c in d.real] == ["sevenscenes", "tum"] and d.real[0].stride == 2
    assert all("rpy" in c.root for c in d.val_real)
    assert not any("rpy" in c.root for c in d.real)  # the desk is never trained on


@pytest.mark.slow
@pytest.mark.skipif(
    not (shared_data_dir() / "rgbd_dataset_freiburg3_teddy").is_dir(),
    reason="the TUM teddy scan is not in ../shared/data",
)
def test_teddy_sample_at_the_synthetic_size() -> None:
    teddy = {"name": "tum", "root": str(shared_data_dir() / "rgbd_dataset_freiburg3_teddy")}
    dm = SceneDataModule(
        {"name": "synthetic"},
        {
            **DATA,
            "voxel_size": 0.04,
            "crop": [40, 40, 32],
            "m_ref": 10,
            "m_tgt": 2,
            "real": [teddy],
            "real_fraction": 1.0,
            "image_size": [160, 120],
            "real_ref_spacing": 3,
        },
        None,
        3.0,
        4,
    )
    s = dm.train_dataset()[0]
    assert bool(s["real"]) and s["ref_rgb"].shape == (10, 3, 120, 160)
    k = s["ref_K"][0]  # fr3: fx 535.4, cx 320.1 at 640 -> 160
    assert torch.isclose(k[0, 0], torch.tensor(535.4 / 4)) and torch.isclose(
        k[0, 2], torch.tensor((320.1 + 0.5) / 4 - 0.5)
    )
    assert s["gt_observed"].float().mean() > 0.2


def test_every_epoch_draws_new_samples() -> None:
    """SampleEpoch sets the train dataset's epoch to the trainer's: the samples of epoch 1 are
    other frames than those of epoch 0 (the same index, the same seed), and epoch 0 is unchanged."""
    from types import SimpleNamespace

    from uniffield.data.synthetic import SyntheticScene
    from uniffield.training.callbacks import SampleEpoch
    from uniffield.training.data import SampleConfig, SceneSampleDataset

    def make(i: int):
        return SyntheticScene("train", i, num_frames=12, width=32, height=24)

    cfg = SampleConfig(m_ref=3, m_tgt=1, voxel_size=0.2, crop=(8, 8, 8))
    ds = SceneSampleDataset(make, 1, cfg, samples_per_scene=1, seed=0)
    first = ds[0]["ref_pose"]
    trainer = SimpleNamespace(current_epoch=1, train_dataloader=SimpleNamespace(dataset=ds))
    SampleEpoch().on_train_epoch_start(trainer, None)
    assert ds.epoch == 1
    assert not torch.equal(ds[0]["ref_pose"], first)
    trainer.current_epoch = 0
    SampleEpoch().on_train_epoch_start(trainer, None)
    assert torch.equal(ds[0]["ref_pose"], first)


def test_depth_term_trains_the_tsdf_log_variance_alone(compose, real_root: Path) -> None:
    """``loss.depth``: the rendered ``u_tsdf`` against the target rays' depth error, on a real
    sample; it adds to the loss and its gradient reaches the TSDF head's log-variance and
    nothing else (the depth and the compositing weights are detached)."""
    from omegaconf import OmegaConf

    from uniffield.training.module import UniFFieldModule

    cfg = compose(
        "train",
        [
            "experiment=synthetic_small",
            "debug=fast",
            "teacher.text_encoder=hashing",
            "loss.rgb=0",
            "loss.feature=0",
            "loss.tsdf=0",
            "loss.tsdf_voxels=0",
            "loss.depth=1",
        ],
    )
    config = OmegaConf.to_container(cfg, resolve=True)
    config.pop("hydra", None)
    teacher = _teacher()
    torch.manual_seed(0)
    module = UniFFieldModule(config, teacher.dim)
    ds = _module(
        {
            "real": [{"name": "sevenscenes", "root": str(real_root)}],
            "real_fraction": 1.0,
            "image_size": [64, 48],
        },
        teacher,
    ).train_dataset()
    for i in range(len(ds)):  # a sample whose crop the target rays hit
        module.zero_grad(set_to_none=True)
        stats = module.scene_losses(ds[i], torch.Generator().manual_seed(0))
        if "depth" in stats:
            break
    assert "depth" in stats and stats["depth_l1"] > 0
    torch.testing.assert_close(stats["loss"], stats["depth"])
    stats["loss"].backward()
    moved = sorted(
        n for n, p in module.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0
    )
    assert moved == ["model.heads.tsdf.logvar.bias", "model.heads.tsdf.logvar.weight"], moved
