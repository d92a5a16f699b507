"""Ground-truth TSDF: exact for synthetic scenes; fused (Atlas recipe) and cached for real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uniffield.data.export import export_scene
from uniffield.data.gt_tsdf import ground_truth_tsdf
from uniffield.data.sevenscenes import SevenScenes
from uniffield.data.synthetic import SyntheticScene
from uniffield.types import VoxelGrid


@pytest.fixture(scope="module")
def scene_and_export(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("gt")
    scene = SyntheticScene("test", 2, num_frames=16, width=160, height=120, root=tmp / "cache")
    root = export_scene(scene, tmp / "export", "sevenscenes")
    lo, hi = scene.bounds()
    grid = VoxelGrid.from_bounds(lo, hi, 0.08)
    return scene, SevenScenes(root), grid, tmp


def test_fused_matches_exact_where_observed(scene_and_export) -> None:
    scene, real, grid, tmp = scene_and_export
    exact = ground_truth_tsdf(scene, grid)
    assert exact.source == "exact" and exact.observed.all()
    fused = ground_truth_tsdf(real, grid, depth_max=10.0, cache_root=tmp / "c")
    assert fused.source == "fused"
    obs = fused.observed
    assert 0.05 < obs.mean() < 1.0  # some voxels are never seen, and they are marked
    assert np.all(fused.tsdf[~obs] == 1.0)
    # Near surfaces (|tsdf| < 0.5 in the exact field) the fused sign agrees almost everywhere.
    near = obs & (np.abs(exact.tsdf) < 0.5) & (np.abs(fused.tsdf) < 1.0)
    assert near.sum() > 500
    agree = np.sign(fused.tsdf[near]) == np.sign(exact.tsdf[near])
    assert agree.mean() > 0.9, agree.mean()
    # Observed free space far from surfaces is +1 in both.
    free = obs & (exact.tsdf >= 1.0)
    assert (fused.tsdf[free] > 0).mean() > 0.95


def test_fused_is_cached_and_invalidated(scene_and_export) -> None:
    _, real, grid, tmp = scene_and_export
    root = tmp / "c2"
    a = ground_truth_tsdf(real, grid, cache_root=root)
    (entry,) = (root / "gt_tsdf").glob("*.npz")
    b = ground_truth_tsdf(real, grid, cache_root=root)
    np.testing.assert_array_equal(a.tsdf, b.tsdf)
    entry.write_bytes(b"corrupt")  # a broken cache entry is rebuilt, not trusted
    c = ground_truth_tsdf(real, grid, cache_root=root)
    np.testing.assert_array_equal(a.tsdf, c.tsdf)
    other = ground_truth_tsdf(real, grid, depth_max=1.0, cache_root=root)
    assert len(list((root / "gt_tsdf").glob("*.npz"))) == 2
    assert other.observed.sum() < a.observed.sum()
    assert not list(Path(root / "gt_tsdf").glob(".*tmp*"))


def test_default_cache_root_and_calibration_in_the_key(
    scene_and_export, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``cache_root=None`` caches under ``$UNIFFIELD_CACHE``; the same files read with another
    calibration (``dataset.fx``...) or depth scale are another cache entry."""
    _, real, grid, tmp = scene_and_export
    monkeypatch.setenv("UNIFFIELD_CACHE", str(tmp / "env"))
    a = ground_truth_tsdf(real, grid)
    assert len(list((tmp / "env" / "gt_tsdf").glob("*.npz"))) == 1
    k = real.get_frame(0).camera.intrinsics
    other = SevenScenes(real.root, fx=k[0, 0] * 1.1, fy=k[1, 1], cx=k[0, 2], cy=k[1, 2])
    b = ground_truth_tsdf(other, grid)
    assert len(list((tmp / "env" / "gt_tsdf").glob("*.npz"))) == 2
    assert not np.array_equal(a.tsdf, b.tsdf)
