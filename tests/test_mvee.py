"""Minimum-volume enclosing ellipsoid: containment, optimality against cvxpy, degenerate clouds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from aegis_gym.geometry import Ellipsoid, axis_angle_to_matrix, fit_mvee, fit_mvee_pieces
from aegis_gym.geometry.mvee import CONTAINMENT_MARGIN, _solve_spd, mvee_reference

RNG = np.random.default_rng(7)


def max_form(ellipsoid: Ellipsoid, points: np.ndarray) -> float:
    local = ((points - ellipsoid.center) @ ellipsoid.rotation) / ellipsoid.semi_axes
    return float(np.einsum("ij,ij->i", local, local).max())


def clouds() -> dict[str, np.ndarray]:
    rotation = axis_angle_to_matrix(RNG.normal(size=3))
    box_surface = RNG.uniform(-1, 1, size=(200, 3))
    face = RNG.integers(0, 3, size=200)
    box_surface[np.arange(200), face] = np.sign(box_surface[np.arange(200), face])
    return {
        "gaussian": RNG.normal(size=(200, 3)) * [0.1, 0.05, 0.02] @ rotation.T + [0.5, -0.1, 1.0],
        "uniform_box": RNG.uniform(-1, 1, size=(200, 3)) * [0.04, 0.03, 0.1] @ rotation.T,
        "box_surface": (box_surface * [0.05, 0.02, 0.08] + RNG.normal(scale=1e-3, size=(200, 3))) @ rotation.T,
        "heavy_tailed": RNG.standard_t(3, size=(200, 3)) * 0.05,
    }


@pytest.mark.parametrize("name", ["gaussian", "uniform_box", "box_surface", "heavy_tailed"])
def test_encloses_every_point_and_is_tight(name: str) -> None:
    points = clouds()[name]
    ellipsoid = fit_mvee(points)
    assert ellipsoid.contains(points).all()
    # Exact final rescale: the farthest point sits on the surface up to the safety factor.
    assert max_form(ellipsoid, points) == pytest.approx(1.0 / (1.0 + CONTAINMENT_MARGIN) ** 2, abs=1e-12)


@pytest.mark.parametrize("name", ["gaussian", "uniform_box", "box_surface", "heavy_tailed"])
def test_volume_matches_cvxpy_log_det_reference(name: str) -> None:
    points = clouds()[name]
    ellipsoid, reference = fit_mvee(points), mvee_reference(points)
    assert ellipsoid.volume == pytest.approx(reference.volume, rel=1e-2)
    assert ellipsoid.volume / reference.volume == pytest.approx(1.0, abs=1e-4)  # in fact much closer
    np.testing.assert_allclose(ellipsoid.center, reference.center, atol=1e-3 * np.ptp(points, axis=0).max())


def test_cube_corners_give_the_circumscribed_sphere() -> None:
    corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T.astype(float)
    ellipsoid = fit_mvee(corners * 0.2)
    np.testing.assert_allclose(ellipsoid.semi_axes, np.sqrt(3) / 2 * 0.2, rtol=1e-6)
    np.testing.assert_allclose(ellipsoid.center, [0.1, 0.1, 0.1], atol=1e-9)


def test_affine_equivariance() -> None:
    points = clouds()["gaussian"]
    transform = axis_angle_to_matrix(RNG.normal(size=3)) @ np.diag([2.0, 0.5, 1.5])
    shift = np.array([0.3, -2.0, 1.0])
    original, moved = fit_mvee(points), fit_mvee(points @ transform.T + shift)
    np.testing.assert_allclose(moved.center, transform @ original.center + shift, atol=1e-7)
    assert moved.volume == pytest.approx(original.volume * abs(np.linalg.det(transform)), rel=1e-6)


def test_single_and_repeated_point_give_the_minimum_sphere() -> None:
    for points in (np.array([[0.1, 0.2, 0.3]]), np.tile([0.1, 0.2, 0.3], (25, 1))):
        ellipsoid = fit_mvee(points, min_semi_axis=0.02)
        np.testing.assert_allclose(ellipsoid.semi_axes, 0.02 * (1 + CONTAINMENT_MARGIN))
        np.testing.assert_allclose(ellipsoid.center, [0.1, 0.2, 0.3])


def test_two_points_and_collinear_clouds_are_segments() -> None:
    ellipsoid = fit_mvee(np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0]]), min_semi_axis=0.01)
    np.testing.assert_allclose(np.sort(ellipsoid.semi_axes), [0.01, 0.01, 0.2], rtol=1e-8)
    np.testing.assert_allclose(ellipsoid.center, [0.2, 0.0, 0.0], atol=1e-12)
    line = np.outer(RNG.uniform(-1.0, 2.0, size=60), [1.0, 2.0, 2.0]) + [1.0, 0.0, 0.0]
    ellipsoid = fit_mvee(line, min_semi_axis=0.01)
    assert ellipsoid.contains(line).all()
    extent = np.ptp(line @ [1 / 3, 2 / 3, 2 / 3])
    np.testing.assert_allclose(np.sort(ellipsoid.semi_axes), [0.01, 0.01, extent / 2], rtol=1e-8)


def test_coplanar_clouds_fit_an_ellipse_plus_minimum_thickness() -> None:
    # Three points: the Steiner circumellipse, area (4π/(3√3))·triangle area.
    triangle = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    ellipsoid = fit_mvee(triangle, min_semi_axis=0.01)
    in_plane = np.sort(ellipsoid.semi_axes)[1:]
    assert np.pi * np.prod(in_plane) == pytest.approx(4 * np.pi / (3 * np.sqrt(3)) * 0.5, rel=1e-6)
    assert np.sort(ellipsoid.semi_axes)[0] == pytest.approx(0.01)
    np.testing.assert_allclose(ellipsoid.center, [1 / 3, 1 / 3, 0.0], atol=1e-7)
    # Four corners of a square: the circumscribed circle.
    square = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    np.testing.assert_allclose(np.sort(fit_mvee(square, min_semi_axis=0.01).semi_axes), [0.01, 0.5**0.5, 0.5**0.5],
                               rtol=1e-6)
    # A tilted planar cloud: enclosed, flat axis along the plane's normal.
    rotation = axis_angle_to_matrix(RNG.normal(size=3))
    plane = np.c_[RNG.normal(size=(300, 2)) * [0.2, 0.1], np.zeros(300)] @ rotation.T
    ellipsoid = fit_mvee(plane, min_semi_axis=0.003)
    assert ellipsoid.contains(plane).all()
    flat = int(np.argmin(ellipsoid.semi_axes))
    assert ellipsoid.semi_axes[flat] == pytest.approx(0.003)
    assert abs(ellipsoid.rotation[:, flat] @ rotation[:, 2]) == pytest.approx(1.0, abs=1e-9)


def test_thin_clouds_get_the_minimum_semi_axis_and_stay_enclosed() -> None:
    for thickness in (1e-5, 1e-8):  # fitted in 3-D / treated as flat
        points = np.c_[RNG.normal(size=(200, 2)), thickness * RNG.normal(size=200)]
        ellipsoid = fit_mvee(points, min_semi_axis=0.004)
        assert ellipsoid.contains(points).all()
        assert ellipsoid.semi_axes.min() == pytest.approx(0.004, rel=1e-3)


def test_tiny_and_huge_scales() -> None:
    for scale in (1e-6, 1e4):
        points = RNG.normal(size=(100, 3)) * scale
        ellipsoid = fit_mvee(points, min_semi_axis=1e-9)
        assert ellipsoid.contains(points).all()
        assert max_form(ellipsoid, points) == pytest.approx(1.0, abs=1e-8)


def test_iteration_cap_still_encloses() -> None:
    points = clouds()["uniform_box"]
    capped = fit_mvee(points, max_iter=1)
    assert capped.contains(points).all()
    assert capped.volume >= fit_mvee(points).volume * (1 - 1e-9)


def test_larger_cloud_encloses_and_is_optimal() -> None:
    points = RNG.normal(size=(5000, 3)) * [0.08, 0.05, 0.12]
    ellipsoid = fit_mvee(points)
    assert ellipsoid.contains(points).all()
    # The MVEE of a cloud is the MVEE of its hull vertices: a small problem for the reference.
    hull_reference = mvee_reference(points[ConvexHull(points).vertices])
    assert ellipsoid.volume == pytest.approx(hull_reference.volume, rel=1e-4)


def test_spd_solver_falls_back_on_a_singular_matrix() -> None:
    singular = np.array([[1.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(_solve_spd(singular, np.array([[2.0], [2.0]])), [[1.0], [1.0]])


@pytest.mark.parametrize(
    ("points", "kwargs", "match"),
    [
        (np.zeros((0, 3)), {}, r"points must hold at least one point; got shape \(0, 3\)"),
        (np.zeros((5, 2)), {}, r"points must have shape \(n, 3\); got shape \(5, 2\)"),
        (np.zeros(3), {}, r"points must have shape \(n, 3\); got shape \(3,\)"),
        (np.array([[0.0, np.nan, 0.0]]), {}, r"points must be finite; got \[\[0.0, nan, 0.0\]\]"),
        (np.array([[0.0, 0.0, np.inf]]), {}, "points must be finite"),
        (np.zeros((4, 3)), {"min_semi_axis": 0.0}, "min_semi_axis must be a finite number > 0; got 0.0"),
        (np.zeros((4, 3)), {"tol": -1.0}, "tol must be a finite number > 0; got -1.0"),
        (np.zeros((4, 3)), {"max_iter": 0}, "max_iter must be >= 1; got 0"),
        ([["a", "b", "c"]], {}, "points must be a numeric array of shape"),
    ],
)
def test_bad_input_raises(points, kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        fit_mvee(points, **kwargs)


# ---------------------------------------------------------------- pieces
def hull_samples(points: np.ndarray, count: int = 4000) -> np.ndarray:
    """Random points of the convex hull of ``points`` (convex combinations of its vertices, and its surface)."""
    vertices = points[ConvexHull(points).vertices]
    weights = RNG.dirichlet(np.full(len(vertices), 0.3), size=count)
    pairs = RNG.integers(0, len(vertices), size=(count, 2))
    t = RNG.uniform(size=(count, 1))
    edges = vertices[pairs[:, 0]] * t + vertices[pairs[:, 1]] * (1 - t)  # chords between vertices
    return np.concatenate([weights @ vertices, edges, vertices])


@pytest.mark.parametrize("name", ["uniform_box", "box_surface", "gaussian"])
@pytest.mark.parametrize("pieces", [2, 3])
def test_pieces_cover_the_whole_convex_hull(name: str, pieces: int) -> None:
    cloud = clouds()[name]
    parts = fit_mvee_pieces(cloud, pieces)
    assert len(parts) == pieces
    samples = hull_samples(cloud)
    inside = np.zeros(len(samples), dtype=bool)
    for part in parts:
        inside |= part.contains(samples)
    assert inside.all(), f"{(~inside).sum()} hull points outside every piece"


def test_pieces_overshoot_a_cylinder_less_than_one_ellipsoid() -> None:
    # a mug-like cylinder, radius 4.7 cm, half-height 6.6 cm: one MVEE reaches ~√3 of the half-height above its centre
    angle = RNG.uniform(0, 2 * np.pi, 600)
    height = RNG.uniform(-0.066, 0.066, 600)
    cylinder = np.c_[0.047 * np.cos(angle), 0.047 * np.sin(angle), height]
    cylinder = np.concatenate([cylinder, [[0, 0, 0.066], [0, 0, -0.066]]])

    def top(ellipsoid: Ellipsoid) -> float:  # highest point of the ellipsoid
        return float(ellipsoid.center[2] + np.linalg.norm(ellipsoid.rotation[2] * ellipsoid.semi_axes))

    whole, = fit_mvee_pieces(cylinder, 1)
    np.testing.assert_allclose(whole.semi_axes, fit_mvee(cylinder).semi_axes)
    two = fit_mvee_pieces(cylinder, 2)
    assert top(whole) > 0.10
    assert max(top(part) for part in two) < top(whole) - 0.015


def test_pieces_of_flat_or_tiny_clouds_fall_back_to_one_ellipsoid() -> None:
    flat = np.c_[RNG.uniform(-1, 1, (50, 2)) * 0.05, np.zeros(50)]
    assert len(fit_mvee_pieces(flat, 3)) == 1
    assert len(fit_mvee_pieces(np.zeros((2, 3)), 2)) == 1


@pytest.mark.parametrize("pieces", [0, -1, 1.5, True])
def test_pieces_must_be_a_positive_integer(pieces) -> None:
    with pytest.raises(ValueError, match="pieces must be an integer >= 1"):
        fit_mvee_pieces(clouds()["gaussian"], pieces)
