"""End-to-end runs of the subcommands, as a user types them (acceptance of the foundation issue)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import pytest

from .conftest import REPO, SEVENSCENES, needs_7scenes
from .test_cli import run

SMALL = ["dataset.width=160", "dataset.height=120", "dataset.num_frames=24"]


def metrics_of(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


MESH_KEYS = [
    "mesh/accuracy",
    "mesh/completeness",
    "mesh/chamfer",
    "mesh/precision",
    "mesh/recall",
    "mesh/fscore",
]


def test_fuse_small_synthetic_scene(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = run(["fuse", *SMALL, "grid.voxel_size=0.06", f"out={out}"])
    assert r.returncode == 0, r.stderr[-3000:]
    m = metrics_of(out)
    for k in MESH_KEYS:
        assert k in m and k.replace("mesh/", "mesh_uncropped/") in m
    assert m["mesh/reference"] == "gt"
    assert m["mesh/fscore"] >= 0.85  # 6 cm voxels, 160x120 images
    assert m["mesh/fscore"] >= m["mesh_uncropped/fscore"]  # culling only removes unseen parts
    assert (out / "mesh.ply").stat().st_size > 10_000
    assert (out / ".hydra" / "config.yaml").exists()
    assert "outputs in" in r.stdout


@pytest.mark.slow
def test_acceptance_fuse_synthetic_defaults(tmp_path: Path) -> None:
    """Issue acceptance 3: noise-free 640x480 frames, 4 cm voxels, F-score >= 0.90 (culled)."""
    out = tmp_path / "fuse-synthetic"
    r = run(["fuse", "dataset=synthetic", "dataset.split=test", "dataset.scene=0", f"out={out}"])
    assert r.returncode == 0, r.stderr[-3000:]
    m = metrics_of(out)
    assert m["grid/voxel_size"] == 0.04
    assert m["mesh/fscore"] >= 0.90, m
    assert m["mesh/accuracy"] < 0.02 and m["mesh/completeness"] < 0.03


@pytest.mark.slow
@pytest.mark.parametrize(
    ("layout", "options"),
    [
        ("scannet", ""),
        ("tum", ""),
        ("sevenscenes", ""),
        ("redwood", ""),
        ("replica", ""),
        ("folder", "options={pose_convention:opengl,pose_format:matrix}"),
    ],
)
def test_every_reader_fuses_its_synthetic_export(tmp_path: Path, layout: str, options: str) -> None:
    """Real-data issue, acceptance 1: export a synthetic scene in each layout, fuse it with that
    layout's reader (automatic bounds), and score against the scene's ground truth."""
    export = tmp_path / "export"
    scene = ["dataset.width=320", "dataset.height=240", "dataset.num_frames=30"]
    r = run(
        [
            "export",
            f"layout={layout}",
            *scene,
            *([options] if options else []),
            "progress=false",
            f"out={export}",
        ]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = tmp_path / "fuse"
    r = run(
        [
            "fuse",
            f"dataset={layout}",
            f"dataset.root={export / layout}",
            f"dataset.gt_mesh={export / 'gt_mesh.ply'}",
            "grid.voxel_size=0.04",
            "progress=false",
            f"out={out}",
        ]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    m = metrics_of(out)
    assert m["fuse/frames"] == 30 and m["fuse/skipped_frames"] == 0
    assert m["mesh/reference"] == "gt"
    assert m["bounds/coverage"] >= 0.99
    assert m["mesh/fscore"] >= 0.90, m


@needs_7scenes
def test_fuse_sevenscenes_against_open3d(tmp_path: Path) -> None:
    """Issue acceptance 4 on a subset: automatic bounds, scored against Open3D's VoxelBlockGrid."""
    out = tmp_path / "fuse-7scenes"
    r = run(
        [
            "fuse",
            "dataset=sevenscenes",
            f"dataset.root={SEVENSCENES}",
            "dataset.stride=10",
            f"out={out}",
        ]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    m = metrics_of(out)
    assert m["mesh/reference"] == "open3d"
    assert m["fuse/frames"] == 50 and m["fuse/skipped_frames"] == 0
    assert m["bounds/coverage"] >= 0.99  # automatic bounds do not clip the kitchen
    assert m["mesh/fscore"] >= 0.90, m


def test_bad_frames_are_skipped_and_counted_or_fatal_when_strict(tmp_path: Path) -> None:
    from uniffield.data.export import export_scene
    from uniffield.data.synthetic import SyntheticScene

    scene = SyntheticScene("test", 1, num_frames=10, width=80, height=60)
    root = export_scene(scene, tmp_path / "export", "sevenscenes")
    (root / "frame-000003.depth.png").write_bytes(b"not a png")
    (root / "frame-000005.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    out = tmp_path / "run"
    r = run(
        [
            "fuse",
            "dataset=sevenscenes",
            f"dataset.root={root}",
            "grid.voxel_size=0.1",
            "metrics.reference=none",
            f"out={out}",
        ]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "frame-000003.depth.png" in r.stderr and "expected 16 values" in r.stderr
    assert "frame-000003.depth.png" in (out / "fuse.log").read_text()  # the log keeps warnings
    m = metrics_of(out)
    assert m["fuse/frames"] == 8 and m["fuse/skipped_frames"] == 2
    r = run(
        [
            "fuse",
            "dataset=sevenscenes",
            f"dataset.root={root}",
            "grid.voxel_size=0.1",
            "strict=true",
            f"out={tmp_path / 'strict'}",
        ]
    )
    assert r.returncode == 1
    assert "frame-000003.depth.png: cannot read depth image" in r.stderr
    assert not (tmp_path / "strict" / "metrics.json").exists()


def test_memory_budget_fails_before_allocating(tmp_path: Path) -> None:
    r = run(
        [
            "fuse",
            *SMALL,
            "grid.voxel_size=0.002",
            "grid.memory_budget_gb=1",
            f"out={tmp_path / 'run'}",
        ]
    )
    assert r.returncode == 1
    assert "GB" in r.stderr and "grid.voxel_size" in r.stderr and "memory_budget_gb=1" in r.stderr


@pytest.mark.slow
def test_demo_writes_everything(tmp_path: Path) -> None:
    """The main job: the shipped checkpoint's learned field of an unseen test scene from sparse
    and from dense views, each beside classical fusion of the same frames, scored on held-out
    views; meshes by rgb and each uncertainty, panels, the field file, metrics."""
    from uniffield.field import FeatureField

    out = tmp_path / "demo"
    r = run(["demo", f"out={out}"])
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    sparse, dense = metrics_of(out / "sparse"), metrics_of(out / "dense")
    assert sparse["dataset/scene"].startswith("synthetic-test-")
    assert sparse["field/frames"] == 10 and sparse["heldout/frames"] == 50
    assert dense["field/frames"] == 48 and dense["heldout/frames"] == 12
    # sparse views: the learned field renders the held-out views better than the mesh of the
    # fusion; dense views: it at least matches the fusion (the do-no-harm gate)
    assert sparse["heldout/psnr"] > sparse["heldout/classical_psnr"]
    assert sparse["heldout/coverage"] > sparse["heldout/classical_coverage"]
    assert dense["mesh/fscore"] >= dense["mesh/classical_fscore"] - 0.002
    assert dense["heldout/psnr"] >= dense["heldout/classical_psnr"] - 0.1
    assert summary["dense"]["mesh/fscore"] == dense["mesh/fscore"]
    # the propagated uncertainties rank the held-out errors (measured 0.61 / 0.40 dense, 0.64 /
    # 0.47 sparse; the network's own u_tsdf: 0.12 dense)
    for run_metrics in (sparse, dense):
        assert run_metrics["heldout/spearman_u_rgb_total"] > 0.3
        assert run_metrics["heldout/spearman_u_depth"] > 0.25
    assert summary["sparse"]["heldout/spearman_u_depth"] == sparse["heldout/spearman_u_depth"]
    assert "Spearman u_depth" in r.stdout
    assert dense["render/views"] == 3 and dense["render/psnr"] > 18.0
    assert dense["render/feature_cos_dist"] <= 0.325
    for u in ("u_rgb", "u_tsdf", "u_feature"):  # each uncertainty tracks its error
        assert dense[f"uncertainty/spearman_{u}"] > 0.0, u
        assert (out / "dense" / f"mesh_{u}.ply").is_file()
    assert len(list((out / "dense").glob("view_*.png"))) == 3
    assert len(list((out / "sparse").glob("heldout_*.png"))) == 3
    field = FeatureField.load(out / "dense" / "field.uff")
    assert field.frames_integrated == 48
    q = field.query(field.grid.voxel_centers().reshape(-1, 3)[:100])
    assert q["rgb"].shape == (100, 3) and q["feature"].shape == (100, 384)
    assert "━" in r.stdout or "integrating" in r.stdout  # the progress bar
    assert str(out.resolve()) in r.stdout  # where the outputs are
    assert "sparse learned" in r.stdout  # the side-by-side table
    table = [line for line in r.stdout.splitlines() if line.startswith("|")]
    assert len(table) > 3 and len({line.count("|") for line in table}) == 1  # no label adds a cell
    # colour from the views (fuse's default) against the colour head's own colour (measured
    # +3.9 dB sparse, +5.0 dB dense)
    for run_metrics in (sparse, dense):
        assert run_metrics["heldout/psnr"] > run_metrics["heldout/field_colour_psnr"] + 1.0
    assert "sentence_transformers" not in r.stdout + r.stderr  # no library chatter
    assert "integrated into the learned field" in (out / "demo.log").read_text()
    # the language query of the dense field: the class of the scene's largest object
    query = json.loads((out / "query" / "results.json").read_text())
    assert summary["query"]["text"] == query["query"] and query["clusters"]
    assert isinstance(summary["query"]["success"], bool)
    assert (out / "query" / "relevancy.ply").is_file()
    assert len(list((out / "query").glob("relevancy_*.png"))) == len(query["clusters"])
    assert f"where is the {query['query']}?" in r.stdout and "0.5 m of a" in r.stdout


@pytest.mark.slow
def test_classical_demo_writes_everything(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    r = run(
        [
            "demo",
            "model.checkpoint=null",
            "dataset.width=640",
            "dataset.height=480",
            "dataset.noise=false",
            f"out={out}",
        ]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    m = metrics_of(out)
    assert m["mesh/fscore"] >= 0.90
    assert m["render/views"] == 3 and m["render/psnr"] > 20.0
    assert len(list(out.glob("view_*.png"))) == 3
    assert (out / "mesh.ply").exists()
    assert "━" in r.stdout or "fusing" in r.stdout  # the progress bar


@pytest.mark.slow
def test_sweep_runs_each_job_in_its_own_folder(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    r = run(
        [
            "fuse",
            "-m",
            "grid.voxel_size=0.08,0.12",
            *SMALL,
            "max_frames=6",
            "metrics.reference=none",
            f"out={out}",
        ]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    sizes = sorted(metrics_of(out / str(i))["grid/voxel_size"] for i in (0, 1))
    assert sizes == [0.08, 0.12]


@pytest.mark.slow
def test_configs_ship_in_the_wheel(tmp_path: Path) -> None:
    """Configs must work from a non-editable install: they are package data of the wheel."""
    import subprocess
    import sys

    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(REPO),
        ],
        check=True,
    )
    (wheel,) = tmp_path.glob("uniffield-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in (
        "uniffield/conf/fuse.yaml",
        "uniffield/conf/demo.yaml",
        "uniffield/conf/dataset/synthetic.yaml",
        "uniffield/conf/backend/dense.yaml",
        "uniffield/conf/debug/fast.yaml",
        "uniffield/conf/trainer/ddp_cpu.yaml",
    ):
        assert required in names, f"{required} missing from {wheel.name}"
