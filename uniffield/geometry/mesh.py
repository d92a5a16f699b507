"""Marching cubes on TSDF volumes (also of learned fields decoded in a narrow band), and mesh files
(binary PLY write, any Open3D format read)."""

from __future__ import annotations

from collections.abc import Callable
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


def completion_mask(
    observed: Tensor | np.ndarray, extend: int, in_view: Tensor | np.ndarray | None = None
) -> np.ndarray:
    """The voxels a mesh of a learned TSDF may use: the observed ones and up to ``extend`` steps
    (6-connected) beyond them, where the network's prior completes what the views missed.

    With ``in_view``, the extension only enters voxels *no* view saw (outside every frustum, as
    at the edges of the views); voxels a view looked at without a depth measurement reaching
    them (behind an observed surface) stay excluded: there the network cannot tell the far side
    of a thin object from the inside of a thick one, and meshing them adds surfaces inside
    solids.

    Args:
        observed: ``(X, Y, Z)`` bool, the voxels with a depth observation.
        extend: steps beyond the observed voxels (0: the observed voxels only).
        in_view: optional ``(X, Y, Z)`` bool, the voxels inside some view's frustum.

    Returns:
        ``(X, Y, Z)`` bool.

    Raises:
        InputError: a negative ``extend`` or masks of different shapes.
    """
    obs = _numpy(observed).astype(bool)
    if int(extend) != extend or extend < 0:
        raise InputError(f"completion_mask: extend must be an integer >= 0, got {extend!r}")
    view = None if in_view is None else _numpy(in_view).astype(bool)
    if view is not None and view.shape != obs.shape:
        raise InputError(f"completion_mask: in_view {view.shape} must match observed {obs.shape}")
    if extend == 0:
        return obs
    from scipy.ndimage import binary_dilation, generate_binary_structure

    grown = binary_dilation(obs, generate_binary_structure(3, 1), iterations=int(extend))
    if view is not None:
        grown &= ~view
    return obs | grown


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
    :func:`os.replace` (:func:`uniffield.io_utils.atomic_write`), so readers never see a
    half-written file.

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
    from uniffield.io_utils import atomic_write

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(v.tobytes())
            fh.write(f.tobytes())

    return atomic_write(p, write)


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


# --------------------------------------------------------------------------------------------
# Narrow-band meshes of learned fields
# --------------------------------------------------------------------------------------------

#: ``points (P, 3) -> tsdf (P,) or (P, 1)`` (world points, metres; e.g. the TSDF head of a model).
TsdfFn = Callable[[Tensor], "Tensor | np.ndarray"]


def _dilate(mask: Tensor, radius: int) -> Tensor:
    """Dilate a bool ``(X, Y, Z)`` mask by a ``(2 radius + 1)^3`` cube."""
    if radius <= 0:
        return mask
    m = mask.float()[None, None]
    k = 2 * radius + 1
    return (torch.nn.functional.max_pool3d(m, k, stride=1, padding=radius)[0, 0] > 0).to(mask)


def _sign_change_near(tsdf: Tensor, level: float = 0.0) -> Tensor:
    """Voxels with a value on the other side of ``level`` in their 3x3x3 neighbourhood."""
    v = tsdf.float()[None, None]
    hi = torch.nn.functional.max_pool3d(v, 3, stride=1, padding=1)[0, 0]
    lo = -torch.nn.functional.max_pool3d(-v, 3, stride=1, padding=1)[0, 0]
    return (lo <= level) & (hi > level)


