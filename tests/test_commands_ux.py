"""What a new user meets on the command line: sweeps without ``out=``, mistyped keys, one-line
errors, run logs that hold the run's report, no empty folders after a failure, help that lists
plugin components, Lightning's output once and without adverts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from .test_cli import run

TINY = [
    "dataset.width=80",
    "dataset.height=60",
    "dataset.num_frames=6",
    "max_frames=3",
    "grid.voxel_size=0.16",
    "metrics.reference=none",
    "progress=false",
]


def test_sweep_without_out_writes_one_folder_per_job(tmp_path: Path) -> None:
    """The README's sweep, as given (no ``out=``), from any working directory."""
    r = run(["fuse", "-m", "grid.voxel_size=0.16,0.24", *TINY[:-3], *TINY[-2:]], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "HydraConfig was not set" not in r.stderr
    sweeps = list((tmp_path / "runs" / "fuse").iterdir())
    assert len(sweeps) == 1, sweeps
    sizes = sorted(
        json.loads((sweeps[0] / str(i) / "metrics.json").read_text())["grid/voxel_size"]
        for i in (0, 1)
    )
    assert sizes == [0.16, 0.24]


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("grid.voxl_size=0.04", "did you mean grid.voxel_size?"),
        ("+grid.voxl_size=0.04", "did you mean grid.voxel_size?"),
        ("+grid.colour=1", "no such key in grid (it has: bounds_frames"),
        ("gird.voxel_size=0.04", "did you mean grid?"),
        ("+backend.culing=false", "did you mean backend.culling?"),
        ("backend.culing=false", "did you mean backend.culling?"),
        ("+metrics.treshold=0.1", "did you mean metrics.threshold?"),
    ],
)
def test_mistyped_keys_name_the_closest_valid_one(tmp_path: Path, override: str, expected) -> None:
    out = tmp_path / "run"
    r = run(["fuse", override, f"out={out}"], cwd=tmp_path)
    assert r.returncode == 2, r.stdout[-2000:]
    assert expected in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "+grid.voxl_size=0.04`" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists()


def test_keys_a_component_or_lightning_takes_may_be_appended(tmp_path: Path) -> None:
    """``+key`` stays usable for what the factory (or ``lightning.Trainer``) really takes."""
    r = run(["fuse", "backend=example", "+backend.min_translation=0.3", "--cfg", "job"])
    assert r.returncode != 0 or "min_translation" in r.stdout  # already in its config: Hydra
    r = run(["train", "+trainer.gradient_clip_val=1.0", "--cfg", "job"])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "gradient_clip_val: 1.0" in r.stdout
    r = run(["train", "+trainer.max_stesp=3", "--cfg", "job"])
    assert r.returncode == 2 and "did you mean trainer.max_steps?" in r.stderr


def test_unknown_key_of_a_kw_factory_is_a_config_error(tmp_path: Path) -> None:
    """``+backend.zzz`` passes the dense factory's ``**kw`` but not ``DenseBackend``: one line,
    and the failed run leaves no folder behind."""
    out = tmp_path / "run"
    r = run(["fuse", "+backend.zzz=1", *TINY, f"out={out}"])
    assert r.returncode == 1
    assert "backend=dense: unknown key 'zzz'" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


def test_one_line_errors_for_device_checkpoint_and_render(tmp_path: Path) -> None:
    import torch

    if not torch.cuda.is_available():
        out = tmp_path / "cuda"
        r = run(["fuse", "device=cuda", *TINY, f"out={out}"])
        assert r.returncode == 1
        assert r.stderr.startswith("uniffield fuse: error: device=cuda:"), r.stderr
        assert "use device=cpu" in r.stderr and "Traceback" not in r.stderr
        assert not out.exists()  # nothing was written: no empty run folder
    fake = tmp_path / "notes.ckpt"
    torch.save({"a": Path("x")}, fake)  # a pickle with a Python object in it
    r = run(["fuse", f"model.checkpoint={fake}", *TINY, f"out={tmp_path / 'ck'}"])
    assert r.returncode == 1
    assert f"{fake}: not a loadable UniFField checkpoint" in r.stderr
    assert "weights_only=False" not in r.stderr and "weights_only` set to `False" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = run(["render", f"out={tmp_path / 'r'}"])
    assert r.returncode == 1
    assert r.stderr.startswith("uniffield render: error: ") and r.stderr.count("uniffield") == 1
    assert not (tmp_path / "r").exists()


def test_the_run_log_holds_the_report(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = run(["fuse", *TINY, f"out={out}"])
    assert r.returncode == 0, r.stderr[-2000:]
    log = (out / "fuse.log").read_text()
    assert "frames fused" in log and "outputs in" in log
    assert "outputs in" in r.stdout and "[uniffield.out]" not in r.stdout  # plain on the console


def test_help_lists_plugin_components() -> None:
    r = run(["fuse", "--help"])
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("backend:"))
    assert "dense" in line and "example (uniffield-example)" in line
    assert "dataset:" in r.stdout and "voxel_size" in r.stdout  # the config follows


def test_train_prints_lightning_once_without_adverts(tmp_path: Path) -> None:
    out = tmp_path / "train"
    r = run(["train", "debug=fast", "progress=false", f"out={out}"])
    assert r.returncode == 0, r.stderr[-3000:]
    text = r.stdout + r.stderr
    assert "💡" not in text and "litlogger" not in text and "litmodels" not in text
    assert "sentence_transformers" not in text  # the MiniLM loading line stays out
    lines = [ln.split("] - ", 1)[-1].removeprefix("INFO: ") for ln in text.splitlines()]
    gpu = [ln for ln in lines if ln.startswith("GPU available")]
    assert len(gpu) == 1, text
    log = (out / "train.log").read_text()
    assert "GPU available" in log and "uniffield train: 2 steps" in log


def test_free_form_mappings_and_hints(tmp_path: Path) -> None:
    """Keys of free-form mappings may be appended; a key only missing its ``+`` is told so; a
    nested key names the first part that is missing."""
    r = run(["train", "+data.scene_overrides.stride=10", "--cfg", "job"])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "stride: 10" in r.stdout
    r = run(["export", "+options.color_format=jpg", "--cfg", "job"])
    assert r.returncode == 0 and "color_format: jpg" in r.stdout, r.stderr[-2000:]
    r = run(["train", "trainer.gradient_clip_val=1"])
    assert r.returncode == 2 and "append it with +trainer.gradient_clip_val=" in r.stderr
    r = run(["fuse", "+model.foo.bar=1"])
    assert r.returncode == 2 and r.stderr.startswith("uniffield fuse: error: model.foo: no such")
    r = run(["train", "+trainer.callbacks=[]"])
    assert r.returncode == 2 and "uniffield train sets it itself" in r.stderr


def test_hydra_options_keep_working_with_plugins() -> None:
    """The plugins' search path is placed so that options with values still parse."""
    r = run(["fuse", "--info", "searchpath"])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "uniffield_example" in r.stdout
    r = run(["fuse", "grid.voxel_size=0.2", "--cfg", "job"])
    assert r.returncode == 0 and "voxel_size: 0.2" in r.stdout, r.stderr[-2000:]


def test_a_failed_run_never_removes_what_it_did_not_write(tmp_path: Path) -> None:
    out = tmp_path / "logs"
    out.mkdir()
    (out / "mine.log").write_text("the user's own log\n")
    r = run(["fuse", "+backend.zzz=1", *TINY, f"out={out}"])
    assert r.returncode == 1
    assert (out / "mine.log").read_text() == "the user's own log\n"
