"""The incremental UniFField feature field: integrate frames one by one, query, render, mesh, save.

:class:`FeatureField` holds a trained :class:`~uniffield.model.UniFFieldModel` and the running
statistics the model's input volumes are made of, over one :class:`~uniffield.types.VoxelGrid`:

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
  the input volumes are assembled.

Exactness: the statistics equal what :meth:`UniFFieldModel.input_volumes` computes from the same
frames in one batch, to float32 rounding (the TSDF bit for bit). The field builds its cameras as the
training pipeline does (:func:`uniffield.training.data.frames_tensors` rounds intrinsics and poses
to float32, :func:`uniffield.model.frame_cameras` turns them back into cameras; the depth camera is
the colour camera scaled to the depth image, as in :func:`uniffield.model.fuse_depth`), so every
voxel centre projects to the same pixel in both paths. ``V_psi`` is the refiner's output on these
volumes (:meth:`UniFFieldModel.refine`, model in eval mode).

Refinement modes
----------------
``mode="lazy"`` (the default, exact): :meth:`FeatureField.refined` re-runs the refiner only where
the inputs changed since the last refinement. :meth:`FeatureField.integrate` marks the
``block_size``:sup:`3` input blocks whose statistics it changed (voxels in the frame's view); an
output voxel depends on the inputs within the refiner's ``receptive_radius`` ``R``, so an output
chunk (``chunk`` voxels per axis, origins on multiples of the refiner's ``multiple_of``; by
default chosen by :func:`auto_chunk` for the memory bound ``max_window_voxels``) is dirty when a
dirty block lies within ``R`` of it. Each dirty chunk is refined over a window that adds a
halo of ``R`` rounded up to ``multiple_of`` voxels on every side (clipped to the grid), and its
interior is written back; with a local refiner (:attr:`UNet3D.local`, batch norm in eval mode)
that is exactly the full-volume result. Runs of dirty chunks along X share one window while it
stays under ``max_window_voxels``. :attr:`FeatureField.last_refined_chunks` counts the chunks the
last refinement recomputed.

``mode="average"`` (the paper's incremental inference): every batch of ``average_batch`` frames
(default 1: every frame) is refined on its own, from the input volumes of that batch alone, over
the region it observes, and ``V_psi`` is the running average, per voxel, of these per-batch
volumes over the batches that observed the voxel (voxels never observed hold the refiner's
response to an empty neighbourhood). Batches are refined when they are full and before any query
(a partial batch is then refined as it is). This is not the refinement of the accumulated
statistics, so it is not comparable with ``lazy``; it is what a model trained on ``M_ref`` frames
sees when run per batch of ``M_ref`` frames. The running statistics are kept in both modes.

Memory (dense volumes, bytes per voxel, ``C`` feature channels, ``G`` indicator groups,
``C_psi`` channels of ``V_psi``, ``b`` bytes of the storage ``dtype``): feature mean ``C b``, group
``M2`` and count ``4 (G + 1)`` (float32), TSDF ``b`` and weight ``4``, colour ``3 b`` (only with
``guidance_prior``), ``V_psi`` ``C_psi b'`` (``refined_dtype``, default ``dtype``); ``average``
mode adds a float32 weight; the decoded-TSDF cache (:meth:`FeatureField.decoded_tsdf`, made on
the first mesh or fast render) adds 4. Refinement adds one window's input and activations (see
:data:`DEFAULT_MAX_WINDOW_VOXELS`); query, render and mesh work in chunks of ``query_chunk``
points. Measured on the CPU at 400 x 400 x 104 voxels, 32 feature channels, a 36-channel
``V_psi`` (guidance prior) and float16 storage: 156 bytes per voxel (2.6 GB), 3.7 GB peak resident
memory through integration, full and lazy refinement (shipped-size U-Net), query and mesh; float32
storage needs 300 bytes per voxel (5.0 GB).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.eval.images import colormap
from uniffield.fusion import tsdf as tsdf_fusion
from uniffield.fusion.features import (
    block_voxels,
    feature_intrinsics,
    project_camera_points,
    sample_features,
    visible_blocks,
    voxel_coords,
    voxel_points_camera,
)
from uniffield.types import Camera, Mesh, RGBDFrame, VoxelGrid, validate_intrinsics, validate_pose

#: Format tag of the files :meth:`FeatureField.save` writes.
FIELD_FORMAT = "uniffield-field-1"
#: Largest output chunk edge ``chunk="auto"`` picks, voxels.
MAX_AUTO_CHUNK = 128
#: Default bound on the voxels of one refinement window: ``chunk="auto"`` picks the largest chunk
#: whose window fits, and merged runs of chunks stay below it. The refiner's peak memory is about
#: 1.1 KB per window voxel for the paper's U-Net (32 base channels, depth 3) and 0.3-0.45 KB for
#: the shipped one (8, depth 2), plus the window's float32 input.
DEFAULT_MAX_WINDOW_VOXELS = 1_600_000
#: Points per batch in :meth:`FeatureField.query` (and mesh colouring).
DEFAULT_QUERY_CHUNK = 1 << 15
#: Voxels per step of the frame fusion (bounds temporary memory).
FUSE_CHUNK = 1 << 18
#: ``depth_min`` of the TSDF fusion: :func:`uniffield.model.fuse_depth` uses the backend default.
TSDF_DEPTH_MIN = 0.1
#: Block edge of the TSDF fusion's voxel-centre decomposition (as in ``integrate_reference``).
TSDF_BLOCK = 8
#: Slack of the frustum culling, in voxels: blocks this close outside a frustum plane are still
#: visited (the per-voxel test decides), so float32 rounding never drops an observation.
CULL_SLACK = 0.01
#: The layers :meth:`FeatureField.render` returns by default.
RENDER_LAYERS = ("rgb", "depth", "feature", "u_rgb", "u_feature", "u_tsdf")
#: Mesh colourings by a field output: name -> query output.
MESH_COLORS = {
    "rgb": "rgb",
    "u_rgb": "rgb_logvar",
    "u_feature": "feature_logvar",
    "u_tsdf": "tsdf_logvar",
}
MODES = ("lazy", "average")
#: The head a render layer needs (the fast renderer decodes only those; the TSDF always runs).
HEAD_OF_LAYER = {"rgb": "rgb", "u_rgb": "rgb", "feature": "feature", "u_feature": "feature"}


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
    """One observation per indexed voxel into flat running statistics with per-group ``M2``.

    ``n <- n + 1``, ``delta = x - mean``, ``mean <- mean + delta / n`` and, per group ``g`` of
    contiguous channels, ``m2_g <- m2_g + sum_{c in g} delta_c (x_c - mean_new_c)`` (Welford's
    update summed over the group: exact). Float32 arithmetic, stored in the volumes' dtypes.

    Args:
        count: ``(N,)`` float32 counts.
        mean: ``(C, N)`` running means.
        m2: ``(G, N)`` float32 per-group sums of squared deviations (``C % G == 0``).
        index: ``(K,)`` int64 distinct voxel indices.
        values: ``(K, C)`` the observations.
    """
    if index.numel() == 0:
        return
    c, g = mean.shape[0], m2.shape[0]
    n = count[index] + 1.0  # [K]
    mu = mean[:, index].float()  # [C, K]
    x = values.T.float()
    delta = x - mu
    mu_new = mu + delta / n
    inc = (delta * (x - mu_new)).view(g, c // g, -1).sum(dim=1)  # [G, K]
    m2[:, index] = m2[:, index] + inc
    mean[:, index] = mu_new.to(mean.dtype)
    count[index] = n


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


def axis_chunks(n: int, size: int) -> list[tuple[int, int]]:
    """``[lo, hi)`` chunks of ``size`` covering ``[0, n)`` (the last one may be shorter)."""
    return [(o, min(o + size, n)) for o in range(0, n, size)]


def _axis_cost(d: int, c: int, halo: int) -> tuple[int, int]:
    """``(sum, max)`` of the window extents of the chunks of edge ``c`` along an axis of ``d``."""
    ext = [min(d, hi + halo) - max(0, lo - halo) for lo, hi in axis_chunks(d, c)]
    return sum(ext), max(ext)


def auto_chunk(
    dims: Sequence[int], multiple_of: int, halo: int, max_window_voxels: int
) -> tuple[int, int, int]:
    """The chunk edges (per axis, multiples of ``multiple_of`` or the whole axis, at most
    :data:`MAX_AUTO_CHUNK` otherwise) that refine the whole grid with the fewest window voxels
    while every window (chunk plus ``halo`` on each side, clipped) holds at most
    ``max_window_voxels``; the smallest windows possible when none does."""
    cands = []
    for d in dims:
        top = min(d, max(multiple_of, MAX_AUTO_CHUNK))
        step = multiple_of * max(1, math.ceil(top / multiple_of / 32))  # <= 33 candidates
        edges = {d, *range(step, top + 1, step)}
        cands.append([(c, *_axis_cost(d, c, halo)) for c in sorted(edges)])
    best: tuple[tuple[int, int], tuple[int, int, int]] | None = None
    fallback: tuple[int, tuple[int, int, int]] | None = None
    for cx, sx, mx in cands[0]:
        for cy, sy, my in cands[1]:
            for cz, sz, mz in cands[2]:
                chunk, peak = (cx, cy, cz), mx * my * mz
                if fallback is None or peak < fallback[0]:
                    fallback = (peak, chunk)
                if peak <= max_window_voxels:
                    key = (sx * sy * sz, -(cx * cy * cz))
                    if best is None or key < best[0]:
                        best = (key, chunk)
    assert fallback is not None
    return best[1] if best is not None else fallback[1]


@dataclass(frozen=True)
class _Prepared:
    """A validated frame with its encoder features (what both refinement modes need)."""

    frame_id: str
    features: Tensor  # [C, h, w] float32
    rgb: Tensor  # [3, H, W] float32 in [0, 1]
    depth: Tensor  # [H_d, W_d] float32 metres
    color_camera: Camera
    depth_camera: Camera
    tsdf_frame: RGBDFrame


@dataclass(frozen=True)
class Window:
    """One refinement: the output box (written back) and the input window around it.

    Attributes:
        out_lo, out_hi: ``(3,)`` voxel bounds ``[lo, hi)`` of the outputs.
        win_lo, win_hi: ``(3,)`` bounds of the input window (outputs plus halo, clipped).
        chunks: output chunks the box holds.
    """

    out_lo: tuple[int, int, int]
    out_hi: tuple[int, int, int]
    win_lo: tuple[int, int, int]
    win_hi: tuple[int, int, int]
    chunks: int

    def slices(self, lo: Sequence[int], hi: Sequence[int]) -> tuple[slice, slice, slice]:
        return tuple(slice(a, b) for a, b in zip(lo, hi))  # type: ignore[return-value]

    @property
    def window(self) -> tuple[slice, slice, slice]:
        return self.slices(self.win_lo, self.win_hi)

    @property
    def output(self) -> tuple[slice, slice, slice]:
        return self.slices(self.out_lo, self.out_hi)

    @property
    def interior(self) -> tuple[slice, slice, slice]:
        """The outputs inside the window's own coordinates."""
        lo, hi, w = self.out_lo, self.out_hi, self.win_lo
        return tuple(slice(lo[i] - w[i], hi[i] - w[i]) for i in range(3))  # type: ignore[return-value]

    @property
    def voxels(self) -> int:
        return int(np.prod([b - a for a, b in zip(self.win_lo, self.win_hi)]))


