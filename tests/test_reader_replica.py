"""The NICE-SLAM Replica reader and writer: round trips of exports, calibration sources, errors."""

from __future__ import annotations

import json
import logging
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from uniffield.data.export import export_scene
from uniffield.data.replica import REPLICA_DEPTH_SCALE, Replica, export_replica
from uniffield.data.synthetic import SyntheticScene
from uniffield.errors import InputError
from uniffield.types import RGBDFrame

#: Depth quantisation of the layout: half a raw unit, metres.
HALF_UNIT = 0.5 / REPLICA_DEPTH_SCALE + 1e-6


@pytest.fixture(scope="module")
def export(scene: SyntheticScene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_replica(scene, tmp_path_factory.mktemp("replica") / "room0")


def copy_of(export: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(export, tmp_path / "room0"))


def check_frames(reader: Replica, scene: SyntheticScene, indices: list[int], jpg: bool) -> None:
    assert len(reader) == len(indices)
    for n, i in enumerate(indices):
        got, ref = reader.get_frame(n), scene.get_frame(i)
        assert got.frame_id == f"frame{i:06d}"
        np.testing.assert_allclose(got.camera.pose, ref.camera.pose, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(got.camera.intrinsics, ref.camera.intrinsics)
        np.testing.assert_array_equal(got.valid_depth, ref.valid_depth)
        ok = ref.valid_depth
        assert np.abs(got.depth[ok] - ref.depth[ok]).max() <= HALF_UNIT
        diff = np.abs(got.rgb.astype(int) - ref.rgb.astype(int))
        if jpg:  # JPEG quality 95: small on average, larger only at edges
            assert diff.mean() < 3.0, diff.mean()
        else:
            assert diff.max() == 0


def test_roundtrip_jpg_and_png(scene: SyntheticScene, export: Path, tmp_path: Path) -> None:
    assert sorted(p.name for p in export.iterdir()) == ["cam_params.json", "results", "traj.txt"]
    assert (export / "results" / "frame000007.jpg").is_file()
    assert (export / "results" / "depth000007.png").is_file()
    reader = Replica(export)
    assert reader.name == "replica-room0" and reader.depth_scale == REPLICA_DEPTH_SCALE
    check_frames(reader, scene, list(range(8)), jpg=True)
    png = export_replica(scene, tmp_path / "office1", color_format="png", stride=2)
    check_frames(Replica(png), scene, [0, 2, 4, 6], jpg=False)
    check_frames(Replica(png, max_frames=2, stride=2), scene, [0, 4], jpg=False)


def test_replica_folder_with_scenes(scene: SyntheticScene, export: Path, tmp_path: Path) -> None:
    replica = tmp_path / "Replica"
    replica.mkdir()
    shutil.copytree(export, replica / "room0")
    shutil.copytree(export, replica / "office0")
    (replica / "cam_params.json").write_text((export / "cam_params.json").read_text())
    (replica / "office0" / "cam_params.json").unlink()  # read from the Replica folder instead
    assert Replica(replica, scene="room0").name == "replica-room0"
    reader = Replica(replica, scene=0)  # sorted: office0, room0
    assert reader.name == "replica-office0"
    np.testing.assert_array_equal(reader.intrinsics, scene.get_frame(0).camera.intrinsics)
    assert Replica(replica).name == "replica-office0"  # scene: null picks the first
    with pytest.raises(InputError, match="no .kitchen. in"):
        Replica(replica, scene="kitchen")
    with pytest.raises(InputError, match="out of range"):
        Replica(replica, scene=2)
    with pytest.raises(InputError, match="do not apply"):
        Replica(replica / "room0", scene="office0")


def test_calibration_sources(scene: SyntheticScene, export: Path, tmp_path: Path) -> None:
    root = copy_of(export, tmp_path)
    (root / "cam_params.json").unlink()
    # NICE-SLAM's fixed camera is 1200x680: the 160x120 export needs its own calibration
    with (
        pytest.warns(UserWarning, match="no cam_params.json file found"),
        pytest.raises(InputError, match=r"160x120 but the calibration is 1200x680 \(NICE-SLAM"),
    ):
        Replica(root)
    k = scene.get_frame(0).camera.intrinsics
    keys = {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2], "width": 160, "height": 120}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # all six keys given: no file needed, nothing to warn
        np.testing.assert_array_equal(Replica(root, **keys).intrinsics, k)
    # explicit keys win over cam_params.json
    cam = json.loads((export / "cam_params.json").read_text())
    assert cam["camera"]["scale"] == REPLICA_DEPTH_SCALE and cam["camera"]["w"] == 160
    (root / "cam_params.json").write_text(json.dumps(cam))
    reader = Replica(root, fx=100.0, depth_scale=1000.0)
    assert reader.intrinsics[0, 0] == 100.0 and reader.intrinsics[1, 1] == k[1, 1]
    assert reader.depth_scale == 1000.0
    cam["camera"]["fx"] = "six hundred"
    (root / "cam_params.json").write_text(json.dumps(cam))
    with pytest.raises(InputError, match="camera.fx is not a number"):
        Replica(root)


def test_traj_line_with_wrong_values(export: Path, tmp_path: Path) -> None:
    root = copy_of(export, tmp_path)
    lines = (root / "traj.txt").read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:12])
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"traj\.txt:3: expected 16 numbers.*got 12"):
        Replica(root)
    lines[2] = lines[3].replace(lines[3].split()[0], "nan?", 1)
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"traj\.txt:3: not a number"):
        Replica(root)


