"""Barrier h and gradients, the EllipsoidCBF filter, and the closed-loop safety property."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from aegis_gym.cbf import EllipsoidCBF, FilterReport, barrier, separation_distance
from aegis_gym.cbf.reference import ReferencePair, reference_qp
from aegis_gym.geometry import Ellipsoid, axis_angle_to_matrix, contact_function, matrix_to_quat, skew

RNG = np.random.default_rng(11)
GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])


def random_ellipsoid(center: np.ndarray, low: float = 0.03, high: float = 0.2) -> Ellipsoid:
    return Ellipsoid(center=center, rotation=axis_angle_to_matrix(RNG.normal(size=3)),
                     semi_axes=RNG.uniform(low, high, size=3))


def random_unit(size: int = 3) -> np.ndarray:
    v = RNG.normal(size=size)
    return v / np.linalg.norm(v)


def numerical_min_distance(first: Ellipsoid, second: Ellipsoid) -> float:
    """min ‖x − y‖ over x ∈ E₁, y ∈ E₂ by SLSQP on w = (x, y) (no barrier involved)."""
    def objective(w: np.ndarray) -> tuple[float, np.ndarray]:
        gap = w[:3] - w[3:]
        return float(gap @ gap), np.concatenate([2 * gap, -2 * gap])

    def inside_first(w: np.ndarray) -> float:
        return 1.0 - (w[:3] - first.center) @ first.shape_matrix @ (w[:3] - first.center)

    def inside_second(w: np.ndarray) -> float:
        return 1.0 - (w[3:] - second.center) @ second.shape_matrix @ (w[3:] - second.center)

    result = minimize(objective, np.concatenate([first.center, second.center]), jac=True, method="SLSQP",
                      constraints=[{"type": "ineq", "fun": inside_first}, {"type": "ineq", "fun": inside_second}],
                      options={"ftol": 1e-16, "maxiter": 500})
    return float(np.sqrt(result.fun))


def disjoint_pair() -> tuple[Ellipsoid, Ellipsoid]:
    while True:
        first = random_ellipsoid(RNG.normal(size=3) * 0.05)
        second = random_ellipsoid(first.center + random_unit() * RNG.uniform(0.2, 0.6))
        if contact_function(first, second) > 1.05:
            return first, second


# --- barrier value -------------------------------------------------------------------------------


def test_h_for_spheres_is_the_closed_form_support_distance() -> None:
    for _ in range(20):
        r_i, r_j = RNG.uniform(0.02, 0.3, size=2)
        p_i, p_j = RNG.normal(size=3), RNG.normal(size=3)
        ee, obstacle = Ellipsoid.sphere(p_i, r_i), Ellipsoid.sphere(p_j, r_j)
        z = random_unit()
        assert barrier(ee, obstacle, z).h == pytest.approx((p_j - p_i) @ z - r_i - r_j, abs=1e-12)
        centre_direction = (p_j - p_i) / np.linalg.norm(p_j - p_i)
        distance = np.linalg.norm(p_j - p_i) - r_i - r_j
        assert barrier(ee, obstacle, centre_direction).h == pytest.approx(distance, abs=1e-12)
        assert separation_distance(ee, obstacle) == pytest.approx(distance, abs=1e-9)


def test_max_h_equals_numerical_min_distance_for_ellipsoids() -> None:
    for _ in range(15):
        ee, obstacle = disjoint_pair()
        truth = numerical_min_distance(ee, obstacle)
        assert separation_distance(ee, obstacle) == pytest.approx(truth, abs=1e-6)
        for z in RNG.normal(size=(20, 3)):  # every z gives a lower bound
            assert barrier(ee, obstacle, z / np.linalg.norm(z)).h <= truth + 1e-9


def test_separation_distance_is_negative_exactly_when_overlapping() -> None:
    for _ in range(30):
        ee = random_ellipsoid(np.zeros(3))
        obstacle = random_ellipsoid(random_unit() * RNG.uniform(0.0, 0.4))
        overlapping = contact_function(ee, obstacle) < 1.0
        assert (separation_distance(ee, obstacle) < 0.0) == overlapping


# --- gradients -------------------------------------------------------------------------------


def moved(ellipsoid: Ellipsoid, *, shift=np.zeros(3), turn=np.zeros(3), pivot=None) -> Ellipsoid:
    """Translate by ``shift``; rotate by exp([turn]×) in the world frame about ``pivot`` (default: centre)."""
    pivot = ellipsoid.center if pivot is None else pivot
    rotation = axis_angle_to_matrix(turn)
    return Ellipsoid(center=pivot + rotation @ (ellipsoid.center - pivot) + shift,
                     rotation=rotation @ ellipsoid.rotation, semi_axes=ellipsoid.semi_axes)


@pytest.mark.parametrize("with_pivot", [False, True])
def test_gradients_match_central_finite_differences(with_pivot: bool) -> None:
    eps = 1e-6
    for _ in range(20):
        ee, obstacle = disjoint_pair()
        z = random_unit()
        pivot = ee.center + RNG.normal(size=3) * 0.1 if with_pivot else None
        value = barrier(ee, obstacle, z, pivot=pivot)
        basis = np.eye(3)
        dh_dp = [(barrier(moved(ee, shift=eps * e), obstacle, z).h
                  - barrier(moved(ee, shift=-eps * e), obstacle, z).h) / (2 * eps) for e in basis]
        dh_dtheta = [(barrier(moved(ee, turn=eps * e, pivot=pivot), obstacle, z).h
                      - barrier(moved(ee, turn=-eps * e, pivot=pivot), obstacle, z).h) / (2 * eps) for e in basis]
        dh_dz = [(barrier(ee, obstacle, z + eps * e).h - barrier(ee, obstacle, z - eps * e).h) / (2 * eps)
                 for e in basis]
        np.testing.assert_allclose(value.dh_dp, dh_dp, atol=1e-7)
        np.testing.assert_allclose(value.dh_dtheta, dh_dtheta, atol=1e-7)
        np.testing.assert_allclose(value.dh_dz, dh_dz, atol=1e-7)
        # On the sphere: along a tangent v, d/dε h(normalise(z + εv)) = μ·v.
        tangent = np.cross(z, random_unit())
        on_sphere = [barrier(ee, obstacle, (z + s * eps * tangent) / np.linalg.norm(z + s * eps * tangent)).h
                     for s in (1.0, -1.0)]
        assert (on_sphere[0] - on_sphere[1]) / (2 * eps) == pytest.approx(value.dh_dz @ tangent, abs=1e-7)


def test_gradients_equal_design_formulas_literally() -> None:
    """The paper's η, μ, ζ (docs/design.md, "The barrier"), evaluated as written with explicit matrices."""
    for _ in range(10):
        ee, obstacle = disjoint_pair()
        z = random_unit()
        q_inv = np.linalg.inv(ee.radius_matrix)
        q_j2 = obstacle.radius_matrix @ obstacle.radius_matrix
        e = obstacle.center - ee.center
        a = q_inv @ z
        d, t = np.linalg.norm(a), np.linalg.norm(obstacle.radius_matrix @ a)
        sigma, rho = t * d, 1 - e @ a + t
        h = (e @ a - t - 1) / d
        eta = -(1 / d) * z @ q_inv
        mu = (rho / d**3) * z @ q_inv @ q_inv + (1 / d) * e @ q_inv - (1 / sigma) * z @ q_inv @ q_j2 @ q_inv
        zeta = ((rho / d**3) * z @ q_inv @ q_inv @ skew(z)
                + (1 / sigma) * (z @ q_inv @ q_j2) @ (skew(a) - q_inv @ skew(z))
                + (1 / d) * (e @ q_inv @ skew(z) + z @ q_inv @ skew(e)))
        value = barrier(ee, obstacle, z)
        assert value.h == pytest.approx(h, abs=1e-12)
        np.testing.assert_allclose(value.dh_dp, eta, atol=1e-10)
        np.testing.assert_allclose(value.dh_dz, mu, atol=1e-10)
        np.testing.assert_allclose(value.dh_dtheta, zeta, atol=1e-10)


