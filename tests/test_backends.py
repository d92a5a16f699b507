"""The sparse voxel-block backend: its hash, the map growing past the grid, the memory budget,
and the same volumes and mesh as the dense backend (the shared suite is ``tests/test_fusion.py``,
parametrised over both backends)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uniffield import plugins
from uniffield.backends.dense import DenseBackend
from uniffield.backends.sparse import BlockHash, SparseBackend, pack_keys, unpack_keys
from uniffield.errors import InputError, MemoryBudgetError
from uniffield.eval.mesh_metrics import cull_mesh_to_observed, mesh_metrics
from uniffield.types import VoxelGrid

from .test_fusion import scene_frames, scene_mesh


@pytest.fixture(scope="module")
def frames():
    return scene_frames(6)


@pytest.fixture(scope="module")
def grid() -> VoxelGrid:
    return VoxelGrid.from_bounds((-1.5, -1.5, -0.3), (1.5, 1.5, 0.9), 0.03)


def test_keys_and_hash() -> None:
    g = torch.Generator().manual_seed(0)
    blocks = torch.randint(-5000, 5000, (500, 3), generator=g)
    keys = pack_keys(blocks)
    assert torch.equal(unpack_keys(keys), blocks)
    # C order of the coordinates is the order of the keys
    order = np.lexsort(blocks.numpy().T[::-1])
    assert torch.equal(torch.argsort(keys), torch.from_numpy(order))
    h = BlockHash(torch.device("cpu"))
    assert bool((h.find(keys) == -1).all())
    first = torch.unique(keys[:300])
    h.insert(first)
    new = h.missing(keys)
    assert not bool(torch.isin(new, first).any()) and len(new) == len(torch.unique(keys)) - 300
    h.insert(new)
    slots = h.find(keys)
    assert bool((slots >= 0).all()) and len(h) == len(torch.unique(keys))
    assert bool((h.keys[1:] > h.keys[:-1]).all())  # still sorted
    # slots of the first batch did not move; every slot is one block's
    assert torch.equal(h.find(first), torch.arange(len(first)))
    assert torch.equal(pack_keys(h.blocks_by_slot())[slots], keys)
    with pytest.raises(InputError, match="beyond"):
        pack_keys(torch.tensor([[1 << 21, 0, 0]]))


def test_same_volumes_and_mesh_as_dense(frames, grid) -> None:
    dense, sparse = DenseBackend(grid), SparseBackend(grid, segment_blocks=64)
    for f in frames:
        dense.integrate(f)
        sparse.integrate(f)
        # the same voxels inside the grid (100 x 100 x 40: the last blocks reach past it)
        assert sparse.last_updated >= dense.last_updated
    for name in ("tsdf", "weight", "color"):
        assert torch.equal(sparse.volume(name), dense.volume(name)), name  # bit for bit
    # memory follows the allocated blocks (segments of 64 added as the map grows), not the grid
    assert sparse.num_blocks <= sparse.capacity < sparse.num_blocks + 64
    per_block = 512 * (1 + 1 + 3) * 4
    assert sparse.memory_bytes() == sparse.capacity * per_block + 16 * sparse.num_blocks
    md, ms = dense.extract_mesh(), sparse.extract_mesh(slab=16)  # several seams
    # the same vertices (the slabs' seams welded), up to float rounding of the offsets
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(md.vertices).query(ms.vertices)
    assert float((dist < 1e-5).mean()) >= 0.999
    assert abs(len(ms.vertices) - len(md.vertices)) <= 0.002 * len(md.vertices)
    gt = cull_mesh_to_observed(scene_mesh(), frames, tolerance=0.05)
    fd = mesh_metrics(md, gt, threshold=0.05)["mesh/fscore"]
    fs = mesh_metrics(ms, gt, threshold=0.05)["mesh/fscore"]
    assert abs(fd - fs) <= 0.005, (fd, fs)
    np.testing.assert_allclose(ms.vertex_colors.mean(0), md.vertex_colors.mean(0), atol=1e-4)


def test_map_grows_past_the_grid(frames, grid) -> None:
    """A grid covering a corner of the scene: the dense backend meshes that corner, the sparse
    one the whole scene (and the same corner in its dense view)."""
    small = VoxelGrid(grid.origin, grid.voxel_size, (40, 40, 40))
    dense, sparse = DenseBackend(small), SparseBackend(small)
    for f in frames:
        dense.integrate(f)
        sparse.integrate(f)
    assert torch.equal(sparse.tsdf(), dense.tsdf())
    outside = (sparse.block_coords() * 8 >= torch.tensor(small.dims)).any(dim=1)
    assert int(outside.sum()) > 0
    md, ms = dense.extract_mesh(), sparse.extract_mesh()
    hi = np.asarray(small.origin) + np.asarray(small.dims) * small.voxel_size
    assert (md.vertices <= hi + 1e-6).all()
    assert (ms.vertices > hi + 0.1).any(axis=1).mean() > 0.3  # most of the scene lies outside
    full = DenseBackend(grid)
    for f in frames:
        full.integrate(f)
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(full.extract_mesh().vertices).query(ms.vertices)
    assert float((dist < 1e-5).mean()) >= 0.99  # the whole scene's mesh, not the corner's


def test_budget_refuses_before_allocating(frames, grid) -> None:
    b = SparseBackend(grid, segment_blocks=1, max_gb=1e-9 * 6000)  # about one block
    before = {k: v.clone() for k, v in b.state_dict().items()}
    with pytest.raises(MemoryBudgetError, match="max_gb"):
        b.integrate(frames[0])
    after = b.state_dict()
    assert b.frames_integrated == 0 and b.num_blocks == 0
    for k, v in before.items():
        assert torch.equal(v, after[k]), k
    ok = SparseBackend(grid, max_gb=1.0)
    ok.integrate(frames[0])
    assert 0 < ok.memory_bytes() <= 1e9


def test_state_round_trip_and_errors(frames, grid) -> None:
    b = SparseBackend(grid)
    for f in frames[:3]:
        b.integrate(f)
    c = SparseBackend(grid)
    c.load_state_dict(b.state_dict())
    assert c.num_blocks == b.num_blocks and c.frames_integrated == 3
    for name in ("tsdf", "weight", "color"):
        assert torch.equal(c.volume(name), b.volume(name))
    c.integrate(frames[3])  # a restored map goes on growing
    b.integrate(frames[3])
    assert torch.equal(c.tsdf(), b.tsdf()) and c.num_blocks == b.num_blocks
    bad = b.state_dict()
    bad["pools.tsdf"] = bad["pools.tsdf"][:, :-1]
    with pytest.raises(InputError, match="pool 'tsdf'"):
        SparseBackend(grid).load_state_dict(bad)
    bad = b.state_dict()
    bad["hash.keys"] = bad["hash.keys"].flip(0)
    with pytest.raises(InputError, match="inconsistent"):
        SparseBackend(grid).load_state_dict(bad)
    with pytest.raises(InputError, match="block size"):
        SparseBackend(grid, block_size=4).load_state_dict(b.state_dict())


def test_dense_views_of_any_box(frames, grid) -> None:
    b = SparseBackend(grid)
    for f in frames[:2]:
        b.integrate(f)
    whole = b.tsdf()
    part = b.dense("tsdf", (10, 20, 5), (30, 17, 9))[0]
    assert torch.equal(part, whole[10:40, 20:37, 5:14])
    beyond = b.dense("weight", (-50, -50, -50), (10, 10, 10))[0]
    assert bool((beyond == 0).all())


def test_registered_and_configured() -> None:
    cfg = {"name": "sparse", "max_gb": 0.5, "dtype": "float16", "block_size": 8}
    b = plugins.registries().build("backend", cfg, grid=VoxelGrid((0, 0, 0), 0.05, (8, 8, 8)))
    assert isinstance(b, SparseBackend) and b.max_gb == 0.5 and b.dtype == torch.float16
    with pytest.raises(InputError, match="max_gb"):
        SparseBackend(VoxelGrid((0, 0, 0), 0.05, (8, 8, 8)), max_gb=0)


def test_feature_fusion_needs_live_volumes() -> None:
    from uniffield.fusion.features import FeatureFusion

    grid = VoxelGrid((0, 0, 0), 0.05, (8, 8, 8))
    FeatureFusion(DenseBackend(grid), 4)  # live volumes: fine
    with pytest.raises(InputError, match="backend=dense"):
        FeatureFusion(SparseBackend(grid), 4)
