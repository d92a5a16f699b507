"""TSDF + colour fusion, marching cubes, and the comparison with Open3D.

The backend tests run on every volume backend (``make``: dense and sparse, parametrised); the
sparse backend's own tests (hash, growth, budget, equality with dense) are in
``tests/test_backends.py``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from uniffield.backends.dense import DenseBackend
from uniffield.backends.sparse import SparseBackend
from uniffield.errors import InputError
from uniffield.eval.mesh_metrics import cull_mesh_to_observed, mesh_metrics
from uniffield.fusion.open3d_reference import fuse_open3d
from uniffield.geometry.mesh import extract_mesh, read_mesh, write_ply
from uniffield.geometry.projection import estimate_bounds
from uniffield.types import Camera, Mesh, RGBDFrame, VoxelGrid

from .conftest import SEVENSCENES, needs_7scenes

W, H, F = 160, 120, 120.0


# ------------------------------------------------------------------ synthetic scene helpers
def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def scene_mesh() -> Mesh:
    """A 3 x 3 m floor (z = 0) with a 0.6 m box on it."""
    import open3d as o3d

    floor = o3d.geometry.TriangleMesh.create_box(3.0, 3.0, 0.01).translate((-1.5, -1.5, -0.01))
    box = o3d.geometry.TriangleMesh.create_box(0.6, 0.6, 0.6).translate((-0.3, -0.3, 0.0))
    return Mesh.from_open3d(floor + box)


def render(mesh: Mesh, pose: np.ndarray, rgb=(200, 100, 50), frame_id: str = "") -> RGBDFrame:
    """Ray-cast depth (metres along the optical axis) of ``mesh`` from a pinhole camera."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh.to_open3d()))
    k = Camera.from_fov(W, H, F)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dirs_cam = np.stack([(u - k[0, 2]) / F, (v - k[1, 2]) / F, np.ones_like(u, float)], -1)
    dirs = dirs_cam @ pose[:3, :3].T  # unit z in the camera: t_hit is the depth
    rays = np.concatenate([np.broadcast_to(pose[:3, 3], dirs.shape), dirs], -1)
    t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
    color = np.empty((H, W, 3), np.uint8)
    color[:] = rgb
    return RGBDFrame(color, depth, Camera(k, W, H, pose), frame_id=frame_id)


def scene_frames(n: int = 8) -> list[RGBDFrame]:
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = np.array([1.8 * math.cos(a), 1.8 * math.sin(a), 1.2])
        out.append(render(scene_mesh(), look_at(eye, np.array([0.0, 0.0, 0.2])), frame_id=str(i)))
    return out


@pytest.fixture(scope="module")
def frames() -> list[RGBDFrame]:
    return scene_frames()


@pytest.fixture(scope="module")
def grid() -> VoxelGrid:
    return VoxelGrid.from_bounds((-1.5, -1.5, -0.3), (1.5, 1.5, 0.9), 0.03)


#: The volume backends every backend test runs on.
BACKENDS = {"dense": DenseBackend, "sparse": SparseBackend}


@pytest.fixture(scope="module", params=sorted(BACKENDS))
def make(request):
    """A backend class of the parametrised suite."""
    return BACKENDS[request.param]


@pytest.fixture(scope="module")
def fused(make, frames, grid):
    b = make(grid, truncation=3.0)
    for f in frames:
        b.integrate(f)
    return b


# ------------------------------------------------------------------ TSDF
def test_sign_convention_and_unobserved(make) -> None:
    """Frontal wall at 1 m: + in front, - just behind, weight 0 far behind and outside."""
    vs = 0.02
    grid = VoxelGrid((-1.0, -1.0, 0.0 - vs / 2), vs, (100, 100, 100))  # z centres at k * vs
    pose = np.eye(4)
    depth = np.full((H, W), 1.0, np.float32)
    frame = RGBDFrame(
        np.zeros((H, W, 3), np.uint8), depth, Camera(Camera.from_fov(W, H, F), W, H, pose)
    )
    for culling in (True, False) if make is DenseBackend else (True,):
        b = make(grid, truncation=3.0, **({} if make is SparseBackend else {"culling": culling}))
        b.integrate(frame)
        t, w = b.tsdf(), b.weight()
        i = j = 50  # voxel centre x = y = 0.01, on the optical axis
        k = lambda z: round(z / vs)  # noqa: E731
        assert w[i, j, k(1.0)] == 1 and abs(float(t[i, j, k(1.0)])) < 1e-5
        assert float(t[i, j, k(0.96)]) == pytest.approx(0.04 / 0.06, abs=1e-4)
        assert float(t[i, j, k(1.04)]) == pytest.approx(-0.04 / 0.06, abs=1e-4)
        assert float(t[i, j, k(0.9)]) == 1.0 and w[i, j, k(0.9)] == 1  # truncated free space
        assert w[i, j, k(1.1)] == 0 and w[i, j, k(1.5)] == 0  # occluded: unobserved
        assert w[0, 0, k(0.3)] == 0  # outside the frustum
        assert float(t.min()) >= -1.0 and float(t.max()) <= 1.0
    # far in front of the surface only the reference path marks free space
    assert b.weight()[i, j, k(0.5)] == (1 if make is DenseBackend else 0)