def test_barrier_rejects_bad_z() -> None:
    a, b = Ellipsoid.sphere(np.zeros(3), 0.1), Ellipsoid.sphere(np.ones(3), 0.1)
    with pytest.raises(ValueError, match=r"z must be non-zero; got \[0, 0, 0\]"):
        barrier(a, b, np.zeros(3))
    with pytest.raises(ValueError, match=r"z must have shape \(3,\); got shape \(2,\)"):
        barrier(a, b, np.ones(2))
    with pytest.raises(ValueError, match=r"pivot must be finite"):
        barrier(a, b, np.ones(3), pivot=[np.nan, 0, 0])


# --- filter: one step ------------------------------------------------------------------------


def random_pose() -> tuple[np.ndarray, np.ndarray]:
    rotation = axis_angle_to_matrix(RNG.normal(size=3) * 0.6) @ GRIPPER_DOWN
    return RNG.normal(size=3) * 0.05 + [0.0, 0.0, 1.0], matrix_to_quat(rotation)


def nearby_obstacle(cbf: EllipsoidCBF, ee_pos: np.ndarray, ee_quat: np.ndarray, gap: tuple[float, float]) -> Ellipsoid:
    """An obstacle whose true distance to the EE ellipsoid lies in ``gap``."""
    ee = cbf.ee_ellipsoid(ee_pos, ee_quat)
    while True:
        obstacle = random_ellipsoid(ee.center + random_unit() * RNG.uniform(0.1, 0.35), 0.03, 0.1)
        if gap[0] < separation_distance(ee, obstacle) < gap[1]:
            return obstacle


