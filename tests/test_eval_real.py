"""``uniffield eval`` on recorded scans: one scene, held-out frames as targets, the Open3D fusion of
all frames as the reference geometry and the classical fusion of the same frames beside it.

The end-to-end test reads a small synthetic scene exported in the TUM layout (so every reader path
runs, and nothing needs ``../shared``); the real 7-Scenes test reads the shared kitchen and skips
where it is absent.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from uniffield.commands import eval as eval_cmd
from uniffield.errors import ConfigError

from .conftest import REPO, SEVENSCENES, needs_7scenes

CKPT = REPO / "checkpoints" / "synthetic_small" / "model.ckpt"
needs_ckpt = pytest.mark.skipif(not CKPT.exists(), reason=f"no shipped checkpoint at {CKPT}")

#: The view keys of the synthetic rows that real rows have too (no features: no labels).
VISUAL = ["psnr", "ssim", "depth_l1", "depth_abs_rel", "depth_rmse", "depth_delta1"]
UNCERTAINTY = ["ause_mae/rgb", "ause_mae/tsdf", "spearman/rgb", "spearman/tsdf", "nll/rgb"]
CLASSICAL = ["classical_psnr", "classical_depth_l1", "classical_fscore", "psnr_common"]


@pytest.fixture(scope="module")
def tum_scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12-frame 160x120 synthetic scene written in the TUM layout (``uniffield export``'s
    writer): a recorded scan as the readers see one, without labels or a mesh."""
    from uniffield.data.export import export_scene
    from uniffield.data.synthetic import SyntheticScene

    root = tmp_path_factory.mktemp("scan")
    scene = SyntheticScene("test", 1, num_frames=12, width=160, height=120, root=root / "cache")
    return export_scene(scene, root / "rgbd_dataset_tiny", "tum")


def test_pick_targets_and_scene_file() -> None:
    assert eval_cmd.pick_targets([4, 9, 14, 19, 24], 3) == [4, 14, 24]
    assert eval_cmd.pick_targets([4, 9], 20) == [4, 9]
    assert eval_cmd.pick_targets([4, 9, 14], None) == [4, 9, 14]
    assert eval_cmd.scene_file("7scenes-redkitchen") == "7scenes-redkitchen.json"
    assert eval_cmd.scene_file("tum/a b") == "tum_a_b.json"


def test_real_settings_are_checked(compose, tum_scan: Path) -> None:
    cfg = compose("eval", ["dataset=tum", f"dataset.root={tum_scan}"])
    ev = eval_cmd.settings(cfg)
    assert eval_cmd.real_data(cfg)
    assert ev["holdout_every"] == 5 and ev["image_scale"] == 0.5 and ev["targets_real"] == 20
    assert "split" not in cfg.dataset  # eval.yaml sets no split a real reader would refuse
    with pytest.raises(ConfigError, match="only synthetic scenes"):
        eval_cmd.scene_configs(cfg, ev)
    cfg = compose("eval", ["dataset=tum", f"dataset.root={tum_scan}", "eval.holdout_every=0"])
    with pytest.raises(ConfigError, match="eval.holdout_every=0"):
        eval_cmd.run(cfg)
    cfg = compose("eval", ["dataset=tum", f"dataset.root={tum_scan}", "eval.targets_real=0"])
    with pytest.raises(ConfigError, match="eval.targets_real must be an integer >= 1"):
        eval_cmd.settings(cfg)
    cfg = compose("eval", ["eval.image_scale=2"])
    with pytest.raises(ConfigError, match="eval.image_scale"):
        eval_cmd.settings(cfg)


@needs_ckpt
def test_eval_on_a_recorded_scan_end_to_end(
    compose, tum_scan: Path, tmp_path: Path, monkeypatch
) -> None:
    """12 frames, every 3rd held out (8 integrated, 4 held out), 2 of them scored at half size:
    the visual and spatial keys, the classical ones beside them, the scene file, resume."""
    out = tmp_path / "run"  # the compose fixture's out
    cfg = compose(
        "eval",
        [
            "dataset=tum",
            f"dataset.root={tum_scan}",
            "eval.holdout_every=3",
            "eval.targets_real=2",
            "eval.pictures=1",
        ],
    )
    m = eval_cmd.run(cfg)
    for k in [*VISUAL, *UNCERTAINTY, "fscore", "precision", "recall", *CLASSICAL]:
        assert k in m and math.isfinite(m[k]), k
    assert not [k for k in m if "feature" in k]
    assert not [k for k in m if k.startswith("tsdf3d")]
    assert 0.0 <= m["fscore"] <= 1.0 and 0.0 <= m["classical_fscore"] <= 1.0
    assert m["meta/dataset"] == "tum" and m["meta/m_ref"] == 8
    assert m["meta/holdout_every"] == 3 and m["meta/targets"] == 2 and m["meta/scenes"] == 1
    assert m["views"] == 2 and m["scenes"] == 1
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["classical_psnr"] == pytest.approx(m["classical_psnr"])
    files = list((out / "scenes").glob("*.json"))
    assert [f.name for f in files] == [eval_cmd.scene_file(m["meta/scene"])]
    res = json.loads(files[0].read_text())
    assert res["targets"] == [2, 11] and len(res["references"]) == 8
    assert res["reference"]["kind"] == "open3d" and res["reference"]["frames"] == 12
    assert set(res["mesh"]) == {"fscore", "precision", "recall"}
    view = res["views"][0]
    assert {"classical_psnr", "classical_depth_l1", "psnr_common"} <= set(view)
    for name in ("curves.json", "tables.md", "error_uncertainty.png"):
        assert (out / name).is_file(), name
    assert not (out / "tsdf_slice.png").exists()  # no exact TSDF on real data
    # a second run skips the scene it has
    monkeypatch.setattr(eval_cmd, "evaluate_real", lambda *a, **k: pytest.fail("re-evaluated"))
    again = eval_cmd.run(cfg)
    assert again["psnr"] == pytest.approx(m["psnr"])
    assert again["classical_fscore"] == pytest.approx(m["classical_fscore"])
    assert again["meta/m_ref"] == 8


@needs_ckpt
@needs_7scenes
@pytest.mark.slow
@pytest.mark.data
def test_eval_on_the_real_kitchen(compose, tmp_path: Path) -> None:
    """The shared 7-Scenes kitchen, 30 frames (every 10th): 24 integrated, 3 of the 6 held out
    scored at 320x240; plausible image and mesh scores for learned and classical."""
    cfg = compose(
        "eval",
        [
            "dataset=sevenscenes",
            f"dataset.root={SEVENSCENES}",
            "stride=10",
            "max_frames=30",
            "eval.targets_real=3",
            "eval.pictures=0",
        ],
    )
    m = eval_cmd.run(cfg)
    assert m["meta/dataset"] == "sevenscenes" and m["meta/m_ref"] == 24 and m["views"] == 3
    for k in ("psnr", "classical_psnr", "psnr_common"):
        assert 10.0 < m[k] < 35.0, (k, m[k])
    for k in ("depth_l1", "classical_depth_l1"):
        assert 0.0 < m[k] < 0.5, (k, m[k])
    for k in ("fscore", "classical_fscore"):
        assert 0.5 < m[k] <= 1.0, (k, m[k])
    for k in ("spearman/rgb", "spearman/tsdf"):
        assert math.isfinite(m[k]) and -1.0 <= m[k] <= 1.0, k
