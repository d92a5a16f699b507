"""Ray generation and sampling along rays (torch, batched, no Python loops over rays).

Conventions (``DESIGN.md``): metres; OpenCV camera axes (x right, y down, z forward); a pose is
camera-to-world. Pixel ``(u, v)`` (column, row) integer coordinates are pixel centres, as in
:mod:`uniffield.geometry.projection` and the synthetic renderer: pixel ``(u, v)`` looks along
``((u - cx) / fx, (v - cy) / fy, 1)`` in the camera frame.

A ray is ``origin + t * direction`` with a unit ``direction``, so ``t`` is the distance from the
camera centre in metres; the z-depth (along the optical axis) of a point at ``t`` is
``t * z_scale``, with ``z_scale`` the cosine of the angle between the ray and the optical axis.

>>> import numpy as np
>>> from uniffield.types import Camera
>>> cam = Camera(Camera.from_fov(8, 6, 10.0), 8, 6)
>>> rays = camera_rays_torch(cam)
>>> rays.origins.shape, rays.directions.shape, rays.z_scale.shape
(torch.Size([48, 3]), torch.Size([48, 3]), torch.Size([48]))
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.geometry.projection import pixel_rays
from uniffield.types import Camera

__all__ = [
    "Rays",
    "camera_rays_torch",
    "merge_samples",
    "sample_pixels",
    "stratified_samples",
    "surface_samples",
]


class Rays(NamedTuple):
    """World-space rays.

    Attributes:
        origins: ``(N, 3)`` ray origins (the camera centre), metres.
        directions: ``(N, 3)`` unit directions.
        z_scale: ``(N,)`` cosine of the angle to the optical axis: z-depth = ``t * z_scale``.
    """

    origins: Tensor
    directions: Tensor
    z_scale: Tensor


def camera_rays_torch(
    camera: Camera,
    stride: int = 1,
    pixels: Tensor | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    offset: float | None = None,
) -> Rays:
    """Rays through a camera's pixels: a strided grid (row-major) or an explicit pixel subset.

    The torch counterpart of :func:`uniffield.rendering.mesh_raycast.camera_rays` (same pixel
    convention: integer coordinates are pixel centres), for a pixel subset or a strided grid.

    Args:
        camera: the camera (intrinsics in pixels, camera-to-world pose).
        stride: every ``stride``-th pixel in each direction when ``pixels`` is ``None``; the rays
            are in row-major order of the ``(ceil(H / stride), ceil(W / stride))`` grid.
        pixels: ``(N, 2)`` pixel coordinates ``(u, v)`` (column, row), integer or continuous,
            e.g. from :func:`sample_pixels`. ``stride`` must then be 1.
        device: device of the results.
        dtype: float dtype of the results (computed in float64 first).
        offset: added to the pixel coordinates. ``None`` means ``(stride - 1) / 2`` for the grid
            (the centre of each ``stride`` x ``stride`` tile; 0 for ``stride=1``) and 0 for
            ``pixels``.

    Returns:
        :class:`Rays` with ``N = H' * W'`` (grid) or the number of ``pixels``.

    Raises:
        InputError: on a stride below 1, both ``stride`` and ``pixels``, or pixels not ``(N, 2)``.
    """
    if int(stride) < 1:
        raise InputError(f"camera_rays_torch: stride must be >= 1, got {stride}")
    k = torch.as_tensor(camera.intrinsics, dtype=torch.float64)
    if pixels is None:
        off = (stride - 1) / 2.0 if offset is None else float(offset)
        d_cam = pixel_rays(camera.width, camera.height, k, int(stride), off).reshape(-1, 3)
    else:
        if stride != 1:
            raise InputError("camera_rays_torch: give either a stride or pixels, not both")
        if pixels.ndim != 2 or pixels.shape[1] != 2:
            raise InputError(
                f"camera_rays_torch: pixels must be (N, 2) (u, v), got {tuple(pixels.shape)}"
            )
        uv = pixels.detach().to("cpu", torch.float64) + (0.0 if offset is None else offset)
        d_cam = torch.stack(
            [
                (uv[:, 0] - k[0, 2]) / k[0, 0],
                (uv[:, 1] - k[1, 2]) / k[1, 1],
                torch.ones_like(uv[:, 0]),
            ],
            dim=-1,
        )
    norm = torch.linalg.vector_norm(d_cam, dim=-1)
    z_scale = 1.0 / norm  # the unit direction's camera-frame z component
    pose = torch.as_tensor(camera.pose, dtype=torch.float64)
    dirs = (d_cam / norm[:, None]) @ pose[:3, :3].T
    origins = pose[:3, 3].expand_as(dirs)
    return Rays(
        origins.to(device=device, dtype=dtype).contiguous(),
        dirs.to(device=device, dtype=dtype),
        z_scale.to(device=device, dtype=dtype),
    )


def sample_pixels(
    height: int,
    width: int,
    n: int,
    generator: torch.Generator | None = None,
    device: str | torch.device = "cpu",
) -> Tensor:
    """A random subset of ``n`` distinct pixels of an ``height`` x ``width`` image (training rays).

    Args:
        height: image height, pixels.
        width: image width, pixels.
        n: number of pixels, ``0 <= n <= height * width``.
        generator: random generator (on ``device``) for reproducible draws.
        device: device of the result.

    Returns:
        ``(n, 2)`` int64 pixel coordinates ``(u, v)`` (column, row); look targets up with
        ``image[v, u]`` and make rays with ``camera_rays_torch(camera, pixels=...)``.

    Raises:
        InputError: when ``n`` is negative or larger than the number of pixels.
    """
    total = int(height) * int(width)
    if not 0 <= n <= total:
        raise InputError(f"sample_pixels: cannot draw {n} distinct pixels from {width}x{height}")
    idx = torch.randperm(total, generator=generator, device=device)[:n]
    return torch.stack([idx % width, idx // width], dim=-1)


def _per_ray(x: Tensor | float, like: Tensor | None = None) -> Tensor:
    """``x`` as a float tensor of shape ``(R, 1)`` (or ``(1, 1)`` for a scalar)."""
    t = torch.as_tensor(
        x,
        dtype=like.dtype if like is not None else torch.get_default_dtype(),
        device=like.device if like is not None else None,
    )
    return t.reshape(-1, 1)


def stratified_samples(
    near: Tensor | float,
    far: Tensor | float,
    n: int,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Stratified samples: one per each of ``n`` equal bins of ``[near, far]``.

    Args:
        near: ``(R,)`` or scalar start of each ray's interval, metres along the ray.
        far: ``(R,)`` or scalar end, ``far >= near``.
        n: samples per ray.
        generator: ``None`` for the deterministic bin midpoints (rendering); a generator (on the
            rays' device) for one uniform draw inside each bin (training, unbiased).

    Returns:
        ``(R, n)`` sorted samples inside ``[near, far]`` (``R = 1`` when both are scalars); dtype
        and device of ``near`` when it is a tensor, else of ``far``.
    """
    like = near if isinstance(near, Tensor) else far if isinstance(far, Tensor) else None
    lo = _per_ray(near, like)
    hi = _per_ray(far, lo)
    lo, hi = torch.broadcast_tensors(lo, hi)
    steps = torch.arange(n, dtype=lo.dtype, device=lo.device)
    if generator is None:
        frac = (steps + 0.5) / n
        frac = frac.expand(lo.shape[0], n)
    else:
        u = torch.rand(lo.shape[0], n, generator=generator, device=lo.device, dtype=lo.dtype)
        frac = (steps + u) / n
    return lo + (hi - lo) * frac


