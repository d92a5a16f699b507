"""The learned field on sparse blocks against the dense field on the same frames.

The dense grid is the scene's, padded by the refiner's receptive radius and a few voxels; the
outputs are compared at points further than the receptive radius inside it (closer, the dense
refiner sees zero padding at the grid's faces, the sparse map the observations beyond them).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from tests.conftest import TINY
from uniffield.errors import InputError, MemoryBudgetError
from uniffield.field import FeatureField
from uniffield.field.sparse import BLOCK, BlockPools, SparseFeatureField, floor_div
from uniffield.training.data import scene_grid
from uniffield.types import VoxelGrid

FRAMES = range(0, 40, 8)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def grid(tiny_model, scene40) -> VoxelGrid:
    g = scene_grid(scene40, 0.12, tiny_model.refiner.multiple_of)
    pad = tiny_model.refiner.receptive_radius + 4
    vs = g.voxel_size
    return VoxelGrid(tuple(o - pad * vs for o in g.origin), vs, tuple(d + 2 * pad for d in g.dims))


@pytest.fixture(scope="module")
def pair(tiny_model, scene40, grid):
    """A dense and a sparse field of the same 5 frames, both refined."""
    dense = FeatureField(tiny_model, grid, chunk=16, config=TINY)
    sparse = SparseFeatureField(tiny_model, grid, chunk=32, config=TINY)
    for i in FRAMES:
        frame = scene40.get_frame(i)
        dense.integrate(frame)
        sparse.integrate(frame)
    dense.refined()
    sparse.refresh()
    return dense, sparse


def interior(field: FeatureField, margin: int) -> torch.Tensor:
    inner = torch.zeros(field.grid.dims, dtype=torch.bool)
    inner[margin:-margin, margin:-margin, margin:-margin] = True
    return inner


def test_block_pools_box_and_growth() -> None:
    budget = []
    pools = BlockPools(torch.device("cpu"), 4, {"v": ((2,), torch.float32, -1.0)}, budget.append)
    blocks = torch.tensor([[0, 0, 0], [-1, 2, 0], [5, 5, 5]])
    pools.ensure(blocks)
    assert len(pools) == 3 and pools.capacity >= 3 and budget  # the budget was asked
    slots = pools.find(blocks)
    rows = pools.rows(slots)
    pools.pools["v"][rows] = torch.arange(rows.numel() * 2, dtype=torch.float32).view(-1, 2)
    box = pools.box("v", (-4, 0, 0), (12, 12, 4))  # voxels -4..7, 0..11, 0..3
    # block (-1, 2, 0): voxels x -4..-1, y 8..11 -> box x 0..3, y 8..11
    first = rows[64].item()  # block 1 (4^3 voxels per block): its first voxel
    assert torch.equal(box[0, 8, 0], pools.pools["v"][first])
    assert torch.all(box[4:8, 4:8] == -1.0)  # no block there
    vals, ok = pools.at_voxels("v", torch.tensor([[-4, 8, 0], [100, 0, 0]]))
    assert ok.tolist() == [True, False] and torch.all(vals[1] == -1.0)
    assert torch.equal(vals[0], pools.pools["v"][first])
    assert pools.ensure(blocks).numel() == 0  # nothing new
    assert floor_div(torch.tensor([-1, -8, 7, 8]), 8).tolist() == [-1, -1, 0, 1]


def test_statistics_bit_identical_inside_the_grid(pair, grid) -> None:
    dense, sparse = pair
    st = sparse.statistics
    for name in ("count", "tsdf", "weight"):
        assert torch.equal(getattr(dense.statistics, name), st.box(name, (0, 0, 0), grid.dims))
    assert torch.equal(dense.statistics.mean_vm, st.box("mean", (0, 0, 0), grid.dims))
    assert torch.equal(dense.statistics.m2_vm, st.box("m2", (0, 0, 0), grid.dims))
    col = st.box("color", (0, 0, 0), grid.dims).permute(3, 0, 1, 2)
    assert torch.equal(dense.statistics.color, col)
    assert len(st.pools) * BLOCK**3 < grid.num_voxels  # memory where frames look


def test_the_map_grows_past_the_grid(tiny_model, scene40, grid) -> None:
    small = VoxelGrid(grid.origin, grid.voxel_size, (8, 8, 8))  # dims bound the dense views only
    field = SparseFeatureField(tiny_model, small, chunk=32)
    ref = SparseFeatureField(tiny_model, grid, chunk=32)
    for f in (field, ref):
        f.integrate(scene40.get_frame(0))
    blocks = field.statistics.pools.blocks()
    assert bool((blocks * BLOCK >= 8).any(dim=1).any())
    assert torch.equal(blocks, ref.statistics.pools.blocks())
    assert field.refined().shape[2:] == (8, 8, 8)
    pts = np.asarray(scene40.get_frame(0).camera.pose)[:3, 3][None] + np.array([[0.0, 0.0, 1.0]])
    np.testing.assert_allclose(field.query(pts)["tsdf"], ref.query(pts)["tsdf"], atol=1e-6)


def test_refined_and_queries_equal_the_dense_field(pair, tiny_model) -> None:
    dense, sparse = pair
    r = tiny_model.refiner.receptive_radius
    sel = interior(dense, r + 1)
    vd, vs = dense.refined()[0], sparse.refined()[0]
    assert (vd[:, sel] - vs[:, sel]).abs().max() < 1e-5
    torch.manual_seed(1)
    g = dense.grid
    lo = torch.tensor(g.origin) + (r + 2) * g.voxel_size
    hi = torch.tensor(g.origin) + (torch.tensor(g.dims) - r - 2) * g.voxel_size
    pts = (lo + torch.rand(4000, 3) * (hi - lo)).numpy()
    qd, qs = dense.query(pts), sparse.query(pts)
    assert qd.keys() == qs.keys()
    for k in qd:
        np.testing.assert_allclose(qs[k], qd[k], atol=1e-4, err_msg=k)
    for layout in (np.asfortranarray(pts), np.repeat(pts, 2, axis=0)[::2]):  # not C-contiguous
        got = sparse.query(torch.from_numpy(layout))["tsdf"].numpy()
        np.testing.assert_allclose(got, qs["tsdf"], atol=1e-6)


def test_mesh_equals_the_dense_mesh(pair) -> None:
    dense, sparse = pair
    md, ms = dense.mesh(color=None), sparse.mesh(color=None)
    assert len(md.faces) > 200
    assert abs(len(ms.faces) - len(md.faces)) <= 0.01 * len(md.faces)
    for a, b in ((md, ms), (ms, md)):
        d, _ = cKDTree(b.vertices).query(a.vertices)
        assert d.max() < 1e-4
    coloured = sparse.mesh()  # colours from the field's queries
    assert coloured.vertex_colors.shape == (len(coloured.vertices), 3)


@pytest.mark.parametrize("fast", [False, True])
def test_renders_equal_the_dense_renders_where_opaque(pair, scene40, fast) -> None:
    dense, sparse = pair
    cam = scene40.get_frame(3).camera
    layers = ["rgb", "depth", "opacity"]
    rd, rs = dense.render(cam, layers, fast=fast), sparse.render(cam, layers, fast=fast)
    # where a ray is not opaque, what lies beyond the dense grid's faces shows through (and
    # the random TSDF head's crossings reached only through unobserved space are not drawn)
    opaque = (rd["opacity"][..., 0] > 0.99) & (rs["opacity"][..., 0] > 0.99)
    assert opaque.mean() > 0.2
    # the two layouts' colours differ by rounding, at most 1.3e-3 on these pixels (measured)
    close = np.abs(rd["rgb"] - rs["rgb"]).max(-1)[opaque] < 2e-3
    assert close.mean() > 0.98
    depth = np.abs(rd["depth"] - rs["depth"])[..., 0][opaque]
    assert np.median(depth) < 1e-5 and np.mean(depth < 1e-3) > 0.98


def test_lazy_refresh_equals_a_fresh_field(tiny_model, scene40, grid) -> None:
    field = SparseFeatureField(tiny_model, grid, chunk=32)
    for i in FRAMES:
        field.integrate(scene40.get_frame(i))
    field.refresh()
    total = field.last_refined_chunks
    field.integrate(scene40.get_frame(39))
    field.refresh()
    assert 0 < field.last_refined_chunks <= total + 8
    field.refresh()
    assert field.last_refined_chunks == 0  # nothing changed
    fresh = SparseFeatureField(tiny_model, grid, chunk=32)
    for i in [*FRAMES, 39]:
        fresh.integrate(scene40.get_frame(i))
    a, b = field._volume.pools, fresh._volume.pools
    fresh.refresh()
    assert len(a) == len(b)
    blocks = b.blocks()
    ra, rb = a.rows(a.find(blocks)), b.rows(b.find(blocks))
    diff = (a.pools["psi"][ra] - b.pools["psi"][rb]).abs().max()
    assert diff < 1e-5


def test_memory_budget_refuses_a_frame_before_allocating(tiny_model, scene40, grid) -> None:
    field = SparseFeatureField(tiny_model, grid, chunk=32, max_gb=0.0035)
    field.integrate(scene40.get_frame(0))

    def state() -> tuple[int, int, torch.Tensor]:
        return field.num_blocks, field.memory_bytes, field.statistics.count.clone()

    blocks, mem, count = state()
    with pytest.raises(MemoryBudgetError, match="max_gb"):
        for i in range(8, 40, 8):
            field.integrate(scene40.get_frame(i))
            blocks, mem, count = state()
    assert field.num_blocks == blocks and field.memory_bytes == mem
    assert torch.equal(field.statistics.count, count)


def test_save_load_round_trip(pair, tmp_path: Path) -> None:
    _, sparse = pair
    pts = np.random.default_rng(0).uniform(0.5, 3.0, (500, 3)).astype(np.float32)
    want = sparse.query(pts)
    for refined in (False, True):
        path = sparse.save(tmp_path / f"s{refined}.uff", include_refined=refined)
        back = FeatureField.load(path)
        assert isinstance(back, SparseFeatureField)
        assert back.num_blocks == sparse.num_blocks
        assert back.frames_integrated == sparse.frames_integrated
        got = back.query(pts)
        for k in want:
            np.testing.assert_allclose(got[k], want[k], atol=1e-6, err_msg=k)
    bad = tmp_path / "bad.uff"
    from uniffield.field import fileformat

    tensors, meta = fileformat.read_field(tmp_path / "sFalse.uff")
    tensors["stats.count"] = tensors["stats.count"][:-1]
    fileformat.save_field_file(bad, tensors, meta)
    with pytest.raises(InputError, match="stats.count"):
        FeatureField.load(bad)


def test_what_sparse_blocks_refuse(tiny_model, grid, pair) -> None:
    from uniffield.uncertainty.sampling import McDropout

    with pytest.raises(InputError, match="mode"):
        SparseFeatureField(tiny_model, grid, mode="average")
    with pytest.raises(InputError, match="block_size"):
        SparseFeatureField(tiny_model, grid, block_size=4)
    with pytest.raises(InputError, match="max_gb"):
        SparseFeatureField(tiny_model, grid, max_gb=0)
    _, sparse = pair
    with pytest.raises(InputError, match="teacher"):
        sparse.attach_teacher(object())
    with pytest.raises(InputError, match="McDropout"):
        sparse.uncertainty_method = McDropout(samples=2)
    assert sparse.stats()["input_blocks"] == sparse.num_blocks


@pytest.mark.parametrize("clip", ["z", "grid"])
def test_clip_keeps_the_frames_inside_the_grid_along_its_axes(tiny_model, scene40, clip) -> None:
    g = scene_grid(scene40, 0.12, tiny_model.refiner.multiple_of)  # tight: frames see past it
    dense = FeatureField(tiny_model, g, chunk=16)
    field = SparseFeatureField(tiny_model, g, chunk=32, clip=clip)
    free = SparseFeatureField(tiny_model, g, chunk=32)
    for f in (dense, field, free):
        f.integrate(scene40.get_frame(0))
    coords = field.statistics.pools.blocks()[:, None, :] * BLOCK + field.statistics.pools.local
    n = field.statistics.pools.per * field.num_blocks
    seen = (field.statistics.count[:n] > 0).reshape(-1)
    pts = coords.reshape(-1, 3)[seen]
    axes = [2] if clip == "z" else [0, 1, 2]
    for a in axes:
        assert int(pts[:, a].min()) >= 0 and int(pts[:, a].max()) < g.dims[a]
    assert field.num_blocks < free.num_blocks
    if clip == "grid":  # the dense field's voxels, faces included
        assert torch.equal(dense.statistics.count, field.statistics.box("count", (0, 0, 0), g.dims))
        obs = dense.observed()
        vd, vs = dense.refined()[0], field.refined()[0]
        assert (vd[:, obs] - vs[:, obs]).abs().max() < 1e-5
        md, ms = dense.mesh(color=None), field.mesh(color=None)
        assert abs(len(ms.faces) - len(md.faces)) <= 0.01 * len(md.faces)
        d, _ = cKDTree(ms.vertices).query(md.vertices)
        assert d.max() < 1e-4
    with pytest.raises(InputError, match="clip"):
        SparseFeatureField(tiny_model, g, clip="xy")


def test_allocate_observed_keeps_what_depth_observes(
    tiny_model, scene40, grid, pair, tmp_path
) -> None:
    _, frustum = pair
    field = SparseFeatureField(tiny_model, grid, chunk=32, allocate="observed")
    for i in FRAMES:
        field.integrate(scene40.get_frame(i))
    assert field.num_blocks < frustum.num_blocks
    # every voxel a depth measurement observed is kept, with the same TSDF and weight
    st, ref = field.statistics, frustum.statistics
    w_ref = ref.box("weight", (0, 0, 0), grid.dims)
    w = st.box("weight", (0, 0, 0), grid.dims)
    assert torch.equal(w, w_ref)
    seen = w_ref > 0
    tsdf, tsdf_ref = st.box("tsdf", (0, 0, 0), grid.dims), ref.box("tsdf", (0, 0, 0), grid.dims)
    assert torch.equal(tsdf[seen], tsdf_ref[seen])
    # the features behind surfaces are gone; the mesh stays close to the exact field's
    mesh, exact = field.mesh(color=None), frustum.mesh(color=None)
    d, _ = cKDTree(exact.vertices).query(mesh.vertices)
    assert np.median(d) < 0.5 * grid.voxel_size
    assert abs(len(mesh.faces) - len(exact.faces)) <= 0.2 * len(exact.faces)
    field.config = TINY
    back = FeatureField.load(field.save(tmp_path / "observed.uff"))
    assert back.allocate == "observed" and back.num_blocks == field.num_blocks
    with pytest.raises(InputError, match="allocate"):
        SparseFeatureField(tiny_model, grid, allocate="surface")