def toward(ee_pos: np.ndarray, obstacle: Ellipsoid, speed: float = 1.0) -> np.ndarray:
    direction = obstacle.center - ee_pos
    return np.concatenate([speed * direction / np.linalg.norm(direction), RNG.uniform(-0.05, 0.05, 3), [0.7]])  # ±0.5 rad/s


def step_values(cbf: EllipsoidCBF, ee_pos, ee_quat, obstacles) -> tuple[list, list]:
    """Barrier values the filter should be using, computed through the public API."""
    ee = cbf.ee_ellipsoid(ee_pos, ee_quat)
    zs = list(cbf.virtual_states[0])  # the gripper's row of the (protected, obstacle) pairs
    return [barrier(ee, obstacle, z, pivot=ee_pos) for obstacle, z in zip(obstacles, zs)], zs


def design_action(action, cbf: EllipsoidCBF, ee_pos, ee_quat, values, zs) -> np.ndarray:
    """The reference QP's applied action (cvxpy + Clarabel, the paper's coordinates) for the gripper rows."""
    return reference_qp(action, cbf.ee_ellipsoid(ee_pos, ee_quat).rotation,
                        [ReferencePair(value, z) for value, z in zip(values, zs)],
                        mode=cbf.mode, rotation=cbf.rotation, gain=cbf.gain, rotation_rate=cbf.rotation_rate).action


def z_rate(before: np.ndarray, after: np.ndarray, dt: float) -> np.ndarray:
    """ż with normalise(z + dt·ż) = after and ż ⟂ z."""
    return (after / (after @ before) - before) / dt


def test_no_obstacles_returns_the_action_unchanged() -> None:
    cbf = EllipsoidCBF()
    action = np.array([0.3, -0.2, 0.1, 0.05, 0.0, -0.1, 1.0])
    safe, report = cbf.filter(action, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), [])
    np.testing.assert_array_equal(safe, action)
    assert safe is not action
    assert isinstance(report, FilterReport)
    assert report.h.shape == (0,) and report.h_min == np.inf
    assert (report.intervened, report.feasible, report.correction_norm) == (False, True, 0.0)
    assert report.solve_us > 0.0


@pytest.mark.parametrize("mode", ["full", "translational"])
def test_inactive_constraint_passes_the_nominal_action(mode: str) -> None:
    cbf = EllipsoidCBF(mode=mode)
    ee_pos, ee_quat = random_pose()
    obstacle = nearby_obstacle(cbf, ee_pos, ee_quat, (0.1, 0.3))
    action = -toward(ee_pos, obstacle)  # moving away
    safe, report = cbf.filter(action, ee_pos, ee_quat, [obstacle])
    np.testing.assert_array_equal(safe, action)
    assert not report.intervened and report.feasible and report.correction_norm == 0.0
    assert report.h[0] > 0.0 and report.h_min == report.h[0]


@pytest.mark.parametrize("mode", ["full", "translational"])
@pytest.mark.parametrize("gain", [0.2, 0.35])
def test_closed_form_matches_a_general_qp_solver_and_satisfies_the_row(mode: str, gain: float) -> None:
    intervened = 0
    for _ in range(12):
        cbf = EllipsoidCBF(mode=mode, gain=gain)
        ee_pos, ee_quat = random_pose()
        obstacle = nearby_obstacle(cbf, ee_pos, ee_quat, (0.0, 0.05))
        action = toward(ee_pos, obstacle)
        cbf.filter(np.zeros(7), ee_pos, ee_quat, [obstacle])  # sets z, not yet on its optimum
        values, zs = step_values(cbf, ee_pos, ee_quat, [obstacle])
        safe, report = cbf.filter(action, ee_pos, ee_quat, [obstacle])
        expected = design_action(action, cbf, ee_pos, ee_quat, values, zs)
        np.testing.assert_allclose(safe, expected, atol=2e-6)
        assert report.h[0] == pytest.approx(values[0].h, abs=1e-12)
        intervened += report.intervened
        # The row holds on the output (active: with equality), including the z motion; in
        # translational mode the applied rotation (the nominal's, kept) is part of it.
        z_dot = z_rate(zs[0], cbf.virtual_states[0, 0], cbf.dt)
        row = (values[0].dh_dp @ safe[:3] + cbf.rotation_rate * values[0].dh_dtheta @ safe[3:6]
               + values[0].dh_dz @ z_dot)
        residual = row + cbf.alpha * values[0].h
        assert residual >= -1e-9
        if report.intervened:
            assert residual == pytest.approx(0.0, abs=1e-9)
            assert report.correction_norm == pytest.approx(np.linalg.norm(safe - action))
            assert safe[6] == action[6]
    assert intervened >= 10  # the configurations do exercise the projection