def surface_samples(
    t_surface: Tensor,
    n: int,
    sigma: float,
    near: Tensor | float,
    far: Tensor | float,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Samples concentrated around a surface distance along each ray (Gaussian, std ``sigma``).

    The surface distance comes from the input depth (``depth / z_scale``) or from a coarse pass.

    Args:
        t_surface: ``(R,)`` surface distance along each ray, metres. Non-finite or non-positive
            values mean "unknown" (no depth measurement): those rays get deterministic
            stratified samples over ``[near, far]`` instead.
        n: samples per ray.
        sigma: standard deviation of the samples around the surface, metres.
        near: ``(R,)`` or scalar lower clamp.
        far: ``(R,)`` or scalar upper clamp.
        generator: ``None`` for deterministic samples at the Gaussian quantiles
            ``(i + 0.5) / n`` (rendering); a generator for random normal draws (training).

    Returns:
        ``(R, n)`` sorted samples, clamped to ``[near, far]``, dtype and device of ``t_surface``.
    """
    if t_surface.ndim != 1:
        raise InputError(f"surface_samples: t_surface must be (R,), got {tuple(t_surface.shape)}")
    r = t_surface.shape[0]
    dt, dev = t_surface.dtype, t_surface.device
    if generator is None:
        q = (torch.arange(n, dtype=dt, device=dev) + 0.5) / n
        z = (math.sqrt(2.0) * torch.erfinv(2.0 * q - 1.0)).expand(r, n)
    else:
        z = torch.randn(r, n, generator=generator, device=dev, dtype=dt).sort(dim=-1).values
    lo = _per_ray(near, t_surface).expand(r, 1)
    hi = _per_ray(far, t_surface).expand(r, 1)
    valid = (torch.isfinite(t_surface) & (t_surface > 0))[:, None]
    centre = torch.where(valid, t_surface[:, None], torch.zeros_like(lo))
    t = torch.minimum(torch.maximum(centre + sigma * z, lo), hi)
    if bool(valid.all()):
        return t
    return torch.where(valid, t, stratified_samples(lo[:, 0], hi[:, 0], n))


def merge_samples(t_a: Tensor, t_b: Tensor) -> Tensor:
    """Merge two sets of samples per ray into one sorted set.

    Args:
        t_a: ``(R, S_a)`` samples, metres along the ray.
        t_b: ``(R, S_b)`` samples.

    Returns:
        ``(R, S_a + S_b)`` samples sorted along each ray.
    """
    if t_a.ndim != 2 or t_b.ndim != 2 or t_a.shape[0] != t_b.shape[0]:
        raise InputError(
            f"merge_samples: expected (R, S_a) and (R, S_b), got {tuple(t_a.shape)} and "
            f"{tuple(t_b.shape)}"
        )
    return torch.sort(torch.cat([t_a, t_b], dim=-1), dim=-1).values
