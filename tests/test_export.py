"""Tests of :mod:`uniffield.data.export`: exports read back with plain numpy/PIL and the readers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from scipy.spatial.transform import Rotation

from uniffield.data.base import Scene
from uniffield.data.export import (
    LAYOUTS,
    SCANNET_COLOR_SIZE,
    TUM_DEPTH_SCALE,
    ExportExistsError,
    depth_to_uint16,
    export_scannet,
    export_scene,
    export_sevenscenes,
    export_tum,
    tum_timestamps,
)
from uniffield.data.sevenscenes import SevenScenes
from uniffield.errors import InputError
from uniffield.geometry.transforms import quaternion_to_rotation, rotation_to_quaternion
from uniffield.types import Camera, Mesh, RGBDFrame

W, H = 64, 48
K = np.array([[50.5, 0.0, 31.25], [0.0, 51.75, 23.5], [0.0, 0.0, 1.0]])


class TinyScene(Scene):
    """Five 64x48 frames with random valid poses, known depth, colour and labels, and a box mesh.

    Args:
        n: number of frames.
        color_scale: colour resolution as a multiple of the depth resolution (registered).
        color_intrinsics: explicit colour calibration (not registered by scaling).
        fail_at: ``get_frame`` raises at this index (to test atomicity).
        depth_fn: optional ``(index, depth) -> depth`` hook to plant special values.
    """

    name = "tiny scene/0"

    def __init__(
        self,
        n: int = 5,
        color_scale: int = 1,
        color_intrinsics: np.ndarray | None = None,
        fail_at: int | None = None,
        depth_fn=None,
        intrinsics_fn=None,
    ) -> None:
        rng = np.random.default_rng(0)
        self.rot = Rotation.random(n, random_state=1).as_matrix()
        self.trans = rng.uniform(-2, 2, size=(n, 3))
        self.n, self.color_scale, self.color_k = n, color_scale, color_intrinsics
        self.fail_at, self.depth_fn, self.intrinsics_fn = fail_at, depth_fn, intrinsics_fn

    def __len__(self) -> int:
        return self.n

    def pose(self, i: int) -> np.ndarray:
        p = np.eye(4)
        p[:3, :3], p[:3, 3] = self.rot[i], self.trans[i]
        return p

    def depth(self, i: int) -> np.ndarray:
        rng = np.random.default_rng(100 + i)
        d = rng.uniform(0.3, 6.0, size=(H, W)).astype(np.float32)
        d[0, :5] = 0.0
        d[1, :3] = np.nan
        d[2, :2] = np.inf
        return d if self.depth_fn is None else self.depth_fn(i, d)

    def rgb(self, i: int) -> np.ndarray:
        h, w = H * self.color_scale, W * self.color_scale
        yy, xx = np.mgrid[0:h, 0:w]
        r = (xx * 255 // max(w - 1, 1) + 10 * i) % 256
        g = yy * 255 // max(h - 1, 1)
        b = (xx + yy + 30 * i) % 256
        return np.stack([r, g, b], axis=-1).astype(np.uint8)

    def labels(self, i: int) -> np.ndarray:
        lab = (np.arange(H * W).reshape(H, W) // 97 + i) % 4
        lab[:4] = -1
        return lab.astype(np.int32)

    def get_frame(self, index: int) -> RGBDFrame:
        if index == self.fail_at:
            raise InputError(f"frame {index}: planted failure")
        k = K if self.intrinsics_fn is None else self.intrinsics_fn(index)
        cam = Camera(k, W, H, self.pose(index))
        return RGBDFrame(
            rgb=self.rgb(index),
            depth=self.depth(index),
            camera=cam,
            frame_id=f"f{index}",
            color_intrinsics=self.color_k,
            labels=self.labels(index),
        )

    def gt_mesh(self) -> Mesh:
        import open3d as o3d

        box = o3d.geometry.TriangleMesh.create_box(1.0, 2.0, 0.5)
        v = np.asarray(box.vertices)
        colors = (v - v.min(0)) / (v.max(0) - v.min(0))
        return Mesh(v, np.asarray(box.triangles), colors)

    def class_names(self) -> list[str]:
        return ["floor", "wall", "chair", "table"]


def expected_raw(depth: np.ndarray, scale: float) -> np.ndarray:
    depth = depth.astype(np.float64)
    ok = np.isfinite(depth) & (depth > 0)
    return np.where(ok, np.rint(np.where(ok, depth, 0) * scale), 0)


def read_u16(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        a = np.asarray(im)
    assert a.dtype == np.uint16, path
    return a


def read_img(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def no_leftovers(parent: Path) -> None:
    left = [p.name for p in parent.iterdir() if p.name.endswith((".partial", ".old"))]
    assert not left, left


# ---------------------------------------------------------------------------------------------


def test_layouts_and_unknown_layout(tmp_path: Path) -> None:
    assert sorted(LAYOUTS) == ["folder", "redwood", "replica", "scannet", "sevenscenes", "tum"]
    with pytest.raises(
        InputError, match="available: folder, redwood, replica, scannet, sevenscenes, tum"
    ):
        export_scene(TinyScene(), tmp_path / "x", "matterport")
    with pytest.raises(InputError, match="unknown option"):
        export_scene(TinyScene(), tmp_path / "x", "tum", invalid_pose_frames=[1])
    with pytest.raises(InputError, match="stride"):
        export_scene(TinyScene(), tmp_path / "x", "tum", stride=0)
    assert not (tmp_path / "x").exists()


def test_scannet_roundtrip(tmp_path: Path) -> None:
    scene = TinyScene()
    out = export_scene(scene, tmp_path / "scan", "scannet")
    assert out == tmp_path / "scan"
    k4 = np.loadtxt(out / "intrinsic" / "intrinsic_depth.txt")
    expect = np.eye(4)
    expect[:3, :3] = K
    np.testing.assert_array_equal(k4, expect)
    np.testing.assert_array_equal(np.loadtxt(out / "intrinsic" / "intrinsic_color.txt"), expect)
    for f in ("extrinsic_color.txt", "extrinsic_depth.txt"):
        np.testing.assert_array_equal(np.loadtxt(out / "intrinsic" / f), np.eye(4))
    for i in range(len(scene)):
        np.testing.assert_allclose(np.loadtxt(out / "pose" / f"{i}.txt"), scene.pose(i), atol=1e-6)
        raw = read_u16(out / "depth" / f"{i}.png")
        np.testing.assert_array_equal(raw, expected_raw(scene.depth(i), 1000.0))
        d = scene.depth(i)
        ok = np.isfinite(d) & (d > 0)
        assert np.abs(raw[ok] / 1000.0 - d[ok]).max() <= 0.5e-3 + 1e-6
        assert (raw[~ok] == 0).all()
        rgb = read_img(out / "color" / f"{i}.jpg")
        assert rgb.shape == (H, W, 3)
        assert np.abs(rgb.astype(int) - scene.rgb(i)).mean() < 4.0  # JPEG q95
        np.testing.assert_array_equal(read_u16(out / "label" / f"{i}.png"), scene.labels(i) + 1)
    classes = (out / "label" / "classes.txt").read_text().splitlines()
    assert classes[1:] == ["1 floor", "2 wall", "3 chair", "4 table"]
    info = dict(
        line.split(" = ", 1) for line in (out / "tiny_scene_0.txt").read_text().splitlines()
    )
    assert (info["colorWidth"], info["depthHeight"], info["numDepthFrames"]) == ("64", "48", "5")
    assert float(info["fx_depth"]) == K[0, 0] and float(info["my_color"]) == K[1, 2]

    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(out / "tiny_scene_0_vh_clean_2.ply"))
    ref = scene.gt_mesh()
    np.testing.assert_allclose(np.asarray(m.vertices), ref.vertices, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m.triangles), ref.faces)
    np.testing.assert_allclose(np.asarray(m.vertex_colors), ref.vertex_colors, atol=1 / 255)
    no_leftovers(tmp_path)


def test_scannet_color_resize_and_registered_colour(tmp_path: Path) -> None:
    scene = TinyScene(n=2, color_scale=2)
    out = export_scannet(scene, tmp_path / "a")
    kc = np.loadtxt(out / "intrinsic" / "intrinsic_color.txt")[:3, :3]
    np.testing.assert_allclose(kc, Camera(K, W, H).scaled(2 * W, 2 * H).intrinsics, atol=0)
    assert read_img(out / "color" / "0.jpg").shape == (2 * H, 2 * W, 3)
    assert read_u16(out / "depth" / "0.png").shape == (H, W)

    out = export_scannet(scene, tmp_path / "b", color_size=SCANNET_COLOR_SIZE)
    cw, ch = SCANNET_COLOR_SIZE
    assert read_img(out / "color" / "1.jpg").shape == (ch, cw, 3)
    kc = np.loadtxt(out / "intrinsic" / "intrinsic_color.txt")[:3, :3]
    np.testing.assert_allclose(kc, Camera(K, W, H).scaled(cw, ch).intrinsics, atol=1e-12)


def test_scannet_invalid_poses(tmp_path: Path) -> None:
    scene = TinyScene()
    out = export_scannet(scene, tmp_path / "s", invalid_pose_frames=[1, 3])
    for i in range(5):
        p = np.loadtxt(out / "pose" / f"{i}.txt")
        if i in (1, 3):
            assert p.shape == (4, 4) and np.all(np.isneginf(p))
        else:
            np.testing.assert_allclose(p, scene.pose(i), atol=1e-6)
    with pytest.raises(InputError, match=r"\[7\]"):
        export_scannet(scene, tmp_path / "t", invalid_pose_frames=[7])


def parse_list(path: Path) -> list[tuple[str, str]]:
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    assert lines[0].startswith("#")
    return [tuple(ln.split()) for ln in lines if not ln.startswith("#")]


def nearest(times: np.ndarray, t: float, tol: float = 0.02) -> int:
    j = int(np.argmin(np.abs(times - t)))
    assert abs(times[j] - t) < tol
    return j


def test_tum_roundtrip(tmp_path: Path) -> None:
    scene = TinyScene()
    out = export_scene(scene, tmp_path / "tum", "tum")
    rgb = parse_list(out / "rgb.txt")
    depth = parse_list(out / "depth.txt")
    assert len(rgb) == len(depth) == 5
    assert rgb[0][0] == "1305031102.175304"
    gt_lines = [ln for ln in (out / "groundtruth.txt").read_text().splitlines()]
    assert gt_lines[0].startswith("#") and "tx ty tz qx qy qz qw" in gt_lines[2]
    gt = np.array([[float(v) for v in ln.split()] for ln in gt_lines if not ln.startswith("#")])
    assert gt.shape == (5 + 4 * 2, 8)
    assert np.all(np.diff(gt[:, 0]) > 0)
    assert np.all(gt[:, 7] >= 0)
    np.testing.assert_allclose(np.linalg.norm(gt[:, 4:], axis=1), 1.0, atol=1e-12)
    rgb_t = np.array([float(t) for t, _ in rgb])
    depth_t = np.array([float(t) for t, _ in depth])
    intr = [ln for ln in (out / "intrinsics.txt").read_text().splitlines() if ln[:1] != "#"]
    assert [float(v) for v in intr[0].split()] == [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    for i in range(5):
        ts, name = rgb[i]
        assert (ts, depth[i][0]) == tum_timestamps(i)
        assert name == f"rgb/{ts}.png"
        # association as TUM's tools do it: nearest timestamp within a tolerance
        j = nearest(depth_t, rgb_t[i])
        assert j == i and 0 < depth_t[j] - rgb_t[i] < 0.01
        g = gt[nearest(gt[:, 0], rgb_t[i])]
        assert g[0] != rgb_t[i]
        assert nearest(gt[:, 0], depth_t[j]) == nearest(gt[:, 0], rgb_t[i])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = quaternion_to_rotation(g[4:]), g[1:4]
        np.testing.assert_allclose(pose, scene.pose(i), atol=1e-6)
        np.testing.assert_array_equal(read_img(out / name), scene.rgb(i))
        raw = read_u16(out / depth[i][1])
        d = scene.depth(i)
        ok = np.isfinite(d) & (d > 0)
        assert np.abs(raw[ok] / TUM_DEPTH_SCALE - d[ok]).max() <= 0.2e-3
        assert (raw[~ok] == 0).all()
    no_leftovers(tmp_path)


def test_tum_stride_interpolated_ground_truth(tmp_path: Path) -> None:
    scene = TinyScene()
    out = export_tum(scene, tmp_path / "tum", stride=2, gt_per_frame=4)
    rgb = parse_list(out / "rgb.txt")
    assert [t for t, _ in rgb] == [tum_timestamps(i)[0] for i in (0, 2, 4)]
    gt = np.loadtxt(out / "groundtruth.txt", comments="#")
    assert len(gt) == 3 + 2 * 3
    # an in-between sample lies between its neighbours' rotations (slerp, shorter arc)
    q0, qm, q1 = gt[0, 4:], gt[2, 4:], gt[4, 4:]
    a0 = abs(np.dot(q0, qm))
    a1 = abs(np.dot(qm, q1))
    assert min(a0, a1) >= abs(np.dot(q0, q1)) - 1e-12


def test_sevenscenes_png_files(tmp_path: Path) -> None:
    scene = TinyScene()
    out = export_scene(scene, tmp_path / "seq", "7scenes")
    np.testing.assert_array_equal(np.loadtxt(out / "camera-intrinsics.txt"), K)
    for i in range(5):
        base = out / f"frame-{i:06d}"
        np.testing.assert_allclose(np.loadtxt(f"{base}.pose.txt"), scene.pose(i), atol=1e-6)
        np.testing.assert_array_equal(read_img(Path(f"{base}.color.png")), scene.rgb(i))
        raw = read_u16(Path(f"{base}.depth.png"))
        np.testing.assert_array_equal(raw, expected_raw(scene.depth(i), 1000.0))
    reader = SevenScenes(out)
    try:
        frame = reader.get_frame(0)
    except InputError as e:
        if ".color.jpg" in str(e):
            pytest.xfail("SevenScenes reads only frame-NNNNNN.color.jpg, not .color.png")
        raise
    np.testing.assert_array_equal(frame.rgb, scene.rgb(0))
    no_leftovers(tmp_path)


def test_sevenscenes_jpg_read_by_reader(tmp_path: Path) -> None:
    scene = TinyScene(color_scale=2)
    out = export_sevenscenes(scene, tmp_path / "seq", color_format="jpg", stride=2)
    reader = SevenScenes(out)
    assert len(reader) == 3
    np.testing.assert_array_equal(reader.intrinsics, K)
    for n, i in enumerate((0, 2, 4)):
        f = reader.get_frame(n)
        assert f.frame_id == f"frame-{i:06d}"
        np.testing.assert_allclose(f.camera.pose, scene.pose(i), atol=1e-6)
        np.testing.assert_array_equal(f.camera.intrinsics, K)
        d = scene.depth(i)
        ok = np.isfinite(d) & (d > 0)
        np.testing.assert_array_equal(f.valid_depth, ok)
        assert np.abs(f.depth[ok] - d[ok]).max() <= 0.5e-3 + 1e-6
        assert f.rgb.shape == (2 * H, 2 * W, 3)
        assert np.abs(f.rgb.astype(int) - scene.rgb(i)).mean() < 4.0
        np.testing.assert_allclose(
            f.color_camera.intrinsics, Camera(K, W, H).scaled(2 * W, 2 * H).intrinsics
        )


def test_unrepresentable_calibrations(tmp_path: Path) -> None:
    kc = np.array([[40.0, 0.0, 30.0], [0.0, 40.0, 20.0], [0.0, 0.0, 1.0]])
    scene = TinyScene(n=2, color_intrinsics=kc)
    for fn in (export_tum, export_sevenscenes):
        with pytest.raises(InputError, match="registered"):
            fn(scene, tmp_path / "x")
    out = export_scannet(scene, tmp_path / "s")  # ScanNet stores both calibrations
    np.testing.assert_array_equal(np.loadtxt(out / "intrinsic" / "intrinsic_color.txt")[:3, :3], kc)

    def k_of(i: int) -> np.ndarray:
        k = K.copy()
        k[0, 0] += i
        return k

    with pytest.raises(InputError, match="frame 1 .*one calibration"):
        export_scannet(TinyScene(n=2, intrinsics_fn=k_of), tmp_path / "y")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    no_leftovers(tmp_path)


def test_overwrite_refusal_and_replacement(tmp_path: Path) -> None:
    target = tmp_path / "t"
    target.mkdir()  # an empty folder may be exported into
    export_scene(TinyScene(n=2), target, "sevenscenes")
    with pytest.raises(ExportExistsError, match="overwrite=True"):
        export_scene(TinyScene(n=2), target, "sevenscenes")
    with pytest.raises(FileExistsError):
        export_scene(TinyScene(n=2), target, "tum")
    (target / "stale.txt").write_text("old")
    export_scene(TinyScene(n=3), target, "tum", overwrite=True)
    assert not (target / "stale.txt").exists()
    assert len(parse_list(target / "rgb.txt")) == 3
    no_leftovers(tmp_path)


def test_failed_export_leaves_no_target(tmp_path: Path) -> None:
    for layout in LAYOUTS:
        with pytest.raises(InputError, match="planted"):
            export_scene(TinyScene(fail_at=3), tmp_path / layout, layout)
        assert not (tmp_path / layout).exists()
    # a failed overwrite keeps the previous export untouched
    target = tmp_path / "keep"
    export_tum(TinyScene(n=2), target)
    before = sorted(p.relative_to(target) for p in target.rglob("*"))
    with pytest.raises(InputError, match="planted"):
        export_tum(TinyScene(fail_at=3), target, overwrite=True)
    assert sorted(p.relative_to(target) for p in target.rglob("*")) == before
    no_leftovers(tmp_path)


def test_depth_conversion_and_overflow_warning(tmp_path: Path) -> None:
    d = np.array([[0.0, np.nan, -1.0, np.inf], [0.0014, 0.0016, 65.535, 65.536]], np.float32)
    raw, n = depth_to_uint16(d, 1000.0)
    assert raw.dtype == np.uint16 and n == 1
    np.testing.assert_array_equal(raw, [[0, 0, 0, 0], [1, 2, 65535, 0]])
    raw, n = depth_to_uint16(d, 1000.0, max_raw=65534)
    assert n == 2 and raw[1, 2] == 0

    def far(i: int, depth: np.ndarray) -> np.ndarray:
        depth[5, :7] = 20.0  # beyond TUM's 13.1 m, within ScanNet's 65.5 m
        return depth

    with pytest.warns(UserWarning, match="35 depth values in 5 frame"):
        out = export_tum(TinyScene(depth_fn=far), tmp_path / "tum")
    raw = read_u16(out / "depth" / f"{tum_timestamps(0)[1]}.png")
    assert (raw[5, :7] == 0).all()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = export_scannet(TinyScene(depth_fn=far, n=1), tmp_path / "scan")
    assert (read_u16(out / "depth" / "0.png")[5, :7] == 20000).all()


def test_progress_bar(tmp_path: Path) -> None:
    out = export_scene(TinyScene(n=2), tmp_path / "p", "scannet", progress=True)
    assert (out / "pose" / "1.txt").is_file()


# --------------------------------------------------------------------------------------------
# Quaternions


def _check_quaternion(r: np.ndarray) -> None:
    q = rotation_to_quaternion(r)
    assert q.shape == (4,) and q[3] >= 0
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    np.testing.assert_allclose(quaternion_to_rotation(q), r, atol=1e-9)
    ref = Rotation.from_matrix(r).as_quat()  # scipy: (x, y, z, w) too
    assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-7


unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.tuples(unit, unit, unit, unit).filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_quaternion_roundtrip_random(v: tuple[float, float, float, float]) -> None:
    q = np.asarray(v) / np.linalg.norm(v)
    r = quaternion_to_rotation(q)
    _check_quaternion(r)
    q2 = rotation_to_quaternion(r)
    assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-9


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(unit, unit, unit).filter(lambda v: np.linalg.norm(v) > 1e-3),
    st.floats(0.0, 1e-3),
)
def test_quaternion_near_180_degrees(axis: tuple[float, float, float], eps: float) -> None:
    a = np.asarray(axis) / np.linalg.norm(axis)
    r = Rotation.from_rotvec(a * (math.pi - eps)).as_matrix()
    _check_quaternion(r)
    assert abs(rotation_to_quaternion(r)[3] - math.sin(eps / 2)) < 1e-9


def test_quaternion_special_cases() -> None:
    for r in (
        np.eye(3),
        np.diag([1.0, -1.0, -1.0]),
        np.diag([-1.0, 1.0, -1.0]),
        np.diag([-1.0, -1.0, 1.0]),
    ):
        _check_quaternion(r)
    np.testing.assert_array_equal(rotation_to_quaternion(np.eye(3)), [0, 0, 0, 1])
    with pytest.raises(InputError, match="reflection"):
        rotation_to_quaternion(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(InputError):
        quaternion_to_rotation([0, 0, 0, 0])


def test_sevenscenes_scene_folder_with_splits(tmp_path: Path) -> None:
    """A 7-Scenes scene folder of seq-NN folders: dataset.scene / dataset.split pick one."""
    from uniffield.data.sevenscenes import SevenScenes

    scene = TinyScene()
    top = tmp_path / "chess"
    for i in (1, 2, 3):
        export_scene(scene, top / f"seq-{i:02d}", "sevenscenes")
    (top / "TrainSplit.txt").write_text("sequence1\nsequence3\n")
    (top / "TestSplit.txt").write_text("sequence2\n")
    assert SevenScenes(top).root.name == "seq-01"
    assert SevenScenes(top, scene=1, split="train").root.name == "seq-03"
    assert SevenScenes(top, scene="seq-02").root.name == "seq-02"
    assert SevenScenes(top, split="test").root.name == "seq-02"
    with pytest.raises(InputError, match=r"dataset.scene=1 out of range"):
        SevenScenes(top, scene=1, split="test")
    with pytest.raises(InputError, match="one sequence folder.*leave them null"):
        SevenScenes(top / "seq-01", split="train")
