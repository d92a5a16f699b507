"""Marching cubes on TSDF volumes, and mesh files (binary PLY write, any Open3D format read)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.types import Mesh, VoxelGrid


def _numpy(x: Tensor | np.ndarray) -> np.ndarray:
    if isinstance(x, Tensor):
        return x.detach().to("cpu", torch.float32).numpy()
    return np.asarray(x, dtype=np.float32)


def empty_mesh(with_colors: bool = False) -> Mesh:
    """A mesh without vertices or faces."""
    return Mesh(
        np.zeros((0, 3), np.float32),
        np.zeros((0, 3), np.int32),
        np.zeros((0, 3), np.float32) if with_colors else None,
    )


def trilinear_sample(volume: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of a ``(C, X, Y, Z)`` volume at continuous voxel indices.

    Args:
        volume: ``(C, X, Y, Z)`` values at voxel centres.
        coords: ``(N, 3)`` continuous voxel indices (voxel centres at integers); clamped into
            the volume.

    Returns:
        ``(N, C)`` interpolated values.
    """
    dims = np.asarray(volume.shape[1:])
    c = np.clip(coords, 0, dims - 1)
    lo = np.minimum(np.floor(c).astype(np.int64), np.maximum(dims - 2, 0))
    f = c - lo
    out = np.zeros((len(c), volume.shape[0]), dtype=np.float64)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                idx = np.minimum(lo + [dx, dy, dz], dims - 1)
                wgt = (
                    np.where(dx, f[:, 0], 1 - f[:, 0])
                    * np.where(dy, f[:, 1], 1 - f[:, 1])
                    * np.where(dz, f[:, 2], 1 - f[:, 2])
                )
                out += wgt[:, None] * volume[:, idx[:, 0], idx[:, 1], idx[:, 2]].T
    return out.astype(np.float32)


def _edge_endpoints_observed(verts: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """Whether both voxels of the grid edge a marching-cubes vertex lies on are observed."""
    r = np.round(verts)
    v = np.where(np.abs(verts - r) < 1e-4, r, verts)
    dims = np.asarray(observed.shape) - 1
    a = np.clip(np.floor(v).astype(np.int64), 0, dims)
    b = np.clip(np.ceil(v).astype(np.int64), 0, dims)
    return observed[a[:, 0], a[:, 1], a[:, 2]] & observed[b[:, 0], b[:, 1], b[:, 2]]


def extract_mesh(
    tsdf: Tensor | np.ndarray,
    weight: Tensor | np.ndarray,
    grid: VoxelGrid,
    color: Tensor | np.ndarray | None = None,
    level: float = 0.0,
    min_weight: float = 0.0,
) -> Mesh:
    """The ``level`` iso-surface of a TSDF volume, over observed voxels only.

    A marching-cubes vertex lies on the edge between two voxel centres; it is kept only when both
    voxels have ``weight > min_weight``, and faces with a dropped vertex are dropped, so no face
    spans an unobserved voxel. Faces are counter-clockwise seen from the positive (free) side, so
    their normals point into free space.

    Args:
        tsdf: ``(X, Y, Z)`` TSDF (positive in free space).
        weight: ``(X, Y, Z)`` fusion weights; ``<= min_weight`` means unobserved.
        grid: the voxel grid (vertex ``idx`` maps to ``origin + (idx + 0.5) * voxel_size``).
        color: optional ``(3, X, Y, Z)`` colour volume in ``[0, 1]``; vertex colours are its
            trilinear interpolation.
        level: iso-value, TSDF units.
        min_weight: observed means ``weight > min_weight``.

    Returns:
        A :class:`Mesh` in world coordinates (empty when there is no surface).
    """
    t = _numpy(tsdf)
    w = _numpy(weight)
    if t.shape != tuple(grid.dims) or w.shape != t.shape:
        raise InputError(
            f"extract_mesh: tsdf {t.shape} and weight {w.shape} must both be {tuple(grid.dims)}"
        )
    observed = w > min_weight
    if not observed.any():
        return empty_mesh(color is not None)
    idx = np.nonzero(observed)
    lo = np.array([i.min() for i in idx])
    hi = np.array([i.max() for i in idx]) + 1
    if np.any(hi - lo < 2):
        return empty_mesh(color is not None)
    sl = tuple(slice(a, b) for a, b in zip(lo, hi))
    obs = observed[sl]
    vol = np.where(obs, t[sl], np.float32(1.0))
    if not (vol.min() < level < vol.max()):
        return empty_mesh(color is not None)
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(
        vol, level=level, gradient_direction="descent", allow_degenerate=False
    )
    keep_v = _edge_endpoints_observed(verts, obs)
    faces = faces[keep_v[faces].all(axis=1)]
    if len(faces) == 0:
        return empty_mesh(color is not None)
    used = np.unique(faces)
    remap = np.full(len(verts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    verts = verts[used] + lo
    faces = remap[faces]
    colors = None
    if color is not None:
        c = _numpy(color)
        if c.shape != (3, *grid.dims):
            raise InputError(f"extract_mesh: color must be (3, {grid.dims}), got {c.shape}")
        colors = np.clip(trilinear_sample(c, verts), 0.0, 1.0)
    world = grid.lower + (verts + 0.5) * grid.voxel_size
    return Mesh(world.astype(np.float32), faces.astype(np.int32), colors)


def write_ply(mesh: Mesh, path: str | Path) -> Path:
    """Write a binary little-endian PLY (vertex colours as uchar when present), atomically.

    The file is written next to ``path`` under a temporary name and moved into place with
    :func:`os.replace`, so readers never see a half-written file.

    Returns:
        The path written.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    has_c = mesh.vertex_colors is not None
    vfields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if has_c:
        vfields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    v = np.empty(len(mesh.vertices), dtype=vfields)
    v["x"], v["y"], v["z"] = mesh.vertices.T
    if has_c:
        c8 = np.clip(np.round(mesh.vertex_colors * 255.0), 0, 255).astype(np.uint8)
        v["red"], v["green"], v["blue"] = c8.T
    f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"] = 3
    f["i"] = mesh.faces
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {len(v)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if has_c:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(v.tobytes())
            fh.write(f.tobytes())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def read_mesh(path: str | Path) -> Mesh:
    """Read a triangle mesh (PLY, OBJ, ... through Open3D).

    Raises:
        InputError: when the file is missing or Open3D cannot read it.
    """
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: mesh file not found")
    m = o3d.io.read_triangle_mesh(str(p))
    if len(m.vertices) == 0 and p.stat().st_size > 400:
        raise InputError(f"{p}: Open3D read no vertices; is this a mesh file?")
    return Mesh.from_open3d(m)
