"""Tests of the Kinect-like sensor model and the rich appearance of the synthetic scenes (#12)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy import ndimage

from uniffield.data.synthetic import SyntheticScene
from uniffield.data.synthetic.sensor import (
    KinectSensor,
    correlated_uniform,
    depth_edges,
    exposure_drift,
    projector_shadow,
)
from uniffield.errors import ConfigError

W, H, N = 160, 120, 6
FX = 577.0 * W / 640

#: the cache key of ``SyntheticScene("test", 0, num_frames=6, width=80, height=60, noise=...)``
#: and a fingerprint of its frames 0 and 3 (mean rgb, mean valid depth in metres, the valid depth
#: fraction, pixels per class id), of the generator as it was before the sensor model and the
#: rich appearance existed. A fingerprint with tolerances rather than a byte hash: Open3D's ray
#: casting (Embree) differs in the last bits between CPUs, so the byte hashes recorded on one
#: machine failed on another with the same code and packages; byte identity is checked within
#: the run instead (every "off" spelling against the scene without the argument).
REFERENCE = {
    False: (
        "5fe9fb1cb2a1ee56a8df15708495a777e0143d1f",
        {
            0: ((184.393, 165.908, 162.61), 2.5852, 1.0, {0: 2695, 1: 491, 7: 1573, 24: 41}),
            3: (
                (187.38, 191.507, 179.933),
                2.20106,
                1.0,
                {0: 3324, 1: 437, 4: 235, 10: 347, 14: 191, 16: 4, 17: 30, 19: 209, 21: 23},
            ),
        },
    ),
    True: (
        "072eff402aa6f8f7953717fe5f868c325a86b7a9",
        {
            0: ((184.393, 165.908, 162.61), 2.58986, 0.94937, {0: 2695, 1: 491, 7: 1573, 24: 41}),
            3: (
                (187.38, 191.507, 179.933),
                2.19523,
                0.94604,
                {0: 3324, 1: 437, 4: 235, 10: 347, 14: 191, 16: 4, 17: 30, 19: 209, 21: 23},
            ),
        },
    ),
}


def check_fingerprint(d: dict[str, np.ndarray], ref: tuple) -> None:
    """``d`` matches a :data:`REFERENCE` fingerprint: mean rgb within 0.05 (of 255), mean depth
    within 0.1 mm, valid fraction within 0.002, class pixel counts within 0.5 % of the image."""
    rgb, depth, valid, labels = ref
    dep = d["depth"]
    ok = np.isfinite(dep) & (dep > 0)
    np.testing.assert_allclose(d["rgb"].reshape(-1, 3).mean(0), rgb, atol=0.05)
    assert abs(float(dep[ok].mean()) - depth) <= 1e-4
    assert abs(float(ok.mean()) - valid) <= 0.002
    ids, counts = np.unique(d["labels"], return_counts=True)
    got = dict(zip(ids.tolist(), counts.tolist(), strict=True))
    diff = sum(abs(got.get(k, 0) - labels.get(k, 0)) for k in set(got) | set(labels))
    assert diff <= 0.005 * d["labels"].size, (got, labels)


def frame_hash(d: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in ("rgb", "depth", "labels", "instances"):
        h.update(np.ascontiguousarray(d[k]).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def clean() -> SyntheticScene:
    return SyntheticScene("test", 0, num_frames=N, width=W, height=H, cache=False)


@pytest.fixture(scope="module")
def kinect() -> SyntheticScene:
    return SyntheticScene("test", 0, num_frames=N, width=W, height=H, cache=False, sensor="kinect")


@pytest.fixture(scope="module")
def pairs(
    clean: SyntheticScene, kinect: SyntheticScene
) -> list[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]:
    return [(clean.render_frame(i), kinect.render_frame(i)) for i in range(N)]


def flat(z: float, albedo: float = 0.8, shape: tuple[int, int] = (H, W)) -> tuple[np.ndarray, ...]:
    """A fronto-parallel plane at depth ``z``: depth, cos_view, albedo, glossy probability."""
    return (
        np.full(shape, z, np.float32),
        np.ones(shape, np.float32),
        np.full(shape, albedo, np.float32),
        np.zeros(shape, np.float32),
    )


# -- default off: nothing changes ------------------------------------------------------------


@pytest.mark.parametrize("noise", [False, True])
@pytest.mark.parametrize("sensor", [None, "none", False, {"model": "none"}])
def test_default_off_is_byte_identical(noise: bool, sensor: object) -> None:
    s = SyntheticScene(
        "test", 0, num_frames=6, width=80, height=60, noise=noise, cache=False, sensor=sensor
    )
    plain = SyntheticScene("test", 0, num_frames=6, width=80, height=60, noise=noise, cache=False)
    key, prints = REFERENCE[noise]
    assert s.sensor is None and s.appearance == "basic"
    assert s.cache_key() == key and "sensor" not in s.params()
    for i in (0, 3):
        frame = s.render_frame(i)
        assert frame_hash(frame) == frame_hash(plain.render_frame(i))
        check_fingerprint(frame, prints[i])


def test_options_change_the_cache_key() -> None:
    base = SyntheticScene(num_frames=1, cache=False)
    keys = {
        base.cache_key(),
        SyntheticScene(num_frames=1, cache=False, sensor="kinect").cache_key(),
        SyntheticScene(num_frames=1, cache=False, sensor={"max_range": 4.5}).cache_key(),
        SyntheticScene(num_frames=1, cache=False, appearance="rich").cache_key(),
    }
    assert len(keys) == 4
    assert SyntheticScene(num_frames=1, cache=False, sensor={}).params()["sensor"]["model"] == (
        "kinect"
    )


# -- depth -----------------------------------------------------------------------------------


def test_drops_depth_at_edges(pairs: list) -> None:
    """Missing depth within 2 px of a clean depth discontinuity vs. elsewhere (the rightmost
    invalid columns left out), pooled over the frames."""
    n_band = m_band = n_rest = m_rest = 0
    for c, k in pairs:
        band = ndimage.binary_dilation(depth_edges(c["depth"]), iterations=2)
        band[:, -4:] = False
        rest = ~band
        rest[:, -4:] = False
        miss = k["depth"] == 0
        n_band, m_band = n_band + band.sum(), m_band + miss[band].sum()
        n_rest, m_rest = n_rest + rest.sum(), m_rest + miss[rest].sum()
    edge, elsewhere = m_band / n_band, m_rest / n_rest
    assert n_band > 500
    assert edge > elsewhere + 0.05 and edge > 1.5 * elsewhere, (edge, elsewhere)


def test_projector_shadow_left_of_foreground() -> None:
    """A box at 1 m before a wall at 2 m: the wall just left of the box is in the shadow, about
    ``fb (1/1 - 1/2)`` px wide; nothing right of the box is."""
    z = np.full((20, 200), 2.0)
    z[:, 100:140] = 1.0
    fb = 577.0 * 0.075
    sh = projector_shadow(z, fb)
    width = fb * (1 / 1.0 - 1 / 2.0)  # 21.6 px
    row = sh[10]
    assert not row[100:].any() and not row[: 100 - int(width) - 2].any()
    assert row[100 - int(width) + 1 : 100].all()
    # the sensor drops it
    s = KinectSensor(edge_drop=0.0, hole_drop=0.0, dropout=0.0, invalid_right=0)
    _, cv, alb, gl = flat(1.0, shape=z.shape)
    out = s.apply_depth(z.astype(np.float32), cv, alb, gl, 577.0, np.random.default_rng(0))
    assert (out[:, 80:98] == 0).all() and (out[:, 100:] > 0).all() and (out[:, :70] > 0).all()


def test_drops_more_on_dark_surfaces() -> None:
    s = KinectSensor()
    z, cv, _, gl = flat(2.0)
    albedo = np.where(np.arange(W)[None, :] < W // 2, 0.02, 0.8).astype(np.float32)
    albedo = np.broadcast_to(albedo, z.shape).copy()
    miss_dark, miss_bright = [], []
    for seed in range(4):
        out = s.apply_depth(z, cv, albedo, gl, FX, np.random.default_rng(seed))
        miss_dark.append((out[:, : W // 2] == 0).mean())
        miss_bright.append((out[:, W // 2 : W - 4] == 0).mean())
    assert np.mean(miss_dark) > np.mean(miss_bright) + 0.2, (miss_dark, miss_bright)
    # and at grazing incidence
    graze = np.broadcast_to(np.where(np.arange(W) < W // 2, 0.12, 1.0), z.shape).astype(np.float32)
    out = s.apply_depth(z, graze, np.full_like(z, 0.8), gl, FX, np.random.default_rng(0))
    assert (out[:, : W // 2] == 0).mean() > (out[:, W // 2 : W - 4] == 0).mean() + 0.3


def test_dark_surfaces_in_a_scene() -> None:
    """With the rich appearance (which has near-black materials), pixels of dark albedo lose
    more depth than bright ones."""
    s = SyntheticScene("test", 0, num_frames=N, width=W, height=H, cache=False, sensor="kinect",
                       appearance="rich")  # fmt: skip
    dark = bright = 0.0
    n_dark = n_bright = 0
    for i in range(N):
        out = s.renderer().render(s.intrinsics, s.poses[i], W, H, s.depth_max)
        miss = s.render_frame(i)["depth"] == 0
        d, b = out.albedo < 0.05, out.albedo > 0.3
        d[:, -4:] = b[:, -4:] = False
        dark, bright = dark + miss[d].sum(), bright + miss[b].sum()
        n_dark, n_bright = n_dark + d.sum(), n_bright + b.sum()
    assert n_dark > 200
    assert dark / n_dark > bright / n_bright + 0.1


def test_quantisation_error_grows_with_depth() -> None:
    s = KinectSensor(hole_drop=0.0, dropout=0.0, invalid_right=0)
    err = {}
    for z0 in (1.0, 3.0):
        z, cv, alb, gl = flat(z0)
        out = s.apply_depth(z, cv, alb, gl, FX, np.random.default_rng(1))
        v = out[out > 0]
        err[z0] = (v - z0).std()
        steps = np.diff(np.unique(v))
        expect = z0**2 * 0.125 / (577.0 * 0.075)  # the disparity step, metres
        assert np.median(steps) == pytest.approx(expect, rel=0.1)
    assert err[3.0] > 3 * err[1.0], err
    assert err[1.0] < 0.01 and err[3.0] < 0.06


def test_range_limits(pairs: list) -> None:
    s = KinectSensor()
    for z0, any_valid in ((0.3, False), (0.45, False), (2.0, True), (4.3, False), (6.0, False)):
        z, cv, alb, gl = flat(z0)
        out = s.apply_depth(z, cv, alb, gl, FX, np.random.default_rng(0))
        assert (out > 0).any() == any_valid, z0
    for _, k in pairs:
        v = k["depth"][k["depth"] > 0]
        assert v.min() >= s.min_range and v.max() <= s.max_range
        assert (k["depth"][:, -2:] == 0).all()  # 8 px at 640 wide: 2 px at 160
    custom = KinectSensor(min_range=0.2, max_range=8.0)
    z, cv, alb, gl = flat(6.0)
    assert (custom.apply_depth(z, cv, alb, gl, FX, np.random.default_rng(0)) > 0).mean() > 0.5


def test_flying_pixels_lie_between_the_surfaces() -> None:
    z = np.full((40, 80), 3.0, np.float32)
    z[:, 40:] = 1.5
    _, cv, alb, gl = flat(1.0, shape=z.shape)
    s = KinectSensor(flying=1.0, edge_drop=0.0, hole_drop=0.0, dropout=0.0, shadow=False,
                     sigma0=0.0, sigma2=0.0, disparity_step=0.0, invalid_right=0)  # fmt: skip
    out = s.apply_depth(z, cv, alb, gl, 577.0, np.random.default_rng(0))
    mid = out[(out > 1.6) & (out < 2.9)]
    assert len(mid) >= 40 and (out[:, :36] == 3.0).all() and (out[:, 44:] == 1.5).all()


def test_correlated_holes_are_uniform_and_blobby() -> None:
    u = correlated_uniform((240, 320), 8.0, np.random.default_rng(0))
    assert 0.45 < u.mean() < 0.55 and 0.25 < u.std() < 0.33
    # neighbouring pixels agree far more than independent ones would
    assert np.corrcoef(u[:, :-1].ravel(), u[:, 1:].ravel())[0, 1] > 0.8


# -- colour ----------------------------------------------------------------------------------


def test_color_model(pairs: list) -> None:
    s = KinectSensor()
    for c, k in pairs:
        assert k["rgb"].shape == c["rgb"].shape and k["rgb"].dtype == np.uint8
        assert not np.array_equal(k["rgb"], c["rgb"])
        assert np.array_equal(k["labels"], c["labels"])
    # auto exposure moves the mean brightness towards the target
    before = np.array([c["rgb"].mean() / 255 for c, _ in pairs])
    after = np.array([k["rgb"].mean() / 255 for _, k in pairs])
    assert (np.abs(after - 0.5) < np.abs(before - 0.5)).all()
    # vignetting: a uniform grey image gets darker corners
    grey = np.full((H, W, 3), 128, np.uint8)
    plain = KinectSensor(exposure_target=None, exposure_jitter=0.0, color_noise=0.0)
    out = plain.apply_color(grey, 0, exposure_drift(0), np.random.default_rng(0)).astype(float)
    assert out[0, 0].mean() < out[H // 2, W // 2].mean() - 5
    # noise, and the exposure drift is smooth along the frames
    noisy = s.apply_color(grey, 0, exposure_drift(0), np.random.default_rng(0)).astype(float)
    assert 0.3 < noisy[H // 2 - 10 : H // 2 + 10, W // 2 - 10 : W // 2 + 10].std() < 3
    drift = exposure_drift(7)
    still = [
        plain.apply_color(grey, i, drift, np.random.default_rng(0)).mean() for i in range(0, 40, 2)
    ]
    assert plain.exposure_jitter == 0 and len(set(np.round(still, 6))) == 1
    jit = KinectSensor(exposure_target=None, exposure_jitter=0.2, color_noise=0.0, vignetting=0.0)
    means = np.array(
        [jit.apply_color(grey, i, drift, np.random.default_rng(0)).mean() for i in range(40)]
    )
    assert means.std() > 1.0 and np.abs(np.diff(means)).max() < 0.25 * (means.max() - means.min())


# -- determinism and configuration ----------------------------------------------------------


def test_deterministic_for_a_seed(pairs: list) -> None:
    again = SyntheticScene("test", 0, num_frames=N, width=W, height=H, cache=False,
                           sensor="kinect")  # fmt: skip
    for i in (0, N - 1):
        d = again.render_frame(i)
        assert np.array_equal(d["depth"], pairs[i][1]["depth"])
        assert np.array_equal(d["rgb"], pairs[i][1]["rgb"])
    other = SyntheticScene("test", 1, num_frames=N, width=W, height=H, cache=False,
                           sensor="kinect")  # fmt: skip
    assert not np.array_equal(other.render_frame(0)["depth"], pairs[0][1]["depth"])


def test_rich_appearance() -> None:
    basic = SyntheticScene("test", 0, num_frames=3, width=W, height=H, cache=False)
    rich = SyntheticScene("test", 0, num_frames=3, width=W, height=H, cache=False,
                          appearance="rich")  # fmt: skip
    again = SyntheticScene("test", 0, num_frames=3, width=W, height=H, cache=False,
                           appearance="rich")  # fmt: skip
    a, b, c = basic.render_frame(1), rich.render_frame(1), again.render_frame(1)
    assert np.array_equal(a["depth"], b["depth"]) and np.array_equal(a["labels"], b["labels"])
    assert not np.array_equal(a["rgb"], b["rgb"]) and np.array_equal(b["rgb"], c["rgb"])

    def grad(rgb: np.ndarray) -> float:
        g = rgb.astype(float).mean(axis=2)
        return float(np.median(np.hypot(np.diff(g, axis=0)[:, :-1], np.diff(g, axis=1)[:-1])))

    assert grad(b["rgb"]) > 2 * grad(a["rgb"])  # image-like detail
    m = rich.gt_mesh()
    assert m.vertex_colors is not None and m.vertex_colors.min() >= 0
    assert m.vertex_colors.max() <= 1
    basic_colors = basic.gt_mesh().vertex_colors
    assert basic_colors is not None and not np.array_equal(m.vertex_colors, basic_colors)


def test_from_config() -> None:
    assert KinectSensor.from_config(None) is None and KinectSensor.from_config("none") is None
    assert KinectSensor.from_config("kinect") == KinectSensor()
    s = KinectSensor.from_config({"model": "kinect", "max_range": 4.5, "glossy": {"window": 0}})
    assert s is not None and s.max_range == 4.5 and s.glossy["window"] == 0.0
    assert s.glossy["monitor"] == KinectSensor().glossy["monitor"]  # merged into the defaults
    assert s.as_dict()["model"] == "kinect"


@pytest.mark.parametrize(
    ("value", "match"),
    [
        ("realsense", "dataset.sensor: unknown sensor model"),
        ({"model": "tof"}, "dataset.sensor.model"),
        ({"max_rang": 4.0}, "dataset.sensor.max_rang"),
        ({"edge_drop": 1.5}, "dataset.sensor.edge_drop"),
        ({"min_range": 5.0}, "dataset.sensor.min_range"),
        ({"shadow": "yes"}, "dataset.sensor.shadow"),
        ({"glossy": {"window": 2}}, "dataset.sensor.glossy.window"),
        ({"max_range": -1}, "dataset.sensor.max_range"),
        (3, "dataset.sensor"),
    ],
)
def test_bad_sensor_config(value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        SyntheticScene(num_frames=1, cache=False, sensor=value)


def test_bad_combinations() -> None:
    with pytest.raises(ConfigError, match="dataset.noise"):
        SyntheticScene(num_frames=1, cache=False, sensor="kinect", noise=True)
    with pytest.raises(ConfigError, match="dataset.appearance"):
        SyntheticScene(num_frames=1, cache=False, appearance="photoreal")
    with pytest.raises(ConfigError, match="dataset.sensor.glossy: unknown class 'unicorn'"):
        SyntheticScene(num_frames=1, cache=False, sensor={"glossy": {"unicorn": 0.5}})


def test_hydra_overrides(compose) -> None:
    cfg = compose("fuse", ["dataset=synthetic", "dataset.sensor={model:kinect,max_range:4.5}",
                           "dataset.appearance=rich"])  # fmt: skip
    from omegaconf import OmegaConf

    d = OmegaConf.to_container(cfg.dataset)
    assert isinstance(d, dict)
    s = SyntheticScene(**{**d, "num_frames": 1, "cache": False})
    assert s.sensor is not None and s.sensor.max_range == 4.5 and s.appearance == "rich"
    cfg = compose("fuse", ["dataset=synthetic", "dataset.sensor=kinect"])
    assert SyntheticScene(**{**cfg.dataset, "num_frames": 1, "cache": False}).sensor == (
        KinectSensor()
    )
