"""Tests of the multi-room building floor (uniffield.data.synthetic.floor, issue #15)."""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import ndimage

from uniffield.data.base import Scene
from uniffield.data.synthetic.floor import (
    DOOR_HEIGHT,
    DOOR_WIDTH,
    MIN_ROOM_SIDE,
    FloorPlan,
    SyntheticFloor,
    generate_plan,
)
from uniffield.errors import ConfigError, InputError
from uniffield.types import RGBDFrame

W, H = 80, 60
#: A small floor (6 rooms of about 5 x 5 m) for the tests that build the mesh and render.
SMALL: dict[str, Any] = {"rooms": 6, "size": (15.0, 10.0), "num_frames": 8, "width": W, "height": H}
YAML = Path(__file__).resolve().parents[1] / "uniffield/conf/dataset/synthetic_floor.yaml"


@pytest.fixture(scope="module")
def default() -> SyntheticFloor:
    """The default floor (30 x 20 m, 6 rooms, 600 frames); nothing is rendered from it."""
    return SyntheticFloor(seed=0)


@pytest.fixture(scope="module")
def small() -> SyntheticFloor:
    return SyntheticFloor(seed=3, **SMALL)


@pytest.fixture(scope="module")
def frames(small: SyntheticFloor) -> list[RGBDFrame]:
    return [small.get_frame(i) for i in (0, 3, 7)]


def backproject(f: RGBDFrame) -> np.ndarray:
    """World points ``(M, 3)`` of the valid depth pixels."""
    k = f.camera.intrinsics
    v, u = np.nonzero(f.depth > 0)
    z = f.depth[v, u].astype(np.float64)
    pc = np.stack([(u - k[0, 2]) * z / k[0, 0], (v - k[1, 2]) * z / k[1, 1], z], 1)
    pose = f.camera.pose
    return pc @ pose[:3, :3].T + pose[:3, 3]


def raycasting_scene(scene: SyntheticFloor) -> Any:
    """An Open3D ray-casting scene of the floor's gt mesh."""
    import open3d as o3d

    mesh = scene.gt_mesh()
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(mesh.faces.astype(np.uint32)),
    )
    return rc


def test_plan_rooms_size_and_doors(default: SyntheticFloor) -> None:
    plan = default.plan
    assert isinstance(default, Scene)
    assert default.name == "synthetic-floor-0000" and len(default) == 600
    assert len(plan.rooms) >= 6
    lo, hi = default.bounds()
    np.testing.assert_allclose(lo, [-0.05, -0.05, -0.05])
    np.testing.assert_allclose(hi, [30.05, 20.05, 2.75])
    area = 0.0
    for r in plan.rooms:
        x0, y0, x1, y1 = r.rect
        assert x1 - x0 >= MIN_ROOM_SIDE and y1 - y0 >= MIN_ROOM_SIDE
        assert 0.0 <= x0 < x1 <= 30.0 and 0.0 <= y0 < y1 <= 20.0
        area += (x1 - x0) * (y1 - y0)
    assert 0.97 * 600 < area < 600  # the rooms tile the floor but for the interior walls
    assert len(plan.doors) >= len(plan.rooms) - 1
    for d in plan.doors:
        assert d.width == pytest.approx(DOOR_WIDTH) and d.height == pytest.approx(DOOR_HEIGHT)
    assert plan.reachable() == set(range(len(plan.rooms)))
    assert sorted(plan.order) == list(range(len(plan.rooms)))


def test_every_room_reachable_by_flood_fill(default: SyntheticFloor) -> None:
    """A 4-connected flood fill of the free floor (walls rasterised at 5 cm, door openings
    open) reaches every room from the first; with the doors walled up it reaches none."""
    plan = default.plan
    centres = np.array([r.center for r in plan.rooms])

    def labels_at_centres(p: FloorPlan) -> np.ndarray:
        free, origin = p.free_mask(0.05)
        lab, _ = ndimage.label(free)
        ij = np.floor((centres - origin) / 0.05).astype(int)
        return lab[ij[:, 0], ij[:, 1]]

    lab = labels_at_centres(plan)
    assert (lab > 0).all() and (lab == lab[0]).all()
    closed = dataclasses.replace(plan, walls=[dataclasses.replace(w, gaps=()) for w in plan.walls])
    assert len(set(labels_at_centres(closed).tolist())) == len(plan.rooms)


