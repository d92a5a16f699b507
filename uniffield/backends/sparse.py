"""Sparse voxel-block backend: blocks allocated only where frames see surfaces; the map grows.

Voxels live in ``block_size``:sup:`3` blocks (8 voxels per edge by default, like Open3D's
``VoxelBlockGrid``). A :class:`BlockHash` maps block coordinates to slots of one pool per
volume (fixed-size segments of ``segment_blocks`` blocks, added as the map grows, never
copied), and a frame allocates the blocks within the truncation
distance of its depth points (:func:`uniffield.fusion.tsdf.surface_block_boxes`) before it
fuses into them with the dense backend's arithmetic (:func:`uniffield.fusion.tsdf.
integrate_voxels`). The grid gives the origin and voxel size; its ``dims`` only bound the
dense views (:meth:`SparseBackend.volume`, ``tsdf()``...): blocks outside them are allocated,
fused and meshed like any other, so the scene's bounds need not be known in advance.

Memory grows with the observed surface: a frame's new blocks are counted against
``max_gb`` before anything is allocated, and a frame that would exceed it is refused with
:class:`~uniffield.errors.MemoryBudgetError`, leaving the map as it was.

On the voxels of blocks inside the grid, the sparse backend computes bit for bit what the dense
backend's culled path computes (``tests/test_backends.py``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from uniffield.backends.base import VolumeBackend
from uniffield.errors import InputError, MemoryBudgetError
from uniffield.fusion import tsdf as fusion
from uniffield.types import Mesh, RGBDFrame, VoxelGrid

#: Block coordinates are packed into one int64 key, 21 bits per axis, offset by this.
_KEY_OFFSET = 1 << 20
_KEY_BITS = 21


def pack_keys(blocks: Tensor, check: bool = True) -> Tensor:
    """``(B,)`` int64 keys of ``(B, 3)`` block coordinates (each within ``+-2^20``), sorted as
    the coordinates are in C order; ``check=False`` skips the range check (for coordinates a
    checked call already bounds).

    Raises:
        InputError: for coordinates out of range (a block about 335 km from the origin at 4 cm).
    """
    if check and blocks.numel() and (blocks.min() < -_KEY_OFFSET or blocks.max() >= _KEY_OFFSET):
        raise InputError(
            f"sparse backend: block coordinates {blocks.min().item()}..{blocks.max().item()} "
            f"are beyond +-{_KEY_OFFSET} blocks from the grid origin (a pose or depth in the "
            "wrong units?)"
        )
    b = blocks + _KEY_OFFSET
    return (b[:, 0] << (2 * _KEY_BITS)) | (b[:, 1] << _KEY_BITS) | b[:, 2]


def unpack_keys(keys: Tensor) -> Tensor:
    """``(B, 3)`` block coordinates of :func:`pack_keys` keys."""
    mask = (1 << _KEY_BITS) - 1
    return (
        torch.stack([keys >> (2 * _KEY_BITS), (keys >> _KEY_BITS) & mask, keys & mask], dim=-1)
        - _KEY_OFFSET
    )


class BlockHash:
    """Block keys to pool slots: a sorted key array searched with ``torch.searchsorted``.

    Works on any torch device without a compiled hash map; slots are handed out in insertion
    order and never move, so the pools only grow at their end.
    """

    def __init__(self, device: torch.device) -> None:
        self.keys = torch.zeros(0, dtype=torch.long, device=device)  # sorted
        self.slots = torch.zeros(0, dtype=torch.long, device=device)  # slot of each key

    def __len__(self) -> int:
        return int(self.keys.numel())

    def find(self, keys: Tensor) -> Tensor:
        """Slots of ``keys`` (any order), ``-1`` where absent."""
        if len(self) == 0:
            return torch.full_like(keys, -1)
        pos = torch.searchsorted(self.keys, keys).clamp_(max=len(self) - 1)
        hit = self.keys.index_select(0, pos) == keys
        return torch.where(hit, self.slots.index_select(0, pos), -1)

    def missing(self, keys: Tensor) -> Tensor:
        """The distinct ``keys`` not in the hash, sorted."""
        keys = torch.unique(keys)
        return keys[self.find(keys) < 0]

    def insert(self, new_keys: Tensor) -> None:
        """Add distinct, sorted keys that are absent; their slots follow the existing ones."""
        m = int(new_keys.numel())
        if m == 0:
            return
        n = len(self)
        new_slots = torch.arange(n, n + m, device=self.keys.device)
        # merge two sorted arrays: each new key's final position is its rank among the old keys
        # plus its own index
        pos_new = torch.searchsorted(self.keys, new_keys) + torch.arange(m, device=new_keys.device)
        is_new = torch.zeros(n + m, dtype=torch.bool, device=new_keys.device)
        is_new[pos_new] = True
        keys = torch.empty(n + m, dtype=torch.long, device=new_keys.device)
        slots = torch.empty_like(keys)
        keys[pos_new], slots[pos_new] = new_keys, new_slots
        old_pos = (~is_new).nonzero().squeeze(1)
        keys[old_pos], slots[old_pos] = self.keys, self.slots
        self.keys, self.slots = keys, slots

    @staticmethod
    def consistent(keys: Tensor, slots: Tensor) -> bool:
        """Whether stored ``keys`` and ``slots`` form a hash: the same shape, keys strictly
        increasing, slots a permutation of ``0..n-1``."""
        n = int(keys.numel())
        if slots.shape != keys.shape:
            return False
        if n and not torch.equal(torch.sort(slots).values, torch.arange(n, device=slots.device)):
            return False
        return n < 2 or bool((keys[1:] > keys[:-1]).all())

    def blocks_by_slot(self) -> Tensor:
        """``(B, 3)`` block coordinates, row ``s`` the block of slot ``s``."""
        out = torch.empty_like(self.keys)
        out[self.slots] = self.keys
        return unpack_keys(out)

    def memory_bytes(self) -> int:
        return 2 * len(self) * 8


class SparseBackend(VolumeBackend):
    """Voxel blocks in a hash, allocated where frames see surfaces (a map that grows).

    Args:
        grid: origin and voxel size of the map's voxel indexing; ``dims`` bound the dense views
            only (blocks outside them are stored too).
        truncation, max_weight, depth_min, depth_max, device, dtype: see
            :class:`~uniffield.backends.base.VolumeBackend`.
        block_size: block edge, voxels.
        tile: pixel tile edge used to find a frame's blocks.
        max_gb: memory budget of the pools and the hash, GB (1e9 bytes); a frame whose new blocks
            would exceed it is refused before anything is allocated.
        segment_blocks: blocks per pool segment: the pools grow by whole segments (never copied;
            at most one segment unused).

    >>> from uniffield.types import VoxelGrid
    >>> b = SparseBackend(VoxelGrid((0, 0, 0), 0.04, (16, 16, 16)))
    >>> b.num_blocks, b.tsdf().shape
    (0, torch.Size([16, 16, 16]))
    """

    #: :meth:`volume` returns dense copies.
    live_volumes = False

    def __init__(
        self,
        grid: VoxelGrid,
        truncation: float = 3.0,
        max_weight: float = math.inf,
        depth_min: float = 0.1,
        depth_max: float = 5.0,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        block_size: int = 8,
        tile: int = 8,
        max_gb: float = 8.0,
        segment_blocks: int = 1024,
    ) -> None:
        if int(block_size) < 1 or int(tile) < 1:
            raise InputError(f"backend: block_size and tile must be >= 1, got {block_size}, {tile}")
        if not (max_gb > 0):
            raise InputError(f"backend.max_gb must be > 0, got {max_gb}")
        if int(segment_blocks) < 1:
            raise InputError(f"backend.segment_blocks must be >= 1, got {segment_blocks}")
        self.block_size = int(block_size)
        self.tile = int(tile)
        self.max_gb = float(max_gb)
        self.voxels_per_block = self.block_size**3
        #: blocks per pool segment: the pools grow by whole segments, never copied
        self.segment_blocks = int(segment_blocks)
        self._segments: dict[str, list[Tensor]] = {}
        self._fills: dict[str, float] = {}
        self._dtypes: dict[str, torch.dtype] = {}
        self._hash = BlockHash(torch.device(device))
        #: voxels updated by the last :meth:`integrate`.
        self.last_updated = 0
        super().__init__(grid, truncation, max_weight, depth_min, depth_max, device, dtype)
        self._local = fusion.block_offsets(self.block_size, self.device)
        bs = self.block_size
        self._local_lin = fusion.linear_index(self._local, (bs, bs, bs))

    # ----------------------------------------------------------------- storage
    @property
    def num_blocks(self) -> int:
        """Allocated blocks."""
        return len(self._hash)

    @property
    def capacity(self) -> int:
        """Blocks the allocated segments hold."""
        segs = next(iter(self._segments.values()), [])
        return len(segs) * self.segment_blocks

    def _bytes_per_block(self) -> int:
        """Bytes one block takes: every pool's channels at their dtypes, and its hash entry."""
        per_voxel = sum(v.shape[0] * self._dtypes[k].itemsize for k, v in self._volumes.items())
        return per_voxel * self.voxels_per_block + 16

    def add_volume(
        self, name: str, channels: int, fill: float = 0.0, dtype: torch.dtype | None = None
    ) -> Tensor:
        """Add a volume of ``channels`` to every block (present and future), filled with
        ``fill``; returns its dense view over the grid (a copy, see :meth:`volume`)."""
        if name in self._volumes:
            raise InputError(f"backend: volume {name!r} exists already")
        if int(channels) < 1:
            raise InputError(f"backend: volume {name!r} needs >= 1 channel, got {channels}")
        dt = dtype or self.dtype
        self._fills[name], self._dtypes[name] = float(fill), dt
        # the registry entry of the base class (names, channels); the storage is the segments
        segments = self.capacity // self.segment_blocks  # of the volumes there are
        self._volumes[name] = torch.empty((int(channels), 0), dtype=dt, device=self.device)
        self._segments[name] = [self._new_segment(name) for _ in range(segments)]
        return self.dense(name)

    def _new_segment(self, name: str) -> Tensor:
        c = self._volumes[name].shape[0]
        return torch.full(
            (c, self.segment_blocks * self.voxels_per_block),
            self._fills[name],
            dtype=self._dtypes[name],
            device=self.device,
        )

    def _reserve(self, blocks: int) -> None:
        """Add pool segments until ``blocks`` blocks fit, within ``max_gb``.

        Raises:
            MemoryBudgetError: before allocating anything, when the pools would exceed the budget.
        """
        if blocks <= self.capacity:
            return
        segments = -(-blocks // self.segment_blocks)
        need = segments * self.segment_blocks * self._bytes_per_block()
        if need > self.max_gb * 1e9:
            raise MemoryBudgetError(
                f"sparse backend: {blocks:,} blocks of {self.block_size}^3 voxels need about "
                f"{need / 1e9:.2f} GB, more than backend.max_gb={self.max_gb:g} (the map so far "
                f"holds {self.num_blocks:,} blocks, {self.memory_bytes() / 1e9:.2f} GB). "
                "Options: coarser voxels (grid.voxel_size), a shorter depth range "
                "(backend.depth_max), a 16-bit storage dtype (backend.dtype=float16), or a "
                "larger budget"
            )
        while self.capacity < blocks:
            for name in self._volumes:
                self._segments[name].append(self._new_segment(name))

    def memory_bytes(self) -> int:
        """Bytes held by the pools' segments and the hash."""
        held = sum(t.numel() * t.element_size() for segs in self._segments.values() for t in segs)
        return held + self._hash.memory_bytes()

    def _by_segment(self, slots: Tensor) -> list[tuple[int, int, int]]:
        """``(segment, first, stop)``: the rows of sorted ``slots`` in each segment."""
        seg = slots // self.segment_blocks
        ids, counts = torch.unique_consecutive(seg, return_counts=True)
        stops = torch.cumsum(counts, 0).tolist()
        starts = [0, *stops[:-1]]
        return list(zip(ids.tolist(), starts, stops))

    # ----------------------------------------------------------------- fusion
    def frame_blocks(self, ff: fusion.FusionFrame) -> Tensor:
        """``(B, 3)`` distinct block coordinates within the truncation distance of a prepared
        frame's depth points (not clipped to the grid), in C order."""
        lo, hi = fusion.surface_block_boxes(
            ff, self.grid, self.truncation_m, self.block_size, self.tile
        )
        lo, hi = fusion.distinct_boxes(lo, hi)
        if lo.numel() == 0:
            return lo
        # the dense path's difference array over the frame's own box of blocks
        first = lo.min(dim=0).values
        nb = (hi.max(dim=0).values - first + 1).tolist()
        return fusion._mark_boxes(lo - first, hi - first, nb) + first

    @torch.no_grad()
    def integrate(self, frame: RGBDFrame) -> None:
        fusion.check_frame(frame)
        ff = fusion.prepare_frame(frame, self.device, self.depth_min, self.depth_max)
        blocks = self.frame_blocks(ff)
        if blocks.numel() == 0:
            self.last_updated = 0
            self.frames_integrated += 1
            return
        keys = pack_keys(blocks)
        new = self._hash.missing(keys)
        self._reserve(self.num_blocks + int(new.numel()))  # may refuse: nothing changed yet
        self._hash.insert(new)
        slots, order = torch.sort(self._hash.find(keys))
        blocks = blocks.index_select(0, order)
        a, b = fusion.index_to_camera(self.grid, ff.world_to_camera)
        base = (blocks * self.block_size).float()
        local = self._local.float()[None]
        updated = 0
        tsdf, weight, color = (self._segments[k] for k in ("tsdf", "weight", "color"))
        for seg, i0, i1 in self._by_segment(slots):
            cam = fusion.voxel_camera_points(base[i0:i1, None, :], local, a, b).view(-1, 3)
            rel = (slots[i0:i1] - seg * self.segment_blocks) * self.voxels_per_block
            lin = (rel[:, None] + self._local_lin[None]).view(-1)
            updated += fusion.integrate_voxels(
                tsdf[seg][0],
                weight[seg][0],
                color[seg],
                lin,
                cam,
                ff,
                self.truncation_m,
                self.max_weight,
            )
        self.last_updated = updated
        self.frames_integrated += 1

    # ----------------------------------------------------------------- dense views
    def block_coords(self) -> Tensor:
        """``(B, 3)`` coordinates of the allocated blocks, by slot."""
        return self._hash.blocks_by_slot()

    def dense(
        self, name: str, lo: tuple[int, int, int] = (0, 0, 0), dims: tuple[int, ...] | None = None
    ) -> Tensor:
        """Volume ``name`` as a dense ``(C, *dims)`` tensor over voxels ``[lo, lo + dims)``
        (default the grid), the volume's fill value where no block is allocated (a copy)."""
        if name not in self._volumes:
            super().volume(name)  # the error naming the volumes
        c = self._volumes[name].shape[0]
        dims = tuple(int(v) for v in (dims or self.grid.dims))
        dt = self._dtypes[name]
        out = torch.full((c, *dims), self._fills[name], dtype=dt, device=self.device)
        if self.num_blocks == 0:
            return out
        lo_t = torch.tensor(lo, device=self.device)
        dims_t = torch.tensor(dims, device=self.device)
        bs, per = self.block_size, self.voxels_per_block
        first = self.block_coords() * bs - lo_t  # by slot
        near = ((first + bs > 0) & (first < dims_t)).all(dim=1).nonzero().squeeze(1)
        flat = out.view(c, -1)
        ar = torch.arange(per, device=self.device)
        for seg, i0, i1 in self._by_segment(near):
            rows = near[i0:i1]
            coords = (first.index_select(0, rows)[:, None, :] + self._local[None]).view(-1, 3)
            keep = ((coords >= 0) & (coords < dims_t)).all(dim=1).nonzero().squeeze(1)
            src = ((rows - seg * self.segment_blocks)[:, None] * per + ar[None]).view(-1)
            dst = fusion.linear_index(coords.index_select(0, keep), dims)
            pool = self._segments[name][seg]
            flat.index_copy_(1, dst, pool.index_select(1, src.index_select(0, keep)))
        return out

    def volume_pool(self, name: str) -> Tensor:
        """Volume ``name`` of every allocated block ``(C, num_blocks * bs^3)``, slot ``s``'s
        voxels in columns ``[s * bs^3, (s + 1) * bs^3)`` in C order (a copy)."""
        if name not in self._volumes:
            super().volume(name)
        used = self.num_blocks * self.voxels_per_block
        segs = self._segments[name]
        if not segs:
            return self._volumes[name]
        return torch.cat(segs, dim=1)[:, :used]

    def volume(self, name: str) -> Tensor:
        """Volume ``name`` over the grid's dims as a dense ``(C, X, Y, Z)`` **copy** (writes do
        not reach the backend)."""
        return self.dense(name)

    def extract_mesh(self, min_weight: float = 0.0, slab: int = 64) -> Mesh:
        """Marching cubes over every allocated block (also outside the grid's dims), in slabs
        of ``slab`` voxels along x that overlap by one voxel; the seams' vertices are welded."""
        from uniffield.geometry.mesh import empty_mesh, extract_mesh

        if self.num_blocks == 0:
            return empty_mesh(True)
        bs = self.block_size
        blocks = self.block_coords()
        vlo = (blocks.min(dim=0).values * bs).tolist()
        vhi = ((blocks.max(dim=0).values + 1) * bs).tolist()
        vs = self.grid.voxel_size
        parts = []
        for lo, dims in slab_boxes(vlo, vhi, slab):
            weight = self.dense("weight", lo, dims)[0]
            if not bool((weight > min_weight).any()):
                continue
            sub = self.grid.sub_grid(lo, dims)
            parts.append(
                extract_mesh(
                    self.dense("tsdf", lo, dims)[0],
                    weight,
                    sub,
                    color=self.dense("color", lo, dims),
                    min_weight=min_weight,
                )
            )
        return weld(parts, 1e-3 * vs)

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Tensor]:
        """The hash (``hash.keys``, ``hash.slots``), the used part of every pool as
        ``pools.<name>``, the grid and the settings."""
        sd: dict[str, Tensor] = {f"pools.{k}": self.volume_pool(k) for k in self._volumes}
        sd["hash.keys"] = self._hash.keys
        sd["hash.slots"] = self._hash.slots
        sd["block_size"] = torch.tensor(self.block_size, dtype=torch.int64)
        return {**sd, **self._state_header()}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore :meth:`state_dict` output.

        Raises:
            InputError: a state of another grid or block size, or inconsistent pools and hash.
        """
        grid = self._state_grid(state, "sparse backend state")
        try:
            keys = torch.as_tensor(state["hash.keys"]).to(self.device, torch.long)
            slots = torch.as_tensor(state["hash.slots"]).to(self.device, torch.long)
            bsz = int(state["block_size"])
        except KeyError as e:
            raise InputError(f"sparse backend state: missing key {e}") from None
        if grid != self.grid or bsz != self.block_size:
            raise InputError(
                f"sparse backend state: grid {grid} / block size {bsz} differ from this "
                f"backend's {self.grid} / {self.block_size}"
            )
        n = int(keys.numel())
        if not BlockHash.consistent(keys, slots):
            raise InputError("sparse backend state: the hash's keys and slots are inconsistent")
        pools = {k[len("pools.") :]: v for k, v in state.items() if k.startswith("pools.")}
        for name, v in pools.items():
            if v.ndim != 2 or v.shape[1] != n * self.voxels_per_block:
                raise InputError(
                    f"sparse backend state: pool {name!r} is {tuple(v.shape)}, expected "
                    f"(C, {n * self.voxels_per_block})"
                )
        sb, per = self.segment_blocks, self.voxels_per_block
        self._volumes, self._segments = {}, {}
        for name, v in pools.items():
            self._fills.setdefault(name, 0.0)
            self._dtypes[name] = v.dtype
            self._volumes[name] = torch.empty((v.shape[0], 0), dtype=v.dtype, device=self.device)
            segs = []
            for start in range(0, n, sb):
                seg = self._new_segment(name)
                part = v[:, start * per : min(n, start + sb) * per].to(self.device)
                seg[:, : part.shape[1]] = part
                segs.append(seg)
            self._segments[name] = segs
        self._hash.keys, self._hash.slots = keys.clone(), slots.clone()
        self._restore_header(state)


def slab_boxes(
    lo: list[int], hi: list[int], slab: int
) -> list[tuple[tuple[int, int, int], tuple[int, int, int]]]:
    """``(lo, dims)`` boxes of at most ``slab`` voxels along x covering the voxel box
    ``[lo, hi)``, consecutive ones overlapping by one voxel (so that marching cubes over each,
    :func:`weld`-ed, covers every cell once)."""
    out = []
    for x0 in range(lo[0], hi[0] - 1, slab):
        x1 = min(x0 + slab + 1, hi[0])
        out.append(((x0, lo[1], lo[2]), (x1 - x0, hi[1] - lo[1], hi[2] - lo[2])))
    return out


def weld(parts: list[Mesh], tol: float) -> Mesh:
    """One mesh of ``parts``, vertices closer than ``tol`` (on a ``tol`` lattice) merged;
    faces that become degenerate are dropped."""
    from uniffield.geometry.mesh import empty_mesh

    parts = [p for p in parts if len(p.faces)]
    if not parts:
        return empty_mesh(True)
    verts = np.concatenate([p.vertices for p in parts])
    offs = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offs)])
    cols = None
    if all(p.vertex_colors is not None for p in parts):
        cols = np.concatenate([p.vertex_colors for p in parts])
    q = np.round(verts / tol).astype(np.int64)
    _, first, inverse = np.unique(q, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    f = inverse[faces]
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return Mesh(
        verts[first].astype(np.float32),
        f[ok].astype(np.int32),
        None if cols is None else cols[first].astype(np.float32),
    )
