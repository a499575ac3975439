"""Whole-robot rows: protected ellipsoids on moving frames, their barrier rows, the attached-object maths, the filter's
pair bookkeeping and report, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_scenes import (
    RNG,
    frame_pose,
    model_twist,
    near_obstacle,
    numerical_h_rate,
    random_bodies,
    random_local,
    random_rotation,
    z_rate,
)

from aegis_gym.cbf import BarrierTerms, EllipsoidCBF, ProtectedBodies, ProtectedEllipsoid, barrier, barrier_terms
from aegis_gym.cbf.barrier import pair_terms, shape_entries
from aegis_gym.cbf.filter import _pair_rows
from aegis_gym.cbf.qp import SOLVERS
from aegis_gym.geometry import Ellipsoid, contact_function, matrix_to_quat, quat_to_matrix

GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])


# --- the row model -------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["gripper", "carried_object", "link"])
def test_predicted_h_rate_equals_finite_differences_of_the_rigid_motion(kind: str) -> None:
    """ḣ = η·v_F + (ζ + ℓ×η)·ω_F with [v_F; ω_F] = Tξ + d, for the attached ellipsoid's rigid motion."""
    cbf = EllipsoidCBF()
    for _ in range(25):
        position, rotation = frame_pose()
        if kind == "gripper":
            local = Ellipsoid(center=cbf.ee_offset, rotation=np.eye(3), semi_axes=cbf.ee_semi_axes)
            twist_map, drift = None, None
        elif kind == "carried_object":  # an arbitrary offset and orientation in the EE frame
            local, twist_map, drift = random_local(), None, None
        else:
            local, twist_map, drift = random_local(), RNG.normal(size=(6, 6)), RNG.normal(size=6) * 0.2
        body = ProtectedEllipsoid.attached(kind, local, position, matrix_to_quat(rotation), twist_map, drift)
        obstacle = near_obstacle(body.ellipsoid)
        z = RNG.normal(size=3)
        z /= np.linalg.norm(z)
        xi = RNG.uniform(-1.0, 1.0, 6)
        frame_twist = (xi if twist_map is None else twist_map @ xi) + (0.0 if drift is None else drift)
        value = barrier(body.ellipsoid, obstacle, z, pivot=position)  # pivot = the frame's origin
        predicted = value.dh_dp @ frame_twist[:3] + value.dh_dtheta @ frame_twist[3:]
        measured = numerical_h_rate(local, position, rotation, frame_twist, obstacle, z)
        assert predicted == pytest.approx(measured, abs=1e-6 * (1.0 + abs(measured)))
        np.testing.assert_allclose(body.lever, body.ellipsoid.center - position, atol=1e-15)


def test_the_rotation_row_is_zeta_plus_lever_cross_eta_not_the_papers_zeta_r() -> None:
    """docs/design.md's evidence table: ḣ of a rotation about the EE site, z fixed, by central differences."""
    cbf = EllipsoidCBF()
    errors: dict[str, list[float]] = {"ours": [], "paper": []}
    while len(errors["ours"]) < 200:
        position = RNG.normal(size=3) * 0.05 + [0.0, 0.0, 1.0]
        rotation = random_rotation(0.8) @ GRIPPER_DOWN
        ee = cbf.ee_ellipsoid(position, matrix_to_quat(rotation))
        obstacle = near_obstacle(ee, 0.01, 0.2)
        z = (obstacle.center - ee.center) / np.linalg.norm(obstacle.center - ee.center)
        omega = RNG.normal(size=3)
        local = ee.to_frame(position, matrix_to_quat(rotation))
        measured = numerical_h_rate(local, position, rotation, np.concatenate([np.zeros(3), omega]), obstacle, z)
        if abs(measured) < 1e-4:
            continue
        about_site, about_centre = barrier(ee, obstacle, z, pivot=position), barrier(ee, obstacle, z)
        errors["ours"].append(abs(about_site.dh_dtheta @ omega - measured) / abs(measured))
        errors["paper"].append(abs(about_centre.dh_dtheta @ (rotation @ omega) - measured) / abs(measured))
    assert np.median(errors["ours"]) < 1e-7 and np.max(errors["ours"]) < 1e-4
    assert np.median(errors["paper"]) > 0.5


