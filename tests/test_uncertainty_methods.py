"""The inference role of the uncertainty methods (``uniffield.uncertainty.estimate``): the
aggregation of realisations, MC dropout, deep ensembles, the indicator-only and random
baselines, through :meth:`FeatureField.query` and :meth:`FeatureField.render`."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy.stats import spearmanr

from uniffield.errors import ConfigError, InputError
from uniffield.field import FeatureField
from uniffield.field.scheduler import ChunkPlan
from uniffield.types import Camera
from uniffield.uncertainty.baselines import IndicatorOnly, RandomUncertainty
from uniffield.uncertainty.estimate import (
    MIN_VARIANCE,
    POINT_PAIRS,
    RENDER_PAIRS,
    Request,
    aggregate,
)
from uniffield.uncertainty.heteroscedastic import Heteroscedastic
from uniffield.uncertainty.sampling import Ensemble, McDropout, mc_dropout_refine

from .test_field import CKPT, TINY

CONF = Path(__file__).resolve().parents[1] / "uniffield" / "conf" / "uncertainty"
FLOOR = math.log(MIN_VARIANCE)
FRAMES = range(0, 40, 8)  # 5 frames
T = 3  # MC dropout passes in these tests
needs_ckpt = pytest.mark.skipif(not CKPT.exists(), reason=f"no shipped checkpoint at {CKPT}")


# ----------------------------------------------------------------------------- fixtures
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene() -> Any:
    from uniffield.data.synthetic import SyntheticScene

    return SyntheticScene("test", 0, num_frames=40, width=160, height=120, noise=True)


@pytest.fixture(scope="module")
def tiny_model() -> Any:
    """``tests.test_field``'s tiny model (its batch-norm statistics too), with the heads' zero-
    initialised layers (residual means, log-variances) drawn at random, so that every output,
    not only the feature, depends on ``V_psi``."""
    from uniffield.model import build_model

    torch.manual_seed(0)
    model = build_model(TINY, 4).eval()
    with torch.no_grad():
        for m in model.refiner.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
        for m in model.heads.modules():
            if isinstance(m, torch.nn.Linear) and not m.weight.any():
                m.weight.normal_(0.0, 0.3)
                m.bias.normal_(0.0, 0.3)
    return model


@pytest.fixture(scope="module")
def tiny_grid(tiny_model: Any, scene: Any) -> Any:
    from uniffield.training.data import scene_grid

    return scene_grid(scene, 0.12, tiny_model.refiner.multiple_of)


def _tiny_field(model: Any, grid: Any, scene: Any, frames: Any = FRAMES) -> FeatureField:
    field = FeatureField(model, grid, chunk=16, block_size=4, config=TINY)
    for i in frames:
        field.integrate(scene.get_frame(i))
    field.refined()
    return field


@pytest.fixture(scope="module")
def tiny_field(tiny_model: Any, tiny_grid: Any, scene: Any) -> FeatureField:
    """A lazy tiny field, 5 frames, no method (never given one: tests use copies)."""
    return _tiny_field(tiny_model, tiny_grid, scene)


@pytest.fixture(scope="module")
def pts(tiny_grid: Any) -> np.ndarray:
    """400 points inside the tiny grid and 2 outside."""
    p = np.random.default_rng(0).uniform(tiny_grid.lower, tiny_grid.upper, (402, 3))
    p[-2] = tiny_grid.upper + 1.0
    p[-1] = tiny_grid.lower - 1.0
    return p


@pytest.fixture(scope="module")
def cam(scene: Any) -> Camera:
    """A small view between two integrated frames: about a third of its pixels hit a surface."""
    return scene.get_frame(5).camera.scaled(40, 30)


@pytest.fixture(scope="module")
def plain_points(tiny_field: FeatureField, pts: np.ndarray) -> dict[str, np.ndarray]:
    return tiny_field.query(pts)


def _with(field: FeatureField, method: Any) -> FeatureField:
    """A shallow copy of ``field`` (shared volumes) holding ``method``."""
    new = copy.copy(field)
    new.uncertainty_method = method
    return new


def _voxels(grid: Any, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(ijk, inside, clear)``: voxel indices, inside the grid, and not within 1e-4 voxel of
    a voxel face (where float32 and float64 may pick different voxels)."""
    x = (np.asarray(points, np.float64) - grid.lower) / grid.voxel_size
    ijk = np.floor(x).astype(np.int64)
    inside = ((ijk >= 0) & (ijk < np.asarray(grid.dims))).all(axis=1)
    frac = x - np.floor(x)
    clear = ((frac > 1e-4) & (frac < 1 - 1e-4)).all(axis=1)
    return ijk, inside, clear


