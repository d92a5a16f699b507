"""Pinhole projection and back-projection helpers (torch), and scene bounds from depth frames.

Conventions (``DESIGN.md``): OpenCV camera axes (x right, y down, z forward), poses are
camera-to-world 4x4, metres. Pixel ``(u, v)`` integer coordinates are pixel centres, so the
nearest pixel of a continuous image point is ``round(u), round(v)``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.types import RGBDFrame


def as_tensor(
    x: np.ndarray | Tensor, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32
) -> Tensor:
    """``x`` as a tensor of ``dtype`` on ``device`` (no copy when it already is one)."""
    if isinstance(x, Tensor):
        return x.to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def transform_points(points: Tensor, transform: Tensor) -> Tensor:
    """Apply a 4x4 rigid transform to points.

    Args:
        points: ``(..., 3)`` points.
        transform: ``(4, 4)`` matrix (e.g. world-to-camera).

    Returns:
        ``(..., 3)`` transformed points, dtype of ``points``.
    """
    t = transform.to(points.dtype)
    return points @ t[:3, :3].T + t[:3, 3]


def project_points(points_cam: Tensor, intrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Project camera-frame points with a pinhole model.

    Args:
        points_cam: ``(..., 3)`` points in the camera frame, metres.
        intrinsics: ``(3, 3)`` pinhole matrix, pixels.

    Returns:
        ``uv`` ``(..., 2)`` continuous pixel coordinates (pixel centres at integers) and ``z``
        ``(...)`` depth along the optical axis. Points with ``z <= 0`` get meaningless ``uv``;
        mask them with ``z > 0``.
    """
    k = intrinsics.to(points_cam.dtype)
    z = points_cam[..., 2]
    zs = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
    u = points_cam[..., 0] / zs * k[0, 0] + k[0, 2]
    v = points_cam[..., 1] / zs * k[1, 1] + k[1, 2]
    return torch.stack([u, v], dim=-1), z


def nearest_pixel(uv: Tensor, width: int, height: int) -> tuple[Tensor, Tensor, Tensor]:
    """Nearest pixel of continuous image points and whether it lies inside the image.

    Args:
        uv: ``(..., 2)`` continuous pixel coordinates.
        width: image width, pixels.
        height: image height, pixels.

    Returns:
        ``(ui, vi, inside)``: int64 column and row clamped into the image, and the bool mask of
        points whose nearest pixel is inside it.
    """
    ui = torch.floor(uv[..., 0] + 0.5)
    vi = torch.floor(uv[..., 1] + 0.5)
    inside = (ui >= 0) & (ui <= width - 1) & (vi >= 0) & (vi <= height - 1)
    ui = ui.clamp(0, width - 1).long()
    vi = vi.clamp(0, height - 1).long()
    return ui, vi, inside


def pixel_rays(
    width: int, height: int, intrinsics: Tensor, stride: int = 1, offset: float = 0.0
) -> Tensor:
    """Camera-frame rays ``(x/z, y/z, 1)`` through a (strided) grid of pixels.

    Args:
        width: image width, pixels.
        height: image height, pixels.
        intrinsics: ``(3, 3)`` pinhole matrix.
        stride: take every ``stride``-th pixel in each direction.
        offset: added to the pixel coordinates (``(stride - 1) / 2`` gives tile centres).

    Returns:
        ``(H', W', 3)`` rays with unit z, dtype and device of ``intrinsics``.
    """
    k = intrinsics
    dev, dt = k.device, k.dtype
    u = torch.arange(0, width, stride, device=dev, dtype=dt) + offset
    v = torch.arange(0, height, stride, device=dev, dtype=dt) + offset
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    x = (uu - k[0, 2]) / k[0, 0]
    y = (vv - k[1, 2]) / k[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def backproject_depth(
    depth: Tensor,
    intrinsics: Tensor,
    pose: Tensor | None = None,
    stride: int = 1,
    depth_min: float = 0.0,
    depth_max: float = float("inf"),
    offset: int = 0,
) -> Tensor:
    """Back-project the valid pixels of a depth image into 3D points.

    Args:
        depth: ``(H, W)`` depth in metres along the optical axis; 0 or non-finite is invalid.
        intrinsics: ``(3, 3)`` pinhole matrix of the depth image.
        pose: optional ``(4, 4)`` camera-to-world; points stay in the camera frame without it.
        stride: use every ``stride``-th pixel in each direction.
        depth_min: pixels closer than this are dropped, metres.
        depth_max: pixels farther than this are dropped, metres.
        offset: the strided grid starts at pixel ``(offset, offset)``.

    Returns:
        ``(N, 3)`` points (world frame when ``pose`` is given), dtype of ``depth``, in the
        row-major order of the strided grid.
    """
    h, w = depth.shape
    d = depth[offset::stride, offset::stride]
    rays = pixel_rays(w, h, intrinsics.to(depth), stride, float(offset))[: d.shape[0], : d.shape[1]]
    ok = torch.isfinite(d) & (d > 0) & (d >= depth_min) & (d <= depth_max)
    pts = rays[ok] * d[ok][:, None]
    if pose is not None:
        pts = transform_points(pts, pose.to(depth))
    return pts


def estimate_bounds(
    frames: Iterable[RGBDFrame],
    percentile: float = 1.0,
    margin: float = 0.2,
    stride: int = 8,
    depth_max: float = 5.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned scene bounds from back-projected depth (robust to outliers).

    Args:
        frames: posed RGB-D frames.
        percentile: per-axis lower/upper percentile of the point cloud kept (``1`` keeps
            ``[p1, p99]``), in percent.
        margin: added on every side, metres.
        stride: pixel stride of the back-projection.
        depth_max: depths beyond this are ignored, metres.

    Returns:
        ``(lower, upper)`` float64 ``(3,)`` arrays, metres.

    Raises:
        InputError: when no frame has a valid depth pixel.
    """
    pts = []
    for f in frames:
        d = torch.from_numpy(np.ascontiguousarray(f.depth, dtype=np.float32))
        k = torch.from_numpy(f.camera.intrinsics).float()
        pose = torch.from_numpy(f.camera.pose).float()
        pts.append(backproject_depth(d, k, pose, stride, 0.0, depth_max).numpy())
    cloud = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(cloud) == 0:
        raise InputError("estimate_bounds: no valid depth pixel in the frames")
    lo = np.percentile(cloud, percentile, axis=0) - margin
    hi = np.percentile(cloud, 100.0 - percentile, axis=0) + margin
    return lo.astype(np.float64), hi.astype(np.float64)
