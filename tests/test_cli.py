"""The ``uniffield`` command: help, plugins listing, failure isolation of a broken plugin."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import REPO


def run(
    args: list[str],
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
    timeout: float = 600,
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "uniffield.cli", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        cwd=cwd or REPO,
        timeout=timeout,
    )


def test_help_lists_subcommands_without_heavy_imports() -> None:
    code = (
        "import sys, uniffield.cli as c; c.main(['--help']); "
        "heavy = [m for m in ('torch', 'open3d', 'hydra', 'onnxruntime', 'lightning') "
        "if m in sys.modules]; print('HEAVY', heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    for sub in ("demo", "fuse", "plugins"):
        assert f"  {sub}" in out.stdout
    assert "HEAVY []" in out.stdout


def test_unknown_subcommand_fails_with_usage() -> None:
    r = run(["frobnicate"])
    assert r.returncode == 2
    assert "unknown subcommand 'frobnicate'" in r.stderr and "fuse" in r.stderr


def test_plugins_lists_every_kind_and_the_example_plugin() -> None:
    r = run(["plugins"], env={"COLUMNS": "160"})
    assert r.returncode == 0, r.stderr
    for kind in (
        "dataset",
        "backend",
        "encoder",
        "teacher",
        "text_encoder",
        "refiner",
        "head",
        "uncertainty",
        "renderer",
        "policy",
    ):
        assert kind in r.stdout
    assert "uniffield-example" in r.stdout
    assert "example" in r.stdout and "FAILED" not in r.stdout


@pytest.fixture
def broken_example(tmp_path: Path) -> dict[str, str]:
    """An environment in which the example plugin's module fails to import."""
    pkg = tmp_path / "shadow" / "uniffield_example"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "plugin.py").write_text("raise ImportError('simulated: a dependency is missing')\n")
    return {"PYTHONPATH": str(tmp_path / "shadow")}


def test_broken_plugin_is_listed_and_fuse_still_works(broken_example, tmp_path: Path) -> None:
    r = run(["plugins"], env={**broken_example, "COLUMNS": "200"})
    assert r.returncode == 0, r.stderr
    assert "FAILED" in r.stdout and "simulated: a dependency is missing" in r.stdout
    out = tmp_path / "run"
    r = run(
        [
            "fuse",
            "debug=fast",
            "dataset.num_frames=8",
            "dataset.width=80",
            "dataset.height=60",
            "metrics.reference=none",
            f"out={out}",
        ],
        env=broken_example,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert (out / "mesh.ply").exists()
    r = run(["fuse", "backend=example", f"out={tmp_path / 'run2'}"], env=broken_example)
    assert r.returncode != 0
    assert "simulated: a dependency is missing" in r.stderr


def test_disable_autoload_hides_plugin(tmp_path: Path) -> None:
    r = run(["plugins"], env={"UNIFFIELD_DISABLE_PLUGIN_AUTOLOAD": "1", "COLUMNS": "160"})
    assert r.returncode == 0
    assert "uniffield-example" not in r.stdout and "off" in r.stdout


@pytest.mark.slow
def test_fuse_with_plugin_backend_from_command_line(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = run(
        [
            "fuse",
            "backend=example",
            "backend.min_translation=1.0",
            "backend.min_rotation_deg=45",
            "debug=fast",
            "dataset.num_frames=48",
            "dataset.width=160",
            "dataset.height=120",
            f"out={out}",
        ]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["backend/name"] == "example"
    assert metrics["fuse/frames_integrated"] < metrics["fuse/frames"]  # key frames only
    assert metrics["mesh/fscore"] > 0.5


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["basic", "local_parallel"])
def test_a_failed_sweep_job_fails_the_sweep(launcher: str, tmp_path: Path) -> None:
    """Every job of a sweep runs, and a failed one makes the sweep exit non-zero, whichever
    launcher ran it (joblib's workers are other processes)."""
    sweep = tmp_path / "sweep"
    r = run(
        [
            "fuse",
            "-m",
            f"hydra/launcher={launcher}",
            "dataset.scene=-1,0",
            "dataset.width=64",
            "dataset.height=48",
            "dataset.num_frames=4",
            "metrics.reference=none",
            "progress=false",
            f"out={sweep}",
        ],
        cwd=tmp_path,
    )
    assert r.returncode == 1, r.stderr[-3000:]
    assert "uniffield fuse: error: dataset.scene: must be >= 0, got -1" in r.stdout + r.stderr
    assert (sweep / "1" / "metrics.json").is_file()  # the good job still ran