def _indicator_by_hand(field: FeatureField) -> tuple[np.ndarray, float]:
    """``log(s^2 + s0^2) - log1p(n)`` per voxel and ``log(s0^2)``, float64, from the statistics."""
    st = field.statistics
    count = st.count.double().numpy()
    m2 = st.m2.double().numpy()
    var = m2.sum(0) / (np.maximum(count, 1) * st.channels)
    s02 = var[count > 0].mean()
    return np.log(var + s02) - np.log1p(count), float(np.log(s02))


# ----------------------------------------------------------------------------- 1. aggregate
@pytest.mark.parametrize("lib", ["numpy", "torch"])
def test_aggregate_by_hand(lib: str) -> None:
    """x = 1, 3 with log-variances log 1, log 3: mean 2, epistemic variance 1 (population),
    total 1 + 2; per-channel variances are averaged; aleatoric_scale multiplies."""
    arr = np.asarray if lib == "numpy" else (lambda v: torch.tensor(v, dtype=torch.float32))
    ok = np.ndarray if lib == "numpy" else torch.Tensor

    def outs() -> list[dict[str, Any]]:
        return [
            {"tsdf": arr([[1.0]]), "tsdf_logvar": arr([[0.0]]), "rgb": arr([[1.0, 10.0]])},
            {"tsdf": arr([[3.0]]), "tsdf_logvar": arr([[math.log(3)]]), "rgb": arr([[3.0, 20.0]])},
        ]

    pairs = {"tsdf_logvar": "tsdf", "rgb_logvar": "rgb"}
    epi = aggregate(iter(outs()), pairs, include_aleatoric=False)
    assert set(epi) == {"tsdf", "tsdf_logvar", "rgb", "rgb_logvar"}
    assert all(isinstance(v, ok) for v in epi.values())
    np.testing.assert_allclose(np.asarray(epi["tsdf"]), [[2.0]], atol=1e-6)
    np.testing.assert_allclose(np.asarray(epi["rgb"]), [[2.0, 15.0]], atol=1e-6)
    np.testing.assert_allclose(np.asarray(epi["tsdf_logvar"]), [[0.0]], atol=1e-6)
    # per-channel population variances 1 and 25, averaged; no aleatoric part for rgb
    np.testing.assert_allclose(np.asarray(epi["rgb_logvar"]), [[math.log(13.0)]], atol=1e-6)
    assert tuple(epi["rgb_logvar"].shape) == (1, 1)

    tot = aggregate(iter(outs()), pairs, include_aleatoric=True)
    np.testing.assert_allclose(np.asarray(tot["tsdf_logvar"]), [[math.log(1 + 2)]], atol=1e-6)
    np.testing.assert_allclose(np.asarray(tot["rgb_logvar"]), [[math.log(13.0)]], atol=1e-6)
    sc = aggregate(iter(outs()), pairs, include_aleatoric=True, aleatoric_scale={"tsdf_logvar": 2})
    np.testing.assert_allclose(np.asarray(sc["tsdf_logvar"]), [[math.log(1 + 4)]], atol=1e-6)

    # identical realisations: the variance is clamped at MIN_VARIANCE (a finite log)
    same = aggregate(iter([outs()[0], outs()[0]]), pairs, include_aleatoric=False)
    np.testing.assert_allclose(np.asarray(same["tsdf_logvar"]), [[FLOOR]], rtol=1e-6)
    with pytest.raises(ConfigError, match="no realisation"):
        aggregate(iter([]), pairs, include_aleatoric=True)


# ----------------------------------------------------------------------------- 2. heteroscedastic
def test_heteroscedastic_method_equals_no_method(
    tiny_field: FeatureField, pts: np.ndarray, cam: Camera
) -> None:
    """The default method is one plain pass: bit-identical queries and renders."""
    f = _with(tiny_field, Heteroscedastic())
    a, b = tiny_field.query(pts), f.query(pts)
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    for fast in (True, False):
        ra, rb = tiny_field.render(cam, fast=fast), f.render(cam, fast=fast)
        assert set(ra) == set(rb)
        for k in ra:
            np.testing.assert_array_equal(ra[k], rb[k])
    assert f.uncertainty_method.stats() == {}


# ----------------------------------------------------------------------------- 3. MC dropout
@pytest.fixture(scope="module")
def manual_passes(tiny_field: FeatureField, pts: np.ndarray) -> list[dict[str, np.ndarray]]:
    """T realisations refined by hand with the masks of seed 7 + t, queried at ``pts``."""
    return [
        tiny_field.realisation(refine=mc_dropout_refine(tiny_field.model, 7 + t)).query(pts)
        for t in range(T)
    ]


def _sampled_logvar(passes: list[dict[str, np.ndarray]], key: str, aleatoric: bool) -> np.ndarray:
    """log(population variance over passes, channel-averaged (+ mean exp of their logvar))."""
    vals = np.stack([p[POINT_PAIRS[key]] for p in passes]).astype(np.float64)
    var = vals.var(axis=0).mean(axis=-1, keepdims=True)
    if aleatoric:
        var = var + np.mean([np.exp(p[key].astype(np.float64)) for p in passes], axis=0)
    return np.log(np.maximum(var, MIN_VARIANCE))


