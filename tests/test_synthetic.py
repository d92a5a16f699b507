"""Tests of the procedural synthetic data set (uniffield.data.synthetic)."""

from __future__ import annotations

import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uniffield.data.base import Scene
from uniffield.data.synthetic import CLASS_NAMES, ObjectInfo, SyntheticScene
from uniffield.data.synthetic.geometry import SceneSDF
from uniffield.data.synthetic.layout import generate_layout
from uniffield.data.synthetic.scene import SPLIT_OFFSETS
from uniffield.errors import ConfigError, InputError
from uniffield.types import RGBDFrame, VoxelGrid, validate_pose

W, H, N = 80, 60, 6
YAML = Path(__file__).resolve().parents[1] / "uniffield" / "conf" / "dataset" / "synthetic.yaml"


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    return SyntheticScene(split="test", scene=0, num_frames=N, width=W, height=H, cache=False)


@pytest.fixture(scope="module")
def frames(scene: SyntheticScene) -> list[RGBDFrame]:
    return [scene.get_frame(i) for i in range(len(scene))]


def backproject(f: RGBDFrame) -> tuple[np.ndarray, np.ndarray]:
    """World points ``(M, 3)`` of the valid depth pixels and their depths ``(M,)``."""
    k = f.camera.intrinsics
    v, u = np.nonzero(f.depth > 0)
    z = f.depth[v, u].astype(np.float64)
    pc = np.stack([(u - k[0, 2]) * z / k[0, 0], (v - k[1, 2]) * z / k[1, 1], z], 1)
    pose = f.camera.pose
    return pc @ pose[:3, :3].T + pose[:3, 3], z


def test_api_shapes(scene: SyntheticScene, frames: list[RGBDFrame]) -> None:
    assert isinstance(scene, Scene)
    assert scene.name == "synthetic-test-0000"
    assert len(scene) == N
    f = frames[0]
    assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (H, W) and f.depth.dtype == np.float32
    assert f.labels is not None and f.labels.dtype == np.int32
    assert f.instances is not None and f.instances.dtype == np.int32
    assert f.camera.width == W and f.camera.height == H
    with pytest.raises(InputError, match="out of range"):
        scene.get_frame(N)


def test_class_names(scene: SyntheticScene, frames: list[RGBDFrame]) -> None:
    assert len(CLASS_NAMES) >= 20 and len(set(CLASS_NAMES)) == len(CLASS_NAMES)
    assert scene.class_names() == CLASS_NAMES
    present = {o.class_name for o in scene.objects()}
    assert len(present) >= 8
    seen = set(np.unique(np.concatenate([f.labels.ravel() for f in frames])).tolist()) - {-1}
    assert len(seen) >= 4
    assert all(
        isinstance(o, ObjectInfo) and CLASS_NAMES[o.class_id] == o.class_name
        for o in scene.objects()
    )


def test_determinism_and_seeds(frames: list[RGBDFrame]) -> None:
    again = SyntheticScene(split="test", scene=0, num_frames=N, width=W, height=H, cache=False)
    for i in (0, N - 1):
        g = again.get_frame(i)
        assert np.array_equal(g.rgb, frames[i].rgb)
        assert np.array_equal(g.depth, frames[i].depth)
        assert np.array_equal(g.labels, frames[i].labels)
        assert np.array_equal(g.camera.pose, frames[i].camera.pose)
    other = SyntheticScene(split="test", scene=1, num_frames=N, width=W, height=H, cache=False)
    assert not np.array_equal(other.get_frame(0).depth, frames[0].depth)
    assert not np.array_equal(other.layout.room.polygon, again.layout.room.polygon)


def test_splits_disjoint() -> None:
    seeds = {
        s: {
            SyntheticScene(split=s, scene=i, num_frames=1, cache=False).seed
            for i in (0, 1, 999_999)
        }
        for s in SPLIT_OFFSETS
    }
    assert not (seeds["train"] & seeds["val"]) and not (seeds["val"] & seeds["test"])
    assert not (seeds["train"] & seeds["test"])
    with pytest.raises(ConfigError, match="scene"):
        SyntheticScene(scene=1_000_000, cache=False)


def test_room_shapes() -> None:
    shapes = {generate_layout(s).room.is_l_shaped for s in range(12)}
    assert shapes == {True, False}
    lay = generate_layout(0)
    names = {CLASS_NAMES[o.class_id] for o in lay.objects}
    assert {"door", "window"} <= names


def test_small_objects_on_supports() -> None:
    on_shelf = set()
    for seed in range(2_000_000, 2_000_004):
        lay = generate_layout(seed)
        sdf = SceneSDF(lay)
        by_id = {o.instance_id: o for o in lay.objects}
        supported = [o for o in lay.objects if o.support_instance >= 0]
        assert supported
        for o in supported:
            sup = by_id[o.support_instance]
            lo, hi = o.aabb()
            assert lo[2] > 0.05  # not on the floor
            # a point just below the object's bottom lies inside its support
            c = np.array([[(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] - 0.005]])
            parts_d = min(p.sdf(c)[0] for p, _ in sup.parts)
            assert parts_d < 0, (CLASS_NAMES[o.class_id], CLASS_NAMES[sup.class_id])
            assert sdf(c)[0] < 0
            if CLASS_NAMES[sup.class_id] == "shelf":
                on_shelf.add(CLASS_NAMES[o.class_id])
    assert len(on_shelf) >= 3


