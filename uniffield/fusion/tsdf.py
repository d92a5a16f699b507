"""Classical TSDF and colour fusion (KinectFusion / Open3D ``VoxelBlockGrid``), as pure functions.

The volumes are flat views of dense tensors: ``tsdf`` ``(N,)``, ``weight`` ``(N,)`` and ``color``
``(3, N)`` over the ``N = X * Y * Z`` voxels of a :class:`~uniffield.types.VoxelGrid` (C order,
so voxel ``(i, j, k)`` is ``i * Y * Z + j * Z + k``). The functions update them in place.

Per frame and voxel (centre ``p``, camera-frame ``(x, y, z)``):

1. project ``p`` into the depth image and take the **nearest pixel** ``(u, v)``;
2. skip the voxel when the pixel is outside the image, ``z <= 0``, the depth ``d`` is not a
   measurement (0, non-finite, outside ``[depth_min, depth_max]``), or ``sdf = d - z`` (projective,
   along the optical axis) is below ``-truncation``;
3. otherwise the observation is ``tsdf_obs = min(sdf, truncation) / truncation`` in ``[-1, 1]``
   with weight 1 and colour ``rgb[u_c, v_c] / 255`` (the nearest pixel of ``p`` in the colour image,
   through the colour camera's intrinsics; clamped to the image border when outside it);
4. running weighted means ``tsdf <- (tsdf * w + tsdf_obs) / (w + 1)``, the same for colour, and
   ``w <- min(w + 1, max_weight)``.

This is Open3D's ``VoxelBlockGrid.integrate`` (colour shares the TSDF weight and is averaged into
every updated voxel, truncated free space included), except that Open3D takes ``floor(u)`` where
we take the nearest pixel centre. Which voxels are visited is the only difference between the
two paths below:

- :func:`integrate_reference` visits every voxel of the grid (exact, ~O(grid) per frame);
- :func:`integrate_surface_blocks` visits only the voxels of the ``block_size``\\ :sup:`3` blocks
  that lie within the truncation distance of a back-projected depth point (what ``VoxelBlockGrid``
  does). On every voxel it visits, it computes exactly what the reference computes; it visits every
  voxel with ``|sdf| < truncation`` up to the pixel-tile approximation described in
  :func:`surface_blocks`; it skips free-space voxels far in front of every surface (those the
  reference sets towards ``+1``), so they keep weight 0 (unobserved).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from uniffield.errors import InputError
from uniffield.geometry.projection import pixel_rays
from uniffield.types import RGBDFrame, VoxelGrid


@dataclass(frozen=True)
class FusionFrame:
    """A frame's tensors, ready for fusion (see :func:`prepare_frame`).

    Attributes:
        depth: ``(H, W)`` float32 metres; 0 where there is no usable measurement.
        rgb: ``(H_c, W_c, 3)`` uint8 colour image.
        intrinsics: ``(3, 3)`` float32 depth intrinsics.
        color_intrinsics: ``(3, 3)`` float32 colour intrinsics.
        world_to_camera: ``(4, 4)`` float32.
        frame_id: for messages.
        registered: the colour image has the depth image's size and intrinsics (a voxel's colour
            pixel is then its depth pixel, not projected again).
    """

    depth: Tensor
    rgb: Tensor
    intrinsics: Tensor
    color_intrinsics: Tensor
    world_to_camera: Tensor
    frame_id: str = ""
    registered: bool = False


def check_frame(frame: RGBDFrame) -> None:
    """Validate a frame completely before any volume is written.

    Raises:
        InputError: naming the frame, when it is not an :class:`RGBDFrame`, its arrays have the
            wrong shapes or dtypes for its cameras (also after mutation since construction), or the
            depth holds negative values.
    """
    if not isinstance(frame, RGBDFrame):
        raise InputError(f"integrate: expected an RGBDFrame, got {type(frame).__name__}")
    frame.validate()
    who = f"frame {frame.frame_id!r}" if frame.frame_id else "frame"
    ccam = frame.color_camera
    if frame.rgb.shape[:2] != (ccam.height, ccam.width):
        raise InputError(
            f"{who}: rgb is {frame.rgb.shape[1]}x{frame.rgb.shape[0]} but the colour camera is "
            f"{ccam.width}x{ccam.height}"
        )
    with np.errstate(invalid="ignore"):
        if np.any(frame.depth < 0):
            raise InputError(
                f"{who}: depth has negative values; use 0 (or NaN) for 'no measurement'"
            )


def prepare_frame(
    frame: RGBDFrame,
    device: str | torch.device = "cpu",
    depth_min: float = 0.1,
    depth_max: float = 5.0,
) -> FusionFrame:
    """Move a validated frame to ``device`` and zero the depths that are not usable.

    Args:
        frame: the frame (validate it with :func:`check_frame` first).
        device: torch device.
        depth_min: depths below this are not measurements, metres.
        depth_max: depths above this are not measurements, metres.
    """
    d = np.asarray(frame.depth, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d >= depth_min) & (d <= depth_max)
    d = np.where(ok, d, np.float32(0.0)).astype(np.float32, copy=False)
    ccam = frame.color_camera
    rgb = np.ascontiguousarray(frame.rgb)
    if not rgb.flags.writeable:  # torch refuses read-only buffers (it is never written)
        rgb = rgb.copy()
    k = np.asarray(frame.camera.intrinsics, dtype=np.float32)
    kc = np.asarray(ccam.intrinsics, dtype=np.float32)
    return FusionFrame(
        depth=torch.from_numpy(d).to(device),
        rgb=torch.from_numpy(rgb).to(device),
        intrinsics=torch.from_numpy(k).to(device),
        color_intrinsics=torch.from_numpy(kc).to(device),
        world_to_camera=torch.as_tensor(
            frame.camera.world_to_camera, dtype=torch.float32, device=device
        ),
        frame_id=frame.frame_id,
        registered=rgb.shape[:2] == d.shape and bool(np.array_equal(k, kc)),
    )


def index_to_camera(grid: VoxelGrid, world_to_camera: Tensor) -> tuple[Tensor, Tensor]:
    """The affine map from integer voxel indices to camera-frame voxel centres.

    Returns:
        ``(A, b)`` with ``p_cam = A @ idx + b`` for float voxel indices ``idx``:
        ``A = R * voxel_size`` ``(3, 3)``, ``b = R @ (origin + voxel_size / 2) + t`` ``(3,)``,
        computed in float64 and returned in the dtype of ``world_to_camera``.
    """
    t = world_to_camera.double()
    r = t[:3, :3]
    origin = torch.as_tensor(grid.origin, dtype=torch.float64, device=t.device)
    a = r * grid.voxel_size
    b = r @ (origin + 0.5 * grid.voxel_size) + t[:3, 3]
    return a.to(world_to_camera.dtype), b.to(world_to_camera.dtype)


def affine_points(coords: Tensor, a: Tensor, b: Tensor | None = None) -> Tensor:
    """``coords @ a.T + b`` as explicit multiply-adds (bitwise reproducible for any batch size).

    Args:
        coords: ``(..., 3)`` float coordinates.
        a: ``(3, 3)`` matrix.
        b: optional ``(3,)`` offset.
    """
    out = coords[..., 0:1] * a[:, 0] + coords[..., 1:2] * a[:, 1] + coords[..., 2:3] * a[:, 2]
    return out if b is None else out + b


def voxel_camera_points(block_base: Tensor, local: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Camera-frame centres of voxels given as block base + local offset.

    Both fusion paths compute voxel centres with this one formula,
    ``(A @ base + b) + A @ local``, so they agree bit for bit.

    Args:
        block_base: ``(..., 3)`` float voxel index of each voxel's block corner.
        local: ``(..., 3)`` float offset of the voxel inside its block (broadcast against
            ``block_base``).
        a, b: from :func:`index_to_camera`.

    Returns:
        ``(..., 3)`` camera-frame points, metres.
    """
    return affine_points(block_base, a, b) + affine_points(local, a)