@pytest.mark.parametrize("aleatoric", [True, False])
def test_mc_dropout_query_is_mean_and_spread_of_manual_passes(
    tiny_field: FeatureField,
    pts: np.ndarray,
    manual_passes: list[dict[str, np.ndarray]],
    aleatoric: bool,
) -> None:
    """Outputs: the mean over the T passes; log-variances: log of their spread (+ aleatoric)."""
    f = _with(tiny_field, McDropout(samples=T, seed=7, include_aleatoric=aleatoric))
    out = f.query(pts)
    assert set(out) == set(manual_passes[0])
    for k in ("tsdf", "rgb", "feature"):
        mean = np.mean(np.stack([p[k] for p in manual_passes]).astype(np.float64), axis=0)
        np.testing.assert_allclose(out[k], mean, rtol=0, atol=1e-6)
    # the passes differ (dropout on), yet only a little for this tiny random model
    spread = np.abs(manual_passes[0]["tsdf"] - manual_passes[1]["tsdf"])
    assert spread[:-2].max() > 1e-5
    for key in POINT_PAIRS:
        want = _sampled_logvar(manual_passes, key, aleatoric)
        assert out[key].shape == want.shape == (len(pts), 1)
        if aleatoric:
            np.testing.assert_allclose(out[key], want, rtol=0, atol=1e-5, err_msg=key)
        else:  # float32 accumulation: spreads of 1e-5 on values ~0.5 have ~1e-3 relative error
            got = np.exp(out[key].astype(np.float64))
            np.testing.assert_allclose(got, np.exp(want), rtol=1e-3, atol=1e-11, err_msg=key)
            assert (want > FLOOR + 1).mean() > 0.5  # most points do spread
    if not aleatoric:  # outside the grid every pass gives tsdf = +1: no spread at all
        np.testing.assert_allclose(out["tsdf_logvar"][-2:], FLOOR, rtol=1e-6)


def test_mc_dropout_is_seeded_and_leaves_global_rng(
    tiny_field: FeatureField, pts: np.ndarray
) -> None:
    """Same seed, same outputs (refined again, no cache); the global RNG state is unchanged;
    another seed gives other values."""
    f = _with(tiny_field, McDropout(samples=T, seed=11, cache=False))
    torch.manual_seed(123)
    state = torch.get_rng_state()
    a = f.query(pts)
    assert torch.equal(torch.get_rng_state(), state)
    b = f.query(pts)
    assert torch.equal(torch.get_rng_state(), state)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    # another seed (Dropout3d drops whole channels: with few channels two seeds may draw the
    # same masks, so take seeds whose passes all differ)
    c = _with(tiny_field, McDropout(samples=T, seed=100)).query(pts)
    for k in ("tsdf", "rgb", "feature", "tsdf_logvar"):
        assert np.abs(c[k] - a[k]).max() > 1e-6, k