@pytest.mark.parametrize("mode", ["full", "translational"])
def test_several_obstacles_match_a_general_qp_solver(mode: str) -> None:
    for count in (2, 3, 4):
        cbf = EllipsoidCBF(mode=mode)
        ee_pos, ee_quat = random_pose()
        obstacles = [nearby_obstacle(cbf, ee_pos, ee_quat, (0.0, 0.08)) for _ in range(count)]
        action = toward(ee_pos, obstacles[0])
        cbf.filter(np.zeros(7), ee_pos, ee_quat, obstacles)
        values, zs = step_values(cbf, ee_pos, ee_quat, obstacles)
        safe, report = cbf.filter(action, ee_pos, ee_quat, obstacles)
        expected = design_action(action, cbf, ee_pos, ee_quat, values, zs)
        np.testing.assert_allclose(safe, expected, atol=1e-5)
        assert report.intervened and report.feasible and report.h.shape == (count,)
        assert report.h_min == pytest.approx(min(value.h for value in values))
        for value, z, z_after in zip(values, zs, cbf.virtual_states[0]):
            turn = cbf.rotation_rate * value.dh_dtheta
            row = value.dh_dp @ safe[:3] + turn @ safe[3:6] + value.dh_dz @ z_rate(z, z_after, cbf.dt)
            assert row + cbf.alpha * value.h >= -1e-7


def test_translational_zero_mode_always_zeroes_the_rotation() -> None:
    """rotation="zero" (the paper's authors' behaviour): no rotation reaches the controller, active or not."""
    cbf = EllipsoidCBF(mode="translational", rotation="zero")
    ee_pos, ee_quat = random_pose()
    obstacle = nearby_obstacle(cbf, ee_pos, ee_quat, (0.0, 0.02))
    pushing = toward(ee_pos, obstacle)
    safe, report = cbf.filter(pushing, ee_pos, ee_quat, [obstacle])
    assert report.intervened and report.rotation_scale == 0.0
    np.testing.assert_array_equal(safe[3:6], 0.0)
    leaving = -pushing
    leaving[6] = pushing[6]
    safe, report = cbf.filter(leaving, ee_pos, ee_quat, [obstacle])
    assert not report.intervened
    np.testing.assert_array_equal(safe, np.concatenate([leaving[:3], np.zeros(3), leaving[6:]]))


def test_translational_keep_mode_applies_the_nominal_rotation() -> None:
    cbf = EllipsoidCBF(mode="translational")
    assert cbf.rotation == "keep"
    ee_pos, ee_quat = random_pose()
    obstacle = nearby_obstacle(cbf, ee_pos, ee_quat, (0.0, 0.02))
    pushing = toward(ee_pos, obstacle)
    safe, report = cbf.filter(pushing, ee_pos, ee_quat, [obstacle])
    assert report.intervened and report.feasible and report.rotation_scale == 1.0
    np.testing.assert_array_equal(safe[3:6], pushing[3:6])
    leaving = -pushing
    leaving[6] = pushing[6]
    safe, report = cbf.filter(leaving, ee_pos, ee_quat, [obstacle])
    assert not report.intervened
    np.testing.assert_array_equal(safe, leaving)


