"""Feature back-projection and running statistics (``uniffield.fusion.features``).

The benchmark at the bottom (one 32-channel 160x120 feature map into a 240x240x96 grid) runs with
``UNIFFIELD_BENCH=1 pytest tests/test_feature_fusion.py -s -k timing`` or
``python -m tests.test_feature_fusion``; it prints, it does not assert.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch.testing import assert_close

from uniffield.backends.dense import DenseBackend
from uniffield.errors import InputError
from uniffield.fusion.features import (
    FeatureFusion,
    batch_moments,
    project_voxels,
    sample_features,
    variance,
    visible_blocks,
    welford_merge,
    welford_update,
)
from uniffield.geometry.projection import project_points
from uniffield.types import Camera, VoxelGrid

W, H = 32, 24  # image size of the small cameras
FEAT_HW = (6, 8)  # (h, w): stride 4


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = eye
    return pose


def small_grid() -> VoxelGrid:
    return VoxelGrid((0.0, 0.0, 0.0), 0.25, (4, 5, 3))


def small_cameras() -> list[Camera]:
    """One camera outside the grid seeing part of it, one inside it (voxels behind it)."""
    k = np.array([[40.0, 0.0, 15.7], [0.0, 42.0, 11.3], [0.0, 0.0, 1.0]])
    wide = np.array([[12.0, 0.0, 15.7], [0.0, 13.0, 11.3], [0.0, 0.0, 1.0]])
    return [
        Camera(k, W, H, look_at((1.3, -0.2, 0.6), (0.4, 0.7, 0.3))),
        Camera(wide, W, H, look_at((0.45, 0.4, 0.4), (0.6, 1.3, 0.3))),
    ]


def fusion_for(grid: VoxelGrid, channels: int, **kw) -> FeatureFusion:
    return FeatureFusion(DenseBackend(grid), channels, **kw)


# ------------------------------------------------------------------ brute-force reference
def reference_observation(
    centre: np.ndarray, camera: Camera, feats: np.ndarray, depth_min: float = 0.1
) -> np.ndarray | None:
    """One voxel's observation by hand: numpy projection, bilinear with border clamping."""
    p = camera.world_to_camera @ np.append(centre, 1.0)
    x, y, z = p[:3]
    if z <= depth_min:
        return None
    u = camera.fx * x / z + camera.cx
    v = camera.fy * y / z + camera.cy
    if not (-0.5 <= u <= camera.width - 0.5 and -0.5 <= v <= camera.height - 0.5):
        return None
    _, h, w = feats.shape
    j = min(max((u + 0.5) * w / camera.width - 0.5, 0.0), w - 1.0)
    i = min(max((v + 0.5) * h / camera.height - 0.5, 0.0), h - 1.0)
    j0, i0 = math.floor(j), math.floor(i)
    j1, i1 = min(j0 + 1, w - 1), min(i0 + 1, h - 1)
    a, b = j - j0, i - i0
    return (
        (1 - a) * (1 - b) * feats[:, i0, j0]
        + a * (1 - b) * feats[:, i0, j1]
        + (1 - a) * b * feats[:, i1, j0]
        + a * b * feats[:, i1, j1]
    )


def reference_fusion(grid: VoxelGrid, cameras, feats) -> tuple[np.ndarray, ...]:
    """Count, mean, variance by looping over voxels in python."""
    c = feats[0].shape[0]
    count = np.zeros(grid.dims)
    mean = np.zeros((c, *grid.dims))
    var = np.zeros((c, *grid.dims))
    centres = grid.voxel_centers()
    for idx in np.ndindex(*grid.dims):
        obs = [reference_observation(centres[idx], cam, f) for cam, f in zip(cameras, feats)]
        obs = np.array([o for o in obs if o is not None])
        if len(obs):
            count[idx] = len(obs)
            mean[(slice(None), *idx)] = obs.mean(0)
            var[(slice(None), *idx)] = obs.var(0)
    return count, mean, var


