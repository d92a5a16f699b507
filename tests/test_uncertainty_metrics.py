"""Uncertainty-evaluation metrics (issue #13): sparsification / AUSE / AURG, Spearman with a
one-sided test, Gaussian NLL, calibration, depth and feature metrics, the 3D TSDF helper, and
the re-exported PSNR / SSIM, each against hand-computed cases or a reference implementation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm, spearmanr

from uniffield.errors import InputError
from uniffield.eval import heldout, images
from uniffield.eval import uncertainty_metrics as um
from uniffield.eval.uncertainty_metrics import (
    DEFAULT_FRACTIONS,
    calibration,
    depth_metrics,
    feature_metrics,
    gaussian_nll,
    mean_sparsification,
    miscalibration_area,
    sparsification,
    sparsification_errors,
    spearman_image,
    spearman_images,
    tsdf_uncertainty,
)


def trapz_steps(a: float, b: float, c: float, d: float) -> float:
    """``np.trapezoid`` over the default 100 fractions of a 4-pixel curve: ``a`` at ``f = 0``
    (4 kept), ``b`` at ``f = 0.01 .. 0.25`` (3 kept), ``c`` at ``0.26 .. 0.50`` (2 kept), ``d`` at
    ``0.51 .. 0.99`` (1 kept): ``0.01 (a / 2 + 25 b + 25 c + 48.5 d)``."""
    return 0.01 * (a / 2 + 25 * b + 25 * c + 48.5 * d)


# ----------------------------------------------------------------------------- sparsification
# Four pixels, two channels; per-pixel MAE [0.1, 0.4, 0.2, 0.8], uncertainty order 3, 0, 2, 1.
RES_2CH = np.array([[0.1, -0.1], [0.6, -0.2], [0.0, 0.4], [0.8, 0.8]])
U4 = np.array([0.3, 0.1, 0.2, 0.4])


def test_mae_curves_and_ause_by_hand():
    gt = np.full((4, 2), 0.5)
    s = sparsification(gt + RES_2CH, gt, U4, metric="mae")
    # prediction removes 3, then 0, then 2: keeps {0,1,2}, {1,2}, {1}
    pred = [0.375, 0.7 / 3, 0.3, 0.4]
    # oracle removes 3 (0.8), then 1 (0.4), then 2 (0.2): keeps {0,1,2}, {0,2}, {0}
    orac = [0.375, 0.7 / 3, 0.15, 0.1]
    for idx, k in ((0, 0), (1, 1), (25, 1), (26, 2), (50, 2), (51, 3), (75, 3), (99, 3)):
        assert s.prediction[idx] == pytest.approx(pred[k], abs=1e-12)
        assert s.oracle[idx] == pytest.approx(orac[k], abs=1e-12)
    assert s.full == pytest.approx(0.375, abs=1e-15)
    assert s.scale == pytest.approx(0.4, abs=1e-15)  # the prediction's maximum, at 1 pixel kept
    area = trapz_steps(0, 0, 0.15, 0.3)  # = 0.183
    assert s.area == pytest.approx(area, abs=1e-12)
    assert s.ause == pytest.approx(area / 0.4, abs=1e-12)  # 0.4575
    assert s.ause == pytest.approx(0.4575, abs=1e-12)
    aurg = trapz_steps(0, 0.375 - 0.7 / 3, 0.075, -0.025)
    assert s.aurg == pytest.approx(aurg, abs=1e-12)
    o, p = s.normalised()
    assert np.trapezoid(p - o, s.fractions) == pytest.approx(s.ause, abs=1e-12)
    assert s.pixels == 4 and s.metric == "mae"


def test_rmse_and_mse_curves_by_hand():
    r = np.array([1.0, -3.0, 2.0, 4.0])  # squared errors 1, 9, 4, 16
    s = sparsification(r, np.zeros(4), U4, metric="rmse")
    pred = [math.sqrt(7.5), math.sqrt(14 / 3), math.sqrt(6.5), 3.0]
    orac = [math.sqrt(7.5), math.sqrt(14 / 3), math.sqrt(2.5), 1.0]
    for idx, k in ((0, 0), (10, 1), (40, 2), (90, 3)):
        assert s.prediction[idx] == pytest.approx(pred[k], abs=1e-12)
        assert s.oracle[idx] == pytest.approx(orac[k], abs=1e-12)
    area = trapz_steps(0, 0, math.sqrt(6.5) - math.sqrt(2.5), 2.0)
    assert s.scale == 3.0
    assert s.ause == pytest.approx(area / 3.0, abs=1e-12)
    assert s.area == pytest.approx(area, abs=1e-12)
    full = math.sqrt(7.5)
    aurg = trapz_steps(0, full - pred[1], full - pred[2], full - pred[3])
    assert s.aurg == pytest.approx(aurg, abs=1e-12)
    m = sparsification(r, np.zeros(4), U4, metric="mse")  # the same curves, squared
    np.testing.assert_allclose(m.prediction, s.prediction**2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.oracle, s.oracle**2, rtol=0, atol=1e-12)
    assert m.ause == pytest.approx(trapz_steps(0, 0, 6.5 - 2.5, 9 - 1) / 9.0, abs=1e-12)


def test_ties_are_removed_in_index_order():
    e = np.array([0.1, 0.4, 0.2, 0.8])
    s = sparsification_errors(e, np.zeros(4), metric="mae")  # all tied: remove 0, 1, 2 first
    np.testing.assert_allclose(s.prediction[[0, 1, 26, 51]], [0.375, 1.4 / 3, 0.5, 0.8], atol=1e-12)
    s = sparsification_errors(e[::-1], np.zeros(4), metric="mae")
    np.testing.assert_allclose(s.prediction[[1, 26, 51]], [0.7 / 3, 0.25, 0.1], atol=1e-12)


def test_kept_pixel_count_has_no_round_off():
    # (1 - 0.7000000000000001) * 10 = 2.999999999999999: int() would keep 2, floor((1-f) N) is 3
    n = 10
    s = sparsification_errors(np.arange(n, dtype=float), np.arange(n), metric="mae")
    kept = 2 * s.oracle + 1  # the mean of 0 .. k-1 is (k - 1) / 2
    exact = np.maximum((100 - np.arange(100)) * n // 100, 1)
    np.testing.assert_array_equal(np.round(kept).astype(int), exact)
    assert kept[70] == 3
    # 5 pixels: 2 kept up to f = 0.6, then 1 (at f = 0.8, where int() would keep none, too)
    s = sparsification_errors(np.arange(5.0), np.arange(5.0), metric="mae")
    assert s.oracle[60] == 0.5 and s.oracle[61] == 0.0 and s.oracle[80] == 0.0


@pytest.mark.parametrize("metric", ["mae", "mse", "rmse"])
def test_perfect_ranking_is_zero(metric):
    rng = np.random.default_rng(0)
    pred, gt = rng.random((60, 50, 3)), rng.random((60, 50, 3))
    e = np.abs(pred - gt).mean(-1) if metric == "mae" else ((pred - gt) ** 2).mean(-1)
    s = sparsification(pred, gt, e, metric=metric)
    assert s.ause == 0.0 and s.area == 0.0
    s = sparsification(pred, gt, np.log(e), metric=metric)  # only the order counts
    assert abs(s.ause) <= 1e-12
    assert s.aurg > 0  # better than random


@pytest.mark.parametrize("metric", ["mae", "mse", "rmse"])
def test_random_and_reversed_rankings(metric):
    n = 200_000
    rng = np.random.default_rng(1)
    pred = rng.standard_normal((n, 3))  # i.i.d. errors against gt = 0
    gt = np.zeros((n, 3))
    s = sparsification(pred, gt, rng.random(n), metric=metric)
    # random u: the prediction curve is about the full-set metric at every fraction, so the AUSE
    # is about the normalised area between that constant and the oracle. The shared maximum is
    # the noisy prediction curve's (its last points average 2000 pixels), a little above `full`.
    assert 1.0 <= s.scale / s.full < 1.01
    expected = np.trapezoid(s.full / s.scale - s.oracle / s.scale, s.fractions)
    # over seeds 0-9 the difference was at most 0.0022 (mae), 0.0036 (mse), 0.0018 (rmse)
    assert s.ause == pytest.approx(expected, abs=0.006)
    assert expected > 0.3
    assert abs(s.aurg) < 0.01 * s.full  # no gain over random
    e = np.abs(pred).mean(-1) if metric == "mae" else (pred**2).mean(-1)
    r = sparsification(pred, gt, -e, metric=metric)  # the worst ranking
    # normalised by the shared maximum (the reversed curve's, which rises to the largest
    # errors), the reversed AUSE is positive but here even *below* the random one (mae 0.316 /
    # 0.353, mse 0.295 / 0.555, rmse 0.319 / 0.366); the unnormalised area (1.9 to 2.4 times
    # the random one) and the AURG show it is worse
    assert r.ause > 0.25
    assert r.ause < s.ause
    assert r.area > 1.5 * s.area
    assert r.aurg < -0.25 * r.full


def test_mean_over_views():
    gt = np.full((4, 2), 0.5)
    a = sparsification(gt + RES_2CH, gt, U4)
    b = sparsification(gt + RES_2CH, gt, np.abs(RES_2CH).mean(-1))  # perfect: 0
    m = mean_sparsification([a, b])
    assert m.views == 2 and m.metric == "mae"
    assert m.ause == pytest.approx(0.4575 / 2, abs=1e-12)
    assert m.area == pytest.approx(0.183 / 2, abs=1e-12)
    assert m.aurg == pytest.approx((a.aurg + b.aurg) / 2, abs=1e-15)
    assert np.trapezoid(m.prediction - m.oracle, m.fractions) == pytest.approx(m.ause, abs=1e-12)
    with pytest.raises(InputError, match=r"views\[1\]: metric"):
        mean_sparsification([a, sparsification(gt + RES_2CH, gt, U4, metric="rmse")])
    with pytest.raises(InputError, match="views: no view"):
        mean_sparsification([])


def test_valid_mask_and_nan_outside():
    gt = np.full((2, 4, 2), 0.5)
    pred = gt.copy()
    pred[0] += RES_2CH
    pred[1] = np.nan  # ignored: outside the mask
    u = np.stack([U4, np.full(4, np.nan)])
    valid = np.array([[True] * 4, [False] * 4])
    s = sparsification(pred, gt, u, valid=valid)
    assert s.ause == pytest.approx(0.4575, abs=1e-12) and s.pixels == 4


def test_zero_errors_give_zero_ause():
    s = sparsification_errors(np.zeros(20), np.arange(20.0), metric="rmse")
    assert s.ause == 0.0 and s.scale == 0.0 and s.area == 0.0 and s.aurg == 0.0


# ----------------------------------------------------------------------------- Spearman
def test_spearman_matches_scipy():
    rng = np.random.default_rng(2)
    err = rng.random((30, 40))
    u = np.round(err + 0.3 * rng.standard_normal(err.shape), 1)  # with ties
    valid = rng.random(err.shape) > 0.3
    rho, p = spearman_image(u, err, valid)
    ref = spearmanr(u[valid], err[valid], alternative="greater")
    assert rho == pytest.approx(ref.statistic, abs=1e-12)
    assert p == pytest.approx(ref.pvalue, rel=1e-9)
    assert rho == pytest.approx(spearmanr(u[valid], err[valid]).statistic, abs=1e-12)


def test_significant_share_counts():
    rng = np.random.default_rng(3)
    e = np.arange(10.0)
    images = [
        (e + 0.01 * rng.random(10), e),  # rho = 1, significant
        (np.arange(50.0) + rng.standard_normal(50), np.arange(50.0)),  # strongly positive
        (-e, e),  # rho = -1
        (np.array([3, 0, 7, 1, 9, 2, 5, 8, 4, 6.0]), e),  # rho = 0.394, p = 0.13: not
        (np.ones(10), e),  # constant u: skipped
        (e, np.full(10, 2.0)),  # constant error: skipped
        (np.arange(9.0), np.arange(9.0)),  # 9 pixels: skipped
    ]
    s = spearman_images([u for u, _ in images], [err for _, err in images])
    assert s.scored == 4 and s.skipped == 3 and s.significant == 2
    assert s.significant_share == 0.5
    assert s.rho[2] == pytest.approx(-1.0, abs=1e-12)
    assert s.rho[3] == pytest.approx(0.3939393939, abs=1e-9) and s.pvalue[3] > 0.05
    assert np.isnan(s.rho[4]) and np.isnan(s.pvalue[6])
    ref = [spearmanr(u, err).statistic for u, err in images[:4]]
    assert s.mean_rho == pytest.approx(np.mean(ref), abs=1e-12)
    # a mask leaving fewer than 10 pixels skips the image
    s = spearman_images([e], [e], [e < 5])
    assert s.skipped == 1 and s.scored == 0 and np.isnan(s.significant_share)


# ----------------------------------------------------------------------------- NLL
def test_nll_closed_form():
    x, mu, lv = np.array([1.0, 2.0]), np.array([0.0, 1.0]), np.array([0.0, math.log(4.0)])
    terms = [0.5 * math.log(2 * math.pi) + 0.5, 0.5 * (math.log(2 * math.pi) + math.log(4) + 0.25)]
    assert gaussian_nll(x, mu, lv) == pytest.approx(np.mean(terms), abs=1e-14)
    assert gaussian_nll(x, mu, lv, valid=np.array([True, False])) == pytest.approx(terms[0])


def test_nll_matches_torch():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(4)
    x, mu = rng.standard_normal((20, 16, 3)), rng.standard_normal((20, 16, 3))
    lv = rng.uniform(-3, 2, (20, 16, 3))
    loss = torch.nn.GaussianNLLLoss(full=True, eps=1e-300, reduction="mean")
    ref = loss(torch.from_numpy(mu), torch.from_numpy(x), torch.from_numpy(np.exp(lv))).item()
    assert gaussian_nll(x, mu, lv) == pytest.approx(ref, rel=1e-12)
    # one log-variance per pixel, shared by its channels
    lv1 = lv[..., 0]
    var = torch.from_numpy(np.repeat(np.exp(lv1)[..., None], 3, axis=-1))
    ref = loss(torch.from_numpy(mu), torch.from_numpy(x), var).item()
    assert gaussian_nll(x, mu, lv1) == pytest.approx(ref, rel=1e-12)


# ----------------------------------------------------------------------------- calibration
def _gaussian_samples(n: int = 100_000, seed: int = 5):
    rng = np.random.default_rng(seed)
    mu = rng.standard_normal(n)
    sigma = np.exp(rng.uniform(-1, 1, n))
    return mu + sigma * rng.standard_normal(n), mu, sigma


def test_calibration_by_hand():
    # |x - mu| / sigma = 0.5, 1.0, 2.0, 3.0; at p = 0.5 (z = 0.674) one of four is inside
    x, mu, sigma = np.array([0.5, -2.0, 4.0, 3.0]), np.zeros(4), np.array([1.0, 2.0, 2.0, 1.0])
    levels = np.array([0.2, 0.5, 0.9, 0.99])  # z = 0.253, 0.674, 1.645, 2.576
    c = calibration(x, mu, sigma, levels=levels)
    np.testing.assert_array_equal(c.observed, [0.0, 0.25, 0.5, 0.75])
    d = np.abs(c.observed - levels)
    assert c.area == pytest.approx(np.sum((d[1:] + d[:-1]) / 2 * np.diff(levels)), abs=1e-15)
    assert c.samples == 4


def test_calibration_of_right_and_wrong_sigma():
    x, mu, sigma = _gaussian_samples()
    good = calibration(x, mu, sigma)
    assert good.area < 0.02  # measured 0.0004
    np.testing.assert_allclose(good.expected, np.linspace(0.01, 0.99, 99))
    narrow = miscalibration_area(x, mu, sigma / 2)
    # analytically 0.2033 (observed 2 Phi(z / 2) - 1 at level p); measured 0.2036
    p = good.expected
    analytic = np.trapezoid(np.abs(2 * norm.cdf(norm.ppf((1 + p) / 2) / 2) - 1 - p), p)
    assert narrow == pytest.approx(analytic, abs=0.005)
    assert narrow > 0.15
    assert miscalibration_area(x, mu, sigma * 2) > 0.15  # too wide: as bad


def test_calibration_matches_uncertainty_toolbox():
    uct = pytest.importorskip("uncertainty_toolbox")
    x, mu, sigma = _gaussian_samples(20_000)
    levels = np.linspace(0, 1, 100)  # the toolbox's levels (num_bins=100)
    for scale in (1.0, 0.5, 0.9):
        c = calibration(x, mu, sigma * scale, levels=levels)
        exp, obs = uct.get_proportion_lists_vectorized(mu, sigma * scale, x)
        np.testing.assert_array_equal(c.observed, obs)
        ref = uct.miscalibration_area(mu, sigma * scale, x)
        # the toolbox takes the exact area where the curves cross inside an interval, the
        # trapezoid rule of |observed - expected| a little more (1e-5 at scale 1); equal else
        assert c.area == pytest.approx(ref, abs=1e-4)
        assert c.area >= ref - 1e-15


# ----------------------------------------------------------------------------- depth, features
def test_depth_metrics_by_hand():
    gt = np.array([1.0, 2.0, 4.0, 0.0, 2.0, 1.0])
    pred = np.array([1.1, 1.5, 4.0, 3.0, 0.0, 1.25])  # 4: no gt, 5: no prediction
    m = depth_metrics(pred, gt, valid=np.array([1, 1, 1, 1, 1, 0]))
    assert m["pixels"] == 3
    assert m["abs_rel"] == pytest.approx((0.1 + 0.25 + 0.0) / 3, abs=1e-15)
    assert m["rmse"] == pytest.approx(math.sqrt((0.01 + 0.25) / 3), abs=1e-15)
    assert m["delta"] == pytest.approx(2 / 3, abs=1e-15)  # 1.1 and 1.0 < 1.25; 1.333 not
    m = depth_metrics(pred, gt)  # pixel 5: ratio exactly 1.25 is not < 1.25
    assert m["pixels"] == 4 and m["delta"] == pytest.approx(0.5, abs=1e-15)


def test_feature_metrics_by_hand():
    pred = np.array([[3.0, 4.0], [1.0, 0.0], [5.0, 5.0]])
    gt = np.array([[4.0, 3.0], [0.0, 2.0], [1.0, 1.0]])
    m = feature_metrics(pred, gt, valid=np.array([True, True, False]))
    # normalised: (0.6, 0.8) vs (0.8, 0.6): cos 0.96, diff (-0.2, 0.2); (1, 0) vs (0, 1): cos 0
    assert m["cosine_distance"] == pytest.approx((0.04 + 1.0) / 2, abs=1e-14)
    assert m["mae"] == pytest.approx((0.2 + 0.2 + 1 + 1) / 4, abs=1e-14)
    assert m["mse"] == pytest.approx((0.04 + 0.04 + 1 + 1) / 4, abs=1e-14)
    assert m["rmse"] == pytest.approx(math.sqrt((0.08 + 2.0) / 2), abs=1e-14)
    assert m["rmse"] ** 2 == pytest.approx(2 * m["cosine_distance"], abs=1e-14)
    assert m["pixels"] == 2
    # scale-free: the third pixel (parallel) adds a zero distance
    m3 = feature_metrics(pred, gt)
    assert m3["cosine_distance"] == pytest.approx(1.04 / 3, abs=1e-14)


# ----------------------------------------------------------------------------- PSNR / SSIM
def test_psnr_ssim_are_the_existing_ones():
    assert um.masked_ssim is heldout.masked_ssim and um.masked_psnr is heldout.masked_psnr
    assert um.psnr is images.psnr
    rng = np.random.default_rng(6)
    a = rng.random((16, 20, 3))
    b = np.clip(a + 0.05 * rng.standard_normal(a.shape), 0, 1)
    ref = 10 * math.log10(1 / np.mean((a - b) ** 2))
    assert um.psnr(b, a) == pytest.approx(ref, abs=1e-9)
    assert um.masked_psnr(b, a) == pytest.approx(ref, abs=1e-9)


def _ssim_pair():
    rng = np.random.default_rng(7)
    a = rng.random((32, 40, 3))
    return a, np.clip(a + 0.1 * rng.standard_normal(a.shape), 0, 1)


def test_masked_ssim_uses_gaussian_settings():
    """Issue #13's SSIM: scikit-image with Wang et al.'s settings; without a mask it is exactly
    scikit-image's own mean (the 5-pixel border cropped)."""
    from skimage.metrics import structural_similarity

    a, b = _ssim_pair()
    ref = structural_similarity(
        a,
        b,
        data_range=1.0,
        channel_axis=-1,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
    )
    assert um.masked_ssim(b, a) == pytest.approx(ref, abs=1e-12)
    # the default 7x7 uniform window gives a different value on this pair (0.9480)
    uniform = structural_similarity(a, b, data_range=1.0, channel_axis=-1)
    assert abs(um.masked_ssim(b, a) - uniform) > 1e-3
    assert np.isnan(um.masked_ssim(b[:10], a[:10]))  # narrower than the 11-pixel window


