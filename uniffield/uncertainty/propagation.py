"""Rendered uncertainties with the surface's position error propagated: u_depth, u_rgb_total.

The field predicts per-point log-variances of its outputs (the heteroscedastic heads). A pixel of a
rendered view, though, is wrong for a reason the per-point variances do not see: the surface the
ray hits is not exactly where the field puts it, and an error ``dx`` in the position of the hit
changes the rendered depth by ``dx / slope`` and the rendered colour by ``grad(c) . dx``. On real
scans this is most of the error: held-out colour errors sit on texture edges, depth errors at
grazing angles, silhouettes and far surfaces (``docs/uncertainty.md`` has the measurements).

At the surface point ``p`` a ray of direction ``d`` (unit) hits, with ``z`` its z-depth in the
camera, first-order propagation gives:

- the signed distance's variance: ``sigma_sdf^2 = sigma_noise(z)^2 + (curvature_scale kappa
  voxel^2 / 8)^2 + tsdf_scale T^2 exp(tsdf_logvar)``: the depth sensor's noise at that depth
  (:class:`DepthNoise`; the target of a held-out view is a sensor's depth, so its noise is part
  of what the render cannot know), the discretisation error of a surface of curvature ``kappa``
  (the sagitta of its arc over one voxel, ``kappa`` the sum of the TSDF's absolute second
  derivatives: corners, edges and thin objects, which a grid of that voxel size cannot place
  exactly) and the network's TSDF variance (``T`` the truncation, metres)
  weighted by a calibration factor;
- the ray-depth variance: ``var_t = sigma_sdf^2 / s^2`` with ``s = max(|T grad(tsdf) . d|,
  min_slope)`` the slope of the signed distance along the ray (1 for a ray along the normal, 0 at a
  grazing ray or a silhouette); ``u_depth = log(var_t * (d . forward)^2)``, the z-depth's
  log-variance, metres squared;
- the view's error: the rendered camera is itself uncertain (a real frame's pose, its depth's
  registration to its colour) by about ``view_error_deg``; at a depth discontinuity a slightly
  different camera sees the other surface, so the largest depth jump between neighbouring pixels
  within that angle adds ``(jump / 2)^2`` to the z-depth's variance (:func:`view_depth_variance`,
  image space: it is a property of the view, not of a point);
- the colour variance: ``rgb_scale * exp(rgb_logvar) + |grad c|^2 / 3 * var_x`` with ``var_x =
  (position_voxels * voxel)^2 + min(var_t, T^2)``: the surface is uncertain sideways by the
  voxel size (the field cannot place a texture edge more finely) and along the ray by ``var_t``
  (at most the truncation band); ``u_rgb_total`` is its log.

The gradients are central differences of the decoded field at ``p +- voxel / 2`` along the axes
(seven decodes per pixel of the TSDF and colour heads, not the feature head).

:func:`propagated_maps` is what :meth:`uniffield.field.FeatureField.render` calls for the layers
``u_depth`` and ``u_rgb_total``; it needs only a function of world points and the rendered depth,
so any field can use it. :func:`propagate` gives the point terms alone (no view term).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.types import Camera

#: Layers :func:`propagated_maps` makes.
PROPAGATED_LAYERS = ("u_depth", "u_rgb_total")
#: The maps' value at pixels without a surface (no estimate).
NO_SURFACE = float("nan")


#: Largest ``view_error_deg`` (degrees): beyond it the view term's window is most of the image.
MAX_VIEW_ERROR_DEG = 10.0


def _number(value: Any, key: str, lo: float = 0.0, hi: float = math.inf, lo_open: bool = False):
    """``value`` as a float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``), else an
    :class:`~uniffield.errors.InputError` naming ``key``."""
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    v = float(value) if ok else math.nan
    if not (np.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
        if hi == math.inf:
            rng = f"{'>' if lo_open else '>='} {lo:g}"
        else:
            rng = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise InputError(f"{key} must be a number {rng}, got {value!r}")
    return v


@dataclass(frozen=True)
class DepthNoise:
    """Standard deviation of a depth sensor's error at depth ``z`` (metres):
    ``sigma(z) = a + b * max(z - z0, 0)^2``.

    The default is Nguyen, Izadi and Lovell (3DIMPVT 2012)'s axial noise model of the Kinect v1
    (``0.0012 + 0.0019 (z - 0.4)^2``), the sensor of 7-Scenes and TUM RGB-D, and the axial noise
    the synthetic scenes' sensor model draws (``dataset.sensor=kinect``,
    :class:`uniffield.data.synthetic.sensor.KinectSensor` ``sigma0`` / ``sigma2``); ``a = b = 0`` is
    a noise-free sensor."""

    a: float = 0.0012
    b: float = 0.0019
    z0: float = 0.4

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(
                self, f.name, _number(getattr(self, f.name), f"depth_noise.{f.name}")
            )

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """``sigma(z)`` of ``(N,)`` depths, metres."""
        return self.a + self.b * np.clip(np.asarray(z, np.float64) - self.z0, 0.0, None) ** 2


@dataclass(frozen=True)
class Propagation:
    """Settings of :func:`propagated_maps` (``docs/uncertainty.md``; fuse's
    ``model.uncertainty``, render's ``uncertainty``).

    Args:
        depth_noise: the depth sensor's noise model.
        tsdf_scale: weight of the network's TSDF variance in ``sigma_sdf^2``.
        rgb_scale: weight of the network's colour variance in the colour variance.
        position_voxels: sideways position error of the surface, voxels.
        min_slope: floor of the signed distance's slope along the ray (bounds ``var_t``), in
            ``(0, 1]``.
        curvature_scale: weight of the discretisation error ``kappa voxel^2 / 8``, ``kappa`` the
            sum of the TSDF's absolute second derivatives along the axes (the sagitta of an arc
            of curvature ``kappa`` over one voxel: a cylinder's; twice a sphere's, whose
            ``kappa`` is ``2 / R``).
        view_error_deg: the angle by which the rendered camera may be off (its pose error, the
            registration of a real frame's depth to its colour), degrees, at most
            :data:`MAX_VIEW_ERROR_DEG`; the largest depth jump between neighbouring pixels
            within that angle adds ``(jump / 2)^2`` to the depth's variance
            (:func:`view_depth_variance`; 0: left out).
    """

    depth_noise: DepthNoise = field(default_factory=DepthNoise)
    tsdf_scale: float = 0.0
    rgb_scale: float = 0.0
    position_voxels: float = 1.0
    min_slope: float = 0.02
    curvature_scale: float = 1.0
    view_error_deg: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.depth_noise, DepthNoise):
            raise InputError(f"depth_noise must be a DepthNoise, got {self.depth_noise!r}")
        bounds = {"min_slope": (0.0, 1.0, True), "view_error_deg": (0.0, MAX_VIEW_ERROR_DEG, False)}
        for f in fields(self):
            if f.name != "depth_noise":
                lo, hi, lo_open = bounds.get(f.name, (0.0, math.inf, False))
                v = _number(getattr(self, f.name), f.name, lo, hi, lo_open)
                object.__setattr__(self, f.name, v)

    @classmethod
    def from_config(
        cls, cfg: Mapping[str, Any] | None, prefix: str = "model.uncertainty"
    ) -> Propagation:
        """From a config mapping (fuse's ``model.uncertainty``, render's ``uncertainty``: name it
        in ``prefix``); missing keys and keys set to ``null`` take the defaults, unknown ones
        are an error. ``depth_noise`` is ``[a, b, z0]`` or ``{a:, b:, z0:}``.

        Raises:
            ConfigError: naming the key and what is wrong with it.
        """
        from uniffield.errors import ConfigError

        if cfg is None:
            return cls()
        if not isinstance(cfg, Mapping):
            raise ConfigError(f"{prefix} must be a mapping of settings, got {cfg!r}")
        cfg = {k: v for k, v in dict(cfg).items() if v is not None}
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(cfg) - set(known))
        if unknown:
            raise ConfigError(f"{prefix}: unknown key(s) {unknown}; known: {known}")
        try:
            noise = cfg.pop("depth_noise", None)
            if noise is None:
                dn = DepthNoise()
            elif isinstance(noise, Mapping):
                bad = sorted(set(noise) - {"a", "b", "z0"})
                if bad:
                    raise InputError(f"depth_noise: unknown key(s) {bad}; known: a, b, z0")
                dn = DepthNoise(**dict(noise))
            elif isinstance(noise, str) or not hasattr(noise, "__len__") or len(noise) != 3:
                raise InputError(
                    "depth_noise must be [a, b, z0] (sigma(z) = a + b max(z - z0, 0)^2 metres) "
                    f"or {{a: .., b: .., z0: ..}}, got {noise!r}"
                )
            else:
                dn = DepthNoise(*list(noise))
            return cls(depth_noise=dn, **cfg)
        except InputError as e:
            raise ConfigError(f"{prefix}.{e}") from None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def surface_points(
    depth: np.ndarray, hit: np.ndarray, camera: Camera
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World points of the pixels with a surface (``hit``), their unit ray directions, their
    z-depths and the cosine of each ray with the camera's forward axis.

    Args:
        depth: ``(H, W)`` rendered z-depth, metres.
        hit: ``(H, W)`` bool, the pixels with a surface.
        camera: the camera.
    """
    h, w = camera.height, camera.width
    if depth.shape != (h, w) or hit.shape != (h, w):
        raise InputError(
            f"surface_points: depth {depth.shape} and hit {hit.shape} must be the camera's {(h, w)}"
        )
    v, u = np.nonzero(hit)
    z = depth[v, u].astype(np.float64)
    x = (u - camera.cx) / camera.fx  # pixel centres at integer coordinates, as every ray here
    y = (v - camera.cy) / camera.fy
    dirs_cam = np.stack([x, y, np.ones_like(x)], axis=-1)
    norm = np.linalg.norm(dirs_cam, axis=-1, keepdims=True)
    rot, origin = camera.pose[:3, :3], camera.pose[:3, 3]
    points = (dirs_cam * z[:, None]) @ rot.T + origin
    dirs = (dirs_cam / norm) @ rot.T
    forward = 1.0 / norm[:, 0]
    return points, dirs, z, forward


@torch.no_grad()
def propagation_terms(
    fn: Callable[[Tensor], dict[str, Tensor]],
    points: np.ndarray,
    dirs: np.ndarray,
    *,
    voxel_size: float,
    truncation: float,
    device: torch.device | str = "cpu",
    chunk: int = 1 << 16,
) -> dict[str, np.ndarray]:
    """What :func:`combine` needs at surface points, from the field alone (no settings):

    - ``slope``: ``|T grad(tsdf) . d|``, the signed distance's slope along the ray;
    - ``curvature``: ``T sum_a |d^2 tsdf / d a^2|``, the sum of the absolute second derivatives
      of the signed distance along the axes, 1/m (0 on a plane, ``2 / R`` on a sphere of
      radius ``R`` seen along an axis);
    - ``tsdf_var``: ``T^2 exp(tsdf_logvar)``, the network's signed-distance variance, m^2;
    - ``grad_rgb2``: ``|grad c|^2 / 3``, the colour gradient's squared norm per channel, 1/m^2
      (``nan`` without ``rgb`` in ``fn``'s outputs);
    - ``rgb_var``: ``exp(rgb_logvar)`` averaged over the channels (``nan`` without it).

    Args:
        fn: the field: ``(P, 3)`` world points to at least ``tsdf``, ``tsdf_logvar`` ``(P, 1)``
            and, for the colour terms, ``rgb`` ``(P, 3)``, ``rgb_logvar`` ``(P, 1 or 3)``.
        points, dirs: ``(N, 3)`` surface points and unit ray directions (:func:`surface_points`).
        voxel_size, truncation: of the field, metres; the gradients are central differences
            at ``+- voxel_size / 2``.
    """
    n = len(points)
    names = ("slope", "curvature", "tsdf_var", "grad_rgb2", "rgb_var")
    out = {k: np.full(n, np.nan, np.float32) for k in names}
    h = 0.5 * float(voxel_size)
    offsets = torch.zeros((7, 3), dtype=torch.float32, device=device)
    for a in range(3):
        offsets[1 + 2 * a, a] = h
        offsets[2 + 2 * a, a] = -h
    for s in range(0, n, chunk):
        p = torch.as_tensor(points[s : s + chunk], dtype=torch.float32, device=device)
        m = p.shape[0]
        q = fn((p[None] + offsets[:, None]).reshape(-1, 3))
        tsdf = q["tsdf"].float().reshape(7, m)
        grad = torch.stack([(tsdf[1 + 2 * a] - tsdf[2 + 2 * a]) / (2 * h) for a in range(3)], -1)
        d = torch.as_tensor(dirs[s : s + chunk], dtype=torch.float32, device=device)
        out["slope"][s : s + m] = (truncation * (grad * d).sum(-1)).abs().cpu().numpy()
        second = torch.stack(
            [(tsdf[1 + 2 * a] - 2 * tsdf[0] + tsdf[2 + 2 * a]).abs() for a in range(3)]
        ).sum(0)
        out["curvature"][s : s + m] = (truncation * second / h**2).cpu().numpy()
        lv = q["tsdf_logvar"].float().reshape(7, m)[0]
        out["tsdf_var"][s : s + m] = (truncation**2 * torch.exp(lv)).cpu().numpy()
        if "rgb" in q:
            rgb = q["rgb"].float().reshape(7, m, -1)
            g2 = torch.stack(
                [((rgb[1 + 2 * a] - rgb[2 + 2 * a]) / (2 * h)) ** 2 for a in range(3)]
            ).sum(0)
            out["grad_rgb2"][s : s + m] = g2.mean(-1).cpu().numpy()
            if "rgb_logvar" in q:
                rlv = q["rgb_logvar"].float().reshape(7, m, -1)[0]
                out["rgb_var"][s : s + m] = torch.exp(rlv).mean(-1).cpu().numpy()
    return out


def combine(
    terms: Mapping[str, np.ndarray],
    *,
    voxel_size: float,
    truncation: float,
    settings: Propagation,
) -> dict[str, np.ndarray]:
    """``u_depth`` and ``u_rgb_total`` (``(N,)`` float32 log-variances) from
    :func:`propagation_terms` at points of z-depth ``terms["z"]`` whose rays have cosine
    ``terms["forward"]`` with the camera axis (the module's formulas); ``terms["view_var"]``
    (:func:`view_depth_variance`), when given and ``settings.view_error_deg > 0``, is added to
    the z-depth's variance."""
    st = settings
    sigma = st.depth_noise.sigma(terms["z"])
    sagitta = st.curvature_scale * np.asarray(terms["curvature"], np.float64) * voxel_size**2 / 8
    sdf_var = sigma**2 + sagitta**2 + st.tsdf_scale * np.asarray(terms["tsdf_var"], np.float64)
    slope = np.maximum(np.asarray(terms["slope"], np.float64), st.min_slope)
    var_t = np.maximum(sdf_var, 1e-12) / slope**2
    var_z = var_t * np.asarray(terms["forward"], np.float64) ** 2
    if "view_var" in terms and st.view_error_deg > 0:
        var_z = var_z + np.asarray(terms["view_var"], np.float64)
    u_depth = np.log(var_z)
    var_x = (st.position_voxels * voxel_size) ** 2 + np.minimum(var_t, truncation**2)
    var_c = np.asarray(terms["grad_rgb2"], np.float64) * var_x
    if st.rgb_scale > 0:
        var_c = var_c + st.rgb_scale * np.asarray(terms["rgb_var"], np.float64)
    with np.errstate(invalid="ignore"):
        u_rgb = np.log(np.maximum(var_c, 1e-12))
    return {"u_depth": u_depth.astype(np.float32), "u_rgb_total": u_rgb.astype(np.float32)}


def propagate(
    fn: Callable[[Tensor], dict[str, Tensor]],
    points: np.ndarray,
    dirs: np.ndarray,
    z: np.ndarray,
    forward: np.ndarray,
    *,
    voxel_size: float,
    truncation: float,
    settings: Propagation,
    device: torch.device | str = "cpu",
    chunk: int = 1 << 16,
) -> dict[str, np.ndarray]:
    """``u_depth`` and ``u_rgb_total`` (``(N,)`` float32 log-variances) at surface points:
    :func:`combine` of :func:`propagation_terms` (``u_rgb_total`` is ``nan`` when ``fn`` has
    no colour)."""
    kw = dict(voxel_size=voxel_size, truncation=truncation)
    terms = propagation_terms(fn, points, dirs, device=device, chunk=chunk, **kw)
    terms["z"], terms["forward"] = np.asarray(z), np.asarray(forward)
    return combine(terms, settings=settings, **kw)


def view_depth_variance(
    depth: np.ndarray, hit: np.ndarray, camera: Camera, view_error_deg: float
) -> np.ndarray:
    """``(H, W)`` the rendered depth's variance under a camera error of ``view_error_deg``:
    ``(jump / 2)^2``, the largest depth difference between two neighbouring pixels with a
    surface (4-neighbours) within ``r = ceil(f tan(view_error))`` pixels (a square window, ``f``
    the larger focal length); 0 where ``hit`` is false or the error is 0. Large near a depth
    discontinuity, where a slightly different camera sees the other surface; on a smooth surface
    only its own per-pixel increment (the range of the depth over the window instead counted
    every slanted floor as an edge and ranked the kitchen's errors worse, 0.45 against 0.58)."""
    from scipy import ndimage

    out = np.zeros(hit.shape, np.float32)
    if view_error_deg <= 0 or not hit.any():
        return out
    f = max(camera.fx, camera.fy)
    r = int(np.ceil(f * np.tan(np.deg2rad(view_error_deg)) - 1e-9))
    if r < 1:
        return out
    d = np.asarray(depth, np.float32)
    jump = np.zeros(hit.shape, np.float32)
    for axis in (0, 1):
        both = np.logical_and(
            np.take(hit, range(1, hit.shape[axis]), axis),
            np.take(hit, range(hit.shape[axis] - 1), axis),
        )
        diff = np.where(both, np.abs(np.diff(d, axis=axis)), 0.0)
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        jump[tuple(lo)] = np.maximum(jump[tuple(lo)], diff)
        jump[tuple(hi)] = np.maximum(jump[tuple(hi)], diff)
    near = ndimage.maximum_filter(jump, size=2 * r + 1, mode="nearest")
    out[hit] = (near[hit] / 2) ** 2
    return out


def view_terms(
    fn: Callable[[Tensor], dict[str, Tensor]],
    depth: np.ndarray,
    hit: np.ndarray,
    camera: Camera,
    *,
    voxel_size: float,
    truncation: float,
    view_error_deg: float,
    select: np.ndarray | None = None,
    device: torch.device | str = "cpu",
) -> dict[str, np.ndarray]:
    """Everything :func:`combine` needs for the pixels ``select`` (default ``hit``; a subset of
    it) of a view whose surface lies at the z-depths ``depth`` where ``hit``: the
    :func:`propagation_terms` at their surface points, ``view_var``
    (:func:`view_depth_variance` over the whole ``hit`` image), ``z`` and ``forward``
    (:func:`surface_points`), each ``(N,)`` in the row-major order of ``select``."""
    hit = np.asarray(hit, bool)
    select = hit if select is None else np.asarray(select, bool)
    if (select & ~hit).any():
        raise InputError("view_terms: select must be a subset of hit (pixels with a surface)")
    pts, dirs, z, fw = surface_points(depth, select, camera)
    terms = propagation_terms(
        fn, pts, dirs, voxel_size=voxel_size, truncation=truncation, device=device
    )
    terms["view_var"] = view_depth_variance(depth, hit, camera, view_error_deg)[select]
    terms["z"], terms["forward"] = z, fw
    return terms


def maps_of(
    terms: Mapping[str, np.ndarray],
    select: np.ndarray,
    *,
    voxel_size: float,
    truncation: float,
    settings: Propagation,
) -> dict[str, np.ndarray]:
    """``(H, W)`` float32 maps of ``u_depth`` and ``u_rgb_total`` from :func:`view_terms` of the
    pixels ``select`` (:data:`NO_SURFACE`, NaN, elsewhere)."""
    vals = combine(terms, voxel_size=voxel_size, truncation=truncation, settings=settings)
    maps = {}
    for k, v in vals.items():
        img = np.full(select.shape, NO_SURFACE, np.float32)
        img[select] = v
        maps[k] = img
    return maps


def propagated_maps(
    fn: Callable[[Tensor], dict[str, Tensor]],
    depth: np.ndarray,
    hit: np.ndarray,
    camera: Camera,
    *,
    voxel_size: float,
    truncation: float,
    settings: Propagation,
    device: torch.device | str = "cpu",
) -> dict[str, np.ndarray]:
    """The rendered ``u_depth`` and ``u_rgb_total`` of a view of any field ``fn`` whose surface
    lies at the z-depths ``depth`` where ``hit``: ``(H, W)`` float32 maps, NaN where ``hit`` is
    false (:func:`view_terms`, :func:`maps_of`)."""
    kw = {"voxel_size": voxel_size, "truncation": truncation}
    terms = view_terms(
        fn, depth, hit, camera, view_error_deg=settings.view_error_deg, device=device, **kw
    )
    return maps_of(terms, np.asarray(hit, bool), settings=settings, **kw)
