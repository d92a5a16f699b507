"""The input volumes of the incremental field: running statistics of the frames, and what changed.

:class:`InputStatistics` holds, over one :class:`~uniffield.types.VoxelGrid`, the running
statistics the model's input volumes are made of:

- ``V_c``: the per-voxel running mean of the encoder features back-projected from every frame
  (Atlas, no occlusion test), with the observation count;
- ``V_u``: ``log1p(count)`` and the per-group mean of the per-channel feature variance. The
  field keeps the per-group sum of the channels' ``M2`` (``sum_c sum_i (x_ic - mean_c)^2``) rather
  than one ``M2`` per channel: Welford's update summed over a group's channels is exact
  (``m2_g += sum_c (x_c - mean_old_c)(x_c - mean_new_c)``) and the model only reads the group mean
  of the variance (``indicator_groups``), so this costs ``G`` instead of ``C`` channels;
- ``V_d``: the fused TSDF (and, for a model with ``guidance_prior``, the fused colour) of the
  input depth, every voxel in view (:func:`~uniffield.fusion.tsdf.integrate_reference`'s maths,
  visited over the frustum's blocks only); where no depth reached, the model's
  ``unobserved_tsdf`` / ``occluded_tsdf`` (:func:`uniffield.model.guidance_tsdf`), applied when
  the input volumes are assembled (:meth:`InputStatistics.input_volumes`).

It also marks the ``block_size``:sup:`3` input blocks whose statistics a frame changed (voxels in
the frame's view; :attr:`InputStatistics.dirty`), which the lazy refinement
(:mod:`uniffield.field.scheduler`) reads.

Exactness: the statistics equal what :meth:`UniFFieldModel.input_volumes` computes from the same
frames in one batch, to float32 rounding (the TSDF bit for bit). The field builds its cameras as the
training pipeline does (:func:`uniffield.training.data.frames_tensors` rounds intrinsics and poses
to float32, :func:`uniffield.model.frame_cameras` turns them back into cameras; the depth camera is
the colour camera scaled to the depth image, as in :func:`uniffield.model.fuse_depth`), so every
voxel centre projects to the same pixel in both paths.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.fusion import tsdf as tsdf_fusion
from uniffield.fusion.features import (
    coords_points_camera,
    feature_intrinsics,
    project_camera_points,
    sample_features,
    visible_blocks,
    voxel_coords,
)
from uniffield.types import Camera, RGBDFrame, VoxelGrid, validate_intrinsics, validate_pose

#: Voxels per step of the frame fusion on a GPU (bounds temporary memory).
FUSE_CHUNK = 1 << 18
#: Voxels per step on a CPU: the step's temporaries (32 channels: 4 MB each) stay in the cache;
#: measured 1.6x faster than :data:`FUSE_CHUNK` on a frame's 700 000 voxels (2-core EPYC).
FUSE_CHUNK_CPU = 1 << 15


def fuse_chunk(device: torch.device) -> int:
    """Voxels per step of the frame fusion on ``device``."""
    return FUSE_CHUNK_CPU if torch.device(device).type == "cpu" else FUSE_CHUNK


#: ``depth_min`` of the TSDF fusion: :func:`uniffield.model.fuse_depth` uses the backend default.
TSDF_DEPTH_MIN = 0.1
#: Block edge of the TSDF fusion's voxel-centre decomposition (as in ``integrate_reference``).
TSDF_BLOCK = 8
#: Slack of the frustum culling, in voxels: blocks this close outside a frustum plane are still
#: visited (the per-voxel test decides), so float32 rounding never drops an observation.
CULL_SLACK = 0.01


# ----------------------------------------------------------------------------- pure helpers
def model_cameras(frame: RGBDFrame) -> tuple[Camera, Camera]:
    """The colour and depth cameras the model's batch path uses for ``frame``.

    :func:`uniffield.training.data.frames_tensors` stores the colour intrinsics and the pose as
    float32 and :func:`uniffield.model.frame_cameras` makes cameras of them again; the depth is
    fused with the colour camera scaled to the depth image (:func:`uniffield.model.fuse_depth`).
    When the frame has its own colour calibration (``color_intrinsics``), the depth camera is the
    frame's depth camera instead (the batch path assumes registered images).

    Returns:
        ``(color_camera, depth_camera)``.
    """
    ccam = frame.color_camera
    pose = np.asarray(frame.camera.pose).astype(np.float32).astype(np.float64)
    k = np.asarray(ccam.intrinsics).astype(np.float32).astype(np.float64)
    ccam = Camera(k, ccam.width, ccam.height, pose)
    hd, wd = frame.depth.shape
    if frame.color_intrinsics is not None:
        kd = np.asarray(frame.camera.intrinsics).astype(np.float32).astype(np.float64)
        return ccam, Camera(kd, wd, hd, pose)
    dcam = ccam if (ccam.width, ccam.height) == (wd, hd) else ccam.scaled(wd, hd)
    return ccam, dcam


def frustum_blocks(
    grid: VoxelGrid,
    camera: Camera,
    feat_hw: tuple[int, int],
    depth_min: float,
    depth_max: float | None,
    block_size: int,
    device: torch.device,
) -> Tensor:
    """``(B, 3)`` int64 coordinates of the blocks that may hold a voxel centre in the view:
    :func:`uniffield.fusion.features.visible_blocks` with a slack of :data:`CULL_SLACK` voxels
    on every frustum plane, so that a voxel the per-voxel float32 test accepts is never culled."""
    return visible_blocks(
        grid, camera, feat_hw, depth_min, depth_max, block_size, device, slack=CULL_SLACK
    )


def welford_group_update(
    count: Tensor, mean: Tensor, m2: Tensor, index: Tensor, values: Tensor
) -> None:
    """One observation per indexed voxel into flat, voxel-major running statistics with
    per-group ``M2``.

    ``n <- n + 1``, ``delta = x - mean``, ``mean <- mean + delta / n`` and, per group ``g`` of
    contiguous channels, ``m2_g <- m2_g + sum_{c in g} delta_c (x_c - mean_new_c)``, computed as
    ``(1 - 1/n) sum_{c in g} delta_c^2`` (the same quantity: ``x - mean_new = (1 - 1/n) delta``).
    Float32 arithmetic, stored in the volumes' dtypes. The voxel-major layout makes every
    gather and scatter move whole rows (measured 1.4x faster than channel-major on a frame's
    470 000 voxels, ``bench/field.py``).

    Args:
        count: ``(N,)`` float32 counts.
        mean: ``(N, C)`` running means.
        m2: ``(N, G)`` float32 per-group sums of squared deviations (``C % G == 0``).
        index: ``(K,)`` int64 distinct voxel indices.
        values: ``(K, C)`` the observations.
    """
    if index.numel() == 0:
        return
    c, g = mean.shape[1], m2.shape[1]
    n = count.index_select(0, index).add_(1.0)  # [K]
    r = n.reciprocal()
    mu = mean.index_select(0, index).float()  # [K, C]
    delta = values.float().contiguous() - mu  # (sample_features gives a transposed view)
    mu.addcmul_(delta, r[:, None])  # the new mean
    inc = delta.square_().view(-1, g, c // g).sum(dim=2).mul_((1.0 - r)[:, None])  # [K, G]
    m2.index_add_(0, index, inc)
    mean.index_copy_(0, index, mu.to(mean.dtype))
    count.index_copy_(0, index, n)


def group_variance(count: Tensor, m2: Tensor, channels_per_group: int) -> Tensor:
    """Per-group mean of the per-channel population variance, ``m2_g / count / (C / G)``.

    Args:
        count: ``(...)`` counts.
        m2: ``(G, ...)`` per-group ``M2``.
        channels_per_group: ``C / G``.

    Returns:
        ``(G, ...)`` float32, 0 where the count is 0.
    """
    c = count.float()[None]
    v = m2.float() / (c.clamp(min=1) * channels_per_group)
    return torch.where(c > 0, v, torch.zeros((), dtype=v.dtype, device=v.device))


def feature_groups(model: Any) -> tuple[int, int]:
    """``(C, G)``: the encoder's feature channels and the model's indicator groups.

    Raises:
        InputError: when ``G`` does not divide ``C``.
    """
    channels = int(model.encoder.out_channels)
    groups = int(model.indicator_groups)
    if channels % groups:
        raise InputError(
            f"FeatureField: indicator_groups={groups} must divide the encoder's {channels} channels"
        )
    return channels, groups


@dataclass(frozen=True)
class PreparedFrame:
    """A validated frame with its encoder features (what both refinement modes need)."""

    frame_id: str
    features: Tensor  # [C, h, w] float32
    rgb: Tensor  # [3, H, W] float32 in [0, 1]
    depth: Tensor  # [H_d, W_d] float32 metres
    color_camera: Camera
    depth_camera: Camera
    tsdf_frame: RGBDFrame


# ----------------------------------------------------------------------------- the statistics
class InputStatistics:
    """The running statistics of the integrated frames, and the input blocks they changed.

    Args:
        model: the :class:`~uniffield.model.UniFFieldModel` (its encoder, depth range, guidance
            settings), already on ``device``.
        grid: the voxel grid.
        dtype: storage dtype of the feature mean, TSDF and colour volumes. Counts, weights and
            ``M2`` are always float32.
        device: torch device of the volumes.
        block_size: edge of the blocks of frustum culling and change tracking, voxels.

    Attributes:
        mean: ``(C, X, Y, Z)`` running feature mean (``dtype``).
        m2: ``(G, X, Y, Z)`` float32 per-group ``M2``.
        count: ``(X, Y, Z)`` float32 observation counts.
        tsdf, weight, color: the fused TSDF (``dtype``), its float32 weight and the fused colour
            ``(3, X, Y, Z)`` (``dtype``); ``None`` without depth guidance (colour: without
            ``guidance_prior``).
        dirty: ``(bx, by, bz)`` bool, the input blocks changed since the consumer (the lazy
            refinement) last cleared it; all set at first.
    """

    def __init__(
        self,
        model: Any,
        grid: VoxelGrid,
        *,
        dtype: torch.dtype,
        device: torch.device,
        block_size: int,
    ) -> None:
        self.model = model
        self.grid = grid
        self.device = device
        self.block_size = int(block_size)
        self.channels, self.groups = feature_groups(model)
        dims, dev = grid.dims, device
        f32 = torch.float32
        # voxel-major storage (X, Y, Z, C); ``mean`` and ``m2`` are channel-first views of it
        self.mean_vm = torch.zeros((*dims, self.channels), dtype=dtype, device=dev)
        self.m2_vm = torch.zeros((*dims, self.groups), dtype=f32, device=dev)
        self.count = torch.zeros(dims, dtype=f32, device=dev)
        self.tsdf: Tensor | None = None
        self.weight: Tensor | None = None
        self.color: Tensor | None = None
        if model.depth_guidance:
            self.tsdf = torch.ones(dims, dtype=dtype, device=dev)
            self.weight = torch.zeros(dims, dtype=f32, device=dev)
            if model.guidance_prior:
                self.color = torch.zeros((3, *dims), dtype=dtype, device=dev)
        nb = tuple(math.ceil(s / self.block_size) for s in dims)
        self.dirty = torch.ones(nb, dtype=torch.bool, device=dev)

    @property
    def mean(self) -> Tensor:
        """``(C, X, Y, Z)`` running feature mean: a view of the voxel-major :attr:`mean_vm`."""
        return self.mean_vm.permute(3, 0, 1, 2)

    @property
    def m2(self) -> Tensor:
        """``(G, X, Y, Z)`` per-group ``M2``: a view of the voxel-major :attr:`m2_vm`."""
        return self.m2_vm.permute(3, 0, 1, 2)

    @property
    def truncation(self) -> float:
        """TSDF truncation distance, metres."""
        return float(self.model.truncation) * self.grid.voxel_size

    def tensors(self) -> dict[str, Tensor]:
        """The volumes by name (``mean``, ``m2``, ``count``, ``dirty``, then those that exist of
        ``tsdf``, ``weight``, ``color``): the field's own storage."""
        t = {"mean": self.mean_vm, "m2": self.m2_vm, "count": self.count, "dirty": self.dirty}
        for k, v in (("tsdf", self.tsdf), ("weight", self.weight), ("color", self.color)):
            if v is not None:
                t[k] = v
        return t

    def observed(self) -> Tensor:
        """``(X, Y, Z)`` bool: voxels with a TSDF observation (or, without depth guidance, a
        feature observation)."""
        return (self.weight > 0) if self.weight is not None else (self.count > 0)

    # ------------------------------------------------------------------ integration
    def prepare(self, frame: RGBDFrame, number: int = 0) -> PreparedFrame:
        """Validate a frame completely and run the encoder; nothing is written.

        Args:
            frame: the frame.
            number: its position in the stream (names a frame without ``frame_id`` in errors).
        """
        if not isinstance(frame, RGBDFrame):
            raise InputError(
                f"FeatureField.integrate: expected an RGBDFrame, got {type(frame).__name__}"
            )
        who = f"frame {frame.frame_id!r}" if frame.frame_id else (f"frame #{number}")
        try:
            tsdf_fusion.check_frame(frame)
            cam = frame.camera
            validate_pose(cam.pose, "camera pose")
            validate_intrinsics(cam.intrinsics, cam.width, cam.height, "camera intrinsics")
            ccam, dcam = model_cameras(frame)
        except InputError as e:
            msg = str(e)
            raise InputError(msg if msg.startswith(who) else f"{who}: {msg}") from None
        rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb).astype(np.float32) / 255.0)
        rgb = rgb.permute(2, 0, 1).contiguous().to(self.device)
        encode = getattr(self.model, "encode", self.model.encoder)
        feats = encode(rgb[None])[0].float()
        if feats.ndim != 3 or feats.shape[0] != self.channels:
            raise InputError(f"{who}: the encoder gave features {tuple(feats.shape)}")
        if not torch.isfinite(feats).all():
            raise InputError(f"{who}: the encoder gave non-finite features")
        depth = torch.from_numpy(np.array(frame.depth, dtype=np.float32))
        tframe = RGBDFrame(
            frame.rgb,
            depth.numpy(),
            dcam,
            frame.frame_id,
            color_intrinsics=ccam.intrinsics if frame.color_intrinsics is not None else None,
        )
        return PreparedFrame(frame.frame_id or who, feats, rgb, depth, ccam, dcam, tframe)

    def fuse(self, prep: PreparedFrame) -> None:
        """Fuse a prepared frame: its features, then (with depth guidance) its depth and colour;
        mark the blocks that changed."""
        fb = self.feature_blocks(prep)
        db = self.depth_blocks(prep) if self.tsdf is not None else None
        self.reserve(fb, db)  # a storage that allocates refuses here, before any write
        self.fuse_features(prep, fb)
        if db is not None:
            self.fuse_depth(prep, db)

    # the storage layout: where a frame's blocks are and where their voxels are stored (a
    # sparse layout overrides these, :class:`uniffield.field.sparse.SparseStatistics`)
    def frame_blocks(
        self, camera: Camera, hw: tuple[int, int], depth_min: float, depth_max: float, bs: int
    ) -> Tensor:
        """``(B, 3)`` blocks of edge ``bs`` that may hold a voxel centre in the view."""
        return frustum_blocks(self.grid, camera, hw, depth_min, depth_max, bs, self.device)

    def feature_blocks(self, prep: PreparedFrame) -> Tensor:
        """The blocks a frame's features may reach (:attr:`block_size`)."""
        m, feats = self.model, prep.features
        hw = (int(feats.shape[1]), int(feats.shape[2]))
        return self.frame_blocks(prep.color_camera, hw, m.depth_min, m.depth_max, self.block_size)

    def depth_blocks(self, prep: PreparedFrame) -> Tensor:
        """The blocks (:data:`TSDF_BLOCK`) a frame's depth may reach."""
        dcam, m = prep.depth_camera, self.model
        hw = (dcam.height, dcam.width)
        return self.frame_blocks(dcam, hw, 0.0, m.depth_max + self.truncation, TSDF_BLOCK)

    def reserve(self, feature_blocks: Tensor, depth_blocks: Tensor | None) -> None:
        """Make room for a frame's blocks (the dense layout holds every voxel already)."""

    def block_voxels(self, blocks: Tensor, bs: int) -> tuple[Tensor, Tensor, Tensor | None]:
        """``(index, coords, inside)`` of the voxels of ``(B, 3)`` blocks, laid out as
        :func:`~uniffield.fusion.tsdf.block_voxel_coords` lays them: storage rows, integer
        voxel coordinates, and which exist (``None``: all)."""
        return tsdf_fusion.block_voxel_coords(blocks, bs, self.grid.dims)

    def flat(self) -> dict[str, Tensor | None]:
        """The storage as flat rows: ``count (N,)``, ``mean (N, C)``, ``m2 (N, G)``, ``tsdf``,
        ``weight (N,)``, ``color (3, N)`` (``None`` where absent)."""
        return {
            "count": self.count.view(-1),
            "mean": self.mean_vm.view(-1, self.channels),
            "m2": self.m2_vm.view(-1, self.groups),
            "tsdf": None if self.tsdf is None else self.tsdf.view(-1),
            "weight": None if self.weight is None else self.weight.view(-1),
            "color": None if self.color is None else self.color.view(3, -1),
        }

    def mark_hit(self, blocks: Tensor) -> None:
        """Mark ``(B, 3)`` blocks (of :attr:`block_size`) as changed."""
        self.dirty[blocks[:, 0], blocks[:, 1], blocks[:, 2]] = True

    def mark_dirty(self, index: Tensor) -> None:
        """Mark the blocks of the ``(K,)`` flat voxel indices as changed."""
        if index.numel():
            bc = voxel_coords(index, self.grid.dims) // self.block_size
            self.dirty[bc[:, 0], bc[:, 1], bc[:, 2]] = True

    def fuse_features(self, prep: PreparedFrame, blocks: Tensor | None = None) -> None:
        """The frame's encoder features into ``V_c`` and ``V_u`` (Welford, per group), over
        ``blocks`` (default :meth:`feature_blocks`)."""
        m, grid, dev = self.model, self.grid, self.device
        # channels-last storage: grid_sample's faster kernel, the same values
        feats = prep.features
        feat_hw = (int(feats.shape[1]), int(feats.shape[2]))
        cam = prep.color_camera
        bs = self.block_size
        if blocks is None:
            blocks = self.feature_blocks(prep)
        k = feature_intrinsics(cam, feat_hw, dev).float()
        flat = self.flat()
        count, mean, m2 = flat["count"], flat["mean"], flat["m2"]
        per = max(1, fuse_chunk(dev) // bs**3)
        for start in range(0, blocks.shape[0], per):
            chunk = blocks[start : start + per]
            index, coords, inside = self.block_voxels(chunk, bs)
            pts = coords_points_camera(grid, cam, coords, dev)
            proj = project_camera_points(pts, k, feat_hw, m.depth_min, m.depth_max)
            valid = proj.valid if inside is None else proj.valid & inside
            sel = valid.nonzero().squeeze(1)
            idx = index.index_select(0, sel)
            values = sample_features(feats, proj.uv.index_select(0, sel))
            welford_group_update(count, mean, m2, idx, values)
            self.mark_blocks(chunk, valid)

    def mark_blocks(self, blocks: Tensor, changed: Tensor) -> None:
        """Mark as changed the ``(B, 3)`` blocks (of :attr:`block_size`) whose voxels, laid out
        as :func:`~uniffield.fusion.tsdf.block_voxel_coords` lays them, have a ``changed``
        ``(B * bs^3,)`` entry."""
        self.mark_hit(blocks[changed.view(blocks.shape[0], -1).any(dim=1)])

    def depth_frame(self, prep: PreparedFrame) -> tsdf_fusion.FusionFrame:
        """The frame's depth prepared for the TSDF fusion."""
        return tsdf_fusion.prepare_frame(
            prep.tsdf_frame, self.device, TSDF_DEPTH_MIN, self.model.depth_max
        )

    def depth_chunks(
        self, ff: tsdf_fusion.FusionFrame, blocks: Tensor
    ) -> Iterator[tuple[Tensor, Tensor]]:
        """``(chunk, points)``: the ``(B, 3)`` blocks (:data:`TSDF_BLOCK`) in fusion steps, and
        their voxel centres ``(B * bs^3, 3)`` in the camera frame of ``ff``."""
        bs, dev = TSDF_BLOCK, self.device
        a, b = tsdf_fusion.index_to_camera(self.grid, ff.world_to_camera)
        per = max(1, fuse_chunk(dev) // bs**3)
        local = tsdf_fusion.block_offsets(bs, dev).float()[None]  # offsets inside a block
        for start in range(0, blocks.shape[0], per):
            chunk = blocks[start : start + per]
            base = (chunk * bs).float()[:, None, :]
            yield chunk, tsdf_fusion.voxel_camera_points(base, local, a, b).view(-1, 3)

    def fuse_depth(
        self,
        prep: PreparedFrame,
        blocks: Tensor | None = None,
        ff: tsdf_fusion.FusionFrame | None = None,
    ) -> None:
        """The frame's depth (and colour) into ``V_d``, over ``blocks`` (default
        :meth:`depth_blocks`); ``ff``: its :meth:`depth_frame` when the caller has it."""
        assert self.tsdf is not None and self.weight is not None
        trunc_m = self.truncation
        bs = TSDF_BLOCK
        if blocks is None:
            blocks = self.depth_blocks(prep)
        if ff is None:
            ff = self.depth_frame(prep)
        flat = self.flat()
        tsdf, weight, color = flat["tsdf"], flat["weight"], flat["color"]
        assert tsdf is not None and weight is not None
        for chunk, pts in self.depth_chunks(ff, blocks):
            index, _, inside = self.block_voxels(chunk, bs)
            before = weight.index_select(0, index)
            tsdf_fusion.integrate_voxels(
                tsdf, weight, color, index, pts, ff, trunc_m, math.inf, inside
            )
            changed = weight.index_select(0, index) != before
            if inside is not None:
                changed &= inside
            if bs == self.block_size:
                self.mark_blocks(chunk, changed)
            else:
                self.mark_dirty(index[changed])

    # ------------------------------------------------------------------ the input volumes
    def input_volumes(
        self, lo: Sequence[int] | None = None, hi: Sequence[int] | None = None
    ) -> Tensor:
        """``[V_c, V_d, V_u]`` ``(1, in_channels, x, y, z)`` float32 of the box ``[lo, hi)``
        (default the whole grid), as :meth:`UniFFieldModel.input_volumes` lays them out."""
        lo = (0, 0, 0) if lo is None else tuple(int(v) for v in lo)
        hi = self.grid.dims if hi is None else tuple(int(v) for v in hi)
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        cs = (slice(None), *sl)
        return self.assemble(
            self.count[sl],
            self.mean[cs],
            self.m2[cs],
            None if self.tsdf is None else self.tsdf[sl],
            None if self.weight is None else self.weight[sl],
            None if self.color is None else self.color[cs],
        )

    def assemble(
        self,
        count: Tensor,
        mean: Tensor,
        m2: Tensor,
        tsdf: Tensor | None,
        weight: Tensor | None,
        color: Tensor | None,
    ) -> Tensor:
        """The model's input volumes ``(1, in_channels, x, y, z)`` float32 of a box's raw
        statistics (``count (x, y, z)``, ``mean (C, ...)``, ``m2 (G, ...)``, ``tsdf``,
        ``weight``, ``color (3, ...)``)."""
        parts = [mean.float()]
        if tsdf is not None:
            from uniffield.model import guidance_tsdf

            assert weight is not None
            seen = (weight > 0)[None]
            m = self.model
            parts.append(
                guidance_tsdf(
                    tsdf.float()[None], seen, count > 0, m.unobserved_tsdf, m.occluded_tsdf
                )
            )
            if color is not None:
                col = color.float()
                parts.append(torch.where(seen, col, torch.full_like(col, 0.5)))
        var = group_variance(count, m2, self.channels // self.groups)
        parts += [torch.log1p(count)[None], var]
        if getattr(self.model, "weight_channels", 0):
            assert weight is not None
            parts.append(weight.float()[None])
        return torch.cat(parts, dim=0)[None]