def test_rotation_sent_to_the_controller_is_world_frame() -> None:
    """The rotation correction is along ∂h/∂θ for R ← exp([δ]×)R about the EE site (world frame)."""
    cbf = EllipsoidCBF(mode="full")
    ee_pos = np.array([0.0, 0.0, 1.0])
    rotation = axis_angle_to_matrix([0.4, -0.9, 0.3]) @ GRIPPER_DOWN
    ee_quat = matrix_to_quat(rotation)
    obstacle = Ellipsoid(center=[0.0, 0.12, 1.0], rotation=axis_angle_to_matrix([0.2, 0.1, 0.0]),
                         semi_axes=[0.05, 0.04, 0.08])
    cbf.filter(np.zeros(7), ee_pos, ee_quat, [obstacle])
    z = cbf.virtual_states[0, 0]
    eps = 1e-6

    def h_turned(turn: np.ndarray) -> float:
        turned = matrix_to_quat(axis_angle_to_matrix(turn) @ rotation)
        return barrier(cbf.ee_ellipsoid(ee_pos, turned), obstacle, z).h

    world_gradient = np.array([(h_turned(eps * e) - h_turned(-eps * e)) / (2 * eps) for e in np.eye(3)])
    body_gradient = rotation.T @ world_gradient
    assert abs(world_gradient @ body_gradient) / np.linalg.norm(world_gradient) ** 2 < 0.9  # frames differ here
    nominal = np.array([0.0, 0.8, -0.3, 0.0, 0.0, 0.0, -1.0])
    safe, report = cbf.filter(nominal, ee_pos, ee_quat, [obstacle])
    assert report.intervened
    correction = safe[3:6] - nominal[3:6]
    np.testing.assert_allclose(correction / np.linalg.norm(correction),
                               world_gradient / np.linalg.norm(world_gradient), atol=1e-6)
    # One multiplier λ: the translation moves by λη/w, the rotation (r rad/s per unit, weight w·r²) by λζ/(w·r).
    value = barrier(cbf.ee_ellipsoid(ee_pos, ee_quat), obstacle, z, pivot=ee_pos)
    np.testing.assert_allclose((safe[:3] - nominal[:3]) / value.dh_dp, cbf.rotation_rate * correction / world_gradient,
                               rtol=1e-5)


def test_virtual_states_persist_reinitialise_and_reset() -> None:
    cbf = EllipsoidCBF()
    ee_pos, ee_quat = np.array([0.0, 0.0, 1.0]), matrix_to_quat(GRIPPER_DOWN)
    ee = cbf.ee_ellipsoid(ee_pos, ee_quat)
    obstacles = [Ellipsoid(center=[0.25, 0.1, 1.0], rotation=axis_angle_to_matrix([0.0, 0.5, 0.3]),
                           semi_axes=[0.03, 0.1, 0.05]),
                 Ellipsoid.sphere([-0.3, 0.0, 1.1], 0.05)]
    frozen = EllipsoidCBF(k=0.0)  # z does not move without intervention: shows the initial z
    frozen.filter(np.zeros(7), ee_pos, ee_quat, obstacles)
    assert frozen.virtual_states.shape == (1, 2, 3)  # (protected bodies, obstacles, 3)
    for obstacle, z in zip(obstacles, frozen.virtual_states[0]):  # initialised along the centre direction
        direction = obstacle.center - ee.center
        np.testing.assert_allclose(z, direction / np.linalg.norm(direction), atol=1e-15)
    heights = []
    for _ in range(200):
        _, report = cbf.filter(np.zeros(7), ee_pos, ee_quat, obstacles)
        heights.append(report.h)
        np.testing.assert_allclose(np.linalg.norm(cbf.virtual_states, axis=2), 1.0, atol=1e-12)
    heights = np.array(heights)
    assert np.all(np.diff(heights, axis=0) >= -1e-12)  # z climbs toward max h ...
    for obstacle, h in zip(obstacles, heights[-1]):  # ... and reaches the true distance
        assert h == pytest.approx(separation_distance(ee, obstacle), abs=1e-6)
    cbf.filter(np.zeros(7), ee_pos, ee_quat, obstacles[:1])  # count changed: re-initialised
    fresh = EllipsoidCBF()
    fresh.filter(np.zeros(7), ee_pos, ee_quat, obstacles[:1])
    np.testing.assert_array_equal(cbf.virtual_states, fresh.virtual_states)
    cbf.reset()
    assert cbf.virtual_states.shape == (0, 0, 3)


