"""Held-out views on real data (issue #12): frames kept out of the fusion, rendered at their
cameras by the learned field and by the classical mesh, scored against the real frames; the
Open3D reference keeps surfaces only one frame saw."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from uniffield.errors import ConfigError
from uniffield.eval.heldout import (
    HeldoutScores,
    Render,
    TargetView,
    downsample_depth,
    holdout_positions,
    masked_psnr,
    masked_ssim,
    spearman,
    target_view,
)
from uniffield.types import Camera, RGBDFrame

from .conftest import shared_data_dir

# a small synthetic scene: 9 frames of 64x48, every 3rd held out (3 of them)
SMALL = ["dataset.num_frames=9", "dataset.width=64", "dataset.height=48", "eval.holdout_every=3"]
KEYS = (
    "heldout/psnr",
    "heldout/ssim",
    "heldout/depth_l1",
    "heldout/coverage",
    "heldout/frames",
)
LEARNED_KEYS = (
    "heldout/spearman_u_rgb",
    "heldout/spearman_u_tsdf",
    "heldout/spearman_u_rgb_total",
    "heldout/spearman_u_depth",
    "heldout/classical_psnr",
    "heldout/classical_ssim",
    "heldout/classical_depth_l1",
    "heldout/classical_coverage",
    "heldout/expected_depth_l1",
    "mesh/classical_fscore",
)


# ----------------------------------------------------------------------------- the split
def test_every_kth_frame_of_the_stream_is_held_out() -> None:
    kept, held = holdout_positions(10, 3)
    assert held == [2, 5, 8] and kept == [0, 1, 3, 4, 6, 7, 9]
    assert holdout_positions(4, 0) == ([0, 1, 2, 3], [])
    for bad in (1, -2, 2.5, True):
        with pytest.raises(ConfigError, match="holdout_every"):
            holdout_positions(10, bad)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- image metrics
def test_psnr_of_identical_images_is_inf_and_of_a_known_noisy_pair_exact() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(0.2, 0.8, (20, 30, 3))
    assert masked_psnr(a, a.copy()) == float("inf")
    # +-0.1 on every value: MSE 0.01, 20 dB
    noisy = a + 0.1 * rng.choice([-1.0, 1.0], a.shape)
    assert abs(masked_psnr(noisy, a) - 20.0) < 1e-6
    # 0.2 off on the left half only: over all pixels MSE 0.02 (10 log10 50 dB), over the right
    # half (the mask) identical
    half = a.copy()
    half[:, :15] += 0.2
    assert abs(masked_psnr(half, a) - 10.0 * np.log10(50.0)) < 1e-6
    right = np.zeros((20, 30), bool)
    right[:, 15:] = True
    assert masked_psnr(half, a, right) == float("inf")
    assert np.isnan(masked_psnr(half, a, np.zeros((20, 30), bool)))


def test_ssim_is_one_for_identical_images_and_reads_only_the_mask() -> None:
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 1, (40, 50, 3))
    assert masked_ssim(a, a.copy()) == pytest.approx(1.0)
    b = a.copy()
    b[:, :20] = rng.uniform(0, 1, (40, 20, 3))  # garbage on the left
    assert masked_ssim(b, a) < 0.8
    right = np.zeros((40, 50), bool)
    right[:, 30:] = True  # 10 columns away from the garbage: the 11x11 windows never reach it
    assert masked_ssim(b, a, right) == pytest.approx(1.0)


def test_spearman_of_a_perfectly_ranked_uncertainty_is_one() -> None:
    rng = np.random.default_rng(2)
    err = rng.uniform(0, 1, 500)
    assert spearman(np.log(err + 1e-3), err) == pytest.approx(1.0)  # any increasing function
    assert spearman(-err, err) == pytest.approx(-1.0)
    assert spearman(np.ones(500), err) is None  # constant: undefined


def test_scores_rank_uncertainties_against_the_errors_and_compare_on_common_pixels() -> None:
    h, w = 24, 32
    rng = np.random.default_rng(3)
    cam = Camera(Camera.from_fov(w, h, 30.0), w, h)
    real_rgb = rng.uniform(0.2, 0.8, (h, w, 3)).astype(np.float32)
    real_depth = rng.uniform(1.0, 2.0, (h, w)).astype(np.float32)
    real_depth[:, :4] = 0  # no measurement
    view = TargetView(cam, real_rgb, real_depth, "f0")
    d_err = rng.uniform(0, 0.3, (h, w)).astype(np.float32)
    c_err = rng.uniform(0, 0.1, (h, w, 1)).astype(np.float32) * np.ones(3, np.float32)
    learned = Render(
        rgb=real_rgb + c_err,
        depth=real_depth + d_err,
        hit=np.ones((h, w), bool),
        u_rgb=np.log(c_err[..., 0] + 1e-4),  # perfectly ranked with the colour error
        u_tsdf=d_err**2,  # and with the depth error
        u_rgb_total=-c_err[..., 0],  # the propagated ones: ranked backwards
        u_depth=np.zeros((h, w), np.float32),  # and constant (undefined)
        expected_depth=real_depth + 2 * d_err,
    )
    hit_c = np.ones((h, w), bool)
    hit_c[:12] = False  # the classical mesh covers the lower half only
    classical = Render(real_rgb.copy(), real_depth.copy(), hit_c)
    scores = HeldoutScores(["learned", "classical"])
    row = scores.add(view, {"learned": learned, "classical": classical})
    m = scores.metrics()
    assert m["heldout/frames"] == 1
    assert m["heldout/spearman_u_rgb"] == pytest.approx(1.0)
    assert m["heldout/spearman_u_tsdf"] == pytest.approx(1.0)
    assert m["heldout/spearman_u_rgb_frame_median"] == pytest.approx(1.0)
    assert m["heldout/spearman_u_rgb_total"] == pytest.approx(-1.0)
    assert "heldout/spearman_u_depth" not in m
    valid = real_depth > 0
    assert m["heldout/coverage"] == pytest.approx(1.0)
    assert m["heldout/classical_coverage"] == pytest.approx((valid & hit_c).sum() / valid.sum())
    common = valid & hit_c
    assert row["common_pixels"] == common.sum()
    assert m["heldout/depth_l1"] == pytest.approx(float(d_err[common].mean()), rel=1e-6)
    assert m["heldout/expected_depth_l1"] == pytest.approx(2 * float(d_err[common].mean()), 1e-6)
    assert "heldout/classical_expected_depth_l1" not in m  # a mesh has no expected depth
    assert m["heldout/classical_depth_l1"] == 0.0
    assert m["heldout/classical_psnr"] == float("inf")
    assert m["heldout/psnr"] == pytest.approx(masked_psnr(learned.rgb, real_rgb, common))


def test_target_view_scales_the_camera_and_area_averages_the_real_images() -> None:
    w, h = 64, 48
    cam = Camera(Camera.from_fov(w, h, 60.0), w, h)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, ::2] = 255  # columns alternate black / white: grey at half size
    depth = np.full((h, w), 2.0, np.float32)
    depth[0, 0] = 0.0  # one hole of four: still a depth (3/4 valid), the mean of the valid ones
    depth[2:4, 2:4] = 0.0  # a whole 2x2 block without depth: none
    depth[4, 4], depth[4, 5], depth[5, 4] = 0.0, 0.0, 0.0  # 1/4 valid: none
    v = target_view(RGBDFrame(rgb, depth, cam), 0.5)
    assert (v.camera.width, v.camera.height) == (32, 24)
    assert v.camera.fx == pytest.approx(30.0)
    assert v.camera.cx == pytest.approx((cam.cx + 0.5) * 0.5 - 0.5)
    np.testing.assert_allclose(v.rgb, 0.5, atol=1e-6)
    assert v.depth[0, 0] == pytest.approx(2.0)
    assert v.depth[1, 1] == 0.0 and v.depth[2, 2] == 0.0
    full = target_view(RGBDFrame(rgb, depth, cam), 1.0)  # scale 1: the frame itself
    assert full.camera is cam and np.array_equal(full.depth, depth)
    assert downsample_depth(np.full((4, 4), np.nan), (2, 2)).max() == 0.0


# ----------------------------------------------------------------------------- fuse
def _gt_tile(png: Path, h: int, w: int) -> np.ndarray:
    """The first tile (the real rgb) of a held-out panel, as uint8."""
    from uniffield.commands.panels import tile_scale
    from uniffield.eval.images import label_size, title_strip

    f = tile_scale(h)
    top = title_strip("x", w * f, label_size(h * f)).shape[0]
    img = np.asarray(Image.open(png).convert("RGB"))
    return img[top : top + h * f : f, 0 : w * f : f]


@pytest.fixture
def small_scene(compose):
    """The held-out frames of the small synthetic scene (stream positions 2, 5, 8)."""
    from uniffield import plugins

    cfg = compose("fuse", SMALL)
    scene = plugins.registries().build("dataset", cfg.dataset)
    return scene, [scene.get_frame(i) for i in (2, 5, 8)]


def test_learned_fuse_holds_out_frames_and_scores_them_beside_the_classical_mesh(
    compose, small_scene, tmp_path: Path
) -> None:
    from uniffield.commands import fuse

    cfg = compose("fuse", [*SMALL, "model.checkpoint=shipped", "eval.panels=2"])
    m = fuse.run(cfg)
    out = tmp_path / "run"
    assert m["field/frames"] == 6  # the 3 held-out frames are not integrated
    # colour from the views (on by default) keeps only the integrated frames: no held-out one
    # colours its own render
    assert m["field/view_frames"] == 6 and m["field/view_memory_mb"] > 0
    assert m["field/view_tsdf_views"] == 64  # the default, recorded
    for k in ("field_colour_psnr", "classical_views_psnr", "spearman_u_rgb_views"):
        assert np.isfinite(m[f"heldout/{k}"]), k
    assert m["heldout/frames"] == 3 and m["mesh/reference_frames"] == 9
    for k in (*KEYS, *LEARNED_KEYS):
        assert k in m and np.isfinite(m[k]), k
    assert 0 < m["heldout/coverage"] <= 1 and 0 < m["heldout/classical_coverage"] <= 1
    assert -1 <= m["heldout/spearman_u_rgb"] <= 1
    assert len(json.loads((out / "cameras.json").read_text())) == 6
    assert len(json.loads((out / "heldout_cameras.json").read_text())) == 3
    rows = [json.loads(line) for line in (out / "heldout.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in rows] == [f.frame_id for f in small_scene[1]]
    assert (out / "mesh_classical.ply").is_file()
    # two panels, the first and the last held-out frame; the first tile is the real frame
    assert sorted(p.name for p in out.glob("heldout_*.png")) == ["heldout_00.png", "heldout_02.png"]
    frame = small_scene[1][0]
    tile = _gt_tile(out / "heldout_00.png", 48, 64)
    assert tile.max() > 50  # not black
    assert np.abs(tile.astype(int) - frame.rgb.astype(int)).max() <= 1
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["heldout/frames"] == 3 and saved["heldout/depth"] == "surface"
    # the learned field's held-out depth is its surface's; the expected depth rides beside it
    from uniffield.commands.panels import render_learned_view
    from uniffield.field.feature_field import FeatureField

    field = FeatureField.load(out / "field.uff")
    cam = target_view(small_scene[1][0], 1.0).camera
    r = render_learned_view(field, cam)
    assert r.hit.any() and r.surface_depth is not None and r.expected_depth is not None
    np.testing.assert_array_equal(r.depth, r.surface_depth)
    assert (r.depth[~r.hit] == 0).all() and (r.depth[r.hit] > 0).all()
    expected = field.render(cam, ["depth"], fast=True)["depth"][..., 0]
    np.testing.assert_allclose(r.expected_depth, expected, atol=1e-6)
    assert not np.allclose(r.expected_depth[r.hit], r.depth[r.hit], atol=1e-4)


def test_classical_fuse_scores_its_mesh_at_the_held_out_frames(compose, tmp_path: Path) -> None:
    from uniffield.commands import fuse

    cfg = compose("fuse", [*SMALL, "grid.voxel_size=0.08", "eval.image_scale=0.5"])
    m = fuse.run(cfg)
    assert m["fuse/frames"] == 6 and m["heldout/frames"] == 3
    for k in KEYS:
        assert k in m and np.isfinite(m[k]), k
    assert not any("classical_" in k for k in m if k.startswith("heldout/"))
    assert (m["heldout/width"], m["heldout/height"]) == (32, 24)
    assert (tmp_path / "run" / "heldout_00.png").is_file()


def test_a_holdout_that_holds_out_nothing_is_refused(compose) -> None:
    from uniffield.commands import fuse

    cfg = compose("fuse", [*SMALL, "max_frames=2", "eval.holdout_every=5"])
    with pytest.raises(ConfigError, match="holds out no frame"):
        fuse.run(cfg)


# ----------------------------------------------------------------------------- open3d reference
def test_the_open3d_reference_keeps_a_surface_one_frame_saw() -> None:
    from uniffield.fusion.open3d_reference import Open3DFusion, fuse_open3d

    w, h = 64, 48
    cam = Camera(Camera.from_fov(w, h, 50.0), w, h)
    frame = RGBDFrame(np.full((h, w, 3), 128, np.uint8), np.full((h, w), 1.0, np.float32), cam)
    kept = fuse_open3d([frame], 0.04)  # the default threshold, 0.5
    assert len(kept.vertices) > 100
    z = kept.vertices[:, 2]
    assert np.abs(z - 1.0).max() < 0.04  # the plane at 1 m
    fusion = Open3DFusion(0.04)
    fusion.integrate(frame)
    assert fusion.extract_mesh(1.0).is_empty  # open3d keeps weight > threshold: 1 drops it


# ----------------------------------------------------------------------------- real data
TUM = shared_data_dir() / "rgbd_dataset_freiburg1_rpy_b"


@pytest.mark.slow
@pytest.mark.skipif(
    not (TUM / "associations.txt").is_file(), reason=f"real TUM data not found at {TUM}"
)
def test_learned_fuse_on_a_real_tum_sequence_with_held_out_frames(compose) -> None:
    from uniffield.commands import fuse

    cfg = compose(
        "fuse",
        [
            "model.checkpoint=shipped",
            "dataset=tum",
            f"dataset.root={TUM}",
            "max_frames=10",
            "eval.holdout_every=5",
            "eval.image_scale=0.25",
        ],
    )
    m = fuse.run(cfg)
    assert m["field/frames"] == 8 and m["heldout/frames"] == 2
    for k in (*KEYS, *LEARNED_KEYS):
        assert k in m and np.isfinite(m[k]), k
    assert m["mesh/reference"] == "open3d" and m["mesh/reference_frames"] == 10
    assert m["heldout/psnr"] > 12 and m["heldout/classical_psnr"] > 12
    assert m["heldout/depth_l1"] < 0.3 and m["mesh/classical_fscore"] > 0.8


@pytest.mark.parametrize(
    "layout", ["folder", "redwood", "replica", "scannet", "sevenscenes", "tum"]
)
def test_the_readme_learned_example_on_every_reader(compose, tmp_path: Path, layout: str) -> None:
    """``uniffield fuse model.checkpoint=shipped dataset=<reader> dataset.root=...`` on frames
    bigger than the checkpoint's 160x120, as a user's scan comes: the encoder sees them at the
    trained size, and the held-out real frames are scored and shown (panels with the frame)."""
    from uniffield.commands import fuse
    from uniffield.data.export import export_scene
    from uniffield.data.synthetic import SyntheticScene

    scene = SyntheticScene("test", 1, num_frames=6, width=320, height=240, root=tmp_path / "s")
    root = export_scene(scene, tmp_path / layout, layout)
    cfg = compose(
        "fuse",
        [
            f"dataset={layout}",
            f"dataset.root={root}",
            "model.checkpoint=shipped",
            "eval.holdout_every=3",
            "eval.panels=1",
            "eval.image_scale=0.25",
            "metrics.reference=open3d",
            f"out={tmp_path / 'run'}",
        ],
    )
    m = fuse.run(cfg)
    assert m["field/encoder_image_size"] == "160x120"
    assert m["field/frames"] == 4 and m["heldout/frames"] == 2
    for k in (*KEYS, *LEARNED_KEYS):
        assert k in m and np.isfinite(m[k]), k
    assert m["heldout/psnr"] > 15.0  # the shipped model renders a real picture of the scene
    tile = _gt_tile(tmp_path / "run" / "heldout_00.png", 60, 80)
    assert tile.max() > 50  # the real frame, not black