@pytest.mark.parametrize("mode", ["full", "translational"])
def test_every_row_holds_under_finite_differences_of_the_applied_motion(mode: str) -> None:
    """The filter's certificate checked from outside: for every pair, the numerical ḣ of the rigid motion the applied
    action causes (T·action + d), plus μ·ż, plus α(h − margin), is ≥ 0, and = 0 on the binding pairs."""
    checked_binding = 0
    for _ in range(30):
        cbf = EllipsoidCBF(mode=mode, margin=0.001)
        frames = [frame_pose()] * 2 + [frame_pose() for _ in range(2)]  # gripper and carried object share the EE
        bodies, poses = random_bodies(4, frames=frames)
        obstacles = [near_obstacle(bodies[RNG.integers(4)].ellipsoid) for _ in range(2)]
        if any(contact_function(body.ellipsoid, obstacle) <= 1.0 for body in bodies for obstacle in obstacles):
            continue
        cbf.filter_protected(np.zeros(7), bodies, obstacles)
        before = cbf.virtual_states
        action = np.concatenate([RNG.uniform(-1.0, 1.0, 6), [1.0]])
        safe, report = cbf.filter_protected(action, bodies, obstacles)
        after = cbf.virtual_states
        assert np.all(np.abs(safe[:6]) <= cbf.action_bound + 1e-12)
        if not report.feasible:
            continue
        for k, (body, (position, rotation)) in enumerate(zip(bodies, poses)):
            local = body.ellipsoid.to_frame(position, matrix_to_quat(rotation))
            commanded = model_twist(cbf, safe)
            twist = commanded if body.twist_map is None else body.twist_map @ commanded
            twist = twist + (0.0 if body.drift is None else body.drift)
            for j, obstacle in enumerate(obstacles):
                z = before[k, j]
                value = barrier(body.ellipsoid, obstacle, z)
                h_rate = numerical_h_rate(local, position, rotation, twist, obstacle, z)
                residual = h_rate + value.dh_dz @ z_rate(z, after[k, j], cbf.dt) + cbf.alpha * (value.h - cbf.margin)
                assert residual >= -1e-5
                assert report.pair_h[k, j] == pytest.approx(value.h, abs=1e-12)
                if (body.name, j) in report.binding:
                    assert residual == pytest.approx(0.0, abs=1e-5)
                    checked_binding += 1
    assert checked_binding >= 10


# --- the attached-object frame maths ---------------------------------------------------------------


def test_from_frame_and_to_frame_are_rigid_inverse_maps() -> None:
    for _ in range(20):
        local = random_local()
        position, rotation = frame_pose()
        quat = matrix_to_quat(rotation)
        world = local.from_frame(position, quat)
        np.testing.assert_allclose(world.center, position + rotation @ local.center, atol=1e-14)
        np.testing.assert_allclose(world.rotation, rotation @ local.rotation, atol=1e-14)
        np.testing.assert_array_equal(world.semi_axes, local.semi_axes)
        back = world.to_frame(position, quat)
        np.testing.assert_allclose(back.center, local.center, atol=1e-14)
        np.testing.assert_allclose(back.rotation, local.rotation, atol=1e-14)
        points = local.center + RNG.normal(size=(200, 3)) * 0.06  # membership is carried by the rigid map
        np.testing.assert_array_equal(world.contains(points @ rotation.T + position), local.contains(points))


