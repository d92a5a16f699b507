"""Teacher fusion (uniffield.field.semantic): the teacher's features fused onto the observed
surface, blended into the field's feature answers, saved and loaded, and the fuse command's
``model.teacher_fusion`` switch."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from uniffield.errors import ConfigError, InputError
from uniffield.field import FeatureField
from uniffield.field.semantic import TeacherFusion, auto_stride, frame_feature_points
from uniffield.training.data import scene_grid

from .conftest import TINY


class PixelTeacher:
    """Full-resolution features that encode the pixel: ``[u / W, v / H, 1, 0]``."""

    dim = 4

    def features(self, frame):
        h, w = frame.rgb.shape[:2]
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        return np.stack([u / w, v / h, np.ones_like(u), np.zeros_like(u)])


class ConstTeacher:
    """The same unit feature at every pixel (a ``(dim, 3, 4)`` patch grid)."""

    def __init__(self, vec, dim: int = 4) -> None:
        self.dim = dim
        self.vec = np.asarray(vec, np.float32)

    def features(self, frame):
        return np.broadcast_to(self.vec[:, None, None], (self.dim, 3, 4)).copy()


class BadTeacher(ConstTeacher):
    def features(self, frame):
        return np.zeros((self.dim + 1, 3, 4), np.float32)


def _grid(model, scene):
    return scene_grid(scene, 0.12, model.refiner.multiple_of)


E1 = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
E2 = np.array([0.0, 1.0, 0.0, 0.0], np.float32)


def test_frame_points_take_the_feature_of_their_own_pixel(scene40) -> None:
    """Registered colour and depth: each point's feature is the teacher's at its source pixel,
    and the point lies at the pixel's depth along its ray."""
    frame = scene40.get_frame(0)
    pts, feats = frame_feature_points(frame, PixelTeacher(), stride=1)
    h, w = frame.depth.shape
    ok = np.isfinite(frame.depth) & (frame.depth > 0)
    assert pts.shape == (int(ok.sum()), 3) and feats.shape == (int(ok.sum()), 4)
    v, u = np.nonzero(ok)
    np.testing.assert_allclose(feats[:, 0].numpy() * w, u, atol=1e-3)
    np.testing.assert_allclose(feats[:, 1].numpy() * h, v, atol=1e-3)
    # back into the camera: z equals the depth
    pose = np.asarray(frame.camera.pose)
    cam = (pts.numpy() - pose[:3, 3]) @ pose[:3, :3]
    np.testing.assert_allclose(cam[:, 2], frame.depth[ok], rtol=1e-5)
    # a stride keeps every stride-th pixel's tile
    p2, f2 = frame_feature_points(frame, PixelTeacher(), stride=2)
    assert 0.2 * len(pts) < len(p2) < 0.3 * len(pts)
    assert auto_stride(120, 160) == 1 and auto_stride(480, 640) == 4