def linear_index(coords: Tensor, dims: tuple[int, int, int]) -> Tensor:
    """C-order linear voxel index of ``(..., 3)`` integer coordinates (int64)."""
    _, y, z = dims
    return (coords[..., 0] * y + coords[..., 1]) * z + coords[..., 2]


def fuse_observations(
    tsdf: Tensor,
    weight: Tensor,
    color: Tensor | None,
    index: Tensor,
    obs_tsdf: Tensor,
    obs_color: Tensor | None,
    max_weight: float,
) -> None:
    """Running weighted average of unit-weight observations into flat volumes, in place.

    ``v <- (v * w + obs) / (w + 1)`` for the TSDF and the colour, then
    ``w <- min(w + 1, max_weight)``.

    Args:
        tsdf: ``(N,)`` flat TSDF volume.
        weight: ``(N,)`` flat weight volume.
        color: optional ``(3, N)`` flat colour volume in ``[0, 1]`` (or the transposed view of
            voxel-major ``(N, 3)`` storage, updated row-wise).
        index: ``(M,)`` int64 distinct voxel indices to update.
        obs_tsdf: ``(M,)`` observed TSDF in ``[-1, 1]``.
        obs_color: ``(M, 3)`` observed colour in ``[0, 1]`` (needed when ``color`` is given).
        max_weight: weight cap (``inf`` for none).
    """
    # index_select / index_copy_: an order of magnitude faster than advanced indexing on CPU
    w = weight.index_select(0, index).to(torch.float32)
    w1 = w + 1.0
    t = tsdf.index_select(0, index).to(torch.float32)
    tsdf.index_copy_(0, index, ((t * w + obs_tsdf) / w1).to(tsdf.dtype))
    if color is not None and obs_color is not None:
        rows = color.T
        if rows.is_contiguous():  # a view of voxel-major (N, 3) storage: gather whole rows
            c = rows.index_select(0, index).to(torch.float32)
            new = (c * w[:, None] + obs_color) / w1[:, None]
            rows.index_copy_(0, index, new.to(rows.dtype))
        else:
            c = color.index_select(1, index).to(torch.float32)
            color.index_copy_(1, index, ((c * w + obs_color.T) / w1).to(color.dtype))
    weight.index_copy_(0, index, w1.clamp_(max=max_weight).to(weight.dtype))