def test_infeasible_rows_fall_back_to_the_least_violating_action_without_raising() -> None:
    """Penetrating spheres on opposite sides with z at its optimum: the rows contradict each other.

    Row 1 needs −(v_x + 0.08ω_y) ≥ 0.1 and row 2 needs v_x + 0.08ω_y ≥ 0.1 (h = −0.01, the EE sphere's
    centre 8 cm above the site). The smallest worst violation, 0.1 each, is reached on
    v_x + 0.08ω_y = 0; the fallback is the point of that plane closest to the nominal
    (the other entries keep their nominal values). (Before the action box, the fallback stopped.)
    """
    cbf = EllipsoidCBF(ee_semi_axes=(0.05, 0.05, 0.05), rotation_rate=1.0)  # 1 rad/s per unit keeps the numbers simple
    ee_pos, ee_quat = np.array([0.0, 0.0, 0.92]), matrix_to_quat(GRIPPER_DOWN)  # EE sphere centred at z = 1.0
    obstacles = [Ellipsoid.sphere([0.09, 0.0, 1.0], 0.05), Ellipsoid.sphere([-0.09, 0.0, 1.0], 0.05)]
    action = np.array([0.2, 0.1, 0.0, 0.1, 0.0, 0.0, 0.6])
    safe, report = cbf.filter(action, ee_pos, ee_quat, obstacles)
    np.testing.assert_allclose(report.h, [-0.01, -0.01], atol=1e-12)
    assert report.feasible is False and report.intervened is True and report.fallback == "infeasible"
    direction = np.array([1.0, 0.08]) / np.hypot(1.0, 0.08)  # projection of (0.2, 0) onto v_x + 0.08ω_y = 0
    v_x, w_y = np.array([0.2, 0.0]) - direction * (direction @ [0.2, 0.0])
    np.testing.assert_allclose(safe, [v_x, 0.1, 0.0, 0.1, w_y, 0.0, 0.6], atol=1e-6)
    assert set(report.binding) == {("gripper", 0), ("gripper", 1)}  # both violated


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
def test_numerical_failure_in_one_row_falls_back() -> None:
    cbf = EllipsoidCBF()
    huge = Ellipsoid(center=[0.0, 0.0, 3e160], rotation=np.eye(3), semi_axes=[1e160, 1e160, 1e160])
    safe, report = cbf.filter(np.array([0.1, 0, 0, 0, 0, 0, -1.0]), np.zeros(3), np.array([0, 0, 0, 1.0]), [huge])
    assert report.feasible is False and report.fallback == "numerical"
    np.testing.assert_array_equal(safe, [0, 0, 0, 0, 0, 0, -1.0])


def test_margin_keeps_h_above_it_at_rest() -> None:
    cbf = EllipsoidCBF(mode="translational", margin=0.01)  # full mode would also turn the gripper
    ee_pos, ee_quat = np.array([0.0, 0.0, 0.92]), matrix_to_quat(GRIPPER_DOWN)  # EE ellipsoid centred at z = 1.0
    obstacle = Ellipsoid.sphere([0.3, 0.0, 1.0], 0.05)
    for _ in range(150):  # push straight at it; integrate the model
        safe, report = cbf.filter(np.array([1.0, 0, 0, 0, 0, 0, 0]), ee_pos, ee_quat, [obstacle])
        ee_pos = ee_pos + cbf.dt * safe[:3]
    assert report.h[0] == pytest.approx(0.01, abs=1e-4)


# --- closed-loop safety ------------------------------------------------------------------------


def simulate(seed: int, mode: str, obstacle_count: int, rotation_speed: float = 0.0, margin: float = 0.0,
             filtered: bool = True, steps: int = 60, z_refine: int = 0) -> tuple[float, int]:
    """The filter's own kinematic model: p ← p + dt·a[0:3], R ← exp(dt·r·[a[3:6]]×)R (world frame).

    One action unit is 1 m/s (= gain·R·u_v per second) and r = ``rotation_rate`` rad/s. The nominal controller
    heads straight for a goal behind the obstacles (|a| ≤ 1) with a constant random rotation.
    Returns the smallest Perram–Wertheim contact value over the run (< 1 ⇔ the true ellipsoids
    overlap; computed without the barrier) and the number of steps the filter intervened.
    """
    rng = np.random.default_rng(seed)
    cbf = EllipsoidCBF(mode=mode, margin=margin, z_refine=z_refine)
    position = np.array([0.0, 0.0, 1.0])
    rotation = axis_angle_to_matrix(rng.normal(size=3) * 0.5) @ GRIPPER_DOWN
    goal = np.array([0.6, 0.0, 1.0]) + rng.normal(size=3) * 0.05
    ee = cbf.ee_ellipsoid(position, matrix_to_quat(rotation))
    obstacles: list[Ellipsoid] = []
    while len(obstacles) < obstacle_count:
        center = position + (goal - position) * rng.uniform(0.35, 0.65) + rng.normal(size=3) * 0.04
        candidate = Ellipsoid(center=center, rotation=axis_angle_to_matrix(rng.normal(size=3)),
                              semi_axes=rng.uniform(0.02, 0.1, size=3))
        if contact_function(ee, candidate) > 1.05:
            obstacles.append(candidate)
    spin = rng.uniform(-1.0, 1.0, size=3) * rotation_speed / cbf.rotation_rate  # rotation_speed in rad/s
    closest, interventions = np.inf, 0
    for _ in range(steps):
        action = np.concatenate([np.clip(3.0 * (goal - position), -1.0, 1.0), spin, [-1.0]])
        if filtered:
            action, report = cbf.filter(action, position, matrix_to_quat(rotation), obstacles)
            interventions += report.intervened
        position = position + cbf.dt * action[:3]
        rotation = axis_angle_to_matrix(cbf.dt * cbf.rotation_rate * action[3:6]) @ rotation
        ee = cbf.ee_ellipsoid(position, matrix_to_quat(rotation))
        closest = min(closest, *(contact_function(ee, obstacle) for obstacle in obstacles))
    return closest, interventions


