"""Atlas mesh metrics and culling of a reference mesh to the observed part."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uniffield.eval.mesh_metrics import (
    METRIC_KEYS,
    cull_mesh_to_observed,
    mesh_metrics,
    sample_surface,
    subdivide_to_edge,
    submesh,
    visible_points_mask,
)
from uniffield.types import Camera, Mesh, RGBDFrame


def plane(size: float = 1.0, n: int = 20, z: float = 0.0) -> Mesh:
    """A ``size`` x ``size`` square at height ``z`` (centred), ``2 n^2`` faces."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(size, size, 1e-3).translate((-size / 2, -size / 2, z))
    m = m.subdivide_midpoint(3)
    return Mesh.from_open3d(m)


def box() -> Mesh:
    import open3d as o3d

    return Mesh.from_open3d(o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0))


def test_identical_meshes() -> None:
    m = mesh_metrics(box(), box())
    assert list(m) == list(METRIC_KEYS)
    assert m["mesh/fscore"] == 1.0 and m["mesh/precision"] == 1.0 and m["mesh/recall"] == 1.0
    assert m["mesh/accuracy"] < 0.01 and m["mesh/completeness"] < 0.01
    assert m["mesh/num_pred_points"] > 1000


def test_shifted_mesh_scores_zero() -> None:
    shifted = box()
    shifted.vertices = shifted.vertices + np.array([0.1, 0.1, 0.1], np.float32)
    a = plane(z=0.0)
    b = plane(z=0.1)
    m = mesh_metrics(b, a, threshold=0.05)
    assert m["mesh/fscore"] < 0.05
    assert m["mesh/accuracy"] == pytest.approx(0.1, abs=0.01)
    assert mesh_metrics(shifted, box(), threshold=0.05)["mesh/fscore"] < 0.2  # only near edges


def test_subset_prediction_has_full_precision_partial_recall() -> None:
    gt = plane(size=2.0)
    c = gt.vertices[gt.faces].mean(axis=1)
    half = submesh(gt, c[:, 0] < 0)  # left half of the plane
    m = mesh_metrics(half, gt, threshold=0.05)
    assert m["mesh/precision"] > 0.99  # every predicted point lies on the GT
    assert 0.4 < m["mesh/recall"] < 0.6  # half of the GT is missing
    assert m["mesh/accuracy"] < m["mesh/completeness"]


def test_empty_prediction_is_nan_free() -> None:
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3)))
    m = mesh_metrics(empty, box())
    assert m["mesh/fscore"] == 0 and m["mesh/precision"] == 0 and m["mesh/recall"] == 0
    assert math.isinf(m["mesh/accuracy"]) and math.isinf(m["mesh/chamfer"])
    assert not any(math.isnan(v) for v in m.values())


def test_sampling_is_deterministic() -> None:
    np.testing.assert_array_equal(sample_surface(box(), seed=3), sample_surface(box(), seed=3))


def test_sampling_ignores_the_order_of_faces_and_corners() -> None:
    """The same surface with its faces shuffled and each face's corners rotated (orientation
    kept) samples the same points: what a multi-threaded fusion's run-to-run order changes."""
    m = plane(n=4)
    rng = np.random.default_rng(0)
    faces = np.roll(m.faces[rng.permutation(len(m.faces))], 1, axis=1)
    shuffled = Mesh(m.vertices, faces)
    np.testing.assert_array_equal(sample_surface(m, seed=2), sample_surface(shuffled, seed=2))
    assert mesh_metrics(shuffled, box()) == mesh_metrics(m, box())
    # a different seed still draws different points
    assert not np.array_equal(sample_surface(m, seed=2), sample_surface(m, seed=5))


def camera_frame(depth_value: float, pose: np.ndarray | None = None) -> RGBDFrame:
    w, h = 64, 48
    k = Camera.from_fov(w, h, 50.0)
    depth = np.full((h, w), depth_value, np.float32)
    return RGBDFrame(
        np.zeros((h, w, 3), np.uint8), depth, Camera(k, w, h, np.eye(4) if pose is None else pose)
    )


def test_culling_removes_unseen_faces() -> None:
    # camera at the origin looking down +z; a wall at z = 2 (seen), one behind it at z = 3
    # (occluded) and one behind the camera at z = -2
    frame = camera_frame(2.0)
    front = plane(size=0.5, z=2.0)
    back = plane(size=0.5, z=3.0)
    behind = plane(size=0.5, z=-2.0)
    side = plane(size=0.5, z=2.0)
    side.vertices = side.vertices + np.array([5.0, 0.0, 0.0], np.float32)  # outside the image
    for m, kept in ((front, True), (back, False), (behind, False), (side, False)):
        out = cull_mesh_to_observed(m, [frame], tolerance=0.05)
        assert (len(out.faces) > 0.9 * len(subdivide_to_edge(m, 0.05).faces)) == kept
        assert kept or out.is_empty
    # a second frame that sees the far wall directly keeps it
    far = camera_frame(3.0)
    assert not cull_mesh_to_observed(back, [frame, far]).is_empty
    # invalid depth never counts as seen
    hole = camera_frame(0.0)
    assert not visible_points_mask(np.array([[0.0, 0.0, 2.0]]), [hole]).any()


def test_subdivision_keeps_the_surface() -> None:
    m = box()
    s = subdivide_to_edge(m, 0.2)
    assert len(s.faces) > len(m.faces)
    v = s.vertices[s.faces]
    assert np.linalg.norm(v[:, 0] - v[:, 1], axis=1).max() <= 0.2 + 1e-6
    from uniffield.eval.mesh_metrics import face_areas

    assert face_areas(s).sum() == pytest.approx(face_areas(m).sum(), rel=1e-6)