def as_t(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(a, dtype=torch.float32)


# ------------------------------------------------------------------ back-projection
def test_project_and_sample_match_bruteforce() -> None:
    grid, cams = small_grid(), small_cameras()
    rng = np.random.default_rng(0)
    centres = grid.voxel_centers().reshape(-1, 3)
    for cam in cams:
        feats = rng.random((3, *FEAT_HW)).astype(np.float32)
        proj = project_voxels(grid, cam, FEAT_HW)
        ref = [reference_observation(p, cam, feats.astype(np.float64)) for p in centres]
        valid = np.array([r is not None for r in ref])
        assert 0 < valid.sum() < len(valid)  # some voxels in view, some not
        assert proj.valid.numpy().tolist() == valid.tolist()
        got = sample_features(as_t(feats), proj.uv[proj.valid])
        assert_close(got, as_t(np.stack([r for r in ref if r is not None])), atol=1e-5, rtol=0)


@pytest.mark.parametrize("block_size", [1, 2, 8])
def test_fusion_matches_bruteforce(block_size: int) -> None:
    grid, cams = small_grid(), small_cameras()
    rng = np.random.default_rng(1)
    feats = [rng.random((3, *FEAT_HW)) for _ in cams]
    fusion = fusion_for(grid, 3, block_size=block_size, chunk=7)  # tiny chunks: many steps
    for cam, f in zip(cams, feats, strict=True):
        fusion.integrate(as_t(f), cam)
    count, mean, var = reference_fusion(grid, cams, feats)
    assert count.max() == 2 and (count == 0).any()  # overlap and unobserved voxels
    assert_close(fusion.count(), as_t(count), atol=0, rtol=0)
    assert_close(fusion.mean(), as_t(mean), atol=1e-5, rtol=0)
    assert_close(fusion.variance(), as_t(var), atol=1e-5, rtol=0)


def test_frustum_culling_is_conservative() -> None:
    """Culled fusion (small blocks) equals fusion over one block covering the grid."""
    grid = VoxelGrid((-1.0, -1.0, -0.5), 0.1, (20, 22, 18))
    k = Camera.from_fov(64, 48, 40.0)
    cams = [
        Camera(k, 64, 48, look_at((2.5, 0.3, 0.8), (0.0, 0.0, 0.0))),
        Camera(k, 64, 48, look_at((0.1, 0.0, 0.2), (1.0, 0.5, 0.0))),  # inside the grid
    ]
    feats = torch.rand(2, 4, 12, 16, generator=torch.Generator().manual_seed(2))
    culled = fusion_for(grid, 4, block_size=4, depth_max=2.0)
    full = fusion_for(grid, 4, block_size=32, depth_max=2.0)
    for cam, f in zip(cams, feats, strict=True):
        culled.integrate(f, cam)
        full.integrate(f, cam)
        nblocks = visible_blocks(grid, cam, (12, 16), 0.1, 2.0, 4).shape[0]
        assert nblocks < math.prod(math.ceil(d / 4) for d in grid.dims)  # culling did something
        assert culled.last_updated == full.last_updated > 0
    assert_close(culled.count(), full.count(), atol=0, rtol=0)
    assert_close(culled.mean(), full.mean(), atol=0, rtol=0)
    assert_close(culled.variance(), full.variance(), atol=0, rtol=0)


def test_behind_camera_and_outside_image_not_updated() -> None:
    # camera at the origin looking along +z (identity pose); voxel centres on a line x = 0.05
    grid = VoxelGrid((0.0, -0.05, -1.05), 0.1, (1, 1, 21))  # centres z = -1.0 ... 1.0
    cam = Camera(Camera.from_fov(W, H, 20.0), W, H)
    fusion = fusion_for(grid, 2, depth_min=0.15)
    fusion.integrate(torch.ones(2, *FEAT_HW), cam)
    z = grid.voxel_centers()[0, 0, :, 2]
    assert fusion.observed()[0, 0].tolist() == (z > 0.15).tolist()
    # a voxel far off to the side: in front of the camera, outside the image
    side = VoxelGrid((5.0, 0.0, 1.0), 0.1, (1, 1, 1))
    f2 = fusion_for(side, 2)
    f2.integrate(torch.ones(2, *FEAT_HW), cam)
    assert f2.count().item() == 0 and f2.last_updated == 0


def test_unobserved_voxels_are_marked() -> None:
    grid, cams = small_grid(), small_cameras()
    fusion = fusion_for(grid, 4)
    fusion.integrate(torch.randn(4, *FEAT_HW) + 3.0, cams[0])
    obs = fusion.observed()
    assert obs.any() and not obs.all()
    assert (fusion.count()[~obs] == 0).all()
    assert (fusion.mean()[:, ~obs] == 0).all() and (fusion.variance()[:, ~obs] == 0).all()
    assert (fusion.mean()[:, obs] != 0).all()
    ind = fusion.indicators()
    assert ind.shape == (2, *grid.dims)
    assert (ind[:, ~obs] == 0).all()
    assert_close(ind[0], torch.log1p(fusion.count()))


def test_indicators_groups() -> None:
    grid, cams = small_grid(), small_cameras()
    fusion = fusion_for(grid, 6)
    gen = torch.Generator().manual_seed(3)
    for cam in cams * 2:
        fusion.integrate(torch.rand(6, *FEAT_HW, generator=gen), cam)
    var = fusion.variance()
    ind = fusion.indicators("groups", groups=3)
    assert ind.shape == (4, *grid.dims)
    assert_close(ind[1:], var.reshape(3, 2, *grid.dims).mean(1))
    assert_close(fusion.indicators()[1], var.mean(0))
    with pytest.raises(InputError, match="divide"):
        fusion.indicators("groups", groups=4)
    with pytest.raises(InputError, match="groups"):
        fusion.indicators("groups")


def test_stride_4_and_stride_1_sample_the_same_image_point() -> None:
    """A feature map whose channels are the image coordinates of its pixel centres returns the
    voxel's projected image coordinate, at any stride (pixel-centre convention)."""
    grid = VoxelGrid((-0.6, -0.45, 1.0), 0.05, (24, 18, 4))
    cam = Camera(Camera.from_fov(64, 48, 50.0), 64, 48, look_at((0, 0, 0), (0.05, 0.02, 1.0)))
    cam_pts = torch.as_tensor(grid.voxel_centers().reshape(-1, 3) @ cam.world_to_camera[:3, :3].T)
    cam_pts = (cam_pts + torch.as_tensor(cam.world_to_camera[:3, 3])).float()
    uv_img, _ = project_points(cam_pts, torch.as_tensor(cam.intrinsics).float())
    for stride in (1, 4):
        h, w = cam.height // stride, cam.width // stride
        jj, ii = torch.meshgrid(torch.arange(w), torch.arange(h), indexing="xy")
        coords = torch.stack([(jj + 0.5) * stride - 0.5, (ii + 0.5) * stride - 0.5]).float()
        proj = project_voxels(grid, cam, (h, w))
        # away from the outer half-pixel ring (border clamping), bilinear = linear
        lo, hi = (stride - 1) / 2.0, torch.tensor([cam.width, cam.height]) - (stride + 1) / 2.0
        inner = proj.valid & ((uv_img >= lo) & (uv_img <= hi)).all(-1)
        assert inner.sum() > 100
        got = sample_features(coords, proj.uv[inner])
        assert_close(got, uv_img[inner], atol=1e-3, rtol=0)


def test_depth_restricts_to_surface_band() -> None:
    grid = VoxelGrid((-0.05, -0.05, 0.05), 0.1, (1, 1, 30))  # centres z = 0.1 ... 3.0
    cam = Camera(Camera.from_fov(W, H, 20.0), W, H)
    depth = np.full((H, W), 1.45, dtype=np.float32)
    depth[0, 0] = 0.0  # a pixel without measurement (not the one the voxels project to)
    fusion = fusion_for(grid, 1, occlusion=0.2, depth_min=0.15)
    with pytest.raises(InputError, match="depth"):
        fusion.integrate(torch.ones(1, *FEAT_HW), cam)
    fusion.integrate(torch.ones(1, *FEAT_HW), cam, depth=depth)
    z = grid.voxel_centers()[0, 0, :, 2]
    assert fusion.observed()[0, 0].tolist() == ((z > 0.15) & (z <= 1.65)).tolist()
    atlas = fusion_for(grid, 1, depth_min=0.15)  # no depth test: the whole ray
    atlas.integrate(torch.ones(1, *FEAT_HW), cam)
    assert atlas.observed()[0, 0].tolist() == (z > 0.15).tolist()
    blind = fusion_for(grid, 1, occlusion=0.2)  # no measurement: nothing is updated
    blind.integrate(torch.ones(1, *FEAT_HW), cam, depth=np.zeros((H, W), np.float32))
    assert not blind.observed().any()


def test_integrate_rejects_bad_input() -> None:
    fusion = fusion_for(small_grid(), 3)
    cam = small_cameras()[0]
    with pytest.raises(InputError, match="channels"):
        fusion.integrate(torch.ones(4, *FEAT_HW), cam)
    with pytest.raises(InputError, match=r"\(C, h, w\)"):
        fusion.integrate(torch.ones(*FEAT_HW), cam)
    with pytest.raises(InputError, match="NaN"):
        fusion.integrate(torch.full((3, *FEAT_HW), math.nan), cam)
    assert not fusion.observed().any()


# ------------------------------------------------------------------ running statistics
def sequential(obs: torch.Tensor, compensated: bool = True) -> tuple[torch.Tensor, ...]:
    """Welford over ``obs`` ``(B, K, C)``, one frame at a time, into flat volumes."""
    _, k, c = obs.shape
    count, mean, m2 = torch.zeros(k), torch.zeros(c, k), torch.zeros(c, k)
    lo = torch.zeros(c, k) if compensated else None
    for frame in obs:
        welford_update(count, mean, m2, torch.arange(k), frame, lo)
    return count, mean, m2, lo


def rel_err(got: torch.Tensor, ref: torch.Tensor) -> float:
    return float(((got.double() - ref.double()).abs() / ref.double().abs()).max())


@pytest.mark.parametrize("compensated", [False, True])
def test_welford_matches_torch_var(compensated: bool) -> None:
    obs = torch.randn(20, 50, 4, generator=torch.Generator().manual_seed(4)) * 3.0 + 1.0
    count, mean, m2, _ = sequential(obs, compensated)
    assert (count == 20).all()
    assert_close(mean, obs.mean(0).T, rtol=1e-5, atol=1e-6)
    assert_close(variance(count, m2), obs.var(0, unbiased=False).T, rtol=1e-5, atol=0)


def test_large_offset_naive_fails_welford_passes() -> None:
    """1e4 + N(0, 1) in float32: E[x^2] - E[x]^2 is useless, compensated Welford exact to 1e-5;
    with a plain float32 mean the error is about ulp(1e4) / std (documented)."""
    obs = 1e4 + torch.randn(30, 200, 2, generator=torch.Generator().manual_seed(5))
    ref_var = obs.var(0, unbiased=False).T  # torch's own (stable) float32 variance
    ref_mean = obs.mean(0).T
    s1, s2 = obs.sum(0).T, (obs * obs).sum(0).T
    naive = s2 / 30 - (s1 / 30) ** 2
    assert rel_err(naive, ref_var) > 0.5  # naive is off by more than 50 %

    count, mean, m2, lo = sequential(obs, compensated=True)
    assert_close(mean, ref_mean, rtol=1e-5, atol=0)
    assert_close(variance(count, m2), ref_var, rtol=1e-5, atol=0)
    assert rel_err(mean.double() + lo.double(), obs.double().mean(0).T) < 1e-9

    count, mean, m2, _ = sequential(obs, compensated=False)
    assert_close(mean, ref_mean, rtol=1e-5, atol=0)
    assert rel_err(variance(count, m2), ref_var) < 0.05  # ~ulp(1e4) / std, not 1e-5


@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_merge_equals_sequential(offset: float) -> None:
    gen = torch.Generator().manual_seed(6)
    obs = offset + torch.randn(12, 40, 3, generator=gen)
    valid = torch.rand(12, 40, generator=gen) > 0.3
    ref_count = valid.sum(0).float()
    # sequential Welford, each voxel observed only in its valid frames
    count, mean, m2, lo = (
        torch.zeros(40),
        torch.zeros(3, 40),
        torch.zeros(3, 40),
        torch.zeros(3, 40),
    )
    for frame, ok in zip(obs, valid, strict=True):
        idx = ok.nonzero().squeeze(1)
        welford_update(count, mean, m2, idx, frame[idx], lo)
    # batch merges: frames 0-4 then 5-11 (rows), into fresh volumes
    bc, bm, bm2, blo = torch.zeros(40), torch.zeros(3, 40), torch.zeros(3, 40), torch.zeros(3, 40)
    for sl in (slice(0, 5), slice(5, 12)):
        mom = batch_moments(obs[sl], valid[sl])
        idx = (mom.count > 0).nonzero().squeeze(1)
        welford_merge(bc, bm, bm2, mom.count[idx], mom.mean[idx], mom.m2[idx], idx, blo)
    # whole-volume merge of two "workers" that each integrated half of the frames
    wc, wm, wm2, wlo = torch.zeros(40), torch.zeros(3, 40), torch.zeros(3, 40), torch.zeros(3, 40)
    for sl in (slice(0, 6), slice(6, 12)):
        c2, m, s, lo2 = torch.zeros(40), torch.zeros(3, 40), torch.zeros(3, 40), torch.zeros(3, 40)
        for frame, ok in zip(obs[sl], valid[sl], strict=True):
            idx = ok.nonzero().squeeze(1)
            welford_update(c2, m, s, idx, frame[idx], lo2)
        welford_merge(wc, wm, wm2, c2, m.double() + lo2.double(), s, mean_lo=wlo, chunk=16)
    ref_mean = torch.stack([obs[valid[:, i], i].mean(0) for i in range(40)]).T
    ref_var = torch.stack([obs[valid[:, i], i].var(0, unbiased=False) for i in range(40)]).T
    for c, m, s in ((count, mean, m2), (bc, bm, bm2), (wc, wm, wm2)):
        assert_close(c, ref_count, atol=0, rtol=0)
        assert_close(m, ref_mean, rtol=1e-5, atol=1e-6)
        assert_close(variance(c, s), ref_var, rtol=1e-5, atol=1e-6)


def test_incremental_fusion_equals_batch_fusion() -> None:
    grid = VoxelGrid((-0.5, -0.5, 0.0), 0.1, (10, 10, 8))
    k = Camera.from_fov(48, 36, 30.0)
    cams = [
        Camera(k, 48, 36, look_at((1.2 + 0.2 * i, -0.8 + 0.3 * i, 0.9), (0.0, 0.0, 0.4)))
        for i in range(4)
    ]
    feats = 5.0 + torch.randn(4, 5, 9, 12, generator=torch.Generator().manual_seed(7))
    one, batch = fusion_for(grid, 5), fusion_for(grid, 5, chunk=300)
    for f, cam in zip(feats, cams, strict=True):
        one.integrate(f, cam)
    batch.integrate_batch(feats[:2], cams[:2])
    batch.integrate_batch(feats[2:], cams[2:])
    assert one.count().max() == 4
    assert_close(batch.count(), one.count(), atol=0, rtol=0)
    assert_close(batch.mean(), one.mean(), rtol=1e-5, atol=1e-6)
    assert_close(batch.variance(), one.variance(), rtol=1e-5, atol=1e-6)


@given(
    st.lists(
        st.lists(st.tuples(st.booleans(), st.floats(-1e3, 1e3, width=32)), min_size=3, max_size=3),
        min_size=1,
        max_size=25,
    ),
    st.floats(-1e4, 1e4, width=32),
)
def test_welford_property(frames: list, offset: float) -> None:
    """Random sequences (each of 3 voxels observed or not per frame) against float64 numpy."""
    k = 3
    count, mean, m2, lo = torch.zeros(k), torch.zeros(2, k), torch.zeros(2, k), torch.zeros(2, k)
    seen: list[list[np.ndarray]] = [[] for _ in range(k)]
    for frame in frames:
        idx = [i for i, (ok, _) in enumerate(frame) if ok]
        vals = torch.tensor([[offset + frame[i][1], offset - 2 * frame[i][1]] for i in idx])
        welford_update(
            count, mean, m2, torch.tensor(idx, dtype=torch.long), vals.reshape(-1, 2), lo
        )
        for row, i in enumerate(idx):
            seen[i].append(vals[row].double().numpy())
    var = variance(count, m2)
    for i in range(k):
        assert count[i] == len(seen[i])
        if not seen[i]:
            assert (mean[:, i] == 0).all() and (var[:, i] == 0).all()
            continue
        x = np.stack(seen[i])
        scale = np.abs(x).max() + 1e-30
        np.testing.assert_allclose(mean[:, i].double(), x.mean(0), rtol=1e-6, atol=1e-6 * scale)
        np.testing.assert_allclose(var[:, i].double(), x.var(0), rtol=1e-5, atol=1e-6 * scale)


# ------------------------------------------------------------------ timing (prints only)
def benchmark_integration(repeats: int = 3) -> list[float]:
    """Seconds to integrate one 32-channel 160x120 feature map into a 240x240x96 grid (4 cm),
    a 640x480 camera (stride 4) inside the room looking across it, no depth limit."""
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (240, 240, 96))
    fusion = FeatureFusion(DenseBackend(grid), 32)
    cam = Camera(
        Camera.from_fov(640, 480, 500.0), 640, 480, look_at((4.8, 0.5, 1.5), (4.8, 5, 1.5))
    )
    feats = torch.randn(32, 120, 160)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fusion.integrate(feats, cam)
        times.append(time.perf_counter() - t)
    blocks = visible_blocks(grid, cam, (120, 160)).shape[0]
    print(
        f"\nfeature integration 32ch 160x120 -> 240x240x96 ({grid.num_voxels:,} voxels): "
        f"{blocks} of {30 * 30 * 12} blocks visible, {fusion.last_updated:,} voxels updated, "
        f"times {[round(t, 3) for t in times]} s on {torch.get_num_threads()} threads"
    )
    return times


@pytest.mark.skipif(not os.environ.get("UNIFFIELD_BENCH"), reason="set UNIFFIELD_BENCH=1 to time")
def test_integration_timing() -> None:
    benchmark_integration()


if __name__ == "__main__":
    benchmark_integration()
