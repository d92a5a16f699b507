"""The bad-input list of the real-data issue, one test each, on the reader core all readers share.

Each case goes through a real reader (7-Scenes layout, exported from a synthetic scene) and checks
the error names the file and the reason; streaming skips such frames (tests/test_pipeline.py).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from uniffield.data.export import export_scene
from uniffield.data.sevenscenes import SevenScenes
from uniffield.errors import InputError


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from uniffield.data.synthetic import SyntheticScene

    tmp = tmp_path_factory.mktemp("bad")
    scene = SyntheticScene("test", 5, num_frames=4, width=64, height=48, root=tmp / "cache")
    return export_scene(scene, tmp / "clean", "sevenscenes")


@pytest.fixture
def root(clean: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(clean, tmp_path / "seq"))


def _pose(root: Path, i: int) -> Path:
    return root / f"frame-{i:06d}.pose.txt"


def test_missing_image_and_depth_files(root: Path) -> None:
    (root / "frame-000001.color.png").unlink()
    (root / "frame-000002.depth.png").unlink()
    scene = SevenScenes(root)
    with pytest.raises(InputError, match=r"frame-000001\.color\.jpg: colour image not found"):
        scene.get_frame(1)
    with pytest.raises(InputError, match=r"frame-000002\.depth\.png: depth image not found"):
        scene.get_frame(2)
    scene.get_frame(0)  # the others are unaffected


def test_unreadable_files(root: Path) -> None:
    (root / "frame-000001.color.png").write_bytes(b"\x89PNG broken")
    (root / "frame-000002.depth.png").write_bytes(b"")
    scene = SevenScenes(root)
    with pytest.raises(InputError, match=r"frame-000001\.color\.png: cannot read colour image"):
        scene.get_frame(1)
    with pytest.raises(InputError, match=r"frame-000002\.depth\.png: cannot read depth image"):
        scene.get_frame(2)


@pytest.mark.parametrize(
    ("pose", "message"),
    [
        ("nan 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1", "NaN or inf"),
        ("1 0 0 inf 0 1 0 0 0 0 1 0 0 0 0 1", "NaN or inf"),
        ("2 0 0 0 0 2 0 0 0 0 2 0 0 0 0 1", "without scale or shear"),
        ("1 0.4 0 0 0 1 0 0 0 0 1 0 0 0 0 1", "not a rotation"),
        ("-1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1", "det = -1"),
    ],
)
def test_non_rigid_poses(root: Path, pose: str, message: str) -> None:
    _pose(root, 1).write_text(pose)
    with pytest.raises(InputError, match=rf"frame-000001\.pose\.txt: .*{message}"):
        SevenScenes(root).get_frame(1)


def test_pose_file_with_wrong_number_of_values(root: Path) -> None:
    _pose(root, 3).write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(InputError, match=r"frame-000003\.pose\.txt: expected 16 values .*found 12"):
        SevenScenes(root).get_frame(3)


def test_depth_in_the_wrong_unit_warns(root: Path) -> None:
    with pytest.warns(UserWarning, match=r"median depth is .* implausible.*depth_scale=1\b"):
        SevenScenes(root, depth_scale=1.0).get_frame(0)  # millimetres read as metres
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the right unit gives no warning
        SevenScenes(root).get_frame(0)


def test_all_zero_depth(root: Path) -> None:
    Image.fromarray(np.zeros((48, 64), np.uint16)).save(root / "frame-000002.depth.png")
    with pytest.raises(InputError, match=r"frame-000002\.depth\.png: no valid depth pixel"):
        SevenScenes(root).get_frame(2)


def test_principal_point_outside_the_image(root: Path) -> None:
    (root / "camera-intrinsics.txt").write_text("50 0 400\n0 50 24\n0 0 1\n")
    with pytest.raises(InputError, match=r"principal point \(400\.0, 24\.0\) lies outside"):
        SevenScenes(root)


def test_images_of_unexpected_size(root: Path) -> None:
    Image.fromarray(np.full((24, 32), 1000, np.uint16)).save(root / "frame-000001.depth.png")
    with pytest.raises(
        InputError,
        match=r"frame-000001\.depth\.png: depth image is 32x24, "
        r"expected 64x48",
    ):
        SevenScenes(root).get_frame(1)


def test_colour_and_depth_counts_differ(tmp_path: Path) -> None:
    from uniffield.data.files import check_counts

    with pytest.raises(InputError, match="3 colour images but 2 depth images"):
        check_counts(tmp_path, 3, 2)


def test_no_frames_at_all(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="neither a 7-Scenes sequence"):
        SevenScenes(tmp_path)
    with pytest.raises(InputError, match="is not a folder"):
        SevenScenes(tmp_path / "nope")
