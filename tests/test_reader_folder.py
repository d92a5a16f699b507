"""The generic folder layout: round trips of every variant, the documented snippet, errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from uniffield.data.folder import Folder, export_folder
from uniffield.data.synthetic import SyntheticScene
from uniffield.errors import InputError

FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def export(scene: SyntheticScene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_folder(scene, tmp_path_factory.mktemp("folder") / "my_scan")


def copy_of(export: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(export, tmp_path / "my_scan"))


def check_frames(
    reader: Folder, scene: SyntheticScene, depth_tol: float, jpg: bool = False
) -> None:
    assert len(reader) == len(scene)
    for i in range(len(scene)):
        got, ref = reader.get_frame(i), scene.get_frame(i)
        assert got.frame_id == f"{i:06d}"
        np.testing.assert_allclose(got.camera.pose, ref.camera.pose, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(got.camera.intrinsics, ref.camera.intrinsics)
        np.testing.assert_array_equal(got.valid_depth, ref.valid_depth)
        ok = ref.valid_depth
        assert np.abs(got.depth[ok] - ref.depth[ok]).max() <= depth_tol
        diff = np.abs(got.rgb.astype(int) - ref.rgb.astype(int))
        assert diff.mean() < 3.0 if jpg else diff.max() == 0


def test_roundtrip_default(scene: SyntheticScene, export: Path) -> None:
    assert sorted(p.name for p in export.iterdir()) == [
        "config.yaml",
        "depth",
        "intrinsics.txt",
        "poses.txt",
        "rgb",
    ]
    reader = Folder(export)
    assert reader.name == "my_scan" and reader.depth_scale == 1000.0
    check_frames(reader, scene, 0.5e-3 + 1e-6)
    assert len(Folder(export, stride=2, max_frames=3)) == 3


@pytest.mark.parametrize(
    "options",
    [
        {"pose_convention": "opengl"},
        {"pose_type": "world_to_camera"},
        {"pose_convention": "opengl", "pose_type": "world_to_camera", "pose_format": "matrix"},
        {"depth_format": "npy", "color_format": "jpg"},
        {"depth_scale": 5000.0, "pose_format": "matrix"},
    ],
    ids=["opengl", "w2c", "opengl-w2c-matrix", "npy-jpg", "scale5000"],
)
def test_roundtrip_variants(scene: SyntheticScene, tmp_path: Path, options: dict) -> None:
    root = export_folder(scene, tmp_path / "v", **options)
    npy = options.get("depth_format") == "npy"
    tol = 1e-6 if npy else 0.5 / options.get("depth_scale", 1000.0) + 1e-6
    check_frames(Folder(root), scene, tol, jpg=options.get("color_format") == "jpg")


def test_written_poses_follow_the_documented_conventions(
    scene: SyntheticScene, tmp_path: Path
) -> None:
    """OpenGL: camera y and z axes flipped; world_to_camera: the inverse; read by plain numpy."""
    pose = scene.get_frame(3).camera.pose
    for conv, ptype, expect in (
        ("opencv", "camera_to_world", pose),
        ("opengl", "camera_to_world", pose @ FLIP),
        ("opengl", "world_to_camera", np.linalg.inv(pose @ FLIP)),
    ):
        kw = {"pose_convention": conv, "pose_type": ptype, "pose_format": "matrix"}
        root = export_folder(scene, tmp_path / f"{conv}-{ptype}", **kw)
        rows = [ln.split() for ln in (root / "poses.txt").read_text().splitlines()]
        rows = [r for r in rows if not r[0].startswith("#")]
        assert rows[3][0] == "000003"
        np.testing.assert_allclose(np.array(rows[3][1:], float).reshape(4, 4), expect, atol=1e-12)


def test_dataset_keys_override_config_yaml(scene: SyntheticScene, export: Path) -> None:
    """The same file read as OpenGL world-to-camera gives the correspondingly converted pose."""
    reader = Folder(export, pose_convention="OpenGL", pose_type="world_to_camera")
    pose = scene.get_frame(2).camera.pose
    np.testing.assert_allclose(
        reader.get_frame(2).camera.pose, np.linalg.inv(pose) @ FLIP, atol=1e-9
    )
    assert Folder(export, depth_scale=2000.0).get_frame(0).depth.max() < 5.0


def test_documented_snippet_writes_a_readable_folder(scene: SyntheticScene, tmp_path: Path) -> None:
    """The Python example of docs/data.md, with the frames coming from a synthetic scene."""
    frame0 = scene.get_frame(0)
    fx, fy, cx, cy = frame0.camera.fx, frame0.camera.fy, frame0.camera.cx, frame0.camera.cy
    width, height = frame0.camera.width, frame0.camera.height
    frames = [(f.rgb, f.depth, f.camera.pose) for f in scene]

    # --- as in docs/data.md ---
    from PIL import Image

    root = tmp_path / "my_scan"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    (root / "intrinsics.txt").write_text(f"{fx} {fy} {cx} {cy} {width} {height}\n")
    with open(root / "poses.txt", "w") as poses:
        for i, (rgb, depth_m, pose) in enumerate(frames):
            name = f"{i:06d}"
            Image.fromarray(rgb).save(root / "rgb" / f"{name}.png")
            depth_mm = np.round(np.nan_to_num(depth_m, posinf=0) * 1000).astype(np.uint16)
            Image.fromarray(depth_mm).save(root / "depth" / f"{name}.png")
            poses.write(name + " " + " ".join(f"{v:.9g}" for v in pose.reshape(-1)) + "\n")
    # ---
    check_frames(Folder(root), scene, 0.5e-3 + 1e-6)


def test_missing_files_fail_only_their_frame(export: Path, tmp_path: Path) -> None:
    root = copy_of(export, tmp_path)
    (root / "depth" / "000002.png").unlink()
    (root / "rgb" / "000005.png").unlink()
    reader = Folder(root)
    assert len(reader) == 8
    with pytest.raises(InputError, match=r"depth/000002\.png\|\.npy: depth not found.*:5 "):
        reader.get_frame(2)  # line 5: two header lines, then frames 0, 1, 2
    with pytest.raises(InputError, match=r"rgb/000005\.png\|\.jpg: colour image not found"):
        reader.get_frame(5)
    for i in (0, 1, 3, 4, 6, 7):
        reader.get_frame(i)


def test_bad_poses_lines(export: Path, tmp_path: Path) -> None:
    root = copy_of(export, tmp_path)
    path = root / "poses.txt"
    lines = path.read_text().splitlines()
    for bad, message in (
        ("000001 1 2 3 4 5", r"poses\.txt:4: expected '<name>' then 7 .* got 5"),
        ("000001 1 2 3 0 0 0 x", r"poses\.txt:4: not a number"),
        ("000001 1 2 3 0 0 0 0", r"poses\.txt:4: quaternion"),
        ("000000 1 2 3 0 0 0 1", r"poses\.txt:4: frame '000000' is already listed on line 3"),
    ):
        path.write_text("\n".join([*lines[:3], bad, *lines[4:]]) + "\n")
        with pytest.raises(InputError, match=message):
            Folder(root)
    # a matrix that is not rigid fails only its frame, naming file and line
    path.write_text("\n".join([*lines[:3], "000001 " + " ".join(["2"] * 16), *lines[4:]]) + "\n")
    reader = Folder(root)
    with pytest.raises(InputError, match=r"poses\.txt:4 \(frame '000001'\): last row"):
        reader.get_frame(1)
    reader.get_frame(2)


def test_config_and_intrinsics_variants(
    scene: SyntheticScene, export: Path, tmp_path: Path
) -> None:
    root = copy_of(export, tmp_path)
    k = scene.get_frame(0).camera.intrinsics
    (root / "intrinsics.txt").write_text(
        f"# fx fy cx cy\n{k[0, 0]} {k[1, 1]} {k[0, 2]} {k[1, 2]}\n"
    )
    reader = Folder(root)  # size from the first depth image
    assert reader.depth_size == (160, 120)
    np.testing.assert_array_equal(reader.intrinsics, k)
    (root / "intrinsics.txt").write_text(" ".join(map(str, k.ravel())) + "\n")
    np.testing.assert_array_equal(Folder(root).intrinsics, k)
    (root / "intrinsics.txt").write_text(f"{k[0, 0]} {k[1, 1]} {k[0, 2]} {k[1, 2]} 320 240\n")
    with pytest.raises(InputError, match="160x120 but the calibration is 320x240"):
        Folder(root)
    (root / "intrinsics.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match="got 3 numbers"):
        Folder(root)
    shutil.copy(export / "intrinsics.txt", root / "intrinsics.txt")
    (root / "config.yaml").write_text("depth_scale: 1000\npose_conventoin: opengl\n")
    with pytest.raises(InputError, match=r"unknown key\(s\) \['pose_conventoin'\]"):
        Folder(root)
    (root / "config.yaml").write_text("pose_convention: blender\n")
    with pytest.raises(InputError, match=r"config\.yaml: pose_convention must be one of"):
        Folder(root)
    (root / "config.yaml").unlink()  # all defaults: opencv, camera_to_world, millimetres
    check_frames(Folder(root), scene, 0.5e-3 + 1e-6)
    with pytest.raises(InputError, match="dataset.pose_type must be one of"):
        Folder(root, pose_type="c2w")


def test_root_and_scene_errors(export: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="needs a folder"):
        Folder(None)
    with pytest.raises(InputError, match="is not a folder"):
        Folder(tmp_path / "missing")
    with pytest.raises(InputError, match="dataset.scene does not apply"):
        Folder(export, scene=0)
    with pytest.raises(InputError, match="poses.txt not found"):
        Folder(tmp_path)