def test_fast_path_equals_reference(frames, grid) -> None:
    fast = DenseBackend(grid, culling=True)
    ref = DenseBackend(grid, culling=False)
    for f in frames[:4]:
        fast.integrate(f)
        ref.integrate(f)
    wf, wr = fast.weight(), ref.weight()
    assert not bool(((wf > 0) & (wr == 0)).any()), "fast path updated a voxel the reference skips"
    band = (wr > 0) & (ref.tsdf().abs() < 1)
    assert bool((wf[band] == wr[band]).all()), "fast path missed voxels of the truncation band"
    same = (wf > 0) & (wf == wr)  # voxels updated by both in the same frames
    # identical arithmetic on the same inputs: exact up to float32 rounding
    torch.testing.assert_close(fast.tsdf()[same], ref.tsdf()[same], atol=1e-6, rtol=0)
    torch.testing.assert_close(fast.color()[:, same], ref.color()[:, same], atol=1e-6, rtol=0)


def test_fscore_against_known_geometry(fused, frames) -> None:
    pred = fused.extract_mesh()
    gt = cull_mesh_to_observed(scene_mesh(), frames, tolerance=0.05)
    m = mesh_metrics(pred, gt, threshold=0.05)
    assert m["mesh/fscore"] >= 0.95, m
    assert m["mesh/accuracy"] < 0.02, m


def test_constant_colour_recovered(fused) -> None:
    seen = fused.weight() > 0
    c = fused.color()[:, seen]
    expect = torch.tensor([200, 100, 50], dtype=torch.float32)[:, None] / 255
    torch.testing.assert_close(c, expect.expand_as(c), atol=1e-5, rtol=0)
    mesh = fused.extract_mesh()
    assert mesh.vertex_colors is not None
    np.testing.assert_allclose(
        mesh.vertex_colors, np.broadcast_to(expect.T.numpy(), mesh.vertex_colors.shape), atol=1e-5
    )