def test_a_carried_object_fitted_at_grasp_follows_the_end_effector() -> None:
    """Fit in the world at the grasp pose, store in the EE frame, and the object moves rigidly with the EE."""
    grasp_position, grasp_rotation = frame_pose()
    held = Ellipsoid(center=grasp_position + grasp_rotation @ [0.0, 0.01, 0.12], rotation=random_rotation(),
                     semi_axes=[0.05, 0.04, 0.03])
    local = held.to_frame(grasp_position, matrix_to_quat(grasp_rotation))
    position, rotation = frame_pose()
    carried = local.from_frame(position, matrix_to_quat(rotation))
    points = held.center + RNG.normal(size=(300, 3)) * 0.04
    moved = (points - grasp_position) @ grasp_rotation @ rotation.T + position  # x₁ = p₁ + R₁R₀ᵀ(x₀ − p₀)
    np.testing.assert_array_equal(carried.contains(moved), held.contains(points))
    body = ProtectedEllipsoid.attached("carried_object", local, position, matrix_to_quat(rotation))
    np.testing.assert_allclose(body.lever, rotation @ local.center, atol=1e-14)
    np.testing.assert_allclose(body.ellipsoid.center, carried.center, atol=1e-14)


def test_the_gripper_body_is_the_ee_ellipsoid_and_attached_agrees() -> None:
    cbf = EllipsoidCBF(ee_semi_axes=(0.05, 0.1, 0.09), ee_offset=(0.0, 0.01, -0.07))
    position, rotation = frame_pose()
    quat = matrix_to_quat(rotation)
    gripper = cbf.gripper(position, quat)
    ee = cbf.ee_ellipsoid(position, quat)
    assert gripper.name == "gripper" and gripper.twist_map is None and gripper.drift is None
    np.testing.assert_allclose(gripper.ellipsoid.center, ee.center, atol=1e-15)
    np.testing.assert_allclose(gripper.lever, rotation @ [0.0, 0.01, -0.07], atol=1e-15)
    local = Ellipsoid(center=cbf.ee_offset, rotation=np.eye(3), semi_axes=cbf.ee_semi_axes)
    np.testing.assert_allclose(local.from_frame(position, quat).center, ee.center, atol=1e-15)
    np.testing.assert_allclose(local.from_frame(position, quat).rotation, quat_to_matrix(quat), atol=1e-15)


