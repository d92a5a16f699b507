"""``uniffield report``: collecting a sweep's ``metrics.json`` files, the tables (CSV and
Markdown), the sparsification figures, the command line, and the Hydra launchers sweeps use."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from uniffield.errors import InputError
from uniffield.eval import report

from .test_cli import run

DASH = "\u2014"


def metrics(method: str, m_ref: int, *, guidance: bool = True, seed: float = 0.0) -> dict:
    """A ``metrics.json`` as ``uniffield eval`` writes it; values depend on the arguments."""
    base = {"heteroscedastic": 0.01, "mc_dropout": 0.02, "ensemble": 0.03, "random": 0.5}
    a = base.get(method, 0.04) + m_ref / 1000 + seed
    out: dict[str, Any] = {
        "meta/uncertainty": method,
        "meta/m_ref": m_ref,
        "meta/depth_guidance": guidance,
        "meta/checkpoint": "shipped",
        "meta/dataset": "synthetic",
        "meta/scenes": 10,
        "psnr": 25.0 + m_ref / 10 + base.get(method, 0),
        "ssim": 0.81,
        "depth_l1": 0.03,
        "depth_abs_rel": 0.01,
        "depth_rmse": 0.05,
        "depth_delta1": 0.98,
        "feature_cosine": 0.15,
        "fscore": 0.92,
        "corr/u_rgb_u_tsdf": 0.9 - a,
        "tsdf3d_observed/ause_mae": a,
        "tsdf3d_all/spearman": 0.3 - a,
    }
    for modality, scale in (("rgb", 1.0), ("feature", 2.0), ("tsdf", 3.0)):
        out[f"ause_mae/{modality}"] = scale * a
        out[f"ause_mse/{modality}"] = scale * a * 1.5
        out[f"ause_rmse/{modality}"] = scale * a * 1.2
        out[f"aurg_mae/{modality}"] = 0.1
        out[f"spearman/{modality}"] = 0.6 - a
        out[f"spearman_significant/{modality}"] = 0.9
        out[f"nll/{modality}"] = -1.2 + a
    return out


def write_run(root: Path, rel: str, values: dict | None, curves: dict | None = None) -> Path:
    d = root / rel
    (d / ".hydra").mkdir(parents=True)
    if values is not None:
        (d / "metrics.json").write_text(json.dumps(values))
    if curves is not None:
        (d / "curves.json").write_text(json.dumps(curves))
    return d


def curve(ause: float) -> dict:
    """A mean sparsification curve as ``curves.json`` holds it."""
    return {
        "fractions": [0.0, 0.5, 1.0],
        "oracle": [1.0, 0.4, 0.0],
        "prediction": [1.0, 0.4 + ause, 0.0],
        "ause": ause,
    }


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    """A multirun folder: 3 methods x M_ref 10, 25 (job numbers in Hydra's order: method
    outer), mc_dropout without a feature head, one nested run and one interrupted run."""
    root = tmp_path / "sweep"
    root.mkdir()
    (root / "multirun.yaml").write_text("hydra: {}\n")
    job = 0
    for method in ("random", "mc_dropout", "heteroscedastic"):
        for m_ref in (10, 25):
            values = metrics(method, m_ref)
            if method == "mc_dropout":
                values = {k: v for k, v in values.items() if "feature" not in k}
            c = {"rgb": curve(0.1), "tsdf": curve(0.2)}
            write_run(root, str(job), values, c)
            job += 1
    write_run(root, "6/nested", metrics("ensemble", 10))
    write_run(root, "7", None)  # interrupted: no metrics.json
    return root


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- collect
def test_collect_reads_every_metrics_file_sorted_by_path(sweep: Path) -> None:
    rows = report.collect(sweep)
    assert [r["meta/run"] for r in rows] == ["0", "1", "2", "3", "4", "5", "6/nested"]
    assert rows[0]["meta/uncertainty"] == "random" and rows[0]["meta/m_ref"] == 10
    assert rows[-1]["meta/uncertainty"] == "ensemble"
    assert report.incomplete_runs(sweep) == ["7"]


def test_collect_of_a_single_run_directory(tmp_path: Path) -> None:
    write_run(tmp_path, "run", metrics("heteroscedastic", 10))
    assert [r["meta/run"] for r in report.collect(tmp_path / "run")] == ["."]


@pytest.mark.parametrize("text", ["{not json", "[1, 2]"])
def test_collect_names_a_broken_metrics_file(sweep: Path, text: str) -> None:
    (sweep / "7" / "metrics.json").write_text(text)
    with pytest.raises(InputError, match=r"7/metrics\.json"):
        report.collect(sweep)


def test_collect_of_a_missing_folder_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="is not a folder"):
        report.collect(tmp_path / "nope")


def test_sort_rows_puts_methods_in_the_papers_order() -> None:
    names = [
        "zeta",
        "random",
        "alpha",
        "indicator_only",
        "ensemble_epistemic",
        "ensemble",
        "mc_dropout_epistemic",
        "mc_dropout",
        "heteroscedastic",
    ]
    rows = [{"meta/uncertainty": n, "meta/m_ref": 10, "meta/run": n} for n in names]
    order = [r["meta/uncertainty"] for r in report.sort_rows(rows)]
    assert order == [*report.METHOD_ORDER, "alpha", "zeta"]


# ----------------------------------------------------------------------------- tables
def test_write_report_writes_the_tables(sweep: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(report, "plot_function", lambda: None)
    out = tmp_path / "out"
    paths = report.write_report(report.collect(sweep), out, sweep_dir=sweep)
    assert set(paths) == {"tables", "alignment", "uncertainty", "tsdf3d"}
    assert all(p.parent == out and p.is_file() for p in paths.values())
    assert not list(out.glob(".*tmp*"))  # atomic writes leave no temporary file

    unc = read_csv(out / "uncertainty.csv")
    assert [(r["method"], r["m_ref"]) for r in unc] == [
        ("heteroscedastic", "10"),
        ("heteroscedastic", "25"),
        ("mc_dropout", "10"),
        ("mc_dropout", "25"),
        ("ensemble", "10"),
        ("random", "10"),
        ("random", "25"),
    ]
    assert "depth_guidance" not in unc[0]  # a single value: no column
    m = metrics("mc_dropout", 25)
    row = unc[3]
    assert row["run"] == "3"
    assert float(row["ause_mse/tsdf"]) == m["ause_mse/tsdf"]  # full precision
    assert float(row["spearman/rgb"]) == m["spearman/rgb"]
    assert float(row["corr/u_rgb_u_tsdf"]) == m["corr/u_rgb_u_tsdf"]
    assert row["ause_mae/feature"] == ""  # no feature head: empty in CSV

    t3 = read_csv(out / "tsdf3d.csv")
    assert list(t3[0])[:4] == ["method", "m_ref", "tsdf3d_observed/ause_mae", "tsdf3d_all/spearman"]
    assert (
        float(t3[0]["tsdf3d_observed/ause_mae"])
        == metrics("heteroscedastic", 10)["tsdf3d_observed/ause_mae"]
    )

    md = (out / "tables.md").read_text()
    assert "## Uncertainty: rgb" in md and "## Modality correlation" in md
    assert "## 3D TSDF uncertainty" in md


def test_alignment_takes_the_heteroscedastic_row(sweep: Path, tmp_path: Path) -> None:
    rows = report.collect(sweep)
    table = report.alignment_table(rows)
    out = tmp_path / "alignment.csv"
    out.write_text(report.to_csv(table))
    al = read_csv(out)
    assert [(r["depth_guidance"], r["m_ref"], r["method"]) for r in al] == [
        ("true", "10", "heteroscedastic"),
        ("true", "25", "heteroscedastic"),
    ]
    assert float(al[1]["psnr"]) == metrics("heteroscedastic", 25)["psnr"]
    assert al[1]["run"] == "5"
    md = report.to_markdown(table)
    assert "`heteroscedastic` run" in md and "| from |" in md
    # without heteroscedastic runs: the first method in the paper's order
    table = report.alignment_table([r for r in rows if r["meta/uncertainty"] != "heteroscedastic"])
    assert table.column("method") == ["mc_dropout", "mc_dropout"]


def test_markdown_dash_for_missing_values_and_bold_best(sweep: Path) -> None:
    rows = report.collect(sweep)
    md = report.markdown_report(rows, source=str(sweep), skipped=["7"])
    assert "Skipped (no metrics.json; interrupted?): 7." in md
    feature = md.split("## Uncertainty: feature")[1].split("##")[0]
    lines = [ln for ln in feature.splitlines() if ln.startswith("| mc_dropout | 10 ")]
    assert len(lines) == 1 and lines[0].count(DASH) == len(report.UNCERTAINTY_METRICS)
    rgb = md.split("## Uncertainty: rgb")[1].split("##")[0]
    header = [c.strip() for c in rgb.splitlines()[2].strip("|").split("|")]
    rgb_rows = {
        tuple(c.strip() for c in ln.strip("|").split("|")[:2]): [
            c.strip() for c in ln.strip("|").split("|")
        ]
        for ln in rgb.splitlines()
        if ln.startswith("| ") and not ln.startswith("| method")
    }
    col = header.index("AUSE MAE \u2193")
    best = metrics("heteroscedastic", 10)["ause_mae/rgb"]
    assert rgb_rows[("heteroscedastic", "10")][col] == f"**{report.format_number(best)}**"
    assert not rgb_rows[("random", "25")][col].startswith("**")
    rho = header.index("\u03c1 \u2191")  # highest rho is best
    assert rgb_rows[("heteroscedastic", "10")][rho].startswith("**")
    sig = header.index("\u03c1 significant \u2191")  # all equal: nothing to bold
    assert not any(r[sig].startswith("**") for r in rgb_rows.values())


def test_markdown_numbers_and_missing_alignment_values() -> None:
    assert report.format_number(25.123456) == "25.12"
    assert report.format_number(0.812345) == "0.8123"
    assert report.format_number(0.000212345) == "0.0002123"
    assert report.format_number(12345.678) == "12345.7"
    assert report.format_number(float("inf")) == "inf"
    real = {k: v for k, v in metrics("heteroscedastic", 10).items() if k != "fscore"}
    md = report.to_markdown(report.alignment_table([{**real, "meta/run": "0"}]))
    assert md.splitlines()[-1].endswith(f"| {DASH} |")  # F-score, the last column


def test_depth_guidance_and_repeated_runs_are_key_columns_and_means() -> None:
    rows = [
        {**metrics("heteroscedastic", 10, guidance=True), "meta/run": "0"},
        {**metrics("heteroscedastic", 10, guidance=False), "meta/run": "1"},
        {**metrics("heteroscedastic", 10, guidance=False, seed=0.1), "meta/run": "2"},
    ]
    table = report.uncertainty_table(rows)
    assert table.columns[:3] == ["method", "m_ref", "depth_guidance"]
    assert table.column("depth_guidance") == [False, True]
    assert table.column("runs") == [2, 1] and table.column("run") == ["1;2", "0"]
    expected = (rows[1]["ause_mae/rgb"] + rows[2]["ause_mae/rgb"]) / 2
    assert table.column("ause_mae/rgb")[0] == pytest.approx(expected)
    assert "mean over repeated runs" in report.to_markdown(table)


def test_write_report_of_no_rows_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no runs"):
        report.write_report([], tmp_path)


# ----------------------------------------------------------------------------- plots
def test_one_figure_per_modality_and_m_ref(sweep: Path, tmp_path: Path, monkeypatch) -> None:
    calls: list[tuple[dict, Path, dict]] = []

    def fake_plot(curves: dict, path: Path, **kw: Any) -> Path:
        calls.append((dict(curves), Path(path), kw))
        Path(path).write_bytes(b"\x89PNG")
        return Path(path)

    monkeypatch.setattr(report, "plot_function", lambda: fake_plot)
    out = tmp_path / "out"
    paths = report.write_report(report.collect(sweep), out, sweep_dir=sweep)
    figures = sorted(k for k in paths if k.startswith("sparsification"))
    assert figures == [
        "sparsification_rgb_mref10",
        "sparsification_rgb_mref25",
        "sparsification_tsdf_mref10",
        "sparsification_tsdf_mref25",
    ]
    assert all(paths[k] == out / f"{k}.png" and paths[k].is_file() for k in figures)
    labels = {tuple(c) for c, _, _ in calls}
    assert labels == {("heteroscedastic", "mc_dropout", "random")}  # in the paper's order
    assert all(kw["metric"] == "mae" and "M_ref" in kw["title"] for _, _, kw in calls)


def test_plots_skipped_without_a_plot_function(sweep: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(report, "plot_function", lambda: None)
    paths = report.write_report(report.collect(sweep), tmp_path / "out", sweep_dir=sweep)
    assert not any(k.startswith("sparsification") for k in paths)
    assert not list((tmp_path / "out").glob("*.png"))


def test_plot_function_is_none_without_the_plots_module(monkeypatch) -> None:
    import uniffield.eval

    monkeypatch.setitem(sys.modules, "uniffield.eval.plots", None)  # import raises ImportError
    monkeypatch.delattr(uniffield.eval, "plots", raising=False)
    assert report.plot_function() is None


def test_real_plots(sweep: Path, tmp_path: Path) -> None:
    """With ``uniffield.eval.plots`` (and matplotlib) present, the figures are PNG files."""
    pytest.importorskip("uniffield.eval.plots")
    if report.plot_function() is None:
        pytest.skip("uniffield.eval.plots has no plot_sparsification")
    rows = [r for r in report.collect(sweep) if r["meta/m_ref"] == 10]
    paths = report.write_plots(rows, tmp_path, sweep)
    assert sorted(paths) == ["sparsification_rgb_mref10", "sparsification_tsdf_mref10"]
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in paths.values())


# ----------------------------------------------------------------------------- the command
def test_report_command_prints_tables_and_paths(sweep: Path) -> None:
    r = run(["report", str(sweep), "--out", str(sweep / "report")])
    assert r.returncode == 0, r.stderr
    assert "## Uncertainty: rgb" in r.stdout
    assert f"wrote {sweep / 'report' / 'uncertainty.csv'}" in r.stdout
    assert "skipped 1 run(s) without metrics.json: 7" in r.stderr


def test_report_command_on_a_folder_without_metrics_exits_2(tmp_path: Path) -> None:
    (tmp_path / "empty" / "0" / ".hydra").mkdir(parents=True)
    r = run(["report", str(tmp_path / "empty")])
    assert r.returncode == 2
    assert "no metrics.json" in r.stderr and str(tmp_path / "empty") in r.stderr


def test_report_command_names_a_broken_file(sweep: Path) -> None:
    (sweep / "7" / "metrics.json").write_text("{")
    r = run(["report", str(sweep)])
    assert r.returncode == 2 and "7/metrics.json" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_report_help_without_heavy_imports() -> None:
    code = (
        "import sys, uniffield.cli as c; rc = c.main(['report', '--help']); "
        "heavy = [m for m in ('torch', 'open3d', 'hydra', 'matplotlib') if m in sys.modules]; "
        "print('RC', rc, 'HEAVY', heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "usage: uniffield report" in out.stdout and "--out" in out.stdout
    assert "RC 0 HEAVY []" in out.stdout


# ----------------------------------------------------------------------------- launchers
@pytest.mark.parametrize(
    ("launcher", "target", "extra"),
    [
        ("joblib", "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher", {}),
        (
            "local_parallel",
            "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher",
            {"n_jobs": 2},
        ),
        (
            "submitit_slurm",
            "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher",
            {},
        ),
    ],
)
def test_launchers_compose(launcher: str, target: str, extra: dict) -> None:
    """The launcher plugins' config groups reach the CLI (Hydra refuses ``-m`` with
    ``--cfg``, so the launcher is composed without it, as a multirun would)."""
    r = run(["train", f"hydra/launcher={launcher}", "--cfg", "hydra"])
    assert r.returncode == 0, r.stderr[-2000:]
    cfg = yaml.safe_load(r.stdout)["hydra"]
    assert cfg["launcher"]["_target_"] == target
    assert cfg["runtime"]["choices"]["hydra/launcher"] == launcher
    for k, v in extra.items():
        assert cfg["launcher"][k] == v


def test_slurm_launcher_overrides_compose() -> None:
    r = run(
        [
            "train",
            "hydra/launcher=submitit_slurm",
            "hydra.launcher.partition=gpu",
            "hydra.launcher.timeout_min=240",
            "hydra.launcher.gpus_per_node=1",
            "--cfg",
            "hydra",
        ]
    )
    assert r.returncode == 0, r.stderr[-2000:]
    launcher = yaml.safe_load(r.stdout)["hydra"]["launcher"]
    assert (launcher["partition"], launcher["timeout_min"], launcher["gpus_per_node"]) == (
        "gpu",
        240,
        1,
    )


@pytest.mark.slow
def test_parallel_sweep_then_report(tmp_path: Path) -> None:
    """A real two-job sweep with the joblib launcher, then ``uniffield report`` on it."""
    sweep = tmp_path / "sweep"
    tiny = [
        "dataset.width=80",
        "dataset.height=60",
        "dataset.num_frames=6",
        "max_frames=3",
        "metrics.reference=none",
        "progress=false",
    ]
    args = ["fuse", "-m", "hydra/launcher=local_parallel", "grid.voxel_size=0.16,0.24"]
    r = run([*args, *tiny, f"out={sweep}"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Joblib.Parallel(n_jobs=2" in r.stdout + r.stderr
    assert [x["meta/run"] for x in report.collect(sweep)] == ["0", "1"]
    r = run(["report", str(sweep)], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (sweep / "uncertainty.csv").is_file()


def test_a_figure_the_plot_refuses_is_skipped(sweep: Path, tmp_path: Path, monkeypatch) -> None:
    def picky_plot(curves: dict, path: Path, **kw: Any) -> Path:
        if "tsdf" in kw["title"]:
            raise ValueError("fractions must increase")
        Path(path).write_bytes(b"\x89PNG")
        return Path(path)

    monkeypatch.setattr(report, "plot_function", lambda: picky_plot)
    rows = [r for r in report.collect(sweep) if r["meta/m_ref"] == 10]
    paths = report.write_report(rows, tmp_path / "out", sweep_dir=sweep)
    assert [k for k in paths if k.startswith("sparsification")] == ["sparsification_rgb_mref10"]
    assert (tmp_path / "out" / "uncertainty.csv").is_file()
    assert not list((tmp_path / "out").glob(".*tmp*"))


def test_a_broken_curves_file_is_named(sweep: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(report, "plot_function", lambda: lambda *a, **k: None)
    (sweep / "2" / "curves.json").write_text("{")
    with pytest.raises(InputError, match=r"2/curves\.json"):
        report.write_report(report.collect(sweep), tmp_path / "out", sweep_dir=sweep)