def test_colour_at_other_resolution(make, grid) -> None:
    """A 2x colour image (registered, intrinsics scaled) gives the same colours."""
    f = scene_frames(2)[0]
    rgb = np.zeros((2 * H, 2 * W, 3), np.uint8)
    rgb[:, :W] = (255, 0, 0)  # left half red, right half blue
    rgb[:, W:] = (0, 0, 255)
    small = np.zeros((H, W, 3), np.uint8)
    small[:, : W // 2] = (255, 0, 0)
    small[:, W // 2 :] = (0, 0, 255)
    a, b = make(grid), make(grid)
    a.integrate(RGBDFrame(rgb, f.depth, f.camera, "big"))
    b.integrate(RGBDFrame(small, f.depth, f.camera, "small"))
    seen = a.weight() > 0
    agree = (a.color()[:, seen] - b.color()[:, seen]).abs().amax(0) < 1e-6
    assert float(agree.float().mean()) > 0.99  # only voxels at the colour edge may differ


def test_bad_frame_does_not_change_volume(make, frames, grid) -> None:
    b = make(grid)
    b.integrate(frames[0])
    before = {k: v.clone() for k, v in b.state_dict().items()}
    bad_depth = render(scene_mesh(), frames[1].camera.pose, frame_id="bad-depth")
    bad_depth.depth = np.zeros((H + 1, W), np.float32)  # mutated after construction
    bad_rgb = render(scene_mesh(), frames[1].camera.pose, frame_id="bad-rgb")
    bad_rgb.rgb = np.zeros((H, W, 3), np.float32)
    neg = render(scene_mesh(), frames[1].camera.pose, frame_id="negative")
    neg.depth = neg.depth.copy()
    neg.depth[5, 5] = -1.0
    for bad, name in ((bad_depth, "bad-depth"), (bad_rgb, "bad-rgb"), (neg, "negative")):
        with pytest.raises(InputError, match=name):
            b.integrate(bad)
    with pytest.raises(InputError):
        b.integrate("not a frame")  # type: ignore[arg-type]
    after = b.state_dict()
    assert b.frames_integrated == 1
    for k, v in before.items():
        assert torch.equal(v, after[k]), k


def test_max_weight_and_state_dict(make, frames, grid) -> None:
    b = make(grid, max_weight=2.0)
    for f in [frames[0]] * 3:
        b.integrate(f)
    assert float(b.weight().max()) == 2.0
    c = make(grid, max_weight=2.0)
    c.load_state_dict(b.state_dict())
    assert c.frames_integrated == 3
    assert torch.equal(c.tsdf(), b.tsdf()) and torch.equal(c.color(), b.color())
    with pytest.raises(InputError, match="grid"):
        make(VoxelGrid((0, 0, 0), 0.03, (8, 8, 8))).load_state_dict(b.state_dict())


def test_named_volumes(make, grid) -> None:
    b = make(grid)
    v = b.add_volume("feat_mean", 4)
    assert b.volume("feat_mean").shape == (4, *grid.dims) and b.has_volume("feat_mean")
    assert set(b.volume_names) >= {"tsdf", "weight", "color", "feat_mean"}
    with pytest.raises(InputError, match="exists"):
        b.add_volume("feat_mean", 4)
    with pytest.raises(InputError, match="available"):
        b.volume("nope")
    if make is DenseBackend:
        assert v.shape == (4, *grid.dims)
        assert b.memory_bytes() == (1 + 1 + 3 + 4) * grid.num_voxels * 4
    else:  # the pools' segments, nothing per voxel of the grid
        assert v.shape == (4, *grid.dims) and b.num_blocks == b.capacity == 0
        assert b.memory_bytes() == 0
        b.integrate(scene_frames(1)[0])
        assert b.memory_bytes() == (1 + 1 + 3 + 4) * b.capacity * 512 * 4 + 16 * b.num_blocks


# ------------------------------------------------------------------ marching cubes
def sphere_volume(n: int = 32, r: float = 0.3) -> tuple[VoxelGrid, torch.Tensor]:
    grid = VoxelGrid((-0.5, -0.5, -0.5), 1.0 / n, (n, n, n))
    c = torch.from_numpy(grid.voxel_centers()).float()
    return grid, ((c.norm(dim=-1) - r) / 0.1).clamp(-1, 1)


def test_mesh_orientation_and_coordinates() -> None:
    grid, t = sphere_volume()
    mesh = extract_mesh(t, torch.ones_like(t), grid)
    v = mesh.vertices.astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 0.3, atol=0.01)
    a, b, c = (v[mesh.faces[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    outward = np.einsum("ij,ij->i", normals, (a + b + c) / 3)
    assert (outward > 0).mean() > 0.99  # counter-clockwise seen from free space


def test_mesh_masks_unobserved() -> None:
    grid, t = sphere_volume()
    w = torch.ones_like(t)
    w[: grid.dims[0] // 2] = 0  # x < 0 unobserved
    mesh = extract_mesh(t, w, grid)
    assert not mesh.is_empty
    assert mesh.vertices[:, 0].min() > -grid.voxel_size
    empty = extract_mesh(t, torch.zeros_like(t), grid)
    assert empty.is_empty
    flat = extract_mesh(torch.ones_like(t), torch.ones_like(t), grid)
    assert flat.is_empty


def test_ply_roundtrip(tmp_path, fused) -> None:
    mesh = fused.extract_mesh()
    p = write_ply(mesh, tmp_path / "sub" / "mesh.ply")
    back = read_mesh(p)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    assert back.vertex_colors is not None
    np.testing.assert_allclose(back.vertex_colors, mesh.vertex_colors, atol=1 / 255 + 1e-6)
    assert list(tmp_path.joinpath("sub").iterdir()) == [p]  # no temporary left behind


# ------------------------------------------------------------------ 7-Scenes vs Open3D
@pytest.mark.data
@needs_7scenes
def test_sevenscenes_matches_open3d(make) -> None:
    from uniffield.data.sevenscenes import SevenScenes

    scene = SevenScenes(SEVENSCENES, stride=5, max_frames=40)
    frames = list(scene)
    vs, depth_max = 0.04, 5.0
    lo, hi = estimate_bounds(frames, percentile=1.0, margin=0.3)
    # voxel centres on multiples of vs, like Open3D's
    origin = np.floor(lo / vs) * vs - vs / 2
    dims = np.ceil((hi - origin) / vs).astype(int)
    grid = VoxelGrid(tuple(origin), vs, tuple(dims))
    ours = make(grid, truncation=3.0, depth_max=depth_max)
    for f in frames:
        ours.integrate(f)
    pred = ours.extract_mesh()
    ref = fuse_open3d(frames, vs, 3.0, depth_max)
    m = mesh_metrics(pred, ref, threshold=0.05)
    assert m["mesh/fscore"] >= 0.90, m
