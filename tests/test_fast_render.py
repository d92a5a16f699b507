"""Fast rendering of learned fields (surface-guided, composite-then-decode), the model's split
into features and decoders, and narrow-band meshes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from uniffield.geometry.mesh import (
    coarse_tsdf_band,
    extract_mesh,
    narrow_band_mesh,
    tsdf_band,
)
from uniffield.rendering.fast import (
    SplitField,
    decode_tsdf_volume,
    render_surface_guided,
    segment_optical_depth,
    tsdf_volume,
)
from uniffield.rendering.rays import camera_rays_torch
from uniffield.rendering.volsdf import VolSDFRenderer, laplace_cdf_density
from uniffield.types import Camera, VoxelGrid

from .conftest import REPO

CKPT = REPO / "checkpoints" / "synthetic_small" / "model.ckpt"


pytestmark = pytest.mark.usefixtures("one_thread")


TRUNC = 0.3  # metres
GRID = VoxelGrid((-1.6, -1.2, 0.4), 0.1, (32, 24, 24))


# ------------------------------------------------------------------------------ analytic fields


class AnalyticField:
    """A field whose unified feature ``z`` is the point itself (inside the grid's centre box):
    the decoders are functions of position. ``shape="plane"``: the tilted plane
    ``z = 1.5 + 0.3 x`` seen from the origin; ``"sphere"``: radius 0.5 around (0.2, 0, 1.6).
    ``affine=True`` makes every output but the TSDF affine in ``z``."""

    def __init__(self, shape: str = "plane", affine: bool = False) -> None:
        self.shape = shape
        self.affine = affine
        vs = GRID.voxel_size
        self.lo = torch.tensor(GRID.lower + 0.5 * vs, dtype=torch.float32)
        self.hi = torch.tensor(GRID.upper - 0.5 * vs, dtype=torch.float32)

    def features(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inside = ((p >= self.lo - 1e-6) & (p <= self.hi + 1e-6)).all(dim=-1)
        return p * inside[:, None], inside

    def sdf(self, z: torch.Tensor) -> torch.Tensor:
        if self.shape == "plane":
            return (1.5 + 0.3 * z[:, 0:1] - z[:, 2:3]) / np.hypot(1.0, 0.3)
        centre = torch.tensor([0.2, 0.0, 1.6], dtype=z.dtype)
        return (z - centre).norm(dim=-1, keepdim=True) - 0.5

    def decode_tsdf(self, z: torch.Tensor, inside: torch.Tensor | None = None) -> torch.Tensor:
        t = (self.sdf(z) / TRUNC).clamp(-1.0, 1.0)
        if inside is not None:
            t = torch.where(inside[:, None], t, torch.ones_like(t))
        return t

    def decode(self, z: torch.Tensor, inside: torch.Tensor | None = None) -> dict:
        x, y, w = z[:, 0], z[:, 1], z[:, 2]
        if self.affine:
            rgb = torch.stack([0.5 + 0.2 * x, 0.5 - 0.3 * y, 0.2 + 0.1 * w], dim=-1)
            feat = torch.stack([x, y, 1.0 - 0.5 * w, x - y], dim=-1)
        else:
            rgb = torch.stack(
                [0.5 + 0.4 * torch.sin(3 * x), 0.5 + 0.4 * torch.cos(2 * y), 0.3 + 0.1 * w], -1
            )
            feat = torch.nn.functional.normalize(
                torch.stack([x, y, torch.ones_like(x), x * y], -1), dim=-1
            )
        u = (w - 1.5)[:, None]
        return {
            "tsdf": self.decode_tsdf(z, inside),
            "tsdf_logvar": u,
            "rgb": rgb,
            "rgb_logvar": u + 1.0,
            "feature": feat,
            "feature_logvar": -u,
        }

    def split(self) -> SplitField:
        vol = tsdf_volume(self.features, self.decode_tsdf, GRID)
        return SplitField(self.features, self.decode, self.decode_tsdf, vol, GRID, TRUNC)


def _camera(w: int = 32, h: int = 24) -> Camera:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [0.1, -0.15, 0.0]).as_matrix()
    return Camera(Camera.from_fov(w, h, 0.8 * w), w, h, pose)


def _reference(beta: float, far: float = 4.0) -> VolSDFRenderer:
    """A (nearly) converged reference: 2048 stratified samples over [0.05, 4] m."""
    return VolSDFRenderer(
        beta_init=beta, learn_beta=False, n_stratified=2048, n_surface=0, near=0.05, far=far
    )


def _plane_depth(camera: Camera) -> np.ndarray:
    rays = camera_rays_torch(camera, dtype=torch.float64)
    o, d = rays.origins, rays.directions
    t = (1.5 + 0.3 * o[:, 0] - o[:, 2]) / (d[:, 2] - 0.3 * d[:, 0])
    return (t * rays.z_scale).reshape(camera.height, camera.width).numpy()


def test_segment_optical_depth_is_the_exact_integral() -> None:
    beta = 0.05
    s0 = torch.tensor([0.3, 0.1, 0.02, -0.05, 0.2, 0.01])
    s1 = torch.tensor([0.1, -0.1, 0.0200001, -0.3, 0.2, -0.4])
    length = torch.tensor([0.2, 0.1, 0.05, 0.3, 0.4, 0.02])
    got = segment_optical_depth(s0, s1, length, beta)
    u = torch.linspace(0, 1, 200001, dtype=torch.float64)[None]
    sdf = s0.double()[:, None] + (s1 - s0).double()[:, None] * u
    want = torch.trapezoid(laplace_cdf_density(sdf, beta), u, dim=1) * length.double()
    torch.testing.assert_close(got.double(), want, rtol=1e-4, atol=1e-7)


def test_one_exponential_maths_equals_the_two_branch_formulas() -> None:
    """The renderer's one-exponential ``G``, Laplace CDF and chained segments are the two-branch
    formulas' values bit for bit (signed zeros, ties and both branches included)."""
    from uniffield.rendering.fast.optical_depth import (
        _chain_optical_depth,
        _laplace_cdf,
        _laplace_cdf_integral,
    )
    from uniffield.rendering.volsdf import laplace_cdf

    beta = 0.03
    gen = torch.Generator().manual_seed(0)
    x = torch.cat([torch.randn(4000, generator=gen) * 0.1, torch.tensor([0.0, -0.0, 1.0, -1.0])])
    neg = 0.5 * beta * torch.exp(x.clamp(max=0.0) / beta)
    xp = x.clamp(min=0.0)
    two_branch = torch.where(x <= 0, neg, xp + 0.5 * beta * torch.exp(-xp / beta))
    assert torch.equal(_laplace_cdf_integral(x, beta), two_branch)
    assert torch.equal(_laplace_cdf(x, beta), laplace_cdf(x, beta))
    # knots: random, repeated (equal ends, the midpoint branch) and clamped at +-1
    s = (torch.randn(64, 40, generator=gen) * 0.5).clamp(-1, 1) * 0.12
    s[:, 10:20] = 0.12
    s[:, 25] = s[:, 24]
    length = torch.rand(64, 39, generator=gen) * 0.02
    want = segment_optical_depth(s[:, :-1], s[:, 1:], length, beta)
    assert torch.equal(_chain_optical_depth(s, length, beta), want)


def test_window_surface_and_dips_equal_the_reference_formulas() -> None:
    """The window's surface (from the first crossing it finds once) is ``surface_from_sdf``'s,
    and its dips are the local minima of the row padded with +1, bit for bit."""
    from uniffield.rendering.fast.window import _crossing_at, _first, _local_minima
    from uniffield.rendering.volsdf import surface_from_sdf

    gen = torch.Generator().manual_seed(1)
    for n in (1, 2, 30):
        c = (torch.randn(500, n, generator=gen) * 0.6 + 0.6).clamp(-1, 1)
        c[::3] = c[::3].abs() + 0.05  # rows without a crossing
        c[::7, n // 2 :] = 1.0
        c[::5, 1::2] = c[::5, ::2][:, : n // 2]  # ties
        t = torch.cumsum(torch.rand(500, n, generator=gen) * 0.02, dim=1) + 0.1
        k, has = _first((c[:, :-1] > 0) & (c[:, 1:] <= 0))
        got, want = _crossing_at(t, c, k, has), surface_from_sdf(t, c)
        assert torch.equal(got.isnan(), want.isnan()) and torch.equal(got[has], want[has])
        ones = torch.ones_like(c[:, :1])
        prev, nxt = torch.cat([ones, c[:, :-1]], 1), torch.cat([c[:, 1:], ones], 1)
        for below in (0.5, 2.0):
            want = (c < below) & (c <= prev) & (c < nxt)
            assert torch.equal(_local_minima(c, below), want)


@pytest.mark.parametrize("shape", ["plane", "sphere"])
def test_trimmed_march_columns_equal_the_full_width(shape: str, monkeypatch) -> None:
    """The window read from the march's used columns only, the free space's curve up to t_a
    only and the tails' curves on their dip rows only: the same maps as on every column."""
    import uniffield.rendering.fast.render as fast_render

    field = AnalyticField(shape).split()
    cam = Camera(Camera.from_fov(40, 30, 30.0), 40, 30) if shape == "sphere" else _camera()
    runs = []
    for full in (False, True):
        if full:
            monkeypatch.setattr(fast_render, "_window_width", lambda n, written: n)
            monkeypatch.setattr(fast_render, "_free_width", lambda t, t_a: t.shape[1])
        for beta, dip in ((0.02, "auto"), (0.1, 0.9)):
            kw = dict(beta=beta, far=4.0, dip_level=dip, surface_depth=True, chunk=300)
            runs.append(render_surface_guided(field, cam, **kw))
    for trimmed, full in zip(runs[:2], runs[2:], strict=True):
        assert trimmed.keys() == full.keys()
        for k in full:
            np.testing.assert_allclose(trimmed[k], full[k], rtol=1e-6, atol=1e-6, err_msg=k)


@pytest.mark.parametrize("mode", ["per_sample", "composite_then_decode"])
def test_plane_matches_converged_reference(mode: str) -> None:
    """A sharp surface (beta = truncation / 10): 8 heavy samples match 2048 stratified ones."""
    field = AnalyticField("plane").split()
    cam = _camera()
    ref = _reference(0.03).render(field, cam)
    fast = render_surface_guided(
        field, cam, renderer=_reference(0.03), mode=mode, surface_depth=True
    )
    assert set(ref) == set(fast) - {"surface_depth"}
    for k in ref:
        assert fast[k].shape == ref[k].shape and fast[k].dtype == np.float32, k
    tol = {"rgb": 3e-3, "feature": 3e-3, "opacity": 1e-4, "depth": 2e-3, "depth_variance": 2e-3}
    for k, t in tol.items():
        assert np.abs(fast[k] - ref[k]).max() < t, (k, np.abs(fast[k] - ref[k]).max())
    for k in ("u_rgb", "u_feature", "u_tsdf"):
        assert np.abs(fast[k] - ref[k]).max() < 5e-3, k
    # the cheap pass's surface is the plane (trilinear interpolation of a linear TSDF is exact)
    np.testing.assert_allclose(fast["surface_depth"], _plane_depth(cam), atol=1e-4)
    # the rendered (expected) depth is within a beta of the surface
    assert np.abs(_plane_depth(cam) - fast["depth"]).max() < 0.03


def test_plane_with_free_space_density() -> None:
    """beta = truncation / 3: a quarter of the weight is in free space; ``n_free`` accounts for
    it, ``n_free = 0`` (surface only) does not."""
    field = AnalyticField("plane").split()
    cam = _camera()
    ref = _reference(0.1).render(field, cam)
    fast = render_surface_guided(field, cam, renderer=_reference(0.1), n_free=2)
    assert np.abs(fast["opacity"] - ref["opacity"]).mean() < 1e-3
    assert np.abs(fast["depth"] - ref["depth"]).mean() < 5e-3
    assert np.abs(fast["rgb"] - ref["rgb"]).mean() < 5e-3
    assert np.abs(fast["feature"] - ref["feature"]).mean() < 1e-2
    bare = render_surface_guided(field, cam, renderer=_reference(0.1), n_free=0)
    assert np.abs(bare["depth"] - ref["depth"]).mean() > 0.1  # what n_free is for


def test_sphere_background_and_depth() -> None:
    """Rays that miss the sphere are background with ``n_free = 0``; hits are at the sphere."""
    shape = AnalyticField("sphere")
    field = shape.split()
    cam = Camera(Camera.from_fov(40, 30, 30.0), 40, 30)
    kw = dict(beta=0.02, near=0.05, far=4.0, n_free=0, surface_depth=True)
    fast = render_surface_guided(field, cam, **kw)
    strict = render_surface_guided(field, cam, dip_level=None, **kw)
    rays = camera_rays_torch(cam, dtype=torch.float64)
    c = torch.tensor([0.2, 0.0, 1.6], dtype=torch.float64)
    b = rays.directions @ c
    disc = (b**2 - (c @ c - 0.25)).reshape(30, 40).numpy()  # r^2 - (closest approach)^2
    t = ((b - (b**2 - (c @ c - 0.25)).clamp(min=0).sqrt()) * rays.z_scale).reshape(30, 40)
    assert (disc > 0).mean() > 0.2 and (disc < 0).mean() > 0.2
    # misses: background; by default rays passing within the window's front level (7 betas, at
    # least a voxel) of the sphere get a window around their closest approach (VolSDF's halo),
    # so only farther ones are background
    from uniffield.rendering.fast.window import effective_window

    halo = effective_window((7.0, 6.0), 0.02, field.grid.voxel_size)[0] * 0.02 + 0.01
    for maps, miss in ((strict, disc < -0.02), (fast, disc < 0.25 - (0.5 + halo) ** 2)):
        for k in ("rgb", "feature", "opacity", "depth", "surface_depth", "u_rgb"):
            assert np.all(maps[k][miss] == 0), k
    core = disc > 0.03
    # the cache's trilinear interpolation of a curved SDF is off by ~h^2 / (4 r) (5 mm here),
    # more along oblique rays; the heavy samples (depth below) use the exact field
    np.testing.assert_allclose(fast["surface_depth"][core], t.numpy()[core], atol=0.02)
    assert np.all(fast["opacity"][core] > 0.99)
    ref = _reference(0.02).render(field, cam)
    assert np.abs(fast["rgb"][core] - ref["rgb"][core]).max() < 0.01
    assert np.abs(fast["depth"][core] - ref["depth"][core]).max() < 5e-3
    # the halo beyond 5 beta (a few % opacity) is in the free space of n_free > 0
    full = render_surface_guided(field, cam, beta=0.02, near=0.05, far=4.0)
    for k, tol in (("rgb", 3e-3), ("opacity", 2e-3), ("feature", 3e-3)):
        assert np.abs(full[k] - ref[k]).mean() < tol, (k, np.abs(full[k] - ref[k]).mean())
        assert np.abs(full[k] - ref[k]).mean() < np.abs(fast[k] - ref[k]).mean(), k


def test_composite_then_decode_equals_per_sample_for_affine_heads() -> None:
    field = AnalyticField("plane", affine=True).split()
    cam = _camera(16, 12)
    a = render_surface_guided(field, cam, beta=0.05, mode="per_sample", chunk=50)
    b = render_surface_guided(field, cam, beta=0.05, mode="composite_then_decode")
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=2e-5, err_msg=k)


def test_variance_logvar_mode_and_bad_input() -> None:
    from uniffield.errors import ConfigError, InputError

    field = AnalyticField("plane").split()
    cam = _camera(8, 6)
    r = _reference(0.03)
    r.logvar_mode = "variance"
    ref = r.render(field, cam)
    for mode in ("per_sample", "composite_then_decode"):
        fast = render_surface_guided(field, cam, renderer=r, mode=mode)
        assert np.abs(fast["u_rgb"] - ref["u_rgb"]).max() < 5e-3
    with pytest.raises(ConfigError):
        render_surface_guided(field, cam, beta=0.03, mode="nope")
    with pytest.raises(ConfigError):
        render_surface_guided(field, cam, beta=0.03, n_samples=1)
    with pytest.raises(InputError):
        render_surface_guided(field, cam)  # neither beta nor renderer


# ------------------------------------------------------------------------------ the model split


def _tiny_model(prior: bool, feature_dim: int = 5):
    from uniffield.model import UniFFieldModel
    from uniffield.networks.heads import FieldHeads

    class Stub(torch.nn.Module):
        def __init__(self, c: int) -> None:
            super().__init__()
            self.out_channels = c

    model = UniFFieldModel(
        Stub(4),
        lambda c: Stub(6),
        lambda c, d, residual=False: FieldHeads(c, d, hidden=16, residual=residual),
        VolSDFRenderer(),
        feature_dim=feature_dim,
        guidance_prior=prior,
    )
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.heads.parameters():  # the residual heads start at zero: perturb them
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    return model.eval()


def _old_field(model, v_psi, grid):
    """``UniFFieldModel.field`` as it was before the split (the reference of the split)."""
    from uniffield.model import prior_logits
    from uniffield.networks.sampling import sample_volume

    lower = torch.as_tensor(grid.lower, dtype=v_psi.dtype)
    n_prior, h = model.prior_channels, model.head_channels  # then the fusion weight (no gate)

    def fn(points):
        idx = (points.to(v_psi.dtype) - lower) / grid.voxel_size - 0.5
        s = sample_volume(v_psi, idx[None])
        z = s.values[0]
        prior = prior_logits(z[:, h - n_prior : h]) if n_prior else None
        out = {k: v for k, v in model.heads(z[:, :h], prior).items() if v is not None}
        inside = s.valid[0][:, None]
        out["tsdf"] = torch.where(inside, out["tsdf"], torch.ones_like(out["tsdf"]))
        return out

    return fn


@pytest.mark.parametrize("prior", [False, True])
def test_field_is_features_then_decode_exactly(prior: bool) -> None:
    model = _tiny_model(prior)
    grid = VoxelGrid((-0.4, -0.3, 0.1), 0.1, (8, 6, 5))
    g = torch.Generator().manual_seed(1)
    v_psi = torch.randn(1, model.field_channels, *grid.dims, generator=g)
    if prior:  # [tsdf, r, g, b] in range, then the fusion weight
        h = model.head_channels
        v_psi[:, h - 4] = v_psi[:, h - 4].tanh()
        v_psi[:, h - 3 : h] = v_psi[:, h - 3 : h].sigmoid()
        v_psi[:, h:] = v_psi[:, h:].abs() * 3
    pts = torch.from_numpy(
        grid.lower
        + np.random.default_rng(0).uniform(-0.1, 1.1, (500, 3)) * (grid.upper - grid.lower)
    ).float()
    with torch.no_grad():
        new = model.field(v_psi, grid)(pts)
        old = _old_field(model, v_psi, grid)(pts)
        z, inside = model.field_features(v_psi, grid)(pts)
        split = model.decode(z, inside)
        tsdf = model.decode_tsdf(z, inside)
    assert set(new) == set(old) == set(split)
    assert (~inside).sum() > 50 and inside.sum() > 50
    for k in old:
        assert torch.equal(new[k], old[k]) and torch.equal(split[k], old[k]), k
    assert torch.equal(tsdf, old["tsdf"]) and torch.all(tsdf[~inside] == 1)
    assert z.shape == (500, model.field_channels) and torch.all(z[~inside] == 0)


@pytest.mark.parametrize("prior", [False, True])
def test_decode_tsdf_volume_full_and_banded(prior: bool) -> None:
    model = _tiny_model(prior, feature_dim=0)
    grid = VoxelGrid((-0.4, -0.3, 0.1), 0.1, (8, 6, 5))
    v_psi = torch.randn(
        1, model.field_channels, *grid.dims, generator=torch.Generator().manual_seed(2)
    )
    if prior:
        h = model.head_channels
        v_psi[:, h - 4] = v_psi[:, h - 4].tanh()
        v_psi[:, h:] = v_psi[:, h:].abs() * 3
    with torch.no_grad():
        full = decode_tsdf_volume(model, v_psi, grid, chunk=37)
        centres = torch.from_numpy(grid.voxel_centers().reshape(-1, 3)).float()
        want = model.field(v_psi, grid)(centres)["tsdf"].reshape(grid.dims)
    torch.testing.assert_close(full, want, atol=1e-6, rtol=0)
    band = np.zeros(grid.dims, bool)
    band[2:5, 1:4, :] = True
    part = decode_tsdf_volume(model, v_psi, grid, band=band, chunk=7)
    torch.testing.assert_close(part[band], full[band], atol=1e-6, rtol=0)
    fill = v_psi[0, model.head_channels - 4] if prior else torch.ones(grid.dims)
    assert torch.equal(part[~torch.from_numpy(band)], fill[~torch.from_numpy(band)])


# ------------------------------------------------------------------------- narrow-band meshes


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(np.round(a, 4).T[::-1])]


def _assert_same_mesh(a, b) -> None:
    assert len(a.faces) == len(b.faces) > 100 and len(a.vertices) == len(b.vertices)
    np.testing.assert_allclose(_sorted_rows(a.vertices), _sorted_rows(b.vertices), atol=1e-5)
    fa = _sorted_rows(np.sort(a.vertices[a.faces].reshape(len(a.faces), -1), axis=1))
    fb = _sorted_rows(np.sort(b.vertices[b.faces].reshape(len(b.faces), -1), axis=1))
    np.testing.assert_allclose(fa, fb, atol=1e-5)


def test_narrow_band_mesh_equals_full_grid_mesh() -> None:
    shape = AnalyticField("sphere")
    fn = lambda p: shape.decode_tsdf(*shape.features(p))  # noqa: E731
    full = tsdf_volume(shape.features, shape.decode_tsdf, GRID).numpy()
    want = extract_mesh(full, np.ones(GRID.dims, np.float32), GRID)
    band = tsdf_band(full, level=1.0, dilation=1)
    assert band.mean() < 0.5  # a narrow band
    _assert_same_mesh(narrow_band_mesh(fn, GRID, band, chunk=999), want)
    coarse = coarse_tsdf_band(fn, GRID, stride=2)
    assert coarse.mean() < 0.6 and np.all(coarse[band & (np.abs(full) < 0.9)])
    _assert_same_mesh(narrow_band_mesh(fn, GRID, coarse), want)
    # a band that misses part of the surface loses those faces only, and makes no false ones
    half = band.copy()
    half[: GRID.dims[0] // 2 + 2] = False
    cut = narrow_band_mesh(fn, GRID, half)
    assert 0 < len(cut.faces) < len(want.faces)
    sdf = shape.sdf(torch.from_numpy(cut.vertices)).numpy()
    assert np.abs(sdf).max() < 0.01
    # observed mask and colours
    obs = np.ones(GRID.dims, bool)
    colored = narrow_band_mesh(
        fn, GRID, band, observed_mask=obs, color_fn=lambda p: shape.decode(p)["rgb"]
    )
    _assert_same_mesh(colored, want)
    np.testing.assert_allclose(
        colored.vertex_colors,
        shape.decode(torch.from_numpy(colored.vertices))["rgb"].numpy(),
        atol=1e-6,
    )
    scalar = narrow_band_mesh(fn, GRID, band, color_fn=lambda p: p[:, 2])
    assert scalar.vertex_colors.shape == (len(scalar.vertices), 3)
    assert scalar.vertex_colors.min() >= 0 and scalar.vertex_colors.max() <= 1


# -------------------------------------------------------------------- the shipped checkpoint


@pytest.mark.skipif(not CKPT.exists(), reason=f"no shipped checkpoint at {CKPT}")
def test_shipped_checkpoint_fast_render_meets_the_goals(scene) -> None:
    """The issue's goals on a held-out view: PSNR within 0.5 dB of the full renderer's, feature
    cosine distance to the teacher within 0.01; and the narrow-band mesh equals the full one."""
    from uniffield import plugins
    from uniffield.eval.images import psnr
    from uniffield.training.checkpoint import load_module
    from uniffield.training.data import frames_tensors, scene_grid

    torch.manual_seed(0)
    module = load_module(CKPT)
    model = module.model.eval()
    refs = [scene.get_frame(i) for i in range(0, len(scene), 2)]
    target = scene.get_frame(3)
    grid = scene_grid(scene, 0.08, model.refiner.multiple_of)
    t = frames_tensors(refs)
    with torch.no_grad():
        v_psi = model(t["rgb"], t["depth"], t["K"], t["pose"], grid)
        field = SplitField.from_model(model, v_psi, grid)
    cam = target.camera.scaled(80, 60)
    full = model.renderer.render(field, cam)
    gt = (
        torch.nn.functional.avg_pool2d(
            torch.from_numpy(target.rgb.astype(np.float32) / 255).permute(2, 0, 1)[None], 2
        )[0]
        .permute(1, 2, 0)
        .numpy()
    )
    teacher = plugins.registries().build("teacher", module.config["teacher"])
    teacher.set_class_names(scene.class_names())
    feat = torch.as_tensor(teacher.upsample(teacher.features(target), target.rgb.shape[:2]))
    feat = torch.nn.functional.avg_pool2d(feat[None], 2)[0]
    valid = feat.norm(dim=0) > 1e-6

    def cos_dist(maps) -> float:
        pred = torch.from_numpy(maps["feature"]).permute(2, 0, 1)
        return float((1 - torch.nn.functional.cosine_similarity(pred, feat, dim=0))[valid].mean())

    ps_full, cd_full = psnr(np.clip(full["rgb"], 0, 1), gt), cos_dist(full)
    for mode in ("per_sample", "composite_then_decode"):
        fast = render_surface_guided(field, cam, renderer=model.renderer, mode=mode)
        ps, cd = psnr(np.clip(fast["rgb"], 0, 1), gt), cos_dist(fast)
        assert abs(ps - ps_full) <= 0.5, (mode, ps, ps_full)
        assert abs(cd - cd_full) <= 0.01, (mode, cd, cd_full)
        assert psnr(np.clip(fast["rgb"], 0, 1), np.clip(full["rgb"], 0, 1)) > 25, mode
        assert np.abs(fast["opacity"] - full["opacity"]).mean() < 0.02, mode
        assert np.median(np.abs(fast["depth"] - full["depth"])) < 0.05, mode

    # narrow-band mesh: the sign changes of the decoded TSDF (dilated by a voxel) are a band by
    # construction; the TSDF head on a coarse lattice (the cheap choice) is safe at level 1,
    # but that is not narrow for these fields (they are far from saturated: |tsdf| < 1 almost
    # everywhere)
    fn = lambda p: model.decode_tsdf(*model.field_features(v_psi, grid)(p))  # noqa: E731
    dense = field.tsdf_volume.numpy()
    want = extract_mesh(dense, np.ones(grid.dims, np.float32), grid)
    exact = tsdf_band(dense, level=0.0, dilation=1)
    assert exact.mean() < 0.5
    _assert_same_mesh(narrow_band_mesh(fn, grid, exact, chunk=20000), want)
    _assert_same_mesh(narrow_band_mesh(fn, grid, coarse_tsdf_band(fn, grid, stride=2)), want)


# ------------------------------------------------------------------ surfaces seen from the front


class SlabField(AnalyticField):
    """A slab ``1.4 < z < 1.6`` (negative inside) across the whole grid."""

    def sdf(self, z: torch.Tensor) -> torch.Tensor:
        return torch.maximum(1.4 - z[:, 2:3], z[:, 2:3] - 1.6)


def _slab_observed() -> torch.Tensor:
    """The voxels observed: everything where ``x > 0``; where ``x < 0`` only the slab and what
    lies behind it (the free space in front of that half was never measured: its band is the
    back of a surface seen from elsewhere)."""
    c = torch.as_tensor(GRID.voxel_centers()).reshape(*GRID.dims, 3)
    return (c[..., 0] > 0) | (c[..., 2] > 1.4)


@pytest.mark.parametrize("fast", [True, False])
def test_only_surfaces_reached_through_observed_space_are_drawn(fast: bool) -> None:
    """The renders follow the mesh's rule (no face spans an unobserved voxel, Open3D's ray
    casting): where the slab's negative band is entered from unobserved space no surface is
    drawn; where observed free space lies in front of it the surface is where it is. Without
    the observed mask the +1 fill in front of the band draws it as a wall everywhere."""
    from types import SimpleNamespace

    from uniffield.field.feature_field import trilinear_mask

    field = SlabField()
    observed = _slab_observed()
    vol = tsdf_volume(field.features, field.decode_tsdf, GRID)
    vol = torch.where(observed, vol, torch.ones_like(vol))
    cam = Camera(Camera.from_fov(32, 24, 30.0), 32, 24, np.eye(4))
    x_at_slab = (np.arange(32) + 0.5 - 16.0) / 30.0 * 1.4  # metres, the rays' x at z = 1.4
    left, right = x_at_slab < -0.25, x_at_slab > 0.25
    mesh = extract_mesh(vol, observed.float(), GRID)
    # the mesh: the front face on the right half only (the back face at z = 1.6 everywhere)
    front = mesh.vertices[:, 2] < 1.5
    assert front.any() and mesh.vertices[front, 0].min() > -0.1

    def render(mask: torch.Tensor | None) -> dict:
        if fast:
            split = SplitField(
                field.features, field.decode, field.decode_tsdf, vol, GRID, TRUNC, observed=mask
            )
            return render_surface_guided(split, cam, beta=0.02, far=4.0, surface_depth=True)
        lower = torch.as_tensor(GRID.lower, dtype=torch.float32)
        dims = torch.tensor(GRID.dims)

        def lookup(ijk: torch.Tensor) -> torch.Tensor:
            inside = ((ijk >= 0) & (ijk < dims)).all(dim=-1)
            c = torch.minimum(ijk.clamp(min=0), dims - 1)
            return observed[c[:, 0], c[:, 1], c[:, 2]] & inside

        def field_fn(p: torch.Tensor) -> dict:
            coords = (p - lower) / GRID.voxel_size - 0.5
            m = trilinear_mask(lookup, coords)
            tsdf = field.decode_tsdf(*field.features(p))
            out = {"tsdf": torch.where(m[:, None] > 0.5, tsdf, 1.0)}
            if mask is not None:
                out["observed"] = m[:, None]
            return out

        ref = VolSDFRenderer(
            beta_init=0.02, learn_beta=False, n_stratified=512, n_surface=0, near=0.05, far=4.0
        )
        return ref.render(SimpleNamespace(field_fn=field_fn, truncation=TRUNC), cam)

    seen = render(observed)
    opacity, depth = seen["opacity"], seen["depth"]
    assert (opacity[:, right] > 0.95).all()
    assert np.abs(depth[:, right] - 1.4).max() < 0.05  # z-depth of the front face
    assert (opacity[:, left] < 0.05).all()
    if fast:
        assert (seen["surface_depth"][:, left] == 0).all()
    # without the mask the band's unobserved front draws a wall in front of the slab
    blind = render(None)
    assert (blind["opacity"][:, left] > 0.95).all()
    assert np.abs(blind["depth"][:, left] - 1.4).max() < 0.15


def test_seen_front_tsdf_rule() -> None:
    from uniffield.rendering.volsdf import observed_interpolation, seen_front_tsdf

    tsdf = torch.tensor(
        [
            [1.0, 0.5, -0.5, 0.5, 0.2, -0.2],  # an unobserved entry, its ramp out, a crossing
            [1.0, 0.5, -0.5, -1.0, -1.0, -1.0],  # a valid first crossing
            [-0.5, -0.5, 0.5, 0.6, 0.3, 0.4],  # starts inside, its ramp out, no crossing
        ]
    )
    obs = torch.tensor(
        [
            [0.0, 0.3, 1.0, 1.0, 1.0, 1.0],
            [1.0, 1.0, 1.0, 1.0, 0.0, 0.0],
            [1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
        ]
    )
    got = seen_front_tsdf(tsdf, obs)
    want = torch.tensor(
        [
            [1.0, 1.0, 1.0, 1.0, 0.2, -0.2],
            [1.0, 0.5, -0.5, -1.0, 1.0, 1.0],  # not observed: +1
            [1.0, 1.0, 1.0, 1.0, 0.3, 0.4],
        ]
    )
    torch.testing.assert_close(got, want)
    # the observed voxels' own interpolation: the +1 fill's share taken out
    filled = torch.tensor([[0.8 * -0.4 + 0.2 * 1.0, 1.0, 0.5 * 0.2 + 0.5]])
    obs = torch.tensor([[0.8, 0.0, 0.5]])
    want = torch.tensor([[-0.4, 1.0, 1.0]])
    torch.testing.assert_close(observed_interpolation(filled, obs), want)
    with pytest.raises(Exception, match="seen_front_tsdf"):
        seen_front_tsdf(tsdf, obs[:, :3])
