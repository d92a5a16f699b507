"""Language queries (issue 14): relevancy, uncertainty weighting, clusters, embedding spaces,
``FeatureField.query_text`` and ``uniffield query``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from uniffield.errors import ConfigError, InputError
from uniffield.search.clusters import candidates, localise
from uniffield.search.query import QuerySettings, look_at
from uniffield.search.relevancy import (
    DEFAULT_NEGATIVES,
    confidence,
    negatives_for,
    normalise,
    relevancy,
    weighted,
)

from .test_cli import run


def test_relevancy_matches_the_softmax_formula() -> None:
    rng = np.random.default_rng(0)
    f = rng.normal(size=(50, 8)).astype(np.float32)
    q = rng.normal(size=8).astype(np.float32)
    neg = rng.normal(size=(3, 8)).astype(np.float32)
    got = relevancy(f, q, neg, temperature=7.0)

    def unit(x):
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    cq = unit(f) @ unit(q)
    cn = unit(f) @ unit(neg).T
    want = []
    for i in range(len(f)):  # min over negatives of softmax(tau [c_q, c_i])[0], by hand
        p = [np.exp(7 * cq[i]) / (np.exp(7 * cq[i]) + np.exp(7 * cn[i, k])) for k in range(3)]
        want.append(min(p))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # the query itself is the most relevant feature; a negative is below 0.5
    assert relevancy(q[None], q, neg)[0] > 0.5 > relevancy(neg[:1], q, neg)[0]
    # no negatives: sigmoid(tau cos)
    np.testing.assert_allclose(
        relevancy(f, q, np.zeros((0, 8)), 2.0), 1 / (1 + np.exp(-2 * cq)), rtol=1e-5
    )
    with pytest.raises(InputError, match="4-d"):
        relevancy(f, q[:4], neg)
    with pytest.raises(ConfigError, match="temperature"):
        relevancy(f, q, neg, 0.0)


def test_negatives_leave_out_the_query() -> None:
    assert "wall" not in negatives_for(" Wall ", DEFAULT_NEGATIVES)
    assert negatives_for("a red mug", DEFAULT_NEGATIVES) == list(DEFAULT_NEGATIVES)


def test_normalise_and_confidence() -> None:
    u = np.array([0.0, 1.0, 2.0, 3.0, 4.0, np.inf])
    np.testing.assert_allclose(normalise(u, "minmax"), [0, 0.25, 0.5, 0.75, 1, 1])
    q = normalise(np.arange(101.0), "quantile", (0.1, 0.9))
    assert q[5] == 0 and q[95] == 1 and q[50] == pytest.approx(0.5)
    assert (normalise(np.ones(4), "minmax") == 0).all()  # constant: no one is less sure
    assert confidence("none", u, None) is None
    ut, uf = np.array([0.0, 1.0, 2.0]), np.array([2.0, 1.0, 0.0])
    np.testing.assert_allclose(confidence("spatial", ut, uf, "minmax"), [1, 1 / 1.5, 0.5])
    np.testing.assert_allclose(
        confidence("product", ut, uf, "minmax"), [1 / 2, 1 / 2.25, 1 / 2], rtol=1e-6
    )
    with pytest.raises(ConfigError, match="weighting"):
        confidence("inverse", ut, uf)
    with pytest.raises(InputError, match="feature uncertainty"):
        confidence("product", ut, None)
    with pytest.raises(ConfigError, match="quantiles"):
        normalise(ut, "quantile", (0.9, 0.1))


def test_weighting_discounts_the_evidence_above_chance() -> None:
    rel = np.array([0.9, 0.9, 0.7, 0.4, 0.2], np.float32)
    conf = np.array([1.0, 0.5, 1.0, 0.5, 1.0], np.float32)
    assert weighted(rel, None) is not None and np.array_equal(weighted(rel, None), rel)
    # evidence: 0.5 + c (r - 0.5) above chance; at or below chance the relevancy is kept
    np.testing.assert_allclose(weighted(rel, conf), [0.9, 0.7, 0.7, 0.4, 0.2], rtol=1e-6)
    # an uncertain strong answer still outranks every point no closer to the query than to a
    # negative, which the multiplicative discount does not keep (0.45 < a certain 0.5)
    assert weighted(np.array([0.9]), np.array([0.5]))[0] > 0.5
    np.testing.assert_allclose(weighted(rel, conf, "relevancy"), rel * conf, rtol=1e-6)
    assert weighted(np.array([0.9]), np.array([0.5]), "relevancy")[0] < 0.5
    # monotone in the relevancy at a fixed confidence, and never above it
    r = np.linspace(0.01, 0.99, 99, dtype=np.float32)
    for c in (0.0, 0.3, 1.0):
        s = weighted(r, np.full_like(r, c))
        assert (np.diff(s) >= 0).all() and (s <= r + 1e-7).all()
    with pytest.raises(ConfigError, match="discount"):
        weighted(rel, conf, "inverse")


def test_localise_finds_the_best_blob() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal([0, 0, 0], 0.03, size=(40, 3))  # the answer
    b = rng.normal([2, 0, 0], 0.03, size=(40, 3))  # a weaker one
    c = rng.uniform(-1, 3, size=(200, 3))  # background
    pts = np.concatenate([a, b, c])
    s = np.concatenate([np.full(40, 0.9), np.full(40, 0.8), np.full(200, 0.1)])
    s[0] = 1.0  # the peak is in the answer
    got = localise(pts, s, uncertainty=np.full(len(s), 0.2), top_k=5, relative=0.5, eps=0.1)
    assert len(got) == 2
    assert np.linalg.norm(got[0].centre) < 0.05 and got[0].points == 40
    assert got[0].score == pytest.approx((0.9 * 39 + 1.0) / 40, rel=1e-5)
    assert np.linalg.norm(got[1].centre - [2, 0, 0]) < 0.05
    assert (got[0].box_min <= got[0].centre).all() and (got[0].centre <= got[0].box_max).all()
    assert got[0].uncertainty == pytest.approx(0.2)
    d = got[0].to_dict()
    assert json.loads(json.dumps(d))["points"] == 40
    # relative keeps only what scores close to the best
    assert len(localise(pts, s, top_k=5, relative=0.95, eps=0.1, min_points=1)) == 1
    assert set(candidates(s, 0.85, 0.0)) == set(range(40))
    assert localise(np.zeros((0, 3)), np.zeros(0)) == []
    with pytest.raises(ConfigError):
        localise(pts, s, top_k=0)


def test_settings_are_checked() -> None:
    assert QuerySettings.from_config({"weighting": "spatial", "unknown": 1}).weighting == "spatial"
    for bad in ({"weighting": "x"}, {"normalisation": "z"}, {"surface": "points"},
                {"temperature": -1}, {"quantiles": [0.5, 0.2]}, {"discount": "all"}):  # fmt: skip
        with pytest.raises(ConfigError):
            QuerySettings(**bad)


def test_look_at_points_the_optical_axis_at_the_target() -> None:
    pose = look_at(np.array([1.0, 2.0, 1.5]), np.array([3.0, 2.0, 1.0]))
    fwd = pose[:3, 2]
    want = np.array([2.0, 0.0, -0.5]) / np.linalg.norm([2.0, 0.0, -0.5])
    np.testing.assert_allclose(fwd, want, atol=1e-9)
    np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-9)
    assert pose[2, 1] < 0  # image "down" points down in a z-up world
    assert np.isfinite(look_at(np.zeros(3), np.array([0, 0, 1.0]))).all()  # along "up"


# ------------------------------------------------------------------------- with a real field


@pytest.fixture(scope="module")
def field_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    """The shipped checkpoint's field of a synthetic test scene (10 frames, 160x120, 8 cm),
    saved, and the scene."""
    from uniffield import plugins
    from uniffield.field import FeatureField
    from uniffield.shipped import checkpoint_path
    from uniffield.training.data import scene_grid

    scene = plugins.registries().build(
        "dataset", {"name": "synthetic", "split": "test", "scene": 0, "num_frames": 10,
                    "width": 160, "height": 120},
    )  # fmt: skip
    field = FeatureField.from_checkpoint(
        checkpoint_path("shipped"), grid=scene_grid(scene, 0.08, 8)
    )
    for i in range(len(scene)):
        field.integrate(scene.get_frame(i))
    path = tmp_path_factory.mktemp("query") / "field.uff"
    field.save(path)
    return path, scene


def test_query_text_on_a_field(field_file) -> None:
    from uniffield.field import FeatureField
    from uniffield.search.query import query_text

    path, scene = field_file
    field = FeatureField.load(path)
    res = field.query_text("sofa", settings=QuerySettings(top_k=2))
    n = len(res.points)
    assert n > 1000 and res.relevancy.shape == (n,) and res.score.shape == (n,)
    assert res.relevancy.min() > 0 and res.relevancy.max() < 1
    assert res.confidence is None and np.array_equal(res.score, res.relevancy)
    assert 1 <= len(res.clusters) <= 2 and res.best is res.clusters[0]
    lo, hi = field.grid.origin, np.asarray(field.grid.origin) + np.asarray(field.grid.dims) * 0.08
    assert ((res.best.centre >= lo) & (res.best.centre <= hi)).all()
    assert "sofa" not in res.negatives and "wall" in res.negatives
    # weighting by the TSDF's confidence discounts each point's evidence above chance by it
    # (the learned features of this field find the floor above chance, not the sofa)
    w = field.query_text("sofa", settings=QuerySettings(weighting="spatial"))
    assert w.confidence is not None and w.confidence.min() >= 0 and w.confidence.max() <= 1
    fl = field.query_text("floor", settings=QuerySettings(weighting="spatial"))
    above = fl.relevancy > 0.5
    assert 0.01 < above.mean() < 0.99 and fl.confidence.min() < 0.9
    expect = np.where(above, 0.5 + fl.confidence * (fl.relevancy - 0.5), fl.relevancy)
    np.testing.assert_allclose(fl.score, expect, rtol=1e-6)
    m = field.query_text("floor", settings=QuerySettings(weighting="spatial", discount="relevancy"))
    np.testing.assert_allclose(m.score, m.relevancy * m.confidence, rtol=1e-6)
    np.testing.assert_allclose(w.relevancy, res.relevancy, rtol=1e-5)  # the same features
    # any uncertainty method supplies the uncertainties: random ones change the weights
    from uniffield.uncertainty.baselines import RandomUncertainty

    field.uncertainty_method = RandomUncertainty(seed=3)
    r = field.query_text("sofa", settings=QuerySettings(weighting="spatial"))
    assert not np.allclose(r.confidence, w.confidence)
    field.uncertainty_method = None
    # the zero crossing: where the decoded TSDF changes sign between observed voxel centres
    z = query_text(field, "sofa", settings=QuerySettings(surface="zero_crossing"))
    assert 0.5 * n < len(z.points) < 2 * n and z.mesh is None
    # query by example: the feature at a point is most relevant to itself
    p = res.points[np.argmax(res.relevancy)]
    ex = field.query_example(p)
    assert ex.relevancy[np.argmin(np.linalg.norm(ex.points - p, axis=1))] >= np.quantile(
        ex.relevancy, 0.99
    )


def test_query_errors(field_file, tmp_path: Path) -> None:
    from uniffield.field import FeatureField
    from uniffield.text.hashing import HashingTextEncoder

    path, _ = field_file
    field = FeatureField.load(path)
    with pytest.raises(InputError, match="empty"):
        field.query_text("   ")
    with pytest.raises(ConfigError, match=r"space 'hashing-64-3'.*space 'minilm-l6'"):
        field.query_text("sofa", text_encoder="hashing")
    with pytest.raises(ConfigError, match="space"):
        field.query_text("sofa", text_encoder=HashingTextEncoder(dim=384))
    with pytest.raises(InputError, match=r"finite point"):
        field.query_example([0.0, 1.0])
    # a field distilled from a visual-only teacher answers by example only
    field.config = {**field.config, "teacher": {"name": "dino_onnx", "path": None}}
    with pytest.raises(InputError, match="visual-only.*example"):
        field.query_text("sofa")
    # a field without a teacher / without a feature head
    field.config = {**field.config, "teacher": {"name": "none"}}
    with pytest.raises(InputError, match="names no teacher"):
        field.query_text("sofa")
    field.model.feature_dim = 0
    with pytest.raises(InputError, match="no feature head"):
        field.query_text("sofa")


def test_query_command(field_file, tmp_path: Path) -> None:
    path, scene = field_file
    out = tmp_path / "q"
    r = run(["query", "a sofa", f"field={path}", f"out={out}", "progress=false", "top_k=2",
             "width=64", "height=48", "weighting=product"])  # fmt: skip
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "results.json").read_text())
    assert res["query"] == "a sofa" and res["space"] == "minilm-l6"
    assert res["settings"]["weighting"] == "product"
    assert 1 <= len(res["clusters"]) <= 2
    c = res["clusters"][0]
    assert set(c) >= {"centre", "box_min", "box_max", "score", "uncertainty", "points"}
    assert "1. score" in r.stdout and "results.json" in r.stdout
    assert (out / "relevancy.ply").stat().st_size > 1000
    cams = json.loads((out / "cameras.json").read_text())
    assert len(cams) == len(res["clusters"]) == res["views"]
    m = np.load(out / "relevancy_00.npy")
    assert m.shape == (48, 64) and m.max() > 0 and (out / "relevancy_00.png").is_file()
    # given cameras, and a query with quotes in it
    out2 = tmp_path / "q2"
    cam_file = out / "cameras.json"
    r = run(["query", f"field={path}", "the sofa's cushion", f"camera={cam_file}:0",
             f"out={out2}", "progress=false"])  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads((out2 / "results.json").read_text())["query"] == "the sofa's cushion"
    assert sorted(p.name for p in out2.glob("relevancy_*.npy")) == ["relevancy_00.npy"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["   "], "empty"),
        ([], "give the query"),
        (["sofa", "text_encoder=hashing"], "space 'hashing-64-3'"),
        (["sofa", "teacher=maskclip_onnx"], "not teacher=maskclip_onnx"),
        (["sofa", "weighting=inverse"], "weighting"),
    ],
)
def test_query_command_errors(field_file, tmp_path: Path, args: list[str], message: str) -> None:
    path, _ = field_file
    r = run(["query", *args, f"field={path}", f"out={tmp_path / 'e'}", "progress=false"])
    assert r.returncode != 0
    assert message in r.stderr and r.stderr.count("\n") <= 2, r.stderr
    assert not (tmp_path / "e" / "results.json").exists()


def test_query_by_example_command(field_file, tmp_path: Path) -> None:
    path, _ = field_file
    out = tmp_path / "ex"
    r = run(["query", "example=[2.0,2.0,0.5]", f"field={path}", f"out={out}", "progress=false",
             "width=32", "height=24", "top_k=1"])  # fmt: skip
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "results.json").read_text())
    assert res["query"].startswith("example@2.000,2.000,0.500") and res["negatives"] == []
    assert len(res["clusters"]) == 1
    r = run(["query", "sofa", "example=[2.0,2.0,0.5]", f"field={path}", f"out={tmp_path / 'x'}"])
    assert r.returncode != 0 and "not both" in r.stderr


def test_the_first_bare_argument_is_the_query() -> None:
    from uniffield.cli import query_arguments

    assert query_arguments(["a red mug", "field=f"]) == ["text='a red mug'", "field=f"]
    assert query_arguments(["--cfg", "job", "it's"]) == ["--cfg", "job", "text='it\\'s'"]
    assert query_arguments(["field=f", "text=x"]) == ["field=f", "text=x"]


def test_tile_starts_cover_the_image_on_the_stride() -> None:
    from uniffield.teachers.onnx_teacher import tile_starts

    for length, tile, step in ((448, 224, 16), (640, 224, 14 * 2), (224, 224, 16), (300, 112, 4)):
        starts = tile_starts(length, tile, 0.25, step)
        assert starts[0] == 0 and starts[-1] + tile >= length - step
        assert all(s % step == 0 for s in starts)
        assert all(b - a <= tile * 0.75 + step for a, b in zip(starts, starts[1:]))
