"""FeatureField: incremental statistics equal the model's batch volumes, lazy refinement equals a
full refinement, queries, rendering, meshes, bad frames, save/load."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from uniffield.errors import InputError
from uniffield.field import (
    FeatureField,
    auto_chunk,
    axis_chunks,
    colormap,
    welford_group_update,
)
from uniffield.training.data import frames_tensors, scene_grid

from .conftest import REPO, TINY

CKPT = REPO / "checkpoints" / "synthetic_small" / "model.ckpt"
needs_ckpt = pytest.mark.skipif(not CKPT.exists(), reason=f"no shipped checkpoint at {CKPT}")


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny_field(tiny_model, scene40):
    """A lazy tiny field with 5 frames integrated and refined."""
    grid = scene_grid(scene40, 0.12, tiny_model.refiner.multiple_of)
    field = FeatureField(tiny_model, grid, chunk=16, block_size=4, config=TINY)
    for i in range(0, 40, 8):
        field.integrate(scene40.get_frame(i))
    field.refined()
    return field


def _batch(model, frames, grid):
    t = frames_tensors(frames)
    with torch.no_grad():
        inputs = model.input_volumes(t["rgb"], t["depth"], t["K"], t["pose"], grid)
        return inputs, model.refine(inputs)


def _state(field: FeatureField) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in field._tensors().items()}


# ----------------------------------------------------------------------------- pure helpers
def test_group_welford_equals_torch_variance() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(7, 5, 6, generator=g) * 3 + 100  # 7 observations of 5 voxels, 6 channels
    count, mean, m2 = torch.zeros(5), torch.zeros(5, 6), torch.zeros(5, 2)  # voxel-major
    for obs in x:
        welford_group_update(count, mean, m2, torch.arange(5), obs)
    var = x.double().var(dim=0, unbiased=False)  # [5, 6]
    expect = var.reshape(5, 2, 3).sum(-1) * 7
    torch.testing.assert_close(m2.double(), expect, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(mean.double(), x.double().mean(0), rtol=1e-6, atol=1e-5)
    assert torch.all(count == 7)


def test_axis_chunks_and_colormap() -> None:
    assert axis_chunks(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert auto_chunk((32, 40, 20), 4, 24, 1 << 20) == (32, 40, 20)  # one window fits
    c = auto_chunk((400, 400, 104), 4, 24, 1_600_000)  # the shipped refiner's halo
    assert c[2] == 104 and all(v % 4 == 0 for v in c[:2])
    assert min(c[0] + 48, 400) * min(c[1] + 48, 400) * 104 <= 1_600_000
    c = colormap(np.array([0.0, 1.0, 2.0, np.nan]))
    assert c.shape == (4, 3) and c.min() >= 0 and c.max() <= 1
    assert not np.allclose(c[0], c[2])


# ----------------------------------------------------------------------------- exactness
@needs_ckpt
def test_incremental_equals_batch_shipped_checkpoint(scene40) -> None:
    """Frames one by one equal model.input_volumes + model.refine on all frames at once; the
    first refinement runs in chunked windows (halo 24, multiple of 4) and is still exact."""
    from uniffield.training.checkpoint import load_module

    module = load_module(CKPT)
    model = module.model
    grid = scene_grid(scene40, 0.16, model.refiner.multiple_of)
    frames = [scene40.get_frame(i) for i in range(0, 40, 5)]
    field = FeatureField(model, grid, chunk=8, config=module.config)
    for f in frames:
        field.integrate(f)
    inputs, ref = _batch(model, frames, grid)
    mine = field.input_volumes()
    c = model.encoder.out_channels
    torch.testing.assert_close(mine[:, :c], inputs[:, :c], atol=1e-5, rtol=1e-5)  # V_c
    assert torch.equal(mine[:, c], inputs[:, c])  # V_d: the TSDF bit for bit
    assert torch.equal(mine[:, c + 1], inputs[:, c + 1])  # log1p(count)
    torch.testing.assert_close(mine[:, c + 2 :], inputs[:, c + 2 :], atol=1e-6, rtol=1e-4)
    v = field.refined()
    assert field.last_refined_chunks == field.num_chunks > 1
    torch.testing.assert_close(v, ref, atol=2e-5, rtol=1e-4)
    assert field.frames_integrated == len(frames)
    assert 0.2 < field.observed_fraction < 1.0


def test_incremental_equals_batch_guidance_prior(tiny_model, tiny_field, scene40) -> None:
    """With the fused colour prior and grouped indicators too."""
    frames = [scene40.get_frame(i) for i in range(0, 40, 8)]
    inputs, ref = _batch(tiny_model, frames, tiny_field.grid)
    torch.testing.assert_close(tiny_field.input_volumes(), inputs, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(tiny_field.refined(), ref, atol=1e-5, rtol=1e-4)


def test_lazy_refine_after_one_frame_equals_full(tiny_model, tiny_field, scene40) -> None:
    field = copy.deepcopy(tiny_field)
    assert field.refined() is not None and field.last_refined_chunks == 0  # nothing changed
    field.integrate(scene40.get_frame(37))
    assert field.stats()["dirty_chunks"] > 0
    v = field.refined()
    assert 0 < field.last_refined_chunks < field.num_chunks
    with torch.no_grad():
        full = tiny_model.refine(field.input_volumes())
    torch.testing.assert_close(v, full, atol=1e-5, rtol=1e-4)
    frames = [scene40.get_frame(i) for i in [*range(0, 40, 8), 37]]
    _, ref = _batch(tiny_model, frames, field.grid)
    torch.testing.assert_close(v, ref, atol=1e-5, rtol=1e-4)


def test_average_mode_one_batch_is_the_batch_refinement(tiny_model, tiny_field, scene40) -> None:
    """The paper's mode: one batch of all frames gives the batch's V_psi where it observes."""
    frames = [scene40.get_frame(i) for i in range(0, 40, 8)]
    field = FeatureField(
        tiny_model, tiny_field.grid, mode="average", average_batch=len(frames), chunk=16
    )
    for f in frames:
        field.integrate(f)
    assert field.stats()["pending_frames"] == 0
    inputs, ref = _batch(tiny_model, frames, field.grid)
    seen = inputs[0, tiny_model.encoder.out_channels + 4] > 0  # log1p(count) > 0
    v = field.refined()
    torch.testing.assert_close(v[:, :, seen], ref[:, :, seen], atol=1e-5, rtol=1e-4)
    assert torch.all(field._avg_weight[seen] == 1) and torch.all(field._avg_weight[~seen] == 0)
    # statistics are kept as in lazy mode
    torch.testing.assert_close(field.input_volumes(), tiny_field.input_volumes())
    field.integrate(scene40.get_frame(3))  # a second batch (of one frame) is averaged in
    field.refined()
    assert float(field._avg_weight.max()) == 2


# ----------------------------------------------------------------------------- outputs
def test_query_shapes_and_ranges(tiny_field) -> None:
    grid = tiny_field.grid
    rng = np.random.default_rng(0)
    pts = rng.uniform(grid.lower, grid.upper, size=(500, 3))
    pts[0] = grid.upper + 1.0  # outside
    out = tiny_field.query(pts)
    assert out["rgb"].shape == (500, 3) and out["rgb_logvar"].shape == (500, 1)
    assert out["feature"].shape == (500, 4) and out["feature_logvar"].shape == (500, 1)
    assert out["tsdf"].shape == (500, 1) and out["tsdf_logvar"].shape == (500, 1)
    assert all(isinstance(v, np.ndarray) for v in out.values())
    assert out["rgb"].min() >= 0 and out["rgb"].max() <= 1
    assert np.abs(out["tsdf"]).max() <= 1 and out["tsdf"][0, 0] == 1.0
    t = tiny_field.query(torch.from_numpy(pts[:7]))
    assert isinstance(t["rgb"], torch.Tensor)
    np.testing.assert_allclose(t["rgb"].numpy(), out["rgb"][:7], atol=1e-6)
    small = copy.copy(tiny_field)
    small.query_chunk = 64  # chunked queries give the same outputs
    np.testing.assert_allclose(small.query(pts)["tsdf"], out["tsdf"], atol=1e-6)
    assert tiny_field.query(np.zeros((0, 3)))["rgb"].shape == (0, 3)
    for bad in (np.zeros((4, 2)), np.full((2, 3), np.nan), "points"):
        with pytest.raises(InputError, match="query"):
            tiny_field.query(bad)


def test_float16_storage(tiny_model, tiny_field, scene40) -> None:
    field = FeatureField(tiny_model, tiny_field.grid, dtype=torch.float16, chunk=None)
    for i in range(0, 40, 8):
        field.integrate(scene40.get_frame(i))
    pts = np.random.default_rng(1).uniform(field.grid.lower, field.grid.upper, (300, 3))
    a, b = field.query(pts), tiny_field.query(pts)
    assert field.refined().dtype == torch.float16
    assert field.memory_bytes < 0.65 * tiny_field.memory_bytes
    np.testing.assert_allclose(a["tsdf"], b["tsdf"], atol=0.05)
    np.testing.assert_allclose(a["rgb"], b["rgb"], atol=0.05)


def test_render_and_mesh(tiny_field, scene40) -> None:
    cam = scene40.get_frame(5).camera.scaled(24, 18)
    maps = tiny_field.render(cam)
    assert set(maps) == {"rgb", "depth", "feature", "u_rgb", "u_feature", "u_tsdf"}
    assert maps["rgb"].shape == (18, 24, 3) and maps["feature"].shape == (18, 24, 4)
    for k in ("depth", "u_rgb", "u_feature", "u_tsdf"):
        assert maps[k].shape == (18, 24, 1) and np.isfinite(maps[k]).all()
    fast = tiny_field.render(cam, ("rgb", "depth"), fast=True, n_samples=4)
    assert fast["rgb"].shape == (18, 24, 3)
    # a colour-only fast render skips the feature head and gives the same colour and depth
    every = tiny_field.render(cam, ("rgb", "depth", "feature"), fast=True, n_samples=4)
    np.testing.assert_allclose(fast["rgb"], every["rgb"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(fast["depth"], every["depth"], atol=1e-6, rtol=0)
    assert "feature" not in tiny_field._render_maps(cam, True, {"n_samples": 4}, ["rgb"])
    with pytest.raises(InputError, match="layer"):
        tiny_field.render(cam, ("nope",))

    mesh = tiny_field.mesh()
    n = len(mesh.vertices)
    assert n > 0 and mesh.vertex_colors is not None
    assert mesh.vertex_colors.min() >= 0 and mesh.vertex_colors.max() <= 1
    u = tiny_field.mesh("u_tsdf")
    assert len(u.vertices) == n and not np.allclose(u.vertex_colors, mesh.vertex_colors)
    assert tiny_field.mesh(np.linspace(0, 1, n)).vertex_colors.shape == (n, 3)
    assert tiny_field.mesh(lambda v: v[:, 2]).vertex_colors.shape == (n, 3)
    with pytest.raises(InputError, match="colour"):
        tiny_field.mesh(np.zeros(n + 1))
    with pytest.raises(InputError, match="color"):
        tiny_field.mesh("blue")


def test_completion_mask() -> None:
    from uniffield.geometry.mesh import completion_mask

    obs = np.zeros((5, 5, 5), bool)
    obs[2, 2, 2] = True
    assert (completion_mask(obs, 0) == obs).all()
    one = completion_mask(obs, 1)  # the 6 face neighbours, not the diagonal ones
    assert one.sum() == 7 and one[1, 2, 2] and one[2, 2, 3] and not one[1, 1, 2]
    assert completion_mask(obs, 2).sum() == 25  # the L1 ball of radius 2
    in_view = np.zeros_like(obs)
    in_view[:2] = True  # a view saw x < 2 (without depth): the extension stays out of it
    m = completion_mask(torch.from_numpy(obs), 1, torch.from_numpy(in_view))
    assert m.sum() == 6 and not m[1, 2, 2] and m[3, 2, 2]
    with pytest.raises(InputError, match="extend"):
        completion_mask(obs, -1)
    with pytest.raises(InputError, match="in_view"):
        completion_mask(obs, 1, in_view[:4])


def test_mesh_decodes_only_where_it_may_go(tiny_field) -> None:
    """With a stale TSDF cache the mesh decodes the observed voxels only, leaves the cache
    alone, and gives the mesh of the full decoded grid (to float rounding of other batches)."""
    tiny_field._tsdf_cache = None
    partial = tiny_field.mesh(None, extend=1)
    assert tiny_field._tsdf_cache is None
    full_tsdf = tiny_field.decoded_tsdf()  # fills the cache: the mesh now reads it
    obs = tiny_field.observed()
    masked = tiny_field._decoded_tsdf_at(obs & False)  # cache up to date: returned as is
    assert masked is full_tsdf
    cached = tiny_field.mesh(None, extend=1)
    assert len(partial.vertices) > 0 and np.array_equal(partial.faces, cached.faces)
    np.testing.assert_allclose(partial.vertices, cached.vertices, atol=1e-5, rtol=0)


def test_mesh_extend_completes_only_outside_the_views(tiny_field) -> None:
    from uniffield.geometry.mesh import completion_mask

    m0 = tiny_field.mesh(None)
    m1 = tiny_field.mesh(None, extend=1)
    obs = tiny_field.observed().numpy()
    allowed = completion_mask(obs, 1, (tiny_field._count > 0).numpy())
    assert (allowed & ~obs).any()
    # every vertex lies on a grid edge between two allowed voxels, and some need the extension
    g = tiny_field.grid
    idx = (m1.vertices.astype(np.float64) - g.lower) / g.voxel_size - 0.5
    lo = np.floor(idx + 1e-4).astype(int)
    hi = np.ceil(idx - 1e-4).astype(int)
    ends_ok = allowed[tuple(lo.T)] & allowed[tuple(hi.T)]
    assert ends_ok.all()
    assert (~(obs[tuple(lo.T)] & obs[tuple(hi.T)])).any()
    assert len(m1.faces) > len(m0.faces)
    with pytest.raises(InputError, match="extend"):
        tiny_field.mesh(None, extend=-1)


# ----------------------------------------------------------------------------- bad input
def test_bad_frame_leaves_field_unchanged(tiny_field, scene40) -> None:
    field = copy.deepcopy(tiny_field)
    before, frames = _state(field), field.frames_integrated

    nan_pose = copy.deepcopy(scene40.get_frame(11))
    nan_pose.camera.pose[0, 3] = np.nan
    wrong_depth = copy.deepcopy(scene40.get_frame(12))
    wrong_depth.depth = np.zeros((10, 10), np.float32)
    negative = copy.deepcopy(scene40.get_frame(13))
    negative.depth[0, 0] = -1.0
    bad_rgb = copy.deepcopy(scene40.get_frame(14))
    bad_rgb.rgb = bad_rgb.rgb.astype(np.float32)
    for frame, what in ((nan_pose, "NaN"), (wrong_depth, "depth"), (negative, "negative"),
                        (bad_rgb, "uint8")):  # fmt: skip
        with pytest.raises(InputError, match=what) as e:
            field.integrate(frame)
        assert repr(frame.frame_id) in str(e.value)
    with pytest.raises(InputError, match="RGBDFrame"):
        field.integrate("frame")  # type: ignore[arg-type]
    after = _state(field)
    assert field.frames_integrated == frames and set(after) == set(before)
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_constructor_checks(tiny_model, tiny_field) -> None:
    with pytest.raises(InputError, match="mode"):
        FeatureField(tiny_model, tiny_field.grid, mode="eager")
    with pytest.raises(InputError, match="VoxelGrid"):
        FeatureField(tiny_model, (1, 2, 3))  # type: ignore[arg-type]
    with pytest.raises(InputError, match="config"):
        FeatureField(tiny_model, tiny_field.grid).save("/tmp/x.uff")


# ----------------------------------------------------------------------------- files
def test_save_load_round_trip(tiny_field, tmp_path: Path) -> None:
    pytest.importorskip("uniffield.field_io")
    path = tiny_field.save(tmp_path / "field.uff")
    loaded = FeatureField.load(path)
    assert loaded.frames_integrated == tiny_field.frames_integrated
    assert loaded.grid == tiny_field.grid and loaded.chunk == tiny_field.chunk
    for k, v in tiny_field._tensors().items():
        if k not in ("refined", "dirty", "tsdf_cache"):
            assert torch.equal(loaded._tensors()[k], v), k
    pts = np.random.default_rng(2).uniform(tiny_field.grid.lower, tiny_field.grid.upper, (200, 3))
    a, b = tiny_field.query(pts), loaded.query(pts)  # loaded refines from the statistics
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    with_refined = FeatureField.load(tiny_field.save(tmp_path / "r.uff", include_refined=True))
    assert torch.equal(with_refined.refined(), tiny_field.refined())
    assert with_refined.last_refined_chunks == 0
    with pytest.raises(InputError):
        FeatureField.load(tmp_path / "missing.uff")


def test_field_files_from_before_the_gate_channels_load(tiny_field, tmp_path: Path) -> None:
    """A file whose stored V_psi lacks the observed prior (written before it rode along), or
    also the fusion-weight channel, loads with the channels restored from what it holds;
    another channel count is refused."""
    from uniffield.field import fileformat

    m = tiny_field.model
    assert (m.weight_channels, m.observed_channels) == (1, 5)
    tensors = {k: v.clone() for k, v in tiny_field.state_tensors(include_refined=True).items()}
    meta = fileformat.field_metadata(tiny_field, True)
    full = tensors["field.refined"]
    assert full.shape[0] == m.field_channels  # (C, X, Y, Z)
    for n, name in ((5, "no_observed"), (6, "no_weight")):
        tensors["field.refined"] = full[:-n].contiguous()
        fileformat.save_field_file(tmp_path / f"{name}.uff", tensors, meta)
        loaded = FeatureField.load(tmp_path / f"{name}.uff")
        assert torch.equal(loaded.refined()[0], full), name
    tensors["field.refined"] = full[:-2].contiguous()
    fileformat.save_field_file(tmp_path / "bad.uff", tensors, meta)
    with pytest.raises(InputError, match="stored V_psi has"):
        FeatureField.load(tmp_path / "bad.uff")


@needs_ckpt
def test_from_checkpoint_with_bounds() -> None:
    field = FeatureField.from_checkpoint(CKPT, bounds=([0, 0, 0], [1.0, 0.7, 0.5]))
    assert field.grid.voxel_size == pytest.approx(0.08)
    assert all(d % field.multiple_of == 0 for d in field.grid.dims)
    assert field.config is not None and field.frames_integrated == 0
    with pytest.raises(InputError, match="either"):
        FeatureField.from_checkpoint(CKPT)


def test_renders_draw_no_surface_where_nothing_was_measured(tiny_field) -> None:
    """Both renderers see the decoded TSDF only where the mesh may go (observed voxels, and
    ``extend`` steps past them): elsewhere (space around a camera no frame saw) it is free."""
    mask = tiny_field.surface_mask()
    assert torch.equal(mask, tiny_field.observed())
    assert 0 < mask.float().mean() < 1
    split = tiny_field.split_field()
    decoded = tiny_field.decoded_tsdf()
    assert torch.all(split.tsdf_volume[~mask] == 1.0)
    assert torch.equal(split.tsdf_volume[mask], decoded[mask])
    centres = torch.from_numpy(tiny_field.grid.voxel_centers().reshape(-1, 3)).float()
    tsdf = tiny_field.masked_field_fn()(centres)["tsdf"].reshape(mask.shape)
    assert torch.all(tsdf[~mask] == 1.0)
    raw = tiny_field.field_fn(centres)["tsdf"].reshape(mask.shape)
    assert torch.equal(tsdf[mask], raw[mask])
    assert (raw[~mask] < 1.0).any()  # the network does guess there: the mask is what hides it
    tiny_field.extend = 1
    assert tiny_field.surface_mask().sum() > mask.sum()
    tiny_field.extend = 0


def test_propagated_uncertainty_layers(tiny_field, scene40) -> None:
    """``u_depth`` and ``u_rgb_total`` are finite exactly where the render has a surface, and
    their points lie on the field's surface (both renderers); a noisier sensor and a larger view
    error raise them; a depth-only request skips the colour head."""
    from uniffield.field import FeatureField
    from uniffield.uncertainty.propagation import Propagation, surface_points

    cam = scene40.get_frame(5).camera.scaled(24, 18)
    layers = ("depth", "opacity", "u_depth", "u_rgb_total")
    for fast in (True, False):
        opts = {"n_samples": 4} if fast else {}
        extra = ("surface_depth",) if fast else ()
        maps = tiny_field.render(cam, layers + extra, fast=fast, **opts)
        ud, uc = maps["u_depth"][..., 0], maps["u_rgb_total"][..., 0]
        hit = np.isfinite(ud)
        assert hit.sum() > 20 and (np.isfinite(uc) == hit).all()
        surface, expected = FeatureField.surface_of(
            {k: v[..., 0] for k, v in maps.items()}, fast, ud.shape
        )
        assert (hit == expected).all()
        if fast:
            assert (hit == (maps["surface_depth"][..., 0] > 0)).all()
        else:
            assert (hit == ((maps["opacity"][..., 0] > 0.5) & (maps["depth"][..., 0] > 0))).all()
        if fast:
            # the terms are taken at the cheap pass's surface, much closer to the field's zero
            # crossing than the rendered (expected) depth (measured 0.44 against 1.53 voxels)
            d = maps["depth"][..., 0]
            near = []
            for z in (surface, d):
                pts, _, _, _ = surface_points(z, hit & (z > 0), cam)
                tsdf = tiny_field.query(pts.astype(np.float32))["tsdf"][:, 0]
                near.append(np.median(np.abs(tsdf)) * tiny_field.truncation)
            assert near[0] < 0.6 * tiny_field.grid.voxel_size and near[0] < 0.5 * near[1]
        else:
            assert (surface[hit] >= maps["depth"][..., 0][hit] - 1e-6).all()  # depth / opacity
    base = tiny_field.render(cam, ("u_depth",), fast=True, n_samples=4)["u_depth"]
    hit = np.isfinite(base)
    old = tiny_field.uncertainty
    try:
        tiny_field.uncertainty = Propagation.from_config({"depth_noise": [0.05, 0.0019, 0.4]})
        noisy = tiny_field.render(cam, ("u_depth",), fast=True, n_samples=4)["u_depth"]
        tiny_field.uncertainty = Propagation(view_error_deg=5.0)
        wide = tiny_field.render(cam, ("u_depth",), fast=True, n_samples=4)["u_depth"]
    finally:
        tiny_field.uncertainty = old
    assert (noisy[hit] > base[hit]).all()
    assert (wide[hit] >= base[hit] - 1e-6).all() and (wide[hit] > base[hit] + 1e-3).any()
    only_depth = tiny_field.render(cam, ("u_depth",), fast=True, n_samples=4)
    assert set(only_depth) == {"u_depth"}
    np.testing.assert_allclose(only_depth["u_depth"], base, equal_nan=True)
