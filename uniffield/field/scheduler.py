"""Refinement scheduling: which windows of the grid the refiner runs on, and the field's ``V_psi``.

``V_psi`` is the refiner's output on the input volumes (:meth:`UniFFieldModel.refine`, model in
eval mode). A refiner is local when each output voxel depends only on the inputs within its
``receptive_radius`` ``R`` (:attr:`UNet3D.local`, batch norm in eval mode); then the grid can be
refined in windows. :class:`ChunkPlan` splits the grid into output chunks (``chunk`` voxels per
axis, origins on multiples of the refiner's ``multiple_of``; by default chosen by
:func:`auto_chunk` for the memory bound ``max_window_voxels``) and plans the :class:`Window` of
each: the chunk plus a halo of ``R`` rounded up to ``multiple_of`` voxels on every side (clipped
to the grid), whose interior is written back; that is exactly the full-volume result. Runs of
chunks along X share one window while it stays under ``max_window_voxels``.
:meth:`ChunkPlan.refine_into` runs any ``refine`` callable over the planned windows of any input
provider (the model's refiner, the same with dropout on, another ensemble member's) and touches
no field state; :class:`RefinedVolume` is the field's own ``V_psi`` and its upkeep in the two
refinement modes.

Refinement modes
----------------
``mode="lazy"`` (the default, exact): :meth:`FeatureField.refined` re-runs the refiner only where
the inputs changed since the last refinement. :meth:`FeatureField.integrate` marks the
``block_size``:sup:`3` input blocks whose statistics it changed (voxels in the frame's view); an
output voxel depends on the inputs within the refiner's ``receptive_radius`` ``R``, so an output
chunk is dirty when a dirty block lies within ``R`` of it. Each dirty chunk is refined over its
window and its interior is written back; with a local refiner that is exactly the full-volume
result. :attr:`FeatureField.last_refined_chunks` counts the chunks the last refinement
recomputed.

``mode="average"`` (the paper's incremental inference): every batch of ``average_batch`` frames
(default 1: every frame) is refined on its own, from the input volumes of that batch alone, over
the region it observes, and ``V_psi`` is the running average, per voxel, of these per-batch
volumes over the batches that observed the voxel (voxels never observed hold the refiner's
response to an empty neighbourhood). Batches are refined when they are full and before any query
(a partial batch is then refined as it is). This is not the refinement of the accumulated
statistics, so it is not comparable with ``lazy``; it is what a model trained on ``M_ref`` frames
sees when run per batch of ``M_ref`` frames. The running statistics are kept in both modes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.field.statistics import PreparedFrame, frustum_blocks
from uniffield.types import VoxelGrid

#: Largest output chunk edge ``chunk="auto"`` picks, voxels.
MAX_AUTO_CHUNK = 128
#: Default bound on the voxels of one refinement window: ``chunk="auto"`` picks the largest chunk
#: whose window fits, and merged runs of chunks stay below it. The refiner's peak memory is about
#: 1.1 KB per window voxel for the paper's U-Net (32 base channels, depth 3) and 0.3-0.45 KB for
#: the shipped one (8, depth 2), plus the window's float32 input.
DEFAULT_MAX_WINDOW_VOXELS = 1_600_000
#: The refinement modes (module docstring).
MODES = ("lazy", "average")

#: ``(lo, hi) -> (1, in_channels, x, y, z)`` float32: the input volumes of a box ``[lo, hi)`` of
#: the grid (:meth:`uniffield.field.statistics.InputStatistics.input_volumes`).
InputProvider = Callable[[Sequence[int], Sequence[int]], Tensor]
#: ``(1, in_channels, x, y, z) -> (1, C_psi, x, y, z)``: a refiner (:meth:`UniFFieldModel.refine`).
Refine = Callable[[Tensor], Tensor]


# ----------------------------------------------------------------------------- pure helpers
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


def refine_windows(
    windows: Sequence[Window], inputs: InputProvider, refine: Refine, out: Tensor
) -> Tensor:
    """Run ``refine`` on the input window of each of ``windows`` and write the interior into
    ``out`` ``(C_psi, X, Y, Z)`` (in ``out``'s dtype); returns ``out``."""
    for w in windows:
        y = refine(inputs(w.win_lo, w.win_hi))[0]
        out[(slice(None), *w.output)] = y[(slice(None), *w.interior)].to(out.dtype)
    return out


# ----------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class ChunkPlan:
    """The output chunks of a grid and the refinement windows over them (no state: reusable by
    any refiner of the same architecture, e.g. T dropout passes or K ensemble members).

    Attributes:
        dims: the grid's ``(X, Y, Z)``.
        chunk: output chunk edges, voxels.
        multiple_of: the refiner's ``multiple_of`` (window origins are multiples of it).
        receptive_radius: the refiner's receptive radius, voxels (``None``: not local, refined
            as a whole).
        halo: ``receptive_radius`` rounded up to ``multiple_of`` (0 when not local).
        block_size: edge of the input blocks of change tracking, voxels.
        max_window_voxels: the bound merged runs of chunks stay under.
    """

    dims: tuple[int, int, int]
    chunk: tuple[int, int, int]
    multiple_of: int
    receptive_radius: int | None
    halo: int
    block_size: int
    max_window_voxels: int

    @classmethod
    def for_refiner(
        cls,
        refiner: Any,
        dims: Sequence[int],
        chunk: int | Sequence[int] | str | None = "auto",
        *,
        block_size: int = 8,
        max_window_voxels: int = DEFAULT_MAX_WINDOW_VOXELS,
    ) -> ChunkPlan:
        """The plan of a refiner (its ``multiple_of``, ``receptive_radius`` and ``local``) over a
        grid of ``dims``; ``chunk`` as :class:`~uniffield.field.FeatureField` takes it.

        Raises:
            InputError: a ``chunk`` that is not ``"auto"``, ``None``, a number >= 1 or three.
        """
        multiple_of = int(getattr(refiner, "multiple_of", 1))
        radius = getattr(refiner, "receptive_radius", None)
        local = bool(getattr(refiner, "local", radius is not None))
        receptive_radius = int(radius) if radius is not None and local else None
        mo = multiple_of
        halo = 0 if receptive_radius is None else -(-receptive_radius // mo) * mo
        d = (int(dims[0]), int(dims[1]), int(dims[2]))
        edges = _chunk_dims(d, chunk, receptive_radius, mo, halo, int(max_window_voxels))
        return cls(d, edges, mo, receptive_radius, halo, int(block_size), int(max_window_voxels))

    @property
    def chunk_grid(self) -> tuple[int, int, int]:
        """Chunks per axis."""
        return tuple(math.ceil(d / c) for d, c in zip(self.dims, self.chunk))  # type: ignore[return-value]

    @property
    def num_chunks(self) -> int:
        return int(np.prod(self.chunk_grid))

    @property
    def block_grid(self) -> tuple[int, int, int]:
        """Input blocks per axis."""
        return tuple(math.ceil(s / self.block_size) for s in self.dims)  # type: ignore[return-value]

    def chunk_box(self, ix: int, iy: int, iz: int) -> tuple[slice, slice, slice]:
        """The voxels of chunk ``(ix, iy, iz)``."""
        return tuple(  # type: ignore[return-value]
            slice(i * c, min((i + 1) * c, d))
            for i, c, d in zip((ix, iy, iz), self.chunk, self.dims)
        )

    def all_chunks(self) -> Tensor:
        """``(nx, ny, nz)`` bool, all set (on the CPU)."""
        return torch.ones(self.chunk_grid, dtype=torch.bool)

    def chunk_mask(self, blocks: Tensor, radius: int) -> Tensor:
        """``(nx, ny, nz)`` bool: output chunks within ``radius`` voxels of a marked block of the
        ``(bx, by, bz)`` bool block mask."""
        mats = []
        bs = self.block_size
        for d, c, nb in zip(self.dims, self.chunk, blocks.shape):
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

    def dirty_chunks(self, dirty: Tensor) -> Tensor:
        """The output chunks that depend on a block of the ``dirty`` block mask (within the
        receptive radius)."""
        return self.chunk_mask(dirty, self.receptive_radius or 0)

    def windows(self, chunks: Tensor) -> list[Window]:
        """Refinement windows for a ``(nx, ny, nz)`` bool mask of output chunks: runs of
        consecutive chunks along X merged while the window stays under the budget."""
        dims, ch, h = self.dims, self.chunk, self.halo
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
                    if not bool(chunks[ix, iy, iz]):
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

    def refine_into(
        self, out: Tensor, inputs: InputProvider, refine: Refine, chunks: Tensor | None = None
    ) -> list[Window]:
        """Refine the chunks of ``chunks`` (default all) into ``out`` ``(C_psi, X, Y, Z)``.

        Args:
            out: the ``V_psi`` to write (any float dtype; other chunks are left as they are).
            inputs: the input volumes of a box (e.g. ``InputStatistics.input_volumes``).
            refine: the refiner (``model.refine``, one with dropout on, another member's).
            chunks: ``(nx, ny, nz)`` bool mask of the output chunks to refine.

        Returns:
            The windows run.
        """
        windows = self.windows(self.all_chunks() if chunks is None else chunks.cpu())
        refine_windows(windows, inputs, refine, out)
        return windows

    def refine_volume(
        self,
        inputs: InputProvider,
        refine: Refine,
        channels: int,
        *,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ) -> Tensor:
        """A new ``V_psi`` ``(channels, X, Y, Z)`` of ``refine`` over the whole grid (windowed as
        the field's own refinement: for a local refiner in eval mode, equal to it)."""
        out = torch.empty((int(channels), *self.dims), dtype=dtype, device=device)
        self.refine_into(out, inputs, refine)
        return out


def _chunk_dims(
    dims: tuple[int, int, int],
    chunk: int | Sequence[int] | str | None,
    receptive_radius: int | None,
    multiple_of: int,
    halo: int,
    max_window_voxels: int,
) -> tuple[int, int, int]:
    if chunk is None or receptive_radius is None:
        return dims
    if isinstance(chunk, str):
        if chunk != "auto":
            raise InputError(f'FeatureField: chunk must be a number, "auto" or None: {chunk!r}')
        return auto_chunk(dims, multiple_of, halo, max_window_voxels)
    scalar = isinstance(chunk, (int, np.integer))
    c = [int(chunk)] * 3 if scalar else [int(v) for v in chunk]  # type: ignore[arg-type, union-attr]
    if len(c) != 3 or min(c) < 1:
        raise InputError(f"FeatureField: chunk must be >= 1 or 3 such numbers, got {chunk}")
    mo, h = multiple_of, halo
    out = []
    for v, d in zip(c, dims):
        v = min(-(-v // mo) * mo, d)
        # one chunk along an axis where every chunk's window would span the whole axis
        whole = (math.ceil(d / v) - 1) * v <= h and v + h >= d
        out.append(d if whole else v)
    return tuple(out)  # type: ignore[return-value]


def empty_response(model: Any, channels: int, side: Sequence[int], device: torch.device) -> Tensor:
    """``(C_psi,)``: the refiner's output at the centre of a box of ``side`` voxels that no frame
    observed (every input voxel as :meth:`InputStatistics.input_volumes` gives an unobserved
    one): far from every observation and every grid face, the field's ``V_psi``."""
    m = model
    n_guide = int(m.guidance_channels)
    inp = torch.zeros((1, int(m.in_channels), *[int(v) for v in side]), device=device)
    if n_guide:
        inp[:, channels] = m.unobserved_tsdf  # unobserved TSDF
        inp[:, channels + 1 : channels + n_guide] = 0.5  # unobserved colour
    with torch.no_grad():
        out = m.refine(inp)[0]
    return out[:, side[0] // 2, side[1] // 2, side[2] // 2]


# ----------------------------------------------------------------------------- the field's V_psi
class RefinedVolume:
    """The field's ``V_psi`` and its upkeep: lazy (refresh the chunks whose inputs changed) or
    average (refine each batch of frames on its own and average); see the module docstring.

    The methods that refine return the ``(nx, ny, nz)`` bool CPU mask of the output chunks they
    wrote (``None``: nothing), so that a cache of ``V_psi`` (the decoded TSDF) can follow.

    Args:
        model: the :class:`~uniffield.model.UniFFieldModel`, on ``device``, in eval mode.
        grid: the voxel grid.
        plan: the chunk plan of the model's refiner over ``grid``.
        mode: ``"lazy"`` or ``"average"``.
        dtype: storage dtype of ``V_psi``.
        device: torch device.
        channels: the encoder's feature channels (the layout of the input volumes).
        groups: the model's indicator groups.
        average_batch: frames per refined batch in ``"average"`` mode.

    Attributes:
        volume: ``(C_psi, X, Y, Z)`` (``None`` in lazy mode before the first refinement).
        avg_weight: ``(X, Y, Z)`` float32, batches averaged per voxel (average mode).
        pending: frames of the batch not refined yet (average mode).
        last_refined_chunks, total_refined_chunks: output chunks recomputed by the last
            refinement, and in total.
        last_refined_windows: refinement windows run by the last refinement.
    """

    def __init__(
        self,
        model: Any,
        grid: VoxelGrid,
        plan: ChunkPlan,
        *,
        mode: str,
        dtype: torch.dtype,
        device: torch.device,
        channels: int,
        groups: int,
        average_batch: int = 1,
    ) -> None:
        self.model = model
        self.grid = grid
        self.plan = plan
        self.mode = mode
        self.dtype = dtype
        self.device = device
        self.channels = int(channels)
        self.groups = int(groups)
        self.average_batch = int(average_batch)
        self.volume: Tensor | None = None
        self.avg_weight: Tensor | None = None
        self.pending: list[PreparedFrame] = []
        self.last_refined_chunks = 0
        self.total_refined_chunks = 0
        self.last_refined_windows = 0
        if mode == "average":
            self.volume = self.empty_response().to(dtype)
            self.avg_weight = torch.zeros(grid.dims, dtype=torch.float32, device=device)

    def _counted(self, windows: list[Window]) -> None:
        self.last_refined_chunks = sum(w.chunks for w in windows)
        self.last_refined_windows = len(windows)
        self.total_refined_chunks += self.last_refined_chunks

    def stale_chunks(self, dirty: Tensor) -> Tensor:
        """Lazy mode: ``(nx, ny, nz)`` bool, the chunks the next :meth:`refresh` recomputes."""
        if self.volume is None:
            return self.plan.all_chunks()
        return self.plan.dirty_chunks(dirty)

    # ------------------------------------------------------------------ lazy
    def refresh(self, dirty: Tensor, inputs: InputProvider) -> Tensor | None:
        """Lazy mode: bring ``V_psi`` up to date with the inputs: every chunk the first time,
        then the chunks within the receptive radius of a block of ``dirty``.

        Args:
            dirty: ``(bx, by, bz)`` bool, the input blocks changed since the last refresh (not
                cleared here: the caller owns it).
            inputs: the input volumes of a box.

        Returns:
            The chunks refined, or ``None`` when nothing changed.
        """
        if self.volume is None:
            self.volume = torch.empty(
                (int(self.model.field_channels), *self.grid.dims),
                dtype=self.dtype,
                device=self.device,
            )
            mask = self.plan.all_chunks()
        elif not bool(dirty.any()):
            self.last_refined_chunks = self.last_refined_windows = 0
            return None
        else:
            mask = self.plan.dirty_chunks(dirty)
        mask = mask.cpu()
        windows = self.plan.windows(mask)
        refine_windows(windows, inputs, self.model.refine, self.volume)
        self._counted(windows)
        return mask

    # ------------------------------------------------------------------ average
    def empty_response(self) -> Tensor:
        """``(C_psi, X, Y, Z)`` filled with the refiner's output far inside an empty volume."""
        plan = self.plan
        side = [min(d, 2 * plan.halo + plan.multiple_of) for d in self.grid.dims]
        centre = empty_response(self.model, self.channels, side, self.device)
        return centre[:, None, None, None].expand(-1, *self.grid.dims).contiguous()

    def add(self, prep: PreparedFrame) -> Tensor | None:
        """Average mode: queue a frame; the queued batch is refined first when the frame's image
        sizes differ from it, and the batch when it is full. Returns the chunks refined."""
        changed = None
        if self.pending and (
            self.pending[0].rgb.shape != prep.rgb.shape
            or self.pending[0].depth.shape != prep.depth.shape
        ):
            changed = self.flush()
        self.pending.append(prep)
        if len(self.pending) >= self.average_batch:
            more = self.flush()
            if more is not None:
                changed = more if changed is None else changed | more
        return changed

    def flush(self) -> Tensor | None:
        """Refine the pending batch from its own input volumes and average it into ``V_psi``;
        returns the chunks refined (``None``: nothing pending)."""
        if not self.pending:
            return None
        batch, self.pending = self.pending, []
        m, grid, dev = self.model, self.grid, self.device
        feats = torch.stack([p.features for p in batch])
        cams = [p.color_camera for p in batch]
        rgb = torch.stack([p.rgb for p in batch])
        depth = torch.stack([p.depth for p in batch]).to(dev)
        seen = torch.zeros(self.plan.block_grid, dtype=torch.bool, device=dev)
        for p in batch:
            hw = (int(p.features.shape[1]), int(p.features.shape[2]))
            bl = frustum_blocks(
                grid, p.color_camera, hw, m.depth_min, m.depth_max, self.plan.block_size, dev
            )
            seen[bl[:, 0], bl[:, 1], bl[:, 2]] = True
        cmask = self.plan.chunk_mask(seen, 0).cpu()
        windows = self.plan.windows(cmask)

        def inputs(w: Window) -> tuple[Tensor, Tensor]:
            dims = tuple(b - a for a, b in zip(w.win_lo, w.win_hi))
            return m.volumes_from_features(feats, rgb, depth, cams, grid.sub_grid(w.win_lo, dims))

        assert self.volume is not None and self.avg_weight is not None
        for w in windows:
            inp, count = inputs(w)
            out = m.refine(inp)[0][(slice(None), *w.interior)].float()
            obs = count[w.interior] > 0
            wt = self.avg_weight[w.output]
            psi = self.volume[(slice(None), *w.output)].float()
            new = (psi * wt + out) / (wt + 1.0)
            self.volume[(slice(None), *w.output)] = torch.where(obs, new, psi).to(self.dtype)
            self.avg_weight[w.output] = wt + obs.float()
        self._counted(windows)
        return cmask
