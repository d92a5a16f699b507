"""The heteroscedastic loss, Bernoulli blending and the uncertainty-method classes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from uniffield.errors import ConfigError, InputError
from uniffield.interfaces import UncertaintyMethod
from uniffield.uncertainty.heteroscedastic import (
    Heteroscedastic,
    PlainLoss,
    bernoulli_blend,
    heteroscedastic_loss,
)

CONF = Path(__file__).resolve().parents[1] / "uniffield" / "conf"


@pytest.mark.parametrize("plain_value", [1e-3, 0.07, 1.0, 4.0, 250.0])
def test_minimum_at_log_plain(plain_value: float) -> None:
    """For a fixed plain loss L: d/du = 0 at u = log L, where the loss is 0.5 * (1 + log L)."""
    plain = torch.tensor([plain_value], dtype=torch.float64)
    u = torch.tensor([[math.log(plain_value)]], dtype=torch.float64, requires_grad=True)
    loss = heteroscedastic_loss(plain, u)
    (grad,) = torch.autograd.grad(loss.sum(), u)
    loss = loss.detach()
    assert abs(float(grad)) < 1e-12
    assert float(loss) == pytest.approx(0.5 * (1 + math.log(plain_value)), rel=1e-12, abs=1e-12)
    for du in (-0.3, 0.3):
        assert float(heteroscedastic_loss(plain, u.detach() + du)) > float(loss)


def test_batch_optimum_is_log_mean_error() -> None:
    """One shared u over a batch: the mean loss is minimal at u = log(mean L)."""
    g = torch.Generator().manual_seed(0)
    plain = torch.rand(1000, 1, generator=g, dtype=torch.float64) * 3
    u = torch.log(plain.mean()).reshape(1, 1).requires_grad_(True)
    (grad,) = torch.autograd.grad(Heteroscedastic(p=1.0).loss(plain, u.expand(1000, 1)), u)
    assert abs(float(grad)) < 1e-12


def test_shapes_and_gradient_of_the_mean() -> None:
    plain = torch.rand(8, requires_grad=True)
    u = torch.zeros(8, 1)
    out = heteroscedastic_loss(plain, u)
    assert out.shape == (8,)  # (N, 1) log-variance for an (N,) loss: not broadcast to (N, N)
    assert heteroscedastic_loss(torch.rand(8, 3), u).shape == (8, 3)
    out.sum().backward()
    torch.testing.assert_close(plain.grad, torch.full((8,), 0.5))  # 0.5 * exp(-0)
    with pytest.raises(InputError):
        heteroscedastic_loss(torch.rand(8), torch.zeros(4, 1))


def test_blend_p0_p1_exact() -> None:
    g = torch.Generator().manual_seed(1)
    plain, uncertain = torch.rand(100, 3, generator=g), torch.rand(100, 3, generator=g)
    assert torch.equal(bernoulli_blend(plain, uncertain, 0.0, g), plain)
    assert torch.equal(bernoulli_blend(plain, uncertain, 1.0, g), uncertain)
    with pytest.raises(ConfigError):
        bernoulli_blend(plain, uncertain, 1.5)


def test_blend_half_mixes_per_sample() -> None:
    n = 20_000
    plain, uncertain = torch.zeros(n, 4), torch.ones(n, 4)
    out = bernoulli_blend(plain, uncertain, 0.5, torch.Generator().manual_seed(2))
    # one draw per sample, shared by its channels
    assert torch.equal(out.min(dim=1).values, out.max(dim=1).values)
    frac = float(out[:, 0].mean())
    # binomial: std sqrt(p (1 - p) / n) = 0.0035; allow 5 std
    assert abs(frac - 0.5) < 5 * math.sqrt(0.25 / n)
    # p = 0.2: the same check at another rate
    frac = float(bernoulli_blend(plain, uncertain, 0.2, torch.Generator().manual_seed(3)).mean())
    assert abs(frac - 0.2) < 5 * math.sqrt(0.16 / n)


def test_heteroscedastic_method() -> None:
    h = Heteroscedastic(p=0.5, seed=0)
    assert isinstance(h, UncertaintyMethod)
    g = torch.Generator().manual_seed(4)
    plain, u = torch.rand(64, 1, generator=g), torch.randn(64, 1, generator=g)
    loss = h.loss(plain, u)
    assert loss.ndim == 0
    assert torch.equal(loss, Heteroscedastic(p=0.5, seed=0).loss(plain, u))  # seeded: repeatable
    torch.testing.assert_close(Heteroscedastic(p=0.0).loss(plain, u), plain.mean())
    torch.testing.assert_close(
        Heteroscedastic(p=1.0).loss(plain, u), heteroscedastic_loss(plain, u).mean()
    )
    torch.testing.assert_close(h.loss(plain, None), plain.mean())  # no head: plain loss
    assert Heteroscedastic(p=1.0, reduction="none").loss(plain, u).shape == (64, 1)
    torch.testing.assert_close(
        Heteroscedastic(p=1.0, reduction="sum").loss(plain, u), heteroscedastic_loss(plain, u).sum()
    )
    uu = u.clone().requires_grad_(True)
    Heteroscedastic(p=1.0).loss(plain, uu).backward()
    assert torch.isfinite(uu.grad).all() and uu.grad.abs().sum() > 0
    with pytest.raises(ConfigError):
        Heteroscedastic(p=-0.1)
    with pytest.raises(ConfigError):
        Heteroscedastic(reduction="median")


def test_plain_loss_ignores_log_variance() -> None:
    plain = torch.rand(10, 2)
    m = PlainLoss()
    assert isinstance(m, UncertaintyMethod)
    torch.testing.assert_close(m.loss(plain, torch.randn(10, 1)), plain.mean())
    torch.testing.assert_close(m.loss(plain, None), plain.mean())
    torch.testing.assert_close(PlainLoss("sum").loss(plain), plain.sum())


def test_heteroscedastic_yaml_keys_build_the_method() -> None:
    cfg = OmegaConf.to_container(OmegaConf.load(CONF / "uncertainty" / "heteroscedastic.yaml"))
    assert cfg.pop("name") == "heteroscedastic"
    assert Heteroscedastic(**cfg).p == cfg["p"]


# ----------------------------------------------------------------------------- propagation
def _plane_field(normal, offset, truncation, rgb_slope=0.0, tsdf_logvar=0.0, rgb_logvar=0.0):
    """A field whose TSDF is the plane ``n . p = offset`` (normalised by ``truncation``) and
    whose red channel rises by ``rgb_slope`` per metre along x."""
    n = torch.tensor(normal, dtype=torch.float32)
    n = n / n.norm()

    def fn(p):
        sdf = (p @ n - offset) / truncation
        red = 0.5 + rgb_slope * p[:, 0]
        rgb = torch.stack([red, torch.zeros_like(red), torch.zeros_like(red)], dim=-1)
        m = p.shape[0]
        return {
            "tsdf": sdf[:, None],
            "tsdf_logvar": torch.full((m, 1), float(tsdf_logvar)),
            "rgb": rgb,
            "rgb_logvar": torch.full((m, 3), float(rgb_logvar)),
        }

    return fn


def test_propagation_on_a_plane_matches_first_order_error_propagation() -> None:
    from uniffield.uncertainty.propagation import DepthNoise, Propagation, propagate

    T, vs = 0.12, 0.04
    noise = DepthNoise(0.001, 0.002, 0.4)
    settings = Propagation(depth_noise=noise, position_voxels=1.0)
    z = 2.0
    sigma = 0.001 + 0.002 * (z - 0.4) ** 2
    pts = np.array([[0.0, 0.0, z]])
    dirs = np.array([[0.0, 0.0, 1.0]])
    kw = dict(voxel_size=vs, truncation=T, settings=settings)
    # a ray along the normal: the depth variance is the sensor's
    out = propagate(_plane_field([0, 0, 1], z, T, 3.0), pts, dirs, np.array([z]), np.ones(1), **kw)
    assert out["u_depth"][0] == pytest.approx(np.log(sigma**2), abs=1e-4)
    # colour: |grad c|^2 / 3 (one of three channels) times (voxel^2 + var_t)
    var_c = 3.0**2 / 3 * (vs**2 + sigma**2)
    assert out["u_rgb_total"][0] == pytest.approx(np.log(var_c), abs=1e-4)
    # a plane tilted by 60 degrees: the slope along the ray is cos 60 = 0.5, var_t = sigma^2 / 0.25
    phi = np.deg2rad(60.0)
    tilted = _plane_field([np.sin(phi), 0, np.cos(phi)], np.cos(phi) * z, T)
    out = propagate(tilted, pts, dirs, np.array([z]), np.ones(1), **kw)
    assert out["u_depth"][0] == pytest.approx(np.log(sigma**2 / 0.25), abs=1e-3)
    # a grazing ray: the slope is floored at min_slope
    phi = np.deg2rad(89.9)
    grazing = _plane_field([np.sin(phi), 0, np.cos(phi)], np.cos(phi) * z, T)
    out = propagate(grazing, pts, dirs, np.array([z]), np.ones(1), **kw)
    assert out["u_depth"][0] == pytest.approx(np.log(sigma**2 / 0.02**2), abs=1e-3)
    # the network's variances enter with their weights (TSDF: in metres, T^2 exp(logvar))
    both = Propagation(depth_noise=noise, tsdf_scale=0.5, rgb_scale=2.0)
    fn = _plane_field([0, 0, 1], z, T, 0.0, tsdf_logvar=np.log(0.01), rgb_logvar=np.log(0.03))
    out = propagate(
        fn, pts, dirs, np.array([z]), np.ones(1), voxel_size=vs, truncation=T, settings=both
    )
    assert out["u_depth"][0] == pytest.approx(np.log(sigma**2 + 0.5 * T**2 * 0.01), abs=1e-4)
    assert out["u_rgb_total"][0] == pytest.approx(np.log(2.0 * 0.03), abs=1e-4)
    # the z-depth variance of an oblique ray: var_t times the ray's cosine with the axis squared
    out = propagate(_plane_field([0, 0, 1], z, T), pts, dirs, np.array([z]), np.full(1, 0.8), **kw)
    assert out["u_depth"][0] == pytest.approx(np.log(sigma**2 * 0.64), abs=1e-4)


def test_curvature_adds_the_sagitta_of_a_sphere() -> None:
    """A sphere of radius R seen along its axis: curvature 2 / R (the sum of the absolute second
    derivatives), so the signed distance's variance gains (kappa voxel^2 / 8)^2."""
    from uniffield.uncertainty.propagation import (
        DepthNoise,
        Propagation,
        combine,
        propagation_terms,
    )

    T, vs, R = 0.12, 0.04, 0.5

    def sphere(p):
        m = p.shape[0]
        return {"tsdf": ((p.norm(dim=-1) - R) / T)[:, None], "tsdf_logvar": torch.zeros(m, 1)}

    pts, dirs = np.array([[0.0, 0.0, -R]]), np.array([[0.0, 0.0, 1.0]])  # the near pole
    terms = propagation_terms(sphere, pts, dirs, voxel_size=vs, truncation=T)
    assert terms["curvature"][0] == pytest.approx(2 / R, rel=2e-2)
    assert terms["slope"][0] == pytest.approx(1.0, abs=1e-3)
    assert np.isnan(terms["grad_rgb2"][0])  # no colour head: no colour terms
    quiet = DepthNoise(0.0, 0.0, 0.0)
    kw = dict(voxel_size=vs, truncation=T)
    terms["z"], terms["forward"] = np.array([1.0]), np.ones(1)
    u = combine(terms, settings=Propagation(depth_noise=quiet), **kw)
    sag = (2 / R) * vs**2 / 8
    assert u["u_depth"][0] == pytest.approx(np.log(sag**2), abs=0.05)
    twice = Propagation(depth_noise=quiet, curvature_scale=2.0)
    assert combine(terms, settings=twice, **kw)["u_depth"][0] == pytest.approx(
        np.log(4 * sag**2), abs=0.05
    )


