"""Rotations and quaternions (SciPy's ``Rotation`` with our input checks and conventions).

Quaternions are Hamilton, scalar last ``(x, y, z, w)`` (TUM's order), returned with ``w >= 0``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uniffield.errors import InputError


def rotation_to_quaternion(rotation: Any) -> np.ndarray:
    """A 3x3 rotation matrix as a unit quaternion ``(x, y, z, w)`` with ``w >= 0``.

    A slightly non-orthonormal input is projected onto the nearest rotation first.

    Raises:
        InputError: when the input is not a finite 3x3 matrix, or is a reflection.
    """
    from scipy.spatial.transform import Rotation

    m = np.asarray(rotation, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise InputError(f"rotation: expected a finite 3x3 matrix, got shape {m.shape}")
    u, _, vt = np.linalg.svd(m)
    if np.linalg.det(u @ vt) < 0:
        raise InputError("rotation: determinant is negative (a reflection, not a rotation)")
    q = Rotation.from_matrix(u @ vt).as_quat()
    return -q if q[3] < 0 else q


def check_quaternion(quaternion: Any) -> np.ndarray:
    """``(4,)`` float64 unit quaternion, or :class:`InputError` for a non-finite or zero one."""
    q = np.asarray(quaternion, dtype=np.float64).reshape(-1)
    n = float(np.linalg.norm(q)) if q.shape == (4,) and np.all(np.isfinite(q)) else 0.0
    if n < 1e-12:
        raise InputError(f"quaternion: expected 4 finite numbers with non-zero norm, got {q}")
    return q / n


def quaternion_to_rotation(quaternion: Any) -> np.ndarray:
    """A quaternion ``(x, y, z, w)`` of any non-zero norm as a 3x3 rotation matrix."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(check_quaternion(quaternion)).as_matrix()


def slerp(q0: Any, q1: Any, t: float) -> np.ndarray:
    """Spherical linear interpolation from ``q0`` (``t = 0``) to ``q1`` (``t = 1``), shorter arc."""
    from scipy.spatial.transform import Rotation, Slerp

    r = Rotation.from_quat(np.stack([check_quaternion(q0), check_quaternion(q1)]))
    q = Slerp([0.0, 1.0], r)([float(t)]).as_quat()[0]
    return -q if q[3] < 0 else q


def pose_matrix(translation: Any, quaternion: Any) -> np.ndarray:
    """4x4 transform from a translation and a quaternion ``(x, y, z, w)``."""
    out = np.eye(4)
    out[:3, :3] = quaternion_to_rotation(quaternion)
    out[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return out