def test_barrier_terms_are_named() -> None:
    a, b = Ellipsoid.sphere([0.0, 0.0, 0.0], 0.1), Ellipsoid.sphere([1.0, 0.0, 0.0], 0.2)
    terms = barrier_terms(tuple(np.eye(3).ravel()), (10.0, 10.0, 10.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0),
                          shape_entries(b), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert isinstance(terms, BarrierTerms)
    value = barrier(a, b, np.array([1.0, 0.0, 0.0]))
    assert terms.h == pytest.approx(0.7) and terms.h == value.h
    np.testing.assert_array_equal(terms.eta, value.dh_dp)
    np.testing.assert_array_equal(terms.zeta, value.dh_dtheta)
    np.testing.assert_array_equal(terms.mu, value.dh_dz)


def random_pair_state() -> tuple[tuple[float, ...], ...]:
    """:func:`barrier_terms`'s arguments for a random ellipsoid, a close obstacle, a unit z and a lever."""
    ellipsoid = Ellipsoid(center=RNG.normal(size=3) * 0.3, rotation=random_rotation(), semi_axes=RNG.uniform(0.02, 0.1, 3))
    obstacle = near_obstacle(ellipsoid)
    z = RNG.normal(size=3)
    return (tuple(ellipsoid.rotation.ravel().tolist()), tuple((1.0 / ellipsoid.semi_axes).tolist()),
            tuple(ellipsoid.center.tolist()), tuple(obstacle.center.tolist()), shape_entries(obstacle),
            tuple((z / np.linalg.norm(z)).tolist()), tuple((RNG.normal(size=3) * 0.1).tolist()))


def test_compiled_barrier_terms_equal_the_interpreted_formulas() -> None:
    """The compiled pair_terms (tuples or arrays) gives the interpreted Python arithmetic's values."""
    for _ in range(200):
        state = random_pair_state()
        expected = np.array(pair_terms.py_func(*state))
        np.testing.assert_allclose(pair_terms(*state), expected, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(pair_terms(*map(np.array, state)), expected, rtol=0.0, atol=1e-12)
        terms = barrier_terms(*state)
        np.testing.assert_allclose([terms.h, *terms.eta, *terms.zeta, *terms.mu], expected, rtol=0.0, atol=1e-12)


def test_barrier_terms_of_degenerate_floats_are_nan() -> None:
    """d = ‖Q̄ᵢ⁻¹z‖ underflows to 0 (inverse semi-axes far below float resolution): every term NaN, nothing raised."""
    state = list(random_pair_state())
    state[1] = (1e-200, 1e-200, 1e-200)
    terms = barrier_terms(*state)
    assert np.isnan([terms.h, *terms.eta, *terms.zeta, *terms.mu]).all()


def test_the_compiled_rows_are_the_rows_of_barrier_terms() -> None:
    """Every row of _pair_rows (coefficients g·T with the rotation rate, β, ‖t‖, h, z, t) against barrier_terms."""
    alpha, margin, k, rate = 10.0, 0.002, 10.0, 10.0
    for _ in range(20):
        bodies, _ = random_bodies(4)
        stacked = ProtectedBodies.stack(bodies)
        obstacles = [near_obstacle(body.ellipsoid) for body in bodies[:3]]
        pairs = RNG.random((len(bodies), len(obstacles))) < 0.7
        body_rows, obstacle_rows = np.nonzero(pairs)
        zs = RNG.normal(size=(len(bodies), len(obstacles), 3))
        zs /= np.linalg.norm(zs, axis=2, keepdims=True)
        zs[RNG.random(zs.shape[:2]) < 0.3] = np.nan  # new pairs: from the centre direction
        action = RNG.uniform(-1.0, 1.0, 7)
        centers = np.array([obstacle.center for obstacle in obstacles])
        shapes = np.array([shape_entries(obstacle) for obstacle in obstacles])
        packed, rows = _pair_rows(stacked.centers, stacked.rotations, stacked.semi_axes, stacked.levers,
                                  stacked.twist_maps, stacked.drifts, centers, shapes, pairs, zs, action, alpha, margin,
                                  k, rate, 0)[:2]
        count = len(body_rows)
        np.testing.assert_array_equal(packed[8 * count:], action[:6])
        for i, (b, j) in enumerate(zip(body_rows, obstacle_rows)):
            body, obstacle = stacked_body(stacked, b), obstacles[j]
            z = zs[b, j] if np.isfinite(zs[b, j, 0]) else (obstacle.center - body[2]) / np.linalg.norm(obstacle.center
                                                                                                       - body[2])
            h, eta, zeta, mu = barrier_terms(body[0], body[1], tuple(body[2]), tuple(obstacle.center),
                                             shape_entries(obstacle), tuple(z), tuple(body[3]))
            gradient = np.array([*eta, *zeta])
            coefficient = gradient @ stacked.twist_maps[b] * [1.0, 1.0, 1.0, rate, rate, rate]
            tangent = np.array(mu) - np.dot(mu, z) * z
            constant = alpha * (h - margin) + gradient @ stacked.drifts[b] + k * tangent @ tangent
            np.testing.assert_allclose(packed[6 * i:6 * i + 6], coefficient, rtol=0.0, atol=1e-12)
            np.testing.assert_allclose([packed[6 * count + i], packed[7 * count + i]],
                                       [constant, np.linalg.norm(tangent)], rtol=0.0, atol=1e-12)
            np.testing.assert_allclose(rows[i], [h, *z, *tangent, np.linalg.norm(tangent)], rtol=0.0, atol=1e-12)


def stacked_body(bodies: ProtectedBodies, index: int) -> tuple:
    """(R row-major, 1/q, centre, lever) of one stacked body, as barrier_terms takes them."""
    return (tuple(bodies.rotations[index].ravel()), tuple(1.0 / bodies.semi_axes[index]), bodies.centers[index],
            bodies.levers[index])


# --- the filter over pairs ----------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["full", "translational"])
def test_filter_is_filter_protected_with_the_gripper_body(mode: str) -> None:
    for _ in range(10):
        position, rotation = frame_pose()
        quat = matrix_to_quat(rotation)
        first, second = EllipsoidCBF(mode=mode), EllipsoidCBF(mode=mode)
        obstacles = [near_obstacle(first.ee_ellipsoid(position, quat)) for _ in range(int(RNG.integers(1, 4)))]
        for _ in range(3):
            action = np.concatenate([RNG.uniform(-1.2, 1.2, 6), [0.3]])
            safe, report = first.filter(action, position, quat, obstacles)
            other, other_report = second.filter_protected(action, [second.gripper(position, quat)], obstacles)
            np.testing.assert_allclose(safe, other, atol=1e-12)
            np.testing.assert_allclose(report.pair_h, other_report.pair_h, atol=1e-12)
            assert (report.binding, report.feasible, report.solver) == (other_report.binding, other_report.feasible,
                                                                         other_report.solver)
        np.testing.assert_allclose(first.virtual_states, second.virtual_states, atol=1e-12)


def test_report_pairs_h_per_obstacle_and_bookkeeping() -> None:
    cbf = EllipsoidCBF()
    bodies, _ = random_bodies(3)
    obstacles = [near_obstacle(bodies[0].ellipsoid), near_obstacle(bodies[2].ellipsoid)]
    cbf.filter_protected(np.zeros(7), bodies, obstacles)
    zs = cbf.virtual_states
    safe, report = cbf.filter_protected(np.array([0.5, -0.5, 0.2, 0.1, 0.0, -0.1, 1.0]), bodies, obstacles)
    assert report.protected == ("gripper", "carried_object", "link4")
    assert report.pair_h.shape == (3, 2) and zs.shape == (3, 2, 3)
    expected = [[barrier(body.ellipsoid, obstacle, zs[k, j]).h for j, obstacle in enumerate(obstacles)]
                for k, body in enumerate(bodies)]
    np.testing.assert_allclose(report.pair_h, expected, atol=1e-12)
    np.testing.assert_allclose(report.h, np.min(expected, axis=0), atol=1e-12)
    assert report.h_min == pytest.approx(np.min(expected), abs=1e-12)
    assert 0.0 < report.qp_us <= report.solve_us
    assert report.fallback == "none" and report.feasible and report.rotation_scale == 1.0
    assert all(name in report.protected and index in (0, 1) for name, index in report.binding)
    assert report.rows_used <= 6 and report.solver in SOLVERS
    assert report.intervened == bool(report.binding) and report.intervened == (report.solver != "none")


def test_a_pair_mask_gives_rows_only_to_the_kept_pairs() -> None:
    bodies, _ = random_bodies(3)
    obstacles = [near_obstacle(bodies[0].ellipsoid), near_obstacle(bodies[2].ellipsoid)]
    action = np.array([0.5, -0.5, 0.2, 0.1, 0.0, -0.1, 1.0])
    full_safe, full = EllipsoidCBF().filter_protected(action, bodies, obstacles)
    same_safe, same = EllipsoidCBF().filter_protected(action, bodies, obstacles, np.ones((3, 2), dtype=bool))
    np.testing.assert_array_equal(same_safe, full_safe)
    np.testing.assert_array_equal(same.pair_h, full.pair_h)
    mask = np.array([[True, True], [True, False], [False, True]])
    _, masked = EllipsoidCBF().filter_protected(action, bodies, obstacles, mask)
    np.testing.assert_array_equal(masked.pair_h[mask], full.pair_h[mask])  # same first virtual states
    assert np.all(masked.pair_h[~mask] == np.inf)
    np.testing.assert_array_equal(masked.h, np.where(mask, full.pair_h, np.inf).min(axis=0))
    assert all(mask[masked.protected.index(name), index] for name, index in masked.binding)
    nothing_safe, nothing = EllipsoidCBF().filter_protected(action, bodies, obstacles, np.zeros((3, 2), dtype=bool))
    np.testing.assert_array_equal(nothing_safe, action)
    assert not nothing.intervened and nothing.h_min == np.inf and nothing.pair_h.shape == (3, 2)
    for bad in (np.ones((2, 2), dtype=bool), np.ones((3, 2))):
        with pytest.raises(ValueError, match=r"pairs must be a bool array of shape \(3, 2\)"):
            EllipsoidCBF().filter_protected(action, bodies, obstacles, bad)


def test_pair_states_survive_a_new_body_and_reset_when_the_obstacles_change() -> None:
    cbf = EllipsoidCBF()
    frames = [frame_pose(), frame_pose(), (np.array([2.0, 0.0, 1.0]), np.eye(3))]  # link4 far from everything
    bodies, _ = random_bodies(3, frames=frames)
    obstacles = [near_obstacle(bodies[0].ellipsoid, 0.05, 0.2), near_obstacle(bodies[1].ellipsoid, 0.05, 0.2)]
    for _ in range(5):
        cbf.filter_protected(np.zeros(7), bodies[:2], obstacles)
    kept = cbf.virtual_states.copy()  # (gripper, carried_object) × 2, climbed for 5 steps
    cbf.filter_protected(np.zeros(7), [bodies[2], *bodies[:2]], obstacles)  # link4 appears, listed first
    fresh = EllipsoidCBF()
    fresh.filter_protected(np.zeros(7), bodies[:2], obstacles)
    for k in range(2):  # the old pairs went on from where they were, not from the centre direction
        assert not np.allclose(kept[k], fresh.virtual_states[k])
    one_more = EllipsoidCBF()
    for _ in range(6):
        one_more.filter_protected(np.zeros(7), bodies[:2], obstacles)
    np.testing.assert_allclose(cbf.virtual_states[1:], one_more.virtual_states, atol=1e-12)
    cbf.filter_protected(np.zeros(7), bodies, obstacles[:1])  # the obstacle count changed: all re-initialised
    restart = EllipsoidCBF()
    restart.filter_protected(np.zeros(7), bodies, obstacles[:1])
    np.testing.assert_array_equal(cbf.virtual_states, restart.virtual_states)
    cbf.reset()
    assert cbf.virtual_states.shape == (0, 0, 3)


def test_no_body_or_no_obstacle_passes_the_action_through() -> None:
    cbf = EllipsoidCBF()
    action = np.array([1.5, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])  # outside the box: still untouched (no layer)
    bodies, _ = random_bodies(2)
    for protected, obstacles in (([], [Ellipsoid.sphere([0.0, 0.0, 1.0], 0.1)]), (bodies, [])):
        safe, report = cbf.filter_protected(action, protected, obstacles)
        np.testing.assert_array_equal(safe, action)
        assert (report.intervened, report.feasible, report.h_min, report.correction_norm) == (False, True, np.inf, 0.0)
        assert report.h.shape == (len(obstacles),) and np.all(report.h == np.inf)


def test_rows_that_cannot_bind_are_dropped_exactly() -> None:
    """A far obstacle's row holds everywhere in the box: the answer is the one-row answer and rows_used is 1."""
    position, quat = np.array([0.0, 0.0, 0.92]), matrix_to_quat(GRIPPER_DOWN)
    near = Ellipsoid.sphere([0.0 + 0.06 + 0.06, 0.0, 1.0], 0.05)  # 1 cm ahead in +x
    far = Ellipsoid.sphere([-2.0, 0.0, 1.0], 0.05)
    action = np.array([1.0, 0.3, 0.0, 0.0, 0.0, 0.0, -1.0])
    alone, report_alone = EllipsoidCBF().filter(action, position, quat, [near])
    both, report = EllipsoidCBF().filter(action, position, quat, [near, far])
    np.testing.assert_allclose(both, alone, atol=1e-12)
    assert report.rows_used == 1 and report.solver == "closed_form" and report.binding == (("gripper", 0),)
    assert report_alone.rows_used == 1


def test_clipped_nominal_is_projected_into_the_box_without_counting_as_an_intervention() -> None:
    cbf = EllipsoidCBF()
    far = Ellipsoid.sphere([2.0, 0.0, 1.0], 0.05)
    safe, report = cbf.filter(np.array([0.2, -1.7, 0.0, 1.3, 0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.9]),
                              matrix_to_quat(GRIPPER_DOWN), [far])
    np.testing.assert_array_equal(safe, [0.2, -1.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    assert report.clipped and not report.intervened and report.feasible


# --- bad input -------------------------------------------------------------------------------------


ELLIPSOID = Ellipsoid.sphere([0.0, 0.0, 1.0], 0.05)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"name": ""}, "name must be a non-empty string; got ''"),
        ({"name": 5}, "name must be a non-empty string; got 5"),
        ({"ellipsoid": ELLIPSOID.to_dict()}, "ellipsoid must be an Ellipsoid; got dict"),
        ({"lever": [0.0, 0.0]}, r"lever must have shape \(3,\); got shape \(2,\)"),
        ({"twist_map": np.eye(3)}, r"twist_map must have shape \(6, 6\); got shape \(3, 3\)"),
        ({"twist_map": np.eye(6)[:, :3]}, r"twist_map must have shape \(6, 6\); got shape \(6, 3\)"),
        ({"twist_map": np.full((6, 6), np.inf)}, r"twist_map must be finite"),
        ({"drift": [0.0, 0.0, np.nan, 0.0, 0.0, 0.0]}, r"drift must be finite; got \[0.0, 0.0, nan, 0.0, 0.0, 0.0\]"),
        ({"drift": np.zeros(3)}, r"drift must have shape \(6,\); got shape \(3,\)"),
    ],
)
def test_protected_ellipsoid_rejects_bad_arguments(kwargs, match) -> None:
    arguments = {"name": "link5", "ellipsoid": ELLIPSOID, "lever": np.zeros(3)} | kwargs
    with pytest.raises(ValueError, match=match):
        ProtectedEllipsoid(**arguments)


