"""Ellipsoid, rotation helpers and the Perram–Wertheim contact function."""

from __future__ import annotations

import numpy as np
import pytest

from aegis_gym.geometry import (
    Ellipsoid,
    axis_angle_to_matrix,
    contact_function,
    matrix_to_quat,
    quat_to_axis_angle,
    quat_to_matrix,
    skew,
)

RNG = np.random.default_rng(20240611)


def random_unit_quats(count: int) -> np.ndarray:
    quats = RNG.normal(size=(count, 4))
    return quats / np.linalg.norm(quats, axis=1, keepdims=True)


def axis_angle_quat(rotvec: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(rotvec)
    return np.concatenate([np.sin(angle / 2) * rotvec / angle, [np.cos(angle / 2)]])


# --- rotations ---------------------------------------------------------------------------------


def test_quat_to_matrix_known_rotations() -> None:
    half = np.sqrt(0.5)
    np.testing.assert_allclose(quat_to_matrix([0, 0, half, half]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(quat_to_matrix([1.0, 0, 0, 0]), np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    np.testing.assert_allclose(quat_to_matrix([0, 0, 0, 2.0]), np.eye(3))  # normalised first


def test_quat_to_matrix_is_a_rotation_and_batches() -> None:
    quats = random_unit_quats(50)
    matrices = quat_to_matrix(quats.reshape(5, 10, 4))
    assert matrices.shape == (5, 10, 3, 3)
    flat = matrices.reshape(-1, 3, 3)
    np.testing.assert_allclose(flat @ flat.transpose(0, 2, 1), np.broadcast_to(np.eye(3), flat.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(flat), 1.0, atol=1e-12)
    np.testing.assert_allclose(flat[7], quat_to_matrix(quats[7]))


def test_quat_and_axis_angle_agree_with_rodrigues() -> None:
    for rotvec in RNG.normal(size=(20, 3)):
        quat = axis_angle_quat(rotvec)
        np.testing.assert_allclose(quat_to_matrix(quat), axis_angle_to_matrix(rotvec), atol=1e-12)
        if np.linalg.norm(rotvec) < np.pi:
            np.testing.assert_allclose(quat_to_axis_angle(quat), rotvec, atol=1e-12)


def test_matrix_to_quat_round_trip_with_positive_w() -> None:
    quats = random_unit_quats(200)
    quats[:3] = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]]  # 180° turns: w = 0 pivots
    recovered = matrix_to_quat(quat_to_matrix(quats))
    canonical = quats * np.where(quats[:, 3:] < 0, -1.0, 1.0)
    np.testing.assert_allclose(np.abs(np.sum(recovered * canonical, axis=1)), 1.0, atol=1e-12)
    assert np.all(recovered[:, 3] >= 0.0)
    np.testing.assert_allclose(quat_to_matrix(recovered), quat_to_matrix(quats), atol=1e-12)


def test_quat_to_axis_angle_follows_robosuite_convention() -> None:
    np.testing.assert_array_equal(quat_to_axis_angle([0.0, 0.0, 0.0, 1.0]), np.zeros(3))
    # w < 0 is not canonicalised: the same rotation as w > 0 but with angle 2π − θ.
    theta = 0.5
    negative = -axis_angle_quat(np.array([0.0, 0.0, theta]))
    np.testing.assert_allclose(quat_to_axis_angle(negative), [0.0, 0.0, -(2 * np.pi - theta)], atol=1e-12)
    np.testing.assert_allclose(quat_to_axis_angle([0.0, 0.0, 0.0, 1.0 + 1e-12]), np.zeros(3))  # w clipped


def test_quat_to_axis_angle_matches_robosuite() -> None:
    transform_utils = pytest.importorskip("robosuite.utils.transform_utils")
    for quat in random_unit_quats(30):
        np.testing.assert_allclose(quat_to_axis_angle(quat), transform_utils.quat2axisangle(quat.copy()), atol=1e-12)


def test_skew_is_the_cross_product() -> None:
    v, w = RNG.normal(size=3), RNG.normal(size=3)
    np.testing.assert_allclose(skew(v) @ w, np.cross(v, w))
    np.testing.assert_allclose(skew(v), -skew(v).T)


def test_axis_angle_small_angles_are_accurate() -> None:
    rotvec = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(axis_angle_to_matrix(rotvec), np.eye(3) + skew(rotvec), atol=1e-17)


@pytest.mark.parametrize(
    ("function", "value", "match"),
    [
        (quat_to_matrix, [0.0, 0.0, 1.0], r"quat must have shape \(\.\.\., 4\); got shape \(3,\)"),
        (quat_to_matrix, [0.0, np.nan, 0.0, 1.0], r"quat must be finite; got \[0.0, nan, 0.0, 1.0\]"),
        (quat_to_matrix, [0.0, 0.0, 0.0, 0.0], "quat must be non-zero"),
        (quat_to_axis_angle, [0.0, 0.0, 1.0], r"quat must have shape \(\.\.\., 4\)"),
        (skew, [1.0, 2.0], r"v must have shape \(\.\.\., 3\); got shape \(2,\)"),
        (axis_angle_to_matrix, [np.inf, 0.0, 0.0], "rotvec must be finite"),
        (matrix_to_quat, np.eye(4), r"rotation must have shape \(\.\.\., 3, 3\); got shape \(4, 4\)"),
        (matrix_to_quat, np.full((3, 3), np.nan), "rotation must be finite"),
    ],
)
def test_rotation_helpers_reject_bad_input(function, value, match) -> None:
    with pytest.raises(ValueError, match=match):
        function(value)


# --- ellipsoid ---------------------------------------------------------------------------------


def random_ellipsoid(center_scale: float = 1.0) -> Ellipsoid:
    return Ellipsoid(
        center=RNG.normal(size=3) * center_scale,
        rotation=axis_angle_to_matrix(RNG.normal(size=3)),
        semi_axes=RNG.uniform(0.05, 0.5, size=3),
    )


def test_contains_surface_inside_and_outside() -> None:
    ellipsoid = random_ellipsoid()
    directions = RNG.normal(size=(500, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    surface = ellipsoid.center + (directions * ellipsoid.semi_axes) @ ellipsoid.rotation.T
    assert ellipsoid.contains(ellipsoid.center + 0.999 * (surface - ellipsoid.center)).all()
    assert not ellipsoid.contains(ellipsoid.center + 1.001 * (surface - ellipsoid.center)).any()
    assert ellipsoid.contains(ellipsoid.center).shape == ()
    # The shape matrix puts the surface at exactly 1, and Q̄ is A^(-1/2).
    offsets = surface - ellipsoid.center
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", offsets, ellipsoid.shape_matrix, offsets), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.inv(ellipsoid.radius_matrix @ ellipsoid.radius_matrix), ellipsoid.shape_matrix,
                               rtol=1e-9, atol=1e-9)


def test_volume_and_axis_aligned_known_answer() -> None:
    e = Ellipsoid(center=[1.0, 2.0, 3.0], rotation=np.eye(3), semi_axes=[1.0, 2.0, 3.0])
    assert e.volume == pytest.approx(4.0 / 3.0 * np.pi * 6.0)
    assert e.contains(np.array([[1.0, 2.0, 5.999], [1.0, 4.001, 3.0]])).tolist() == [True, False]


def test_attached_end_effector_ellipsoid() -> None:
    quat = axis_angle_quat(np.array([0.3, -0.2, 0.9]))
    position = np.array([0.1, -0.2, 1.1])
    offset = np.array([0.0, 0.0, -0.08])
    ee = Ellipsoid.attached(position, quat, (0.06, 0.12, 0.11), offset)
    rotation = quat_to_matrix(quat)
    np.testing.assert_allclose(ee.center, position + rotation @ offset)
    np.testing.assert_allclose(ee.rotation, rotation)
    # The gripper's own frame: a point 0.19 m down the EE z axis is on the surface (0.08 + 0.11).
    np.testing.assert_allclose(
        np.einsum("i,ij,j", position + rotation @ [0, 0, -0.19] - ee.center, ee.shape_matrix,
                  position + rotation @ [0, 0, -0.19] - ee.center), 1.0)


def test_to_dict_round_trip_and_immutability() -> None:
    e = random_ellipsoid()
    data = e.to_dict()
    assert set(data) == {"center", "rotation", "semi_axes"}
    assert all(type(value) is np.ndarray and value.flags.writeable for value in data.values())
    again = Ellipsoid.from_dict(data)
    for key in data:
        np.testing.assert_array_equal(getattr(again, key), getattr(e, key))
    data["center"][0] += 1.0
    assert again.center[0] != data["center"][0]  # copies, not views
    with pytest.raises(ValueError, match="read-only"):
        e.center[0] = 5.0
    with pytest.raises(AttributeError):
        e.center = np.zeros(3)  # type: ignore[misc]


def test_sphere_helper() -> None:
    s = Ellipsoid.sphere([0.0, 0.0, 1.0], 0.25)
    np.testing.assert_array_equal(s.semi_axes, [0.25, 0.25, 0.25])
    np.testing.assert_array_equal(s.rotation, np.eye(3))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"center": [0.0, 0.0]}, r"center must have shape \(3,\); got shape \(2,\)"),
        ({"center": [0.0, np.nan, 0.0]}, r"center must be finite; got \[0.0, nan, 0.0\]"),
        ({"semi_axes": [0.1, 0.0, 0.1]}, r"semi_axes must be > 0; got \[0.1, 0.0, 0.1\]"),
        ({"semi_axes": [0.1, -0.2, 0.1]}, "semi_axes must be > 0"),
        ({"semi_axes": [0.1, np.inf, 0.1]}, "semi_axes must be finite"),
        ({"rotation": np.eye(3) * 1.01}, r"rotation must be orthonormal with determinant \+1 \(max \|RᵀR − I\| = 0.0201"),
        ({"rotation": np.diag([1.0, 1.0, -1.0])}, r"rotation must be orthonormal .*det = -1"),
        ({"rotation": np.eye(2)}, r"rotation must have shape \(3, 3\); got shape \(2, 2\)"),
        ({"rotation": "identity"}, "rotation must be a numeric array of shape"),
    ],
)
def test_ellipsoid_rejects_bad_input(kwargs, match) -> None:
    arguments = {"center": np.zeros(3), "rotation": np.eye(3), "semi_axes": np.ones(3)} | kwargs
    with pytest.raises(ValueError, match=match):
        Ellipsoid(**arguments)


