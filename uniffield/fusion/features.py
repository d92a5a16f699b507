"""Feature back-projection (Atlas) with exact running mean / variance / count, as pure functions.

Every voxel centre in a camera's view is projected into a 2D feature map, the map is sampled
bilinearly there, and the sample is one observation of the voxel. Per voxel and channel the
library keeps the observation count ``n``, the mean and ``M2 = sum (x - mean)^2``; the variance is
``M2 / n`` (population variance, ``torch.var(unbiased=False)``). Together with the count it is the
uncertainty indicator volume ``V_u`` of ``DESIGN.md``.

Feature-map geometry
--------------------
Pixel ``(u, v)`` integer coordinates are pixel centres (``uniffield.geometry.projection``), so an
image of ``W x H`` pixels covers ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. A feature map of ``w x h``
covers the same image with stride ``s_x = W / w``, ``s_y = H / h``: its pixel ``j`` has its centre
at image coordinate ``(j + 0.5) * s_x - 0.5``. Conversely image point ``u`` is feature coordinate
``j = (u + 0.5) / s_x - 0.5``, which is the projection with the scaled intrinsics (see
:func:`scale_intrinsics`)::

    fx' = fx * w / W        cx' = (cx + 0.5) * w / W - 0.5
    fy' = fy * h / H        cy' = (cy + 0.5) * h / H - 0.5

(:meth:`uniffield.types.Camera.scaled` scales ``cx`` without the half-pixel terms, the pixel-corner
convention; it differs by ``0.5 * (1 - w / W)`` pixels.) ``grid_sample`` with
``align_corners=False`` takes ``x_n = (2 j + 1) / w - 1``, which is ``2 (u + 0.5) / W - 1`` in image
coordinates: the normalised coordinate does not depend on the stride, and the image is exactly
``[-1, 1]^2``. A point is inside when ``|x_n| <= 1`` and ``|y_n| <= 1``; in the outer half-pixel
ring the sample is the border value (``padding_mode="border"``).

Running statistics
------------------
:func:`welford_update` adds one observation per voxel (Welford), :func:`welford_merge` adds a
whole batch of observations given as its count, mean and ``M2`` (Chan et al.'s parallel
formula; Welford's update is its case ``n_b = 1``). The arithmetic and the volumes are float32.
``delta = x - mean`` is computed to full relative precision, but a float32 mean is rounded by up
to half an ulp of ``|mean|`` per update, which leaves a relative variance error of about
``ulp(|mean|) / std`` (``1e-4`` for a mean of ``1e4`` and a std of ``10``). A *compensated* mean
removes it: an extra volume ``mean_lo`` holds the rounding residual (an error-free
:func:`fast_two_sum`), so ``mean + mean_lo`` is the mean to about 48 bits and the statistics agree
with ``torch.var`` over the stacked observations to float32 precision for any offset. The naive
``E[x^2] - E[x]^2`` in float32 loses everything for such data.

Volumes are flat views: ``count`` ``(N,)`` (or ``(1, X, Y, Z)``), ``mean``, ``m2``, ``mean_lo``
``(C, N)`` (or ``(C, X, Y, Z)``), over the ``N = X * Y * Z`` voxels in C order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from uniffield.backends.base import VolumeBackend
from uniffield.errors import InputError
from uniffield.fusion.tsdf import affine_points, block_offsets, index_to_camera, linear_index
from uniffield.geometry.projection import as_tensor, nearest_pixel, project_points
from uniffield.networks.sampling import grid_sample_points
from uniffield.types import Camera, VoxelGrid, scale_intrinsics

#: Voxels processed at once by the fusion (bounds temporary memory: about
#: ``chunk * channels * 4`` bytes per temporary).
DEFAULT_CHUNK = 1 << 17


class VoxelProjection(NamedTuple):
    """Voxel centres projected into a feature map.

    Attributes:
        uv: ``(N, 2)`` normalised ``(x, y)`` coordinates for ``grid_sample``
            (``align_corners=False``), ``[-1, 1]`` inside the image.
        z: ``(N,)`` depth along the optical axis, metres.
        valid: ``(N,)`` bool: in front of the camera (``z > depth_min``), not beyond
            ``depth_max`` (when given) and inside the image.
    """

    uv: Tensor
    z: Tensor
    valid: Tensor


@dataclass(frozen=True)
class Moments:
    """Count, mean and sum of squared deviations of a set of observations.

    Attributes:
        count: ``(...)`` number of observations.
        mean: ``(..., C)`` mean (float64 when computed by :func:`batch_moments`).
        m2: ``(..., C)`` ``sum (x - mean)^2``.
        mean_lo: optional residual of a compensated mean (the mean is ``mean + mean_lo``).
    """

    count: Tensor
    mean: Tensor
    m2: Tensor
    mean_lo: Tensor | None = None


# ----------------------------------------------------------------------------- geometry
def feature_intrinsics(camera: Camera, feat_hw: tuple[int, int], device: torch.device) -> Tensor:
    """``(3, 3)`` float64 intrinsics of ``camera`` scaled to a ``(h, w)`` feature map."""
    k = torch.as_tensor(camera.intrinsics, dtype=torch.float64, device=device)
    h, w = feat_hw
    return scale_intrinsics(k, (camera.width, camera.height), (w, h))


def voxel_coords(index: Tensor, dims: tuple[int, int, int]) -> Tensor:
    """``(N, 3)`` int64 voxel coordinates of C-order linear indices ``(N,)``."""
    _, y, z = dims
    return torch.stack([index // (y * z), (index // z) % y, index % z], dim=-1)


def project_camera_points(
    points_cam: Tensor,
    intrinsics: Tensor,
    feat_hw: tuple[int, int],
    depth_min: float = 0.1,
    depth_max: float | None = None,
) -> VoxelProjection:
    """Project camera-frame points into a ``(h, w)`` feature map.

    Args:
        points_cam: ``(N, 3)`` float32 camera-frame points, metres.
        intrinsics: ``(3, 3)`` intrinsics of the feature map (:func:`feature_intrinsics`).
        feat_hw: ``(h, w)`` of the feature map.
        depth_min: points with ``z <= depth_min`` are invalid, metres.
        depth_max: points with ``z > depth_max`` are invalid, metres (``None``: no limit).

    Returns:
        The :class:`VoxelProjection`.
    """
    h, w = feat_hw
    uv, z = project_points(points_cam, intrinsics)
    scale = torch.tensor([2.0 / w, 2.0 / h], dtype=uv.dtype, device=uv.device)
    uvn = (uv + 0.5) * scale - 1.0
    valid = (z > depth_min) & (uvn.abs() <= 1.0).all(dim=-1)
    if depth_max is not None:
        valid &= z <= depth_max
    return VoxelProjection(uvn, z, valid)


def voxel_points_camera(
    grid: VoxelGrid, camera: Camera, index: Tensor, device: torch.device
) -> Tensor:
    """``(N, 3)`` float32 camera-frame centres of the voxels with linear indices ``(N,)``."""
    return coords_points_camera(grid, camera, voxel_coords(index, grid.dims), device)


def coords_points_camera(
    grid: VoxelGrid, camera: Camera, coords: Tensor, device: torch.device
) -> Tensor:
    """``(N, 3)`` float32 camera-frame centres of the voxels with integer coordinates
    ``(N, 3)`` (the same values :func:`voxel_points_camera` gives for their linear indices)."""
    w2c = torch.as_tensor(camera.world_to_camera, dtype=torch.float64, device=device)
    a, b = index_to_camera(grid, w2c)
    return affine_points(coords.float(), a.float(), b.float())


def project_voxels(
    grid: VoxelGrid,
    camera: Camera,
    feat_hw: tuple[int, int],
    index: Tensor | None = None,
    depth_min: float = 0.1,
    depth_max: float | None = None,
    device: str | torch.device = "cpu",
) -> VoxelProjection:
    """Project voxel centres into a feature map covering ``camera``'s image.

    Args:
        grid: the voxel grid.
        camera: the camera (its intrinsics are for its ``width x height`` image).
        feat_hw: ``(h, w)`` of the feature map; it covers the whole image (stride ``W / w``).
        index: optional ``(N,)`` int64 C-order linear voxel indices; all voxels when ``None``.
        depth_min: metres; see :func:`project_camera_points`.
        depth_max: metres or ``None``.
        device: torch device of the outputs.

    Returns:
        :class:`VoxelProjection` with ``N`` rows (``X * Y * Z`` when ``index`` is ``None``).

    >>> cam = Camera(Camera.from_fov(8, 6, 4.0), 8, 6)  # cx = 4, cy = 3
    >>> p = project_voxels(VoxelGrid((-0.5, -0.5, 1.0), 1.0, (1, 1, 1)), cam, (3, 4))
    >>> [round(x, 4) for x in p.uv[0].tolist()], p.valid.tolist()  # image point (4, 3)
    ([0.125, 0.1667], [True])
    """
    dev = torch.device(device)
    if index is None:
        index = torch.arange(grid.num_voxels, device=dev)
    pts = voxel_points_camera(grid, camera, index.to(dev), dev)
    k = feature_intrinsics(camera, feat_hw, dev).float()
    return project_camera_points(pts, k, feat_hw, depth_min, depth_max)


def sample_features(features: Tensor, uv: Tensor) -> Tensor:
    """Bilinear samples of a feature map at normalised coordinates.

    Args:
        features: ``(C, h, w)`` feature map.
        uv: ``(N, 2)`` normalised ``(x, y)`` from :func:`project_voxels`.

    Returns:
        ``(N, C)`` samples, ``grid_sample(..., align_corners=False, padding_mode="border")``.
    """
    return grid_sample_points(features[None], uv, "bilinear", "border", align_corners=False)


def frustum_planes(
    intrinsics: Tensor, feat_hw: tuple[int, int], depth_min: float, depth_max: float | None
) -> Tensor:
    """Half-spaces ``n . p + d >= 0`` (camera frame) bounding what a feature map sees.

    Args:
        intrinsics: ``(3, 3)`` float64 feature-map intrinsics.
        feat_hw: ``(h, w)`` of the feature map.
        depth_min: near plane, metres.
        depth_max: far plane, metres, or ``None`` for none.

    Returns:
        ``(P, 4)`` float64 rows ``(nx, ny, nz, d)``, ``P = 5`` or ``6``.
    """
    h, w = feat_hw
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    left, right = (-0.5 - cx) / fx, (w - 0.5 - cx) / fx  # x / z bounds
    top, bottom = (-0.5 - cy) / fy, (h - 0.5 - cy) / fy  # y / z bounds
    one, zero = torch.ones_like(fx), torch.zeros_like(fx)
    rows = [
        [one, zero, -left, zero],
        [-one, zero, right, zero],
        [zero, one, -top, zero],
        [zero, -one, bottom, zero],
        [zero, zero, one, zero - depth_min],
    ]
    if depth_max is not None:
        rows.append([zero, zero, -one, zero + depth_max])
    return torch.stack([torch.stack(r) for r in rows])


def visible_blocks(
    grid: VoxelGrid,
    camera: Camera,
    feat_hw: tuple[int, int],
    depth_min: float = 0.1,
    depth_max: float | None = None,
    block_size: int = 8,
    device: str | torch.device = "cpu",
    slack: float = 0.0,
) -> Tensor:
    """Blocks of the grid that may hold a voxel centre inside the camera's view frustum.

    Conservative: a ``block_size``:sup:`3` block is dropped only when the box spanned by its voxel
    centres lies entirely outside one frustum plane (:func:`frustum_planes`), tested in voxel-index
    space with the box's centre and half-extent.

    Args:
        grid, camera, feat_hw, depth_min, depth_max, device: see :func:`project_voxels`.
        block_size: block edge, voxels.
        slack: blocks up to this many voxels outside a plane are kept too (so that a per-voxel
            float32 test that accepts a voxel never finds it culled).

    Returns:
        ``(B, 3)`` int64 block coordinates (block ``(a, b, c)`` holds voxels
        ``[a * bs, (a + 1) * bs) x ...``, clipped to the grid), C order.
    """
    dev = torch.device(device)
    w2c = torch.as_tensor(camera.world_to_camera, dtype=torch.float64, device=dev)
    a, b = index_to_camera(grid, w2c)  # p_cam = A idx + b
    planes = frustum_planes(feature_intrinsics(camera, feat_hw, dev), feat_hw, depth_min, depth_max)
    n_idx = planes[:, :3] @ a  # [P, 3]: normal in index space
    d_idx = planes[:, :3] @ b + planes[:, 3]  # [P]
    nb = [math.ceil(s / block_size) for s in grid.dims]
    blocks = torch.stack(
        torch.meshgrid(*[torch.arange(n, device=dev) for n in nb], indexing="ij"), dim=-1
    ).reshape(-1, 3)
    lo = (blocks * block_size).double()
    hi = torch.minimum(lo + (block_size - 1), torch.tensor(grid.dims, device=dev) - 1.0)
    centre, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    reach = centre @ n_idx.T + half @ n_idx.abs().T + d_idx  # [B, P]: max over the box
    tol = 1e-9 + slack * grid.voxel_size * planes[:, :3].norm(dim=1)  # [P], the plane's units
    return blocks[(reach >= -tol).all(dim=1)]


def block_voxels(blocks: Tensor, block_size: int, dims: tuple[int, int, int]) -> Tensor:
    """``(M,)`` int64 C-order linear indices of the voxels of ``(B, 3)`` blocks, inside the grid."""
    local = block_offsets(block_size, blocks.device)
    coords = (blocks[:, None, :] * block_size + local[None]).reshape(-1, 3)
    inside = (coords < torch.tensor(dims, device=blocks.device)).all(dim=-1)
    return linear_index(coords[inside], dims)


def depth_mask(
    points_cam: Tensor,
    depth: Tensor,
    intrinsics: Tensor,
    image_size: tuple[int, int],
    tolerance: float,
) -> Tensor:
    """Voxels in front of the observed surface or at most ``tolerance`` behind it.

    Args:
        points_cam: ``(N, 3)`` camera-frame points, metres.
        depth: ``(H_d, W_d)`` depth along the optical axis, metres, registered to the camera's
            image (same pose and field of view, any resolution); 0 or non-finite = none.
        intrinsics: ``(3, 3)`` intrinsics of the camera's ``image_size`` image.
        image_size: ``(W, H)`` of the camera's image.
        tolerance: metres behind the surface still accepted.

    Returns:
        ``(N,)`` bool: the nearest depth pixel exists, holds a measurement, and
        ``z <= depth + tolerance``. Points without a measurement are rejected.
    """
    hd, wd = depth.shape
    k = scale_intrinsics(intrinsics, image_size, (wd, hd)).to(points_cam.dtype)
    uv, z = project_points(points_cam, k)
    ui, vi, inside = nearest_pixel(uv, wd, hd)
    d = depth[vi, ui]
    return inside & torch.isfinite(d) & (d > 0) & (z <= d + tolerance)


# ----------------------------------------------------------------------------- statistics
def variance(count: Tensor, m2: Tensor) -> Tensor:
    """Population variance ``m2 / count``, 0 where ``count`` is 0.

    Args:
        count: ``(1, ...)`` or ``(...)`` observation counts (broadcast against ``m2``).
        m2: ``(C, ...)`` sums of squared deviations.

    Returns:
        Tensor of ``m2``'s shape and dtype.
    """
    c = count.to(m2.dtype)
    return torch.where(
        c > 0, m2 / c.clamp(min=1), torch.zeros((), dtype=m2.dtype, device=m2.device)
    )


def two_sum(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """``(s, e)`` with ``s = fl(a + b)`` and ``s + e == a + b`` exactly, elementwise (Knuth)."""
    s = a + b
    bp = s - a
    e = (a - (s - bp)) + (b - bp)
    return s, e


def fast_two_sum(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """``(s, e)`` with ``s = fl(a + b)`` and ``e`` its rounding error, elementwise (Dekker).

    ``s + e == a + b`` exactly when ``|a| >= |b|`` (the mean and its small step); otherwise ``e``
    is off by at most half an ulp of ``|b|``, far below what the statistics need.
    """
    s = a + b
    e = b - (s - a)
    return s, e


def combine_moments(
    count_a: Tensor,
    mean_a: Tensor,
    m2_a: Tensor,
    count_b: Tensor,
    mean_b: Tensor,
    m2_b: Tensor | None,
    mean_a_lo: Tensor | None = None,
    mean_b_lo: Tensor | None = None,
) -> Moments:
    """Moments of the union of two disjoint sets of observations (Chan et al. 1979), pure.

    ``n = n_a + n_b``, ``delta = mean_b - mean_a``, ``mean = mean_a + delta * n_b / n``,
    ``M2 = M2_a + M2_b + delta^2 * n_a * n_b / n``; empty sets (``n = 0``) stay at 0. With
    ``n_b = 1`` and ``M2_b = 0`` this is Welford's update (``delta * (x - mean_new)`` equals
    ``delta^2 * n_a / n``). ``delta`` and the mean step are small numbers computed to full relative
    precision; with ``mean_a_lo`` the new mean is ``fast_two_sum(mean_a, mean_a_lo + step)``, kept
    as a ``(hi, lo)`` pair, so no rounding of the mean reaches ``M2``.

    Args:
        count_a, count_b: counts, shape broadcastable against the means (e.g. ``(1, K)``).
        mean_a, mean_b: means, e.g. ``(C, K)``.
        m2_a, m2_b: sums of squared deviations, shaped as the means (``m2_b`` ``None``: 0).
        mean_a_lo: optional residual of ``mean_a`` (compensated mean ``mean_a + mean_a_lo``).
        mean_b_lo: optional residual of ``mean_b``.

    Returns:
        :class:`Moments` in the broadcast shape; ``mean_lo`` is set when ``mean_a_lo`` is given.
    """
    n = count_a + count_b
    frac_b = torch.where(n > 0, count_b / n.clamp(min=1), torch.zeros_like(n))
    if mean_b_lo is not None:
        return _combine_pairs(count_a, mean_a, m2_a, m2_b, mean_a_lo, mean_b, mean_b_lo, n, frac_b)
    delta = mean_b - mean_a
    if mean_a_lo is not None:
        delta -= mean_a_lo
    step = delta * frac_b
    m2 = torch.addcmul(m2_a, delta, delta * (count_a * frac_b))
    if m2_b is not None:
        m2 += m2_b
    if mean_a_lo is None:
        return Moments(n, mean_a + step, m2)
    mean, lo = fast_two_sum(mean_a, mean_a_lo + step)
    return Moments(n, mean, m2, lo)


def _combine_pairs(
    count_a: Tensor,
    mean_a: Tensor,
    m2_a: Tensor,
    m2_b: Tensor | None,
    mean_a_lo: Tensor | None,
    mean_b: Tensor,
    mean_b_lo: Tensor,
    n: Tensor,
    frac_b: Tensor,
) -> Moments:
    """:func:`combine_moments` when ``mean_b`` is a ``(hi, lo)`` pair: the step of the mean is
    kept as a pair too, so merging into an empty set reproduces ``mean_b`` with its residual."""
    d_hi = mean_b - mean_a  # exact when the means are within a factor 2 (or mean_a is 0)
    d_lo = mean_b_lo if mean_a_lo is None else mean_b_lo - mean_a_lo
    delta = d_hi + d_lo
    m2 = torch.addcmul(m2_a, delta, delta * (count_a * frac_b))
    if m2_b is not None:
        m2 += m2_b
    s, e = two_sum(mean_a, d_hi * frac_b)
    e += d_lo * frac_b
    if mean_a_lo is not None:
        e += mean_a_lo
    if mean_a_lo is None:
        return Moments(n, s + e, m2)
    mean, lo = fast_two_sum(s, e)
    return Moments(n, mean, m2, lo)


def batch_moments(values: Tensor, valid: Tensor | None = None) -> Moments:
    """Two-pass float64 moments over the first axis of stacked observations.

    Args:
        values: ``(B, K, C)`` observations of ``K`` voxels in ``B`` frames.
        valid: optional ``(B, K)`` bool; ``False`` entries are not observations.

    Returns:
        :class:`Moments` with ``count`` ``(K,)`` float64, ``mean`` and ``m2`` ``(K, C)`` float64
        (``mean`` and ``m2`` 0 where ``count`` is 0).
    """
    x = values.double()
    if valid is None:
        valid = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)
    w = valid.to(torch.float64)[..., None]  # [B, K, 1]
    count = w.sum(dim=0)  # [K, 1]
    mean = (x * w).sum(dim=0) / count.clamp(min=1)
    dev = (x - mean) * w
    m2 = (dev * dev).sum(dim=0)
    return Moments(count[:, 0], mean, m2)


def _flat(count: Tensor, mean: Tensor, m2: Tensor, mean_lo: Tensor | None) -> tuple:
    c = mean.shape[0]
    lo = None if mean_lo is None else mean_lo.view(c, -1)
    return count.view(-1), mean.view(c, -1), m2.view(c, -1), lo


def _merge_rows(
    count: Tensor,
    mean: Tensor,
    m2: Tensor,
    mean_lo: Tensor | None,
    index: Tensor,
    count_b: Tensor,
    mean_b: Tensor,
    m2_b: Tensor | None,
) -> None:
    """Merge batch moments ``count_b (K,)``, ``mean_b, m2_b (C, K)`` into flat volume rows.

    Float32 arithmetic; a float64 ``mean_b`` is split into a float32 ``(hi, lo)`` pair first.
    """
    f32 = torch.float32
    lo_b = None
    if mean_b.dtype == torch.float64:
        hi_b = mean_b.to(f32)
        lo_b = (mean_b - hi_b.double()).to(f32)
        mean_b = hi_b
    m2_b = None if m2_b is None else m2_b.to(f32)
    lo_a = None if mean_lo is None else mean_lo[:, index].to(f32)
    out = combine_moments(
        count[index].to(f32)[None],
        mean[:, index].to(f32),
        m2[:, index].to(f32),
        count_b.to(f32)[None],
        mean_b.to(f32),
        m2_b,
        lo_a,
        lo_b,
    )
    hi = out.mean.to(mean.dtype)
    mean[:, index] = hi
    if mean_lo is not None and out.mean_lo is not None:
        lo = out.mean_lo
        if hi.dtype != f32:  # keep what a narrower storage dtype rounds off
            lo = lo + (out.mean - hi.to(f32))
        mean_lo[:, index] = lo.to(mean_lo.dtype)
    m2[:, index] = out.m2.to(m2.dtype)
    count[index] = out.count[0].to(count.dtype)


def welford_update(
    count: Tensor,
    mean: Tensor,
    m2: Tensor,
    index: Tensor,
    values: Tensor,
    mean_lo: Tensor | None = None,
) -> None:
    """Add one observation to each of the given voxels, in place (Welford's algorithm).

    ``n <- n + 1``, ``delta = x - mean``, ``mean <- mean + delta / n``,
    ``M2 <- M2 + delta * (x - mean_new)`` (:func:`combine_moments` with ``n_b = 1``); float32
    arithmetic, stored in the volumes' dtypes.

    Args:
        count: ``(N,)`` or ``(1, X, Y, Z)`` observation counts (float32 holds exact integers
            up to ``2**24``).
        mean: ``(C, N)`` or ``(C, X, Y, Z)`` running mean.
        m2: like ``mean``, running sum of squared deviations.
        index: ``(K,)`` int64 **distinct** C-order linear indices of the observed voxels.
        values: ``(K, C)`` one observation per indexed voxel.
        mean_lo: optional volume like ``mean`` with the rounding residual of the mean
            (compensated mode, see the module docstring); updated in place.

    Raises:
        InputError: when ``values`` is not ``(K, C)`` for ``K = len(index)``.
    """
    if values.shape != (index.shape[0], mean.shape[0]):
        raise InputError(
            f"welford_update: values must be (K, C) = ({index.shape[0]}, {mean.shape[0]}), "
            f"got {tuple(values.shape)}"
        )
    if index.numel() == 0:
        return
    cnt, mu, mm, lo = _flat(count, mean, m2, mean_lo)
    ones = torch.ones(index.shape[0], dtype=torch.float32, device=index.device)
    _merge_rows(cnt, mu, mm, lo, index, ones, values.T, None)


def welford_merge(
    count: Tensor,
    mean: Tensor,
    m2: Tensor,
    batch_count: Tensor,
    batch_mean: Tensor,
    batch_m2: Tensor,
    index: Tensor | None = None,
    mean_lo: Tensor | None = None,
    chunk: int = DEFAULT_CHUNK,
) -> None:
    """Merge the moments of a batch of observations into the running statistics, in place.

    Uses :func:`combine_moments` (Chan et al.'s parallel variance): the result equals integrating
    the batch's observations one at a time with :func:`welford_update`.

    Args:
        count, mean, m2, mean_lo: the running volumes, as in :func:`welford_update`.
        batch_count: the batch's counts: ``(K,)`` when ``index`` is given, else shaped like
            ``count`` (whole volumes, e.g. from another worker).
        batch_mean: ``(K, C)`` when ``index`` is given, else shaped like ``mean``. Any float
            dtype; float64 (as from :func:`batch_moments`) keeps full precision.
        batch_m2: shaped like ``batch_mean``.
        index: optional ``(K,)`` int64 distinct linear indices the batch rows belong to.
        chunk: voxels per step when merging whole volumes (bounds temporary memory).

    Raises:
        InputError: on inconsistent shapes.
    """
    cnt, mu, mm, lo = _flat(count, mean, m2, mean_lo)
    c = mu.shape[0]
    if index is not None:
        k = index.shape[0]
        shapes = (tuple(batch_count.shape), tuple(batch_mean.shape), tuple(batch_m2.shape))
        if shapes != ((k,), (k, c), (k, c)):
            raise InputError(
                f"welford_merge: with {k} indices expected batch shapes ({k},), ({k}, {c}), "
                f"({k}, {c}); got {shapes}"
            )
        if k:
            _merge_rows(cnt, mu, mm, lo, index, batch_count, batch_mean.T, batch_m2.T)
        return
    if batch_count.numel() != cnt.numel() or batch_mean.numel() != mu.numel():
        raise InputError(
            f"welford_merge: batch volumes {tuple(batch_count.shape)}, {tuple(batch_mean.shape)} "
            f"do not match the running volumes {tuple(count.shape)}, {tuple(mean.shape)}"
        )
    bc, bm, bm2 = batch_count.reshape(-1), batch_mean.reshape(c, -1), batch_m2.reshape(c, -1)
    for start in range(0, cnt.numel(), chunk):
        idx = torch.arange(start, min(start + chunk, cnt.numel()), device=cnt.device)
        idx = idx[bc[idx] > 0]
        if idx.numel():
            _merge_rows(cnt, mu, mm, lo, idx, bc[idx], bm[:, idx], bm2[:, idx])


def uncertainty_indicators(count: Tensor, var: Tensor, groups: int = 1) -> Tensor:
    """The uncertainty indicator volume ``V_u``: ``[log1p(count), group-mean variances]``.

    Args:
        count: ``(X, Y, Z)`` or ``(1, X, Y, Z)`` observation counts.
        var: ``(C, X, Y, Z)`` per-channel variance.
        groups: ``G``, number of contiguous channel groups (``C % G == 0``); 1 averages all.

    Returns:
        ``(1 + G, X, Y, Z)`` float32.

    Raises:
        InputError: when ``groups`` does not divide ``C``.
    """
    c = var.shape[0]
    if groups < 1 or c % groups:
        raise InputError(f"indicators: groups={groups} must divide the {c} feature channels")
    n = count.reshape(1, *var.shape[1:]).float()
    v = var.float().reshape(groups, c // groups, *var.shape[1:]).mean(dim=1)
    return torch.cat([torch.log1p(n), v], dim=0)


# ----------------------------------------------------------------------------- the fusion
class FeatureFusion:
    """Running mean / variance / count of back-projected 2D features, stored in a backend.

    Adds the volumes ``<prefix>_mean`` (C), ``<prefix>_m2`` (C), ``<prefix>_count`` (1) and, when
    ``compensated``, ``<prefix>_mean_lo`` (C) to ``backend``. Unobserved voxels have count 0,
    mean 0 and variance 0, and :meth:`observed` is ``False`` there.

    Args:
        backend: the volume backend (its grid and device are used).
        channels: feature channels ``C``.
        depth_min: voxels with camera depth ``z <= depth_min`` are not updated, metres.
        depth_max: voxels farther than this are not updated, metres (``None``: no limit).
        occlusion: ``None`` (Atlas): every voxel in the frustum gets the feature of its ray, no
            depth test. A number of metres: :meth:`integrate` needs a depth image and updates only
            voxels in front of the observed surface or at most this far behind it.
        compensated: keep the mean's float32 rounding residual (one more C-channel volume) so the
            statistics are exact to float32 for any feature offset (module docstring).
        dtype: storage dtype of the mean / M2 volumes (the count is always float32).
        prefix: name prefix of the volumes (several fusions can share a backend).
        block_size: edge of the blocks used for frustum culling, voxels.
        chunk: voxels processed at once.

    >>> from uniffield.backends.dense import DenseBackend
    >>> grid = VoxelGrid((-1.0, -1.0, 0.5), 0.25, (8, 8, 8))
    >>> fusion = FeatureFusion(DenseBackend(grid), channels=4)
    >>> cam = Camera(Camera.from_fov(64, 48, 50.0), 64, 48)
    >>> fusion.integrate(torch.ones(4, 12, 16), cam)
    >>> fusion.indicators().shape, bool(fusion.observed().any())
    (torch.Size([2, 8, 8, 8]), True)
    """

    def __init__(
        self,
        backend: VolumeBackend,
        channels: int,
        depth_min: float = 0.1,
        depth_max: float | None = None,
        occlusion: float | None = None,
        compensated: bool = True,
        dtype: torch.dtype = torch.float32,
        prefix: str = "feat",
        block_size: int = 8,
        chunk: int = DEFAULT_CHUNK,
    ) -> None:
        if int(channels) < 1:
            raise InputError(f"FeatureFusion: channels must be >= 1, got {channels}")
        if depth_max is not None and not depth_max > depth_min >= 0:
            raise InputError(
                f"FeatureFusion: need 0 <= depth_min < depth_max, got {depth_min}, {depth_max}"
            )
        if occlusion is not None and not occlusion >= 0:
            raise InputError(f"FeatureFusion: occlusion tolerance must be >= 0, got {occlusion}")
        if int(block_size) < 1 or int(chunk) < 1:
            raise InputError(
                f"FeatureFusion: block_size and chunk must be >= 1, got {block_size}, {chunk}"
            )
        if not getattr(backend, "live_volumes", True):
            raise InputError(
                f"FeatureFusion: the {type(backend).__name__} backend's volumes are copies, not "
                "live storage; feature fusion needs a dense backend (backend=dense)"
            )
        self.backend = backend
        self.grid = backend.grid
        self.device = backend.device
        self.channels = int(channels)
        self.depth_min = float(depth_min)
        self.depth_max = None if depth_max is None else float(depth_max)
        self.occlusion = None if occlusion is None else float(occlusion)
        self.prefix = prefix
        self.block_size = int(block_size)
        self.chunk = int(chunk)
        #: voxels updated by the last integration call.
        self.last_updated = 0
        c = self.channels
        backend.add_volume(f"{prefix}_mean", c, 0.0, dtype)
        backend.add_volume(f"{prefix}_m2", c, 0.0, dtype)
        backend.add_volume(f"{prefix}_count", 1, 0.0, torch.float32)
        self.compensated = bool(compensated)
        if self.compensated:
            backend.add_volume(f"{prefix}_mean_lo", c, 0.0, dtype)

    # ------------------------------------------------------------------ state views
    def _volumes(self) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        b, p = self.backend, self.prefix
        lo = b.volume(f"{p}_mean_lo") if self.compensated else None
        return b.volume(f"{p}_count"), b.volume(f"{p}_mean"), b.volume(f"{p}_m2"), lo

    def mean(self) -> Tensor:
        """``(C, X, Y, Z)`` running feature mean (live backend volume; 0 where unobserved)."""
        return self.backend.volume(f"{self.prefix}_mean")

    def variance(self) -> Tensor:
        """``(C, X, Y, Z)`` population variance of the observations (0 where unobserved)."""
        count, _, m2, _ = self._volumes()
        return variance(count, m2)

    def count(self) -> Tensor:
        """``(X, Y, Z)`` number of observations (live backend volume)."""
        return self.backend.volume(f"{self.prefix}_count")[0]

    def observed(self) -> Tensor:
        """``(X, Y, Z)`` bool, ``True`` where the voxel has at least one observation."""
        return self.count() > 0

    def indicators(self, mode: str = "mean", groups: int | None = None) -> Tensor:
        """The uncertainty indicator volume ``V_u``.

        Args:
            mode: ``"mean"``: ``[log1p(count), variance averaged over channels]``;
                ``"groups"``: ``[log1p(count), variance averaged per channel group]``.
            groups: number of contiguous channel groups for ``"groups"`` (must divide ``C``).

        Returns:
            ``(2, X, Y, Z)`` or ``(1 + groups, X, Y, Z)`` float32.
        """
        if mode == "mean":
            g = 1
        elif mode == "groups":
            if groups is None:
                raise InputError('indicators: mode="groups" needs groups=<number of groups>')
            g = int(groups)
        else:
            raise InputError(f'indicators: mode must be "mean" or "groups", got {mode!r}')
        return uncertainty_indicators(self.count(), self.variance(), g)

    # ------------------------------------------------------------------ integration
    def _check(self, features: Tensor, camera: Camera, who: str) -> Tensor:
        if not isinstance(camera, Camera):
            raise InputError(f"{who}: camera must be a uniffield Camera, got {type(camera)}")
        if not isinstance(features, Tensor) or features.ndim != 3:
            shape = tuple(features.shape) if hasattr(features, "shape") else type(features)
            raise InputError(f"{who}: features must be a (C, h, w) tensor, got {shape}")
        if features.shape[0] != self.channels:
            raise InputError(
                f"{who}: features have {features.shape[0]} channels, the fusion {self.channels}"
            )
        if not torch.isfinite(features).all():
            raise InputError(f"{who}: features contain NaN or inf values")
        return features.to(self.device, torch.float32)

    def _depth(self, depth: np.ndarray | Tensor | None, who: str) -> Tensor | None:
        if depth is None:
            if self.occlusion is not None:
                raise InputError(f"{who}: occlusion={self.occlusion} needs a depth image")
            return None
        d = as_tensor(depth, self.device)
        if d.ndim != 2:
            raise InputError(f"{who}: depth must be (H, W), got {tuple(d.shape)}")
        return d

    def _tolerance(self, truncation: float | None) -> float:
        if truncation is not None:
            return float(truncation)
        return self.backend.truncation_m if self.occlusion is None else self.occlusion

    def _frame_chunk(
        self,
        index: Tensor,
        features: Tensor,
        camera: Camera,
        depth: Tensor | None,
        tolerance: float,
    ) -> tuple[Tensor, Tensor]:
        """Valid mask ``(M,)`` and samples ``(M, C)`` (0 where invalid) of voxels ``index``."""
        feat_hw = (features.shape[1], features.shape[2])
        pts = voxel_points_camera(self.grid, camera, index, self.device)
        k = feature_intrinsics(camera, feat_hw, self.device).float()
        proj = project_camera_points(pts, k, feat_hw, self.depth_min, self.depth_max)
        valid = proj.valid
        if depth is not None:
            kimg = torch.as_tensor(camera.intrinsics, dtype=torch.float32, device=self.device)
            size = (camera.width, camera.height)
            valid = valid & depth_mask(pts, depth, kimg, size, tolerance)
        return valid, proj.uv

    def _blocks(self, cameras: Sequence[Camera], feat_hw: tuple[int, int]) -> Tensor:
        blocks = [
            visible_blocks(
                self.grid,
                cam,
                feat_hw,
                self.depth_min,
                self.depth_max,
                self.block_size,
                self.device,
            )
            for cam in cameras
        ]
        return torch.unique(torch.cat(blocks), dim=0) if len(blocks) > 1 else blocks[0]

    @torch.no_grad()
    def integrate(
        self,
        features: Tensor,
        camera: Camera,
        depth: np.ndarray | Tensor | None = None,
        truncation: float | None = None,
    ) -> None:
        """Back-project one feature map into every voxel in view and update the statistics.

        Only blocks intersecting the view frustum are visited (:func:`visible_blocks`); every
        voxel centre there that projects inside the image with ``depth_min < z`` (and
        ``z <= depth_max``) gets one observation, the bilinear sample of its ray.

        Args:
            features: ``(C, h, w)`` feature map covering ``camera``'s image (any stride).
            camera: the camera of the image, intrinsics at its ``width x height``.
            depth: optional ``(H_d, W_d)`` depth in metres registered to the image. When given
                (required with ``occlusion``), only voxels with ``z <= depth + tolerance`` at
                their nearest depth pixel, and a measurement there, are updated: free space in
                front of the surface and a band behind it, not the occluded space beyond.
            truncation: the tolerance behind the surface, metres; default ``occlusion`` or the
                backend's truncation distance.

        Raises:
            InputError: on malformed inputs; the volumes are then unchanged.
        """
        who = "FeatureFusion.integrate"
        feats = self._check(features, camera, who)
        d = self._depth(depth, who)
        tol = self._tolerance(truncation)
        count, mean, m2, lo = self._volumes()
        blocks = self._blocks([camera], (feats.shape[1], feats.shape[2]))
        per = max(1, self.chunk // self.block_size**3)
        updated = 0
        for start in range(0, blocks.shape[0], per):
            index = block_voxels(blocks[start : start + per], self.block_size, self.grid.dims)
            valid, uv = self._frame_chunk(index, feats, camera, d, tol)
            sel = valid.nonzero().squeeze(1)
            welford_update(count, mean, m2, index[sel], sample_features(feats, uv[sel]), lo)
            updated += int(sel.numel())
        self.last_updated = updated

    @torch.no_grad()
    def integrate_batch(
        self,
        features: Tensor,
        cameras: Sequence[Camera],
        depths: Sequence[np.ndarray | Tensor] | None = None,
        truncation: float | None = None,
    ) -> None:
        """Fuse a batch of feature maps at once: per-voxel batch moments, then one merge.

        Gives the same statistics as calling :meth:`integrate` frame by frame (up to rounding).

        Args:
            features: ``(B, C, h, w)`` feature maps.
            cameras: ``B`` cameras.
            depths: optional ``B`` depth images (see :meth:`integrate`).
            truncation: see :meth:`integrate`.

        Raises:
            InputError: on malformed inputs; the volumes are then unchanged.
        """
        who = "FeatureFusion.integrate_batch"
        if not isinstance(features, Tensor) or features.ndim != 4:
            raise InputError(f"{who}: features must be a (B, C, h, w) tensor")
        if len(cameras) != features.shape[0]:
            raise InputError(f"{who}: {features.shape[0]} feature maps for {len(cameras)} cameras")
        if depths is not None and len(depths) != len(cameras):
            raise InputError(f"{who}: {len(depths)} depth images for {len(cameras)} cameras")
        feats = [self._check(f, c, who) for f, c in zip(features, cameras, strict=True)]
        ds = [self._depth(None if depths is None else depths[i], who) for i in range(len(feats))]
        if not feats:
            return
        tol = self._tolerance(truncation)
        count, mean, m2, lo = self._volumes()
        blocks = self._blocks(cameras, (feats[0].shape[1], feats[0].shape[2]))
        per = max(1, self.chunk // (self.block_size**3 * len(feats)))
        updated = 0
        for start in range(0, blocks.shape[0], per):
            index = block_voxels(blocks[start : start + per], self.block_size, self.grid.dims)
            valid, samples = [], []
            for f, cam, d in zip(feats, cameras, ds, strict=True):
                v, uv = self._frame_chunk(index, f, cam, d, tol)
                valid.append(v)
                samples.append(sample_features(f, uv))
            mom = batch_moments(torch.stack(samples), torch.stack(valid))
            sel = (mom.count > 0).nonzero().squeeze(1)
            welford_merge(
                count, mean, m2, mom.count[sel], mom.mean[sel], mom.m2[sel], index[sel], lo
            )
            updated += int(sel.numel())
        self.last_updated = updated
