"""Tests of what the exports share: the dispatcher :mod:`uniffield.data.export`, the atomic
target folder, overwrite refusal and the writer machinery of :mod:`uniffield.data.writing`.

Each layout's round trip (its writer read back by its reader) is tested with the reader, in
``test_reader_<layout>.py``; :class:`TinyScene` and the read-back helpers here serve them too.
"""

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
    ExportExistsError,
    depth_to_uint16,
    export_scannet,
    export_scene,
    export_sevenscenes,
    export_tum,
    tum_timestamps,
)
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


def parse_list(path: Path) -> list[tuple[str, str]]:
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    assert lines[0].startswith("#")
    return [tuple(ln.split()) for ln in lines if not ln.startswith("#")]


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


def test_dispatcher_reexports_the_writers() -> None:
    """Each writer lives with its reader; the dispatcher's names are the very same objects."""
    from uniffield.data import export, folder, redwood, replica, scannet, sevenscenes, tum, writing

    for module in (folder, redwood, replica, scannet, sevenscenes, tum):
        for name in dir(module):
            if name.startswith("export_"):
                assert getattr(export, name) is getattr(module, name), name
                assert LAYOUTS[name.removeprefix("export_")] is getattr(module, name)
    assert export.SCANNET_COLOR_SIZE is scannet.SCANNET_COLOR_SIZE
    for name in ("TUM_DEPTH_SCALE", "TUM_START_TIME", "TUM_DEPTH_OFFSET", "TUM_GT_OFFSET"):
        assert getattr(export, name) == getattr(tum, name), name
    assert export.tum_timestamps is tum.tum_timestamps
    assert export.ExportExistsError is writing.ExportExistsError
    assert export.depth_to_uint16 is writing.depth_to_uint16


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
