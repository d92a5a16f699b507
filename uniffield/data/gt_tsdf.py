"""Ground-truth TSDF volumes: exact for synthetic scenes, fused from all frames for real data.

Real data has no exact geometry, so its training and evaluation targets follow Atlas: fuse every
frame's depth (capped at ``depth_max``) into a TSDF with a truncation of 3 voxels, updating every
voxel in each frame's view (free space included), and mark voxels no frame observed. The result is
cached per scene, grid and settings.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uniffield.data.base import Scene
from uniffield.errors import InputError
from uniffield.io_utils import cache_root as default_cache_root
from uniffield.types import VoxelGrid

#: Bump when the fusion recipe changes, so that old caches are not reused.
RECIPE_VERSION = 1


@dataclass
class GroundTruthTSDF:
    """A ground-truth TSDF on a grid.

    Args:
        tsdf: ``(X, Y, Z)`` float32 in ``[-1, 1]``, units of the truncation distance; positive in
            free space, negative behind surfaces.
        observed: ``(X, Y, Z)`` bool; ``False`` where no frame saw the voxel (``tsdf`` is 1
            there and must not be used as a target).
        grid: the grid.
        truncation: truncation distance, metres.
        source: ``exact`` (the scene's analytic geometry) or ``fused``.
    """

    tsdf: np.ndarray
    observed: np.ndarray
    grid: VoxelGrid
    truncation: float
    source: str


def _fingerprint(scene: Scene) -> str:
    """Changes when the scene's files change (paths, sizes, modification times) or how they are
    read (the first frame's calibration, the depth scale)."""
    h = hashlib.sha1(f"{type(scene).__name__}:{scene.name}:{len(scene)}".encode())
    h.update(f"depth_scale:{getattr(scene, 'depth_scale', None)}".encode())
    if len(scene):
        try:
            cam = scene.get_frame(0).camera
            h.update(np.ascontiguousarray(cam.intrinsics, dtype=np.float64).tobytes())
            h.update(f"{cam.width}x{cam.height}".encode())
        except InputError:
            h.update(b"frame0:unreadable")
    for rec in getattr(scene, "records", []):
        for p in (rec.color, rec.depth, rec.pose):
            if isinstance(p, Path):
                try:
                    st = p.stat()
                    h.update(f"{p}:{st.st_size}:{st.st_mtime_ns}".encode())
                except OSError:
                    h.update(f"{p}:missing".encode())
            else:
                h.update(np.ascontiguousarray(p, dtype=np.float64).tobytes())
    return h.hexdigest()


def cache_path(
    scene: Scene, grid: VoxelGrid, truncation_voxels: float, depth_max: float, root: Path
) -> Path:
    key = json.dumps(
        [RECIPE_VERSION, _fingerprint(scene), grid.to_dict(), truncation_voxels, depth_max]
    )
    digest = hashlib.sha1(key.encode()).hexdigest()[:16]
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in scene.name)
    return root / "gt_tsdf" / f"{safe}-{digest}.npz"


def ground_truth_tsdf(
    scene: Scene,
    grid: VoxelGrid,
    truncation_voxels: float = 3.0,
    depth_max: float = 3.0,
    cache_root: str | Path | None = None,
    device: str = "cpu",
) -> GroundTruthTSDF:
    """The ground-truth TSDF of ``scene`` on ``grid``.

    Scenes with an exact signed distance (synthetic ones: ``scene.gt_tsdf``) use it; other scenes
    fuse all their frames (bad frames skipped) with the Atlas recipe, cached under
    ``cache_root/gt_tsdf/`` (default ``$UNIFFIELD_CACHE`` or ``~/.cache/uniffield``).

    Args:
        scene: the scene.
        grid: the voxel grid.
        truncation_voxels: truncation distance in voxels (Atlas: 3).
        depth_max: depth cap in metres (Atlas: 3).
        cache_root: cache folder; ``None`` for the default.
        device: torch device for fusing.
    """
    trunc_m = truncation_voxels * grid.voxel_size
    exact = getattr(scene, "gt_tsdf", None)
    if callable(exact):
        tsdf = np.asarray(exact(grid, trunc_m), dtype=np.float32)
        return GroundTruthTSDF(tsdf, np.ones(tsdf.shape, bool), grid, trunc_m, "exact")
    root = Path(cache_root) if cache_root is not None else default_cache_root()
    path = cache_path(scene, grid, truncation_voxels, depth_max, root)
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                return GroundTruthTSDF(z["tsdf"], z["observed"], grid, trunc_m, "fused")
        except (OSError, ValueError, KeyError):
            path.unlink(missing_ok=True)  # a corrupt cache entry is rebuilt
    result = fuse_ground_truth(scene, grid, truncation_voxels, depth_max, device)
    from uniffield.io_utils import atomic_write

    atomic_write(path, lambda t: np.savez_compressed(t, tsdf=result.tsdf, observed=result.observed))
    return result


def fuse_ground_truth(
    scene: Scene, grid: VoxelGrid, truncation_voxels: float, depth_max: float, device: str = "cpu"
) -> GroundTruthTSDF:
    """Fuse all frames with the exact (every voxel in view) path of the dense backend."""
    from uniffield.backends.dense import DenseBackend

    backend = DenseBackend(
        grid, truncation=truncation_voxels, depth_max=depth_max, device=device, culling=False
    )
    fused = 0
    for i in range(len(scene)):
        try:
            backend.integrate(scene.get_frame(i))
        except InputError:
            continue  # a bad frame is left out of the target, like everywhere else
        fused += 1
    if fused == 0:
        raise InputError(f"{scene.name}: no frame could be fused for the ground-truth TSDF")
    tsdf = backend.tsdf().float().cpu().numpy()
    observed = backend.weight().cpu().numpy() > 0
    tsdf = np.where(observed, tsdf, 1.0).astype(np.float32)
    return GroundTruthTSDF(tsdf, observed, grid, truncation_voxels * grid.voxel_size, "fused")