def test_mc_dropout_cache(
    tiny_model: Any, tiny_grid: Any, scene: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A second estimate refines nothing (the T volumes are kept); a new frame refines them again;
    ``stats()`` reports the passes and the bytes of one ``V_psi``."""
    field = _tiny_field(tiny_model, tiny_grid, scene, frames=range(0, 40, 10))
    method = McDropout(samples=T, seed=0)
    field.uncertainty_method = method
    calls = []
    original = ChunkPlan.refine_volume  # a frozen dataclass: patched on the class

    def counting(self: ChunkPlan, *args: Any, **kw: Any) -> Any:
        calls.append(1)
        return original(self, *args, **kw)

    monkeypatch.setattr(ChunkPlan, "refine_volume", counting)
    p = np.random.default_rng(3).uniform(tiny_grid.lower, tiny_grid.upper, (100, 3))
    a = field.query(p)
    assert len(calls) == T and len(method._volumes) == T
    first = list(method._volumes)
    st = method.stats()
    assert st["passes"] == T and st["seconds_per_pass"] > 0
    v = field.refined()
    assert st["bytes_per_pass"] == v.numel() * v.element_size()

    b = field.query(p)
    assert len(calls) == T  # no refinement
    assert all(x is y for x, y in zip(method._volumes, first))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert method.stats()["passes"] == T

    field.integrate(scene.get_frame(35))
    c = field.query(p)
    assert len(calls) == 2 * T
    assert len(method._volumes) == T
    assert not any(x is y for x, y in zip(method._volumes, first))
    assert np.abs(c["tsdf"] - a["tsdf"]).max() > 1e-4  # the new frame changed the field

    nocache = McDropout(samples=T, seed=0, cache=False)
    field.uncertainty_method = nocache
    d = field.query(p)
    assert len(calls) == 3 * T and nocache._volumes == []
    for k in c:
        np.testing.assert_array_equal(c[k], d[k])


def test_mc_dropout_bind_refuses(tiny_model: Any, tiny_grid: Any) -> None:
    """A refiner without dropout, a field in average mode; the field keeps no method."""
    from uniffield.model import build_model

    cfg = copy.deepcopy(TINY)
    cfg["refiner"]["dropout"] = 0.0
    plain = FeatureField(build_model(cfg, 4).eval(), tiny_grid, chunk=16, block_size=4)
    with pytest.raises(ConfigError, match=r"refiner\.dropout"):
        plain.uncertainty_method = McDropout()
    assert plain.uncertainty_method is None
    avg = FeatureField(tiny_model, tiny_grid, mode="average", chunk=16, block_size=4)
    with pytest.raises(ConfigError, match="lazy"):
        avg.uncertainty_method = McDropout()
    assert avg.uncertainty_method is None


@pytest.mark.parametrize(
    "kw", [{"samples": 1}, {"samples": 0}, {"samples": True}, {"samples": 2.5}]
)
def test_mc_dropout_bad_settings(kw: dict[str, Any]) -> None:
    with pytest.raises(ConfigError, match="samples"):
        McDropout(**kw)


def test_sampling_include_aleatoric_must_be_bool() -> None:
    with pytest.raises(ConfigError, match="include_aleatoric"):
        McDropout(include_aleatoric="yes")  # type: ignore[arg-type]


def test_mc_dropout_render(tiny_field: FeatureField, cam: Camera) -> None:
    """Only the requested layers come back although each pass also renders depth; the mean and
    spread are those of the passes' renders (u_tsdf: the depth variance, m^2, plus the passes'
    TSDF variance times the truncation squared)."""
    method = McDropout(samples=T, seed=1)
    f = _with(tiny_field, method)
    out = f.render(cam, ["rgb", "u_tsdf"], fast=True)
    assert set(out) == {"rgb", "u_tsdf"}
    assert out["rgb"].shape == (30, 40, 3) and out["u_tsdf"].shape == (30, 40, 1)
    assert all(v.dtype == np.float32 for v in out.values())
    opacity = tiny_field.render(cam, ["opacity"], fast=True)["opacity"][..., 0]
    assert (opacity > 0.5).any()
    assert np.isfinite(out["u_tsdf"][opacity > 0.5]).all()

    # by hand, from the T cached volumes (the same realisations)
    assert len(method._volumes) == T
    maps = [
        f.realisation(volume=v).render(cam, ["rgb", "depth", "u_tsdf"], fast=True)
        for v in method._volumes
    ]
    rgb = np.mean([m["rgb"].astype(np.float64) for m in maps], axis=0)
    np.testing.assert_allclose(out["rgb"], rgb, rtol=0, atol=1e-6)
    depth_var = np.var([m["depth"].astype(np.float64) for m in maps], axis=0)
    alea = np.mean([np.exp(m["u_tsdf"].astype(np.float64)) for m in maps], axis=0)
    want = np.log(np.maximum(depth_var + alea * tiny_field.truncation**2, MIN_VARIANCE))
    np.testing.assert_allclose(out["u_tsdf"], want, rtol=0, atol=1e-5)


# ----------------------------------------------------------------------------- 4. ensemble
@pytest.fixture(scope="module")
def member_ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The shipped checkpoint copied as it is, and with its weights perturbed (seeded)."""
    if not CKPT.exists():
        pytest.skip(f"no shipped checkpoint at {CKPT}")
    d = tmp_path_factory.mktemp("members")
    ckpt = torch.load(CKPT, weights_only=True)
    torch.save(ckpt, d / "same.ckpt")
    g = torch.Generator().manual_seed(0)
    sd = {}
    for k, v in ckpt["state_dict"].items():
        if v.is_floating_point() and "running_var" not in k:  # keep the variances positive
            v = v + 0.01 * torch.randn(v.shape, generator=g, dtype=v.dtype)
        sd[k] = v
    torch.save({**ckpt, "state_dict": sd}, d / "perturbed.ckpt")
    return {"same": d / "same.ckpt", "perturbed": d / "perturbed.ckpt"}


@pytest.fixture(scope="module")
def ship_grid(scene: Any) -> Any:
    from uniffield.training.checkpoint import load_module
    from uniffield.training.data import scene_grid

    if not CKPT.exists():
        pytest.skip(f"no shipped checkpoint at {CKPT}")
    return scene_grid(scene, 0.08, load_module(CKPT).model.refiner.multiple_of)


def _ship_field(path: Path, grid: Any, scene: Any, method: Any = None) -> FeatureField:
    field = FeatureField.from_checkpoint(path, grid=grid, block_size=4)
    if method is not None:
        field.uncertainty_method = method
    for i in FRAMES:
        field.integrate(scene.get_frame(i))
    return field


