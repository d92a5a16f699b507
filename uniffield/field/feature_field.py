""":class:`FeatureField`: the incremental field, a facade over its parts.

It composes :class:`~uniffield.field.statistics.InputStatistics` (the input volumes),
:class:`~uniffield.field.scheduler.ChunkPlan` and
:class:`~uniffield.field.scheduler.RefinedVolume` (the refinement windows and ``V_psi``),
:class:`~uniffield.field.decoding.Decoder` and
:class:`~uniffield.field.decoding.DecodedTsdfCache` (queries, the decoded TSDF) and
:mod:`uniffield.field.fileformat` (save, load); rendering and meshing are delegated to
:mod:`uniffield.rendering` and :mod:`uniffield.geometry.mesh`.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.eval.images import colormap
from uniffield.field import fileformat
from uniffield.field.decoding import DEFAULT_QUERY_CHUNK, DecodedTsdfCache, Decoder
from uniffield.field.scheduler import DEFAULT_MAX_WINDOW_VOXELS, MODES, ChunkPlan, RefinedVolume
from uniffield.field.semantic import TeacherFusion
from uniffield.field.statistics import InputStatistics, feature_groups
from uniffield.networks.sampling import voxel_of
from uniffield.rendering.views import ViewColour
from uniffield.types import Camera, Mesh, RGBDFrame, VoxelGrid
from uniffield.uncertainty.estimate import Request
from uniffield.uncertainty.propagation import (
    PROPAGATED_LAYERS,
    Propagation,
    maps_of,
    surface_points,
    view_terms,
)

#: ``u_rgb_views`` is ``log(spread + VIEW_SPREAD_FLOOR)``: the spread of the stored frames'
#: colours about their blend (:meth:`ViewColour.colour`), floored at a 1 % colour deviation;
#: where no stored frame sees the surface, ``log(VIEW_UNSEEN_SPREAD)``, the largest variance
#: of a colour in [0, 1] (the colour is the head's there, a guess as far as the frames go).
VIEW_SPREAD_FLOOR = 1e-4
VIEW_UNSEEN_SPREAD = 0.25
#: ``u_tsdf_views`` is ``log(spread + VIEW_TSDF_FLOOR)``: the variance of the stored frames' TSDF
#: observations at the surface (:meth:`ViewColour.tsdf_spread`), floored at a 1 % deviation of
#: the truncation; where fewer than two frames observe the surface, ``log(VIEW_TSDF_UNSEEN)``,
#: the largest variance of a TSDF in [-1, 1] (``u_tsdf`` is the TSDF head's there).
VIEW_TSDF_FLOOR = 1e-4
VIEW_TSDF_UNSEEN = 1.0
#: The layers :meth:`FeatureField.render` returns by default.
RENDER_LAYERS = ("rgb", "depth", "feature", "u_rgb", "u_feature", "u_tsdf")
#: Mesh colourings by a field output: name -> query output.
MESH_COLORS = {
    "rgb": "rgb",
    "u_rgb": "rgb_logvar",
    "u_feature": "feature_logvar",
    "u_tsdf": "tsdf_logvar",
}
#: The head a render layer needs (the fast renderer decodes only those; the TSDF always runs).
HEAD_OF_LAYER = {
    "rgb": "rgb",
    "rgb_field": "rgb",
    "u_rgb_views": "rgb",
    "u_rgb": "rgb",
    "u_rgb_field": "rgb",
    "u_rgb_total": "rgb",
    "feature": "feature",
    "u_feature": "feature",
}
#: Layers that the stored frames' TSDF observations make (:meth:`FeatureField._view_tsdf_maps`).
VIEW_TSDF_LAYERS = ("u_tsdf", "u_tsdf_views", "u_tsdf_field")


#: ``backend -> from_file(path, tensors, metadata, device, **kw)``: the field classes of field
#: files whose metadata names another storage than ``dense`` (:mod:`uniffield.field.sparse`
#: adds ``sparse``); what :meth:`FeatureField.load` dispatches to.
FIELD_LOADERS: dict[str, Callable[..., Any]] = {}


def check_model_and_grid(who: str, model: Any, grid: Any) -> None:
    """Refuse a ``model`` that is not a ``UniFFieldModel`` or a ``grid`` that is not a
    :class:`VoxelGrid` (``who`` names the field class in the message)."""
    from uniffield.model import UniFFieldModel

    if not isinstance(model, UniFFieldModel):
        raise InputError(f"{who}: model must be a UniFFieldModel, got {type(model)}")
    if not isinstance(grid, VoxelGrid):
        raise InputError(f"{who}: grid must be a VoxelGrid, got {type(grid).__name__}")


def check_settings(who: str, counts: dict[str, Any], dtype: Any, refined_dtype: Any | None) -> None:
    """Refuse a count of ``counts`` below 1, or a storage dtype that is not a float torch
    dtype (``refined_dtype`` ``None``: ``dtype``)."""
    for name, v in counts.items():
        if int(v) < 1:
            raise InputError(f"{who}: {name} must be >= 1, got {v}")
    for name, dt in (("dtype", dtype), ("refined_dtype", refined_dtype or dtype)):
        if not (isinstance(dt, torch.dtype) and dt.is_floating_point):
            raise InputError(f"{who}: {name} must be a float torch dtype, got {dt}")


def _check_mesh_color(color: object) -> None:
    """Refuse an unknown colouring name (:meth:`FeatureField.mesh`, before marching cubes)."""
    if isinstance(color, str) and color not in MESH_COLORS:
        raise InputError(
            f"FeatureField.mesh: color must be one of {sorted(MESH_COLORS)}, an array or a "
            f"callable; got {color!r}"
        )


def trilinear_mask(lookup: Callable[[Tensor], Tensor], coords: Tensor) -> Tensor:
    """A bool voxel mask interpolated trilinearly at continuous voxel coordinates ``coords``
    ``(P, 3)`` (centres at integers): ``(P,)`` float32 in ``[0, 1]``, 1 where every voxel the
    value comes from is in the mask; ``lookup(ijk (P, 3) long) -> (P,) bool`` reads the mask."""
    base = coords.floor()
    frac = coords - base
    base = base.long()
    out = torch.zeros(coords.shape[0], dtype=torch.float32, device=coords.device)
    for corner in range(8):
        bits = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1]
        step = torch.tensor(bits, device=coords.device)
        w = torch.where(step.bool(), frac, 1.0 - frac).prod(dim=-1)
        out += w * lookup(base + step).float()
    return out


class FeatureField:
    """An uncertainty-aware feature field built incrementally from posed RGB-D frames.

    Args:
        model: a trained :class:`~uniffield.model.UniFFieldModel`; it is moved to ``device`` and
            put in eval mode (dropout off, batch-norm running statistics).
        grid: the voxel grid of the field.
        mode: ``"lazy"`` (exact, default) or ``"average"`` (the paper's per-batch average); see
            :mod:`uniffield.field.scheduler`.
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

    The parts, for methods that reuse them (e.g. T refinements with dropout on, or K ensemble
    members): :attr:`statistics` (the input volumes), :attr:`plan` (the refinement windows:
    :meth:`ChunkPlan.refine_into`), :attr:`decoder` (queries of any ``V_psi``).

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
        check_model_and_grid("FeatureField", model, grid)
        if mode not in MODES:
            raise InputError(f"FeatureField: mode must be one of {list(MODES)}, got {mode!r}")
        counts = {
            "block_size": block_size,
            "max_window_voxels": max_window_voxels,
            "query_chunk": query_chunk,
            "average_batch": average_batch,
        }
        check_settings("FeatureField", counts, dtype, refined_dtype)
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
        #: voxels past the observed ones where surfaces may be meshed and rendered (the learned
        #: completion, :func:`~uniffield.geometry.mesh.completion_mask`); 0: the observed only
        self.extend = 0
        #: settings of the propagated rendered uncertainties (``u_depth``, ``u_rgb_total``)
        self.uncertainty = Propagation()

        m, dev = self.model, self.device
        channels, groups = feature_groups(m)  # checked before the plan and the volumes
        self._plan = ChunkPlan.for_refiner(
            m.refiner,
            grid.dims,
            chunk,
            block_size=self.block_size,
            max_window_voxels=self.max_window_voxels,
        )
        self._stats = InputStatistics(m, grid, dtype=dtype, device=dev, block_size=self.block_size)
        self._decoder = Decoder(m, grid, dev)
        #: the decoded TSDF at the voxel centres (mesh, fast rendering), and its stale chunks
        self._cache = DecodedTsdfCache(self._decoder, self._plan)
        self._volume = RefinedVolume(
            m,
            grid,
            self._plan,
            mode=mode,
            dtype=self.refined_dtype,
            device=dev,
            channels=channels,
            groups=groups,
            average_batch=self.average_batch,
        )
        #: frames integrated so far
        self.frames_integrated = 0
        self._method: Any = None
        #: the teacher's features fused onto the observed surface (:meth:`attach_teacher`),
        #: blended into the feature head's answers; ``None``: the network's features alone
        self.semantics: TeacherFusion | None = None
        #: the integrated frames kept to colour rendered surfaces (:meth:`attach_views`);
        #: ``None``: the colour head's colour alone
        self.views: ViewColour | None = None

    def __copy__(self) -> FeatureField:
        """A shallow copy: the volumes are shared, the settings and counters are its own (as
        for a plain object whose attributes are the parts' attributes)."""
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        for k in ("_stats", "_volume", "_cache"):
            setattr(new, k, copy.copy(getattr(self, k)))
        return new

    # ------------------------------------------------------------------ uncertainty method
    @property
    def uncertainty_method(self) -> Any:
        """The inference role of an uncertainty method (:mod:`uniffield.uncertainty.estimate`)
        that :meth:`query` and :meth:`render` go through; ``None`` (the default): the heads'
        own log-variances, as ``heteroscedastic`` gives them. Setting it binds the method to
        this field (an ensemble builds its members' fields: set it before integrating)."""
        return self._method

    @uncertainty_method.setter
    def uncertainty_method(self, method: Any) -> None:
        if method is not None:
            if not callable(getattr(method, "estimate", None)):
                raise InputError(
                    f"FeatureField.uncertainty_method: {type(method).__name__} has no estimate() "
                    "(the inference role of uniffield.interfaces.UncertaintyMethod)"
                )
            bind = getattr(method, "bind", None)
            if bind is not None:
                bind(self)
        self._method = method

    def realisation(self, refine: Any = None, volume: Tensor | None = None) -> FeatureField:
        """This field with another ``V_psi``: refined from the same input volumes by ``refine``
        (e.g. with dropout on, :func:`uniffield.uncertainty.sampling.mc_dropout_refine`), or
        ``volume`` ``(C_psi, X, Y, Z)`` as it is. The statistics and settings are shared (read
        them, do not integrate into the realisation); the decoded-TSDF cache is its own; it has
        no uncertainty method (its outputs are its heads'). What a sampling method's
        realisations are."""
        if (refine is None) == (volume is None):
            raise InputError("FeatureField.realisation: give either refine or volume")
        self.refined()  # up to date: the copy then sees no dirty input block
        if volume is None:
            volume = self._plan.refine_volume(
                self._stats.input_volumes,
                refine,
                int(self.model.field_channels),
                dtype=self.refined_dtype,
                device=self.device,
            )
        new = copy.copy(self)
        new._volume.volume = volume
        new._volume.pending = []
        new._cache = DecodedTsdfCache(new._decoder, new._plan)
        new._method = None
        return new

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

    # ------------------------------------------------------------------ the parts
    @property
    def statistics(self) -> InputStatistics:
        """The input volumes and their running statistics (the field's own: read them)."""
        return self._stats

    @property
    def plan(self) -> ChunkPlan:
        """The output chunks and refinement windows (:meth:`ChunkPlan.refine_into` runs any
        refiner over them)."""
        return self._plan

    @property
    def decoder(self) -> Decoder:
        """The decoder of ``V_psi`` volumes of this field's model and grid."""
        return self._decoder

    # ------------------------------------------------------------------ properties
    @property
    def channels(self) -> int:
        """Encoder feature channels ``C``."""
        return self._stats.channels

    @property
    def groups(self) -> int:
        """Indicator groups ``G``."""
        return self._stats.groups

    @property
    def multiple_of(self) -> int:
        """The refiner's ``multiple_of`` (window origins are multiples of it)."""
        return self._plan.multiple_of

    @property
    def receptive_radius(self) -> int | None:
        """Receptive radius of the refiner, voxels (``None``: not local, refined as a whole)."""
        return self._plan.receptive_radius

    @property
    def halo(self) -> int:
        """The refinement windows' halo: ``receptive_radius`` rounded up to ``multiple_of``."""
        return self._plan.halo

    @property
    def chunk(self) -> tuple[int, int, int]:
        """Output chunk edges of the lazy refinement, voxels."""
        return self._plan.chunk

    @property
    def last_refined_chunks(self) -> int:
        """Output chunks recomputed by the last refinement."""
        return self._volume.last_refined_chunks

    @last_refined_chunks.setter
    def last_refined_chunks(self, value: int) -> None:
        self._volume.last_refined_chunks = value

    @property
    def total_refined_chunks(self) -> int:
        """Output chunks recomputed in total."""
        return self._volume.total_refined_chunks

    @total_refined_chunks.setter
    def total_refined_chunks(self, value: int) -> None:
        self._volume.total_refined_chunks = value

    @property
    def last_refined_windows(self) -> int:
        """Refinement windows run by the last refinement."""
        return self._volume.last_refined_windows

    @last_refined_windows.setter
    def last_refined_windows(self, value: int) -> None:
        self._volume.last_refined_windows = value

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
        return self._plan.num_chunks

    # the parts' storage under the names it had before the split (tests and benches read it)
    @property
    def _count(self) -> Tensor:
        return self._stats.count

    @property
    def _dirty(self) -> Tensor:
        return self._stats.dirty

    @property
    def _refined(self) -> Tensor | None:
        return self._volume.volume

    @_refined.setter
    def _refined(self, value: Tensor | None) -> None:
        self._volume.volume = value

    @property
    def _avg_weight(self) -> Tensor | None:
        return self._volume.avg_weight

    @property
    def _pending(self) -> list:
        return self._volume.pending

    @property
    def _tsdf_cache(self) -> Tensor | None:
        return self._cache.volume

    @_tsdf_cache.setter
    def _tsdf_cache(self, value: Tensor | None) -> None:
        self._cache.volume = value

    def _tensors(self) -> dict[str, Tensor]:
        t = self._stats.tensors()
        for k, v in (
            ("refined", self._refined),
            ("avg_weight", self._avg_weight),
            ("tsdf_cache", self._tsdf_cache),
        ):
            if v is not None:
                t[k] = v
        return t

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the field's volumes and fused teacher features (the model's weights
        not included)."""
        extra = self.semantics.memory_bytes if self.semantics is not None else 0
        return extra + sum(v.numel() * v.element_size() for v in self._tensors().values())

    @property
    def bytes_per_voxel(self) -> float:
        return self.memory_bytes / self.grid.num_voxels

    def stats(self) -> dict[str, Any]:
        """A summary: frames, observed fraction, memory, refinement counters."""
        lazy = self.mode == "lazy"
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
            "dirty_chunks": len(self._volume.stale_chunks(self._dirty).nonzero()) if lazy else 0,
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
        prep = self._stats.prepare(frame, self.frames_integrated)
        if self.semantics is not None:  # first: a teacher error leaves the field unchanged
            self.semantics.integrate(frame)
        self._stats.fuse(prep)
        self.frames_integrated += 1
        if self.views is not None:
            self.views.add(frame)
        if self.mode == "average":
            self._refreshed(self._volume.add(prep))
        if self._method is not None:
            self._method.integrate(self, frame)

    def attach_teacher(self, teacher: Any, **settings: Any) -> TeacherFusion:
        """Fuse ``teacher``'s dense features of every frame integrated from now on onto the
        observed surface, and blend them into the feature head's answers (queries, renders,
        language queries): :class:`~uniffield.field.semantic.TeacherFusion`, whose keywords
        ``settings`` takes (``subdivide`` or ``voxel_size``, ``prior_count``, ``stride``). On a
        field whose fused features came from a file, the teacher is attached to them
        (``settings`` ignored) so that more frames can be fused.

        Raises:
            InputError: a field without a feature head, or a teacher of another dimension.
        """
        dim = int(self.model.feature_dim)
        if not dim:
            raise InputError("FeatureField.attach_teacher: the model has no feature head")
        if self.semantics is not None:
            self.semantics.set_teacher(teacher)
        else:
            self.semantics = TeacherFusion(self.grid, dim, teacher, device=self.device, **settings)
        return self.semantics

    def attach_views(self, views: ViewColour | None) -> ViewColour | None:
        """Keep the frames integrated from now on in ``views`` (a
        :class:`~uniffield.rendering.views.ViewColour`; ``None`` detaches) and render colour
        from them: a rendered ``rgb`` takes, at the view's surface, the blend of the stored
        frames that see it, where any does (elsewhere, and in ``rgb_field`` always, the colour
        head's). The frames are not part of the field file."""
        if views is not None and not isinstance(views, ViewColour):
            raise InputError(
                f"FeatureField.attach_views: expected a ViewColour, got {type(views).__name__}"
            )
        self.views = views
        return views

    def input_volumes(
        self, lo: Sequence[int] | None = None, hi: Sequence[int] | None = None
    ) -> Tensor:
        """``[V_c, V_d, V_u]`` ``(1, in_channels, x, y, z)`` float32 of the box ``[lo, hi)``
        (default the whole grid), as :meth:`UniFFieldModel.input_volumes` lays them out."""
        return self._stats.input_volumes(lo, hi)

    def observed(self) -> Tensor:
        """``(X, Y, Z)`` bool: voxels with a TSDF observation (or, without depth guidance, a
        feature observation)."""
        return self._stats.observed()

    # ------------------------------------------------------------------ refinement
    def _refreshed(self, chunks: Tensor | None) -> None:
        """The chunks of ``V_psi`` a refinement wrote: their decoded TSDF is stale."""
        if chunks is not None:
            self._cache.mark_stale(chunks)

    def _flush_average(self) -> None:
        """Refine the pending batch from its own input volumes and average it into ``V_psi``."""
        self._refreshed(self._volume.flush())

    def invalidate(self) -> None:
        """Mark every input block as changed: the next query refines (and decodes) the whole grid
        (e.g. after swapping the model's weights, or to time a full refinement)."""
        self._dirty.fill_(True)
        self._tsdf_cache = None

    @torch.no_grad()
    def refined(self) -> Tensor:
        """``V_psi`` ``(1, field_channels, X, Y, Z)``, brought up to date first.

        Lazy mode re-runs the refiner over the chunks whose inputs changed
        (:mod:`uniffield.field.scheduler`); average mode refines the pending frames. The tensor
        is the field's own storage (in ``refined_dtype``): read it, do not write it.
        """
        self.model.eval()
        if self.mode == "average":
            self._flush_average()
        else:
            chunks = self._volume.refresh(self._dirty, self._stats.input_volumes)
            if chunks is not None:
                self._dirty.zero_()
                self._refreshed(chunks)
        assert self._refined is not None
        return self._refined[None]

    # ------------------------------------------------------------------ decoding
    @torch.no_grad()
    def decoded_tsdf(self) -> Tensor:
        """The TSDF head at every voxel centre, ``(X, Y, Z)`` float32, kept up to date per chunk:
        only the chunks refined since the last call are decoded again (what :meth:`mesh` and
        the fast renderer use). The field's own storage: read it, do not write it."""
        v = self.refined()[0]
        return self._cache.update(v, self.query_chunk)

    @torch.no_grad()
    def _decoded_tsdf_at(self, mask: Tensor) -> Tensor:
        """The TSDF head at the voxel centres of ``mask`` ``(X, Y, Z)`` bool, +1 elsewhere: the
        values of :meth:`decoded_tsdf` where the mesh needs them. Read from the cache when it
        is up to date; otherwise only the masked voxels are decoded (the cache is left as is),
        so a mesh after new frames decodes what was observed, not the whole grid."""
        v = self.refined()[0]
        return self._cache.at(v, mask, self.query_chunk)

    def surface_mask(self, extend: int | None = None) -> Tensor:
        """``(X, Y, Z)`` bool: where the field may put surfaces in meshes and renders, the
        observed voxels and ``extend`` (default :attr:`extend`) steps of completion past them
        (:func:`~uniffield.geometry.mesh.completion_mask`). Elsewhere nothing was measured: the
        network's guess there (space around a camera no frame saw, say) is not drawn as a wall."""
        from uniffield.geometry.mesh import completion_mask

        extend = self.extend if extend is None else extend
        obs = self.observed()
        if extend:
            obs = torch.from_numpy(completion_mask(obs, extend, self._count > 0)).to(obs.device)
        return obs

    def split_field(self, outputs: Sequence[str] | None = None) -> Any:
        """The field as a :class:`uniffield.rendering.fast.SplitField` (trilinear features,
        decoders, the decoded-TSDF cache: +1, free, outside :meth:`surface_mask`) on the
        up-to-date ``V_psi``; ``outputs``: decode only these heads (``"rgb"``, ``"feature"``;
        the TSDF always). Its ``observed`` is the surface mask: renders draw only the surfaces
        a ray reaches through it (:func:`~uniffield.rendering.volsdf.seen_front_tsdf`), as the
        mesh has faces only between voxels in it."""
        v = self.refined()
        tsdf = self.decoded_tsdf()
        mask = self.surface_mask().to(tsdf.device)
        tsdf = torch.where(mask, tsdf, torch.ones_like(tsdf))
        return self._decoder.split_field(v, tsdf, self.truncation, outputs, observed=mask)

    @property
    def field_fn(self) -> Callable[[Tensor], dict[str, Tensor]]:
        """The field as a function ``(P, 3)`` world points to the heads' outputs (``(P, C)``
        tensors), on the up-to-date ``V_psi``; what :meth:`VolSDFRenderer.render` calls."""
        return self._decoder.field_fn(self.refined())

    def masked_field_fn(self) -> Callable[[Tensor], dict[str, Tensor]]:
        """:attr:`field_fn` with the TSDF +1 (free) at points whose voxel lies outside
        :meth:`surface_mask`, and ``observed`` (P, 1), the mask interpolated trilinearly at the
        points: what the reference renderer draws, as the fast one does (only the surfaces a
        ray reaches through observed space, :func:`~uniffield.rendering.volsdf.seen_front_tsdf`).
        """
        masked = self._masked(self.field_fn)
        lookup = self._observed_lookup()
        lower = torch.as_tensor(self.grid.lower, dtype=torch.float32, device=self.device)
        vs = self.grid.voxel_size

        def fn(points: Tensor) -> dict[str, Tensor]:
            out = masked(points)
            out["observed"] = trilinear_mask(lookup, (points.float() - lower) / vs - 0.5)[:, None]
            return out

        return fn

    def _observed_lookup(self) -> Callable[[Tensor], Tensor]:
        """``ijk (P, 3) long -> (P,) bool``: whether those voxels lie in :meth:`surface_mask`
        (``False`` outside the grid)."""
        mask = self.surface_mask().to(self.device)
        dims = torch.tensor(mask.shape, device=self.device)

        def lookup(ijk: Tensor) -> Tensor:
            inside = ((ijk >= 0) & (ijk < dims)).all(dim=-1)
            c = torch.minimum(ijk.clamp(min=0), dims - 1)
            return mask[c[:, 0], c[:, 1], c[:, 2]] & inside

        return lookup

    def _masked(self, fn: Callable[[Tensor], dict[str, Tensor]]) -> Callable:
        """``fn`` with its TSDF +1 (free) outside :meth:`surface_mask`."""
        grid = self.grid
        mask = self.surface_mask().to(self.device)
        dims = torch.tensor(grid.dims, device=self.device)
        lower = torch.as_tensor(grid.lower, dtype=torch.float32, device=self.device)

        def masked(points: Tensor) -> dict[str, Tensor]:
            out = fn(points)
            ijk, _ = voxel_of(points, lower, grid.voxel_size, dims)
            keep = mask[ijk[:, 0], ijk[:, 1], ijk[:, 2]].reshape(-1, 1)
            out["tsdf"] = torch.where(keep, out["tsdf"], torch.ones_like(out["tsdf"]))
            return out

        return masked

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
        p, as_numpy = self._decoder.check_points(points)  # before refining

        def run(field: FeatureField, keys: Any) -> dict[str, Any]:
            out = field._decoder.evaluate(field.field_fn, p, False, field.query_chunk)
            return field.semantics.blend(p, out) if field.semantics is not None else out

        out = self._estimate(Request("points", run, points=p))
        return {k: v.cpu().numpy() for k, v in out.items()} if as_numpy else out

    def _estimate(self, request: Request) -> dict[str, Any]:
        """``request`` through :attr:`uncertainty_method` (one plain pass without one)."""
        if self._method is None:
            return request.run(self, request.keys)
        return self._method.estimate(self, request)

    def query_text(self, text: str, **kw: Any) -> Any:
        """Where is ``text`` in this field? Relevancy at the surface and the top 3D clusters.

        Args:
            text: the query ("bottle on the shelf").
            kw: :func:`uniffield.search.query.query_text`'s keywords: ``text_encoder`` (default
                the teacher's own), ``settings`` (a
                :class:`~uniffield.search.query.QuerySettings`: negatives, temperature,
                uncertainty weighting, clustering), ``points`` (score these instead of the
                surface).

        Returns:
            A :class:`~uniffield.search.query.QueryResult`: per-point ``relevancy`` and
            ``score``, ``clusters`` (centre, box, score, uncertainty), best first.

        Raises:
            InputError: an empty query, a field without a feature head, a visual-only teacher.
            ConfigError: a text encoder of another embedding space than the teacher's.
        """
        from uniffield.search.query import query_text

        return query_text(self, text, **kw)

    def query_example(self, point: Sequence[float], **kw: Any) -> Any:
        """Where else is what is at ``point``? Query by example: the field's feature there is
        the query (any teacher, visual-only ones included); see
        :func:`uniffield.search.query.query_example`."""
        from uniffield.search.query import query_example

        return query_example(self, point, **kw)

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
            source = SimpleNamespace(field_fn=self.masked_field_fn(), truncation=self.truncation)
            return renderer.render(source, camera)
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
            layers: maps to return: ``rgb`` (3), ``depth`` (1, z-depth, metres, the
                volume-rendered expected depth), ``surface_depth`` (1, ``fast`` only: the
                z-depth of the surface the cheap pass found, the field's zero crossing; 0 where
                none: the depth ``heldout/depth_l1`` scores), ``feature``
                (D; only with a feature head), ``u_rgb``, ``u_feature``, ``u_tsdf`` (1, rendered
                log-variances), ``opacity``, ``depth_variance``; ``u_depth`` and
                ``u_rgb_total`` (1, log-variances of the rendered z-depth, m^2, and colour with
                the surface's position error propagated, :mod:`uniffield.uncertainty.propagation`,
                settings :attr:`uncertainty`). With stored frames (:meth:`attach_views`),
                ``rgb`` is their colour where one sees the surface and ``u_rgb`` its uncertainty
                there (``u_rgb_views``, the log of their colour spread); ``rgb_field`` and
                ``u_rgb_field`` are the colour head's own (the same as ``rgb`` and ``u_rgb``
                without stored frames). With stored frames ``u_tsdf`` is likewise the
                uncertainty of the TSDF the gate decodes where two or more frames observe the
                surface: ``u_tsdf_views``, the log of the variance of their TSDF observations
                there (:meth:`ViewColour.tsdf_spread`); ``u_tsdf_field`` is the TSDF head's.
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

        def run(field: FeatureField, keys: Any) -> dict[str, Any]:
            return field._render(camera, keys, fast, options)

        return self._estimate(Request("render", run, layers, camera=camera, fast=fast))

    def _render(
        self, camera: Camera, layers: Sequence[str], fast: bool, options: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        """One plain render of this field's heads (:meth:`render` without the method)."""
        heads = sorted({HEAD_OF_LAYER[k] for k in layers if k in HEAD_OF_LAYER})
        propagated = [k for k in layers if k in PROPAGATED_LAYERS]
        fused = self.semantics is not None and "feature" in heads
        viewed = self.views is not None and bool({"rgb", "u_rgb", "u_rgb_views"} & set(layers))
        tsdf_viewed = self.views is not None and bool(set(VIEW_TSDF_LAYERS) & set(layers))
        if fast and (propagated or fused or viewed or tsdf_viewed or "surface_depth" in layers):
            options = {**options, "surface_depth": True}
        maps = self._render_maps(camera, fast, options, heads)
        if "rgb" in maps:
            maps["rgb_field"] = maps["rgb"]
        if "u_rgb" in maps:
            maps["u_rgb_field"] = maps["u_rgb"]
        if "u_tsdf" in maps:
            maps["u_tsdf_field"] = maps["u_tsdf"]
        if tsdf_viewed:
            maps.update(self._view_tsdf_maps(camera, maps, fast))
        if fused:
            maps.update(self._fused_feature_maps(camera, maps, fast))
        if viewed:
            maps.update(self._view_colour_maps(camera, maps, fast))
        if propagated:
            colour = "u_rgb_total" in propagated
            maps.update(self._propagated_maps(camera, maps, fast, colour))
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

    def _fused_feature_maps(self, camera: Camera, maps: dict, fast: bool) -> dict[str, Any]:
        """The rendered ``feature`` (and ``u_feature``) maps blended with the fused teacher
        features at the view's surface (:meth:`surface_of`); pixels without a surface keep
        the rendered ones."""
        assert self.semantics is not None
        shape = (camera.height, camera.width)
        surface, hit = self.surface_of(maps, fast, shape)
        if not hit.any():
            return {}
        sel = hit.reshape(-1)  # row-major, as surface_points' order
        pts = torch.from_numpy(surface_points(surface, hit, camera)[0])
        feat = np.array(maps["feature"], np.float32, copy=True).reshape(-1, self.model.feature_dim)
        out = {"feature": torch.from_numpy(feat[sel])}
        has_u = "u_feature" in maps
        if has_u:
            u = np.array(maps["u_feature"], np.float32, copy=True).reshape(-1)
            out["feature_logvar"] = torch.from_numpy(u[sel])[:, None]
        blended = self.semantics.blend(pts.float(), out)
        feat[sel] = blended["feature"].cpu().numpy()
        res: dict[str, Any] = {"feature": feat.reshape(*shape, -1)}
        if has_u:
            u[sel] = blended["feature_logvar"].cpu().numpy()[:, 0]
            res["u_feature"] = u.reshape(shape)
        return res

    def _view_colour_maps(self, camera: Camera, maps: dict, fast: bool) -> dict[str, Any]:
        """The rendered ``rgb`` with the stored frames' colour (:attr:`views`) at the view's
        surface (:meth:`surface_of`) where a frame sees it, elsewhere the rendered one; the
        rendered ``u_rgb`` (where rendered) likewise with ``u_rgb_views`` where a frame sees
        the surface: the uncertainty of the colour each pixel shows."""
        assert self.views is not None
        shape = (camera.height, camera.width)
        surface, hit = self.surface_of(maps, fast, shape)
        rgb = np.asarray(maps["rgb"], np.float32).reshape(*shape, 3)
        rgb, seen, spread = self.views.paint(camera, rgb, surface, hit)
        u = np.where(seen, np.log(spread + VIEW_SPREAD_FLOOR), np.log(VIEW_UNSEEN_SPREAD))
        out = {"rgb": rgb, "u_rgb_views": u.astype(np.float32)}
        if "u_rgb" in maps:
            head = np.asarray(maps["u_rgb"], np.float32).reshape(shape)
            out["u_rgb"] = np.where(seen, u, head).astype(np.float32)
        return out

    def _view_tsdf_maps(self, camera: Camera, maps: dict, fast: bool) -> dict[str, Any]:
        """``u_tsdf_views``, the log of the stored frames' TSDF spread at the view's surface
        (:meth:`ViewColour.tsdf_spread`), and the rendered ``u_tsdf`` with it where at least two
        frames observe the surface: the do-no-harm gate gives the fused prior most of the TSDF
        wherever frames observed it, so there the frames' disagreement, not the network's
        variance, is how uncertain the TSDF is (``docs/uncertainty.md`` has the measurements);
        elsewhere the TSDF head's. ``u_tsdf_field`` stays the head's."""
        assert self.views is not None
        shape = (camera.height, camera.width)
        surface, hit = self.surface_of(maps, fast, shape)
        u = np.full(shape, np.log(VIEW_TSDF_UNSEEN), np.float32)
        seen = np.zeros(shape, bool)
        if hit.any() and len(self.views):
            spread, count = self.views.tsdf_spread(
                surface_points(surface, hit, camera)[0], self.truncation, camera
            )
            ok = (count >= 2).cpu().numpy()
            values = np.log(spread.cpu().numpy() + VIEW_TSDF_FLOOR)
            flat_u, flat_seen = u.reshape(-1), seen.reshape(-1)
            sel = np.flatnonzero(hit.reshape(-1))  # row-major: surface_points' order
            flat_u[sel[ok]] = values[ok]
            flat_seen[sel[ok]] = True
        out: dict[str, Any] = {"u_tsdf_views": u}
        if "u_tsdf" in maps:
            head = np.asarray(maps["u_tsdf"], np.float32).reshape(shape)
            out["u_tsdf"] = np.where(seen, u, head).astype(np.float32)
        return out

    @staticmethod
    def surface_of(maps: dict, fast: bool, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The rendered surface of a view: ``(z-depth, hit)`` ``(H, W)``. Fast renders: the
        cheap pass's ``surface_depth`` (> 0 where it found a surface); reference renders: the
        opacity-normalised depth ``depth / opacity`` where the opacity exceeds 0.5 (the expected
        depth of a ray is pulled towards the camera by its missing opacity)."""
        if fast:
            surface = np.asarray(maps["surface_depth"], np.float32).reshape(shape)
            return surface, surface > 0
        depth = np.asarray(maps["depth"], np.float32).reshape(shape)
        opacity = np.asarray(maps["opacity"], np.float32).reshape(shape)
        hit = (opacity > 0.5) & (depth > 0)
        return np.where(hit, depth / np.maximum(opacity, 1e-6), 0.0).astype(np.float32), hit

    def propagation_features(self) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        """``points -> (z, inside)``: the unified features of the up-to-date ``V_psi``."""
        return self._decoder.features_fn(self.refined())

    def propagation_terms(
        self,
        camera: Camera,
        surface: np.ndarray,
        hit: np.ndarray,
        select: np.ndarray | None = None,
        colour: bool = True,
    ) -> dict[str, np.ndarray]:
        """The terms of the propagated uncertainties (:func:`uniffield.uncertainty.propagation.
        view_terms`) at the pixels ``select`` (default ``hit``) of a view whose surface is at
        the z-depths ``surface`` where ``hit`` (:meth:`surface_of`): the decoded field (TSDF,
        and colour when ``colour``), masked like the renders (+1 outside :meth:`surface_mask`),
        and the view term with :attr:`uncertainty`'s ``view_error_deg``."""
        decoder = self._decoder
        features = self.propagation_features()
        outputs = ["rgb"] if colour else []
        fn = self._masked(lambda p: decoder.decode(*features(p), outputs))
        return view_terms(
            fn,
            surface,
            hit,
            camera,
            voxel_size=self.grid.voxel_size,
            truncation=self.truncation,
            view_error_deg=self.uncertainty.view_error_deg,
            select=select,
            device=self.device,
        )

    def _propagated_maps(
        self, camera: Camera, maps: dict, fast: bool, colour: bool
    ) -> dict[str, np.ndarray]:
        """``u_depth`` (and, with ``colour``, ``u_rgb_total``) of a render
        (:mod:`uniffield.uncertainty.propagation`) at its surface (:meth:`surface_of`)."""
        surface, hit = self.surface_of(maps, fast, (camera.height, camera.width))
        terms = self.propagation_terms(camera, surface, hit, colour=colour)
        if colour and np.isnan(terms["grad_rgb2"]).any():
            raise InputError("FeatureField.render: u_rgb_total needs a field with a colour head")
        out = maps_of(
            terms,
            hit,
            voxel_size=self.grid.voxel_size,
            truncation=self.truncation,
            settings=self.uncertainty,
        )
        if not colour:
            out.pop("u_rgb_total")
        return out

    # ------------------------------------------------------------------ meshing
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
        from uniffield.geometry.mesh import extract_mesh

        _check_mesh_color(color)
        obs = self.surface_mask(extend)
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
        with_refined = include_refined or self.mode == "average"
        t = fileformat.field_state(self.model, self._tensors(), with_refined)
        if self.semantics is not None:
            t.update({f"semantic.{k}": v for k, v in self.semantics.tensors().items()})
        return t

    def save(self, path: str | Path, include_refined: bool = False) -> Path:
        """Write the field to one self-contained file (:mod:`uniffield.field.fileformat`).

        The file holds the model's config and weights, the running statistics, the grid and the
        frame count, not ``V_psi`` (recomputed on load) unless ``include_refined`` or in average
        mode (where it is the state). Pending average-mode frames are refined first.

        Raises:
            InputError: when the field has no model config (build it with
                :meth:`from_checkpoint` or pass ``config=``).
        """
        if self.config is None:
            raise InputError(
                "FeatureField.save: the field has no model config; build it with "
                "FeatureField.from_checkpoint or pass config=<the training config>"
            )
        self._flush_average()
        meta = fileformat.field_metadata(self, include_refined or self.mode == "average")
        if self.semantics is not None:
            meta["semantic"] = self.semantics.settings()
        tensors = {
            k: v.detach().cpu().contiguous() for k, v in self.state_tensors(include_refined).items()
        }
        fileformat.save_field_file(path, tensors, meta)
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
        tensors, meta = fileformat.read_field(path)
        backend = str(meta.get("backend", "dense"))
        if backend != "dense":
            loader = FIELD_LOADERS.get(backend)
            if loader is None:
                raise InputError(f"{path}: a field on backend {backend!r}, which this build lacks")
            return loader(path, tensors, meta, device, **kw)
        model, grid, args = fileformat.field_arguments(path, tensors, meta)
        rdtype = args["refined_dtype"]  # what a stored V_psi is kept in, whatever kw says
        field = cls(model, grid, **{**args, "device": device, **kw})
        own = field._tensors()
        fileformat.upgrade_statistics(tensors, meta)
        vols = fileformat.field_volumes(path, tensors, own)
        for name, v in vols.items():
            if name == "refined":
                field._refined = v.to(device, rdtype).clone()
                continue
            own[name].copy_(v.to(device))
        if field._refined is not None:
            field._refined = fileformat.upgrade_refined(path, field._refined, model, own)
            if field.mode == "lazy":
                field._dirty.zero_()
        field.frames_integrated = int(meta.get("frames_integrated", 0))
        sem = {k[len("semantic.") :]: v for k, v in tensors.items() if k.startswith("semantic.")}
        if sem or meta.get("semantic") is not None:
            field.semantics = TeacherFusion.from_state(
                grid, meta.get("semantic") or {}, sem, device=device, where=str(path)
            )
        return field
