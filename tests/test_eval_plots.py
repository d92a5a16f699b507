"""The pictures of ``uniffield eval`` (``uniffield.eval.plots``): each writes a PNG of the
expected shape, atomically, and rejects bad input with an InputError naming the argument."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from uniffield.errors import InputError
from uniffield.eval import plots
from uniffield.eval.uncertainty_metrics import mean_sparsification, sparsification


def _png(path: Path) -> Image.Image:
    assert path.is_file() and path.stat().st_size > 0
    img = Image.open(path)
    img.load()
    assert img.format == "PNG"
    return img


def _curve(seed: int, n: int = 20) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    f = np.linspace(0.0, 0.95, n)
    oracle = np.linspace(1.0, 0.0, n) ** 2
    return {"fractions": f, "oracle": oracle, "prediction": oracle + 0.1 * rng.random(n)}


def _views(n: int, h: int = 12, w: int = 16) -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        target = rng.random((h, w, 3))
        rgb = np.clip(target + 0.1 * rng.standard_normal((h, w, 3)), 0, 1)
        valid = np.ones((h, w), bool)
        valid[:2] = False
        out.append(
            {
                "target": target,
                "rgb": rgb,
                "error": np.abs(rgb - target).mean(-1),
                "uncertainty": rng.standard_normal((h, w)),
                "valid": valid,
            }
        )
    return out


def _listing(folder: Path) -> list[str]:
    return sorted(os.listdir(folder))


# ----------------------------------------------------------------------------- sparsification
def test_sparsification_from_real_curves(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    gt = rng.random((3, 16, 16, 3))
    pred = gt + 0.2 * rng.standard_normal(gt.shape)
    good_u = np.abs(pred - gt).mean(-1) + 0.01 * rng.random(gt.shape[:-1])
    bad_u = rng.random(gt.shape[:-1])
    curves = {
        "informed": mean_sparsification(
            [sparsification(p, g, u) for p, g, u in zip(pred, gt, good_u)]
        ),
        "random": mean_sparsification(
            [sparsification(p, g, u) for p, g, u in zip(pred, gt, bad_u)]
        ),
    }
    assert curves["informed"].ause < curves["random"].ause
    out = plots.plot_sparsification(curves, tmp_path / "sparsification.png", title="rgb")
    assert out == tmp_path / "sparsification.png"
    img = _png(out)
    assert img.width > img.height  # one landscape panel
    assert _listing(tmp_path) == ["sparsification.png"]  # no temporary file left behind
    # Each summary's oracle is normalised by its own curves' maximum: two oracles, one a method.
    fig = plots.sparsification_figure(curves)
    labels = [line.get_label() for line in fig.axes[0].get_lines()]
    assert labels[:2] == ["oracle (informed)", "oracle (random)"] and len(labels) == 4
    assert f"informed (AUSE {curves['informed'].ause:.4f})" in labels


def test_sparsification_distinct_oracles_and_dicts(tmp_path: Path) -> None:
    a, b = _curve(0), _curve(1)
    b["oracle"] = b["oracle"] * 0.5
    b["prediction"] = b["oracle"] + 0.05
    fig = plots.sparsification_figure({"a": a, "b": b})
    labels = [line.get_label() for line in fig.axes[0].get_lines()]
    assert "oracle (a)" in labels and "oracle (b)" in labels
    ause = float(np.trapezoid(a["prediction"] - a["oracle"], a["fractions"]))
    assert f"a (AUSE {ause:.4f})" in labels
    _png(plots.plot_sparsification({"a": a, "b": b}, tmp_path / "s.png"))
    # Methods with the same oracle share one dashed curve, labelled "oracle".
    c = {**a, "prediction": a["oracle"] + 0.2}
    labels = [
        line.get_label()
        for line in plots.sparsification_figure({"a": a, "c": c}).axes[0].get_lines()
    ]
    assert labels.count("oracle") == 1 and len(labels) == 3


def test_sparsification_multi_modality_one_panel_each(tmp_path: Path) -> None:
    curves = {
        "rgb": {"ours": _curve(0), "baseline": _curve(1)},
        "feature": {"ours": _curve(2)},
        "tsdf": {"ours": _curve(3)},
    }
    fig = plots.sparsification_figure(curves, title="all")
    assert len(fig.axes) == 3
    assert [ax.get_title() for ax in fig.axes] == ["rgb", "feature", "tsdf"]
    single = _png(plots.plot_sparsification({"ours": _curve(0)}, tmp_path / "one.png"))
    multi = _png(plots.plot_sparsification(curves, tmp_path / "three.png"))
    assert multi.width > 2 * single.width and multi.height == single.height
    # Four modalities wrap onto a second row of three; the empty slots are removed.
    curves["depth"] = {"ours": _curve(4)}
    assert len(plots.sparsification_figure(curves).axes) == 4
    four = _png(plots.plot_sparsification(curves, tmp_path / "four.png"))
    assert four.height > multi.height


@pytest.mark.parametrize(
    ("curves", "names"),
    [
        ({"ours": {**_curve(0), "oracle": np.zeros(7)}}, ["curves['ours'].oracle", "length"]),
        ({"ours": {"fractions": np.linspace(0, 1, 5), "oracle": np.ones(5)}}, ["'prediction'"]),
        ({"rgb": {"ours": {**_curve(0), "prediction": np.ones(3)}}}, ["curves['rgb']['ours']"]),
        ({}, ["curves", "empty"]),
        ({"ours": _curve(0), "rgb": {"ours": _curve(1)}}, ["curves", "mixes"]),
        ({"ours": 3.0}, ["curves['ours']"]),
        ({"ours": {**_curve(0), "metric": "rmse"}}, ["metric"]),
    ],
)
def test_sparsification_bad_input(tmp_path: Path, curves: Any, names: list[str]) -> None:
    with pytest.raises(InputError) as exc:
        plots.plot_sparsification(curves, tmp_path / "s.png")
    for name in names:
        assert name in str(exc.value)
    assert _listing(tmp_path) == []


# ----------------------------------------------------------------------------- error / uncertainty
def test_error_uncertainty_rows_and_columns(tmp_path: Path) -> None:
    one = _png(plots.plot_error_uncertainty(_views(1), tmp_path / "one.png"))
    three = _png(
        plots.plot_error_uncertainty(_views(3), tmp_path / "three.png", titles=["a", "b", "c"])
    )
    assert three.height > 2 * one.height and three.width == one.width
    fig = plots.error_uncertainty_figure(_views(2))
    # 2 rows x 4 images, and a colour bar for the error and for the uncertainty of each row.
    assert len(fig.axes) == 2 * 4 + 2 * 2
    assert [ax.get_title() for ax in fig.axes[:4]] == [
        "target",
        "prediction",
        "error",
        "uncertainty",
    ]


def test_error_uncertainty_partial_views_and_masks(tmp_path: Path) -> None:
    views = _views(2)
    del views[0]["target"], views[1]["valid"]
    views[1]["uncertainty"][0, 0] = np.inf  # shown grey, ignored by the colour range
    fig = plots.error_uncertainty_figure([{"error": views[0]["error"]}])
    assert len(fig.axes) == 2  # only the columns present: error and its colour bar
    # The uncertainty's colour range: its 1st-99th percentiles over the valid pixels.
    u = views[0]["uncertainty"]
    fig = plots.error_uncertainty_figure([views[0]])
    im = next(ax for ax in fig.axes if ax.get_title() == "uncertainty").get_images()[0]
    lo, hi = np.percentile(u[views[0]["valid"]], [1, 99])
    assert im.get_clim() == pytest.approx((lo, hi))
    assert np.ma.getmaskarray(im.get_array())[:2].all()  # outside valid: NaN (grey)
    assert not np.ma.getmaskarray(im.get_array())[2:].any()
    _png(plots.plot_error_uncertainty(views, tmp_path / "partial.png"))


@pytest.mark.parametrize(
    ("make", "names"),
    [
        (lambda v: v + [v[0]] * 8, ["views", "9"]),
        (lambda v: [{**v[0], "error": np.zeros((3, 4))}], ["views[0]['error']", "(3, 4)"]),
        (lambda v: [v[0], {**v[0], "error": np.zeros((12, 16, 3))}], ["views[1]['error']"]),
        (lambda v: [{**v[0], "rgb": np.zeros((12, 16))}], ["views[0]['rgb']"]),
        (lambda v: [{**v[0], "valid": np.ones((2, 2), bool)}], ["views[0]['valid']"]),
        (lambda v: [{**v[0], "err": v[0]["error"]}], ["views[0]", "'err'"]),
        (lambda v: [], ["views", "empty"]),
        (lambda v: [{"valid": v[0]["valid"]}], ["views[0]", "nothing to show"]),
    ],
)
def test_error_uncertainty_bad_input(tmp_path: Path, make: Any, names: list[str]) -> None:
    with pytest.raises(InputError) as exc:
        plots.plot_error_uncertainty(make(_views(1)), tmp_path / "e.png")
    for name in names:
        assert name in str(exc.value)
    with pytest.raises(InputError, match="titles"):
        plots.plot_error_uncertainty(_views(2), tmp_path / "e.png", titles=["only one"])
    assert _listing(tmp_path) == []


# ----------------------------------------------------------------------------- TSDF slice
def _volumes(shape: tuple[int, int, int] = (24, 12, 8)) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(2)
    err = np.abs(rng.standard_normal(shape))
    return err, np.log(err + 0.1) + 0.1 * rng.standard_normal(shape)


def test_tsdf_slice(tmp_path: Path) -> None:
    err, u = _volumes()
    wide = _png(plots.plot_tsdf_slice(err, u, tmp_path / "z.png", voxel_size=0.05))
    assert wide.width > wide.height  # two panels side by side
    tall = _png(plots.plot_tsdf_slice(err, u, tmp_path / "x.png", axis=0, index=3))
    assert tall.height > wide.height  # a (Y, Z) = (12, 8) slice is taller than (X, Y) = (24, 12)
    fig = plots.tsdf_slice_figure(err, u, voxel_size=0.05)
    panel = fig.axes[0]
    assert panel.get_xlabel() == "x (m)" and panel.get_ylabel() == "y (m)"
    assert "z = 4" in panel.get_title()  # the middle slice
    assert panel.get_images()[0].get_extent() == pytest.approx([0, 24 * 0.05, 0, 12 * 0.05])
    assert plots.tsdf_slice_figure(err, u).axes[0].get_xlabel() == "x (voxels)"


def test_tsdf_slice_picks_most_observed_and_masks(tmp_path: Path) -> None:
    err, u = _volumes()
    observed = np.zeros(err.shape, bool)
    observed[:, :, 6] = True
    observed[:5, :5, 1] = True
    fig = plots.tsdf_slice_figure(err, u, observed=observed)
    assert "z = 6" in fig.axes[0].get_title()
    fig = plots.tsdf_slice_figure(err, u, observed=observed, index=1)
    # The slice transposed, (Y, X); NaN (masked, grey) where unobserved.
    hidden = np.ma.getmaskarray(fig.axes[0].get_images()[0].get_array())
    assert hidden[5:, :].all() and hidden[:, 5:].all() and not hidden[:5, :5].any()
    _png(plots.plot_tsdf_slice(err, u, tmp_path / "obs.png", observed=observed))


@pytest.mark.parametrize(
    ("kwargs", "names"),
    [
        ({"index": 8}, ["index", "8"]),
        ({"index": -1}, ["index"]),
        ({"axis": 0, "index": 24}, ["index", "24"]),
        ({"axis": 3}, ["axis"]),
        ({"error": np.zeros((4, 4))}, ["error", "3-d"]),
        ({"uncertainty": np.zeros((4, 4, 4, 1))}, ["uncertainty"]),
        ({"observed": np.zeros((24, 12, 8), bool)}, ["observed"]),
        ({"observed": np.ones((2, 2, 2), bool)}, ["observed"]),
        ({"voxel_size": 0.0}, ["voxel_size"]),
    ],
)
def test_tsdf_slice_bad_input(tmp_path: Path, kwargs: dict[str, Any], names: list[str]) -> None:
    err, u = _volumes()
    args = {"error": err, "uncertainty": u, **kwargs}
    with pytest.raises(InputError) as exc:
        plots.plot_tsdf_slice(
            args.pop("error"), args.pop("uncertainty"), tmp_path / "t.png", **args
        )
    for name in names:
        assert name in str(exc.value)
    assert _listing(tmp_path) == []


# ----------------------------------------------------------------------------- atomic writes
def test_failed_save_leaves_no_partial_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    target = tmp_path / "sub" / "s.png"
    plots.plot_sparsification({"ours": _curve(0)}, target)
    before = target.read_bytes()

    def broken(self: FigureCanvasAgg, f: Any, *args: Any, **kwargs: Any) -> None:
        f.write(b"\x89PNG partial")
        raise OSError("disk full")

    monkeypatch.setattr(FigureCanvasAgg, "print_png", broken)
    with pytest.raises(OSError, match="disk full"):
        plots.plot_sparsification({"ours": _curve(1)}, target)
    assert target.read_bytes() == before  # the previous picture is intact
    with pytest.raises(OSError, match="disk full"):
        plots.plot_tsdf_slice(*_volumes(), tmp_path / "sub" / "new.png")
    assert _listing(tmp_path / "sub") == ["s.png"]  # no temporary file, no partial new file
