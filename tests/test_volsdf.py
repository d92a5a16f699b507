"""VolSDF density, compositing, ray generation and sampling against closed-form cases."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy.spatial.transform import Rotation
from scipy.stats import laplace

from uniffield.errors import InputError
from uniffield.geometry.projection import project_points, transform_points
from uniffield.interfaces import Renderer
from uniffield.rendering.mesh_raycast import camera_rays
from uniffield.rendering.rays import (
    camera_rays_torch,
    merge_samples,
    sample_pixels,
    stratified_samples,
    surface_samples,
)
from uniffield.rendering.volsdf import (
    LearnableBeta,
    VolSDFRenderer,
    composite,
    composite_log_variance,
    laplace_cdf,
    laplace_cdf_density,
    sample_deltas,
    surface_estimate,
    surface_from_sdf,
)
from uniffield.types import Camera

CONF = Path(__file__).resolve().parents[1] / "uniffield" / "conf"


def _camera(width: int = 9, height: int = 7, seed: int = 0) -> Camera:
    """A camera with a random rotation, a translation and the principal point on a pixel."""
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    pose[:3, 3] = rng.normal(size=3)
    k = np.array([[11.0, 0.0, (width - 1) / 2], [0.0, 12.0, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(k, width, height, pose)


# ------------------------------------------------------------------------------------ density


def test_laplace_cdf_matches_scipy_and_is_symmetric() -> None:
    beta = 0.03
    x = torch.linspace(-0.5, 0.5, 2001, dtype=torch.float64)
    psi = laplace_cdf(x, beta)
    np.testing.assert_allclose(psi.numpy(), laplace.cdf(x.numpy(), scale=beta), atol=1e-12)
    torch.testing.assert_close(psi + laplace_cdf(-x, beta), torch.ones_like(x))
    assert float(laplace_cdf(torch.zeros(()), beta)) == 0.5
    assert torch.all(psi[1:] >= psi[:-1])


def test_density_values_and_sign_convention() -> None:
    beta = 0.02
    alpha = 1.0 / beta
    sdf = torch.tensor([0.0, 0.5, -0.5, 0.01, -0.01], dtype=torch.float64)
    sigma = laplace_cdf_density(sdf, beta)
    assert sigma[0] == pytest.approx(0.5 * alpha)
    assert sigma[1] == pytest.approx(0.5 * alpha * math.exp(-0.5 / beta))  # free space: ~0
    assert sigma[2] == pytest.approx(alpha * (1 - 0.5 * math.exp(-0.5 / beta)))  # inside
    assert sigma[3] + sigma[4] == pytest.approx(alpha)  # symmetric about the surface


def test_density_gradients_finite_without_overflow() -> None:
    beta = torch.tensor(1e-4, dtype=torch.float64, requires_grad=True)
    sdf = torch.tensor([-1e3, -1.0, 0.0, 1.0, 1e3], dtype=torch.float64, requires_grad=True)
    sigma = laplace_cdf_density(sdf, beta)
    assert torch.isfinite(sigma).all()
    sigma.sum().backward()
    assert torch.isfinite(sdf.grad).all() and torch.isfinite(beta.grad)
    # d sigma / d sdf at the surface: -alpha * psi'(0) = -1 / (2 beta^2)
    assert float(sdf.grad[2]) == pytest.approx(-0.5 / 1e-8)


def test_learnable_beta_init_bound_and_gradient() -> None:
    b = LearnableBeta(init=0.1, beta_min=1e-4)
    assert float(b().detach()) == pytest.approx(0.1, rel=1e-6)
    sdf = torch.linspace(-0.3, 0.3, 50)
    laplace_cdf_density(sdf, b()).sum().backward()
    assert b.raw.grad is not None and torch.isfinite(b.raw.grad) and b.raw.grad.abs() > 0
    with torch.no_grad():
        b.raw.fill_(-200.0)
    assert float(b().detach()) == pytest.approx(1e-4, rel=1e-6)  # never below beta_min
    assert not LearnableBeta(0.1, learnable=False).raw.requires_grad


# -------------------------------------------------------------------------------- compositing


@pytest.mark.parametrize("sigma", [0.5, 2.0, 7.0])
def test_constant_density_closed_form(sigma: float) -> None:
    """Constant density over [0, T]: opacity 1 - exp(-sigma T) and the exact depth moments."""
    big_t, n = 1.5, 200_000
    t = (torch.arange(n, dtype=torch.float64) * (big_t / n))[None]  # left edges, far = T
    c = composite(t, torch.full_like(t, sigma), far=big_t, depth_variance=True)
    e = math.exp(-sigma * big_t)
    opacity = 1.0 - e
    m1 = (1.0 - e * (1.0 + sigma * big_t)) / sigma  # int_0^T t sigma exp(-sigma t) dt
    m2 = (2.0 - e * ((sigma * big_t) ** 2 + 2 * sigma * big_t + 2)) / sigma**2
    assert float(c.opacity[0]) == pytest.approx(opacity, abs=1e-10)
    assert float(c.depth[0]) == pytest.approx(m1, abs=1e-4)
    assert float(c.weights.sum()) == pytest.approx(opacity, abs=1e-10)
    torch.testing.assert_close(c.transmittance[0, 0], torch.tensor(1.0, dtype=torch.float64))
    cn = composite(
        t, torch.full_like(t, sigma), far=big_t, normalize_depth=True, depth_variance=True
    )
    assert float(cn.depth[0]) == pytest.approx(m1 / opacity, abs=1e-4)
    assert float(cn.depth_variance[0]) == pytest.approx(
        m2 / opacity - (m1 / opacity) ** 2, abs=1e-3
    )


def test_last_delta_conventions() -> None:
    t = torch.tensor([[0.0, 1.0, 3.0]])
    torch.testing.assert_close(sample_deltas(t, far=4.0), torch.tensor([[1.0, 2.0, 1.0]]))
    torch.testing.assert_close(sample_deltas(t, far=2.0)[0, -1], torch.tensor(0.0))
    assert float(sample_deltas(t)[0, -1]) == 1e10
    # without far, the last sample absorbs whatever is left: an opaque far wall
    assert float(composite(t, torch.full_like(t, 1e-3)).opacity[0]) == pytest.approx(1.0)


def test_step_surface_depth_and_peaked_weights() -> None:
    d, beta = 1.2, 0.005
    t = torch.linspace(0.0, 2.0, 4001, dtype=torch.float64)[None]
    c = composite(t, laplace_cdf_density(d - t, beta), far=2.0)
    assert float(c.opacity[0]) == pytest.approx(1.0, abs=1e-6)
    assert float(c.depth[0]) == pytest.approx(d, abs=3 * beta)
    assert float(t[0, c.weights[0].argmax()]) == pytest.approx(d, abs=2 * beta)
    near_surface = (t[0] - d).abs() < 10 * beta
    assert float(c.weights[0, near_surface].sum()) > 0.99


def test_constant_colour_scaled_by_opacity() -> None:
    g = torch.Generator().manual_seed(0)
    t = torch.sort(torch.rand(16, 40, generator=g) * 3, dim=-1).values
    density = torch.rand(16, 40, generator=g) * 2
    colour = torch.tensor([0.2, 0.5, 0.9])
    c = composite(t, density, {"rgb": colour.expand(16, 40, 3)}, far=3.0)
    torch.testing.assert_close(c.rendered["rgb"], c.opacity[:, None] * colour)
    assert torch.all((c.opacity >= 0) & (c.opacity <= 1))


def test_log_variance_modes() -> None:
    w = torch.tensor([[0.25, 0.5, 0.25]])
    u = torch.tensor([[[0.0], [1.0], [2.0]]])
    torch.testing.assert_close(composite_log_variance(w, u), torch.tensor([[1.0]]))
    expected = math.log(0.25 + 0.5 * math.e + 0.25 * math.e**2)
    assert float(composite_log_variance(w, u, "variance")) == pytest.approx(expected, rel=1e-6)
    half = w / 2
    torch.testing.assert_close(
        composite_log_variance(half, u, normalize=True), torch.tensor([[1.0]])
    )


def test_surface_from_sdf_linear_crossing() -> None:
    t = torch.linspace(0, 2, 11)[None].repeat(3, 1)
    sdf = torch.stack([0.73 - t[0], torch.ones(11), -torch.ones(11)])
    s = surface_from_sdf(t, sdf)
    assert float(s[0]) == pytest.approx(0.73, abs=1e-6)
    assert torch.isnan(s[1:]).all()


# ----------------------------------------------------------------------------------------- rays


def test_centre_pixel_ray_is_the_optical_axis() -> None:
    cam = _camera()
    z_axis = torch.as_tensor(cam.pose[:3, 2], dtype=torch.float32)
    rays = camera_rays_torch(cam, pixels=torch.tensor([[4, 3]]))
    torch.testing.assert_close(rays.directions[0], z_axis)
    assert float(rays.z_scale[0]) == pytest.approx(1.0)
    grid = camera_rays_torch(cam)
    torch.testing.assert_close(grid.directions[3 * cam.width + 4], z_axis)
    torch.testing.assert_close(grid.origins, torch.as_tensor(cam.position).float().expand(63, 3))
    torch.testing.assert_close(
        torch.linalg.vector_norm(grid.directions, dim=-1), torch.ones(63), atol=1e-6, rtol=0
    )


def test_rays_project_back_to_their_pixels() -> None:
    """Integer pixel coordinates are pixel centres, as in geometry.projection."""
    cam = _camera(seed=3)
    pix = sample_pixels(cam.height, cam.width, 20, torch.Generator().manual_seed(1))
    rays = camera_rays_torch(cam, pixels=pix, dtype=torch.float64)
    pts = rays.origins + 2.5 * rays.directions
    cam_pts = transform_points(pts, torch.as_tensor(cam.world_to_camera))
    uv, z = project_points(cam_pts, torch.as_tensor(cam.intrinsics))
    torch.testing.assert_close(uv, pix.double())
    torch.testing.assert_close(z, 2.5 * rays.z_scale)  # z-depth = t * z_scale


def test_z_scale_at_corners_matches_mesh_raycast() -> None:
    cam = _camera(width=16, height=12, seed=5)
    o_ref, d_ref = camera_rays(cam)
    z_axis = cam.pose[:3, 2]
    rays = camera_rays_torch(cam, dtype=torch.float64)
    dirs = rays.directions.reshape(12, 16, 3).numpy()
    z = rays.z_scale.reshape(12, 16).numpy()
    for v, u in [(0, 0), (0, 15), (11, 0), (11, 15)]:
        np.testing.assert_allclose(dirs[v, u], d_ref[v, u], atol=1e-6)
        assert z[v, u] == pytest.approx(float(d_ref[v, u] @ z_axis), abs=1e-6)
        assert z[v, u] < 1.0
    np.testing.assert_allclose(rays.origins.reshape(12, 16, 3).numpy(), o_ref, atol=1e-6)


def test_strided_rays_and_bad_input() -> None:
    cam = _camera(width=16, height=12)
    rays = camera_rays_torch(cam, stride=4)
    assert rays.origins.shape == (12, 3)
    # the first ray goes through the centre of the first 4x4 tile, pixel (1.5, 1.5)
    ref = camera_rays_torch(cam, pixels=torch.tensor([[1.5, 1.5]]))
    torch.testing.assert_close(rays.directions[0], ref.directions[0])
    with pytest.raises(InputError):
        camera_rays_torch(cam, stride=2, pixels=torch.zeros(3, 2))
    with pytest.raises(InputError):
        camera_rays_torch(cam, pixels=torch.zeros(3))


def test_sample_pixels_distinct_and_reproducible() -> None:
    a = sample_pixels(7, 9, 30, torch.Generator().manual_seed(4))
    b = sample_pixels(7, 9, 30, torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and a.shape == (30, 2) and a.dtype == torch.int64
    assert a[:, 0].max() < 9 and a[:, 1].max() < 7 and a.min() >= 0
    assert len({tuple(p) for p in a.tolist()}) == 30
    with pytest.raises(InputError):
        sample_pixels(2, 2, 5)


def test_stratified_samples_sorted_inside_bins() -> None:
    near = torch.tensor([0.1, 0.5, 1.0])
    far = torch.tensor([2.0, 0.9, 6.0])
    for gen in (None, torch.Generator().manual_seed(0)):
        t = stratified_samples(near, far, 32, gen)
        assert t.shape == (3, 32)
        assert torch.all(t[:, 1:] >= t[:, :-1])
        assert torch.all((t >= near[:, None]) & (t <= far[:, None]))
        bins = ((t - near[:, None]) / (far - near)[:, None] * 32).floor()
        assert torch.equal(bins, torch.arange(32.0).expand(3, 32))
    mid = stratified_samples(0.0, 1.0, 4)
    torch.testing.assert_close(mid, torch.tensor([[0.125, 0.375, 0.625, 0.875]]))


def test_surface_samples_concentrated() -> None:
    r, n, sigma = 64, 512, 0.05
    ts = torch.full((r,), 2.0)
    rand = surface_samples(ts, n, sigma, 0.1, 5.0, torch.Generator().manual_seed(0))
    det = surface_samples(ts, n, sigma, 0.1, 5.0)
    for t in (rand, det):
        assert t.shape == (r, n) and torch.all(t[:, 1:] >= t[:, :-1])
        assert float(t.mean()) == pytest.approx(2.0, abs=2e-3)
        # random: std of r*n draws is within ~1 %; quantiles: slightly below sigma for finite n
        assert float(t.std()) == pytest.approx(sigma, rel=0.03)
    # clamped to [near, far]; unknown surfaces (0, nan) get stratified samples over the interval
    edge = surface_samples(torch.tensor([0.12, 4.99, 0.0, float("nan")]), 64, 0.05, 0.1, 5.0)
    assert torch.all((edge >= 0.1) & (edge <= 5.0))
    torch.testing.assert_close(edge[2], stratified_samples(0.1, 5.0, 64)[0])
    assert torch.isfinite(edge).all()
    t = merge_samples(det[:2], stratified_samples(torch.zeros(2), torch.full((2,), 5.0), 8))
    assert t.shape == (2, n + 8) and torch.all(t[:, 1:] >= t[:, :-1])


# ------------------------------------------------------------------------------------- renderer


class PlaneField(torch.nn.Module):
    """A field of the plane ``z = d`` (world), seen from ``z < d``: TSDF ``(d - z) / trunc``."""

    def __init__(self, d: float = 1.5, truncation: float = 0.1, feature_dim: int = 4) -> None:
        super().__init__()
        self.d = d
        self.truncation = truncation
        self.colour = torch.nn.Parameter(torch.tensor([0.2, 0.4, 0.6]))
        self.feature = torch.nn.Parameter(torch.linspace(-1, 1, feature_dim))
        self.logvar = torch.nn.Parameter(torch.tensor(-1.0))

    def field_fn(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        m = points.shape[0]
        tsdf = ((self.d - points[:, 2:3]) / self.truncation).clamp(-1.0, 1.0)
        u = self.logvar.expand(m, 1)
        return {
            "tsdf": tsdf,
            "tsdf_logvar": u,
            "rgb": self.colour.expand(m, 3),
            "rgb_logvar": u + 1.0,
            "feature": self.feature.expand(m, -1),
            "feature_logvar": u - 1.0,
        }


def test_render_rays_plane_outputs_and_gradients() -> None:
    field = PlaneField()
    renderer = VolSDFRenderer(beta_init=0.01, n_stratified=48, n_surface=16, near=0.1, far=4.0)
    cam = _camera(seed=2).with_pose(np.eye(4))
    rays = camera_rays_torch(cam, pixels=torch.tensor([[0, 0], [4, 3], [8, 6]]))
    z_true = torch.full((3,), field.d)
    for surface_t in (None, z_true / rays.z_scale):
        out = renderer.render_rays(
            field.field_fn,
            rays.origins,
            rays.directions,
            surface_t=surface_t,
            truncation=field.truncation,
            generator=torch.Generator().manual_seed(0),
        )
        assert out["weights"].shape == out["t"].shape == (3, 64)
        assert out["points"].shape == (3, 64, 3) and out["sample_tsdf"].shape == (3, 64)
        assert out["rgb"].shape == (3, 3) and out["feature"].shape == (3, 4)
        for k in ("u_rgb", "u_feature", "u_tsdf"):
            assert out[k].shape == (3, 1)
        torch.testing.assert_close(out["opacity"], torch.ones(3), atol=1e-4, rtol=0)
        torch.testing.assert_close(out["depth"] * rays.z_scale, z_true, atol=0.03, rtol=0)
        torch.testing.assert_close(out["rgb"], field.colour.expand(3, 3), atol=1e-3, rtol=0)
        torch.testing.assert_close(out["u_rgb"], torch.zeros(3, 1), atol=1e-3, rtol=0)
        assert torch.all(out["t"][:, 1:] >= out["t"][:, :-1])
    # samples concentrate at the surface: most are within 3 sigma of it
    close = (out["t"] * rays.z_scale[:, None] - field.d).abs() < 3 * renderer.surface_sigma
    assert int(close.sum(dim=-1).min()) >= 16
    loss = out["depth"].sum() + out["rgb"].sum() + out["u_feature"].sum() + out["feature"].sum()
    loss.backward()
    grads = [renderer.beta_module.raw.grad, field.colour.grad, field.logvar.grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert float(renderer.beta_module.raw.grad.abs()) > 0


def test_wall_on_the_grids_edge_renders_opaque_when_coarse_samples_miss_its_inside(
    monkeypatch,
) -> None:
    """A wall whose field is free again 5 cm behind it (the grid's last voxel): the coarse
    samples (8 over 4 m, 0.49 m apart) straddle no zero crossing, yet the nearest one lies in
    the band in front; the surface samples go there, so the wall renders opaque at its depth.
    Without the estimate (the threshold below every TSDF) the fine samples spread over the ray
    and the same rays see through it."""
    import uniffield.rendering.volsdf as volsdf

    class EdgeWall(PlaneField):
        def field_fn(self, points):
            out = super().field_fn(points)
            out["tsdf"] = torch.where(points[:, 2:3] > self.d + 0.05, 1.0, out["tsdf"])
            return out

    field = EdgeWall(d=1.38, truncation=0.12)
    renderer = VolSDFRenderer(beta_init=0.005, n_stratified=8, n_surface=16, near=0.1, far=4.0)
    cam = _camera(seed=2).with_pose(np.eye(4))
    rays = camera_rays_torch(cam, pixels=torch.tensor([[4, 3], [5, 3], [4, 4]]))
    coarse_z = stratified_samples(0.1, 4.0, 8) * rays.z_scale[:, None]
    inside = (coarse_z > field.d) & (coarse_z < field.d + 0.05)
    assert not inside.any()  # the coarse samples step over the wall's inside
    band = (coarse_z > field.d - field.truncation) & (coarse_z < field.d)
    assert band.any(dim=1).all()  # and one lies in the band in front of it
    results = {}
    for level in (volsdf.NEAR_SURFACE_TSDF, -2.0):
        monkeypatch.setattr(volsdf, "NEAR_SURFACE_TSDF", level)
        with torch.no_grad():
            results[level] = renderer.render_rays(
                field.field_fn, rays.origins, rays.directions, truncation=field.truncation
            )
    out = results[max(results)]  # the shipped level
    assert float(out["opacity"].min()) > 0.99
    torch.testing.assert_close(
        out["depth"] * rays.z_scale, torch.full((3,), field.d), atol=0.01, rtol=0
    )
    assert float(results[-2.0]["opacity"].max()) < 0.9


def test_surface_estimate_crossing_band_or_none() -> None:
    t = torch.linspace(0, 2, 11)[None].repeat(3, 1)
    tsdf = torch.stack(
        [
            ((0.73 - t[0]) / 0.5).clamp(-1, 1),  # a crossing: as surface_from_sdf
            torch.where((t[1] - 1.2).abs() < 1e-6, 0.3, 1.0),  # one sample in the band
            torch.full((11,), 0.95),  # above the level everywhere: no surface
        ]
    )
    s = surface_estimate(t, tsdf, truncation=0.5)
    assert float(s[0]) == pytest.approx(0.73, abs=1e-6)
    assert float(s[1]) == pytest.approx(1.2 + 0.3 * 0.5, abs=1e-6)
    assert torch.isnan(s[2])


def test_render_maps_chunked_and_protocol() -> None:
    field = PlaneField(d=2.0, feature_dim=3)
    renderer = VolSDFRenderer(beta_init=0.01, n_stratified=32, n_surface=16, far=5.0, chunk=7)
    assert isinstance(renderer, Renderer)
    cam = _camera(seed=1).with_pose(np.eye(4))
    maps = renderer.render(field, cam)
    h, w = cam.height, cam.width
    assert maps["depth"].shape == (h, w) and maps["depth"].dtype == np.float32
    assert maps["rgb"].shape == (h, w, 3) and maps["feature"].shape == (h, w, 3)
    assert maps["u_rgb"].shape == (h, w) and maps["opacity"].shape == (h, w)
    np.testing.assert_allclose(maps["depth"], 2.0, atol=0.03)  # z-depth of a fronto-parallel plane
    np.testing.assert_allclose(maps["rgb"], np.broadcast_to([0.2, 0.4, 0.6], (h, w, 3)), atol=1e-3)
    whole = VolSDFRenderer(beta_init=0.01, n_stratified=32, n_surface=16, far=5.0, chunk=10_000)
    np.testing.assert_allclose(whole.render(field, cam)["depth"], maps["depth"], atol=1e-6)
    with pytest.raises(InputError):
        renderer.render(object(), cam)


def test_volsdf_yaml_keys_build_the_renderer() -> None:
    cfg = OmegaConf.to_container(OmegaConf.load(CONF / "renderer" / "volsdf.yaml"))
    assert cfg.pop("name") == "volsdf"
    r = VolSDFRenderer(**cfg)
    assert float(r.beta.detach()) == pytest.approx(cfg["beta_init"], rel=1e-6)
