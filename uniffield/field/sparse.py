"""The learned field on sparse voxel blocks: memory where frames look, a map that grows.

:class:`SparseFeatureField` is :class:`~uniffield.field.FeatureField` with its volumes in
``8``:sup:`3`-voxel blocks (:class:`BlockPools`: a :class:`~uniffield.backends.sparse.BlockHash`
of block coordinates and one voxel-major pool per volume) instead of dense tensors over a
bounding box. The grid gives the origin and the voxel size; its ``dims`` only bound the dense
views (:meth:`SparseFeatureField.refined`, :meth:`SparseFeatureField.observed`): frames fuse
into blocks anywhere, so the scene's bounds need not be known in advance.

- **Running statistics** (:class:`SparseStatistics`): a frame allocates the blocks of its view
  frustum (the features' and the depth's, as the dense field visits them) and fuses into them
  with the dense field's own code (:class:`~uniffield.field.statistics.InputStatistics`' fusion
  on another storage layout): inside the grid the statistics are bit for bit the dense ones.
  ``allocate="observed"`` allocates only the blocks the frame's depth observes (memory follows
  the observed space; features behind surfaces are then not all kept).
- **Refinement, lazy and block-wise with halos** (:class:`SparseRefined`): the refiner runs on
  output chunks of ``chunk``:sup:`3` voxels (origins on the lattice of the refiner's
  ``multiple_of``), each over a window of the chunk plus the receptive halo, whose inputs are
  read from the neighbouring blocks (unallocated ones read as unobserved voxels). ``V_psi`` is
  kept only for the blocks the field can be asked about: the allocated ones and one block
  around them (trilinear interpolation reaches one voxel past an observed one). After new
  frames only the chunks within the receptive radius of a changed block run again.
- **Queries, renders, meshes**: features are the 8-corner trilinear interpolation of the
  blocks' ``V_psi`` (:meth:`SparseRefined.sample`); the surface-guided renderer marches the
  decoded TSDF over the box of the refined blocks; meshes are extracted in slabs that overlap by
  one voxel, their seams welded.

Against the dense field on the same frames, the outputs agree to float rounding at every point
whose voxel lies further than the refiner's receptive radius inside the dense grid: there the
dense refiner sees zero padding at the grid's faces, where the sparse map sees what the frames
observed beyond them (``tests/test_field_sparse.py``).

Not yet on sparse blocks: ``mode="average"``, fused teacher features (``attach_teacher``),
sampling uncertainty methods (MC dropout, ensembles), ``extend`` in renders; each is refused
with an error naming it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.backends.sparse import BlockHash, pack_keys, slab_boxes, unpack_keys, weld
from uniffield.errors import InputError, MemoryBudgetError
from uniffield.field import fileformat
from uniffield.field.decoding import DEFAULT_QUERY_CHUNK, Decoder
from uniffield.field.feature_field import (
    FIELD_LOADERS,
    FeatureField,
    _check_mesh_color,
    check_model_and_grid,
    check_settings,
)
from uniffield.field.scheduler import DEFAULT_MAX_WINDOW_VOXELS, empty_response
from uniffield.field.statistics import (
    TSDF_BLOCK,
    InputStatistics,
    feature_groups,
    frustum_blocks,
)
from uniffield.fusion import tsdf as tsdf_fusion
from uniffield.types import Camera, Mesh, VoxelGrid
from uniffield.uncertainty.propagation import Propagation

#: Block edge of the sparse storage, voxels (the TSDF fusion's block: one block per visit).
BLOCK = TSDF_BLOCK
#: Default output chunk edge of the sparse refinement, voxels: with the shipped refiner's halo
#: (24) a window is 112^3 = 1.4 M voxels, under the dense field's default window bound.
DEFAULT_CHUNK = 64
#: Blocks added at least when a pool grows (it grows by half of what it holds, copied once).
MIN_GROWTH = 64
#: Where frames fuse (``clip``): anywhere (``none``), within the grid's z range (``z``: a floor's
#: height is known, its extent not), within the grid (``grid``: the dense field's voxels, stored
#: where frames look).
CLIPS = ("none", "z", "grid")
#: Which blocks a frame allocates (``allocate``): its view frustum's (``frustum``: the dense
#: field's voxels, features back-projected behind surfaces included; the outputs equal the
#: dense field's), or those its depth observes (``observed``: in front of the surface and within
#: the truncation behind it; memory follows the observed space, features that fall behind
#: surfaces into no observed block are not kept, so the outputs near surfaces differ).
ALLOCATE = ("frustum", "observed")
#: Points per step of the trilinear sampling (bounds its ``(P, 8, C)`` gather).
SAMPLE_CHUNK = 1 << 16
#: The 8 corners of a trilinear cell, C order.
_CORNERS = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
#: The 26 neighbours of a block and itself.
_NEIGHBOURS = torch.stack(
    torch.meshgrid(*[torch.arange(-1, 2)] * 3, indexing="ij"), dim=-1
).reshape(-1, 3)


def floor_div(a: Tensor, b: int | Tensor) -> Tensor:
    """Integer division rounding towards minus infinity (block of a voxel, chunk of a block)."""
    return torch.div(a, b, rounding_mode="floor")


# ----------------------------------------------------------------------------- storage
class BlockPools:
    """Named voxel-major pools of ``bs``:sup:`3`-voxel blocks behind one block hash.

    Pool ``name`` is a tensor ``(capacity * bs^3, *shape)``; slot ``s``'s voxels are rows
    ``[s * bs^3, (s + 1) * bs^3)`` in C order. The pools grow together (by half of what they
    hold, at least :data:`MIN_GROWTH` blocks); ``budget(bytes)`` is asked before growing and
    raises to refuse (nothing is allocated then).

    Args:
        device: torch device.
        block_size: block edge, voxels.
        specs: ``name -> (shape, dtype, fill)``: each pool's per-voxel shape, dtype and the
            value of voxels never written.
        budget: called with the bytes the pools would hold after growing.
    """

    def __init__(
        self,
        device: torch.device,
        block_size: int,
        specs: dict[str, tuple[tuple[int, ...], torch.dtype, float]],
        budget: Callable[[int], None] | None = None,
    ) -> None:
        self.device = device
        self.block_size = int(block_size)
        self.per = self.block_size**3
        self.specs = dict(specs)
        self.budget = budget
        self.hash = BlockHash(device)
        self.capacity = 0
        self.pools = {
            k: torch.empty((0, *shape), dtype=dt, device=device)
            for k, (shape, dt, _) in self.specs.items()
        }
        self.local = tsdf_fusion.block_offsets(self.block_size, device)  # (bs^3, 3)
        self._local_lin = torch.arange(self.per, device=device)

    def __len__(self) -> int:
        return len(self.hash)

    def bytes_per_block(self) -> int:
        per_voxel = sum(
            int(np.prod(shape, dtype=np.int64)) * dt.itemsize
            for shape, dt, _ in self.specs.values()
        )
        return per_voxel * self.per + 16

    def memory_bytes(self) -> int:
        held = sum(t.numel() * t.element_size() for t in self.pools.values())
        return held + self.hash.memory_bytes()

    def blocks(self) -> Tensor:
        """``(B, 3)`` coordinates of the allocated blocks, by slot."""
        return self.hash.blocks_by_slot() if len(self) else self.local[:0]

    def find(self, blocks: Tensor) -> Tensor:
        """Slots of ``(B, 3)`` blocks, ``-1`` where absent."""
        return self.hash.find(pack_keys(blocks))

    def rows(self, slots: Tensor) -> Tensor:
        """``(B * bs^3,)`` pool rows of the voxels of ``slots``, block by block."""
        return (slots[:, None] * self.per + self._local_lin[None]).reshape(-1)

    def flags(self, flags: Tensor) -> Tensor:
        """``flags`` (one bool per slot) extended with ``False`` to the pools' capacity."""
        more = self.capacity - flags.numel()
        return torch.cat([flags, flags.new_zeros(more)]) if more > 0 else flags

    def grow_to(self, blocks: int) -> None:
        """Capacity for ``blocks`` blocks (asks :attr:`budget` first)."""
        if blocks <= self.capacity:
            return
        want = max(blocks, self.capacity + max(MIN_GROWTH, self.capacity // 2))
        if self.budget is not None:
            try:
                self.budget(want * self.bytes_per_block())
            except MemoryBudgetError:
                want = blocks  # no headroom: exactly what is needed, if that fits
                self.budget(want * self.bytes_per_block())
        extra = (want - self.capacity) * self.per
        for k, (shape, dt, fill) in self.specs.items():
            more = torch.full((extra, *shape), fill, dtype=dt, device=self.device)
            self.pools[k] = torch.cat([self.pools[k], more])
        self.capacity = want

    def ensure(self, blocks: Tensor) -> Tensor:
        """Allocate the absent ones of ``(B, 3)`` blocks; returns the keys added (sorted)."""
        new = self.hash.missing(pack_keys(blocks)) if blocks.numel() else blocks[:0, 0]
        if new.numel():
            self.grow_to(len(self) + int(new.numel()))  # may refuse: nothing changed yet
            self.hash.insert(new)
        return new

    def box_index(self, lo: Sequence[int], dims: Sequence[int]) -> tuple[Tensor, Tensor] | None:
        """``(dst, src)``: the C-order voxels of the box ``[lo, lo + dims)`` that allocated blocks
        hold, and their pool rows (``None``: none); what :meth:`box` copies, reusable across
        pools."""
        dims = tuple(int(v) for v in dims)
        if len(self) == 0 or min(dims) <= 0:
            return None
        bs, dev = self.block_size, self.device
        lo_t = torch.tensor([int(v) for v in lo], device=dev)
        dims_t = torch.tensor(dims, device=dev)
        b0 = floor_div(lo_t, bs)
        b1 = floor_div(lo_t + dims_t - 1, bs)
        rng = [torch.arange(int(a), int(b) + 1, device=dev) for a, b in zip(b0, b1)]
        cand = torch.stack(torch.meshgrid(*rng, indexing="ij"), dim=-1).reshape(-1, 3)
        slots = self.find(cand)
        hit = (slots >= 0).nonzero().squeeze(1)
        if hit.numel() == 0:
            return None
        cand, slots = cand.index_select(0, hit), slots.index_select(0, hit)
        first = cand * bs - lo_t  # (B, 3) the blocks' first voxels in the box
        # linear index = block's base + the in-box offset of each local voxel
        base = (first[:, 0] * dims[1] + first[:, 1]) * dims[2] + first[:, 2]
        loc = self.local
        off = (loc[:, 0] * dims[1] + loc[:, 1]) * dims[2] + loc[:, 2]
        dst = (base[:, None] + off[None]).reshape(-1)
        src = self.rows(slots)
        inner = ((first >= 0) & (first + bs <= dims_t)).all(dim=1)
        if not bool(inner.all()):  # blocks across the box's faces: their voxels inside only
            coords = (first[:, None, :] + loc[None]).reshape(-1, 3)
            keep = ((coords >= 0) & (coords < dims_t)).all(dim=1).nonzero().squeeze(1)
            dst, src = dst.index_select(0, keep), src.index_select(0, keep)
        return dst, src

    def box(
        self,
        name: str,
        lo: Sequence[int],
        dims: Sequence[int],
        fill: Tensor | None = None,
        index: tuple[Tensor, Tensor] | None | str = "compute",
    ) -> Tensor:
        """Pool ``name`` over voxels ``[lo, lo + dims)`` as a dense ``(*dims, *shape)`` copy,
        ``fill`` (default the pool's fill value) where no block is allocated; ``index``: the
        box's :meth:`box_index` when the caller has it."""
        shape, dt, value = self.specs[name]
        dims = tuple(int(v) for v in dims)
        if fill is None:
            out = torch.full((*dims, *shape), value, dtype=dt, device=self.device)
        else:
            out = fill.to(self.device, dt).expand(*dims, *shape).clone()
        where = self.box_index(lo, dims) if isinstance(index, str) else index
        if where is None:
            return out
        dst, src = where
        out.view(-1, *shape).index_copy_(0, dst, self.pools[name].index_select(0, src))
        return out

    def at_voxels(self, name: str, voxels: Tensor) -> tuple[Tensor, Tensor]:
        """Pool ``name`` at ``(P, 3)`` integer voxels (the fill value where absent), and whether
        each voxel's block is allocated."""
        b = floor_div(voxels, self.block_size)
        slots = self.find(b)
        local = voxels - b * self.block_size
        bs = self.block_size
        rows = slots.clamp(min=0) * self.per + (local[:, 0] * bs + local[:, 1]) * bs + local[:, 2]
        shape, dt, fill = self.specs[name]
        pool = self.pools[name]
        if pool.shape[0] == 0:
            return torch.full((voxels.shape[0], *shape), fill, dtype=dt, device=self.device), (
                slots >= 0
            )
        vals = pool.index_select(0, rows)
        ok = slots >= 0
        fill_t = torch.full_like(vals, fill)
        mask = ok.view(-1, *([1] * len(shape)))
        return torch.where(mask, vals, fill_t), ok

    def state(self, prefix: str) -> dict[str, Tensor]:
        """The used rows of every pool and the hash, named ``<prefix>.<name>``."""
        n = len(self) * self.per
        t = {f"{prefix}.{k}": v[:n] for k, v in self.pools.items()}
        t[f"{prefix}.keys"] = self.hash.keys
        t[f"{prefix}.slots"] = self.hash.slots
        return t

    def load(self, tensors: dict[str, Tensor], prefix: str, where: str) -> None:
        """Restore :meth:`state` (``where`` names the file in errors)."""
        try:
            keys = tensors[f"{prefix}.keys"].to(self.device, torch.long)
            slots = tensors[f"{prefix}.slots"].to(self.device, torch.long)
            pools = {k: tensors[f"{prefix}.{k}"] for k in self.specs}
        except KeyError as e:
            raise InputError(f"{where}: a sparse field file without tensor {e}") from None
        n = int(keys.numel())
        if not BlockHash.consistent(keys, slots):
            raise InputError(f"{where}: the {prefix} block hash is inconsistent")
        for k, (shape, _, _) in self.specs.items():
            if tuple(pools[k].shape) != (n * self.per, *shape):
                raise InputError(
                    f"{where}: {prefix}.{k} is {tuple(pools[k].shape)}, expected "
                    f"{(n * self.per, *shape)}"
                )
        self.hash = BlockHash(self.device)
        self.capacity = 0
        self.pools = {
            k: torch.empty((0, *shape), dtype=dt, device=self.device)
            for k, (shape, dt, _) in self.specs.items()
        }
        self.grow_to(n)
        for k, v in pools.items():
            self.pools[k][: n * self.per] = v.to(self.device, self.specs[k][1])
        self.hash.keys, self.hash.slots = keys.clone(), slots.clone()


def frustum_box_blocks(
    grid: VoxelGrid,
    camera: Camera,
    hw: tuple[int, int],
    depth_min: float,
    depth_max: float,
    bs: int,
    device: torch.device,
) -> Tensor:
    """``(B, 3)`` blocks of edge ``bs`` on ``grid``'s lattice (anywhere, not clipped to its
    dims) that may hold a voxel centre in the view: the dense culling
    (:func:`~uniffield.field.statistics.frustum_blocks`) over a box of blocks around the
    frustum's corners."""
    k = np.asarray(camera.intrinsics, dtype=np.float64)
    w, h = camera.width, camera.height
    px = np.array([[0, 0], [w, 0], [0, h], [w, h]], dtype=np.float64)
    rays = np.stack([(px[:, 0] - k[0, 2]) / k[0, 0], (px[:, 1] - k[1, 2]) / k[1, 1]], axis=1)
    rays = np.concatenate([rays, np.ones((4, 1))], axis=1)
    pts = np.concatenate([rays * max(depth_min, 0.0), rays * depth_max])
    pose = np.asarray(camera.pose, dtype=np.float64)
    world = pts @ pose[:3, :3].T + pose[:3, 3]
    idx = (world - np.asarray(grid.origin)) / grid.voxel_size - 0.5
    b0 = np.floor(idx.min(axis=0) / bs).astype(np.int64) - 1
    b1 = np.floor(idx.max(axis=0) / bs).astype(np.int64) + 1
    dims = tuple(int((hi - lo + 1) * bs) for lo, hi in zip(b0, b1))
    box = grid.sub_grid([int(b) * bs for b in b0], dims)
    blocks = frustum_blocks(box, camera, hw, depth_min, depth_max, bs, device)
    return blocks + torch.as_tensor(b0, device=device)


# ----------------------------------------------------------------------------- the statistics
class SparseStatistics(InputStatistics):
    """:class:`~uniffield.field.statistics.InputStatistics` in blocks allocated where frames
    look (:class:`BlockPools`); the same fusion arithmetic.

    Args:
        model, dtype, device: as for ``InputStatistics``.
        grid: the lattice (origin, voxel size); its dims bound nothing here.
        budget: called with the bytes the pools would hold before they grow (raises to refuse).

    Attributes:
        pools: the blocks (``mean``, ``m2``, ``count``, and with depth guidance ``tsdf``,
            ``weight``, ``color``).
        dirty: ``(capacity,)`` bool per slot, the blocks changed since the refinement last ran.
    """

    def __init__(
        self,
        model: Any,
        grid: VoxelGrid,
        *,
        dtype: torch.dtype,
        device: torch.device,
        budget: Callable[[int], None] | None = None,
        clip: str = "none",
        allocate: str = "frustum",
    ) -> None:
        if clip not in CLIPS:
            raise InputError(f"SparseFeatureField: clip must be one of {list(CLIPS)}, got {clip!r}")
        if allocate not in ALLOCATE:
            raise InputError(
                f"SparseFeatureField: allocate must be one of {list(ALLOCATE)}, got {allocate!r}"
            )
        if allocate == "observed" and not model.depth_guidance:
            raise InputError(
                "SparseFeatureField: allocate=observed needs a model with depth guidance (the "
                "fused depth says what a frame observes); use allocate=frustum"
            )
        self.allocate = allocate
        self.model = model
        self.grid = grid
        self.device = device
        self.block_size = BLOCK
        self.clip = clip
        big = 1 << 40
        lo, hi = [-big] * 3, [big] * 3
        axes = {"none": (), "z": (2,), "grid": (0, 1, 2)}[clip]
        for a in axes:
            lo[a], hi[a] = 0, int(grid.dims[a])
        #: voxel box ``[lo, hi)`` that frames fuse into (the grid's along the clipped axes)
        self.clip_lo = torch.tensor(lo, device=device)
        self.clip_hi = torch.tensor(hi, device=device)
        self.channels, self.groups = feature_groups(model)
        f32 = torch.float32
        specs: dict[str, tuple[tuple[int, ...], torch.dtype, float]] = {
            "mean": ((self.channels,), dtype, 0.0),
            "m2": ((self.groups,), f32, 0.0),
            "count": ((), f32, 0.0),
        }
        if model.depth_guidance:
            specs["tsdf"] = ((), dtype, 1.0)
            specs["weight"] = ((), f32, 0.0)
            if model.guidance_prior:
                specs["color"] = ((3,), dtype, 0.0)
        self.pools = BlockPools(device, BLOCK, specs, budget)
        self.dirty = torch.zeros(0, dtype=torch.bool, device=device)
        #: the volume whose positive values mark an observed voxel
        self._observed_by = "weight" if model.depth_guidance else "count"

    # the volumes as the dense statistics name them: the pools (``None`` where absent)
    @property
    def count(self) -> Tensor:  # type: ignore[override]
        return self.pools.pools["count"]

    @property
    def tsdf(self) -> Tensor | None:  # type: ignore[override]
        return self.pools.pools.get("tsdf")

    @property
    def weight(self) -> Tensor | None:  # type: ignore[override]
        return self.pools.pools.get("weight")

    @property
    def color(self) -> Tensor | None:  # type: ignore[override]
        return self.pools.pools.get("color")

    @property
    def mean(self) -> Tensor:
        return self.pools.pools["mean"]

    @property
    def m2(self) -> Tensor:
        return self.pools.pools["m2"]

    def tensors(self) -> dict[str, Tensor]:
        return {**self.pools.pools, "dirty": self.dirty}

    def memory_bytes(self) -> int:
        return self.pools.memory_bytes() + self.dirty.numel()

    # ------------------------------------------------------------------ the layout hooks
    def frame_blocks(
        self, camera: Camera, hw: tuple[int, int], depth_min: float, depth_max: float, bs: int
    ) -> Tensor:
        assert bs == BLOCK, "the sparse statistics fuse in blocks of their own size"
        b = frustum_box_blocks(self.grid, camera, hw, depth_min, depth_max, bs, self.device)
        return self.blocks_in_clip(b)

    def reserve(self, feature_blocks: Tensor, depth_blocks: Tensor | None) -> None:
        blocks = (
            feature_blocks if depth_blocks is None else torch.cat([feature_blocks, depth_blocks])
        )
        self.pools.ensure(blocks)
        self.dirty = self.pools.flags(self.dirty)

    def fuse(self, prep: Any) -> None:
        if self.allocate == "frustum":
            super().fuse(prep)
            return
        fb, db = self.feature_blocks(prep), self.depth_blocks(prep)
        ff = self.depth_frame(prep)
        self.reserve(self.observed_blocks(ff, db), None)  # may refuse: nothing written yet
        fb = fb[self.pools.find(fb) >= 0]  # only into blocks a depth measurement observed
        db = db[self.pools.find(db) >= 0]
        self.fuse_features(prep, fb)
        self.fuse_depth(prep, db, ff)

    def observed_blocks(self, ff: tsdf_fusion.FusionFrame, blocks: Tensor) -> Tensor:
        """The ``blocks`` where the frame's depth (``ff``, :meth:`depth_frame`) observes a voxel
        (its TSDF weight would grow: in view, in front of the surface or within the truncation
        behind it): the depth fusion run on scratch storage."""
        dev, per = self.device, self.pools.per
        keep = []
        for chunk, pts in self.depth_chunks(ff, blocks):
            n = chunk.shape[0] * per
            tsdf = torch.ones(n, device=dev)
            weight = torch.zeros(n, device=dev)
            inside = self.in_clip(self.block_coords(chunk))
            index = torch.arange(n, device=dev)
            tsdf_fusion.integrate_voxels(
                tsdf, weight, None, index, pts, ff, self.truncation, math.inf, inside
            )
            keep.append(chunk[(weight.view(-1, per) > 0).any(dim=1)])
        return torch.cat(keep) if keep else blocks[:0]

    def block_coords(self, blocks: Tensor) -> Tensor:
        """``(B * bs^3, 3)`` integer coordinates of the voxels of ``(B, 3)`` blocks."""
        return (blocks[:, None, :] * BLOCK + self.pools.local[None]).reshape(-1, 3)

    def in_clip(self, coords: Tensor) -> Tensor | None:
        """``(N,)`` bool: which ``(N, 3)`` voxels lie in the clip box (``None``: no clip)."""
        if self.clip == "none":
            return None
        return ((coords >= self.clip_lo) & (coords < self.clip_hi)).all(dim=1)

    def blocks_in_clip(self, blocks: Tensor) -> Tensor:
        """The ``(B, 3)`` blocks with a voxel in the clip box."""
        if self.clip == "none":
            return blocks
        b = blocks * BLOCK
        return blocks[((b + BLOCK > self.clip_lo) & (b < self.clip_hi)).all(dim=1)]

    def block_voxels(self, blocks: Tensor, bs: int) -> tuple[Tensor, Tensor, Tensor | None]:
        assert bs == BLOCK, "the sparse statistics fuse in blocks of their own size"
        coords = self.block_coords(blocks)
        return self.pools.rows(self.pools.find(blocks)), coords, self.in_clip(coords)

    def flat(self) -> dict[str, Tensor | None]:
        color = self.color
        return {
            "count": self.count,
            "mean": self.mean,
            "m2": self.m2,
            "tsdf": self.tsdf,
            "weight": self.weight,
            "color": None if color is None else color.T,
        }

    def mark_hit(self, blocks: Tensor) -> None:
        if blocks.numel():
            self.dirty[self.pools.find(blocks)] = True

    def mark_dirty(self, index: Tensor) -> None:
        if index.numel():
            self.dirty[torch.unique(floor_div(index, self.pools.per))] = True

    # ------------------------------------------------------------------ reading
    def input_volumes(
        self, lo: Sequence[int] | None = None, hi: Sequence[int] | None = None
    ) -> Tensor:
        """``[V_c, V_d, V_u]`` ``(1, in_channels, x, y, z)`` of the box ``[lo, hi)`` (default
        the grid's dims); voxels of unallocated blocks read as never observed."""
        lo = (0, 0, 0) if lo is None else tuple(int(v) for v in lo)
        hi = self.grid.dims if hi is None else tuple(int(v) for v in hi)
        dims = tuple(b - a for a, b in zip(lo, hi))
        p = self.pools

        where = p.box_index(lo, dims)

        def box(name: str) -> Tensor | None:
            if name not in p.specs:
                return None
            v = p.box(name, lo, dims, index=where)
            return v.permute(3, 0, 1, 2) if v.ndim == 4 else v

        return self.assemble(
            box("count"), box("mean"), box("m2"), box("tsdf"), box("weight"), box("color")
        )  # type: ignore[arg-type]

    def box(
        self, name: str, lo: Sequence[int], dims: Sequence[int], index: Any = "compute"
    ) -> Tensor:
        """A raw volume over a box (:meth:`BlockPools.box`; ``index`` its ``box_index``)."""
        return self.pools.box(name, lo, dims, index=index)

    def observed_box(
        self, lo: Sequence[int], dims: Sequence[int], index: Any = "compute"
    ) -> Tensor:
        """``(*dims)`` bool: voxels with a TSDF observation (without depth guidance, a feature
        observation)."""
        return self.box(self._observed_by, lo, dims, index) > 0

    def observed_at(self, voxels: Tensor) -> Tensor:
        """``(P,)`` bool: whether the ``(P, 3)`` integer voxels were observed."""
        return self.pools.at_voxels(self._observed_by, voxels)[0] > 0

    def observed(self) -> Tensor:
        """``(X, Y, Z)`` bool over the grid's dims (a dense copy)."""
        return self.observed_box((0, 0, 0), self.grid.dims)

    def voxel_bounds(self) -> tuple[tuple[int, int, int], tuple[int, int, int]] | None:
        """``(lo, hi)`` voxel box of the allocated blocks (``None``: none)."""
        if len(self.pools) == 0:
            return None
        b = self.pools.blocks()
        lo = (b.min(dim=0).values * BLOCK).tolist()
        hi = ((b.max(dim=0).values + 1) * BLOCK).tolist()
        return tuple(lo), tuple(hi)  # type: ignore[return-value]


# ----------------------------------------------------------------------------- V_psi
class SparseRefined:
    """The field's ``V_psi`` on the blocks it can be asked about, refined lazily per chunk.

    Args:
        model: the model (its refiner must be local: a finite ``receptive_radius``).
        stats: the sparse statistics.
        chunk: output chunk edge, voxels (rounded up to a multiple of the block and of the
            refiner's ``multiple_of``).
        dtype: storage dtype of ``V_psi``.
        device: torch device.
        budget: as for :class:`BlockPools`.
        max_window_voxels: runs of chunks along x share one window while it stays under this.

    Attributes:
        pools: ``psi`` (``V_psi``, voxel-major) and ``tsdf`` (the TSDF head at the voxel
            centres, decoded when :meth:`decoded` is asked and the block changed).
    """

    def __init__(
        self,
        model: Any,
        stats: SparseStatistics,
        *,
        chunk: int,
        dtype: torch.dtype,
        device: torch.device,
        budget: Callable[[int], None] | None = None,
        max_window_voxels: int = DEFAULT_MAX_WINDOW_VOXELS,
    ) -> None:
        refiner = model.refiner
        radius = getattr(refiner, "receptive_radius", None)
        if radius is None or not bool(getattr(refiner, "local", True)):
            raise InputError(
                "SparseFeatureField: the refiner is not local (no receptive_radius); sparse "
                "blocks need a refiner whose outputs depend on a bounded neighbourhood"
            )
        self.model = model
        self.stats = stats
        self.device = device
        self.dtype = dtype
        self.multiple_of = int(getattr(refiner, "multiple_of", 1))
        self.receptive_radius = int(radius)
        mo = self.multiple_of
        self.halo = -(-self.receptive_radius // mo) * mo
        step = math.lcm(mo, BLOCK)
        self.chunk = -(-max(int(chunk), 1) // step) * step
        # along a clipped axis at most two chunks long, one chunk spans it (its window does)
        edges = []
        for a in range(3):
            lo, hi = int(stats.clip_lo[a]), int(stats.clip_hi[a])
            span = hi - lo
            one = lo == 0 and span <= 2 * self.chunk
            edges.append(-(-span // step) * step if one else self.chunk)
        #: output chunk edges per axis, voxels
        self.edges = tuple(edges)
        self._edges_t = torch.tensor(edges, device=device)
        self.max_window_voxels = int(max_window_voxels)
        specs: dict[str, tuple[tuple[int, ...], torch.dtype, float]] = {
            "psi": ((int(model.field_channels),), dtype, 0.0),
            "tsdf": ((), torch.float32, 1.0),
        }
        self.pools = BlockPools(device, BLOCK, specs, budget)
        self.stale = torch.zeros(0, dtype=torch.bool, device=device)
        self._empty: Tensor | None = None
        self.last_refined_chunks = 0
        self.total_refined_chunks = 0
        self.last_refined_windows = 0

    def memory_bytes(self) -> int:
        return self.pools.memory_bytes() + self.stale.numel()

    def needed_blocks(self) -> Tensor:
        """``(M, 3)``: the allocated input blocks and their 26 neighbours, distinct (those with
        a voxel inside the clip box)."""
        b = self.stats.pools.blocks()
        if b.numel() == 0:
            return b
        near = (b[:, None, :] + _NEIGHBOURS.to(b.device)[None]).reshape(-1, 3)
        return self.stats.blocks_in_clip(unpack_keys(torch.unique(pack_keys(near))))

    def _chunks_near(self, blocks: Tensor, radius: int) -> Tensor:
        """``(K, 3)`` distinct chunks within ``radius`` voxels of ``(B, 3)`` blocks."""
        if blocks.numel() == 0:
            return blocks
        lo = floor_div(blocks * BLOCK - radius, self._edges_t)
        hi = floor_div((blocks + 1) * BLOCK - 1 + radius, self._edges_t)
        span = int((hi - lo).max()) + 1
        r = torch.arange(span, device=blocks.device)
        offs = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)
        cand = (lo[:, None, :] + offs[None]).reshape(-1, 3)
        ok = (cand <= hi.repeat_interleave(offs.shape[0], dim=0)).all(dim=1)
        return unpack_keys(torch.unique(pack_keys(cand[ok])))

    def stale_chunks(self, need: Tensor | None = None) -> Tensor:
        """``(K, 3)`` the chunks the next :meth:`refresh` runs: those within the receptive
        radius of a changed input block, and those holding a needed block (``need``, default
        :meth:`needed_blocks`) never refined."""
        sp = self.stats.pools
        n = len(sp)
        dirty = sp.blocks()[self.stats.dirty[:n]] if n else sp.local[:0]
        chunks = self._chunks_near(dirty, self.receptive_radius)
        if need is None:
            need = self.needed_blocks()
        missing = need[self.pools.find(need) < 0] if need.numel() else need
        if missing.numel():
            chunk_of = floor_div(missing * BLOCK, self._edges_t)
            more = unpack_keys(torch.unique(pack_keys(chunk_of)))
            chunks = unpack_keys(torch.unique(pack_keys(torch.cat([chunks, more]))))
        return chunks

    @torch.no_grad()
    def refresh(self) -> int:
        """Bring ``V_psi`` up to date with the statistics; returns the chunks refined."""
        need = self.needed_blocks()
        chunks = self.stale_chunks(need)
        self.last_refined_chunks = self.last_refined_windows = 0
        if chunks.numel() == 0 or need.numel() == 0:
            self.stats.dirty.zero_()
            return 0
        of = floor_div(need * BLOCK, self._edges_t)  # the chunk of each needed block
        order = torch.argsort(pack_keys(of))
        need, of_keys = need[order], pack_keys(of)[order]
        keys = pack_keys(chunks)
        start = torch.searchsorted(of_keys, keys).tolist()
        stop = torch.searchsorted(of_keys, keys, right=True).tolist()
        # each chunk's output box: the box of its blocks that can be asked about
        boxes = []
        for c, a, b in zip(chunks.tolist(), start, stop):
            if a == b:
                continue  # no block here can be asked about
            blocks = need[a:b]
            lo = (blocks.min(dim=0).values * BLOCK).tolist()
            hi = ((blocks.max(dim=0).values + 1) * BLOCK).tolist()
            boxes.append((c, blocks, lo, hi))
        windows = self.windows(boxes)
        for lo, hi, blocks, _ in windows:
            self._refine_window(lo, hi, blocks)
        self.stats.dirty.zero_()
        self.last_refined_chunks = sum(w[3] for w in windows)
        self.last_refined_windows = len(windows)
        self.total_refined_chunks += self.last_refined_chunks
        return self.last_refined_chunks

    def _window(self, lo: Sequence[int], hi: Sequence[int]) -> tuple[list[int], list[int]]:
        """The input window of the output box ``[lo, hi)``: the box and the halo, origins on the
        refiner's lattice; at a clipped face the window stops there and the refiner pads it
        with zeros, as the dense field's at its grid's faces."""
        h, mo = self.halo, self.multiple_of
        clo, chi = self.stats.clip_lo.tolist(), self.stats.clip_hi.tolist()
        wlo = [max(c, (a - h) // mo * mo) for a, c in zip(lo, clo)]
        whi = [min(c, -(-(b + h) // mo) * mo) for b, c in zip(hi, chi)]
        return wlo, whi

    def _voxels(self, lo: Sequence[int], hi: Sequence[int]) -> int:
        """Voxels of the input window of the output box ``[lo, hi)``."""
        wlo, whi = self._window(lo, hi)
        return int(np.prod([b - a for a, b in zip(wlo, whi)]))

    def windows(self, boxes: list) -> list[tuple[list[int], list[int], Tensor, int]]:
        """``(lo, hi, blocks, chunks)`` output boxes to refine: the chunks' boxes (``(chunk,
        blocks, lo, hi)``) in one window when it stays under :attr:`max_window_voxels`,
        otherwise runs of consecutive chunks along x merged while it does."""
        if not boxes:
            return []
        ulo = [min(g[2][i] for g in boxes) for i in range(3)]
        uhi = [max(g[3][i] for g in boxes) for i in range(3)]
        if self._voxels(ulo, uhi) <= self.max_window_voxels:  # all in one window
            return [(ulo, uhi, torch.cat([g[1] for g in boxes]), len(boxes))]
        boxes = sorted(boxes, key=lambda g: (g[0][1], g[0][2], g[0][0]))
        out: list[tuple[list[int], list[int], Tensor, int]] = []
        cur: list[Any] | None = None  # [chunk, lo, hi, [blocks], n]
        for c, blocks, lo, hi in boxes:
            if cur is not None and cur[0][1:] == c[1:] and c[0] == cur[0][0] + 1:
                mlo = [min(a, b) for a, b in zip(cur[1], lo)]
                mhi = [max(a, b) for a, b in zip(cur[2], hi)]
                if self._voxels(mlo, mhi) <= self.max_window_voxels:
                    cur = [c, mlo, mhi, [*cur[3], blocks], cur[4] + 1]
                    continue
            if cur is not None:
                out.append((cur[1], cur[2], torch.cat(cur[3]), cur[4]))
            cur = [c, lo, hi, [blocks], 1]
        if cur is not None:
            out.append((cur[1], cur[2], torch.cat(cur[3]), cur[4]))
        return out

    def _refine_window(self, lo: Sequence[int], hi: Sequence[int], blocks: Tensor) -> None:
        """Refine the output box ``[lo, hi)`` over its window and store ``blocks``' voxels."""
        wlo, whi = self._window(lo, hi)
        self.pools.ensure(blocks)  # may refuse (budget) before this window is written
        self.stale = self.pools.flags(self.stale)
        y = self.model.refine(self.stats.input_volumes(wlo, whi))[0]
        dims = tuple(y.shape[1:])
        coords = (blocks[:, None, :] * BLOCK + self.pools.local[None]).reshape(-1, 3)
        coords = coords - torch.tensor(wlo, device=coords.device)
        # voxels past a clipped face take the face's values (a dense grid's border clamp)
        coords = torch.minimum(coords.clamp(min=0), torch.tensor(dims, device=coords.device) - 1)
        lin = tsdf_fusion.linear_index(coords, dims)  # type: ignore[arg-type]
        vals = y.reshape(y.shape[0], -1).index_select(1, lin).T
        slots = self.pools.find(blocks)
        psi = self.pools.pools["psi"]
        psi.index_copy_(0, self.pools.rows(slots), vals.to(psi.dtype))
        self.stale[slots] = True

    def empty(self) -> Tensor:
        """``(C_psi,)`` float32: ``V_psi`` far from every observation (computed once)."""
        if self._empty is None:
            side = [2 * self.halo + self.multiple_of] * 3
            self._empty = empty_response(self.model, self.stats.channels, side, self.device)
            self._empty = self._empty.to(self.dtype).float()
        return self._empty

    def sample(self, points: Tensor, lower: Tensor, voxel_size: float) -> tuple[Tensor, Tensor]:
        """Trilinear ``V_psi`` ``(P, C)`` float32 at world points (voxel centres at
        ``lower + (i + 0.5) * voxel_size``; 8-corner gather), and ``inside`` (all true: the map
        has no faces). Corners in no refined block hold :meth:`empty`, the refiner's response
        to empty space (what a dense field holds far from every observation)."""
        p = self.pools
        n = points.shape[0]
        inside = torch.ones(n, dtype=torch.bool, device=points.device)
        empty = self.empty()
        if len(p) == 0:
            return empty.expand(n, -1).clone(), inside
        if n <= SAMPLE_CHUNK:
            return self._sample(points, lower, voxel_size), inside
        parts = [self._sample(q, lower, voxel_size) for q in points.split(SAMPLE_CHUNK)]
        return torch.cat(parts), inside

    def _sample(self, points: Tensor, lower: Tensor, voxel_size: float) -> Tensor:
        p, dev = self.pools, points.device
        idx = (points.float().contiguous() - lower) / voxel_size - 0.5
        i0f = idx.floor()
        f = idx - i0f
        i0 = i0f.long()
        # the base corner's block; a +1 corner leaves it only where the base is on its last voxel
        b0 = floor_div(i0, BLOCK)
        l0 = i0 - b0 * BLOCK
        hb = p.hash
        s0 = hb.find(pack_keys(b0))
        pack_keys(b0 + 1)  # the range check of the neighbours (raises far from the origin)
        corners = _CORNERS.to(dev)  # (8, 3)
        cross = (l0 == BLOCK - 1)[:, None, :] & corners.bool()[None]  # (P, 8, 3)
        slots = s0[:, None].expand(-1, 8).clone()
        leave = cross.any(dim=2).reshape(-1).nonzero().squeeze(1)
        if leave.numel():
            nb = b0.repeat_interleave(8, dim=0).index_select(0, leave)
            nb = nb + cross.reshape(-1, 3).index_select(0, leave).long()
            slots.view(-1)[leave] = hb.find(pack_keys(nb, check=False))
        lj = l0[:, None, :] + corners[None] - cross.long() * BLOCK  # (P, 8, 3)
        rows = slots.clamp(min=0) * p.per + (lj[..., 0] * BLOCK + lj[..., 1]) * BLOCK + lj[..., 2]
        fw = torch.stack([1 - f, f], dim=1)  # (P, 2, 3): the weights of the 0 and 1 corners
        ax = corners.T  # (3, 8)
        w = fw[:, ax[0], 0] * fw[:, ax[1], 1] * fw[:, ax[2], 2]  # (P, 8)
        gone = slots < 0
        missing = torch.where(gone, w, torch.zeros((), device=dev)).sum(dim=1)
        w = torch.where(gone, torch.zeros((), device=dev), w)
        pool = p.pools["psi"]
        vals = pool.index_select(0, rows.reshape(-1)).view(rows.shape[0], 8, pool.shape[1])
        z = torch.bmm(w[:, None, :], vals.float())[:, 0]
        return z.addcmul_(missing[:, None], self.empty()[None])

    @torch.no_grad()
    def decoded(self, decoder: Decoder, query_chunk: int = DEFAULT_QUERY_CHUNK) -> None:
        """Decode the TSDF head at the voxel centres of the blocks refined since last time."""
        n = len(self.pools)
        slots = self.stale[:n].nonzero().squeeze(1)
        if slots.numel() == 0:
            return
        pools = self.pools.pools
        rows = self.pools.rows(slots)
        for part in rows.split(query_chunk):
            z = pools["psi"].index_select(0, part).float()
            inside = torch.ones(z.shape[0], dtype=torch.bool, device=z.device)
            pools["tsdf"].index_copy_(0, part, decoder.decode_tsdf(z, inside).float().reshape(-1))
        self.stale[slots] = False


# ----------------------------------------------------------------------------- the field
class SparseFeatureField(FeatureField):
    """:class:`~uniffield.field.FeatureField` on sparse voxel blocks (module docstring).

    Args:
        model: a trained :class:`~uniffield.model.UniFFieldModel`.
        grid: the voxel lattice: origin and voxel size; its dims only bound the dense views
            (:meth:`refined`, :meth:`observed`) and nothing else.
        mode: ``"lazy"`` only.
        chunk: output chunk edge of the refinement, voxels (``"auto"``: :data:`DEFAULT_CHUNK`).
        dtype, refined_dtype, device, config, query_chunk: as for ``FeatureField``.
        block_size: 8 only (the blocks of the storage).
        max_gb: memory budget of the blocks (statistics and ``V_psi``), GB (1e9 bytes): a frame
            whose new blocks would exceed it is refused before anything is allocated
            (:class:`~uniffield.errors.MemoryBudgetError`); a refinement that would is refused
            before the chunk is written.
        max_window_voxels: bound on a refinement window (runs of chunks along x share one
            window under it; a chunk's own window may exceed it).
        clip: where frames fuse (:data:`CLIPS`): ``"none"`` (default: anywhere, the map grows in
            every direction), ``"z"`` (within the grid's z range), ``"grid"`` (within the grid).
        allocate: which blocks a frame allocates (:data:`ALLOCATE`): ``"frustum"`` (default:
            the dense field's voxels, the same outputs) or ``"observed"`` (where its depth
            observes: memory follows the observed space).
    """

    #: its volumes are blocks, not dense tensors (what needs dense ones refuses it)
    live_volumes = False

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
        block_size: int = BLOCK,
        max_gb: float = 8.0,
        query_chunk: int = DEFAULT_QUERY_CHUNK,
        max_window_voxels: int = DEFAULT_MAX_WINDOW_VOXELS,
        clip: str = "none",
        allocate: str = "frustum",
        **unused: Any,
    ) -> None:
        check_model_and_grid("SparseFeatureField", model, grid)
        if mode != "lazy":
            raise InputError(
                f"SparseFeatureField: mode={mode!r} is not available on sparse blocks; use "
                "mode=lazy (or the dense field for average mode)"
            )
        if int(block_size) != BLOCK:
            raise InputError(f"SparseFeatureField: block_size must be {BLOCK}, got {block_size}")
        if not (float(max_gb) > 0):
            raise InputError(f"SparseFeatureField: max_gb must be > 0, got {max_gb}")
        check_settings("SparseFeatureField", {"query_chunk": query_chunk}, dtype, refined_dtype)
        if chunk is None or chunk == "auto":
            edge = DEFAULT_CHUNK
        elif isinstance(chunk, (int, np.integer)):
            edge = int(chunk)
        else:
            c = [int(v) for v in chunk]  # type: ignore[union-attr]
            if len(c) != 3 or len(set(c)) != 1:
                raise InputError(f"SparseFeatureField: chunk must be one edge, got {chunk}")
            edge = c[0]
        if edge < 1:
            raise InputError(f"SparseFeatureField: chunk must be >= 1, got {chunk}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.grid = grid
        self.mode = "lazy"
        self.dtype = dtype
        self.refined_dtype = refined_dtype or dtype
        self.config = config
        self.block_size = BLOCK
        self.max_gb = float(max_gb)
        self.query_chunk = int(query_chunk)
        self.average_batch = 1
        self.max_window_voxels = int(max_window_voxels)
        self.extend = 0
        self.uncertainty = Propagation()
        self._stats = SparseStatistics(
            self.model,
            grid,
            dtype=dtype,
            device=self.device,
            budget=self._budget_stats,
            clip=clip,
            allocate=allocate,
        )
        self.clip = clip
        self.allocate = allocate
        self._volume = SparseRefined(
            self.model,
            self._stats,
            chunk=edge,
            dtype=self.refined_dtype,
            device=self.device,
            budget=self._budget_refined,
            max_window_voxels=int(max_window_voxels),
        )
        self._decoder = Decoder(self.model, grid, self.device)
        self._plan = None
        self._cache = None
        self.frames_integrated = 0
        self._method = None
        self.semantics = None
        self.views = None

    # ------------------------------------------------------------------ the budget
    def _refuse(self, need: int, what: str) -> None:
        if need > self.max_gb * 1e9:
            raise MemoryBudgetError(
                f"SparseFeatureField: {what} would need about {need / 1e9:.2f} GB, more than "
                f"max_gb={self.max_gb:g} (the field holds {self.memory_bytes / 1e9:.2f} GB in "
                f"{len(self._stats.pools):,} input blocks). Options: coarser voxels, a shorter "
                "depth range, float16 storage (dtype), or a larger budget"
            )

    def _budget_stats(self, nbytes: int) -> None:
        # the refined blocks grow with the input blocks: count them at the current ratio
        # (the pools only grow when frames arrive, after the constructor made both parts)
        refined, stats = self._volume.pools, self._stats.pools
        ratio = max(1.0, len(refined) / len(stats)) if len(stats) else 1.0
        blocks = nbytes / stats.bytes_per_block()
        psi = int(blocks * ratio * refined.bytes_per_block())
        self._refuse(nbytes + psi, "the new frame's blocks")

    def _budget_refined(self, nbytes: int) -> None:
        self._refuse(nbytes + self._stats.pools.memory_bytes(), "refining the new blocks")

    # ------------------------------------------------------------------ properties
    @property
    def multiple_of(self) -> int:
        return self._volume.multiple_of

    @property
    def receptive_radius(self) -> int | None:
        return self._volume.receptive_radius

    @property
    def halo(self) -> int:
        return self._volume.halo

    @property
    def chunk(self) -> tuple[int, int, int]:
        return self._volume.edges  # type: ignore[return-value]

    @property
    def plan(self) -> Any:
        raise InputError("SparseFeatureField has no dense chunk plan (the refinement is per block)")

    @property
    def num_chunks(self) -> int:
        """Chunks that hold a refined block."""
        b = self._volume.pools.blocks()
        if b.numel() == 0:
            return 0
        return int(torch.unique(pack_keys(floor_div(b * BLOCK, self._volume._edges_t))).numel())

    @property
    def num_blocks(self) -> int:
        """Allocated input blocks."""
        return len(self._stats.pools)

    @property
    def observed_fraction(self) -> float:
        """Fraction of the allocated voxels seen by at least one frame."""
        n = len(self._stats.pools) * self._stats.pools.per
        return float((self._stats.count[:n] > 0).float().mean()) if n else 0.0

    @property
    def uncertainty_method(self) -> Any:
        return self._method

    @uncertainty_method.setter
    def uncertainty_method(self, method: Any) -> None:
        from uniffield.uncertainty.heteroscedastic import Heteroscedastic, PlainLoss

        if method is not None and not isinstance(method, (Heteroscedastic, PlainLoss)):
            raise InputError(
                f"SparseFeatureField: uncertainty method {type(method).__name__} is not "
                "available on sparse blocks yet (heteroscedastic, the default, is); use the "
                "dense field (backend=dense)"
            )
        FeatureField.uncertainty_method.fset(self, method)  # type: ignore[attr-defined]

    def _tensors(self) -> dict[str, Tensor]:
        t = {f"stats.{k}": v for k, v in self._stats.tensors().items()}
        t.update({f"refined.{k}": v for k, v in self._volume.pools.pools.items()})
        return t

    @property
    def memory_bytes(self) -> int:
        return self._stats.memory_bytes() + self._volume.memory_bytes()

    @property
    def bytes_per_voxel(self) -> float:
        """Bytes per allocated input voxel."""
        n = len(self._stats.pools) * self._stats.pools.per
        return self.memory_bytes / n if n else 0.0

    def stats(self) -> dict[str, Any]:
        return {
            "frames_integrated": self.frames_integrated,
            "observed_fraction": self.observed_fraction,
            "memory_bytes": self.memory_bytes,
            "bytes_per_voxel": self.bytes_per_voxel,
            "input_blocks": len(self._stats.pools),
            "refined_blocks": len(self._volume.pools),
            "voxel_size": self.grid.voxel_size,
            "mode": self.mode,
            "dtype": str(self.dtype).replace("torch.", ""),
            "chunk": list(self._volume.edges),
            "dirty_chunks": int(self._volume.stale_chunks().shape[0]),
            "last_refined_chunks": self.last_refined_chunks,
            "total_refined_chunks": self.total_refined_chunks,
        }

    def __repr__(self) -> str:
        return (
            f"SparseFeatureField({len(self._stats.pools)} blocks @ {self.grid.voxel_size} m, "
            f"frames={self.frames_integrated}, {self.memory_bytes / 1e6:.1f} MB)"
        )

    # ------------------------------------------------------------------ not on sparse blocks
    def attach_teacher(self, teacher: Any, **settings: Any) -> Any:
        raise InputError(
            "SparseFeatureField: fused teacher features are not available on sparse blocks yet; "
            "use the dense field (backend=dense) for attach_teacher"
        )

    def realisation(self, refine: Any = None, volume: Tensor | None = None) -> FeatureField:
        raise InputError("SparseFeatureField: realisations (MC dropout) need the dense field")

    def split_field_extend_check(self) -> None:
        if self.extend:
            raise InputError(
                "SparseFeatureField: extend > 0 in renders is not available on sparse blocks "
                "yet (meshes take extend)"
            )

    # ------------------------------------------------------------------ refinement
    def invalidate(self) -> None:
        """Mark every input block as changed: the next query refines everything again."""
        self._stats.dirty.fill_(True)

    @torch.no_grad()
    def refresh(self) -> None:
        """Bring ``V_psi`` (and nothing else) up to date with the integrated frames."""
        self.model.eval()
        self._volume.refresh()

    @torch.no_grad()
    def refined(self) -> Tensor:
        """``V_psi`` over the grid's dims ``(1, C, X, Y, Z)``, brought up to date: a dense
        **copy** (:meth:`SparseRefined.empty` where no block is refined)."""
        self.refresh()
        vol = self._volume
        v = vol.pools.box("psi", (0, 0, 0), self.grid.dims, fill=vol.empty())
        return v.permute(3, 0, 1, 2)[None]

    @torch.no_grad()
    def decoded_tsdf(self) -> Tensor:
        """The TSDF head at the voxel centres of the grid's dims (a dense copy, +1 where no
        block is refined)."""
        self.refresh()
        self._volume.decoded(self._decoder, self.query_chunk)
        return self._volume.pools.box("tsdf", (0, 0, 0), self.grid.dims)

    def _features(self) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        """``points -> (z, inside)`` on the up-to-date ``V_psi``."""
        self.refresh()
        vol, vs = self._volume, self.grid.voxel_size
        lower = torch.as_tensor(self.grid.lower, dtype=torch.float32, device=self.device)
        return lambda points: vol.sample(points, lower, vs)

    @property
    def field_fn(self) -> Callable[[Tensor], dict[str, Tensor]]:
        features, decoder = self._features(), self._decoder
        return lambda points: decoder.decode(*features(points))

    def _observed_lookup(self) -> Callable[[Tensor], Tensor]:
        """``ijk (P, 3) long -> (P,) bool``: whether those voxels were observed."""
        return self._stats.observed_at

    def _masked(self, fn: Callable[[Tensor], dict[str, Tensor]]) -> Callable:
        """``fn`` with its TSDF +1 (free) at points whose voxel was not observed."""
        self.split_field_extend_check()
        lower = torch.as_tensor(self.grid.lower, dtype=torch.float32, device=self.device)
        vs, observed_at = self.grid.voxel_size, self._observed_lookup()

        def masked(points: Tensor) -> dict[str, Tensor]:
            out = fn(points)
            ijk = ((points.float() - lower) / vs).floor().long()
            keep = observed_at(ijk).reshape(-1, 1)
            out["tsdf"] = torch.where(keep, out["tsdf"], torch.ones_like(out["tsdf"]))
            return out

        return masked

    def split_field(self, outputs: Sequence[str] | None = None) -> Any:
        """The field as a :class:`uniffield.rendering.fast.SplitField` over the box of the
        refined blocks (its decoded TSDF +1 where nothing was observed)."""
        from uniffield.rendering.fast import SplitField

        self.split_field_extend_check()
        features = self._features()
        self._volume.decoded(self._decoder, self.query_chunk)
        b = self._volume.pools.blocks()
        if b.numel() == 0:
            lo, dims = (0, 0, 0), (2, 2, 2)
        else:
            lo = tuple((b.min(dim=0).values * BLOCK).tolist())
            dims = tuple(((b.max(dim=0).values + 1) * BLOCK).tolist())
            dims = tuple(d - a for a, d in zip(lo, dims))
        tsdf = self._volume.pools.box("tsdf", lo, dims)
        observed = self._stats.observed_box(lo, dims)
        tsdf = torch.where(observed, tsdf, torch.ones_like(tsdf))
        decoder = self._decoder

        def decode(z: Tensor, inside: Tensor | None = None) -> dict[str, Tensor]:
            return decoder.decode(z, inside, outputs)

        return SplitField(
            features=features,
            decode=decode,
            decode_tsdf=decoder.decode_tsdf,
            tsdf_volume=tsdf,
            grid=self.grid.sub_grid(lo, dims),
            truncation=self.truncation,
            observed=observed,
        )

    def propagation_features(self) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        return self._features()

    # ------------------------------------------------------------------ meshing
    @torch.no_grad()
    def mesh(
        self,
        color: str | np.ndarray | Callable[[np.ndarray], np.ndarray] | None = "rgb",
        level: float = 0.0,
        extend: int = 0,
        slab: int = 64,
    ) -> Mesh:
        """Marching cubes of the decoded TSDF over the observed voxels (and ``extend`` steps of
        completion past them), in slabs of ``slab`` voxels along x that overlap by one voxel,
        their seams welded; see :meth:`FeatureField.mesh`."""
        from uniffield.geometry.mesh import completion_mask, empty_mesh, extract_mesh

        _check_mesh_color(color)
        if int(extend) < 0:
            raise InputError(f"FeatureField.mesh: extend must be >= 0, got {extend}")
        if int(slab) < 2:
            raise InputError(f"SparseFeatureField.mesh: slab must be >= 2, got {slab}")
        e = int(extend)
        bounds = self._stats.voxel_bounds()
        if bounds is None:
            return empty_mesh(color is not None)
        self.refresh()
        self._volume.decoded(self._decoder, self.query_chunk)
        vlo = [v - e for v in bounds[0]]
        vhi = [v + e for v in bounds[1]]
        stats, pools = self._stats, self._volume.pools
        parts = []
        for lo, dims in slab_boxes(vlo, vhi, int(slab)):
            if e:
                lo_e = tuple(v - e for v in lo)
                dims_e = tuple(d + 2 * e for d in dims)
                where = stats.pools.box_index(lo_e, dims_e)
                seen = stats.observed_box(lo_e, dims_e, where)
                big = completion_mask(seen, e, stats.box("count", lo_e, dims_e, where) > 0)
                obs = torch.from_numpy(np.ascontiguousarray(big[e:-e, e:-e, e:-e]))
                obs = obs.to(self.device)
            else:
                obs = stats.observed_box(lo, dims)
            if not bool(obs.any()):
                continue
            tsdf = torch.where(obs, pools.box("tsdf", lo, dims), torch.ones((), device=obs.device))
            parts.append(extract_mesh(tsdf, obs.float(), self.grid.sub_grid(lo, dims), level=level))
        mesh = weld(parts, 1e-3 * self.grid.voxel_size)
        return mesh if color is None else self.colorize(mesh, color)

    # ------------------------------------------------------------------ files
    def state_tensors(self, include_refined: bool = False) -> dict[str, Tensor]:
        """The model's weights as ``model.*``, the input blocks as ``stats.*`` (hash and used
        pool rows) and, with ``include_refined``, ``V_psi``'s blocks as ``refined.*``."""
        t = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        t.update(self._stats.pools.state("stats"))
        if include_refined:
            self.refresh()
            t.update(self._volume.pools.state("refined"))
        return t

    def save(self, path: str | Path, include_refined: bool = False) -> Path:
        """Write the field to one ``.uff`` file (:mod:`uniffield.field.fileformat`, metadata
        ``backend: sparse``): the model, the input blocks and, with ``include_refined``,
        ``V_psi``'s blocks (otherwise refined again on load)."""
        if self.config is None:
            raise InputError(
                "FeatureField.save: the field has no model config; build it with "
                "SparseFeatureField.from_checkpoint or pass config=<the training config>"
            )
        meta = fileformat.field_metadata(self, include_refined)
        meta.update(
            backend="sparse",
            max_gb=self.max_gb,
            clip=self.clip,
            allocate=self.allocate,
            sparse_chunk=self._volume.chunk,
        )
        tensors = {
            k: v.detach().cpu().contiguous() for k, v in self.state_tensors(include_refined).items()
        }
        fileformat.save_field_file(path, tensors, meta)
        return Path(path)

    @classmethod
    def from_file(
        cls,
        path: str | Path,
        tensors: dict[str, Tensor],
        meta: dict[str, Any],
        device: str | torch.device = "cpu",
        **kw: Any,
    ) -> SparseFeatureField:
        """The field of a read sparse field file (what :meth:`FeatureField.load` calls)."""
        model, grid, args = fileformat.field_arguments(path, tensors, meta)
        args["max_gb"] = float(meta.get("max_gb", 8.0))
        args["clip"] = str(meta.get("clip", "none"))
        args["allocate"] = str(meta.get("allocate", "frustum"))
        args["chunk"] = int(meta.get("sparse_chunk", DEFAULT_CHUNK))
        field = cls(model, grid, **{**args, "device": device, **kw})
        field._stats.pools.load(tensors, "stats", str(path))
        n = len(field._stats.pools)
        field._stats.dirty = torch.ones(
            field._stats.pools.capacity, dtype=torch.bool, device=device
        )
        psi = tensors.get("refined.psi")
        # a V_psi stored in an older channel layout is refined again (it is a function of the
        # statistics)
        current = psi is not None and int(psi.shape[-1]) == int(model.field_channels)
        if meta.get("has_refined") and current:
            field._volume.pools.load(tensors, "refined", str(path))
            cap = field._volume.pools.capacity
            field._volume.stale = torch.ones(cap, dtype=torch.bool, device=field.device)
            field._stats.dirty.zero_()
        field._stats.dirty[n:] = False
        field.frames_integrated = int(meta.get("frames_integrated", 0))
        return field


FIELD_LOADERS["sparse"] = SparseFeatureField.from_file
