"""Core types: validation of poses, intrinsics and frames; voxel grid geometry (property tests)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from uniffield.errors import InputError
from uniffield.types import Camera, Mesh, RGBDFrame, VoxelGrid, validate_pose

K = Camera.from_fov(64, 48, 50.0)


def _pose(seed: int) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    p[:3, 3] = np.random.default_rng(seed).normal(size=3)
    return p


@given(st.integers(0, 10_000))
def test_random_rigid_poses_are_accepted_and_inverted(seed: int) -> None:
    cam = Camera(K, 64, 48, _pose(seed))
    np.testing.assert_allclose(cam.world_to_camera @ cam.pose, np.eye(4), atol=1e-9)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda p: p.__setitem__((0, 0), np.nan), "NaN or inf"),
        (lambda p: p.__setitem__((1, 3), np.inf), "NaN or inf"),
        (lambda p: p.__setitem__((slice(0, 3), slice(0, 3)), 2 * p[:3, :3]), "without scale"),
        (lambda p: p.__setitem__((0, 1), p[0, 1] + 0.3), "not a rotation"),
        (lambda p: p.__setitem__((slice(0, 3), 0), -p[:3, 0]), "det = -1"),
        (lambda p: p.__setitem__((3, 0), 1.0), "last row"),
    ],
)
def test_non_rigid_poses_are_refused(change, message: str) -> None:
    p = _pose(1)
    change(p)
    with pytest.raises(InputError, match=message):
        validate_pose(p, "pose")


def test_pose_of_wrong_shape() -> None:
    with pytest.raises(InputError, match=r"expected a 4x4 matrix, got shape \(3, 4\)"):
        validate_pose(np.eye(4)[:3])


def test_principal_point_outside_image_refused() -> None:
    k = K.copy()
    k[0, 2] = 500.0
    with pytest.raises(InputError, match="principal point .* outside the 64x48 image"):
        Camera(k, 64, 48)


def test_frame_validation_names_the_frame() -> None:
    cam = Camera(K, 64, 48)
    rgb = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(InputError, match="frame 'f7': depth is 32x48 but the camera is 64x48"):
        RGBDFrame(rgb, np.zeros((48, 32), np.float32), cam, "f7")
    with pytest.raises(InputError, match="depth must be float metres, got uint16"):
        RGBDFrame(rgb, np.zeros((48, 64), np.uint16), cam, "f7")
    with pytest.raises(InputError, match="rgb must be uint8"):
        RGBDFrame(rgb.astype(np.float32), np.zeros((48, 64), np.float32), cam, "f7")


def test_color_camera_scales_with_resolution() -> None:
    cam = Camera(K, 64, 48)
    f = RGBDFrame(np.zeros((96, 128, 3), np.uint8), np.ones((48, 64), np.float32), cam)
    assert f.color_camera.fx == pytest.approx(2 * cam.fx)
    # pixel centres: the low-res pixel u covers high-res pixels 2u and 2u + 1
    assert f.color_camera.cx == pytest.approx(2 * cam.cx + 0.5)
    point = np.array([0.3, -0.2, 2.0])  # camera frame
    lo = cam.intrinsics @ point
    hi = f.color_camera.intrinsics @ point
    np.testing.assert_allclose(hi[:2] / hi[2], (lo[:2] / lo[2] + 0.5) * 2 - 0.5, atol=1e-9)
    # the image box maps onto the image box
    small = cam.scaled(16, 12)
    np.testing.assert_allclose(small.scaled(64, 48).intrinsics, cam.intrinsics, atol=1e-12)


@settings(max_examples=200)
@given(
    lo=st.tuples(*[st.floats(-10, 10)] * 3),
    size=st.tuples(*[st.floats(0.05, 5)] * 3),
    vs=st.floats(0.01, 0.5),
    mult=st.sampled_from([1, 4, 8]),
    align=st.booleans(),
)
def test_grid_from_bounds_covers_the_box(lo, size, vs, mult, align) -> None:
    lower = np.array(lo)
    upper = lower + np.array(size)
    g = VoxelGrid.from_bounds(lower, upper, vs, multiple_of=mult, align=align)
    assert np.all(g.lower <= lower + 1e-9) and np.all(g.upper >= upper - 1e-9)
    assert all(d % mult == 0 for d in g.dims)
    assert np.all(np.array(g.dims) * vs < np.array(size) + (2 * mult + 1) * vs)
    if align:  # voxel centres on integer multiples of the voxel size
        c = (g.lower + 0.5 * vs) / vs
        np.testing.assert_allclose(c, np.round(c), atol=1e-6)
    # voxel centres map to integer indices
    centres = g.lower + (np.array([[0, 0, 0], [1, 2, 3]]) + 0.5) * vs
    np.testing.assert_allclose(g.world_to_index(centres), [[0, 0, 0], [1, 2, 3]], atol=1e-6)


def test_grid_rejects_bad_values() -> None:
    with pytest.raises(InputError, match="voxel_size"):
        VoxelGrid((0, 0, 0), -1.0, (2, 2, 2))
    with pytest.raises(InputError, match="dims"):
        VoxelGrid((0, 0, 0), 0.1, (2, 0, 2))
    with pytest.raises(InputError, match="origin"):
        VoxelGrid((0, np.nan, 0), 0.1, (2, 2, 2))
    g = VoxelGrid((0, 0, 0), 0.1, (2, 3, 4))
    assert g.voxel_centers().shape == (2, 3, 4, 3)
    np.testing.assert_allclose(g.voxel_centers()[1, 2, 3], [0.15, 0.25, 0.35])
    assert VoxelGrid.from_dict(g.to_dict()) == g


def test_mesh_checks_indices() -> None:
    with pytest.raises(InputError, match="out of range"):
        Mesh(np.zeros((3, 3)), [[0, 1, 3]])
