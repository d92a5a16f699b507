"""The ScanNet reader and writer: round trips of synthetic exports (exact poses), lost poses."""

from __future__ import annotations

import inspect
import shutil
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from uniffield import plugins
from uniffield.data.export import export_scene
from uniffield.data.scannet import SCANNET_COLOR_SIZE, ScanNet, export_scannet
from uniffield.data.synthetic import SyntheticScene
from uniffield.errors import InputError
from uniffield.pipeline import FrameStream
from uniffield.types import Camera

from .conftest import REPO
from .test_export import H, K, TinyScene, W, expected_raw, no_leftovers, read_img, read_u16

N = 8


@pytest.fixture(scope="module")
def export(scene: SyntheticScene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_scene(scene, tmp_path_factory.mktemp("scannet") / "scene", "scannet")


@pytest.fixture
def copy(export: Path, tmp_path: Path) -> Path:
    """A private copy of the export, to break."""
    return Path(shutil.copytree(export, tmp_path / "scene0000_00"))


def test_roundtrip(scene: SyntheticScene, export: Path) -> None:
    reader = ScanNet(export)
    assert len(reader) == N and reader.invalid_pose_frames == []
    assert reader.name == "scannet-scene"
    assert reader.gt_mesh_path == export / "synthetic-test-0000_vh_clean_2.ply"
    for i in range(N):
        got, ref = reader.get_frame(i), scene.get_frame(i)
        assert got.frame_id == str(i)
        np.testing.assert_allclose(got.camera.pose, ref.camera.pose, atol=1e-5)
        np.testing.assert_array_equal(got.camera.intrinsics, ref.camera.intrinsics)
        np.testing.assert_array_equal(got.color_camera.intrinsics, ref.color_camera.intrinsics)
        ok = ref.valid_depth
        assert np.abs(got.depth[ok] - ref.depth[ok]).max() <= 1e-3
        assert (got.depth[~ok] == 0).all()
        assert got.rgb.shape == ref.rgb.shape
        assert np.abs(got.rgb.astype(int) - ref.rgb).mean() < 4.0  # JPEG quality 95
    gt = reader.gt_mesh()
    assert gt is not None and len(gt.faces) == len(scene.gt_mesh().faces)


def test_invalid_poses_are_kept_listed_and_raise(scene: SyntheticScene, tmp_path: Path) -> None:
    out = export_scene(scene, tmp_path / "s", "scannet", invalid_pose_frames=[2, 5])
    with pytest.warns(UserWarning, match="2 of 8 frames have invalid poses and will be skipped"):
        reader = ScanNet(out)
    assert len(reader) == N
    assert reader.invalid_pose_frames == ["2", "5"]
    with pytest.raises(InputError, match=r"pose[/\\]2\.txt: pose is -inf/NaN \(ScanNet marks"):
        reader.get_frame(2)
    stream = FrameStream(reader, list(range(N)))
    with pytest.warns(UserWarning, match="skipping frame"):
        ids = [f.frame_id for f in stream]
    assert ids == ["0", "1", "3", "4", "6", "7"]
    assert sorted(stream.skipped) == [2, 5]


def test_all_poses_invalid_is_an_error(scene: SyntheticScene, tmp_path: Path) -> None:
    out = export_scene(scene, tmp_path / "s", "scannet", stride=4, invalid_pose_frames=[0, 4])
    with pytest.raises(InputError, match="all 2 frames have invalid"):
        ScanNet(out)


def test_colour_at_another_resolution(scene: SyntheticScene, tmp_path: Path) -> None:
    out = export_scene(scene, tmp_path / "s", "scannet", stride=4, color_size=SCANNET_COLOR_SIZE)
    reader = ScanNet(out)
    assert len(reader) == 2
    frame = reader.get_frame(1)
    ref = scene.get_frame(4)
    cw, ch = SCANNET_COLOR_SIZE
    assert frame.rgb.shape == (ch, cw, 3) and frame.depth.shape == (120, 160)
    expect = ref.camera.scaled(cw, ch).intrinsics
    np.testing.assert_allclose(frame.color_camera.intrinsics, expect, rtol=0, atol=1e-9)
    np.testing.assert_allclose(frame.color_camera.pose, ref.camera.pose, atol=1e-5)
    np.testing.assert_array_equal(frame.camera.intrinsics, ref.camera.intrinsics)


def test_frames_sorted_numerically(scene: SyntheticScene, copy: Path) -> None:
    for sub, ext in (("color", "jpg"), ("depth", "png"), ("pose", "txt")):
        for i in reversed(range(N)):  # frame i becomes number 3 i: 0 3 6 9 12 15 18 21
            (copy / sub / f"{i}.{ext}").rename(copy / sub / f"{3 * i}.{ext}")
    reader = ScanNet(copy)
    assert [r.frame_id for r in reader.records] == [str(3 * i) for i in range(N)]
    for i in range(N):
        np.testing.assert_allclose(
            reader.get_frame(i).camera.pose, scene.get_frame(i).camera.pose, atol=1e-5
        )
    assert len(ScanNet(copy, stride=3, max_frames=2)) == 2


def test_colour_depth_count_mismatch(copy: Path) -> None:
    (copy / "depth" / "4.png").unlink()
    with pytest.raises(InputError, match="8 colour images but 7 depth images"):
        ScanNet(copy)


def test_missing_intrinsics_named(copy: Path) -> None:
    (copy / "intrinsic" / "intrinsic_color.txt").unlink()
    with pytest.raises(InputError, match=r"intrinsic_color\.txt: intrinsics file not found"):
        ScanNet(copy)


def test_bad_root(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="dataset.root"):
        ScanNet(None)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="is not a folder"):
        ScanNet(tmp_path / "nowhere")
    with pytest.raises(InputError, match="neither a ScanNet scene export"):
        ScanNet(tmp_path)


def test_scans_folder_scene_and_split(export: Path, tmp_path: Path) -> None:
    scans = tmp_path / "scans"
    for name in ("scene0001_00", "scene0000_00"):
        shutil.copytree(export, scans / name)
    assert ScanNet(scans).root.name == "scene0000_00"
    assert ScanNet(scans, scene=1).root.name == "scene0001_00"
    assert ScanNet(scans, scene="scene0001_00").name == "scannet-scene0001_00"
    (tmp_path / "scannetv2_val.txt").write_text("scene0001_00\nscene0707_00\n")
    assert ScanNet(scans, split="val", scene=0).root.name == "scene0001_00"
    with pytest.raises(InputError, match="out of range"):
        ScanNet(scans, split="val", scene=1)
    with pytest.raises(InputError, match="scannetv2_train.txt not found"):
        ScanNet(scans, split="train")
    with pytest.raises(InputError, match="no 'scene0999_00'"):
        ScanNet(scans, scene="scene0999_00")
    with pytest.raises(InputError, match="do not apply"):
        ScanNet(scans / "scene0000_00", scene=1)


def test_yaml_keys_are_the_constructor_keywords(export: Path) -> None:
    cfg = OmegaConf.load(REPO / "uniffield" / "conf" / "dataset" / "scannet.yaml")
    keys = set(cfg) - {"name"}
    assert keys == set(inspect.signature(ScanNet).parameters)
    cfg.root = str(export)
    reader = plugins.registries().build("dataset", cfg)
    assert isinstance(reader, ScanNet) and len(reader) == N


# --------------------------------------------------------------------------------------------
# The writer, read back with plain numpy/PIL (exact expectations on a tiny scene)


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