def _nearest_pixel_index(
    points_cam: Tensor, k: Tensor, width: int, height: int
) -> tuple[Tensor, Tensor]:
    """Flat index of the nearest pixel and whether it is inside the image and ``z > 0``.

    Same result as :func:`~uniffield.geometry.projection.nearest_pixel` on
    :func:`~uniffield.geometry.projection.project_points`, with fewer passes over the data.
    """
    z = points_cam[:, 2]
    inv_z = 1.0 / z
    u = points_cam[:, 0] * inv_z * k[0, 0] + (k[0, 2] + 0.5)
    v = points_cam[:, 1] * inv_z * k[1, 1] + (k[1, 2] + 0.5)
    ok = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    ui = u.floor_().nan_to_num_(0.0, 0.0, 0.0).clamp_(0, width - 1).long()
    vi = v.floor_().nan_to_num_(0.0, 0.0, 0.0).clamp_(0, height - 1).long()
    return vi * width + ui, ok


def integrate_voxels(
    tsdf: Tensor,
    weight: Tensor,
    color: Tensor | None,
    index: Tensor,
    points_cam: Tensor,
    frame: FusionFrame,
    truncation: float,
    max_weight: float,
    mask: Tensor | None = None,
) -> int:
    """Fuse one frame into the given voxels (steps 1-4 of the module docstring).

    Args:
        tsdf: ``(N,)`` flat TSDF volume, updated in place.
        weight: ``(N,)`` flat weight volume, updated in place.
        color: optional ``(3, N)`` flat colour volume, updated in place.
        index: ``(M,)`` int64 distinct linear indices of the candidate voxels.
        points_cam: ``(M, 3)`` float32 camera-frame centres of those voxels, metres.
        frame: the prepared frame.
        truncation: truncation distance, metres.
        max_weight: weight cap.
        mask: optional ``(M,)`` bool; ``False`` entries are skipped (e.g. outside the grid).

    Returns:
        Number of voxels updated.
    """
    depth = frame.depth
    h, w = depth.shape
    pix, ok = _nearest_pixel_index(points_cam, frame.intrinsics, w, h)
    d = depth.view(-1).index_select(0, pix)
    sdf = d - points_cam[:, 2]
    valid = ok & (d > 0) & (sdf >= -truncation)
    if mask is not None:
        valid &= mask
    sel = valid.nonzero().squeeze(1)
    if sel.numel() == 0:
        return 0
    obs = (sdf.index_select(0, sel) / truncation).clamp_(max=1.0)
    obs_color = None
    if color is not None:
        if frame.registered:  # the same projection: the depth pixel
            cpix = pix.index_select(0, sel)
        else:
            hc, wc = frame.rgb.shape[:2]
            cpix, _ = _nearest_pixel_index(
                points_cam.index_select(0, sel), frame.color_intrinsics, wc, hc
            )
        obs_color = frame.rgb.view(-1, 3).index_select(0, cpix).to(torch.float32) / 255.0
    fuse_observations(tsdf, weight, color, index.index_select(0, sel), obs, obs_color, max_weight)
    return int(sel.numel())


