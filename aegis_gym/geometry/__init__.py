"""Geometry, no simulator (numpy and a few numba kernels): ellipsoids, minimum-volume enclosing ellipsoids, rotations."""

from __future__ import annotations

from aegis_gym.geometry.ellipsoid import Ellipsoid, contact_function
from aegis_gym.geometry.mvee import fit_mvee, fit_mvee_pieces
from aegis_gym.geometry.rotations import axis_angle_to_matrix, matrix_to_quat, quat_to_axis_angle, quat_to_matrix, skew

__all__ = [
    "Ellipsoid",
    "axis_angle_to_matrix",
    "contact_function",
    "fit_mvee",
    "fit_mvee_pieces",
    "matrix_to_quat",
    "quat_to_axis_angle",
    "quat_to_matrix",
    "skew",
]