@pytest.fixture(scope="module")
def ship_pts(ship_grid: Any) -> np.ndarray:
    return np.random.default_rng(1).uniform(ship_grid.lower, ship_grid.upper, (300, 3))


@pytest.fixture(scope="module")
def ens_same(member_ckpts: dict[str, Path], ship_grid: Any, scene: Any) -> FeatureField:
    """The shipped field with 3 identical members (itself, the checkpoint, an exact copy)."""
    method = Ensemble([str(CKPT), str(member_ckpts["same"])], include_aleatoric=False)
    return _ship_field(CKPT, ship_grid, scene, method)


@pytest.fixture(scope="module")
def ens_perturbed(member_ckpts: dict[str, Path], ship_grid: Any, scene: Any) -> FeatureField:
    """The shipped field with one perturbed member."""
    method = Ensemble([str(member_ckpts["perturbed"])], include_aleatoric=False)
    return _ship_field(CKPT, ship_grid, scene, method)


@needs_ckpt
def test_ensemble_estimate_runs(ens_same: FeatureField, ship_pts: np.ndarray) -> None:
    out = ens_same.query(ship_pts[:10])
    assert out["tsdf"].shape == (10, 1)
    member = ens_same.uncertainty_method._fields[0]
    assert ens_same.uncertainty_method.stats()["bytes_per_pass"] == member.memory_bytes


