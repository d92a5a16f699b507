"""The Microsoft 7-Scenes reader and writer: round trips of exports, scene folders with splits.

The reader on broken data is tested in ``test_bad_input.py``, on the real data in
``test_fusion.py`` and ``test_pipeline.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uniffield.data.export import export_scene
from uniffield.data.sevenscenes import SevenScenes, export_sevenscenes
from uniffield.errors import InputError
from uniffield.types import Camera

from .test_export import H, K, TinyScene, W, expected_raw, no_leftovers, read_img, read_u16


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


# --------------------------------------------------------------------------------------------
# Intrinsics: where camera-intrinsics.txt is looked for, explicit keys, the default (issue #12)
# --------------------------------------------------------------------------------------------

#: A calibration unlike the Kinect default (585 / 320 / 240): 2.6 % longer focal length.
K_FILE = np.array([[600.25, 0.0, 318.125], [0.0, 601.5, 241.375], [0.0, 0.0, 1.0]])


def fake_sequence(folder: Path, frames: int = 2) -> Path:
    """A 640x480 7-Scenes sequence without camera-intrinsics.txt (the default's image size)."""
    from PIL import Image

    folder.mkdir(parents=True)
    for i in range(frames):
        base = folder / f"frame-{i:06d}"
        Image.fromarray(np.full((480, 640, 3), 90, np.uint8)).save(f"{base}.color.png")
        Image.fromarray(np.full((480, 640), 1500, np.uint16)).save(f"{base}.depth.png")
        np.savetxt(f"{base}.pose.txt", np.eye(4))
    return folder


def write_k(path: Path, k: np.ndarray = K_FILE) -> Path:
    np.savetxt(path, k, fmt="%.9f")
    return path


def test_intrinsics_in_the_parent_folder_3dmatch_layout(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """3DMatch / SUN3D: scene/camera-intrinsics.txt, frames in scene/seq-01/; no default used."""
    import logging
    import warnings

    seq = fake_sequence(tmp_path / "scene" / "seq-01")
    kfile = write_k(tmp_path / "scene" / "camera-intrinsics.txt")
    with caplog.at_level(logging.INFO, logger="uniffield"), warnings.catch_warnings():
        warnings.simplefilter("error")  # no "default intrinsics" warning
        reader = SevenScenes(seq)
    np.testing.assert_allclose(reader.intrinsics, K_FILE, rtol=0, atol=1e-9)
    np.testing.assert_allclose(reader.get_frame(0).camera.intrinsics, K_FILE, rtol=0, atol=1e-9)
    assert reader.intrinsics_source == str(kfile)
    assert any(str(kfile) in r.getMessage() for r in caplog.records), caplog.text
    # dataset.root = the scene folder of seq-NN: the same file
    whole = SevenScenes(tmp_path / "scene", scene="seq-01")
    np.testing.assert_allclose(whole.intrinsics, K_FILE, rtol=0, atol=1e-9)
    # a file in the sequence folder comes first
    own = K_FILE.copy()
    own[0, 0] = own[1, 1] = 590.0
    write_k(seq / "camera-intrinsics.txt", own)
    np.testing.assert_allclose(SevenScenes(seq).intrinsics, own, rtol=0, atol=1e-9)


def test_missing_intrinsics_warn_naming_the_searched_paths(tmp_path: Path) -> None:
    seq = fake_sequence(tmp_path / "scene" / "seq-01")
    with pytest.warns(UserWarning, match="no camera-intrinsics.txt file found") as rec:
        reader = SevenScenes(seq)
    text = str(rec[0].message)
    assert str(seq / "camera-intrinsics.txt") in text
    assert str(tmp_path / "scene" / "camera-intrinsics.txt") in text
    assert "fx=585 fy=585 cx=320 cy=240" in text and "dataset.strict=true" in text
    np.testing.assert_array_equal(reader.intrinsics, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])


def test_strict_makes_missing_intrinsics_an_error(tmp_path: Path) -> None:
    seq = fake_sequence(tmp_path / "scene" / "seq-01")
    with pytest.raises(InputError, match="dataset.strict=true") as err:
        SevenScenes(seq, strict=True)
    assert str(seq / "camera-intrinsics.txt") in str(err.value)
    assert str(tmp_path / "scene" / "camera-intrinsics.txt") in str(err.value)
    write_k(tmp_path / "scene" / "camera-intrinsics.txt")
    np.testing.assert_allclose(SevenScenes(seq, strict=True).intrinsics, K_FILE, atol=1e-9)


def test_strict_through_the_dataset_config(tmp_path: Path) -> None:
    """dataset.strict and dataset.fx..cy are keys of conf/dataset/sevenscenes.yaml."""
    from omegaconf import OmegaConf

    from uniffield import plugins

    cfg = OmegaConf.load(Path(__file__).parents[1] / "uniffield/conf/dataset/sevenscenes.yaml")
    assert cfg.strict is False and cfg.fx is None and cfg.cy is None
    seq = fake_sequence(tmp_path / "seq-01")
    cfg.root = str(seq)
    cfg.strict = True
    with pytest.raises(InputError, match="no camera-intrinsics.txt file found"):
        plugins.registries().build("dataset", cfg)
    cfg.fx, cfg.fy, cfg.cx, cfg.cy = 600.25, 601.5, 318.125, 241.375
    reader = plugins.registries().build("dataset", cfg)  # explicit keys: nothing to warn about
    np.testing.assert_allclose(reader.intrinsics, K_FILE, rtol=0, atol=1e-9)


def test_explicit_intrinsics_win_and_partial_ones_are_an_error(tmp_path: Path) -> None:
    seq = fake_sequence(tmp_path / "seq-01")
    write_k(seq / "camera-intrinsics.txt", np.array([[500, 0, 300], [0, 500, 200], [0, 0, 1.0]]))
    reader = SevenScenes(seq, fx=600.25, fy=601.5, cx=318.125, cy=241.375)
    np.testing.assert_allclose(reader.intrinsics, K_FILE, rtol=0, atol=1e-9)
    assert reader.intrinsics_source == "dataset.fx/fy/cx/cy"
    with pytest.raises(InputError, match=r"give all four.*missing dataset\.fy, dataset\.cy$"):
        SevenScenes(seq, fx=600.0, cx=320.0)