def test_no_interpenetration_with_walls() -> None:
    for seed in range(4):
        lay = generate_layout(seed)
        for o in lay.objects:
            if CLASS_NAMES[o.class_id] in ("door", "window", "picture", "radiator"):
                continue
            lo, hi = o.aabb()
            corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
            assert (lay.room.sdf_2d(corners) < -0.01).all(), CLASS_NAMES[o.class_id]
            assert lo[2] >= -1e-9 and hi[2] < lay.room.height, CLASS_NAMES[o.class_id]


def test_depth_matches_sdf(scene: SyntheticScene, frames: list[RGBDFrame]) -> None:
    for f in frames:
        pts, _ = backproject(f)
        assert len(pts) > 0.95 * W * H
        assert np.abs(scene.sdf(pts)).max() < 0.01


def test_sdf_signs(scene: SyntheticScene) -> None:
    centres = scene.poses[:, :3, 3]
    assert (scene.sdf(centres) > 0.1).all()
    poly = scene.layout.room.polygon
    a, b = poly[0], poly[1]
    mid = (a + b) / 2
    inward = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
    behind = np.array([[*(mid - 0.05 * inward), 1.2]])
    assert scene.sdf(behind)[0] < 0
    assert scene.sdf(np.array([[*(mid + 0.02 * inward), -0.03]]))[0] < 0  # under the floor
    tops = [o for o in scene.objects() if o.class_name in ("table", "desk", "cabinet")]
    assert tops
    o = tops[0]
    p = np.array(
        [
            [
                (o.bbox_min[0] + o.bbox_max[0]) / 2,
                (o.bbox_min[1] + o.bbox_max[1]) / 2,
                o.bbox_max[2] - 0.01,
            ]
        ]
    )
    if o.class_name == "cabinet":
        p[0, 2] -= 0.05
    assert scene.sdf(p)[0] < 0
    lo, hi = scene.bounds()
    assert (centres > lo).all() and (centres < hi).all()


def test_gt_tsdf(scene: SyntheticScene, frames: list[RGBDFrame]) -> None:
    lo, hi = scene.bounds()
    grid = VoxelGrid.from_bounds(lo, hi, 0.1)
    trunc = 0.3
    t = scene.gt_tsdf(grid, trunc)
    assert t.shape == grid.dims and t.dtype == np.float32
    assert t.min() >= -1 and t.max() <= 1 and t.min() == -1 and t.max() > 0.9
    centres = grid.voxel_centers().reshape(-1, 3)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(centres), 500, replace=False)
    ref = np.clip(scene.sdf(centres[pick]) / trunc, -1, 1)
    assert np.allclose(t.reshape(-1)[pick], ref, atol=1e-5)
    pts, _ = backproject(frames[0])
    ijk = np.clip(np.round(grid.world_to_index(pts)).astype(int), 0, np.array(grid.dims) - 1)
    near = np.abs(t[ijk[:, 0], ijk[:, 1], ijk[:, 2]]) * trunc
    assert near.max() <= 0.1 * np.sqrt(3) / 2 + 0.01


def test_labels_match_mesh(scene: SyntheticScene, frames: list[RGBDFrame]) -> None:
    import open3d as o3d

    mesh = scene.gt_mesh()
    assert not mesh.is_empty and mesh.face_labels is not None and mesh.vertex_colors is not None
    assert mesh.vertex_colors.min() >= 0 and mesh.vertex_colors.max() <= 1
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    for f in frames[:3]:
        k = f.camera.intrinsics
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
        d = d.reshape(-1, 3) @ f.camera.pose[:3, :3].T
        rays = np.concatenate([np.broadcast_to(f.camera.pose[:3, 3], d.shape), d], 1)
        out = rc.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        pid = out["primitive_ids"].numpy().astype(np.int64)
        ok = pid < len(mesh.faces)
        lab = np.full(W * H, -1)
        lab[ok] = mesh.face_labels[pid[ok]]
        assert np.mean(lab == f.labels.ravel()) > 0.99
        assert np.allclose(out["t_hit"].numpy()[ok], f.depth.ravel()[ok], atol=1e-4)


def test_noise(scene: SyntheticScene, frames: list[RGBDFrame]) -> None:
    assert scene.noise is False
    noisy = SyntheticScene(
        split="test", scene=0, num_frames=N, width=W, height=H, noise=True, cache=False
    )
    again = SyntheticScene(
        split="test", scene=0, num_frames=N, width=W, height=H, noise=True, cache=False
    )
    errs, zs = [], []
    for i in range(N):
        clean, nf = frames[i].depth, noisy.get_frame(i).depth
        assert np.array_equal(nf, again.get_frame(i).depth)
        assert not np.array_equal(nf, clean)
        both = (clean > 0) & (nf > 0)
        missing = (clean > 0) & (nf == 0)
        assert missing.mean() > 0.003
        errs.append((nf - clean)[both])
        zs.append(clean[both])
        assert np.array_equal(noisy.get_frame(i).rgb, frames[i].rgb)
    e, z = np.concatenate(errs), np.concatenate(zs)
    near, far = e[z < 1.5], e[z > 2.5]
    assert len(near) > 50 and len(far) > 50
    assert far.std() > 1.5 * near.std()
    assert np.abs(e).max() < 0.5


