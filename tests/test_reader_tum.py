"""The TUM RGB-D reader and writer: round trips of synthetic exports (exact poses), and the
reader on hand-made sequences."""

from __future__ import annotations

import inspect
import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from PIL import Image

from uniffield import plugins
from uniffield.data.export import export_scene
from uniffield.data.synthetic import SyntheticScene
from uniffield.data.tum import (
    CAMERAS,
    TUM,
    TUM_DEPTH_SCALE,
    associate,
    export_tum,
    tum_timestamps,
)
from uniffield.errors import InputError
from uniffield.geometry.transforms import quaternion_to_rotation

from .conftest import REPO
from .test_export import K, TinyScene, no_leftovers, parse_list, read_img, read_u16

N = 8


@pytest.fixture(scope="module")
def export(scene: SyntheticScene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_scene(scene, tmp_path_factory.mktemp("tum") / "seq", "tum")


@pytest.fixture
def copy(export: Path, tmp_path: Path) -> Path:
    """A private copy of the export, to break."""
    return Path(shutil.copytree(export, tmp_path / "seq"))


def edit_lines(path: Path, fn) -> None:
    """Replace the lines of ``path`` by ``fn(lines)``."""
    path.write_text("".join(ln + "\n" for ln in fn(path.read_text().splitlines())))


def test_roundtrip(scene: SyntheticScene, export: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing dropped, nothing to warn about
        reader = TUM(export)
    assert len(reader) == N and reader.unassociated == 0
    assert reader.intrinsics_source.endswith("intrinsics.txt")
    for i in range(N):
        got, ref = reader.get_frame(i), scene.get_frame(i)
        assert got.frame_id == tum_timestamps(i)[0]
        np.testing.assert_allclose(got.camera.pose, ref.camera.pose, atol=1e-5)
        np.testing.assert_array_equal(got.camera.intrinsics, ref.camera.intrinsics)
        ok = ref.valid_depth
        half_unit = 0.5 / TUM_DEPTH_SCALE
        assert np.abs(got.depth[ok] - ref.depth[ok]).max() <= 0.2e-3 + half_unit
        assert (got.depth[~ok] == 0).all()
        np.testing.assert_array_equal(got.rgb, ref.rgb)  # lossless PNG


def test_associate_like_tum_associate_py() -> None:
    a = np.array([0.0, 1.0, 2.0, 3.0])
    b = np.array([0.015, 1.004, 1.012, 2.5, 2.985])
    # 1.0 takes its nearest 1.004; 1.012 stays unused; 2.0 has nothing within 0.02
    assert associate(a, b, 0.02) == [(0, 0), (1, 1), (3, 4)]
    assert associate(a, b, 0.01) == [(1, 1)]
    # each used once: both 0.0 and 0.01 are nearest to 0.005; the closer pair wins
    assert associate(np.array([0.0, 0.0099]), np.array([0.005]), 0.02) == [(1, 0)]


def test_dropped_rgb_line_is_unassociated_and_counted(scene: SyntheticScene, copy: Path) -> None:
    edit_lines(copy / "rgb.txt", lambda ls: [ln for ln in ls if tum_timestamps(3)[0] not in ln])
    with pytest.warns(UserWarning, match=r"1 frames dropped.*max_time_diff=0.02 s"):
        reader = TUM(copy)
    assert len(reader) == N - 1 and reader.unassociated == 1
    assert reader.dropped == {"rgb_without_depth": 0, "depth_without_rgb": 1, "without_pose": 0}
    kept = [i for i in range(N) if i != 3]
    for k, i in enumerate(kept):
        np.testing.assert_allclose(
            reader.get_frame(k).camera.pose, scene.get_frame(i).camera.pose, atol=1e-5
        )


def test_time_tolerance(copy: Path) -> None:
    t3 = tum_timestamps(3)[0]

    def shift(lines: list[str]) -> list[str]:  # rgb of frame 3 comes 25 ms late
        return [
            f"{float(t3) + 0.025:.6f} {ln.split()[1]}" if ln.startswith(t3) else ln for ln in lines
        ]

    edit_lines(copy / "rgb.txt", shift)
    # 21 ms from its depth; 12 ms from the next frame's depth, but that one pairs closer
    with pytest.warns(UserWarning, match="2 frames dropped"):
        reader = TUM(copy)
    assert len(reader) == N - 1
    assert reader.dropped == {"rgb_without_depth": 1, "depth_without_rgb": 1, "without_pose": 0}
    assert len(TUM(copy, max_time_diff=0.03)) == N
    with pytest.raises(InputError, match="no frame has colour, depth and a ground-truth pose"):
        TUM(copy, max_time_diff=0.003)  # depth is 4 ms after colour
    with pytest.raises(InputError, match="max_time_diff"):
        TUM(copy, max_time_diff=0)


def test_frame_without_ground_truth(copy: Path) -> None:
    limit = float(tum_timestamps(N - 1)[1]) - 0.025

    def cut(lines: list[str]) -> list[str]:
        return [ln for ln in lines if ln.startswith("#") or float(ln.split()[0]) < limit]

    edit_lines(copy / "groundtruth.txt", cut)
    with pytest.warns(UserWarning, match="1 without a ground-truth pose"):
        reader = TUM(copy)
    assert len(reader) == N - 1 and reader.dropped["without_pose"] == 1


def test_wrong_number_of_values_names_file_and_line(copy: Path) -> None:
    def bad(lines: list[str]) -> list[str]:
        lines[4] = " ".join(lines[4].split()[:7])  # line 5: a value missing
        return lines

    edit_lines(copy / "groundtruth.txt", bad)
    with pytest.raises(InputError, match=r"groundtruth\.txt:5: expected 8 values .* found 7"):
        TUM(copy)


def test_zero_quaternion_and_bad_number(copy: Path) -> None:
    gt = copy / "groundtruth.txt"
    original = gt.read_text()
    edit_lines(
        gt, lambda ls: [*ls[:5], " ".join(ls[5].split()[:4] + ["0", "0", "0", "0"]), *ls[6:]]
    )
    with pytest.raises(InputError, match=r"groundtruth\.txt:6: quaternion .* zero norm"):
        TUM(copy)
    gt.write_text(original)
    edit_lines(copy / "depth.txt", lambda ls: [*ls[:3], "abc depth/x.png", *ls[4:]])
    with pytest.raises(InputError, match=r"depth\.txt:4: not a number"):
        TUM(copy)


def test_camera_choice(copy: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown camera 'kinect2'"):
        TUM(copy, camera="kinect2")
    reader = TUM(copy, fx=100.0, fy=101.0, cx=80.5, cy=60.25)  # explicit beats intrinsics.txt
    k = reader.get_frame(0).camera.intrinsics
    np.testing.assert_array_equal(k, [[100.0, 0, 80.5], [0, 101.0, 60.25], [0, 0, 1]])
    with pytest.raises(InputError, match="give all four"):
        TUM(copy, fx=100.0)
    with pytest.raises(InputError, match="both set"):
        TUM(copy, camera="fr1", fx=100.0, fy=101.0, cx=80.5, cy=60.25)
    with pytest.raises(InputError, match="for 640x480 images but the depth images are 160x120"):
        TUM(copy, camera="fr2")
    (copy / "intrinsics.txt").unlink()
    with pytest.raises(InputError, match="set dataset.camera"):
        TUM(copy)


def make_sequence(root: Path, gt_lines: list[str], n: int = 2) -> Path:
    """A hand-made 640x480 sequence: frame k at t = k + 1.0 (depth 2 m), the given ground truth."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb, depth = ["# color images"], ["# depth maps"]
    for k in range(n):
        t = f"{k + 1.0:.6f}"
        Image.fromarray(np.full((480, 640, 3), 100, np.uint8)).save(root / "rgb" / f"{t}.png")
        raw = np.full((480, 640), 2 * 5000, np.uint16)
        Image.fromarray(raw).save(root / "depth" / f"{t}.png")
        rgb.append(f"{t} rgb/{t}.png")
        depth.append(f"{t} depth/{t}.png")
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(depth) + "\n")
    (root / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt_lines)
    )
    return root


def test_named_camera_from_folder_and_pose_interpolation(tmp_path: Path) -> None:
    s = math.sqrt(0.5)  # 90 degrees about z; unnormalised quaternions are normalised
    gt = ["0.995 0 0 0 0 0 0 2", f"1.010 3 0 0 0 0 {s} {s}", "2.0 0 0 1 0 0 0 1"]
    seq = make_sequence(tmp_path / "rgbd_dataset_freiburg3_test", gt)
    reader = TUM(seq)
    assert reader.intrinsics_source == "camera fr3" and reader.name == "tum-freiburg3_test"
    fx, fy, cx, cy = CAMERAS["fr3"]
    np.testing.assert_array_equal(
        reader.get_frame(0).camera.intrinsics, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    )
    assert reader.get_frame(0).depth.max() == pytest.approx(2.0)
    np.testing.assert_allclose(reader.get_frame(0).camera.pose, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(reader.get_frame(1).camera.pose[:3, 3], [0, 0, 1])
    # linear: 1/3 of the way from the sample at 0.995 to the one at 1.010
    pose = TUM(seq, pose_interpolation="linear").get_frame(0).camera.pose
    np.testing.assert_allclose(pose[:3, 3], [1.0, 0, 0], atol=1e-9)
    a = math.radians(30)
    rz = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    np.testing.assert_allclose(pose[:3, :3], rz, atol=1e-9)
    with pytest.raises(InputError, match="nearest or linear"):
        TUM(seq, pose_interpolation="cubic")
    ros = TUM(seq, camera="ros").get_frame(0).camera.intrinsics
    assert (ros[0, 0], ros[0, 2]) == (525.0, 319.5)


def test_bad_root_and_folder_of_sequences(export: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="dataset.root"):
        TUM(None)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="is not a folder"):
        TUM(tmp_path / "nowhere")
    with pytest.raises(InputError, match="neither a TUM RGB-D sequence"):
        TUM(tmp_path)
    for name in ("b_seq", "a_seq"):
        shutil.copytree(export, tmp_path / "all" / name)
    assert TUM(tmp_path / "all").root.name == "a_seq"
    assert TUM(tmp_path / "all", scene=1).root.name == "b_seq"
    assert TUM(tmp_path / "all", scene="b_seq").name == "tum-b_seq"
    with pytest.raises(InputError, match="do not apply"):
        TUM(export, scene=1)


def test_yaml_keys_are_the_constructor_keywords(export: Path) -> None:
    cfg = OmegaConf.load(REPO / "uniffield" / "conf" / "dataset" / "tum.yaml")
    assert set(cfg) - {"name"} == set(inspect.signature(TUM).parameters)
    cfg.root = str(export)
    reader = plugins.registries().build("dataset", cfg)
    assert isinstance(reader, TUM) and len(reader) == N


# --------------------------------------------------------------------------------------------
# The writer, read back with plain numpy/PIL (exact expectations on a tiny scene)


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