@needs_ckpt
def test_ensemble_identical_members_equal_the_single_field(
    ens_same: FeatureField, ship_grid: Any, scene: Any, ship_pts: np.ndarray, cam: Camera
) -> None:
    """Identical members: the single field's outputs; no epistemic spread (the floor)."""
    single = _ship_field(CKPT, ship_grid, scene)
    want, out = single.query(ship_pts), ens_same.query(ship_pts)
    method = ens_same.uncertainty_method
    assert method.stats()["passes"] == 3
    assert set(out) == set(want)
    for k in POINT_PAIRS.values():
        np.testing.assert_allclose(out[k], want[k], rtol=0, atol=1e-5, err_msg=k)
    for k in POINT_PAIRS:
        np.testing.assert_allclose(out[k], FLOOR, rtol=0, atol=1e-3, err_msg=k)
    method.include_aleatoric = True  # total = the members' (equal) aleatoric variance
    try:
        tot = ens_same.query(ship_pts)
    finally:
        method.include_aleatoric = False
    for k in POINT_PAIRS:
        np.testing.assert_allclose(tot[k], want[k], rtol=0, atol=1e-5, err_msg=k)

    r_want = single.render(cam, ["rgb", "depth"], fast=True)
    r = ens_same.render(cam, ["rgb", "depth", "u_tsdf"], fast=True)
    assert set(r) == {"rgb", "depth", "u_tsdf"}
    np.testing.assert_allclose(r["rgb"], r_want["rgb"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(r["depth"], r_want["depth"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(r["u_tsdf"], FLOOR, rtol=0, atol=1e-3)


@needs_ckpt
def test_ensemble_perturbed_member(
    ens_perturbed: FeatureField,
    member_ckpts: dict[str, Path],
    ship_grid: Any,
    scene: Any,
    ship_pts: np.ndarray,
) -> None:
    """Two different members: the mean of the two fields' outputs and log((a - b)^2 / 4)."""
    a = _ship_field(CKPT, ship_grid, scene).query(ship_pts)
    b = _ship_field(member_ckpts["perturbed"], ship_grid, scene).query(ship_pts)
    out = ens_perturbed.query(ship_pts)
    for k in POINT_PAIRS.values():
        np.testing.assert_allclose(out[k], (a[k] + b[k]) / 2, rtol=0, atol=1e-5, err_msg=k)
    for key, value in POINT_PAIRS.items():
        above = out[key][:, 0] > FLOOR + 1  # not everywhere: e.g. both TSDFs +1 in free space
        assert above.mean() > 0.6, key
        var = (((a[value].astype(np.float64) - b[value]) / 2) ** 2).mean(-1, keepdims=True)
        np.testing.assert_allclose(
            np.exp(out[key]), np.maximum(var, MIN_VARIANCE), rtol=1e-3, atol=1e-9, err_msg=key
        )
    assert ens_perturbed.uncertainty_method.stats()["passes"] == 2


def test_ensemble_set_after_integrating_refused(tiny_field: FeatureField) -> None:
    with pytest.raises(ConfigError, match="before integrating"):
        copy.copy(tiny_field).uncertainty_method = Ensemble(["a.ckpt", "b.ckpt"])


@needs_ckpt
def test_ensemble_members_follow_integrate(member_ckpts: dict[str, Path], scene: Any) -> None:
    """Every member integrates the frames the field integrates (on a coarse grid, fast)."""
    method = Ensemble([str(member_ckpts["same"])])
    field = FeatureField.from_checkpoint(CKPT, bounds=scene.bounds(), voxel_size=0.2, block_size=4)
    field.uncertainty_method = method
    (member,) = method._fields
    assert member.grid == field.grid and member.frames_integrated == 0
    for i in (0, 20):
        field.integrate(scene.get_frame(i))
        assert member.frames_integrated == field.frames_integrated
    assert torch.equal(member.statistics.count, field.statistics.count)
    assert torch.equal(member.statistics.m2, field.statistics.m2)


@needs_ckpt
def test_ensemble_members_share_the_fused_teacher(
    member_ckpts: dict[str, Path], scene: Any
) -> None:
    """With teacher fusion, every realisation answers with the host's fused teacher features
    (fused once, not once per member): the ensemble's feature there is the teacher's, and its
    feature variance that of the fused features alone."""
    from uniffield.field.semantic import frame_feature_points

    class Const:
        dim = 384

        def features(self, frame: Any) -> np.ndarray:
            v = np.zeros((384, 3, 4), np.float32)
            v[0] = 1.0
            return v

    method = Ensemble([str(member_ckpts["perturbed"])], include_aleatoric=False)
    field = FeatureField.from_checkpoint(CKPT, bounds=scene.bounds(), voxel_size=0.2, block_size=4)
    if field.model.feature_dim != 384:
        pytest.skip("the shipped checkpoint's features are not 384-d")
    field.uncertainty_method = method
    field.attach_teacher(Const())
    for i in (0, 20):
        field.integrate(scene.get_frame(i))
    (member,) = method._fields
    assert member.semantics is None and field.semantics.frames == 2
    single = FeatureField.from_checkpoint(CKPT, bounds=scene.bounds(), voxel_size=0.2)
    single.attach_teacher(Const())
    for i in (0, 20):
        single.integrate(scene.get_frame(i))
    torch.testing.assert_close(field.semantics.counts, single.semantics.counts)
    pts, _ = frame_feature_points(scene.get_frame(20), Const(), stride=8)
    out = field.query(pts.numpy())
    np.testing.assert_allclose(out["feature"][:, 0], 1.0, atol=1e-5)
    assert (out["feature_logvar"] < np.log(1e-6)).all()


def test_ensemble_bad_members(tiny_model: Any, tiny_grid: Any, tmp_path: Path) -> None:
    for members, self_ in (([], True), (["a.ckpt"], False), ([], False)):
        with pytest.raises(ConfigError, match="at least 2 members"):
            Ensemble(members, include_self=self_)
    with pytest.raises(ConfigError, match="members"):
        Ensemble("a.ckpt")  # type: ignore[arg-type]
    fresh = FeatureField(tiny_model, tiny_grid, chunk=16, block_size=4)
    with pytest.raises(InputError, match=r"uncertainty\.members"):
        fresh.uncertainty_method = Ensemble([str(tmp_path / "missing.ckpt")])
    assert fresh.uncertainty_method is None


@needs_ckpt
def test_ensemble_refuses_another_field(
    ens_same: FeatureField, ship_pts: np.ndarray, scene: Any
) -> None:
    """A copy of the field (shares the method, not its identity) cannot use the members."""
    other = copy.copy(ens_same)
    with pytest.raises(ConfigError, match="another field"):
        other.query(ship_pts[:5])
    method = ens_same.uncertainty_method
    req = Request("points", lambda f, k: {}, points=torch.zeros(1, 3))
    with pytest.raises(ConfigError, match="another field"):
        method.estimate(other, req)
    with pytest.raises(ConfigError, match="another field"):
        method.integrate(other, scene.get_frame(1))
    assert ens_same.frames_integrated == method._fields[0].frames_integrated == len(FRAMES)


# ----------------------------------------------------------------------------- 5. indicator
def test_indicator_only_at_points(
    tiny_field: FeatureField, pts: np.ndarray, plain_points: dict[str, np.ndarray]
) -> None:
    """``log(s^2 + s0^2) - log1p(n)`` of each point's voxel, in every log-variance key;
    ``log(s0^2)`` outside the grid; the other outputs are the plain field's."""
    out = _with(tiny_field, IndicatorOnly()).query(pts)
    assert set(out) == set(plain_points)
    u, outside = _indicator_by_hand(tiny_field)
    ijk, inside, clear = _voxels(tiny_field.grid, pts)
    assert inside[:-2].all() and not inside[-2:].any()
    keep = inside & clear
    want = u[ijk[keep, 0], ijk[keep, 1], ijk[keep, 2]]
    for k in POINT_PAIRS:
        assert out[k].shape == (len(pts), 1) and out[k].dtype == np.float32
        np.testing.assert_allclose(out[k][keep, 0], want, rtol=0, atol=1e-5, err_msg=k)
        np.testing.assert_allclose(out[k][~inside, 0], outside, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(out[k], out["tsdf_logvar"])
    assert keep.sum() > 390
    for k in POINT_PAIRS.values():
        np.testing.assert_array_equal(out[k], plain_points[k])
    # the observed and the unobserved are both sampled
    count = tiny_field.statistics.count.numpy()[ijk[keep, 0], ijk[keep, 1], ijk[keep, 2]]
    assert (count > 0).any() and (count == 0).any()


def test_indicator_only_more_frames_less_uncertain() -> None:
    """Same variance, more observations: lower; an unobserved voxel: log(s0^2)."""
    channels, var = 4, 0.5
    count = torch.tensor([[[1.0, 4.0, 0.0]]])
    m2 = torch.stack([var * count * channels / 2] * 2)  # two groups, half the M2 each
    fake = SimpleNamespace(statistics=SimpleNamespace(count=count, m2=m2, channels=channels))
    u, outside = IndicatorOnly.volume(fake)
    assert u[0, 0, 1] < u[0, 0, 0]
    np.testing.assert_allclose(float(u[0, 0, 0]), math.log(var + var) - math.log(2), atol=1e-6)
    np.testing.assert_allclose(float(u[0, 0, 1]), math.log(var + var) - math.log(5), atol=1e-6)
    np.testing.assert_allclose(float(u[0, 0, 2]), math.log(var), atol=1e-6)
    assert outside == pytest.approx(math.log(var))


def test_indicator_only_unobserved_voxels_take_the_outside_value(tiny_field: FeatureField) -> None:
    """An unobserved voxel is ``log(s0^2)``, the value outside the grid; voxels seen by few
    disagreeing frames may rank above it (the docstring says so)."""
    u, outside = IndicatorOnly.volume(tiny_field)
    unseen = tiny_field.statistics.count == 0
    assert bool(unseen.any())
    np.testing.assert_allclose(u[unseen].numpy(), outside, atol=1e-5)


@pytest.mark.parametrize("fast", [True, False])
def test_indicator_only_render(tiny_field: FeatureField, cam: Camera, fast: bool) -> None:
    """At each hit pixel the value of its surface point's voxel, log(s0^2) where no surface was
    found; colour and depth are the plain field's. The surface: the fast render's
    ``surface_depth``, or a reference render's ``depth / opacity`` where the opacity > 0.5."""
    extra = ["surface_depth"] if fast else ["opacity"]
    plain = tiny_field.render(cam, ["rgb", "depth", *extra], fast=fast)
    f = _with(tiny_field, IndicatorOnly())
    out = f.render(cam, ["rgb", "depth", "u_rgb", "u_tsdf"], fast=fast)
    assert set(out) == {"rgb", "depth", "u_rgb", "u_tsdf"}
    np.testing.assert_array_equal(out["rgb"], plain["rgb"])
    np.testing.assert_array_equal(out["depth"], plain["depth"])
    np.testing.assert_array_equal(out["u_rgb"], out["u_tsdf"])
    assert out["u_tsdf"].shape == (30, 40, 1) and out["u_tsdf"].dtype == np.float32

    if fast:
        z = plain["surface_depth"][..., 0].astype(np.float64)
        hit = z > 0
        assert 0.1 < hit.mean() < 0.9  # both kinds of pixel in the view
    else:
        depth = plain["depth"][..., 0].astype(np.float64)
        opacity = plain["opacity"][..., 0].astype(np.float64)
        hit = (opacity > 0.5) & (depth > 0)
        z = np.where(hit, depth / np.maximum(opacity, 1e-6), 0.0)
        assert hit.any()
    v, w = np.nonzero(hit)
    rays = np.stack([(w - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(len(v))], -1)
    world = (rays * z[hit][:, None]) @ cam.pose[:3, :3].T + cam.pose[:3, 3]
    u, outside = _indicator_by_hand(tiny_field)
    ijk, inside, clear = _voxels(tiny_field.grid, world)
    ijk = np.minimum(np.maximum(ijk, 0), np.asarray(tiny_field.grid.dims) - 1)
    want = np.where(inside, u[ijk[:, 0], ijk[:, 1], ijk[:, 2]], outside)
    got = out["u_tsdf"][hit, 0]
    assert clear.mean() > 0.9
    np.testing.assert_allclose(got[clear], want[clear], rtol=0, atol=1e-5)
    np.testing.assert_allclose(out["u_tsdf"][~hit, 0], outside, rtol=0, atol=1e-5)

    # a view that asks no uncertainty is one plain pass
    only = f.render(cam, ["rgb"], fast=fast)
    assert set(only) == {"rgb"}
    np.testing.assert_array_equal(only["rgb"], plain["rgb"])


# ----------------------------------------------------------------------------- 6. random
def test_random_uncertainty(
    tiny_field: FeatureField,
    pts: np.ndarray,
    plain_points: dict[str, np.ndarray],
    scene: Any,
    cam: Camera,
) -> None:
    """Uniform in [0, 1) as every uncertainty, seeded, new draws per call; the outputs kept."""
    f = _with(tiny_field, RandomUncertainty(seed=3))
    a, b = f.query(pts), f.query(pts)
    c = _with(tiny_field, RandomUncertainty(seed=3)).query(pts)
    d = _with(tiny_field, RandomUncertainty(seed=4)).query(pts)
    assert set(a) == set(plain_points)
    for k in POINT_PAIRS:
        assert a[k].shape == (len(pts), 1) and a[k].dtype == np.float32
        assert a[k].min() >= 0 and a[k].max() < 1
        np.testing.assert_array_equal(a[k], c[k])
        assert not np.array_equal(a[k], b[k]) and not np.array_equal(a[k], d[k])
    assert not np.array_equal(a["rgb_logvar"], a["tsdf_logvar"])
    for k in POINT_PAIRS.values():
        np.testing.assert_array_equal(a[k], plain_points[k])
    t = f.query(torch.from_numpy(pts))  # tensors in, tensors out
    assert isinstance(t["tsdf_logvar"], torch.Tensor) and t["tsdf_logvar"].dtype == torch.float32
    assert float(t["tsdf_logvar"].min()) >= 0 and float(t["tsdf_logvar"].max()) < 1

    r = f.render(cam, ["rgb", "u_rgb", "u_tsdf"], fast=True)
    plain = tiny_field.render(cam, ["rgb"], fast=True)
    np.testing.assert_array_equal(r["rgb"], plain["rgb"])
    for k in ("u_rgb", "u_tsdf"):
        assert r[k].shape == (30, 40, 1) and r[k].min() >= 0 and r[k].max() < 1

    # no relation to the field's error
    p = np.random.default_rng(5).uniform(tiny_field.grid.lower, tiny_field.grid.upper, (2000, 3))
    out = f.query(p)
    gt = np.clip(scene.sdf(p) / tiny_field.truncation, -1, 1)
    err = np.abs(out["tsdf"][:, 0] - gt)
    rho = spearmanr(out["tsdf_logvar"][:, 0], err).statistic
    assert abs(rho) < 0.1


# ----------------------------------------------------------------------------- 7. registry
@pytest.mark.parametrize(
    "name", ["heteroscedastic", "mc_dropout", "ensemble", "indicator_only", "random"]
)
def test_registry_builds_each_method(name: str) -> None:
    from uniffield.plugins import registries

    cfg = OmegaConf.load(CONF / f"{name}.yaml")
    assert cfg.name == name
    method = registries().build("uncertainty", cfg)
    assert callable(method.loss) and callable(method.estimate)
    assert method.name == name
    if name == "heteroscedastic":
        return
    g = torch.Generator().manual_seed(0)
    plain = torch.rand(16, 3, generator=g)
    logvar = torch.randn(16, 1, generator=g)
    for p in (1.0, 0.0):
        built = registries().build("uncertainty", {**OmegaConf.to_container(cfg), "p": p})
        want = Heteroscedastic(p=p).loss(plain, logvar)
        assert torch.equal(built.loss(plain, logvar), want)
        assert torch.equal(built.loss(plain, None), plain.mean())


def test_registry_methods_defaults() -> None:
    from uniffield.plugins import registries

    mc = registries().build("uncertainty", OmegaConf.load(CONF / "mc_dropout.yaml"))
    assert (mc.samples, mc.seed, mc.cache, mc.include_aleatoric) == (10, 0, True, True)
    ens = registries().build("uncertainty", OmegaConf.load(CONF / "ensemble.yaml"))
    assert ens.members == ["ensemble_1", "ensemble_2"] and ens.include_self
    assert registries().build("uncertainty", {"name": "none"}) is None


# ----------------------------------------------------------------------------- 8. the setter
def test_setting_a_method_without_estimate(tiny_field: FeatureField) -> None:
    f = copy.copy(tiny_field)
    for bad in (object(), SimpleNamespace(estimate=1), PlainLossLike()):
        with pytest.raises(InputError, match="estimate"):
            f.uncertainty_method = bad
        assert f.uncertainty_method is None
    f.uncertainty_method = SimpleNamespace(estimate=lambda field, req: req.run(field, req.keys))
    assert f.query(np.zeros((2, 3)))["tsdf"].shape == (2, 1)
    f.uncertainty_method = None
    assert f.uncertainty_method is None


class PlainLossLike:
    """A training-only method (a loss, no estimate)."""

    def loss(self, plain: torch.Tensor, log_variance: torch.Tensor | None) -> torch.Tensor:
        return plain.mean()


def test_pairs_cover_the_render_layers() -> None:
    assert set(RENDER_PAIRS.values()) <= {"rgb", "feature", "depth"}
    assert POINT_PAIRS == {"rgb_logvar": "rgb", "feature_logvar": "feature", "tsdf_logvar": "tsdf"}
