"""The incremental UniFField feature field: integrate frames one by one, query, render, mesh, save.

:class:`FeatureField` holds a trained :class:`~uniffield.model.UniFFieldModel` and the running
statistics the model's input volumes are made of, over one :class:`~uniffield.types.VoxelGrid`:
``V_c`` (the running mean of the back-projected encoder features), ``V_u`` (``log1p(count)`` and
the per-group mean of the feature variance) and ``V_d`` (the fused TSDF and colour of the input
depth). They equal what :meth:`UniFFieldModel.input_volumes` computes from the same frames in one
batch, to float32 rounding (the TSDF bit for bit). ``V_psi`` is the refiner's output on these
volumes (:meth:`UniFFieldModel.refine`, model in eval mode), brought up to date on demand:
``mode="lazy"`` (the default, exact) re-runs the refiner only over the output chunks whose inputs
changed, ``mode="average"`` (the paper's incremental inference) averages per-batch refinements.

The package, one part per module (each imports only those above it):

- :mod:`~uniffield.field.statistics`: the input volumes and their running statistics
  (:class:`InputStatistics`: frame validation and encoder, Welford feature fusion per indicator
  group, depth fusion, the changed blocks, ``input_volumes``);
- :mod:`~uniffield.field.scheduler`: the refinement windows (:class:`ChunkPlan`:
  :func:`auto_chunk`, the windows of a chunk mask, :meth:`ChunkPlan.refine_into` for any refiner)
  and the field's ``V_psi`` in both refinement modes (:class:`RefinedVolume`);
- :mod:`~uniffield.field.decoding`: the heads on a given ``V_psi`` (:class:`Decoder`: queries,
  trilinear features, the split field of the fast renderer) and the decoded-TSDF cache
  (:class:`DecodedTsdfCache`);
- :mod:`~uniffield.field.semantic`: the teacher's dense features fused onto the observed surface
  (:class:`TeacherFusion`, sparse fine voxels), blended into the feature head's answers when a
  teacher is attached (:meth:`FeatureField.attach_teacher`); its memory is ``4 (D + 3)`` bytes
  per fusion voxel that a depth point reached (``D`` teacher channels);
- :mod:`~uniffield.field.fileformat`: the ``.uff`` container and the field's layout in it;
- :mod:`~uniffield.field.feature_field`: :class:`FeatureField`, the facade that composes them;
- :mod:`~uniffield.field.sparse`: :class:`SparseFeatureField`, the same field on 8^3-voxel blocks
  allocated where frames look (a map that grows; ``FeatureField.load`` opens its files too).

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

from uniffield.eval.images import colormap
from uniffield.field.decoding import DEFAULT_QUERY_CHUNK, DecodedTsdfCache, Decoder
from uniffield.field.feature_field import (
    HEAD_OF_LAYER,
    MESH_COLORS,
    RENDER_LAYERS,
    FeatureField,
)
from uniffield.field.fileformat import FIELD_FORMAT
from uniffield.field.scheduler import (
    DEFAULT_MAX_WINDOW_VOXELS,
    MAX_AUTO_CHUNK,
    MODES,
    ChunkPlan,
    RefinedVolume,
    Window,
    auto_chunk,
    axis_chunks,
    refine_windows,
)
from uniffield.field.semantic import TeacherFusion
from uniffield.field.sparse import SparseFeatureField  # also registers its file loader
from uniffield.field.statistics import (
    CULL_SLACK,
    FUSE_CHUNK,
    TSDF_BLOCK,
    TSDF_DEPTH_MIN,
    InputStatistics,
    PreparedFrame,
    frustum_blocks,
    group_variance,
    model_cameras,
    welford_group_update,
)

__all__ = [
    "CULL_SLACK",
    "DEFAULT_MAX_WINDOW_VOXELS",
    "DEFAULT_QUERY_CHUNK",
    "FIELD_FORMAT",
    "FUSE_CHUNK",
    "HEAD_OF_LAYER",
    "MAX_AUTO_CHUNK",
    "MESH_COLORS",
    "MODES",
    "RENDER_LAYERS",
    "TSDF_BLOCK",
    "TSDF_DEPTH_MIN",
    "ChunkPlan",
    "DecodedTsdfCache",
    "Decoder",
    "FeatureField",
    "InputStatistics",
    "PreparedFrame",
    "RefinedVolume",
    "SparseFeatureField",
    "TeacherFusion",
    "Window",
    "auto_chunk",
    "axis_chunks",
    "colormap",  # importable from here before the split (mesh colouring's colormap)
    "frustum_blocks",
    "group_variance",
    "model_cameras",
    "refine_windows",
    "welford_group_update",
]
