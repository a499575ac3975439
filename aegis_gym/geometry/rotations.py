"""Rotation helpers used project-wide: quaternions are ``(x, y, z, w)`` (robosuite/MuJoCo-Python order).

Every function accepts a single element or a stack (leading batch dimensions) and returns float64.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numba
import numpy as np

from aegis_gym.checks import value_text

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_quat",
    "quat_to_axis_angle",
    "quat_to_matrix",
    "quat_to_matrix_entries",
    "skew",
]

Scalar = TypeVar("Scalar", float, np.ndarray)


def _last_axis(name: str, value: object, size: int) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 0 or array.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}); got shape {array.shape}")
    if not (array.size <= size and math.isfinite(sum(array.tolist()))) and not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite; got {value_text(array)}")
    return array


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[v]×`` with ``skew(v) @ w == np.cross(v, w)``.

    Args:
        v: (..., 3) vector(s).

    Returns:
        (..., 3, 3) skew-symmetric matrices.

    Example:
        >>> skew([1.0, 2.0, 3.0]) @ np.array([0.0, 0.0, 1.0])
        array([ 2., -1.,  0.])
    """
    v = _last_axis("v", v, 3)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(v.shape[:-1] + (3, 3))


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion ``(x, y, z, w)``; the quaternion is normalised first.

    Args:
        quat: (..., 4) quaternion(s), non-zero.

    Returns:
        (..., 3, 3) rotation matrices (``R @ v`` rotates ``v`` from the body to the world frame).

    Raises:
        ValueError: wrong shape, non-finite entries or a zero quaternion.

    Example:
        >>> np.round(quat_to_matrix([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]), 12)  # 90° about z
        array([[ 0., -1.,  0.],
               [ 1.,  0.,  0.],
               [ 0.,  0.,  1.]])
    """
    quat = _last_axis("quat", quat, 4)
    if quat.shape == (4,):  # one quaternion: plain floats, several times faster than the stacked path
        x, y, z, w = quat.tolist()
        norm_sq = x * x + y * y + z * z + w * w
        if norm_sq < 1e-12:
            raise ValueError(f"quat must be non-zero; got {value_text(quat)}")
        return np.array(quat_to_matrix_entries(x, y, z, w, norm_sq)).reshape(3, 3)
    norm_sq = np.einsum("...i,...i->...", quat, quat)
    if np.any(norm_sq < 1e-12):
        raise ValueError(f"quat must be non-zero; got {value_text(quat)}")
    rows = quat_to_matrix_entries(*np.moveaxis(quat, -1, 0), norm_sq)
    return np.stack(rows, axis=-1).reshape(quat.shape[:-1] + (3, 3))


def quat_to_matrix_entries(x: Scalar, y: Scalar, z: Scalar, w: Scalar, norm_sq: Scalar) -> tuple[Scalar, ...]:
    """The nine entries (row-major) of the rotation matrix of ``(x, y, z, w)`` with squared norm ``norm_sq``.

    Works on Python floats (the CBF hot path) and on numpy arrays alike (:func:`quat_to_matrix`).
    """
    s = 2.0 / norm_sq
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    return (1.0 - yy - zz, xy - wz, xz + wy, xy + wz, 1.0 - xx - zz, yz - wx, xz - wy, yz + wx, 1.0 - xx - yy)


quat_entries_to_matrix = numba.njit(cache=True, inline="always")(quat_to_matrix_entries)
""":func:`quat_to_matrix_entries` in compiled code (the same operations)."""


@numba.njit(cache=True, inline="always")
def quat_into_matrix(quat, out):
    """Compiled code: :func:`quat_to_matrix` of the (4,) ``quat`` (x, y, z, w) into the 3 × 3 ``out``, the same
    operations; False (``out`` untouched) for a quaternion it refuses: a non-finite entry, a squared norm below
    1e-12."""
    x, y, z, w = quat[0], quat[1], quat[2], quat[3]
    norm_sq = x * x + y * y + z * z + w * w
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(w)) or norm_sq < 1e-12:
        return False
    entries = quat_entries_to_matrix(x, y, z, w, norm_sq)
    for k in range(9):
        out[k // 3, k % 3] = entries[k]
    return True


def matrix_to_quat(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation matrix (Shepperd's method).

    Args:
        rotation: (..., 3, 3) rotation matrices.

    Returns:
        (..., 4) quaternions, sign fixed so that ``w >= 0``.

    Example:
        >>> matrix_to_quat(np.eye(3))
        array([0., 0., 0., 1.])
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.ndim < 2 or rotation.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must have shape (..., 3, 3); got shape {rotation.shape}")
    quat = np.empty(rotation.shape[:-2] + (4,))
    if not _shepperd(np.ascontiguousarray(rotation.reshape(-1, 3, 3)), quat.reshape(-1, 4)):
        raise ValueError(f"rotation must be finite; got {value_text(rotation)}")
    return quat


@numba.njit(cache=True)
def _shepperd(m, quat):
    """:func:`matrix_entries_to_quat` of each ``m[n]`` into ``quat[n]``; False (nothing written) if an entry is not
    finite."""
    for n in range(m.shape[0]):
        for i in range(3):
            for j in range(3):
                if not math.isfinite(m[n, i, j]):
                    return False
    for n in range(m.shape[0]):
        quat[n, 0], quat[n, 1], quat[n, 2], quat[n, 3] = matrix_entries_to_quat(m[n])
    return True


@numba.njit(cache=True, inline="always")
def matrix_entries_to_quat(r):
    """Shepperd's quaternion ``(x, y, z, w)`` of one finite rotation matrix ``r``, in compiled code.

    One of four algebraically equal forms of 4·w·q, the one with the largest pivot (the first of equal
    ones), normalised (the squares summed in order) and signed so that w ≥ 0.
    """
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    pivots = (1.0 + trace, 1.0 + 2 * r[0, 0] - trace, 1.0 + 2 * r[1, 1] - trace, 1.0 + 2 * r[2, 2] - trace)
    best = 0
    for k in range(1, 4):
        if pivots[k] > pivots[best]:
            best = k
    if best == 0:
        q = (r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], pivots[0])
    elif best == 1:
        q = (pivots[1], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0], r[2, 1] - r[1, 2])
    elif best == 2:
        q = (r[0, 1] + r[1, 0], pivots[2], r[1, 2] + r[2, 1], r[0, 2] - r[2, 0])
    else:
        q = (r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], pivots[3], r[1, 0] - r[0, 1])
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = -1.0 if q[3] / norm < 0.0 else 1.0
    return q[0] / norm * sign, q[1] / norm * sign, q[2] / norm * sign, q[3] / norm * sign


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """Axis-angle (rotation vector) of a quaternion, robosuite's ``quat2axisangle`` convention.

    ``w`` is clipped to [-1, 1], the result is ``xyz · 2·acos(w) / sqrt(1 − w²)`` and zero when
    ``w² == 1``. The quaternion's sign is kept (a ``w < 0`` input gives an angle above π), exactly
    as robosuite does: openpi's LIBERO state vector is built with that function.

    Args:
        quat: (..., 4) unit quaternion(s) ``(x, y, z, w)``.

    Returns:
        (..., 3) rotation vectors.

    Example:
        >>> np.round(quat_to_axis_angle([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]), 12)
        array([0.        , 0.        , 1.57079633])
    """
    quat = _last_axis("quat", quat, 4)
    rotvec = np.empty(quat.shape[:-1] + (3,))
    _axis_angles(np.ascontiguousarray(quat.reshape(-1, 4)), rotvec.reshape(-1, 3))
    return rotvec


@numba.njit(cache=True)
def _axis_angles(quat, rotvec):
    """:func:`quat_entries_to_axis_angle` of each finite ``quat[n]`` into ``rotvec[n]``."""
    for n in range(quat.shape[0]):
        rotvec[n, 0], rotvec[n, 1], rotvec[n, 2] = quat_entries_to_axis_angle(quat[n, 0], quat[n, 1], quat[n, 2],
                                                                              quat[n, 3])


@numba.njit(cache=True, inline="always")
def quat_entries_to_axis_angle(x, y, z, w):
    """:func:`quat_to_axis_angle` of one finite quaternion, in compiled code."""
    w = min(max(w, -1.0), 1.0)
    den = math.sqrt(1.0 - w * w)
    scale = 2.0 * math.acos(w) / den if den > 0.0 else 0.0
    return x * scale, y * scale, z * scale


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix ``exp([v]×)`` of a rotation vector (Rodrigues' formula).

    Args:
        rotvec: (..., 3) rotation vectors (axis times angle, radians).

    Returns:
        (..., 3, 3) rotation matrices.

    Example:
        >>> np.round(axis_angle_to_matrix([0.0, 0.0, np.pi / 2]), 12)
        array([[ 0., -1.,  0.],
               [ 1.,  0.,  0.],
               [ 0.,  0.,  1.]])
    """
    rotvec = _last_axis("rotvec", rotvec, 3)
    angle = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    k = skew(rotvec)
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    sin_term = np.where(small, 1.0 - angle**2 / 6.0, np.sin(safe) / safe)
    cos_term = np.where(small, 0.5 - angle**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + sin_term * k + cos_term * (k @ k)