def tsdf_band(
    tsdf: Tensor | np.ndarray, level: float = 1.0, dilation: int = 1, iso: float = 0.0
) -> np.ndarray:
    """Where a zero crossing is possible, from a TSDF ``(X, Y, Z)`` (e.g. the fused prior).

    The voxels with ``|tsdf| < level`` or a sign change in their 3x3x3 neighbourhood (a TSDF
    that jumps from +1 to -1 between voxels), dilated by ``dilation`` voxels.

    Returns:
        bool ``(X, Y, Z)``.
    """
    t = torch.as_tensor(_numpy(tsdf))
    if t.ndim != 3:
        raise InputError(f"tsdf_band: expected an (X, Y, Z) TSDF, got {tuple(t.shape)}")
    band = ((t - iso).abs() < level) | _sign_change_near(t, iso)
    return _dilate(band, int(dilation)).numpy()


def _centres(grid: VoxelGrid, ijk: np.ndarray) -> Tensor:
    return torch.from_numpy((grid.lower + (ijk + 0.5) * grid.voxel_size).astype(np.float32))


def _tsdf_values(fn: TsdfFn, points: Tensor, device: str | torch.device) -> np.ndarray:
    with torch.no_grad():
        v = fn(points.to(device))
    return _numpy(v).reshape(-1)


def coarse_tsdf_band(
    decode_tsdf_fn: TsdfFn,
    grid: VoxelGrid,
    stride: int = 2,
    level: float = 1.0,
    dilation: int | None = None,
    chunk: int = 65536,
    device: str | torch.device = "cpu",
) -> np.ndarray:
    """The band of :func:`tsdf_band` from the TSDF decoded on a coarse lattice only.

    The TSDF is decoded at every ``stride``-th voxel centre along each axis (``1 / stride^3``
    of the voxels; the last voxel of each axis included), the coarse band (``|tsdf| < level``
    or a sign change among coarse neighbours) is mapped back to the fine voxels and dilated by
    ``dilation`` fine voxels (default ``stride``), so that it covers the fine crossings between
    the coarse samples. A surface thinner than the coarse spacing (both sides positive) can be
    missed; use :func:`tsdf_band` of a prior or ``stride=1`` where that matters.

    Returns:
        bool ``(X, Y, Z)``.
    """
    s = int(stride)
    if s < 1 or chunk < 1:
        raise InputError(f"coarse_tsdf_band: need stride >= 1 and chunk >= 1, got {s}, {chunk}")
    axes = [np.unique(np.r_[np.arange(0, d, s), d - 1]) for d in grid.dims]
    ijk = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = _centres(grid, ijk)
    vals = np.concatenate([_tsdf_values(decode_tsdf_fn, p, device) for p in pts.split(chunk)])
    coarse = torch.from_numpy(vals.reshape([len(a) for a in axes]))
    band_c = (coarse.abs() < level) | _sign_change_near(coarse)
    # each fine voxel takes the band of its nearest coarse sample
    near = [
        torch.from_numpy(np.abs(np.arange(d)[:, None] - a[None, :]).argmin(axis=1))
        for d, a in zip(grid.dims, axes)
    ]
    fine = band_c[near[0][:, None, None], near[1][None, :, None], near[2][None, None, :]]
    return _dilate(fine, s if dilation is None else int(dilation)).numpy()