# ----------------------------------------------------------------------------- 3D TSDF
def test_tsdf_uncertainty_observed_and_all():
    """24 voxels: 12 observed, errors 0.1 .. 1.2 ranked perfectly by the log-variance; 12
    unobserved, errors 2.1 .. 3.2, with log-variances below every observed one (ranked in
    order among themselves)."""
    rng = np.random.default_rng(8)
    n = 12
    idx = rng.permutation(2 * n)
    observed = np.zeros(2 * n, bool)
    observed[idx[:n]] = True
    err = np.empty(2 * n)
    err[idx[:n]] = 0.1 * np.arange(1, n + 1)
    err[idx[n:]] = 2.0 + 0.1 * np.arange(1, n + 1)
    lv = np.where(observed, err, err - 10.0)
    gt = rng.uniform(-1, 1, 2 * n)
    sign = np.where(rng.random(2 * n) > 0.5, 1.0, -1.0)
    shape = (4, 3, 2)
    out = tsdf_uncertainty(
        (gt + sign * err).reshape(shape),
        gt.reshape(shape),
        lv.reshape(shape),
        observed.reshape(shape),
    )
    assert out["observed/voxels"] == 12 and out["all/voxels"] == 24
    assert out["observed/spearman"] == pytest.approx(1.0, abs=1e-12)
    assert out["observed/ause_mae"] == pytest.approx(0.0, abs=1e-12)
    # all: the ranks of the two blocks are swapped (d = +-12 for every voxel):
    # rho = 1 - 6 * 24 * 144 / (24 * (24^2 - 1)) = -289 / 575
    assert out["all/spearman"] == pytest.approx(-289 / 575, abs=1e-12)
    assert out["all/spearman_p"] > 0.9

    # the curves by hand: k voxels kept of 24
    def oracle(k):  # the k smallest errors
        return np.mean(np.sort(err)[:k])

    def prediction(k):  # the k lowest log-variances: unobserved 2.1, 2.2, ..., then observed
        kept = [2.0 + 0.1 * i for i in range(1, min(k, n) + 1)]
        kept += [0.1 * i for i in range(1, k - n + 1)]
        return np.mean(kept)

    kept = np.maximum(np.floor(np.round((1 - DEFAULT_FRACTIONS) * 24, 6)).astype(int), 1)
    o = np.array([oracle(k) for k in kept])
    p = np.array([prediction(k) for k in kept])
    assert oracle(12) == pytest.approx(0.65) and prediction(12) == pytest.approx(2.65)
    top = max(o.max(), p.max())  # the prediction with the 12 unobserved voxels kept
    assert top == pytest.approx(2.65)
    expected = np.trapezoid((p - o) / top, DEFAULT_FRACTIONS)
    assert out["all/ause_mae"] == pytest.approx(expected, abs=1e-12)
    assert out["all/ause_mae"] > 0.5