# ----------------------------------------------------------------------------- the field
def _check_mesh_color(color: object) -> None:
    """Refuse an unknown colouring name (:meth:`FeatureField.mesh`, before marching cubes)."""
    if isinstance(color, str) and color not in MESH_COLORS:
        raise InputError(
            f"FeatureField.mesh: color must be one of {sorted(MESH_COLORS)}, an array or a "
            f"callable; got {color!r}"
        )


class FeatureField:
    """An uncertainty-aware feature field built incrementally from posed RGB-D frames.

    Args:
        model: a trained :class:`~uniffield.model.UniFFieldModel`; it is moved to ``device`` and
            put in eval mode (dropout off, batch-norm running statistics).
        grid: the voxel grid of the field.
        mode: ``"lazy"`` (exact, default) or ``"average"`` (the paper's per-batch average); see
            the module docstring.
        chunk: output chunk edge of the lazy refinement, voxels (an int or ``(X, Y, Z)``; rounded
            up to the refiner's ``multiple_of``); ``"auto"`` (default): the edges that refine the
            whole grid with the fewest window voxels while a window, halo included, holds at
            most ``max_window_voxels`` (:func:`auto_chunk`; the whole grid when it fits);
            ``None``: the whole grid in one window. Along an axis where every window would
            span the whole axis anyway, one chunk spans it.
        dtype: storage dtype of the feature mean, TSDF and colour volumes (float32 default;
            float16 halves them). Counts, weights and ``M2`` are always float32.
        refined_dtype: storage dtype of ``V_psi`` (default ``dtype``).
        device: torch device of the volumes and the model.
        config: the training config of the model (:attr:`UniFFieldModule.config`), needed by
            :meth:`save`; :meth:`from_checkpoint` sets it.
        block_size: edge of the blocks of frustum culling and change tracking, voxels.
        max_window_voxels: bound on a refinement window, voxels (bounds the refiner's memory;
            see :data:`DEFAULT_MAX_WINDOW_VOXELS`). A single chunk's window may exceed it when
            even the smallest chunk's does (the halo alone).
        query_chunk: points per batch in :meth:`query`.
        average_batch: frames per refined batch in ``"average"`` mode.

    >>> box = ([0, 0, 0], [4, 4, 2.5])
    >>> field = FeatureField.from_checkpoint("model.ckpt", bounds=box)  # doctest: +SKIP
    >>> field.integrate(frame)  # doctest: +SKIP
    >>> field.query(np.zeros((5, 3)))["tsdf"].shape  # doctest: +SKIP
    (5, 1)
    """

    def __init__(
        self,
        model: Any,
        grid: VoxelGrid,
        *,
        mode: str = "lazy",
        chunk: int | Sequence[int] | str | None = "auto",
        dtype: torch.dtype = torch.float32,
        refined_dtype: torch.dtype | None = None,
        device: str | torch.device = "cpu",
        config: dict[str, Any] | None = None,
        block_size: int = 8,
        max_window_voxels: int = DEFAULT_MAX_WINDOW_VOXELS,
        query_chunk: int = DEFAULT_QUERY_CHUNK,
        average_batch: int = 1,
    ) -> None:
        from uniffield.model import UniFFieldModel

        if not isinstance(model, UniFFieldModel):
            raise InputError(f"FeatureField: model must be a UniFFieldModel, got {type(model)}")
        if not isinstance(grid, VoxelGrid):
            raise InputError(f"FeatureField: grid must be a VoxelGrid, got {type(grid).__name__}")
        if mode not in MODES:
            raise InputError(f"FeatureField: mode must be one of {list(MODES)}, got {mode!r}")
        for name, v in (
            ("block_size", block_size),
            ("max_window_voxels", max_window_voxels),
            ("query_chunk", query_chunk),
            ("average_batch", average_batch),
        ):
            if int(v) < 1:
                raise InputError(f"FeatureField: {name} must be >= 1, got {v}")
        for name, dt in (("dtype", dtype), ("refined_dtype", refined_dtype or dtype)):
            if not (isinstance(dt, torch.dtype) and dt.is_floating_point):
                raise InputError(f"FeatureField: {name} must be a float torch dtype, got {dt}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.grid = grid
        self.mode = mode
        self.dtype = dtype
        self.refined_dtype = refined_dtype or dtype
        self.config = config
        self.block_size = int(block_size)
        self.max_window_voxels = int(max_window_voxels)
        self.query_chunk = int(query_chunk)
        self.average_batch = int(average_batch)

        m = self.model
        self.channels = int(m.encoder.out_channels)  # type: ignore[arg-type]
        self.groups = int(m.indicator_groups)
        if self.channels % self.groups:
            raise InputError(
                f"FeatureField: indicator_groups={self.groups} must divide the encoder's "
                f"{self.channels} channels"
            )
        refiner = m.refiner
        self.multiple_of = int(getattr(refiner, "multiple_of", 1))
        radius = getattr(refiner, "receptive_radius", None)
        local = bool(getattr(refiner, "local", radius is not None))
        #: receptive radius of the refiner, voxels (``None``: not local, refined as a whole)
        self.receptive_radius: int | None = int(radius) if radius is not None and local else None
        mo = self.multiple_of
        self.halo = 0 if self.receptive_radius is None else -(-self.receptive_radius // mo) * mo
        self.chunk = self._chunk_dims(chunk)

        dims, dev = grid.dims, self.device
        f32 = torch.float32
        self._mean = torch.zeros((self.channels, *dims), dtype=dtype, device=dev)
        self._m2 = torch.zeros((self.groups, *dims), dtype=f32, device=dev)
        self._count = torch.zeros(dims, dtype=f32, device=dev)
        self._tsdf = self._weight = self._color = None
        if m.depth_guidance:
            self._tsdf = torch.ones(dims, dtype=dtype, device=dev)
            self._weight = torch.zeros(dims, dtype=f32, device=dev)
            if m.guidance_prior:
                self._color = torch.zeros((3, *dims), dtype=dtype, device=dev)
        nb = tuple(math.ceil(s / self.block_size) for s in dims)
        #: input blocks changed since the last refinement (lazy mode)
        self._dirty = torch.ones(nb, dtype=torch.bool, device=dev)
        self._refined: Tensor | None = None
        self._avg_weight: Tensor | None = None
        self._pending: list[_Prepared] = []
        #: the decoded TSDF at the voxel centres (mesh, fast rendering), and its stale chunks
        self._tsdf_cache: Tensor | None = None
        self._cache_stale = torch.ones(self._chunk_grid(), dtype=torch.bool)
        #: frames integrated so far
        self.frames_integrated = 0
        #: output chunks recomputed by the last refinement, and in total
        self.last_refined_chunks = 0
        self.total_refined_chunks = 0
        #: refinement windows run by the last refinement
        self.last_refined_windows = 0
        if mode == "average":
            self._refined = self._empty_response().to(self.refined_dtype)
            self._avg_weight = torch.zeros(dims, dtype=f32, device=dev)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        grid: VoxelGrid | None = None,
        bounds: tuple[Any, Any] | None = None,
        voxel_size: float | None = None,
        **kw: Any,
    ) -> FeatureField:
        """A field of a trained checkpoint (``uniffield train``'s ``.ckpt``).

        Args:
            path: the checkpoint (:func:`uniffield.training.checkpoint.load_module`).
            grid: the grid; or
            bounds: ``(lower, upper)`` world corners, metres: the grid covers them at
                ``voxel_size`` (default the checkpoint's ``data.voxel_size``), dims rounded up to
                the refiner's ``multiple_of``, voxel centres on the ``voxel_size`` lattice.
            voxel_size: metres, with ``bounds``.
            kw: :class:`FeatureField` keyword arguments (``mode``, ``chunk``, ``dtype``...).

        Raises:
            InputError: an unreadable checkpoint, or not exactly one of ``grid`` and ``bounds``.
        """
        from uniffield.training.checkpoint import load_module

        if (grid is None) == (bounds is None):
            raise InputError("FeatureField.from_checkpoint: give either grid or bounds")
        module = load_module(path)
        model = module.model
        if grid is None:
            assert bounds is not None
            if voxel_size is None:
                try:
                    voxel_size = float(module.config["data"]["voxel_size"])
                except (KeyError, TypeError):
                    raise InputError(
                        f"{path}: the checkpoint's config has no data.voxel_size; pass voxel_size"
                    ) from None
            mo = int(getattr(model.refiner, "multiple_of", 1))
            grid = VoxelGrid.from_bounds(bounds[0], bounds[1], float(voxel_size), mo, align=True)
        kw.setdefault("config", module.config)
        return cls(model, grid, **kw)

    def _chunk_dims(self, chunk: int | Sequence[int] | str | None) -> tuple[int, int, int]:
        dims = self.grid.dims
        if chunk is None or self.receptive_radius is None:
            return dims
        if isinstance(chunk, str):
            if chunk != "auto":
                raise InputError(f'FeatureField: chunk must be a number, "auto" or None: {chunk!r}')
            return auto_chunk(dims, self.multiple_of, self.halo, self.max_window_voxels)
        scalar = isinstance(chunk, (int, np.integer))
        c = [int(chunk)] * 3 if scalar else [int(v) for v in chunk]  # type: ignore[arg-type, union-attr]
        if len(c) != 3 or min(c) < 1:
            raise InputError(f"FeatureField: chunk must be >= 1 or 3 such numbers, got {chunk}")
        mo, h = self.multiple_of, self.halo
        out = []
        for v, d in zip(c, dims):
            v = min(-(-v // mo) * mo, d)
            # one chunk along an axis where every chunk's window would span the whole axis
            whole = (math.ceil(d / v) - 1) * v <= h and v + h >= d
            out.append(d if whole else v)
        return tuple(out)  # type: ignore[return-value]

    def _chunk_grid(self) -> tuple[int, int, int]:
        return tuple(math.ceil(d / c) for d, c in zip(self.grid.dims, self.chunk))  # type: ignore[return-value]

    def _chunk_box(self, ix: int, iy: int, iz: int) -> tuple[slice, slice, slice]:
        return tuple(  # type: ignore[return-value]
            slice(i * c, min((i + 1) * c, d))
            for i, c, d in zip((ix, iy, iz), self.chunk, self.grid.dims)
        )

    # ------------------------------------------------------------------ properties
    @property
    def truncation(self) -> float:
        """TSDF truncation distance, metres (what the renderer needs)."""
        return float(self.model.truncation) * self.grid.voxel_size

    @property
    def observed_fraction(self) -> float:
        """Fraction of the grid's voxels seen by at least one frame."""
        return float((self._count > 0).float().mean())

    @property
    def num_chunks(self) -> int:
        """Output chunks of the lazy refinement."""
        return int(np.prod(self._chunk_grid()))

    def _tensors(self) -> dict[str, Tensor]:
        t = {"mean": self._mean, "m2": self._m2, "count": self._count, "dirty": self._dirty}
        for k, v in (
            ("tsdf", self._tsdf),
            ("weight", self._weight),
            ("color", self._color),
            ("refined", self._refined),
            ("avg_weight", self._avg_weight),
            ("tsdf_cache", self._tsdf_cache),
        ):
            if v is not None:
                t[k] = v
        return t

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the field's volumes (the model's weights not included)."""
        return sum(v.numel() * v.element_size() for v in self._tensors().values())

    @property
    def bytes_per_voxel(self) -> float:
        return self.memory_bytes / self.grid.num_voxels

    def stats(self) -> dict[str, Any]:
        """A summary: frames, observed fraction, memory, refinement counters."""
        return {
            "frames_integrated": self.frames_integrated,
            "observed_fraction": self.observed_fraction,
            "memory_bytes": self.memory_bytes,
            "bytes_per_voxel": self.bytes_per_voxel,
            "grid_dims": list(self.grid.dims),
            "voxel_size": self.grid.voxel_size,
            "mode": self.mode,
            "dtype": str(self.dtype).replace("torch.", ""),
            "chunks": self.num_chunks,
            "dirty_chunks": len(self._dirty_chunk_list()) if self.mode == "lazy" else 0,
            "pending_frames": len(self._pending),
            "last_refined_chunks": self.last_refined_chunks,
            "total_refined_chunks": self.total_refined_chunks,
        }

    def __repr__(self) -> str:
        return (
            f"FeatureField(grid={self.grid.dims} @ {self.grid.voxel_size} m, mode={self.mode!r}, "
            f"frames={self.frames_integrated}, {self.memory_bytes / 1e6:.1f} MB)"
        )

    # ------------------------------------------------------------------ integration
    def _prepare(self, frame: RGBDFrame) -> _Prepared:
        """Validate a frame completely and run the encoder; nothing is written."""
        if not isinstance(frame, RGBDFrame):
            raise InputError(
                f"FeatureField.integrate: expected an RGBDFrame, got {type(frame).__name__}"
            )
        who = (
            f"frame {frame.frame_id!r}" if frame.frame_id else (f"frame #{self.frames_integrated}")
        )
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
        feats = self.model.encoder(rgb[None])[0].float()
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
        return _Prepared(frame.frame_id or who, feats, rgb, depth, ccam, dcam, tframe)

    @torch.no_grad()
    def integrate(self, frame: RGBDFrame) -> None:
        """Fuse one frame: its encoder features into the feature statistics, its depth (and colour)
        into the TSDF; mark what changed for the lazy refinement.

        Args:
            frame: an :class:`RGBDFrame` (rgb ``(H, W, 3)`` uint8, depth ``(H_d, W_d)`` metres).

        Raises:
            InputError: naming the frame, for a malformed frame (shapes, dtypes, negative depth,
                a pose or intrinsics that are not finite or not rigid); the field is unchanged.
        """
        prep = self._prepare(frame)
        self._fuse_features(prep)
        if self._tsdf is not None:
            self._fuse_depth(prep)
        self.frames_integrated += 1
        if self.mode == "average":
            if self._pending and (
                self._pending[0].rgb.shape != prep.rgb.shape
                or self._pending[0].depth.shape != prep.depth.shape
            ):
                self._flush_average()
            self._pending.append(prep)
            if len(self._pending) >= self.average_batch:
                self._flush_average()

    def _mark_dirty(self, index: Tensor) -> None:
        if index.numel():
            bc = voxel_coords(index, self.grid.dims) // self.block_size
            self._dirty[bc[:, 0], bc[:, 1], bc[:, 2]] = True

    def _fuse_features(self, prep: _Prepared) -> None:
        m, grid, dev = self.model, self.grid, self.device
        feats = prep.features
        feat_hw = (int(feats.shape[1]), int(feats.shape[2]))
        cam = prep.color_camera
        bs = self.block_size
        blocks = frustum_blocks(grid, cam, feat_hw, m.depth_min, m.depth_max, bs, dev)
        k = feature_intrinsics(cam, feat_hw, dev).float()
        count, mean = self._count.view(-1), self._mean.view(self.channels, -1)
        m2 = self._m2.view(self.groups, -1)
        per = max(1, FUSE_CHUNK // bs**3)
        for start in range(0, blocks.shape[0], per):
            index = block_voxels(blocks[start : start + per], bs, grid.dims)
            pts = voxel_points_camera(grid, cam, index, dev)
            proj = project_camera_points(pts, k, feat_hw, m.depth_min, m.depth_max)
            sel = proj.valid.nonzero().squeeze(1)
            idx = index[sel]
            welford_group_update(count, mean, m2, idx, sample_features(feats, proj.uv[sel]))
            self._mark_dirty(idx)

    def _fuse_depth(self, prep: _Prepared) -> None:
        assert self._tsdf is not None and self._weight is not None
        m, grid, dev = self.model, self.grid, self.device
        ff = tsdf_fusion.prepare_frame(prep.tsdf_frame, dev, TSDF_DEPTH_MIN, m.depth_max)
        trunc_m = self.truncation
        dcam = prep.depth_camera
        hw = (dcam.height, dcam.width)
        bs = TSDF_BLOCK
        blocks = frustum_blocks(grid, dcam, hw, 0.0, m.depth_max + trunc_m, bs, dev)
        a, b = tsdf_fusion.index_to_camera(grid, ff.world_to_camera)
        tsdf, weight = self._tsdf.view(-1), self._weight.view(-1)
        color = None if self._color is None else self._color.view(3, -1)
        per = max(1, FUSE_CHUNK // bs**3)
        for start in range(0, blocks.shape[0], per):
            index = block_voxels(blocks[start : start + per], bs, grid.dims)
            coords = voxel_coords(index, grid.dims)
            base = torch.div(coords, bs, rounding_mode="floor") * bs
            pts = tsdf_fusion.voxel_camera_points(base.float(), (coords - base).float(), a, b)
            before = weight[index].clone()
            tsdf_fusion.integrate_voxels(tsdf, weight, color, index, pts, ff, trunc_m, math.inf)
            self._mark_dirty(index[weight[index] != before])

    # ------------------------------------------------------------------ refinement
    def input_volumes(
        self, lo: Sequence[int] | None = None, hi: Sequence[int] | None = None
    ) -> Tensor:
        """``[V_c, V_d, V_u]`` ``(1, in_channels, x, y, z)`` float32 of the box ``[lo, hi)``
        (default the whole grid), as :meth:`UniFFieldModel.input_volumes` lays them out."""
        lo = (0, 0, 0) if lo is None else tuple(int(v) for v in lo)
        hi = self.grid.dims if hi is None else tuple(int(v) for v in hi)
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        count = self._count[sl]
        parts = [self._mean[(slice(None), *sl)].float()]
        if self._tsdf is not None:
            from uniffield.model import guidance_tsdf

            assert self._weight is not None
            seen = (self._weight[sl] > 0)[None]
            m = self.model
            tsdf = self._tsdf[sl].float()[None]
            parts.append(guidance_tsdf(tsdf, seen, count > 0, m.unobserved_tsdf, m.occluded_tsdf))
            if self._color is not None:
                col = self._color[(slice(None), *sl)].float()
                parts.append(torch.where(seen, col, torch.full_like(col, 0.5)))
        var = group_variance(count, self._m2[(slice(None), *sl)], self.channels // self.groups)
        parts += [torch.log1p(count)[None], var]
        return torch.cat(parts, dim=0)[None]

    def _windows(self, dirty_chunks: Tensor) -> list[Window]:
        """Refinement windows for a ``(nx, ny, nz)`` bool mask of output chunks: runs of
        consecutive chunks along X merged while the window stays under the budget."""
        dims, ch, h = self.grid.dims, self.chunk, self.halo
        axes = [axis_chunks(d, c) for d, c in zip(dims, ch)]
        out: list[Window] = []

        def window(x0: int, x1: int, yc: tuple[int, int], zc: tuple[int, int], n: int) -> Window:
            olo, ohi = (x0, yc[0], zc[0]), (x1, yc[1], zc[1])
            wlo = tuple(max(0, v - h) for v in olo)
            whi = tuple(min(d, v + h) for v, d in zip(ohi, dims))
            return Window(olo, ohi, wlo, whi, n)  # type: ignore[arg-type]

        for iy, yc in enumerate(axes[1]):
            for iz, zc in enumerate(axes[2]):
                run: list[int] = []
                for ix in range(len(axes[0])):
                    if not bool(dirty_chunks[ix, iy, iz]):
                        if run:
                            out.append(
                                window(axes[0][run[0]][0], axes[0][run[-1]][1], yc, zc, len(run))
                            )
                            run = []
                        continue
                    if run:
                        w = window(axes[0][run[0]][0], axes[0][ix][1], yc, zc, len(run) + 1)
                        if w.voxels > self.max_window_voxels:
                            out.append(
                                window(axes[0][run[0]][0], axes[0][run[-1]][1], yc, zc, len(run))
                            )
                            run = []
                    run.append(ix)
                if run:
                    out.append(window(axes[0][run[0]][0], axes[0][run[-1]][1], yc, zc, len(run)))
        return out

    def _chunk_mask(self, blocks: Tensor, radius: int) -> Tensor:
        """``(nx, ny, nz)`` bool: output chunks within ``radius`` voxels of a marked block of the
        ``(bx, by, bz)`` bool block mask."""
        mats = []
        bs = self.block_size
        for d, c, nb in zip(self.grid.dims, self.chunk, blocks.shape):
            rows = []
            for lo, hi in axis_chunks(d, c):
                b0 = max(0, (lo - radius) // bs)
                b1 = min(nb, -(-(hi + radius) // bs))
                r = torch.zeros(nb, dtype=torch.float32, device=blocks.device)
                r[b0:b1] = 1.0
                rows.append(r)
            mats.append(torch.stack(rows))
        t = torch.einsum("ia,abc->ibc", mats[0], blocks.float())
        t = torch.einsum("jb,ibc->ijc", mats[1], t)
        t = torch.einsum("kc,ijc->ijk", mats[2], t)
        return t > 0

    def _dirty_chunk_list(self) -> Tensor:
        if self._refined is None:
            return torch.ones(self._chunk_grid(), dtype=torch.bool).nonzero()
        return self._chunk_mask(self._dirty, self.receptive_radius or 0).nonzero()

    def _run_windows(self, windows: list[Window], inputs: Callable[[Window], Tensor]) -> None:
        for w in windows:
            out = self.model.refine(inputs(w))[0]
            assert self._refined is not None
            self._refined[(slice(None), *w.output)] = out[(slice(None), *w.interior)].to(
                self.refined_dtype
            )

    def invalidate(self) -> None:
        """Mark every input block as changed: the next query refines (and decodes) the whole grid
        (e.g. after swapping the model's weights, or to time a full refinement)."""
        self._dirty.fill_(True)
        self._tsdf_cache = None

    @torch.no_grad()
    def refined(self) -> Tensor:
        """``V_psi`` ``(1, field_channels, X, Y, Z)``, brought up to date first.

        Lazy mode re-runs the refiner over the chunks whose inputs changed (module docstring);
        average mode refines the pending frames. The tensor is the field's own storage (in
        ``refined_dtype``): read it, do not write it.
        """
        self.model.eval()
        if self.mode == "average":
            self._flush_average()
            assert self._refined is not None
            return self._refined[None]
        full = self._refined is None
        if full:
            self._refined = torch.empty(
                (int(self.model.field_channels), *self.grid.dims),
                dtype=self.refined_dtype,
                device=self.device,
            )
            mask = torch.ones(self._chunk_grid(), dtype=torch.bool)
        elif not bool(self._dirty.any()):
            self.last_refined_chunks = self.last_refined_windows = 0
            return self._refined[None]  # type: ignore[index]
        else:
            mask = self._chunk_mask(self._dirty, self.receptive_radius or 0)
        mask = mask.cpu()
        windows = self._windows(mask)
        self._run_windows(windows, lambda w: self.input_volumes(w.win_lo, w.win_hi))
        self._dirty.zero_()
        self._cache_stale |= mask
        self.last_refined_chunks = sum(w.chunks for w in windows)
        self.last_refined_windows = len(windows)
        self.total_refined_chunks += self.last_refined_chunks
        return self._refined[None]  # type: ignore[index]

    def _empty_response(self) -> Tensor:
        """``(C_psi, X, Y, Z)`` filled with the refiner's output far inside an empty volume."""
        m = self.model
        side = [min(d, 2 * self.halo + self.multiple_of) for d in self.grid.dims]
        n_guide = int(m.guidance_channels)
        inp = torch.zeros((1, int(m.in_channels), *side), device=self.device)
        if n_guide:
            inp[:, self.channels] = m.unobserved_tsdf  # unobserved TSDF
            inp[:, self.channels + 1 : self.channels + n_guide] = 0.5  # unobserved colour
        with torch.no_grad():
            out = m.refine(inp)[0]
        centre = out[:, side[0] // 2, side[1] // 2, side[2] // 2]
        return centre[:, None, None, None].expand(-1, *self.grid.dims).contiguous()

    def _flush_average(self) -> None:
        """Refine the pending batch from its own input volumes and average it into ``V_psi``."""
        if not self._pending:
            return
        from uniffield.fusion.features import uncertainty_indicators
        from uniffield.model import backproject, fuse_depth

        batch, self._pending = self._pending, []
        m, grid, dev = self.model, self.grid, self.device
        feats = torch.stack([p.features for p in batch])
        cams = [p.color_camera for p in batch]
        rgb = torch.stack([p.rgb for p in batch])
        depth = torch.stack([p.depth for p in batch]).to(dev)
        seen = torch.zeros_like(self._dirty)
        for p in batch:
            hw = (int(p.features.shape[1]), int(p.features.shape[2]))
            bl = frustum_blocks(
                grid, p.color_camera, hw, m.depth_min, m.depth_max, self.block_size, dev
            )
            seen[bl[:, 0], bl[:, 1], bl[:, 2]] = True
        cmask = self._chunk_mask(seen, 0).cpu()
        windows = self._windows(cmask)
        self._cache_stale |= cmask

        def inputs(w: Window) -> tuple[Tensor, Tensor]:
            lo = grid.lower + np.asarray(w.win_lo) * grid.voxel_size
            dims = tuple(b - a for a, b in zip(w.win_lo, w.win_hi))
            sub = VoxelGrid(tuple(lo), grid.voxel_size, dims)  # type: ignore[arg-type]
            mean, var, count = backproject(feats, cams, sub, m.depth_min, m.depth_max)
            parts = [mean, uncertainty_indicators(count, var, self.groups)]
            if m.depth_guidance:
                trunc, dmax, prior = m.truncation, m.depth_max, m.guidance_prior
                u0, occ = m.unobserved_tsdf, m.occluded_tsdf
                guide = fuse_depth(rgb, depth, cams, sub, trunc, dmax, prior, u0, occ, count > 0)
                parts.insert(1, guide.to(dev))
            return torch.cat(parts, dim=0)[None], count

        assert self._refined is not None and self._avg_weight is not None
        for w in windows:
            inp, count = inputs(w)
            out = m.refine(inp)[0][(slice(None), *w.interior)].float()
            obs = count[w.interior] > 0
            wt = self._avg_weight[w.output]
            psi = self._refined[(slice(None), *w.output)].float()
            new = (psi * wt + out) / (wt + 1.0)
            self._refined[(slice(None), *w.output)] = torch.where(obs, new, psi).to(
                self.refined_dtype
            )
            self._avg_weight[w.output] = wt + obs.float()
        self.last_refined_chunks = sum(w.chunks for w in windows)
        self.last_refined_windows = len(windows)
        self.total_refined_chunks += self.last_refined_chunks

    # ------------------------------------------------------------------ decoding
    def _decode(
        self, z: Tensor, inside: Tensor | None = None, outputs: Sequence[str] | None = None
    ) -> dict[str, Tensor]:
        """The heads on unified features (the model's :meth:`decode` when it has one);
        ``outputs``: only these heads (and the TSDF), when the model supports it."""
        decode = getattr(self.model, "decode", None)
        if decode is not None:
            return decode(z, inside, outputs) if outputs is not None else decode(z, inside)
        from uniffield.model import prior_logits

        n_prior = int(self.model.prior_channels)
        prior = prior_logits(z[:, -n_prior:]) if n_prior else None
        out = {k: v for k, v in self.model.heads(z, prior).items() if v is not None}
        if inside is not None:
            keep = inside.reshape(-1, 1)
            out["tsdf"] = torch.where(keep, out["tsdf"], torch.ones_like(out["tsdf"]))
        return out

    def _decode_tsdf(self, z: Tensor, inside: Tensor | None = None) -> Tensor:
        """The TSDF ``(P, 1)`` of :meth:`_decode` (the model's cheap :meth:`decode_tsdf` when it
        has one)."""
        decode_tsdf = getattr(self.model, "decode_tsdf", None)
        if decode_tsdf is not None:
            return decode_tsdf(z, inside)
        return self._decode(z, inside)["tsdf"]

    def _sample(self, v_psi: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """Trilinear samples ``(P, C)`` float32 of a ``(C, X, Y, Z)`` volume of any float dtype at
        world points (8-corner gather; :func:`sample_volume`'s convention), and ``inside``."""
        grid = self.grid
        lower = torch.as_tensor(grid.lower, dtype=torch.float32, device=points.device)
        idx = (points.float() - lower) / grid.voxel_size - 0.5
        dims = torch.tensor(grid.dims, device=points.device)
        inside = ((idx >= -1e-5) & (idx <= (dims - 1).float() + 1e-5)).all(dim=-1)
        c = torch.minimum(idx.clamp(min=0), (dims - 1).float())
        i0 = torch.minimum(c.floor().long(), (dims - 2).clamp(min=0))
        f = (c - i0.float()).clamp(0, 1)
        flat = v_psi.reshape(v_psi.shape[0], -1)
        _, ny, nz = grid.dims
        z = torch.zeros(
            (points.shape[0], v_psi.shape[0]), dtype=torch.float32, device=points.device
        )
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    j = torch.minimum(i0 + torch.tensor([dx, dy, dz], device=i0.device), dims - 1)
                    wx = f[:, 0] if dx else 1 - f[:, 0]
                    wy = f[:, 1] if dy else 1 - f[:, 1]
                    wz = f[:, 2] if dz else 1 - f[:, 2]
                    lin = (j[:, 0] * ny + j[:, 1]) * nz + j[:, 2]
                    z += (wx * wy * wz)[:, None] * flat[:, lin].T.float()
        return z * inside[:, None].float(), inside

    def _features_fn(self, v_psi: Tensor) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        """``points (P, 3) -> (z (P, C) float32, inside (P,))`` of a ``(1, C, X, Y, Z)`` volume:
        the model's :meth:`field_features` for float32 storage, an 8-corner gather otherwise
        (``grid_sample`` would round the points to the storage dtype)."""
        features = getattr(self.model, "field_features", None)
        if v_psi.dtype == torch.float32 and features is not None:
            return features(v_psi, self.grid)
        return lambda points: self._sample(v_psi[0], points)

    def _field_fn_of(self, v_psi: Tensor) -> Callable[[Tensor], dict[str, Tensor]]:
        if v_psi.dtype == torch.float32:  # the model's own path (what training renders)
            return self.model.field(v_psi, self.grid)
        features = self._features_fn(v_psi)

        def fn(points: Tensor) -> dict[str, Tensor]:
            return self._decode(*features(points))

        return fn

    @torch.no_grad()
    def decoded_tsdf(self) -> Tensor:
        """The TSDF head at every voxel centre, ``(X, Y, Z)`` float32, kept up to date per chunk:
        only the chunks refined since the last call are decoded again (what :meth:`mesh` and
        the fast renderer use). The field's own storage: read it, do not write it."""
        v = self.refined()[0]
        if self._tsdf_cache is None:
            self._tsdf_cache = torch.ones(self.grid.dims, dtype=torch.float32, device=self.device)
            self._cache_stale.fill_(True)
        c = v.shape[0]
        for ix, iy, iz in self._cache_stale.nonzero().tolist():
            bx, by, bz = self._chunk_box(ix, iy, iz)
            step = max(1, self.query_chunk // ((by.stop - by.start) * (bz.stop - bz.start)))
            for x0 in range(bx.start, bx.stop, step):
                box = (slice(x0, min(x0 + step, bx.stop)), by, bz)
                z = v[(slice(None), *box)].reshape(c, -1).T.float()  # a voxel centre's value
                inside = torch.ones(z.shape[0], dtype=torch.bool, device=self.device)
                t = self._decode_tsdf(z, inside).float()
                self._tsdf_cache[box] = t.reshape(self._tsdf_cache[box].shape)
        self._cache_stale.zero_()
        return self._tsdf_cache

    @torch.no_grad()
    def _decoded_tsdf_at(self, mask: Tensor) -> Tensor:
        """The TSDF head at the voxel centres of ``mask`` ``(X, Y, Z)`` bool, +1 elsewhere: the
        values of :meth:`decoded_tsdf` where the mesh needs them. Read from the cache when it
        is up to date; otherwise only the masked voxels are decoded (the cache is left as is),
        so a mesh after new frames decodes what was observed, not the whole grid."""
        v = self.refined()[0]
        if self._tsdf_cache is not None and not self._cache_stale.any():
            return self._tsdf_cache
        out = torch.ones(self.grid.dims, dtype=torch.float32, device=self.device)
        flat = mask.to(self.device).reshape(-1).nonzero()[:, 0]
        c = v.shape[0]
        vv, oo = v.reshape(c, -1), out.view(-1)
        for idx in flat.split(self.query_chunk):
            z = vv[:, idx].T.float()
            inside = torch.ones(len(idx), dtype=torch.bool, device=self.device)
            oo[idx] = self._decode_tsdf(z, inside).float().reshape(-1)
        return out

    def split_field(self, outputs: Sequence[str] | None = None) -> Any:
        """The field as a :class:`uniffield.rendering.fast.SplitField` (trilinear features,
        decoders, the decoded-TSDF cache) on the up-to-date ``V_psi``; ``outputs``: decode only
        these heads (``"rgb"``, ``"feature"``; the TSDF always)."""
        from uniffield.rendering.fast import SplitField

        v = self.refined()

        def decode(z: Tensor, inside: Tensor | None = None) -> dict[str, Tensor]:
            return self._decode(z, inside, outputs)

        return SplitField(
            features=self._features_fn(v),
            decode=decode,
            decode_tsdf=self._decode_tsdf,
            tsdf_volume=self.decoded_tsdf(),
            grid=self.grid,
            truncation=self.truncation,
        )

    @property
    def field_fn(self) -> Callable[[Tensor], dict[str, Tensor]]:
        """The field as a function ``(P, 3)`` world points to the heads' outputs (``(P, C)``
        tensors), on the up-to-date ``V_psi``; what :meth:`VolSDFRenderer.render` calls."""
        return self._field_fn_of(self.refined())

    @torch.no_grad()
    def query(self, points: np.ndarray | Tensor) -> dict[str, Any]:
        """The field at world points.

        Args:
            points: ``(N, 3)`` world points, metres (numpy or torch).

        Returns:
            ``rgb`` (N, 3) in ``[0, 1]``, ``rgb_logvar`` (N, 1), ``feature`` (N, D) and
            ``feature_logvar`` (N, 1) when the model has a feature head, ``tsdf`` (N, 1) in
            ``[-1, 1]`` (+1 outside the grid) and ``tsdf_logvar`` (N, 1): float32 numpy arrays
            for numpy input, tensors on the field's device for tensor input.

        Raises:
            InputError: when ``points`` is not ``(N, 3)`` or holds non-finite values.
        """
        as_numpy = not isinstance(points, Tensor)
        try:
            p = torch.as_tensor(np.asarray(points) if as_numpy else points)
        except (TypeError, ValueError) as e:
            raise InputError(f"FeatureField.query: points must be an (N, 3) array ({e})") from None
        if p.ndim != 2 or p.shape[1] != 3 or p.dtype == torch.bool or p.is_complex():
            raise InputError(f"FeatureField.query: points must be (N, 3), got {tuple(p.shape)}")
        p = p.to(self.device, torch.float32)
        if not torch.isfinite(p).all():
            raise InputError("FeatureField.query: points contain NaN or inf values")
        fn = self.field_fn
        parts: dict[str, list[Tensor]] = {}
        for start in range(0, p.shape[0], self.query_chunk):
            for k, v in fn(p[start : start + self.query_chunk]).items():
                parts.setdefault(k, []).append(v.float())
        if not parts:  # no points: run once on nothing to learn the keys and widths
            parts = {k: [v.float()] for k, v in fn(p).items()}
        out = {k: torch.cat(v, dim=0) for k, v in parts.items()}
        return {k: v.cpu().numpy() for k, v in out.items()} if as_numpy else out

    # ------------------------------------------------------------------ rendering
    def _render_maps(
        self,
        camera: Camera,
        fast: bool,
        options: dict[str, Any],
        heads: Sequence[str] | None = None,
    ) -> dict:
        """The one place that picks the renderer: the model's reference renderer, or the
        surface-guided one of :mod:`uniffield.rendering.fast`."""
        if not fast:
            if options:
                raise InputError(f"FeatureField.render: options {sorted(options)} need fast=True")
            renderer: Any = self.model.renderer
            return renderer.render(self, camera)
        from uniffield.rendering.fast import render_surface_guided

        return render_surface_guided(
            self.split_field(heads), camera, renderer=self.model.renderer, **options
        )

    @torch.no_grad()
    def render(
        self,
        camera: Camera,
        layers: Sequence[str] = RENDER_LAYERS,
        *,
        fast: bool = False,
        **options: Any,
    ) -> dict[str, np.ndarray]:
        """Volume-render the field at a camera.

        Args:
            camera: the camera (one ray per pixel).
            layers: maps to return: ``rgb`` (3), ``depth`` (1, z-depth, metres), ``feature``
                (D; only with a feature head), ``u_rgb``, ``u_feature``, ``u_tsdf`` (1, rendered
                log-variances), ``opacity``, ``depth_variance``.
            fast: render surface-guided (:func:`uniffield.rendering.fast.render_surface_guided`,
                a few samples around the surface of the decoded-TSDF cache) instead of with the
                model's reference renderer (``n_stratified + n_surface`` samples per ray).
            options: keyword arguments of ``render_surface_guided`` (``mode``, ``n_samples``...).

        Returns:
            ``{layer: (H, W, C) float32}``.

        Raises:
            InputError: an unknown layer (or ``feature`` of a model without a feature head).
        """
        if not isinstance(camera, Camera):
            raise InputError(f"FeatureField.render: expected a Camera, got {type(camera).__name__}")
        layers = [layers] if isinstance(layers, str) else list(layers)
        heads = sorted({HEAD_OF_LAYER[k] for k in layers if k in HEAD_OF_LAYER})
        maps = self._render_maps(camera, fast, options, heads)
        missing = [k for k in layers if k not in maps]
        if missing:
            raise InputError(
                f"FeatureField.render: no layer(s) {missing}; this field renders {sorted(maps)}"
            )
        out = {}
        for k in layers:
            v = np.asarray(maps[k], dtype=np.float32)
            out[k] = v[..., None] if v.ndim == 2 else v
        return out

    # ------------------------------------------------------------------ meshing
    def observed(self) -> Tensor:
        """``(X, Y, Z)`` bool: voxels with a TSDF observation (or, without depth guidance, a
        feature observation)."""
        return (self._weight > 0) if self._weight is not None else (self._count > 0)

    @torch.no_grad()
    def mesh(
        self,
        color: str | np.ndarray | Callable[[np.ndarray], np.ndarray] | None = "rgb",
        level: float = 0.0,
        extend: int = 0,
    ) -> Mesh:
        """Marching-cubes mesh of the decoded TSDF over the observed voxels, with vertex colours.

        Args:
            color: ``"rgb"`` (the field's colour at the vertices), ``"u_tsdf"``, ``"u_rgb"`` or
                ``"u_feature"`` (that log-variance at the vertices through a viridis colormap),
                a ``(V,)`` array (colormapped) or ``(V, 3)`` array of colours in ``[0, 1]`` for the
                ``V`` vertices, a callable ``vertices (V, 3) -> (V,) or (V, 3)``, or ``None``.
            level: iso-value, TSDF units.
            extend: also mesh up to this many voxels (6-connected steps) beyond the observed
                ones, into voxels outside every frame's view, where the learned prior completes
                the surface at the edges of the views
                (:func:`~uniffield.geometry.mesh.completion_mask`); 0: the observed voxels only,
                like classical fusion.

        Returns:
            A :class:`~uniffield.types.Mesh` in world coordinates (empty when there is no
            surface).

        Raises:
            InputError: an unknown colouring, colours of the wrong length, or a negative
                ``extend``.
        """
        from uniffield.geometry.mesh import completion_mask, extract_mesh

        _check_mesh_color(color)
        obs = self.observed()
        if extend:
            obs = torch.from_numpy(completion_mask(obs, extend, self._count > 0))
        # decode where the mesh may go; the one place to switch to a narrow-band extraction
        # (geometry.mesh.narrow_band_mesh)
        tsdf = self._decoded_tsdf_at(obs)
        mesh = extract_mesh(tsdf, obs.float(), self.grid, level=level)
        return mesh if color is None else self.colorize(mesh, color)

    @torch.no_grad()
    def colorize(
        self, mesh: Mesh, color: str | np.ndarray | Callable[[np.ndarray], np.ndarray]
    ) -> Mesh:
        """``mesh`` with vertex colours from the field (see :meth:`mesh`'s ``color``): several
        colourings of one extracted mesh need only one marching cubes.

        Raises:
            InputError: an unknown colouring, or colours of the wrong length.
        """
        _check_mesh_color(color)
        v = mesh.vertices
        if isinstance(color, str):
            key = MESH_COLORS[color]
            if len(v) == 0:
                vals = np.zeros((0, 3 if key == "rgb" else 1), np.float32)
            else:
                out = self.query(v)
                if key not in out:
                    raise InputError(f"FeatureField.mesh: the model has no {key!r} output")
                vals = out[key]
            cols = np.clip(vals, 0, 1) if key == "rgb" else vals
        else:
            cols = np.asarray(color(v) if callable(color) else color, dtype=np.float32)
        cols = np.asarray(cols, dtype=np.float32)
        if cols.ndim == 2 and cols.shape[1] == 1:
            cols = cols[:, 0]
        if (
            cols.shape[0] != len(v)
            or cols.ndim not in (1, 2)
            or (cols.ndim == 2 and cols.shape[1] != 3)
        ):
            raise InputError(
                f"FeatureField.mesh: colours must be ({len(v)},) or ({len(v)}, 3), got {cols.shape}"
            )
        rgb = colormap(cols) if cols.ndim == 1 else np.clip(cols, 0.0, 1.0)
        return Mesh(mesh.vertices, mesh.faces, rgb)

    # ------------------------------------------------------------------ files
    def state_tensors(self, include_refined: bool = False) -> dict[str, Tensor]:
        """The field's state as named tensors (the model's weights as ``model.*``)."""
        t = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        for k, v in self._tensors().items():
            if k == "refined" and not (include_refined or self.mode == "average"):
                continue
            if k in ("dirty", "tsdf_cache"):
                continue
            t[f"field.{k}"] = v
        return t

    def save(self, path: str | Path, include_refined: bool = False) -> Path:
        """Write the field to one self-contained file (:mod:`uniffield.field_io`).

        The file holds the model's config and weights, the running statistics, the grid and the
        frame count, not ``V_psi`` (recomputed on load) unless ``include_refined`` or in average
        mode (where it is the state). Pending average-mode frames are refined first.

        Raises:
            InputError: when the field has no model config (build it with
                :meth:`from_checkpoint` or pass ``config=``).
        """
        from uniffield.field_io import config_hash, save_field_file

        if self.config is None:
            raise InputError(
                "FeatureField.save: the field has no model config; build it with "
                "FeatureField.from_checkpoint or pass config=<the training config>"
            )
        self._flush_average()
        meta = {
            "format": FIELD_FORMAT,
            "config": self.config,
            "config_hash": config_hash(self.config),
            "feature_dim": int(self.model.feature_dim),
            "grid": self.grid.to_dict(),
            "mode": self.mode,
            "chunk": list(self.chunk),
            "dtype": str(self.dtype).replace("torch.", ""),
            "refined_dtype": str(self.refined_dtype).replace("torch.", ""),
            "block_size": self.block_size,
            "average_batch": self.average_batch,
            "frames_integrated": self.frames_integrated,
            "has_refined": include_refined or self.mode == "average",
        }
        tensors = {
            k: v.detach().cpu().contiguous() for k, v in self.state_tensors(include_refined).items()
        }
        save_field_file(path, tensors, meta)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu", **kw: Any) -> FeatureField:
        """A field written by :meth:`save` (no checkpoint needed).

        Args:
            path: the file.
            device: torch device.
            kw: overrides of :class:`FeatureField` keyword arguments (``chunk``, ``query_chunk``).

        Raises:
            InputError: a file that is not a field, or whose tensors do not fit its config.
        """
        from uniffield.field_io import load_field_file
        from uniffield.model import build_model

        tensors, meta = load_field_file(path)
        if meta.get("format") != FIELD_FORMAT:
            raise InputError(f"{path}: not a UniFField field file (format {meta.get('format')!r})")
        try:
            model = build_model(meta["config"], int(meta["feature_dim"]))
            state = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
            missing, unexpected = model.load_state_dict(state, strict=False)
            grid = VoxelGrid.from_dict(meta["grid"])
            dtype = getattr(torch, meta["dtype"])
            rdtype = getattr(torch, meta.get("refined_dtype", meta["dtype"]))
        except (KeyError, TypeError, AttributeError, RuntimeError) as e:
            raise InputError(
                f"{path}: the field file is inconsistent ({type(e).__name__}: {e})"
            ) from None
        if missing or unexpected:
            raise InputError(
                f"{path}: weights do not fit the stored config (missing {sorted(missing)[:5]}, "
                f"unexpected {sorted(unexpected)[:5]})"
            )
        args = dict(
            mode=meta["mode"],
            chunk=tuple(meta["chunk"]),
            dtype=dtype,
            refined_dtype=rdtype,
            device=device,
            config=meta["config"],
            block_size=int(meta.get("block_size", 8)),
            average_batch=int(meta.get("average_batch", 1)),
        )
        args.update(kw)
        field = cls(model, grid, **args)
        vols = {k[len("field.") :]: v for k, v in tensors.items() if k.startswith("field.")}
        own = field._tensors()
        for name, v in vols.items():
            if name not in own and name != "refined":
                raise InputError(f"{path}: unexpected volume {name!r}")
            ref = own.get(name)
            if ref is not None and tuple(v.shape) != tuple(ref.shape):
                raise InputError(
                    f"{path}: volume {name!r} is {tuple(v.shape)}, expected {tuple(ref.shape)}"
                )
        for name in own:
            if name not in vols and name not in ("dirty", "refined"):
                raise InputError(f"{path}: missing volume {name!r}")
        for name, v in vols.items():
            if name == "refined":
                field._refined = v.to(device, rdtype).clone()
                continue
            own[name].copy_(v.to(device))
        if field._refined is not None and field.mode == "lazy":
            field._dirty.zero_()
        field.frames_integrated = int(meta.get("frames_integrated", 0))
        return field