def test_cache_roundtrip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    kw = dict(split="val", scene=2, num_frames=3, width=W, height=H, root=tmp_path)
    s1 = SyntheticScene(**kw)
    first = [s1.get_frame(i) for i in range(3)]
    assert s1.cache_dir is not None and (s1.cache_dir / "spec.json").exists()
    assert s1.cache_dir.parent == tmp_path / "synthetic"
    files = sorted(p.name for p in s1.cache_dir.iterdir())
    assert files == ["frame_00000.npz", "frame_00001.npz", "frame_00002.npz", "spec.json"]
    s2 = SyntheticScene(**kw)

    def boom(index: int) -> None:
        raise AssertionError("should have been loaded from the cache")

    monkeypatch.setattr(s2, "render_frame", boom)
    for i, f in enumerate(first):
        g = s2.get_frame(i)
        for name in ("rgb", "depth", "labels", "instances"):
            assert np.array_equal(getattr(g, name), getattr(f, name))
        assert np.array_equal(g.camera.pose, f.camera.pose)
    monkeypatch.undo()
    # a missing or truncated frame (an interrupted earlier run) is rendered again
    (s1.cache_dir / "frame_00001.npz").unlink()
    data = (s1.cache_dir / "frame_00002.npz").read_bytes()
    (s1.cache_dir / "frame_00002.npz").write_bytes(data[: len(data) // 2])
    s3 = SyntheticScene(**kw)
    assert s3.render_all() == 1
    assert np.array_equal(s3.get_frame(1).depth, first[1].depth)
    assert np.array_equal(s3.get_frame(2).rgb, first[2].rgb)
    assert not list(s1.cache_dir.glob("*.tmp")) and not list(s1.cache_dir.glob(".*"))
    # other parameters, other cache folder
    s4 = SyntheticScene(**{**kw, "width": 40, "height": 30})
    assert s4.cache_dir != s1.cache_dir


def test_poses(scene: SyntheticScene, frames: list[RGBDFrame]) -> None:
    long = SyntheticScene(split="train", scene=5, num_frames=40, width=W, height=H, cache=False)
    for s in (scene, long):
        assert s.poses.shape == (len(s), 4, 4)
        for p in s.poses:
            validate_pose(p)
        c = s.poses[:, :3, 3]
        assert (c[:, 2] >= 1.3 - 1e-9).all() and (c[:, 2] <= 1.7 + 1e-9).all()
        assert s.layout.room.contains_2d(c[:, :2], margin=0.3).all()
        assert (s.sdf(c) > 0.1).all()
        step = np.linalg.norm(np.diff(c, axis=0), axis=1)
        assert step.max() < 5 * np.median(step) + 1e-6  # smooth, no jumps
        fwd = s.poses[:, :3, 2]
        assert (fwd[:, 2] < 0).all()  # looking slightly down
    assert np.unique(np.round(long.poses[:, :3, 2], 2), axis=0).shape[0] > 20  # looks around


def test_intrinsics_defaults() -> None:
    s = SyntheticScene(num_frames=1, cache=False)
    assert s.intrinsics[0, 0] == 577.0 and s.intrinsics[0, 2] == 320 and s.intrinsics[1, 2] == 240
    s = SyntheticScene(num_frames=1, width=320, height=240, cache=False)
    assert s.intrinsics[0, 0] == pytest.approx(288.5) and s.intrinsics[1, 1] == pytest.approx(288.5)
    s = SyntheticScene(num_frames=1, width=320, height=240, fx=300.0, cache=False)
    assert s.intrinsics[1, 1] == 300.0


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"split": "bogus"}, "split"),
        ({"scene": -1}, "scene"),
        ({"num_frames": 0}, "num_frames"),
        ({"width": 0}, "width"),
        ({"height": -2}, "height"),
        ({"fx": 0.0}, "fx"),
        ({"noise": "yes"}, "noise"),
        ({"depth_max": -1}, "depth_max"),
    ],
)
def test_bad_arguments(kwargs: dict, key: str) -> None:
    with pytest.raises((ConfigError, InputError), match=key):
        SyntheticScene(cache=False, **kwargs)


def test_yaml_matches_constructor() -> None:
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.load(YAML))
    assert isinstance(cfg, dict) and cfg.pop("name") == "synthetic"
    params = inspect.signature(SyntheticScene.__init__).parameters
    ctor = {k: p.default for k, p in params.items() if k not in ("self", "ignored")}
    assert cfg == ctor
    SyntheticScene(**{**cfg, "num_frames": 1, "cache": False, "name": "synthetic"})


def test_import_is_lazy() -> None:
    code = "import sys, uniffield.data.synthetic; assert 'open3d' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
