"""Core data types: :class:`Camera`, :class:`RGBDFrame`, :class:`VoxelGrid`.

Conventions (see ``DESIGN.md``): metres; camera frame OpenCV (x right, y down, z forward); a pose
is camera-to-world, 4x4, last row ``0 0 0 1``. Volumes are tensors ``(C, X, Y, Z)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from uniffield.errors import InputError

#: Tolerance on ``R^T R = I`` and ``det R = 1`` when validating a pose.
POSE_TOLERANCE = 1e-3


def validate_pose(pose: Any, name: str = "pose") -> np.ndarray:
    """Check that ``pose`` is a rigid camera-to-world transform and return it as float64 4x4.

    Raises:
        InputError: naming ``name`` when the pose has the wrong shape, non-finite values, a last
            row other than ``0 0 0 1``, or a rotation block that is not orthonormal with
            determinant 1 (a scale, shear or reflection).
    """
    try:
        p = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: cannot be read as a 4x4 matrix of numbers ({e})") from None
    if p.shape != (4, 4):
        raise InputError(f"{name}: expected a 4x4 matrix, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{name}: contains NaN or inf values")
    if not np.allclose(p[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InputError(f"{name}: last row must be [0 0 0 1], got {p[3].tolist()}")
    r = p[:3, :3]
    ortho_err = float(np.abs(r.T @ r - np.eye(3)).max())
    det = float(np.linalg.det(r))
    if ortho_err > POSE_TOLERANCE or abs(det - 1.0) > POSE_TOLERANCE:
        raise InputError(
            f"{name}: rotation block is not a rotation (max |R^T R - I| = {ortho_err:.3g}, "
            f"det = {det:.6g}); a pose must be a rigid camera-to-world transform without scale "
            "or shear"
        )
    return p


def validate_intrinsics(k: Any, width: int, height: int, name: str = "intrinsics") -> np.ndarray:
    """Check a 3x3 pinhole matrix against an image size and return it as float64.

    Raises:
        InputError: when the matrix is not 3x3 and finite, focal lengths are not positive, there is
            skew, or the principal point lies outside the ``width`` x ``height`` image.
    """
    try:
        m = np.asarray(k, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: cannot be read as a 3x3 matrix of numbers ({e})") from None
    if m.shape != (3, 3):
        raise InputError(f"{name}: expected a 3x3 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise InputError(f"{name}: contains NaN or inf values")
    if width <= 0 or height <= 0:
        raise InputError(f"{name}: image size must be positive, got {width}x{height}")
    fx, fy, cx, cy = m[0, 0], m[1, 1], m[0, 2], m[1, 2]
    if fx <= 0 or fy <= 0:
        raise InputError(f"{name}: focal lengths must be positive, got fx={fx}, fy={fy}")
    if abs(m[0, 1]) > 1e-6 or not np.allclose(m[1, 0], 0) or not np.allclose(m[2], [0, 0, 1]):
        raise InputError(f"{name}: expected [[fx 0 cx] [0 fy cy] [0 0 1]], got {m.tolist()}")
    if not (0.0 <= cx <= width and 0.0 <= cy <= height):
        raise InputError(
            f"{name}: principal point ({cx:.1f}, {cy:.1f}) lies outside the {width}x{height} "
            "image; are the intrinsics for another resolution?"
        )
    return m


def scale_intrinsics(intrinsics: Any, size: tuple[int, int], new_size: tuple[int, int]) -> Any:
    """Intrinsics of the same camera at another resolution, pixel centres at integers.

    Args:
        intrinsics: ``(3, 3)`` pinhole matrix (numpy array or torch tensor) for ``size``.
        size: ``(W, H)`` of the image the intrinsics are for.
        new_size: ``(w, h)`` of the image (or feature map) covering the same field of view.

    Returns:
        A new matrix of the same type: ``f' = f * w / W`` and ``c' = (c + 0.5) * w / W - 0.5``
        per axis (an image of ``W`` pixels spans ``[-0.5, W - 0.5]``).
    """
    sx, sy = new_size[0] / size[0], new_size[1] / size[1]
    k = intrinsics.clone() if hasattr(intrinsics, "clone") else np.array(intrinsics, dtype=float)
    k[0, 0] = intrinsics[0, 0] * sx
    k[1, 1] = intrinsics[1, 1] * sy
    k[0, 2] = (intrinsics[0, 2] + 0.5) * sx - 0.5
    k[1, 2] = (intrinsics[1, 2] + 0.5) * sy - 0.5
    return k


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with a pose.

    Args:
        intrinsics: 3x3 matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
        width: image width in pixels.
        height: image height in pixels.
        pose: 4x4 camera-to-world transform, OpenCV camera axes, metres.
    """

    intrinsics: np.ndarray
    width: int
    height: int
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        k = validate_intrinsics(self.intrinsics, self.width, self.height, "camera intrinsics")
        object.__setattr__(self, "intrinsics", k)
        object.__setattr__(self, "pose", validate_pose(self.pose, "camera pose"))

    @property
    def fx(self) -> float:
        return float(self.intrinsics[0, 0])

    @property
    def fy(self) -> float:
        return float(self.intrinsics[1, 1])

    @property
    def cx(self) -> float:
        return float(self.intrinsics[0, 2])

    @property
    def cy(self) -> float:
        return float(self.intrinsics[1, 2])

    @property
    def position(self) -> np.ndarray:
        """Camera centre in world coordinates, shape ``(3,)``."""
        return self.pose[:3, 3].copy()

    @property
    def world_to_camera(self) -> np.ndarray:
        """Inverse of :attr:`pose`, 4x4."""
        r = self.pose[:3, :3]
        t = self.pose[:3, 3]
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ t
        return out

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera at another image resolution (intrinsics scaled per axis).

        Integer pixel coordinates are pixel centres, so an image of ``W`` pixels spans
        ``[-0.5, W - 0.5]``: ``fx' = fx * s`` and ``cx' = (cx + 0.5) * s - 0.5`` with
        ``s = width / self.width`` (likewise for ``y``).
        """
        k = scale_intrinsics(self.intrinsics, (self.width, self.height), (width, height))
        return Camera(k, width, height, self.pose)

    def with_pose(self, pose: np.ndarray) -> Camera:
        return replace(self, pose=np.asarray(pose, dtype=np.float64))

    @staticmethod
    def from_fov(width: int, height: int, fx: float, fy: float | None = None) -> np.ndarray:
        """A centred 3x3 intrinsics matrix for an image size and focal length(s)."""
        fy = fx if fy is None else fy
        return np.array(
            [[fx, 0.0, width / 2.0], [0.0, fy, height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float64
        )


@dataclass
class RGBDFrame:
    """One posed RGB-D observation.

    Args:
        rgb: ``(H_c, W_c, 3)`` uint8 colour image.
        depth: ``(H, W)`` float32 depth in metres along the optical axis; 0 or non-finite means
            no measurement.
        camera: the depth camera (its size is the depth image's size).
        frame_id: a name for messages and outputs (file stem, index).
        color_intrinsics: 3x3 intrinsics of the colour image when its resolution or calibration
            differs from the depth camera's; colour and depth share the pose. ``None`` means the
            colour image is registered to the depth image (intrinsics scaled by the size ratio).
        labels: optional ``(H, W)`` int32 per-pixel class id (-1 = none).
        instances: optional ``(H, W)`` int32 per-pixel instance id (-1 = none).
        features: optional ``(C, h, w)`` float32 teacher features.
    """

    rgb: np.ndarray
    depth: np.ndarray
    camera: Camera
    frame_id: str = ""
    color_intrinsics: np.ndarray | None = None
    labels: np.ndarray | None = None
    instances: np.ndarray | None = None
    features: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check shapes and dtypes; raise :class:`InputError` naming the frame and the field."""
        who = f"frame {self.frame_id!r}" if self.frame_id else "frame"
        if not isinstance(self.camera, Camera):
            raise InputError(f"{who}: camera must be a uniffield Camera, got {type(self.camera)}")
        rgb = np.asarray(self.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise InputError(f"{who}: rgb must be HxWx3, got shape {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise InputError(f"{who}: rgb must be uint8, got {rgb.dtype}")
        depth = np.asarray(self.depth)
        if depth.ndim != 2:
            raise InputError(f"{who}: depth must be HxW, got shape {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise InputError(
                f"{who}: depth must be float metres, got {depth.dtype}; convert raw sensor units "
                "with the depth scale first"
            )
        depth = depth.astype(np.float32, copy=False)
        h, w = depth.shape
        if (w, h) != (self.camera.width, self.camera.height):
            raise InputError(
                f"{who}: depth is {w}x{h} but the camera is {self.camera.width}x"
                f"{self.camera.height}"
            )
        if self.color_intrinsics is not None:
            self.color_intrinsics = validate_intrinsics(
                self.color_intrinsics, rgb.shape[1], rgb.shape[0], f"{who}: color intrinsics"
            )
        for name in ("labels", "instances"):
            arr = getattr(self, name)
            if arr is not None and np.asarray(arr).shape != (h, w):
                raise InputError(f"{who}: {name} must be {h}x{w}, got {np.asarray(arr).shape}")
        self.rgb, self.depth = rgb, depth

    @property
    def color_camera(self) -> Camera:
        """The colour image's camera (same pose as the depth camera)."""
        h, w = self.rgb.shape[:2]
        if self.color_intrinsics is not None:
            return Camera(self.color_intrinsics, w, h, self.camera.pose)
        if (w, h) == (self.camera.width, self.camera.height):
            return self.camera
        return self.camera.scaled(w, h)

    @property
    def valid_depth(self) -> np.ndarray:
        """``(H, W)`` bool mask of pixels with a finite, positive depth."""
        return np.isfinite(self.depth) & (self.depth > 0)


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel grid.

    Args:
        origin: world position of voxel (0, 0, 0)'s minimum corner, metres, shape ``(3,)``.
        voxel_size: edge length of a voxel, metres.
        dims: number of voxels ``(X, Y, Z)``.

    Voxel ``(i, j, k)`` has its centre at ``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel_size``.
    """

    origin: tuple[float, float, float]
    voxel_size: float
    dims: tuple[int, int, int]

    def __post_init__(self) -> None:
        o = tuple(float(v) for v in np.asarray(self.origin, dtype=np.float64).reshape(-1))
        d = tuple(int(v) for v in np.asarray(self.dims).reshape(-1))
        if len(o) != 3 or not all(math.isfinite(v) for v in o):
            raise InputError(f"grid origin must be 3 finite numbers, got {self.origin}")
        if len(d) != 3 or min(d) < 1:
            raise InputError(f"grid dims must be 3 positive integers, got {self.dims}")
        vs = float(self.voxel_size)
        if not (math.isfinite(vs) and vs > 0):
            raise InputError(f"grid voxel_size must be a positive number, got {self.voxel_size}")
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "dims", d)
        object.__setattr__(self, "voxel_size", vs)

    @classmethod
    def from_bounds(
        cls, lower: Any, upper: Any, voxel_size: float, multiple_of: int = 1, align: bool = False
    ) -> VoxelGrid:
        """The smallest grid of ``voxel_size`` covering the box ``[lower, upper]``.

        Args:
            lower: ``(3,)`` minimum corner, metres.
            upper: ``(3,)`` maximum corner, metres.
            voxel_size: metres.
            multiple_of: round each dimension up to a multiple (networks with down-sampling).
            align: put voxel centres on integer multiples of ``voxel_size`` (the lattice of
                Open3D's voxel block grid, and the same for every scan of a scene); otherwise the
                grid is centred on the box.
        """
        lo = np.asarray(lower, dtype=np.float64)
        hi = np.asarray(upper, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
            raise InputError(f"grid bounds must satisfy lower < upper, got {lo} and {hi}")
        n = np.ceil((hi - lo) / voxel_size - 1e-9).astype(int)
        n = np.maximum(n, 1)
        n = ((n + multiple_of - 1) // multiple_of) * multiple_of
        centre = (lo + hi) / 2.0
        origin = centre - n * voxel_size / 2.0
        if align:  # shift down onto the lattice, then grow by one voxel where needed
            origin = (np.floor(origin / voxel_size - 0.5) + 0.5) * voxel_size
            short = origin + n * voxel_size < hi - 1e-9
            n = n + np.where(short, multiple_of, 0)
        return cls(tuple(origin), voxel_size, tuple(int(v) for v in n))

    @property
    def num_voxels(self) -> int:
        x, y, z = self.dims
        return x * y * z

    @property
    def lower(self) -> np.ndarray:
        return np.asarray(self.origin, dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        return self.lower + np.asarray(self.dims) * self.voxel_size

    def voxel_centers(self) -> np.ndarray:
        """``(X, Y, Z, 3)`` float64 world coordinates of every voxel centre."""
        axes = [
            self.origin[a] + (np.arange(self.dims[a]) + 0.5) * self.voxel_size for a in range(3)
        ]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def sub_grid(self, lo: Sequence[int], dims: Sequence[int]) -> VoxelGrid:
        """The grid of voxels ``[lo, lo + dims)`` of this one's lattice (``lo`` may lie
        outside its dims): the same voxel size, voxel ``lo`` as voxel ``(0, 0, 0)``."""
        origin = tuple(float(o + int(i) * self.voxel_size) for o, i in zip(self.origin, lo))
        return VoxelGrid(origin, self.voxel_size, tuple(int(d) for d in dims))  # type: ignore[arg-type]

    def world_to_index(self, points: np.ndarray) -> np.ndarray:
        """Continuous voxel coordinates of world points; voxel centres map to integers."""
        return (np.asarray(points, dtype=np.float64) - self.lower) / self.voxel_size - 0.5

    def to_dict(self) -> dict[str, Any]:
        return {"origin": list(self.origin), "voxel_size": self.voxel_size, "dims": list(self.dims)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VoxelGrid:
        return cls(tuple(d["origin"]), float(d["voxel_size"]), tuple(d["dims"]))


@dataclass
class Mesh:
    """A triangle mesh.

    Args:
        vertices: ``(N, 3)`` float32 world coordinates, metres.
        faces: ``(M, 3)`` int32 vertex indices (counter-clockwise seen from outside).
        vertex_colors: optional ``(N, 3)`` float32 colours in ``[0, 1]``.
        face_labels: optional ``(M,)`` int32 class id per face (-1 = none).
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    face_labels: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float32).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int32).reshape(-1, 3)
        if self.vertex_colors is not None:
            self.vertex_colors = np.asarray(self.vertex_colors, dtype=np.float32).reshape(-1, 3)
            if len(self.vertex_colors) != len(self.vertices):
                raise InputError(
                    f"mesh: {len(self.vertex_colors)} vertex colours for {len(self.vertices)} "
                    "vertices"
                )
        if self.face_labels is not None:
            self.face_labels = np.asarray(self.face_labels, dtype=np.int32).reshape(-1)
            if len(self.face_labels) != len(self.faces):
                raise InputError(
                    f"mesh: {len(self.face_labels)} face labels for {len(self.faces)} faces"
                )
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise InputError("mesh: face indices out of range of the vertex array")

    @property
    def is_empty(self) -> bool:
        return len(self.faces) == 0

    def to_open3d(self) -> Any:
        """As an ``open3d.geometry.TriangleMesh`` (legacy), with colours when present."""
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices.astype(np.float64)),
            o3d.utility.Vector3iVector(self.faces),
        )
        if self.vertex_colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colors.astype(np.float64))
        return m

    @classmethod
    def from_open3d(cls, m: Any) -> Mesh:
        colors = np.asarray(m.vertex_colors) if m.has_vertex_colors() else None
        return cls(np.asarray(m.vertices), np.asarray(m.triangles), colors)
