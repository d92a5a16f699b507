"""The learned field from the command line: ``fuse model.checkpoint=...``, ``render``, ``mesh``,
and the refusal of a damaged field file (issue: FeatureField, acceptance 3's building blocks)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from .test_cli import run

#: A small learned fuse: six 64x48 frames into 16 cm voxels.
TINY_SCENE = [
    "model.voxel_size=0.16",
    "dataset.num_frames=6",
    "dataset.width=64",
    "dataset.height=48",
]


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("train")
    r = run(
        [
            "train",
            "experiment=synthetic_small",
            "debug=fast",
            "teacher.text_encoder=hashing",
            f"out={out}",
            "progress=false",
        ]
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return out / "checkpoints" / "last.ckpt"


@pytest.fixture(scope="module")
def fused(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("field")
    r = run(
        [
            "fuse",
            f"model.checkpoint={tiny_checkpoint}",
            *TINY_SCENE,
            "render.views=1",
            f"out={out}",
            "progress=false",
        ]
    )
    assert r.returncode == 0, r.stderr[-4000:]
    assert "integrated into the learned field" in r.stdout
    return out


def test_fuse_with_a_checkpoint_writes_the_field_meshes_views_and_metrics(fused: Path) -> None:
    for name in ("field.uff", "cameras.json", "mesh_rgb.ply", "mesh_u_tsdf.ply", "view_00.png"):
        assert (fused / name).is_file(), name
    assert (fused / "mesh_u_feature.ply").is_file()  # the hashing teacher: a feature head
    m = json.loads((fused / "metrics.json").read_text())
    assert m["field/frames"] == 6 and m["field/skipped_frames"] == 0
    assert 0.0 < m["field/observed_fraction"] <= 1.0
    assert np.isfinite(m["render/psnr"]) and m["render/views"] == 1
    assert len(json.loads((fused / "cameras.json").read_text())) == 6


def test_render_and_mesh_work_from_the_field_file_alone(fused: Path, tmp_path: Path) -> None:
    out = tmp_path / "render"
    r = run(
        [
            "render",
            f"field={fused / 'field.uff'}",
            f"camera={fused / 'cameras.json'}:2",
            "width=32",
            "height=24",
            f"out={out}",
        ]
    )
    assert r.returncode == 0, r.stderr[-4000:]
    rgb = np.load(out / "rgb_00.npy")
    assert rgb.shape == (24, 32, 3) and np.isfinite(rgb).all()
    for layer in ("depth", "feature", "u_rgb", "u_feature", "u_tsdf"):
        assert (out / f"{layer}_00.png").is_file(), layer
    # the surface's depth (what heldout/depth_l1 scores) beside the expected depth
    out = tmp_path / "render_surface"
    args = [f"camera={fused / 'cameras.json'}:2", "width=32", "height=24", f"out={out}"]
    layers = "layers=[depth,surface_depth]"
    r = run(["render", f"field={fused / 'field.uff'}", *args, layers, "raw=all"])
    assert r.returncode == 0, r.stderr[-4000:]
    surface, depth = np.load(out / "surface_depth_00.npy"), np.load(out / "depth_00.npy")
    hit = surface[..., 0] > 0
    assert surface.shape == (24, 32, 1) and hit.mean() > 0.3 and (surface >= 0).all()
    assert (out / "surface_depth_00.png").is_file()
    # the same surface, the expected depth pulled towards the camera by at most a few voxels
    assert np.median(np.abs(surface - depth)[hit]) < 0.1
    out = tmp_path / "mesh"
    r = run(["mesh", f"field={fused / 'field.uff'}", "color=[rgb,u_tsdf]", f"out={out}"])
    assert r.returncode == 0, r.stderr[-4000:]
    assert (out / "mesh_rgb.ply").is_file() and (out / "mesh_u_tsdf.ply").is_file()
    # learned completion one voxel beyond the observed ones: a superset of the surface
    ext = tmp_path / "mesh_ext"
    r = run(["mesh", f"field={fused / 'field.uff'}", "color=rgb", "extend=1", f"out={ext}"])
    assert r.returncode == 0, r.stderr[-4000:]
    n0 = json.loads((out / "metrics.json").read_text())["mesh/vertices"]
    assert json.loads((ext / "metrics.json").read_text())["mesh/vertices"] >= n0 > 0
    r = run(["mesh", f"field={fused / 'field.uff'}", "extend=-1", f"out={tmp_path / 'bad'}"])
    assert r.returncode != 0 and "extend must be an integer >= 0" in r.stderr, r.stderr[-2000:]


def test_render_writes_the_feature_pca_picture_and_the_raw_features_only_when_asked(
    fused: Path, tmp_path: Path
) -> None:
    """The default render: every layer's PNG, the small layers' raw arrays, no raw feature map
    (H x W x D: 472 MB at 640x480 with the shipped checkpoint); raw=[feature] writes it in
    feature_dtype (float16 by default), of shape (H, W, D)."""
    field, cams = f"field={fused / 'field.uff'}", f"camera={fused / 'cameras.json'}:1"
    out = tmp_path / "default"
    r = run(["render", field, cams, "width=32", "height=24", f"out={out}", "progress=false"])
    assert r.returncode == 0, r.stderr[-4000:]
    for layer in ("rgb", "depth", "feature", "u_rgb", "u_feature", "u_tsdf"):
        assert (out / f"{layer}_00.png").is_file(), layer
    for layer in ("rgb", "depth", "u_rgb", "u_feature", "u_tsdf"):
        assert (out / f"{layer}_00.npy").is_file(), layer
    assert not (out / "feature_00.npy").exists()
    assert sum(p.stat().st_size for p in out.iterdir()) < 200_000
    assert "npy: rgb, depth, u_rgb, u_feature, u_tsdf" in r.stdout
    from PIL import Image

    pca = np.asarray(Image.open(out / "feature_00.png"))
    assert pca.shape == (24, 32, 3) and pca.std() > 0  # a picture, not a blank

    out = tmp_path / "raw"
    r = run(["render", field, cams, "width=32", "height=24", "raw=[feature]", f"out={out}"])
    assert r.returncode == 0, r.stderr[-4000:]
    feat = np.load(out / "feature_00.npy")
    d = feat.shape[-1]
    assert feat.dtype == np.float16 and feat.shape == (24, 32, d) and d > 3
    assert not (out / "rgb_00.npy").exists() and (out / "rgb_00.png").is_file()
    out32 = tmp_path / "raw32"
    r = run(
        [
            "render",
            field,
            cams,
            "width=32",
            "height=24",
            "layers=[depth,feature]",
            "raw=all",
            "feature_dtype=float32",
            f"out={out32}",
        ]
    )
    assert r.returncode == 0, r.stderr[-4000:]
    f32 = np.load(out32 / "feature_00.npy")
    assert f32.dtype == np.float32 and f32.shape == (24, 32, d)
    assert np.load(out32 / "depth_00.npy").shape == (24, 32, 1)
    np.testing.assert_allclose(feat.astype(np.float32), f32, rtol=1e-3, atol=1e-4)
    # a mistyped layer or dtype is refused by name, before anything renders
    r = run(["render", field, cams, "raw=[featur]", f"out={tmp_path / 'bad'}"])
    assert r.returncode != 0 and "featur" in r.stderr and "raw" in r.stderr, r.stderr[-2000:]
    r = run(["render", field, cams, "feature_dtype=int8", f"out={tmp_path / 'bad2'}"])
    assert r.returncode != 0 and "feature_dtype" in r.stderr, r.stderr[-2000:]


def test_a_damaged_field_file_is_refused_by_name(fused: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.uff"
    data = bytearray((fused / "field.uff").read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    r = run(["mesh", f"field={bad}", f"out={tmp_path / 'm'}"])
    assert r.returncode == 1
    assert str(bad) in r.stderr and "checksum" in r.stderr
    r = run(["render", f"field={fused / 'field.uff'}", f"camera={tmp_path / 'none.json'}"])
    assert r.returncode == 1 and "none.json not found" in r.stderr


def test_uncertainty_methods_through_fuse_render_and_mesh(
    tiny_checkpoint: Path, fused: Path, tmp_path: Path
) -> None:
    """``uncertainty=<method>`` with one override: fuse (an ensemble of the tiny checkpoint
    with itself), render and mesh of the saved field (MC dropout, random); an ensemble of a
    saved field is refused with a message."""
    out = tmp_path / "fuse-ens"
    r = run(
        [
            "fuse",
            f"model.checkpoint={tiny_checkpoint}",
            *TINY_SCENE,
            "uncertainty=ensemble",
            f"uncertainty.members=[{tiny_checkpoint}]",
            f"out={out}",
            "progress=false",
        ]
    )
    assert r.returncode == 0, r.stderr[-4000:]
    assert (out / "mesh_u_tsdf.ply").is_file()
    for method in ("mc_dropout", "random"):
        rend = tmp_path / f"render-{method}"
        args = [f"field={fused / 'field.uff'}", f"camera={fused / 'cameras.json'}:1"]
        r = run(["render", *args, "width=32", "height=24", f"uncertainty={method}", f"out={rend}"])
        assert r.returncode == 0, r.stderr[-4000:]
        u = np.load(rend / "u_tsdf_00.npy")
        assert u.shape == (24, 32, 1)
        if method == "random":
            assert (u >= 0).all() and (u < 1).all()
        mesh = tmp_path / f"mesh-{method}"
        r = run(
            [
                "mesh",
                f"field={fused / 'field.uff'}",
                "color=u_tsdf",
                f"uncertainty={method}",
                f"out={mesh}",
            ]
        )
        assert r.returncode == 0, r.stderr[-4000:]
    r = run(
        [
            "render",
            f"field={fused / 'field.uff'}",
            f"camera={fused / 'cameras.json'}:1",
            "uncertainty=ensemble",
            f"out={tmp_path / 'bad'}",
        ]
    )
    assert r.returncode != 0 and "set the method before integrating" in r.stderr, r.stderr[-2000:]


def test_fuse_backend_sparse_puts_the_learned_field_on_blocks(
    tiny_checkpoint: Path, fused: Path, tmp_path: Path
) -> None:
    out = tmp_path / "sparse"
    r = run(
        [
            "fuse",
            f"model.checkpoint={tiny_checkpoint}",
            *TINY_SCENE,
            "backend=sparse",
            "model.clip=grid",  # the dense run's voxels: the same field
            "render.views=0",
            f"out={out}",
            "progress=false",
        ]
    )
    assert r.returncode == 0, r.stderr[-4000:]
    from uniffield.field import FeatureField
    from uniffield.field.sparse import SparseFeatureField

    field = FeatureField.load(out / "field.uff")
    assert isinstance(field, SparseFeatureField) and field.clip == "grid"
    m = json.loads((out / "metrics.json").read_text())
    dense = json.loads((fused / "metrics.json").read_text())
    assert m["field/frames"] == dense["field/frames"] == 6
    assert m["field/teacher_fusion"] is False  # not on blocks yet: skipped under auto
    assert abs(m["mesh/fscore"] - dense["mesh/fscore"]) <= 0.005
    out_m = tmp_path / "mesh"
    r = run(["mesh", f"field={out / 'field.uff'}", "color=rgb", "extend=1", f"out={out_m}"])
    assert r.returncode == 0, r.stderr[-4000:]
    assert (out_m / "mesh_rgb.ply").is_file()