def test_attached_and_from_dict_reject_bad_input() -> None:
    with pytest.raises(ValueError, match=r"quat_xyzw must have shape \(4,\); got shape \(3,\)"):
        Ellipsoid.attached(np.zeros(3), np.zeros(3), np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"offset must be finite"):
        Ellipsoid.attached(np.zeros(3), [0, 0, 0, 1.0], np.ones(3), [np.nan, 0, 0])
    with pytest.raises(ValueError, match=r"missing \['rotation'\] in keys \['center', 'semi_axes'\]"):
        Ellipsoid.from_dict({"center": np.zeros(3), "semi_axes": np.ones(3)})
    with pytest.raises(ValueError, match=r"points must have shape \(3,\) or \(n, 3\); got shape \(4, 2\)"):
        Ellipsoid.sphere(np.zeros(3), 1.0).contains(np.zeros((4, 2)))


# --- Perram–Wertheim ----------------------------------------------------------------------------


def test_contact_function_spheres_closed_form() -> None:
    for _ in range(20):
        r1, r2 = RNG.uniform(0.05, 0.5, size=2)
        c1, c2 = RNG.normal(size=3), RNG.normal(size=3)
        expected = (np.linalg.norm(c2 - c1) / (r1 + r2)) ** 2
        assert contact_function(Ellipsoid.sphere(c1, r1), Ellipsoid.sphere(c2, r2)) == pytest.approx(expected, rel=1e-9)


def test_contact_function_touching_ellipsoids_is_one() -> None:
    # Two axis-aligned ellipsoids touching at one point along x: F = 1; nudged apart: F > 1.
    a = Ellipsoid(center=[0.0, 0.0, 0.0], rotation=np.eye(3), semi_axes=[0.3, 0.1, 0.2])
    touching = Ellipsoid(center=[0.5, 0.0, 0.0], rotation=np.eye(3), semi_axes=[0.2, 0.4, 0.1])
    apart = Ellipsoid(center=[0.51, 0.0, 0.0], rotation=np.eye(3), semi_axes=[0.2, 0.4, 0.1])
    overlapping = Ellipsoid(center=[0.49, 0.0, 0.0], rotation=np.eye(3), semi_axes=[0.2, 0.4, 0.1])
    assert contact_function(a, touching) == pytest.approx(1.0, abs=1e-9)
    assert contact_function(a, apart) > 1.0
    assert contact_function(a, overlapping) < 1.0