def test_protected_ellipsoid_is_read_only() -> None:
    body = ProtectedEllipsoid("link5", ELLIPSOID, np.zeros(3), np.eye(6), np.zeros(6))
    for array in (body.lever, body.twist_map, body.drift):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 1.0


def test_filter_protected_rejects_bad_input() -> None:
    cbf = EllipsoidCBF()
    body = ProtectedEllipsoid("link5", ELLIPSOID, np.zeros(3))
    obstacles = [Ellipsoid.sphere([0.5, 0.0, 1.0], 0.05)]
    with pytest.raises(ValueError, match=r"protected\[1\] must be a ProtectedEllipsoid; got Ellipsoid"):
        cbf.filter_protected(np.zeros(7), [body, ELLIPSOID], obstacles)
    with pytest.raises(ValueError, match=r"protected names must be unique; got \['link5', 'link5'\]"):
        cbf.filter_protected(np.zeros(7), [body, body], obstacles)
    with pytest.raises(ValueError, match=r"action must have shape \(7,\); got shape \(6,\)"):
        cbf.filter_protected(np.zeros(6), [body], obstacles)
    with pytest.raises(ValueError, match=r"action must be finite; got \[nan"):
        cbf.filter_protected(np.array([np.nan, 0, 0, 0, 0, 0, 0]), [body], obstacles)
    with pytest.raises(ValueError, match=r"obstacles\[0\] must be an Ellipsoid; got tuple"):
        cbf.filter_protected(np.zeros(7), [body], [(0.0, 0.0, 0.0)])