def check_safety(seeds: range, mode: str, obstacle_count: int, **kwargs) -> None:
    results = [simulate(seed, mode, obstacle_count, **kwargs) for seed in seeds]
    closest = np.array([result[0] for result in results])
    assert closest.min() > 1.0, f"overlap in seeds {[s for s, c in zip(seeds, closest) if c <= 1.0]}"
    assert np.mean([result[1] > 0 for result in results]) > 0.8  # the filter had work to do


def test_unfiltered_nominal_collides() -> None:
    """Control for the safety tests: without the filter the nominal drives into the obstacles."""
    closest = [simulate(seed, "full", 1, filtered=False)[0] for seed in range(30)]
    assert np.mean(np.array(closest) < 1.0) > 0.5


@pytest.mark.parametrize("mode", ["full", "translational"])
def test_safety_one_obstacle(mode: str) -> None:
    check_safety(range(100), mode, 1)


@pytest.mark.parametrize("mode", ["full", "translational"])
def test_safety_several_obstacles(mode: str) -> None:
    check_safety(range(1000, 1020), mode, 3)


def test_safety_with_rotating_nominal_and_margin() -> None:
    check_safety(range(2000, 2040), "full", 1, rotation_speed=1.0, margin=0.002)


@pytest.mark.parametrize("mode", ["full", "translational"])
def test_safety_with_the_refined_virtual_vector(mode: str) -> None:
    check_safety(range(3000, 3100), mode, 1, z_refine=4)
    check_safety(range(3100, 3120), mode, 3, z_refine=4)
    check_safety(range(3200, 3240), mode, 1, rotation_speed=1.0, margin=0.002, z_refine=4)


def test_z_refine_raises_h_towards_the_distance_and_never_lowers_it() -> None:
    ee_pos, ee_quat = np.array([0.0, 0.0, 1.0]), matrix_to_quat(GRIPPER_DOWN)
    for _ in range(20):
        obstacle = random_ellipsoid(ee_pos + random_unit() * RNG.uniform(0.25, 0.5))
        ee = EllipsoidCBF().ee_ellipsoid(ee_pos, ee_quat)
        if contact_function(ee, obstacle) <= 1.05:
            continue
        plain = EllipsoidCBF(k=0.0).filter(np.zeros(7), ee_pos, ee_quat, [obstacle])[1].h[0]
        few = EllipsoidCBF(k=0.0, z_refine=2).filter(np.zeros(7), ee_pos, ee_quat, [obstacle])[1].h[0]
        many = EllipsoidCBF(k=0.0, z_refine=60).filter(np.zeros(7), ee_pos, ee_quat, [obstacle])[1].h[0]
        distance = separation_distance(ee, obstacle)
        assert plain <= few <= many <= distance + 1e-12  # from the centre direction: each step only climbs
        assert many == pytest.approx(distance, abs=2e-4)


def test_the_climbs_h_alone_is_pair_terms_h_bit_for_bit() -> None:
    """z_refine's trials compute h with ``pair_h``; an accepted trial's row uses ``pair_terms``: the two must agree."""
    from aegis_gym.cbf.barrier import pair_h, pair_terms, shape_entries

    for index in range(200):
        ee, obstacle = random_ellipsoid(RNG.normal(size=3) * 0.2), random_ellipsoid(RNG.normal(size=3) * 0.2)
        z = random_unit() if index % 50 else np.zeros(3)  # z = 0: d = 0, both NaN
        args = (tuple(ee.rotation.ravel()), tuple(1.0 / ee.semi_axes), tuple(ee.center), tuple(obstacle.center),
                shape_entries(obstacle))
        terms = pair_terms(*args, tuple(z), (0.0, 0.0, 0.0))
        alone = pair_h(*args, *z)
        assert alone == terms[0] or (np.isnan(alone) and np.isnan(terms).all())


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["full", "translational"])
def test_safety_many_scenarios(mode: str) -> None:
    check_safety(range(10_000, 12_000), mode, 1)
    check_safety(range(20_000, 20_300), mode, 3)