def integrate_reference(
    tsdf: Tensor,
    weight: Tensor,
    color: Tensor | None,
    grid: VoxelGrid,
    frame: FusionFrame,
    truncation: float,
    max_weight: float,
    block_size: int = 8,
    chunk: int = 1 << 20,
) -> int:
    """Exact reference: fuse one frame into every voxel of the grid (slow; for tests).

    Voxels are enumerated by linear index; each one's centre comes from
    :func:`voxel_camera_points` with the same ``block_size`` decomposition the fast path uses, so
    the two paths compute bit-identical values on the voxels they both visit.

    Args:
        tsdf, weight, color: flat volumes (see :func:`integrate_voxels`).
        grid: the grid the volumes cover.
        frame: the prepared frame.
        truncation: truncation distance, metres.
        max_weight: weight cap.
        block_size: block edge of the decomposition (match the fast path's).
        chunk: voxels per chunk (bounds the temporary memory).

    Returns:
        Number of voxels updated.
    """
    dev = tsdf.device
    a, b = index_to_camera(grid, frame.world_to_camera)
    x, y, z = grid.dims
    n = x * y * z
    total = 0
    for start in range(0, n, chunk):
        lin = torch.arange(start, min(start + chunk, n), device=dev)
        coords = torch.stack([lin // (y * z), (lin // z) % y, lin % z], dim=-1)
        base = torch.div(coords, block_size, rounding_mode="floor") * block_size
        cam = voxel_camera_points(base.float(), (coords - base).float(), a, b)
        total += integrate_voxels(tsdf, weight, color, lin, cam, frame, truncation, max_weight)
    return total


def surface_block_boxes(
    frame: FusionFrame, grid: VoxelGrid, truncation: float, block_size: int = 8, tile: int = 8
) -> tuple[Tensor, Tensor]:
    """Boxes of blocks within the truncation distance of the frame's depth points, unclipped.

    The depth image is cut into ``tile`` x ``tile`` pixel tiles; each tile contributes two points on
    its centre ray, at the minimum and at the maximum valid depth in the tile. A block is active
    when it intersects the axis-aligned cube around such a point whose half-width is
    ``truncation * |ray| / ray_z`` (the projective SDF band measured along an oblique ray) plus the
    tile's lateral radius and half a pixel at that depth (so every pixel of the tile is covered).
    Surfaces between a tile's minimum and maximum depth that are farther than the half-width
    from both (three or more depth layers in one tile) can be missed; that is rare and only at
    depth edges.

    Args:
        frame: the prepared frame.
        grid: the voxel grid.
        truncation: truncation distance, metres.
        block_size: block edge, voxels.
        tile: pixel tile edge.

    Returns:
        ``(lo, hi)``, each ``(2P, 3)`` int64: inclusive block-coordinate boxes (block
        ``(a, b, c)`` holds voxels ``[a*bs, (a+1)*bs) x ...`` of the grid's indexing, which goes
        on past the grid's dims and below 0), the first ``P`` for the tiles' minimum depths, the
        next ``P`` for their maximum depths.
    """
    depth = frame.depth
    h, w = depth.shape
    dev = depth.device
    dmin, dmax = tile_depth_range(depth, tile)
    rays = pixel_rays(w, h, frame.intrinsics, tile, offset=(tile - 1) / 2.0)
    ok = dmax > 0
    r = rays[ok]  # [P, 3]
    depths = torch.cat([dmin[ok], dmax[ok]])  # [2P]
    r = torch.cat([r, r])
    pts_cam = r * depths[:, None]
    fmin = float(torch.minimum(frame.intrinsics[0, 0], frame.intrinsics[1, 1]))
    lateral = (tile * math.sqrt(0.5) + 0.5 * math.sqrt(2.0)) * depths / fmin
    half = truncation * r.norm(dim=-1) + lateral  # [2P], metres
    cam_to_world = torch.linalg.inv(frame.world_to_camera.double()).to(pts_cam.dtype)
    pts = pts_cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
    origin = torch.as_tensor(grid.origin, dtype=pts.dtype, device=dev)
    # continuous voxel-index space: voxel centres at integers
    q = (pts - origin) / grid.voxel_size - 0.5
    hv = (half / grid.voxel_size)[:, None]
    lo = torch.floor((q - hv) / block_size).long()
    hi = torch.floor((q + hv) / block_size).long()
    return lo, hi


def surface_blocks(
    frame: FusionFrame, grid: VoxelGrid, truncation: float, block_size: int = 8, tile: int = 8
) -> Tensor:
    """Blocks of the grid within the truncation distance of the frame's depth points.

    The boxes of :func:`surface_block_boxes`, clipped to the grid's blocks.

    Args:
        frame: the prepared frame.
        grid: the voxel grid.
        truncation: truncation distance, metres.
        block_size: block edge, voxels.
        tile: pixel tile edge.

    Returns:
        ``(B, 3)`` int64 distinct block coordinates (block ``(a, b, c)`` holds voxels
        ``[a*bs, (a+1)*bs) x ...``), sorted in C order.
    """
    lo, hi = surface_block_boxes(frame, grid, truncation, block_size, tile)
    nb = [math.ceil(s / block_size) for s in grid.dims]
    lo = lo.clamp_(min=0)
    hi = torch.minimum(hi, torch.tensor(nb, device=hi.device) - 1)
    lo, hi = distinct_boxes(lo, hi)
    return _mark_boxes(lo, hi, nb)


def distinct_boxes(lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """The non-empty boxes of :func:`surface_block_boxes`, a tile's maximum-depth box dropped
    where it equals its minimum-depth box (they often coincide)."""
    n = lo.shape[0] // 2
    same = (lo[:n] == lo[n:]).all(-1) & (hi[:n] == hi[n:]).all(-1)
    keep = (lo <= hi).all(dim=-1) & torch.cat([torch.ones_like(same), ~same])
    sel = keep.nonzero().squeeze(1)
    return lo.index_select(0, sel), hi.index_select(0, sel)


def tile_depth_range(depth: Tensor, tile: int) -> tuple[Tensor, Tensor]:
    """Minimum and maximum valid depth of each ``tile`` x ``tile`` pixel tile.

    Args:
        depth: ``(H, W)`` depth, 0 where invalid.
        tile: tile edge, pixels.

    Returns:
        ``(dmin, dmax)``, each ``(ceil(H / tile), ceil(W / tile))``; both 0 for tiles without a
        valid pixel.
    """
    h, w = depth.shape
    ph, pw = (-h) % tile, (-w) % tile
    d = F.pad(depth, (0, pw, 0, ph)) if ph or pw else depth
    t = d.view(d.shape[0] // tile, tile, d.shape[1] // tile, tile)
    dmax = t.amax(dim=3).amax(dim=1)
    dmin = torch.where(t > 0, t, math.inf).amin(dim=3).amin(dim=1)
    dmin = torch.where(dmax > 0, dmin, 0.0)
    return dmin, dmax


def _mark_boxes(lo: Tensor, hi: Tensor, nb: list[int]) -> Tensor:
    """Distinct cells of a block grid covered by inclusive integer boxes ``[lo, hi]`` ``(P, 3)``.

    A 3D difference array: each box adds ``+-1`` at its 8 corners (``lo`` and ``hi + 1``), and
    three cumulative sums give the number of boxes covering each cell.
    """
    dev = lo.device
    if lo.numel() == 0:
        return torch.zeros((0, 3), dtype=torch.long, device=dev)
    n0, n1, n2 = nb[0] + 1, nb[1] + 1, nb[2] + 1
    diff = torch.zeros(n0 * n1 * n2, dtype=torch.int32, device=dev)
    hi1 = hi + 1
    for cx, sx in ((lo[:, 0], 1), (hi1[:, 0], -1)):
        for cy, sy in ((lo[:, 1], 1), (hi1[:, 1], -1)):
            idx_xy = (cx * n1 + cy) * n2
            for cz, sz in ((lo[:, 2], 1), (hi1[:, 2], -1)):
                sign = sx * sy * sz
                diff.index_add_(0, idx_xy + cz, torch.full_like(cz, sign, dtype=torch.int32))
    count = diff.view(n0, n1, n2).cumsum(0).cumsum(1).cumsum(2)[:-1, :-1, :-1]
    return (count > 0).nonzero()


def block_offsets(block_size: int, device: str | torch.device = "cpu") -> Tensor:
    """``(bs^3, 3)`` int64 offsets of a block's voxels from its corner, in C order."""
    r = torch.arange(block_size, device=device)
    g = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1)
    return g.reshape(-1, 3)


def block_voxel_coords(
    blocks: Tensor, block_size: int, dims: tuple[int, int, int]
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Every voxel of ``(B, 3)`` blocks, block by block (``bs^3`` voxels each, C order inside).

    Returns:
        ``(index, coords, inside)``: ``(B * bs^3,)`` int64 C-order linear indices, their
        ``(B * bs^3, 3)`` coordinates and a ``(B * bs^3,)`` bool mask of the voxels inside the
        grid (``None`` when the grid's dims are multiples of ``block_size``, so all are); indices
        of voxels outside are 0 (legal, to be masked).
    """
    local = block_offsets(block_size, blocks.device)
    base = blocks * block_size
    coords = (base[:, None, :] + local[None]).reshape(-1, 3)
    index = (linear_index(base, dims)[:, None] + linear_index(local, dims)[None]).reshape(-1)
    if not any(s % block_size for s in dims):
        return index, coords, None
    inside = (coords < torch.tensor(dims, device=blocks.device)).all(dim=-1)
    return torch.where(inside, index, 0), coords, inside


def integrate_surface_blocks(
    tsdf: Tensor,
    weight: Tensor,
    color: Tensor | None,
    grid: VoxelGrid,
    frame: FusionFrame,
    truncation: float,
    max_weight: float,
    block_size: int = 8,
    tile: int = 8,
) -> int:
    """Fast path: fuse one frame into the voxels of the blocks near its surfaces.

    Args:
        tsdf, weight, color: flat volumes (see :func:`integrate_voxels`).
        grid: the grid the volumes cover.
        frame: the prepared frame.
        truncation: truncation distance, metres.
        max_weight: weight cap.
        block_size: block edge, voxels.
        tile: pixel tile edge for block activation (see :func:`surface_blocks`).

    Returns:
        Number of voxels updated.
    """
    blocks = surface_blocks(frame, grid, truncation, block_size, tile)
    if blocks.numel() == 0:
        return 0
    local = block_offsets(block_size, tsdf.device)  # [L, 3]
    base = blocks * block_size  # [B, 3]
    a, b = index_to_camera(grid, frame.world_to_camera)
    cam = voxel_camera_points(base.float()[:, None, :], local.float()[None], a, b).view(-1, 3)
    lin, _, mask = block_voxel_coords(blocks, block_size, grid.dims)  # outside: masked below
    return integrate_voxels(tsdf, weight, color, lin, cam, frame, truncation, max_weight, mask)