# ----------------------------------------------------------------------------- bad input
GT4 = np.full((4, 2), 0.5)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: sparsification(np.zeros((4, 2)), np.zeros((4, 3)), U4), r"^gt: shape"),
        (lambda: sparsification(GT4, GT4, np.zeros(5)), r"^u: shape"),
        (lambda: sparsification(np.where(GT4 > 0, np.nan, 0), GT4, U4), r"^pred: 8 non-finite"),
        (lambda: sparsification(GT4, GT4, [0, 0, np.inf, 0]), r"^u: 1 non-finite"),
        (lambda: sparsification(GT4, GT4, U4, valid=np.zeros(4, bool)), r"^valid: selects no"),
        (lambda: sparsification(GT4, GT4, U4, valid=np.ones(4) * 0.5), r"^valid: must be a bool"),
        (lambda: sparsification(GT4, GT4, U4, valid=np.ones(3, bool)), r"^valid: shape"),
        (lambda: sparsification(GT4, GT4, U4, metric="l1"), r"^metric: must be one of"),
        (lambda: sparsification(GT4, GT4, U4, fractions=[0, 0.5, 1.0]), r"^fractions: every"),
        (lambda: sparsification_errors(-np.ones(4), U4), r"^errors: 4 negative"),
        (lambda: spearman_images([U4], [U4, U4]), r"^err: 2 images"),
        (lambda: spearman_images([U4], [U4[:3]]), r"^image 0: err: shape"),
        (lambda: gaussian_nll(np.zeros((4, 2)), np.zeros((4, 2)), np.zeros(2)), r"^logvar: shape"),
        (lambda: gaussian_nll(np.zeros(3), np.zeros(2), np.zeros(3)), r"^mu: shape"),
        (lambda: calibration(np.zeros(3), np.zeros(3), [1.0, 0.0, 1.0]), r"^sigma: 1 value"),
        (lambda: calibration(np.zeros(3), np.zeros(3), np.ones(3), levels=[0.5, 0.2]), "^levels"),
        (lambda: depth_metrics(np.zeros(3), np.ones(3)), r"^valid: no pixel has gt > 0"),
        (lambda: depth_metrics(np.ones(3), np.ones(2)), r"^gt: shape"),
        (lambda: feature_metrics(np.zeros((2, 3)), np.ones((2, 3))), r"^pred: 2 zero feature"),
        (
            lambda: tsdf_uncertainty(np.zeros(12), np.zeros(12), np.zeros(12), np.zeros(12, bool)),
            r"^observed: selects no valid voxel",
        ),
        (
            lambda: tsdf_uncertainty(np.zeros(12), np.zeros(12), np.zeros(11), np.ones(12, bool)),
            r"^logvar: shape",
        ),
    ],
)
def test_bad_input_names_the_argument(call, match):
    with pytest.raises(InputError, match=match):
        call()
