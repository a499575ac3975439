"""The ellipsoid E = {x : ‖Q̄⁻¹(x − c)‖ ≤ 1}, Q̄ = R diag(q) Rᵀ (docs/design.md, "Frames and units")."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from aegis_gym.checks import finite_array, value_text
from aegis_gym.geometry.rotations import quat_to_matrix

__all__ = ["Ellipsoid", "contact_function"]

ROTATION_TOLERANCE = 1e-5
"""Largest accepted entry of |RᵀR − I| (float32 rotations from a simulator pass)."""


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """A solid ellipsoid in world coordinates.

    Attributes:
        center: (3,) centre c, metres.
        rotation: (3, 3) rotation R (orthonormal, det +1); column k is the direction of axis k.
        semi_axes: (3,) semi-axis lengths q > 0, metres.

    The arrays are copied to read-only float64 on construction.

    Raises:
        ValueError: wrong shape, non-finite entries, a non-positive semi-axis or a rotation that
            is not orthonormal with determinant +1.

    Example:
        >>> e = Ellipsoid(center=[0.0, 0.0, 0.0], rotation=np.eye(3), semi_axes=[1.0, 2.0, 3.0])
        >>> e.contains(np.array([[0.0, 1.9, 0.0], [1.1, 0.0, 0.0]]))
        array([ True, False])
        >>> round(e.volume, 6)
        25.132741
    """

    center: np.ndarray
    rotation: np.ndarray
    semi_axes: np.ndarray

    def __post_init__(self) -> None:
        center = finite_array("center", self.center, (3,))
        rotation = finite_array("rotation", self.rotation, (3, 3))
        semi_axes = finite_array("semi_axes", self.semi_axes, (3,))
        if not min(semi_axes.tolist()) > 0.0:
            raise ValueError(f"semi_axes must be > 0; got {value_text(semi_axes)}")
        if not _is_rotation(rotation.ravel().tolist()):
            deviation = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
            raise ValueError(
                "rotation must be orthonormal with determinant +1 "
                f"(max |RᵀR − I| = {deviation:.3g}, det = {np.linalg.det(rotation):.3g}); got {rotation.tolist()}"
            )
        for name, array in (("center", center), ("rotation", rotation), ("semi_axes", semi_axes)):
            array = array.copy()
            array.setflags(write=False)
            object.__setattr__(self, name, array)

    @classmethod
    def trusted(cls, center: np.ndarray, rotation: np.ndarray, semi_axes: np.ndarray) -> Ellipsoid:
        """An ellipsoid from arrays already known to be valid, without the constructor's checks.

        For the hot path only: a validated ellipsoid moved rigidly by a simulator's pose (its
        rotation orthonormal to rounding) stays valid. The arrays are copied read-only as usual.

        Example:
            >>> Ellipsoid.trusted(np.zeros(3), np.eye(3), np.ones(3)).volume == Ellipsoid.sphere(np.zeros(3), 1.0).volume
            True
        """
        ellipsoid = object.__new__(cls)
        for name, value in (("center", center), ("rotation", rotation), ("semi_axes", semi_axes)):
            array = np.array(value, dtype=np.float64)
            array.setflags(write=False)
            object.__setattr__(ellipsoid, name, array)
        return ellipsoid

    @classmethod
    def sphere(cls, center: np.ndarray, radius: float) -> Ellipsoid:
        """A ball of ``radius`` around ``center``.

        Example:
            >>> Ellipsoid.sphere([0.0, 0.0, 1.0], 0.5).semi_axes
            array([0.5, 0.5, 0.5])
        """
        return cls(center=center, rotation=np.eye(3), semi_axes=np.full(3, radius, dtype=np.float64))

    @classmethod
    def attached(
        cls, position: np.ndarray, quat_xyzw: np.ndarray, semi_axes: np.ndarray, offset: np.ndarray
    ) -> Ellipsoid:
        """An ellipsoid fixed to a body frame: centre ``position + R·offset``, rotation ``R``.

        Args:
            position: (3,) body-frame origin in world coordinates (e.g. the end-effector site).
            quat_xyzw: (4,) body orientation, quaternion ``(x, y, z, w)``.
            semi_axes: (3,) semi-axes along the body axes.
            offset: (3,) centre offset expressed in the body frame.

        Example:
            >>> ee = Ellipsoid.attached([0.1, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], (0.06, 0.12, 0.11), (0.0, 0.0, -0.08))
            >>> np.round(ee.center, 12)  # gripper pointing down: the offset goes up in the world
            array([0.1 , 0.  , 1.08])
        """
        position = finite_array("position", position, (3,))
        rotation = quat_to_matrix(finite_array("quat_xyzw", quat_xyzw, (4,)))
        offset = finite_array("offset", offset, (3,))
        return cls(center=position + rotation @ offset, rotation=rotation, semi_axes=semi_axes)

    def from_frame(self, position: np.ndarray, quat_xyzw: np.ndarray) -> Ellipsoid:
        """This ellipsoid, given in a body frame's coordinates, placed in the world at that frame's pose.

        Centre ``position + R·center``, rotation ``R·rotation`` (R the frame's orientation): how an
        ellipsoid fixed to a moving body (a carried object in the end-effector frame) follows it.

        Args:
            position: (3,) frame origin in world coordinates.
            quat_xyzw: (4,) frame orientation, quaternion ``(x, y, z, w)``.

        Example:
            >>> local = Ellipsoid.sphere([0.0, 0.0, 0.1], 0.05)  # 10 cm along the frame's z axis
            >>> world = local.from_frame([1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])  # frame z points down
            >>> np.round(world.center, 12)
            array([ 1. ,  0. , -0.1])
        """
        position = finite_array("position", position, (3,))
        rotation = quat_to_matrix(finite_array("quat_xyzw", quat_xyzw, (4,)))
        return Ellipsoid(center=position + rotation @ self.center, rotation=rotation @ self.rotation,
                         semi_axes=self.semi_axes)

    def to_frame(self, position: np.ndarray, quat_xyzw: np.ndarray) -> Ellipsoid:
        """This world ellipsoid in the coordinates of the frame at ``position``, ``quat_xyzw`` (:meth:`from_frame`'s inverse).

        Example:
            >>> grasped = Ellipsoid.sphere([0.5, 0.2, 0.9], 0.04)
            >>> local = grasped.to_frame([0.5, 0.2, 1.0], [1.0, 0.0, 0.0, 0.0])
            >>> np.round(local.center, 12)  # 10 cm below a downward-pointing frame: +z in the frame
            array([0. , 0. , 0.1])
        """
        position = finite_array("position", position, (3,))
        rotation = quat_to_matrix(finite_array("quat_xyzw", quat_xyzw, (4,)))
        return Ellipsoid(center=rotation.T @ (self.center - position), rotation=rotation.T @ self.rotation,
                         semi_axes=self.semi_axes)

    @cached_property
    def shape_matrix(self) -> np.ndarray:
        """A = R diag(q⁻²) Rᵀ, so that E = {x : (x − c)ᵀA(x − c) ≤ 1}."""
        return (self.rotation / self.semi_axes**2) @ self.rotation.T

    @cached_property
    def radius_matrix(self) -> np.ndarray:
        """Q̄ = R diag(q) Rᵀ = A^(−1/2): maps the unit ball onto E − c."""
        return (self.rotation * self.semi_axes) @ self.rotation.T

    @property
    def volume(self) -> float:
        """(4/3)·π·q₁q₂q₃, cubic metres."""
        return float(4.0 / 3.0 * np.pi * np.prod(self.semi_axes))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether each point lies in the closed ellipsoid.

        Args:
            points: (3,) or (n, 3) world points.

        Returns:
            bool array of shape () or (n,).
        """
        points = np.asarray(points, dtype=np.float64)
        if points.shape[-1:] != (3,) or points.ndim > 2:
            raise ValueError(f"points must have shape (3,) or (n, 3); got shape {points.shape}")
        local = ((points - self.center) @ self.rotation) / self.semi_axes
        return np.einsum("...i,...i->...", local, local) <= 1.0

    def to_dict(self) -> dict[str, np.ndarray]:
        """``{"center", "rotation", "semi_axes"}`` as plain (writable) numpy arrays."""
        return {"center": self.center.copy(), "rotation": self.rotation.copy(), "semi_axes": self.semi_axes.copy()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Ellipsoid:
        """Inverse of :meth:`to_dict`.

        Example:
            >>> e = Ellipsoid.sphere([1.0, 2.0, 3.0], 0.1)
            >>> Ellipsoid.from_dict(e.to_dict()).center
            array([1., 2., 3.])
        """
        missing = [key for key in ("center", "rotation", "semi_axes") if key not in data]
        if missing:
            raise ValueError(f"data must hold center, rotation and semi_axes; missing {missing} in keys {sorted(data)}")
        return cls(center=data["center"], rotation=data["rotation"], semi_axes=data["semi_axes"])


def _is_rotation(r: list[float]) -> bool:
    """Whether the row-major 3×3 ``r`` has |RᵀR − I| ≤ ROTATION_TOLERANCE entrywise and det ≥ 0 (plain floats)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    columns = ((r00, r10, r20), (r01, r11, r21), (r02, r12, r22))
    for i in range(3):
        a = columns[i]
        for j in range(i, 3):
            b = columns[j]
            if abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] - (1.0 if i == j else 0.0)) > ROTATION_TOLERANCE:
                return False
    return r00 * (r11 * r22 - r12 * r21) - r01 * (r10 * r22 - r12 * r20) + r02 * (r10 * r21 - r11 * r20) >= 0.0


def contact_function(first: Ellipsoid, second: Ellipsoid) -> float:
    """Perram–Wertheim contact function: < 1 overlap, = 1 touching, > 1 disjoint.

    F = max over λ ∈ [0, 1] of λ(1 − λ)·rᵀ[(1 − λ)A₁⁻¹ + λA₂⁻¹]⁻¹r, r = c₂ − c₁ (F is concave
    in λ, so a bounded scalar search finds the maximum). Independent of the barrier function:
    the CBF tests use it as ground truth. Its square root scales like a distance ratio: both
    ellipsoids grown by the factor √F would just touch.

    Example:
        >>> a, b = Ellipsoid.sphere([0.0, 0.0, 0.0], 1.0), Ellipsoid.sphere([3.0, 0.0, 0.0], 1.0)
        >>> round(contact_function(a, b), 9)  # grow both radii by 1.5 to touch
        2.25
    """
    r = second.center - first.center
    first_inv, second_inv = first.radius_matrix @ first.radius_matrix, second.radius_matrix @ second.radius_matrix

    def negative_f(lam: float) -> float:
        return -lam * (1.0 - lam) * float(r @ np.linalg.solve((1.0 - lam) * first_inv + lam * second_inv, r))

    result = minimize_scalar(negative_f, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-12})
    return -float(result.fun)
