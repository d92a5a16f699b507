"""Fuzz tests: garbage and near-valid input to every reader and to the fusion entry point.

The outcome is always a valid result or our own error type with a message, never an unhandled
exception, and never a change to what was already fused.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from uniffield import plugins
from uniffield.backends.dense import DenseBackend
from uniffield.data.export import LAYOUTS, export_scene
from uniffield.errors import UniFFieldError
from uniffield.types import Camera, RGBDFrame, VoxelGrid

W, H = 32, 24
FUZZ = settings(
    max_examples=100,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,  # the same examples in every CI run
)


# ------------------------------------------------------------------ fusion entry point
def _state(backend: DenseBackend) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in backend.state_dict().items() if torch.is_tensor(v)}


@pytest.fixture(scope="module")
def fused_backend() -> DenseBackend:
    """A backend with one good frame in it: what fuzzed frames must never corrupt."""
    grid = VoxelGrid((-1.0, -1.0, 0.0), 0.1, (20, 20, 30))
    backend = DenseBackend(grid, depth_max=3.0)
    k = Camera.from_fov(W, H, 30.0)
    good = RGBDFrame(
        np.full((H, W, 3), 128, np.uint8), np.full((H, W), 2.0, np.float32), Camera(k, W, H)
    )
    backend.integrate(good)
    return backend


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=32)
depths = hnp.arrays(
    np.float32,
    st.sampled_from([(H, W)] * 5 + [(H, W + 1), (1, 1), (0, W)]),  # mostly near-valid
    elements=st.one_of(st.floats(0.0, 5.0, width=32), finite_or_not),
)
rigid = st.builds(
    lambda a, t: _rigid(a, t),
    st.tuples(*[st.floats(-np.pi, np.pi)] * 3),
    st.tuples(*[st.floats(-1, 1)] * 3),
)
poses = st.one_of(
    st.just(np.eye(4)),
    rigid,
    rigid,
    rigid,
    hnp.arrays(np.float64, (4, 4), elements=st.floats(-2, 2)),
)


def _rigid(angles: tuple[float, float, float], t: tuple[float, float, float]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    p = np.eye(4)
    p[:3, :3] = Rotation.from_euler("xyz", angles).as_matrix()
    p[:3, 3] = t
    return p


@settings(FUZZ, max_examples=300)
@given(
    depth=depths,
    pose=poses,
    focal=st.one_of(st.floats(1.0, 100.0), st.floats(1.0, 100.0), finite_or_not),
    rgb_shape=st.sampled_from([(H, W, 3)] * 3 + [(2 * H, 2 * W, 3), (H, W, 4), (H, W)]),
    rgb_dtype=st.sampled_from([np.uint8] * 4 + [np.float32]),
)
def test_fusion_never_corrupts(fused_backend, depth, pose, focal, rgb_shape, rgb_dtype) -> None:
    before = _state(fused_backend)
    n_before = fused_backend.frames_integrated
    try:
        cam = Camera(Camera.from_fov(W, H, focal), W, H, pose)
        frame = RGBDFrame(np.zeros(rgb_shape, rgb_dtype), depth, cam, "fuzz")
        fused_backend.integrate(frame)
    except UniFFieldError as e:
        event(f"refused: {type(e).__name__}")
        assert str(e)  # our errors always say something
        after = _state(fused_backend)
        for k, v in before.items():
            assert torch.equal(v, after[k]), f"a refused frame changed volume {k}"
        assert fused_backend.frames_integrated == n_before
    else:
        event("fused")
        tsdf, weight = fused_backend.tsdf(), fused_backend.weight()
        assert torch.isfinite(tsdf).all() and tsdf.abs().max() <= 1.0
        assert torch.isfinite(weight).all() and (weight >= 0).all()
        assert torch.isfinite(fused_backend.color()).all()


# ------------------------------------------------------------------ readers
def _readers() -> list[str]:
    regs = plugins.registries().dataset
    return sorted(name for name in LAYOUTS if name in regs and name != "synthetic")


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory: pytest.TempPathFactory):
    from uniffield.data.synthetic import SyntheticScene

    return SyntheticScene(
        "test", 4, num_frames=3, width=W, height=H, root=tmp_path_factory.mktemp("cache")
    )


MUTATIONS = ["truncate", "garbage", "delete", "numbers", "empty", "wrong_size_png", "lines"]


def _mutate(path: Path, kind: str, data: bytes, numbers: list[float]) -> None:
    from PIL import Image

    if kind == "truncate":
        raw = path.read_bytes()
        path.write_bytes(raw[: len(data) % max(len(raw), 1)])
    elif kind == "garbage":
        path.write_bytes(data)
    elif kind == "delete":
        path.unlink()
    elif kind == "numbers":
        path.write_text(" ".join(repr(x) for x in numbers))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "wrong_size_png":
        Image.fromarray(np.zeros((7, 5), np.uint16)).save(path, format="PNG")
    elif kind == "lines":  # drop or duplicate a line of a text file
        lines = path.read_bytes().splitlines(keepends=True)
        if lines:
            i = len(data) % len(lines)
            lines = lines[:i] + lines[i + 1 :] if numbers else lines + [lines[i]]
            path.write_bytes(b"".join(lines))


def _read_everything(layout: str, root: Path) -> None:
    """Build the reader and read every frame; only our own errors may come out."""
    try:
        scene = plugins.registries().build("dataset", {"name": layout, "root": str(root)})
    except UniFFieldError as e:
        assert str(e)
        return
    for i in range(len(scene)):
        try:
            frame = scene.get_frame(i)
        except UniFFieldError as e:
            assert str(e)
            continue
        assert isinstance(frame, RGBDFrame)
        frame.validate()


@pytest.mark.parametrize("layout", _readers())
@FUZZ
@given(
    which=st.integers(0, 10_000),
    kind=st.sampled_from(MUTATIONS),
    data=st.binary(max_size=64),
    numbers=st.lists(finite_or_not | st.floats(-10, 10), max_size=20),
)
def test_reader_survives_damaged_files(
    small_scene, tmp_path_factory, layout, which, kind, data, numbers
) -> None:
    base = tmp_path_factory.getbasetemp() / f"fuzz-{layout}"
    if not base.exists():
        export_scene(small_scene, base, layout)
    files = sorted(p for p in base.rglob("*") if p.is_file())
    target = files[which % len(files)]
    original = target.read_bytes()
    try:
        _mutate(target, kind, data, numbers)
        _read_everything(layout, base)
    finally:
        target.write_bytes(original)


@pytest.mark.parametrize("layout", _readers())
def test_reader_reads_its_clean_export(small_scene, tmp_path, layout) -> None:
    root = export_scene(small_scene, tmp_path / layout, layout)
    scene = plugins.registries().build("dataset", {"name": layout, "root": str(root)})
    assert len(scene) == len(small_scene)
    frame = scene.get_frame(0)
    np.testing.assert_allclose(frame.camera.pose, small_scene.get_frame(0).camera.pose, atol=1e-5)


def test_garbage_folder_is_refused_by_every_reader(tmp_path) -> None:
    (tmp_path / "junk.txt").write_text("not a data set")
    shutil.copy(tmp_path / "junk.txt", tmp_path / "rgb.txt")
    for layout in _readers():
        with pytest.raises(UniFFieldError):
            scene = plugins.registries().build("dataset", {"name": layout, "root": str(tmp_path)})
            scene.get_frame(0)