def test_path_visits_every_room_through_doors(default: SyntheticFloor) -> None:
    plan, poses = default.plan, default.poses
    pos = poses[:, :3, 3]
    assert poses.shape == (600, 4, 4)
    rooms = plan.room_of(pos[:, :2])
    assert set(rooms[rooms >= 0].tolist()) == set(range(len(plan.rooms)))
    # the room changes only between rooms that a door joins, and the crossing is at that door
    seq = rooms[rooms >= 0]
    doors = {frozenset(d.rooms): d for d in plan.doors}
    for a, b in zip(seq[:-1], seq[1:]):
        if a != b:
            assert frozenset((a, b)) in doors
    dense = default.path.xy
    for i in np.nonzero(np.diff(plan.room_of(dense)) != 0)[0]:
        near = min(np.linalg.norm(dense[i] - np.asarray(d.center)) for d in plan.doors)
        assert near < 0.2
    # never closer than 0.2 m to a wall; steps of 5-15 cm; hand-held height, looking around
    assert plan.wall_distance(pos[:, :2]).min() >= 0.2
    assert plan.wall_distance(dense).min() >= 0.2
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert step.max() < 0.15 and 0.05 < np.median(step) < 0.12
    assert pos[:, 2].min() > 1.3 and pos[:, 2].max() < 1.5
    fwd = poses[:, :3, 2]
    assert (fwd[:, 2] < 0).all() and (fwd[:, 2] > -0.35).all()  # slight pitch down
    yaw = np.arctan2(fwd[:, 1], fwd[:, 0])
    tang = np.gradient(pos[:, :2], axis=0)
    off = np.angle(np.exp(1j * (yaw - np.arctan2(tang[:, 1], tang[:, 0]))))
    assert off.std() > 0.2 and np.abs(off).max() < 1.2  # sweeps, never looks back
    cos = (np.einsum("nij,nij->n", poses[:-1, :3, :3], poses[1:, :3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 15.0  # frames overlap


def test_frames_match_the_gt_mesh(small: SyntheticFloor, frames: list[RGBDFrame]) -> None:
    import open3d as o3d

    rc = raycasting_scene(small)
    for f, i in zip(frames, (0, 3, 7)):
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
        assert f.depth.shape == (H, W) and f.depth.dtype == np.float32
        assert f.labels is not None and f.instances is not None
        np.testing.assert_array_equal(f.camera.pose, small.poses[i])
        assert f.camera.fx == pytest.approx(577.0 * W / 640)
        valid = f.depth > 0
        assert valid.mean() > 0.9 and np.isfinite(f.depth).all()
        assert f.depth[valid].max() <= small.depth_max
        pts = backproject(f).astype(np.float32)
        dist = rc.compute_distance(o3d.core.Tensor(pts)).numpy()
        assert dist.max() < 0.01
        assert np.abs(small.sdf(pts)).max() < 0.01  # the analytic SDF agrees: no holes
    # ray casting the gt mesh directly gives the same depth
    f = frames[1]
    k, pose = f.camera.intrinsics, f.camera.pose
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    rays = np.concatenate([np.broadcast_to(pose[:3, 3], d.shape), d @ pose[:3, :3].T], -1)
    t = rc.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6).astype(np.float32)))["t_hit"].numpy()
    t = np.where(t <= small.depth_max, t, 0.0).reshape(H, W)
    np.testing.assert_allclose(f.depth, t, atol=1e-4)


def test_camera_keeps_clear_of_all_geometry(small: SyntheticFloor) -> None:
    import open3d as o3d

    rc = raycasting_scene(small)
    cams = small.path.poses(400)[:, :3, 3].astype(np.float32)
    assert rc.compute_distance(o3d.core.Tensor(cams)).numpy().min() >= 0.2
    assert small.objects() and {o.class_name for o in small.objects()} >= {"window", "picture"}
    mesh = small.gt_mesh()
    names = small.class_names()
    assert mesh.face_labels is not None
    assert {names[c] for c in np.unique(mesh.face_labels)} >= {"wall", "floor", "ceiling"}


def test_deterministic(small: SyntheticFloor, frames: list[RGBDFrame]) -> None:
    again = SyntheticFloor(seed=3, **SMALL)
    np.testing.assert_array_equal(again.poses, small.poses)
    a, b = small.gt_mesh(), again.gt_mesh()
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.face_labels, b.face_labels)
    f = again.get_frame(3)
    np.testing.assert_array_equal(f.rgb, frames[1].rgb)
    np.testing.assert_array_equal(f.depth, frames[1].depth)
    np.testing.assert_array_equal(f.labels, frames[1].labels)
    other = generate_plan(4, 6, (15.0, 10.0))
    assert [r.rect for r in other.rooms] != [r.rect for r in small.plan.rooms]


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"rooms": 1}, "dataset.rooms"),
        ({"rooms": "six"}, "dataset.rooms"),
        ({"rooms": 6, "size": (9.0, 6.0)}, "dataset.size"),
        ({"size": (30.0,)}, "dataset.size"),
        ({"size": (30.0, -20.0)}, "dataset.size"),
        ({"size": "big"}, "dataset.size"),
        ({"num_frames": 0}, "dataset.num_frames"),
        ({"seed": -1}, "dataset.seed"),
        ({"width": 0}, "dataset.width"),
        ({"height": 2.5}, "dataset.height"),
        ({"fx": -1.0}, "dataset.fx"),
        ({"depth_max": 0.0}, "dataset.depth_max"),
    ],
)
def test_bad_arguments_name_the_key(kwargs: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        SyntheticFloor(**kwargs)


def test_frame_index_checked(small: SyntheticFloor) -> None:
    with pytest.raises(InputError, match="out of range"):
        small.get_frame(len(small))
    with pytest.raises(InputError, match="integer"):
        small.get_frame(1.0)  # type: ignore[arg-type]


def test_registry_and_config(tmp_path: Path) -> None:
    from omegaconf import OmegaConf

    from uniffield import plugins

    cfg = OmegaConf.load(YAML)
    assert cfg.name == "synthetic_floor"
    params = set(inspect.signature(SyntheticFloor.__init__).parameters) - {"self", "ignored"}
    assert set(cfg) - {"name"} == params  # the config documents every key
    cfg.merge_with({"rooms": 2, "size": [8.0, 4.0], "num_frames": 3, "width": 32, "height": 24})
    scene = plugins.registries().build("dataset", cfg)
    assert isinstance(scene, SyntheticFloor) and len(scene) == 3
    assert len(scene.plan.rooms) == 2 and scene.size == (8.0, 4.0)
    frame = scene.get_frame(2)
    assert frame.depth.shape == (24, 32) and frame.depth.dtype == np.float32
    plain = plugins.registries().build("dataset", {"name": "synthetic_floor", "num_frames": 5})
    assert isinstance(plain, SyntheticFloor) and len(plain.plan.rooms) == 6