@pytest.mark.slow
def test_safety_many_rotating_scenarios() -> None:
    check_safety(range(30_000, 30_500), "full", 1, rotation_speed=1.0, margin=0.002)


# --- bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "rotational"}, r"mode must be one of \('full', 'translational'\); got 'rotational'"),
        ({"rotation": "drop"}, r"rotation must be one of \('keep', 'zero'\); got 'drop'"),
        ({"rotation": "zero"}, r"rotation='zero' applies to mode='translational' only; got mode='full'"),
        ({"action_bound": 0.0}, "action_bound must be a finite number > 0; got 0.0"),
        ({"max_virtual_rate": -1}, "max_virtual_rate must be a finite number > 0; got -1"),
        ({"alpha": 0.0}, "alpha must be a finite number > 0; got 0.0"),
        ({"alpha": -1.0}, "alpha must be a finite number > 0; got -1.0"),
        ({"alpha": float("nan")}, "alpha must be a finite number > 0; got nan"),
        ({"k": -0.5}, "k must be a finite number >= 0; got -0.5"),
        ({"gain": 0}, "gain must be a finite number > 0; got 0"),
        ({"dt": "fast"}, "dt must be a finite number > 0; got 'fast'"),
        ({"margin": -0.01}, "margin must be a finite number >= 0; got -0.01"),
        ({"z_refine": -1}, "z_refine must be an integer >= 0; got -1"),
        ({"z_refine": 2.5}, "z_refine must be an integer >= 0; got 2.5"),
        ({"z_refine": True}, "z_refine must be an integer >= 0; got True"),
        ({"ee_semi_axes": (0.06, 0.0, 0.11)}, r"ee_semi_axes must be > 0; got \[0.06, 0.0, 0.11\]"),
        ({"ee_semi_axes": (0.06, 0.12)}, r"ee_semi_axes must have shape \(3,\); got shape \(2,\)"),
        ({"ee_offset": (0.0, np.inf, 0.0)}, r"ee_offset must be finite; got \[0.0, inf, 0.0\]"),
    ],
)
def test_constructor_rejects_bad_arguments(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        EllipsoidCBF(**kwargs)


GOOD = {"action": np.zeros(7), "ee_pos": np.zeros(3), "ee_quat": np.array([0.0, 0.0, 0.0, 1.0])}
OBSTACLE = Ellipsoid.sphere([0.5, 0.0, 0.0], 0.05)


@pytest.mark.parametrize("obstacles", [[], [OBSTACLE], [OBSTACLE, OBSTACLE]], ids=["none", "one", "two"])
@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("action", np.zeros(6), r"action must have shape \(7,\); got shape \(6,\)"),
        ("ee_pos", np.zeros((1, 3)), r"ee_pos must have shape \(3,\); got shape \(1, 3\)"),
        ("ee_quat", np.zeros(3), r"ee_quat must have shape \(4,\); got shape \(3,\)"),
        ("action", np.array([0, 0, 0, 0, 0, 0, np.nan]), r"action must be finite; got \[0.0, .*, nan\]"),
        ("action", np.array([np.inf, 0, 0, 0, 0, 0, 0]), r"action must be finite; got \[inf"),
        ("ee_pos", np.array([0.0, np.nan, 0.0]), r"ee_pos must be finite; got \[0.0, nan, 0.0\]"),
    ],
)
def test_filter_rejects_bad_arrays(obstacles, name, value, match) -> None:
    with pytest.raises(ValueError, match=match):
        EllipsoidCBF().filter(**(GOOD | {name: value}), obstacles=obstacles)


@pytest.mark.parametrize(
    ("quat", "match"),
    [
        (np.array([0.0, 0.0, 0.0, 2.0]),
         r"ee_quat must be a unit quaternion \(x, y, z, w\); got \[0.0, 0.0, 0.0, 2.0\] \(squared norm 4\)"),
        (np.array([0.0, np.nan, 0.0, 1.0]), r"ee_quat must be finite; got \[0.0, nan, 0.0, 1.0\]"),
    ],
)
def test_filter_rejects_bad_quaternions(quat, match) -> None:
    with pytest.raises(ValueError, match=match):
        EllipsoidCBF().filter(GOOD["action"], GOOD["ee_pos"], quat, [OBSTACLE])


def test_filter_rejects_non_ellipsoid_obstacles() -> None:
    with pytest.raises(ValueError, match=r"obstacles\[1\] must be an Ellipsoid; got dict"):
        EllipsoidCBF().filter(GOOD["action"], GOOD["ee_pos"], GOOD["ee_quat"], [OBSTACLE, OBSTACLE.to_dict()])