def test_fusion_means_counts_and_variance(tiny_model, scene40) -> None:
    """Two frames of two features: every voxel's mean is their count-weighted mean; the
    lookup at a voxel centre returns it, its count and its per-channel variance; far from the
    surface nothing is fused."""
    grid = _grid(tiny_model, scene40)
    fus = TeacherFusion(grid, 4, ConstTeacher(E1), subdivide=2)
    f0, f1 = scene40.get_frame(0), scene40.get_frame(2)
    n0 = fus.integrate(f0)
    fus.teacher = ConstTeacher(E2)
    n1 = fus.integrate(f1)
    assert n0 > 1000 and n1 > 1000 and fus.frames == 2
    assert float(fus.counts.sum()) == pytest.approx(n0 + n1)
    mean = fus.sums / fus.counts[:, None]
    np.testing.assert_allclose((mean[:, 0] + mean[:, 1]).numpy(), 1.0, atol=1e-5)
    assert bool((fus.keys[1:] > fus.keys[:-1]).all())
    # voxel centres of a few fused voxels
    nx, ny, nz = fus.dims
    k = fus.keys[:: max(1, len(fus) // 50)].contiguous()
    ijk = torch.stack([k // (ny * nz), (k // nz) % ny, k % nz], dim=1).double()
    centres = fus.lower + (ijk + 0.5) * fus.voxel_size
    feat, count, var = fus.lookup(centres)
    sel = torch.searchsorted(fus.keys, k)
    np.testing.assert_allclose(feat.numpy(), mean[sel].numpy(), atol=1e-5)
    np.testing.assert_allclose(count.numpy(), fus.counts[sel].numpy(), rtol=1e-5)
    expect = (1.0 - (mean[sel] ** 2).sum(dim=1)) / 4  # unit features: total variance 1 - |m|^2
    np.testing.assert_allclose(var.numpy(), expect.numpy(), atol=1e-5)
    far = torch.tensor([[1e3, 1e3, 1e3]], dtype=torch.float64)
    f_far, c_far, _ = fus.lookup(far)
    assert float(c_far[0]) == 0 and float(f_far.abs().sum()) == 0


def test_field_blends_fused_features_where_seen(tiny_model, scene40) -> None:
    """With a teacher attached, the field's features are the fused teacher's on the observed
    surface and the network's elsewhere; TSDF and colour are untouched; renders agree."""
    grid = _grid(tiny_model, scene40)
    plain = FeatureField(tiny_model, grid, chunk=16, block_size=4, config=TINY)
    fused = FeatureField(tiny_model, grid, chunk=16, block_size=4, config=TINY)
    fused.attach_teacher(ConstTeacher(E1))
    for i in (0, 10, 20):
        plain.integrate(scene40.get_frame(i))
        fused.integrate(scene40.get_frame(i))
    pts, _ = frame_feature_points(scene40.get_frame(10), ConstTeacher(E1), stride=4)
    far = torch.tensor(grid.lower, dtype=torch.float64)[None] + 0.06  # a corner: unseen
    p = torch.cat([pts, far]).numpy()
    a, b = plain.query(p), fused.query(p)
    for key in ("tsdf", "rgb", "tsdf_logvar", "rgb_logvar"):
        np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_allclose(b["feature"][:-1], np.broadcast_to(E1, (len(p) - 1, 4)), atol=1e-5)
    np.testing.assert_array_equal(b["feature"][-1], a["feature"][-1])
    assert (b["feature_logvar"][:-1] < np.log(1e-6)).all()  # one feature everywhere: no variance
    # renders: the rendered surface's pixels next to fused voxels carry the fused feature,
    # the others the network's
    cam = scene40.get_frame(10).color_camera
    maps = fused.render(cam, ["feature", "surface_depth"], fast=True)
    ref = plain.render(cam, ["feature", "surface_depth"], fast=True)
    np.testing.assert_array_equal(maps["surface_depth"], ref["surface_depth"])
    z = maps["surface_depth"][..., 0]
    hit = z > 0
    from uniffield.uncertainty.propagation import surface_points

    surf = torch.from_numpy(surface_points(z, hit, cam)[0])
    _, count, _ = fused.semantics.lookup(surf)
    seen = count.numpy() > 0
    assert seen.mean() > 0.05
    got = maps["feature"][hit]
    np.testing.assert_allclose(got[seen] @ E1, 1.0, atol=1e-5)
    np.testing.assert_array_equal(got[~seen], ref["feature"][hit][~seen])
    assert fused.memory_bytes > plain.memory_bytes


def test_save_load_and_integrating_without_the_teacher(tiny_model, scene40, tmp_path) -> None:
    grid = _grid(tiny_model, scene40)
    field = FeatureField(tiny_model, grid, chunk=16, block_size=4, config=TINY)
    field.attach_teacher(ConstTeacher(E1))
    field.integrate(scene40.get_frame(0))
    path = field.save(tmp_path / "f.uff")
    back = FeatureField.load(path)
    assert back.semantics is not None and back.semantics.teacher is None
    for k, v in field.semantics.tensors().items():
        torch.testing.assert_close(back.semantics.tensors()[k], v)
    p = np.asarray(grid.lower)[None] + np.random.default_rng(0).uniform(0, 2, (200, 3))
    a, b = field.query(p), back.query(p)
    for key in a:
        np.testing.assert_allclose(a[key], b[key], atol=1e-6)
    # more frames need the teacher: an error that says so, and the field is unchanged
    before = back.frames_integrated
    with pytest.raises(InputError, match="attach_teacher"):
        back.integrate(scene40.get_frame(5))
    assert back.frames_integrated == before
    np.testing.assert_array_equal(back.query(p)["tsdf"], b["tsdf"])
    with pytest.raises(InputError, match="channels"):
        back.attach_teacher(ConstTeacher(np.ones(3), dim=3))
    back.attach_teacher(ConstTeacher(E2))
    back.integrate(scene40.get_frame(5))
    assert back.semantics.frames == 2
    # a damaged state is refused, naming the file
    from uniffield.field import fileformat

    tensors, meta = fileformat.load_field_file(path)
    tensors["semantic.sums"] = tensors["semantic.sums"][:, :3].contiguous()
    bad = tmp_path / "bad.uff"
    fileformat.save_field_file(bad, tensors, meta)
    with pytest.raises(InputError, match="bad.uff.*do not fit"):
        FeatureField.load(bad)


def test_bad_teachers_leave_the_field_unchanged(tiny_model, scene40) -> None:
    grid = _grid(tiny_model, scene40)
    field = FeatureField(tiny_model, grid, chunk=16, block_size=4, config=TINY)
    with pytest.raises(InputError, match="channels"):
        field.attach_teacher(ConstTeacher(np.ones(3), dim=3))
    field.attach_teacher(BadTeacher(E1))
    with pytest.raises(InputError, match=r"BadTeacher.features.*expected \(4, h, w\)"):
        field.integrate(scene40.get_frame(0))
    assert field.frames_integrated == 0 and field.observed_fraction == 0
    with pytest.raises(InputError, match="prior_count"):
        TeacherFusion(grid, 4, prior_count=-1)
    with pytest.raises(InputError, match="subdivide"):
        TeacherFusion(grid, 4, subdivide=0)
    # a metric fusion voxel: the subdivision that gives it, whatever the field's voxel
    v = float(grid.voxel_size)
    for n in (1, 2, 4):
        fus = TeacherFusion(grid, 4, voxel_size=v / n, subdivide=7)  # voxel_size wins
        assert fus.subdivide == n and fus.voxel_size == pytest.approx(v / n)
    assert TeacherFusion(grid, 4, voxel_size=v / 4 * 1.005).subdivide == 4  # within 1 %
    for bad in (0.0, -v, 2 * v, v / 2.5, "fine", float("nan")):
        with pytest.raises(InputError, match="voxel_size"):
            TeacherFusion(grid, 4, voxel_size=bad)


def test_fuse_config_switch(tiny_model, scene40) -> None:
    """``model.teacher_fusion.enabled``: auto attaches where the teacher can run, true insists,
    false never; the other keys reach the fusion."""
    from uniffield.commands.fuse import attach_fused_teacher

    grid = _grid(tiny_model, scene40)

    class LabelTeacher(ConstTeacher):
        needs_labels = True

    class Unlabelled:
        name = "scan"

        def class_names(self):
            return []

    def cfg(enabled):
        return OmegaConf.create({"teacher_fusion": {"enabled": enabled, "subdivide": 3}})

    def field():
        return FeatureField(tiny_model, grid, chunk=16, block_size=4, config=TINY)

    f = field()
    assert attach_fused_teacher(f, cfg("auto"), LabelTeacher(E1), scene40)
    assert f.semantics is not None and f.semantics.subdivide == 3
    metric = OmegaConf.create(
        {"teacher_fusion": {"enabled": True, "subdivide": 3, "voxel_size": grid.voxel_size / 2}}
    )
    f = field()
    assert attach_fused_teacher(f, metric, ConstTeacher(E1), scene40)
    assert f.semantics.subdivide == 2
    assert not attach_fused_teacher(field(), cfg("auto"), LabelTeacher(E1), Unlabelled())
    assert attach_fused_teacher(field(), cfg("auto"), ConstTeacher(E1), Unlabelled())
    assert not attach_fused_teacher(field(), cfg(False), ConstTeacher(E1), scene40)
    assert not attach_fused_teacher(field(), cfg("auto"), None, scene40)
    with pytest.raises(ConfigError, match="no labels"):
        attach_fused_teacher(field(), cfg(True), LabelTeacher(E1), Unlabelled())
    with pytest.raises(ConfigError, match="enabled must be"):
        attach_fused_teacher(field(), cfg("yes"), ConstTeacher(E1), scene40)


def test_fusion_teacher_override() -> None:
    """``model.teacher_fusion.teacher``: keys over the checkpoint's teacher, another name
    replaces it, anything but a mapping is refused."""
    from types import SimpleNamespace

    from uniffield.commands.fuse import scene_teacher, teacher_config

    ckpt = {"name": "label_embedding", "text_encoder": "hashing", "patch": 16}
    module = SimpleNamespace(config=OmegaConf.create({"teacher": ckpt}))
    assert teacher_config(module) == ckpt
    assert teacher_config(module, {}) == ckpt
    assert teacher_config(module, OmegaConf.create({"reference_width": 640})) == {
        **ckpt, "reference_width": 640,
    }  # fmt: skip
    other = {"name": "maskclip_onnx", "path": "m.onnx"}
    assert teacher_config(module, other) == other
    with pytest.raises(ConfigError, match="teacher_fusion.teacher"):
        teacher_config(module, "maskclip_onnx")
    module.model = SimpleNamespace(feature_dim=64)

    class Scene:
        def class_names(self):
            return ["floor", "chair"]

    t = scene_teacher(module, Scene(), {"reference_width": 640})
    assert (t.patch, t.reference_width, t.class_names) == (16, 640, ["floor", "chair"])
    assert t.grid_size(120, 160) == (30, 40)
    assert scene_teacher(module, Scene()).grid_size(120, 160) == (8, 10)
    with pytest.raises(ConfigError, match="reference_width"):
        scene_teacher(module, Scene(), {"reference_width": "wide"})
    other_space = {"text_encoder": {"name": "hashing", "dim": 64, "ngram": 2}}
    with pytest.raises(ConfigError, match="space"):
        scene_teacher(module, Scene(), other_space)


def test_queries_score_at_the_fused_voxels(tiny_model, scene40) -> None:
    """``surface=auto`` is the fusion's voxel centres on a field with fused features, the mesh
    otherwise; ``fused`` on a field without them is an error naming the fix."""
    from uniffield.search.query import surface_points

    grid = _grid(tiny_model, scene40)
    field = FeatureField(tiny_model, grid, chunk=16, block_size=4, config=TINY)
    with pytest.raises(ConfigError, match="teacher_fusion"):
        surface_points(field, "fused")
    field.attach_teacher(ConstTeacher(E1))
    field.integrate(scene40.get_frame(0))
    pts, mesh = surface_points(field, "auto")
    assert mesh is None and pts.shape == (len(field.semantics), 3)
    _, count, _ = field.semantics.lookup(torch.from_numpy(pts))
    np.testing.assert_allclose(count.numpy(), field.semantics.counts.numpy(), rtol=1e-5)
    # every centre lies within half a fusion voxel of a fused depth point
    fp, _ = frame_feature_points(scene40.get_frame(0), ConstTeacher(E1), stride=1)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(fp.numpy()).query(pts)
    assert d.max() <= np.sqrt(3) / 2 * field.semantics.voxel_size + 1e-9
