"""``uniffield eval``: the frame split, the per-view scores, the run (metrics, resume, pictures)
and a sweep merged by ``uniffield report``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from uniffield.commands import eval as eval_cmd
from uniffield.errors import ConfigError
from uniffield.eval import report
from uniffield.eval.suite import score_view, summarize

from .conftest import REPO
from .test_cli import run

CKPT = REPO / "checkpoints" / "synthetic_small" / "model.ckpt"
needs_ckpt = pytest.mark.skipif(not CKPT.exists(), reason=f"no shipped checkpoint at {CKPT}")

#: A tiny evaluation: one 64x48 scene of 8 frames, 3 references, 2 targets.
TINY = [
    "eval.scenes=1",
    "eval.m_ref=3",
    "eval.targets=2",
    "eval.synthetic.width=64",
    "eval.synthetic.height=48",
    "eval.synthetic.num_frames=8",
    "progress=false",
]

#: The keys the issue asks every run's metrics.json for.
REQUIRED = [
    "ause_mae/rgb",
    "ause_mae/feature",
    "ause_mae/tsdf",
    "spearman/rgb",
    "spearman/feature",
    "spearman/tsdf",
    "spearman_significant/rgb",
    "spearman_significant/feature",
    "spearman_significant/tsdf",
    "nll/rgb",
    "nll/feature",
    "nll/tsdf",
    "psnr",
    "ssim",
    "feature_cosine",
    "fscore",
]


def test_split_frames_spreads_references_and_targets() -> None:
    ref, tgt = eval_cmd.split_frames(40, 10, 3)
    assert ref[0] == 0 and ref[-1] == 39 and len(ref) == 10
    assert len(tgt) == 3 and not set(ref) & set(tgt)
    with pytest.raises(ConfigError, match="eval.m_ref=39 \\+ eval.targets=3"):
        eval_cmd.split_frames(40, 39, 3)


def test_settings_are_checked() -> None:
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"eval": {"m_ref": 0}})
    with pytest.raises(ConfigError, match="eval.m_ref must be an integer >= 1"):
        eval_cmd.settings(cfg)


def _view(seed: int, good: bool) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """A synthetic view whose colour error the uncertainty ranks (good) or not."""
    rng = np.random.default_rng(seed)
    h, w = 24, 32
    gt = rng.random((h, w, 3)) * 0.8  # + error stays below 1 (no clipping)
    err = rng.random((h, w)) * 0.2
    pred = np.clip(gt + err[..., None], 0, 1)
    depth = 1.0 + rng.random((h, w))
    d_err = rng.random((h, w)) * 0.1
    u_rgb = np.log(err + 1e-3) if good else rng.random((h, w))
    maps = {
        "rgb": pred.astype(np.float32),
        "depth": (depth + d_err)[..., None].astype(np.float32),
        "u_rgb": u_rgb[..., None].astype(np.float32),
        "u_tsdf": np.log(d_err + 1e-3)[..., None].astype(np.float32),
    }
    return maps, gt, depth, np.ones((h, w), bool)


def test_score_view_and_summary() -> None:
    """A perfect ranking scores rho 1, AUSE 0 and significance on every view; a random one
    scores near 0; the summary averages the views."""
    rows = []
    for i, good in enumerate([True, True, False]):
        maps, gt, depth, hit = _view(i, good)
        row = score_view(maps, gt, depth, hit)
        rows.append(row)
        assert row["pixels"] == 24 * 32
        assert row["tsdf"]["rho"] == pytest.approx(1.0, abs=1e-9)
        assert row["tsdf"]["ause_mae"] == pytest.approx(0.0, abs=1e-6)
        if good:
            assert row["rgb"]["rho"] > 0.99
        else:
            assert abs(row["rgb"]["rho"]) < 0.15
    metrics, curves = summarize([{"views": rows}])
    assert metrics["views"] == 3
    assert metrics["spearman_significant/tsdf"] == 1.0
    assert metrics["spearman_significant/rgb"] == pytest.approx(2 / 3)
    assert metrics["spearman/rgb"] == pytest.approx(np.mean([r["rgb"]["rho"] for r in rows]))
    assert metrics["psnr"] == pytest.approx(np.mean([r["psnr"] for r in rows]))
    assert set(curves) == {"rgb", "tsdf"}
    c = curves["tsdf"]
    assert len(c["fractions"]) == 100
    assert c["ause"] == pytest.approx(0.0, abs=1e-6)
    assert all(not (isinstance(v, float) and math.isnan(v)) for v in metrics.values())


def test_score_view_without_valid_pixels() -> None:
    maps, gt, depth, hit = _view(0, True)
    row = score_view(maps, gt, depth, np.zeros_like(hit))
    assert row == {"pixels": 0}


def test_eval_needs_synthetic_scenes(compose) -> None:
    cfg = compose("eval", ["dataset=tum", "dataset.root=/nonexistent"])
    with pytest.raises(ConfigError, match="only synthetic scenes"):
        eval_cmd.scene_configs(cfg, eval_cmd.settings(cfg))


@needs_ckpt
def test_eval_run_writes_metrics_and_resumes(compose, tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "run"  # the compose fixture's out
    cfg = compose("eval", [*TINY, "uncertainty=random"])
    m = eval_cmd.run(cfg)
    for k in REQUIRED:
        assert k in m and math.isfinite(m[k]), k
    assert m["meta/uncertainty"] == "random" and m["meta/m_ref"] == 3
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["psnr"] == pytest.approx(m["psnr"])
    assert len(list((out / "scenes").glob("*.json"))) == 1
    for name in ("curves.json", "tables.md", "uncertainty.csv", "sparsification.png"):
        assert (out / name).is_file(), name
    assert (out / "error_uncertainty.png").is_file() and (out / "tsdf_slice.png").is_file()
    # random uncertainties rank nothing: rho near 0 (two 64x48 views)
    assert abs(m["spearman/rgb"]) < 0.2
    # a second run skips the scene it has
    monkeypatch.setattr(eval_cmd, "evaluate_scene", lambda *a, **k: pytest.fail("re-evaluated"))
    again = eval_cmd.run(cfg)
    assert again["psnr"] == pytest.approx(m["psnr"])


@needs_ckpt
@pytest.mark.slow
def test_eval_sweep_then_report(tmp_path: Path) -> None:
    """``uniffield eval -m uncertainty=... eval.m_ref=...`` runs from config alone and
    ``uniffield report`` merges it into one table."""
    sweep = tmp_path / "sweep"
    args = ["eval", "-m", "uncertainty=heteroscedastic,indicator_only", "eval.m_ref=2,3"]
    tiny = [a for a in TINY if not a.startswith("eval.m_ref=")]
    r = run([*args, *tiny, f"out={sweep}"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = report.collect(sweep)
    assert len(rows) == 4, r.stdout[-3000:] + r.stderr[-3000:]
    assert {(x["meta/uncertainty"], x["meta/m_ref"]) for x in rows} == {
        (u, m) for u in ("heteroscedastic", "indicator_only") for m in (2, 3)
    }
    r = run(["report", str(sweep)], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    table = (sweep / "uncertainty.csv").read_text()
    assert "indicator_only" in table and "heteroscedastic" in table
    assert (sweep / "sparsification_rgb_mref2.png").is_file()


@pytest.mark.slow
def test_train_depth_guidance_sweep_runs(tmp_path: Path) -> None:
    """``uniffield train -m model.depth_guidance=true,false`` runs as a sweep (``debug=fast``):
    one run directory per value, each with its checkpoint and the value in its config."""
    sweep = tmp_path / "sweep"
    args = ["train", "-m", "model.depth_guidance=true,false", "debug=fast", "progress=false"]
    r = run([*args, f"out={sweep}"], cwd=tmp_path, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    for job, value in (("0", True), ("1", False)):
        cfg = (sweep / job / ".hydra" / "config.yaml").read_text()
        assert f"depth_guidance: {str(value).lower()}" in cfg
        assert list((sweep / job).rglob("last.ckpt")), f"job {job} wrote no checkpoint"


def test_calibrated_nll_is_the_nll_of_the_rescaled_variance() -> None:
    """nll_calibrated: each scene's views under the variance scale fitted on the other scenes
    (the mean squared standardised error), equal to gaussian_nll of u + log a computed
    directly."""
    from uniffield.eval import uncertainty_metrics as um

    scenes, raw = [], []
    for s in range(3):
        views = []
        for i in range(2):
            maps, gt, depth, hit = _view(10 * s + i, True)
            maps["u_rgb"] = maps["u_rgb"] - 3.0 - 0.1 * s  # overconfident, all about alike
            views.append(score_view(maps, gt, depth, hit))
            raw.append((s, maps, gt))
        scenes.append({"views": views})
    metrics, _ = summarize(scenes)
    want = []
    for s in range(3):
        others = [(m, g) for t, m, g in raw if t != s]
        z = np.concatenate([((g - m["rgb"]) ** 2 / np.exp(m["u_rgb"])).ravel() for m, g in others])
        a = z.mean()
        for t, m, g in raw:
            if t == s:
                want.append(um.gaussian_nll(g, m["rgb"], m["u_rgb"][..., 0] + np.log(a)))
    assert metrics["nll_calibrated/rgb"] == pytest.approx(np.mean(want), rel=1e-5)
    assert metrics["nll_calibrated/rgb"] < metrics["nll/rgb"]
