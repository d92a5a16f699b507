"""The Redwood / Open3D reconstruction-system reader and writer: round trips of exports, errors."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from uniffield.data.redwood import PRIMESENSE_DEFAULT, Redwood, export_redwood, read_log
from uniffield.data.synthetic import SyntheticScene
from uniffield.errors import InputError


@pytest.fixture(scope="module")
def export(scene: SyntheticScene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_redwood(scene, tmp_path_factory.mktemp("rw") / "scan")


def copy_of(export: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(export, tmp_path / "scan"))


def assert_same_frames(reader: Redwood, scene: SyntheticScene, indices: list[int]) -> None:
    assert len(reader) == len(indices)
    for n, i in enumerate(indices):
        got, ref = reader.get_frame(n), scene.get_frame(i)
        assert got.frame_id == f"{i:06d}"
        np.testing.assert_allclose(got.camera.pose, ref.camera.pose, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(got.camera.intrinsics, ref.camera.intrinsics)
        np.testing.assert_array_equal(got.valid_depth, ref.valid_depth)
        ok = ref.valid_depth
        assert np.abs(got.depth[ok] - ref.depth[ok]).max() <= 0.5e-3 + 1e-6  # millimetres
        np.testing.assert_array_equal(got.rgb, ref.rgb)


def test_roundtrip(scene: SyntheticScene, export: Path) -> None:
    assert sorted(p.name for p in export.iterdir()) == [
        "camera_intrinsic.json",
        "depth",
        "image",
        "trajectory.log",
    ]
    reader = Redwood(export)
    assert reader.name == "redwood-scan"
    assert_same_frames(reader, scene, list(range(8)))
    assert_same_frames(Redwood(str(export), stride=3, max_frames=2), scene, [0, 3])


def test_files_written_by_open3d_are_read(scene: SyntheticScene, tmp_path: Path) -> None:
    """Open3D's own .log writer (it stores extrinsic^-1) and intrinsic JSON give the same poses."""
    import open3d as o3d

    root = export_redwood(scene, tmp_path / "scan", color_format="jpg")
    for f in ("trajectory.log", "camera_intrinsic.json"):
        (root / f).unlink()
    cam = scene.get_frame(0).camera
    intr = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.intrinsics)
    traj = o3d.camera.PinholeCameraTrajectory()
    params = []
    for i in range(len(scene)):
        p = o3d.camera.PinholeCameraParameters()
        p.intrinsic = intr
        p.extrinsic = scene.get_frame(i).camera.world_to_camera
        params.append(p)
    traj.parameters = params
    assert o3d.io.write_pinhole_camera_trajectory(str(root / "scan.log"), traj)
    assert o3d.io.write_pinhole_camera_intrinsic(str(tmp_path / "cam.json"), intr)
    reader = Redwood(root, intrinsics=tmp_path / "cam.json")
    np.testing.assert_array_equal(reader.intrinsics, cam.intrinsics)
    for i in range(len(scene)):
        got = reader.get_frame(i)
        np.testing.assert_allclose(got.camera.pose, scene.get_frame(i).camera.pose, atol=1e-5)
        assert got.rgb.shape == (120, 160, 3)  # jpg colour
    back = o3d.io.read_pinhole_camera_trajectory(str(root / "scan.log"))
    assert len(back.parameters) == len(read_log(root / "scan.log"))


def test_count_mismatch_names_all_three_counts(export: Path, tmp_path: Path) -> None:
    root = copy_of(export, tmp_path)
    (root / "depth" / "000003.png").unlink()
    with pytest.raises(InputError, match="8 colour images, 7 depth images and 8 poses"):
        Redwood(root)


def test_malformed_log_names_file_and_line(export: Path, tmp_path: Path) -> None:
    root = copy_of(export, tmp_path)
    log = root / "trajectory.log"
    lines = log.read_text().splitlines()
    lines[7] = "0.5 0.5 0.5"  # second block, second matrix row
    log.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"trajectory\.log:8: expected a matrix row of 4"):
        Redwood(root)
    log.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(InputError, match="not a multiple of 5"):
        Redwood(root)
    lines[5] = "1 1"
    log.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"trajectory\.log:6: expected a block's metadata"):
        Redwood(root)


def test_default_intrinsics_and_size_check(export: Path, tmp_path: Path) -> None:
    root = copy_of(export, tmp_path)
    (root / "camera_intrinsic.json").unlink()
    with (
        pytest.warns(UserWarning, match="PrimeSense calibration") as rec,
        pytest.raises(InputError, match=r"160x120 but the calibration is 640x480"),
    ):
        Redwood(root)
    text = str(rec[0].message)
    assert f"searched {root / 'camera_intrinsic.json'})" in text, text
    assert "640x480, fx=525 fy=525 cx=319.5 cy=239.5" in text
    with pytest.raises(InputError, match="no camera_intrinsic.json file found") as err:
        Redwood(root, strict=True)
    assert str(root / "camera_intrinsic.json") in str(err.value)
    assert "dataset.strict=true" in str(err.value)
    np.testing.assert_array_equal(PRIMESENSE_DEFAULT[0], [525.0, 0.0, 319.5])