def _scalar_colors(values: np.ndarray, value_range: tuple[float, float] | None) -> np.ndarray:
    """Scalars ``(N,)`` as viridis colours ``(N, 3)`` over ``value_range`` (default min-max)."""
    from uniffield.eval.images import depth_to_rgb

    lo, hi = value_range or (float(values.min()), float(values.max()))
    t = np.clip((values - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    # depth_to_rgb maps (0, vmax] to viridis and 0 to black: shift away from 0
    return depth_to_rgb((t * (1 - 1e-6) + 1e-6)[:, None], vmax=1.0)[:, 0]


def narrow_band_mesh(
    decode_tsdf_fn: TsdfFn,
    grid: VoxelGrid,
    band_mask: Tensor | np.ndarray,
    observed_mask: Tensor | np.ndarray | None = None,
    chunk: int = 65536,
    color_fn: Callable[[Tensor], Tensor | np.ndarray] | None = None,
    level: float = 0.0,
    color_range: tuple[float, float] | None = None,
    device: str | torch.device = "cpu",
) -> Mesh:
    """Marching cubes of a learned TSDF decoded only in a narrow band of voxels.

    The TSDF is decoded at the centres of the band's voxels (in chunks of ``chunk``), the rest of
    the volume is +1, and :func:`extract_mesh` runs with the band (and ``observed_mask``) as the
    observed voxels: a vertex on an edge that leaves the band is dropped with its faces, so the
    +1 fill makes no false surface. When the band holds every voxel of every marching-cubes cell
    that the full grid's TSDF crosses (e.g. :func:`tsdf_band` of the decoded TSDF, or of a prior
    that brackets it), the mesh equals the full-grid one (``extract_mesh`` of the TSDF decoded
    everywhere). Choose the band from what is cheap: :func:`tsdf_band` of the fused prior TSDF
    (``V_psi``'s prior channel) when the model has one, :func:`coarse_tsdf_band` (the TSDF head
    on every ``stride``-th voxel) otherwise.

    Args:
        decode_tsdf_fn: ``points (P, 3) -> tsdf (P,) or (P, 1)`` at world points, e.g.
            ``lambda p: model.decode_tsdf(*model.field_features(v_psi, grid)(p))``.
        grid: the voxel grid.
        band_mask: bool ``(X, Y, Z)``: where to decode.
        observed_mask: optional bool ``(X, Y, Z)``: faces also need observed voxels.
        chunk: points per call of ``decode_tsdf_fn`` (and of ``color_fn``).
        color_fn: optional ``points (N, 3) -> (N, 3)`` colours in ``[0, 1]`` (e.g. the colour
            head), or ``(N,)`` / ``(N, 1)`` scalars (e.g. a variance), shown with viridis over
            ``color_range`` (default: their min and max).
        level: iso-value, TSDF units.
        color_range: ``(lo, hi)`` of scalar colours.
        device: device of the points passed to the functions.

    Returns:
        A :class:`Mesh` in world coordinates (empty when there is no surface in the band).
    """
    if chunk < 1:
        raise InputError(f"narrow_band_mesh: chunk must be >= 1, got {chunk}")
    dims = tuple(grid.dims)
    band = np.asarray(_numpy(band_mask) > 0)
    if band.shape != dims:
        raise InputError(f"narrow_band_mesh: band_mask must be {dims}, got {band.shape}")
    observed = band
    if observed_mask is not None:
        obs = np.asarray(_numpy(observed_mask) > 0)
        if obs.shape != dims:
            raise InputError(f"narrow_band_mesh: observed_mask must be {dims}, got {obs.shape}")
        observed = band & obs
    vol = np.ones(dims, dtype=np.float32)
    flat = np.flatnonzero(observed)
    for start in range(0, len(flat), chunk):
        idx = flat[start : start + chunk]
        ijk = np.stack(np.unravel_index(idx, dims), axis=-1)
        vol.reshape(-1)[idx] = _tsdf_values(decode_tsdf_fn, _centres(grid, ijk), device)
    mesh = extract_mesh(vol, observed.astype(np.float32), grid, level=level)
    if color_fn is None or mesh.is_empty:
        return mesh if color_fn is None else empty_mesh(True)
    parts = []
    verts = torch.from_numpy(mesh.vertices)
    with torch.no_grad():
        for p in verts.split(chunk):
            parts.append(_numpy(color_fn(p.to(device))).reshape(len(p), -1))
    col = np.concatenate(parts)
    if col.shape[1] == 1:
        colors = _scalar_colors(col[:, 0], color_range)
    elif col.shape[1] == 3:
        colors = np.clip(col, 0.0, 1.0)
    else:
        raise InputError(
            f"narrow_band_mesh: color_fn must return (N, 3) colours or (N,) scalars, got "
            f"(N, {col.shape[1]})"
        )
    return Mesh(mesh.vertices, mesh.faces, colors)