def test_surface_points_unproject_through_the_pose() -> None:
    from uniffield.types import Camera
    from uniffield.uncertainty.propagation import surface_points

    pose = np.eye(4)
    pose[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # 90 degrees about z
    pose[:3, 3] = [1.0, 2.0, 3.0]
    cam = Camera(np.array([[10.0, 0, 2.0], [0, 10.0, 2.0], [0, 0, 1]]), 4, 4, pose)
    depth = np.full((4, 4), 2.0, np.float32)
    hit = np.zeros((4, 4), bool)
    hit[1, 3] = True  # pixel (3, 1), integer coordinates are centres: camera ray (0.1, -0.1, 1)
    p, d, z, fw = surface_points(depth, hit, cam)
    ray = np.array([0.1, -0.1, 1.0])
    np.testing.assert_allclose(p[0], pose[:3, :3] @ (ray * 2.0) + pose[:3, 3], atol=1e-9)
    np.testing.assert_allclose(d[0], pose[:3, :3] @ (ray / np.linalg.norm(ray)), atol=1e-9)
    assert z[0] == 2.0 and fw[0] == pytest.approx(1 / np.linalg.norm(ray))
    with pytest.raises(InputError, match="depth"):
        surface_points(depth[:2], hit, cam)
    # the renderers' rays through the same pixels (every pixel of the image)
    from uniffield.rendering.rays import camera_rays_torch

    rays = camera_rays_torch(cam, dtype=torch.float64)
    _, d_all, _, _ = surface_points(depth, np.ones((4, 4), bool), cam)
    np.testing.assert_allclose(d_all, rays.directions.numpy(), atol=1e-9)


def test_propagation_settings_from_config_refuse_bad_values() -> None:
    from uniffield.errors import ConfigError
    from uniffield.uncertainty.propagation import DepthNoise, Propagation

    p = Propagation.from_config({"depth_noise": [0.0, 0.001, 0.0], "tsdf_scale": 0.1})
    assert p.depth_noise == DepthNoise(0.0, 0.001, 0.0) and p.tsdf_scale == 0.1
    assert Propagation.from_config(None) == Propagation()
    assert Propagation.from_config({"tsdf_scale": None, "view_error_deg": None}) == Propagation()
    assert Propagation.from_config({"depth_noise": {"a": 0.01}}).depth_noise.a == 0.01
    bad = [
        ({"tsdf_weight": 1.0}, "model.uncertainty: unknown key"),
        ({"depth_noise": [0.1, 0.2]}, r"model.uncertainty.depth_noise must be \[a, b, z0\]"),
        ({"depth_noise": 0.01}, r"depth_noise must be \[a, b, z0\]"),
        ({"depth_noise": {"a": 0.1, "c": 1}}, r"depth_noise: unknown key\(s\) \['c'\]"),
        ({"depth_noise": [0.1, "x", 0.4]}, "depth_noise.b must be a number >= 0"),
        ({"tsdf_scale": "abc"}, "model.uncertainty.tsdf_scale must be a number >= 0"),
        ({"rgb_scale": -1.0}, "rgb_scale must be a number >= 0"),
        ({"min_slope": 0.0}, r"min_slope must be a number in \(0, 1\]"),
        ({"view_error_deg": 90.0}, r"view_error_deg must be a number in \[0, 10\]"),
        ({"curvature_scale": float("nan")}, "curvature_scale"),
    ]
    for cfg, message in bad:
        with pytest.raises(ConfigError, match=message):
            Propagation.from_config(cfg)
    with pytest.raises(ConfigError, match=r"^uncertainty.view_error_deg"):
        Propagation.from_config({"view_error_deg": -1}, prefix="uncertainty")  # any prefix
    with pytest.raises(InputError, match="min_slope"):
        Propagation(min_slope=0.0)


def test_view_term_is_the_depth_jump_within_the_view_error() -> None:
    from uniffield.types import Camera
    from uniffield.uncertainty.propagation import view_depth_variance

    f = 100.0
    cam = Camera(np.array([[f, 0, 8.0], [0, f, 8.0], [0, 0, 1]]), 16, 16)
    cols = np.arange(16, dtype=np.float32)
    depth = np.tile(1.0 + 0.01 * cols, (16, 1))  # a slanted surface: 1 cm a pixel
    depth[:, 8:] += 2.0  # and a step of 2 m between columns 7 and 8
    hit = np.ones((16, 16), bool)
    hit[0, 0] = False
    deg = np.rad2deg(np.arctan(2.0 / f))  # exactly 2 pixels
    v = view_depth_variance(depth, hit, cam, deg)
    for col in (5, 6, 7, 8, 9, 10):  # the jump of 2.01 m within 2 pixels: (2.01 / 2)^2
        assert v[5, col] == pytest.approx((2.01 / 2) ** 2, rel=1e-5)
    for col in (0, 4, 11, 15):  # the slope alone: (0.01 / 2)^2
        assert v[5, col] == pytest.approx(0.005**2, rel=1e-3)
    assert v[0, 0] == 0.0  # no surface there
    hole = hit.copy()
    hole[:, 7] = False  # no surface beside the step: no jump is measured across the hole
    assert view_depth_variance(depth, hole, cam, deg)[5, 8] == pytest.approx(0.005**2, rel=1e-3)
    assert not view_depth_variance(depth, hit, cam, 0.0).any()


def test_fuse_config_lists_the_propagation_defaults() -> None:
    """fuse.yaml spells out model.uncertainty; it must say what the code does by default, and
    render.yaml's nulls must mean the same."""
    from uniffield.uncertainty.propagation import Propagation

    fuse = OmegaConf.load(CONF / "fuse.yaml")
    assert Propagation.from_config(fuse.model.uncertainty) == Propagation()
    render = OmegaConf.load(CONF / "render.yaml")
    assert set(render.model.uncertainty) == set(fuse.model.uncertainty)
    assert Propagation.from_config(render.model.uncertainty, prefix="model.uncertainty") == (
        Propagation()
    )