def test_row_major_intrinsic_json_is_recognised(scene: SyntheticScene, export: Path) -> None:
    k = scene.get_frame(0).camera.intrinsics
    path = export.parent / "row_major.json"
    path.write_text(
        json.dumps({"width": 160, "height": 120, "intrinsic_matrix": k.ravel().tolist()})
    )
    with pytest.warns(UserWarning, match="row-major"):
        reader = Redwood(export, intrinsics=path)
    np.testing.assert_array_equal(reader.intrinsics, k)


def test_numeric_sort_folder_aliases_and_trajectory_choice(export: Path, tmp_path: Path) -> None:
    root = copy_of(export, tmp_path)
    (root / "image").rename(root / "color")
    for sub in ("color", "depth"):
        for p in (root / sub).iterdir():
            p.rename(p.with_name(f"f{int(p.stem)}{p.suffix}"))  # f0 ... f7
    # 2 extra frames f10 and f11: a text sort would put them between f1 and f2
    for sub in ("color", "depth"):
        for a, b in (("f0", "f10"), ("f1", "f11")):
            shutil.copy(root / sub / f"{a}.png", root / sub / f"{b}.png")
    log = (root / "trajectory.log").read_text().splitlines()
    (root / "trajectory.log").write_text("\n".join(log + log[:10]) + "\n")
    (root / "other.log").write_text("")  # trajectory.log is chosen over it (test below)
    reader = Redwood(root, trajectory="trajectory.log")
    assert [r.frame_id for r in reader.records] == [f"f{i}" for i in (*range(8), 10, 11)]


def test_root_and_scene_errors(export: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="needs a folder"):
        Redwood(None)
    with pytest.raises(InputError, match="is not a folder"):
        Redwood(tmp_path / "missing")
    with pytest.raises(InputError, match="dataset.scene does not apply"):
        Redwood(export, scene=1)
    with pytest.raises(InputError, match="no colour folder"):
        Redwood(tmp_path)


def _logs(root: Path, *names: str) -> str:
    """Replace the folder's .log files by ``names``; the first holds the real trajectory."""
    good = (root / "trajectory.log").read_text()
    for p in root.glob("*.log"):
        p.unlink()
    for n, name in enumerate(names):
        (root / name).write_text(good if n == 0 else "not a trajectory\n")
    return good


@pytest.mark.parametrize(
    ("names", "others"),
    [
        # the first name is the one that must be chosen; the others are decoys
        (("trajectory.log", "other.log"), ["other.log"]),
        (("scan.log", "trajectory.log", "traj.log"), ["traj.log", "trajectory.log"]),
        (("traj.log", "odometry.log", "scan-odometry.log"), ["odometry.log", "scan-odometry.log"]),
        (("livingroom1-traj.log", "odometry.log"), ["odometry.log"]),
        (("anything.log",), []),
    ],
)
def test_trajectory_chosen_among_several_logs(
    export: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture, names: tuple, others: list
) -> None:
    """Issue #12: <scene>.log, trajectory.log, traj.log, *-traj.log, then a lone .log."""
    root = copy_of(export, tmp_path)
    _logs(root, *names)
    with caplog.at_level(logging.INFO, logger="uniffield"):
        reader = Redwood(root)
    assert reader.trajectory_path == root / names[0]
    msg = [r.getMessage() for r in caplog.records if "Redwood: trajectory" in r.getMessage()]
    assert len(msg) == 1 and str(root / names[0]) in msg[0], caplog.text
    if others:
        assert msg[0].endswith(f"also present, not used: {', '.join(others)}"), msg[0]
    else:
        assert "also present" not in msg[0]
    assert len(reader) == 8


@pytest.mark.parametrize(
    ("names", "tied"),
    [
        (("a-traj.log", "b-traj.log", "odometry.log"), "['a-traj.log', 'b-traj.log'] all match"),
        (("one.log", "two.log"), "['one.log', 'two.log'] all are .log files of no usual name"),
    ],
)
def test_ambiguous_trajectory_is_an_error(
    export: Path, tmp_path: Path, names: tuple, tied: str
) -> None:
    root = copy_of(export, tmp_path)
    _logs(root, *names)
    with pytest.raises(InputError, match="cannot choose the trajectory") as err:
        Redwood(root)
    assert tied in str(err.value) and "set dataset.trajectory=PATH" in str(err.value)
    assert len(Redwood(root, trajectory=names[0])) == 8  # the key settles it
    for p in root.glob("*.log"):
        p.unlink()
    with pytest.raises(InputError, match="no .log trajectory"):
        Redwood(root)