def test_count_mismatches(export: Path, tmp_path: Path) -> None:
    root = copy_of(export, tmp_path)
    lines = (root / "traj.txt").read_text().splitlines()
    (root / "traj.txt").write_text("\n".join(lines[:-1]) + "\n")
    # more images than poses: refused, naming both counts and both places
    with pytest.raises(InputError, match="8 frames .* but only 7 poses in") as err:
        Replica(root)
    assert str(root / "traj.txt") in str(err.value) and str(root / "results") in str(err.value)
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    (root / "results" / "depth000004.png").rename(root / "results" / "depth000009.png")
    with pytest.raises(InputError, match=r"frame numbers differ \(e.g. \[4, 9\]\)"):
        Replica(root)
    (root / "results" / "frame000001.jpg").unlink()
    with pytest.raises(InputError, match="7 colour images, 8 depth images and 8 poses"):
        Replica(root)


def test_depth_range_is_ten_metres(tmp_path: Path) -> None:
    class Far(SyntheticScene):
        def get_frame(self, index: int) -> RGBDFrame:
            f = super().get_frame(index)
            f.depth[0, :4] = 10.5  # beyond 65535 / 6553.5 = 10 m
            f.depth[1, :4] = 0.0
            return f

    far = Far("test", 0, num_frames=2, width=160, height=120, root=tmp_path / "s")
    with pytest.warns(UserWarning, match="8 depth values in 2 frame.*max 10 m"):
        root = export_scene(far, tmp_path / "far", "replica")
    got = Replica(root).get_frame(0)
    assert (got.depth[:2, :4] == 0).all() and got.valid_depth[2:].any()


def test_root_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="needs a scene folder"):
        Replica(None)
    with pytest.raises(InputError, match="is not a folder"):
        Replica(tmp_path / "missing")
    with pytest.raises(InputError, match="neither a Replica scene folder"):
        Replica(tmp_path)


def test_fewer_images_than_trajectory_lines(
    scene: SyntheticScene, export: Path, tmp_path: Path
) -> None:
    """Issue #12: NICE-SLAM pairs image i with traj.txt line i; extra lines are ignored."""
    root = copy_of(export, tmp_path)
    for i in (5, 6, 7):  # keep frames 0..4 of the 8 trajectory lines
        (root / "results" / f"frame{i:06d}.jpg").unlink()
        (root / "results" / f"depth{i:06d}.png").unlink()
    with pytest.warns(UserWarning, match="ignoring the last 3 trajectory lines") as rec:
        reader = Replica(root)
    assert len(rec) == 1, [str(w.message) for w in rec]  # one warning
    assert "8 poses for 5 frames" in str(rec[0].message) and "not 0.." not in str(rec[0].message)
    assert len(reader) == 5 and reader.ignored_poses == 3
    traj = np.loadtxt(root / "traj.txt").reshape(-1, 4, 4)
    for n in range(5):
        assert reader.records[n].frame_id == f"frame{n:06d}"
        np.testing.assert_array_equal(reader.records[n].pose, traj[n])
    check_frames(reader, scene, list(range(5)), jpg=True)
    # numbers with a gap: still paired by position, and the warning says so
    (root / "results" / "frame000002.jpg").unlink()
    (root / "results" / "depth000002.png").unlink()
    with pytest.warns(UserWarning, match=r"ignoring the last 4 .*not 0\.\.3 \(they run 0\.\.4\)"):
        gap = Replica(root)
    assert len(gap) == 4
    np.testing.assert_array_equal(gap.records[2].pose, traj[2])  # frame000003 <-> line 3 (index 2)
    # a trajectory of the same length as the images: no warning
    (root / "traj.txt").write_text("\n".join((root / "traj.txt").read_text().splitlines()[:4]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(Replica(root)) == 4 and Replica(root).ignored_poses == 0


def test_missing_cam_params_warns_with_searched_paths_or_strict_raises(
    export: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = copy_of(export, tmp_path)
    cam = root / "cam_params.json"
    keys = {"width": 160, "height": 120, "cx": 79.5, "cy": 59.5}  # fx, fy: the default 600
    with caplog.at_level(logging.INFO, logger="uniffield"):
        Replica(root, **keys)
    assert f"cam_params.json read from {cam}" in caplog.text
    cam.unlink()
    searched = [str(cam), str(tmp_path / "cam_params.json")]
    with pytest.warns(UserWarning, match="no cam_params.json file found") as rec:
        reader = Replica(root, **keys)
    text = str(rec[0].message)
    assert all(p in text for p in searched), text
    assert "width=160 height=120 fx=600.0 fy=600.0 cx=79.5 cy=59.5 depth_scale=6553.5" in text
    assert reader.intrinsics[0, 0] == 600.0
    with pytest.raises(InputError, match="dataset.strict=true") as err:
        Replica(root, strict=True, **keys)
    assert all(p in str(err.value) for p in searched)
