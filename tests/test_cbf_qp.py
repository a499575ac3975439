"""The bounded QP: the exact one-row solution and DAQP against cvxpy, the filter against the literal reference
(box, virtual-rate bound, keep/zero, rotation reduction, least-violation fallback), and translational keep's
certificate."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from cbf_scenes import RNG, near_obstacle, overlapping_scene, pair_values, random_bodies, row_residuals, z_rate

from aegis_gym.cbf import CBFQPSolution, EllipsoidCBF, ProtectedEllipsoid, barrier, solve_cbf_qp
from aegis_gym.cbf import qp
from aegis_gym.cbf.qp import one_row, solve_rows
from aegis_gym.cbf.reference import ReferencePair, reference_qp
from aegis_gym.geometry import Ellipsoid, axis_angle_to_matrix, contact_function, matrix_to_quat

GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])


# --- the QP itself -------------------------------------------------------------------------------------


def cvxpy_qp(weights, reference, lower, upper, rows, norms, bounds, rate):
    """The same QP written for cvxpy + Clarabel: (x, σ) or None when infeasible."""
    x, sigma = cp.Variable(len(weights)), cp.Variable(len(bounds))
    constraints = [rows @ x + cp.multiply(norms, sigma) >= bounds, sigma >= 0, sigma <= rate, x >= lower]
    finite = np.isfinite(upper)
    if finite.any():
        constraints.append(x[np.flatnonzero(finite)] <= upper[finite])
    problem = cp.Problem(cp.Minimize(cp.sum(cp.multiply(weights, cp.square(x - reference))) + cp.sum_squares(sigma)),
                         constraints)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return None if problem.status not in ("optimal", "optimal_inaccurate") else (x.value, sigma.value)


def test_solve_cbf_qp_known_answers() -> None:
    # One row, nothing reaches a bound: the weighted projection x = r + λW⁻¹c, σ = λt.
    solution = solve_cbf_qp([1.0, 4.0], [0.0, 0.0], [-1.0, -1.0], [1.0, 1.0], [[1.0, 2.0]], [0.5], [1.0], 10.0)
    lam = 1.0 / (1.0 + 4.0 / 4.0 + 0.25)
    np.testing.assert_allclose(solution.x, [lam, 2.0 * lam / 4.0], atol=1e-15)
    np.testing.assert_allclose(solution.sigma, [0.5 * lam], atol=1e-15)
    assert isinstance(solution, CBFQPSolution) and solution.found and solution.solver == "closed_form"
    # The reference already satisfies every row: its box projection, no solver.
    solution = solve_cbf_qp([1.0, 1.0], [3.0, 0.0], [-1.0, -1.0], [1.0, 1.0], [[1.0, 0.0], [0.0, -1.0]], [0.0, 0.0],
                            [0.5, -2.0], 10.0)
    assert solution.x.tolist() == [1.0, 0.0] and solution.solver == "none" and solution.rows_used == 0
    # Infeasible in the box: sup of x₁ + x₂ + 0.1σ is 2 + 0.1·10 = 3 < 3.5.
    solution = solve_cbf_qp([1.0, 1.0], [0.0, 0.0], [-1.0, -1.0], [1.0, 1.0], [[1.0, 1.0]], [0.1], [3.5], 10.0)
    assert not solution.found and solution.status == "infeasible"
    # Two rows that meet at a corner only: x = (1, 1), both rows with equality.
    solution = solve_cbf_qp([1.0, 1.0], [0.0, 0.0], [-1.0, -1.0], [1.0, 1.0], [[1.0, 0.0], [0.0, 1.0]], [0.0, 0.0],
                            [1.0, 1.0], 10.0)
    np.testing.assert_allclose(solution.x, [1.0, 1.0], atol=1e-9)
    assert solution.found and solution.solver == "active_set" and solution.rows_used == 2


def test_one_row_walks_past_the_bounds_it_meets() -> None:
    """Coordinates stop at their bounds one after another; a reference outside the box starts clipped."""
    y, lam = one_row([1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [0.0, 0.9, 2.0], [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], 2.7)
    # y₃ starts at 1 (clipped) and cannot move; y₂ stops at 1 after λ = 0.1; y₁ = 0.7.
    np.testing.assert_allclose(y, [0.7, 1.0, 1.0], atol=1e-15)
    assert lam == pytest.approx(0.7)
    y, lam = one_row([1.0, -2.0], [1.0, 1.0], [0.0, 0.0], [-1.0, -1.0], [1.0, 1.0], 3.0)  # exactly the corner
    np.testing.assert_allclose(y, [1.0, -1.0], atol=1e-15)
    y, lam = one_row([1.0, -2.0], [1.0, 1.0], [0.0, 0.0], [-1.0, -1.0], [1.0, 1.0], 3.0 + 1e-9)  # just past it
    assert y is None and np.isnan(lam)


@pytest.mark.parametrize("count", [1, 2, 3, 5, 8, 12])
def test_solve_cbf_qp_matches_cvxpy_on_random_problems(count: int) -> None:
    agreed = {"optimal": 0, "infeasible": 0}
    for _ in range(25):
        size = int(RNG.integers(3, 8))
        weights = RNG.uniform(0.2, 3.0, size)
        reference = RNG.normal(size=size) * 1.2  # sometimes outside the box
        lower, upper = -RNG.uniform(0.3, 1.5, size), RNG.uniform(0.3, 1.5, size)
        if RNG.random() < 0.3:
            upper[-1] = np.inf  # like the fallback's common slack
        rows = RNG.normal(size=(count, size)) * (RNG.random((count, size)) < 0.85)
        norms = np.abs(RNG.normal(size=count)) * 0.3 * (RNG.random(count) < 0.8)
        bounds = RNG.normal(size=count) * 1.5
        solution = solve_cbf_qp(weights, reference, lower, upper, rows, norms, bounds, 5.0)
        expected = cvxpy_qp(weights, reference, lower, upper, rows, norms, bounds, 5.0)
        assert solution.found == (expected is not None), (solution.status, count)
        agreed[solution.status] += 1
        if expected is None:
            continue
        np.testing.assert_allclose(solution.x, expected[0], atol=2e-6)
        np.testing.assert_allclose(solution.sigma, expected[1], atol=2e-5)  # an interior-point σ near 0 is loose

        def cost(x, sigma):
            return float(weights @ (x - reference) ** 2 + sigma @ sigma)

        assert cost(solution.x, solution.sigma) <= cost(*expected) + 1e-9  # never worse than cvxpy's
        assert np.all(rows @ solution.x + norms * solution.sigma >= bounds - 1e-8)  # residuals
        assert np.all(solution.x >= lower) and np.all(solution.x <= upper)
        assert np.all(solution.sigma >= 0.0) and np.all(solution.sigma <= 5.0)
    assert agreed["optimal"] >= 5


@pytest.mark.parametrize("count", [3, 8])
def test_one_layout_solved_again_and_again_matches_cvxpy(count: int) -> None:
    """The filter's case: one layout (weights, box, σ_max, row count) with new rows every step."""
    weights, lower, upper, rate = np.array([0.04, 0.04, 0.04, 4.0, 4.0, 4.0]), -np.ones(6), np.ones(6), 10.0
    solvers = dict.fromkeys(qp.SOLVERS, 0)
    for _ in range(40):
        reference = RNG.uniform(-1.2, 1.2, 6)  # sometimes outside the box
        rows = RNG.normal(size=(count, 6))
        norms = np.abs(RNG.normal(size=count)) * 0.3
        bounds = RNG.normal(size=count) * 0.5 + 0.3
        solution = solve_cbf_qp(weights, reference, lower, upper, rows, norms, bounds, rate)
        expected = cvxpy_qp(weights, reference, lower, upper, rows, norms, bounds, rate)
        assert solution.found == (expected is not None), solution.status
        if expected is None:
            continue
        solvers[solution.solver] += 1
        np.testing.assert_allclose(solution.x, expected[0], atol=2e-6)
        np.testing.assert_allclose(solution.sigma, expected[1], atol=2e-5)
        assert np.all(rows @ solution.x + norms * solution.sigma >= bounds - 1e-8)
        assert np.all(solution.x >= lower) and np.all(solution.x <= upper)
        assert np.all(solution.sigma >= 0.0) and np.all(solution.sigma <= rate)
    assert solvers["active_set"] >= 10 and not solvers["daqp"], solvers


def packed_problem(weights, reference, lower, upper, rows, norms, bounds) -> np.ndarray:
    return np.concatenate([weights, reference, lower, upper, np.ravel(rows), norms, bounds]).astype(np.float64)


def compiled_and_daqp(weights, reference, lower, upper, rows, norms, bounds, rate):
    """The compiled solve (its status, y, active rows, solver) and DAQP's answer on the same packed problem."""
    size, count = len(weights), len(bounds)
    problem = packed_problem(weights, reference, lower, upper, rows, norms, bounds)
    out = np.empty(size + 2 * count + 2)
    status = qp._solve_layout(problem, size, count, rate, out)
    return (qp._STATUSES[status] if status != qp._UNDECIDED else "undecided", out[2:2 + size + count],
            out[2 + size + count:].astype(bool), qp.SOLVERS[int(out[0])]), qp._daqp(problem, size, count, rate)


def random_problem(kind: str, count: int, rate: float):
    """A random row set of one kind: ``random``; ``degenerate`` (a row repeated, another scaled, the negation of a
    third, a zero row with b ≤ 0); ``tangentless`` (t = 0 on every row); ``open_box`` (±inf bounds);
    ``saturated`` (σ meets σ_max)."""
    size = int(RNG.integers(3, 8))
    weights = RNG.uniform(0.04, 4.0, size)
    reference = RNG.normal(size=size) * 1.2
    lower, upper = -RNG.uniform(0.3, 1.5, size), RNG.uniform(0.3, 1.5, size)
    rows = RNG.normal(size=(count, size)) * (RNG.random((count, size)) < 0.85)
    norms = np.abs(RNG.normal(size=count)) * 0.3
    bounds = RNG.normal(size=count) * 1.5
    if kind == "degenerate" and count >= 4:
        rows[1], bounds[1] = rows[0], bounds[0]
        rows[2], bounds[2] = 2.5 * rows[0], 2.5 * bounds[0] - 0.1
        rows[3], bounds[3] = -rows[0], -bounds[0] - 0.5
        norms[:3] = 0.0
        if count >= 5:
            rows[4], norms[4], bounds[4] = 0.0, 0.0, -abs(bounds[4])
    elif kind == "tangentless":
        norms[:] = 0.0
    elif kind == "open_box":
        lower[RNG.random(size) < 0.3], upper[RNG.random(size) < 0.3] = -np.inf, np.inf
    elif kind == "saturated":  # moving x costs much more than σ: the rows take σ up to σ_max, then x
        weights *= 100.0
        norms = RNG.uniform(0.5, 1.0, count)
        bounds = rows @ np.clip(reference, lower, upper) + norms * rate * RNG.uniform(0.8, 1.3, count)
    return weights, reference, lower, upper, rows, norms, bounds


@pytest.mark.parametrize("kind", ["random", "degenerate", "tangentless", "open_box", "saturated"])
def test_the_active_set_agrees_with_daqp(kind: str) -> None:
    """On random feasible and infeasible row sets (2..12 rows), the compiled solve and DAQP (the solver it replaced,
    now its second opinion) agree on feasibility and on the answer to 1e-9, and, where every row's multiplier is
    unique (no degenerate rows), on which rows bind. The active set leaves (almost) none to DAQP."""
    rate, seen = 5.0, {"optimal": 0, "infeasible": 0, "undecided": 0, "sigma_at_bound": 0}
    for _ in range(150):
        problem = random_problem(kind, int(RNG.integers(2, 13)), rate)
        (status, y, active, solver), (x, sigma, daqp_status, daqp_active) = compiled_and_daqp(*problem, rate)
        seen[status] += 1
        if status == "undecided":
            continue
        assert status == daqp_status, (status, daqp_status)
        if status != "optimal":
            continue
        np.testing.assert_allclose(y, [*x, *sigma], rtol=0.0, atol=1e-9)
        if kind != "degenerate" and solver == "active_set":
            assert active.tolist() == daqp_active
        size = len(x)
        seen["sigma_at_bound"] += bool(np.any(y[size:] == rate))
        weights, reference, lower, upper, rows, norms, bounds = problem
        assert np.all(rows @ y[:size] + norms * y[size:] >= bounds - 1e-8)  # residuals
        assert np.all(y[:size] >= lower) and np.all(y[:size] <= upper) and np.all(y[size:] >= 0.0)
        assert np.all(y[size:] <= rate)
    assert seen["optimal"] >= 20 and seen["infeasible"] >= 10 and seen["undecided"] <= 2, seen
    if kind == "saturated":
        assert seen["sigma_at_bound"] >= 10, seen


@pytest.mark.parametrize(
    ("arguments", "match"),
    [
        ({"weights": [1.0, 0.0]}, r"weights must be > 0; got \[1.0, 0.0\]"),
        ({"reference": [0.0]}, r"reference must have shape \(2,\); got shape \(1,\)"),
        ({"lower": [0.0, np.nan]}, r"lower must not contain NaN; got \[0.0, nan\]"),
        ({"upper": [-2.0, 1.0]}, r"lower must be <= upper; got lower \[-1.0, -1.0\], upper \[-2.0, 1.0\]"),
        ({"rows": [[1.0, 0.0, 0.0]]}, r"rows must have shape \(n, 2\); got shape \(1, 3\)"),
        ({"tangent_norms": [-0.1]}, r"tangent_norms must be >= 0; got \[-0.1\]"),
        ({"bounds": [np.inf]}, r"bounds must be finite; got \[inf\]"),
        ({"max_virtual_rate": 0.0}, "max_virtual_rate must be a finite number > 0; got 0.0"),
    ],
)
def test_solve_cbf_qp_rejects_bad_input(arguments, match) -> None:
    good = {"weights": [1.0, 1.0], "reference": [0.0, 0.0], "lower": [-1.0, -1.0], "upper": [1.0, 1.0],
            "rows": [[1.0, 1.0]], "tangent_norms": [0.1], "bounds": [0.5], "max_virtual_rate": 10.0}
    with pytest.raises(ValueError, match=match):
        solve_cbf_qp(**(good | arguments))


# --- the filter against the literal reference ------------------------------------------------------------

MODES = [("full", "keep"), ("translational", "keep"), ("translational", "zero")]


def filter_and_reference(cbf: EllipsoidCBF, bodies, obstacles, action, ee_rotation):
    cbf.filter_protected(np.zeros(7), bodies, obstacles)  # z set and one climb step taken
    zs = cbf.virtual_states
    values = pair_values(bodies, obstacles, zs)
    safe, report = cbf.filter_protected(action, bodies, obstacles)
    expected = reference_qp(action, ee_rotation, [ReferencePair(value, z, body.twist_map, body.drift)
                                                  for value, z, body in values],
                            mode=cbf.mode, rotation=cbf.rotation, margin=cbf.margin, rotation_rate=cbf.rotation_rate)
    return safe, report, expected, values, zs


def random_scene(*, overlapping: bool) -> tuple[list, list]:
    """1..4 protected bodies and 1..3 obstacles: overlapping ones, or each near a random body."""
    bodies_count, obstacle_count = int(RNG.integers(1, 5)), int(RNG.integers(1, 4))
    if overlapping:
        return overlapping_scene(bodies_count, obstacle_count)
    bodies, _ = random_bodies(bodies_count)
    return bodies, [near_obstacle(bodies[int(RNG.integers(bodies_count))].ellipsoid) for _ in range(obstacle_count)]


@pytest.mark.parametrize(("mode", "rotation"), MODES)
def test_filter_matches_the_reference_on_random_row_sets(mode: str, rotation: str) -> None:
    """1..12 rows of gripper, carried-object and link type; feasible and infeasible; answers, residuals, the box."""
    seen = dict.fromkeys((*qp.SOLVERS, "fallback", "reduced"), 0)
    for case in range(60):
        bodies, obstacles = random_scene(overlapping=bool(case % 2))
        # the paper's rotation model on every fourth case: a weak rotation leaves more rows infeasible (the fallback)
        cbf = EllipsoidCBF(mode=mode, rotation=rotation, margin=0.001, rotation_rate=1.0 if case % 4 == 1 else 10.0)
        action = np.concatenate([RNG.uniform(-1.2, 1.2, 6), [0.4]])
        ee_rotation = axis_angle_to_matrix(RNG.normal(size=3))  # the reference's u_v frame: any rotation
        safe, report, expected, values, zs = filter_and_reference(cbf, bodies, obstacles, action, ee_rotation)
        assert report.feasible == expected.feasible
        np.testing.assert_allclose(safe, expected.action, atol=1e-5)
        assert report.rotation_scale == pytest.approx(expected.rotation_scale, abs=1e-5)
        assert np.all(np.abs(safe[:6]) <= cbf.action_bound) and safe[6] == action[6]  # executed = certified, in the box
        residuals = row_residuals(cbf, safe, values, cbf.virtual_states)
        if report.feasible:
            assert residuals.min() >= -1e-7
            seen[report.solver] += 1
        else:  # the documented fallback: the smallest achievable worst violation, exactly
            assert report.fallback == "infeasible" and report.intervened
            assert -residuals.min() == pytest.approx(expected.worst_violation, abs=1e-6)
            seen["fallback"] += 1
        seen["reduced"] += 0.0 < report.rotation_scale < 1.0
        for (value, z, _), z_after in zip(values, cbf.virtual_states.reshape(-1, 3)):  # σ within its bound
            tangent = value.dh_dz - z * (value.dh_dz @ z)
            if np.linalg.norm(tangent) > 1e-9:
                sigma = z_rate(z, z_after, cbf.dt) @ tangent / np.linalg.norm(tangent) - cbf.k * np.linalg.norm(tangent)
                assert -1e-6 <= sigma <= cbf.max_virtual_rate + 1e-6
    assert seen["closed_form"] and seen["active_set"] and seen["fallback"] and not seen["daqp"], seen
    if rotation == "keep" and mode == "translational":
        assert seen["reduced"], seen


def lever_arm_case(h_gap: float) -> tuple[ProtectedEllipsoid, Ellipsoid]:
    """A link sphere that the EE rotation ω_z swings toward +x at 2 m/s per rad/s, while EE translation moves it at
    0.1 m/s per m/s: an obstacle h_gap ahead in +x (centre-to-centre z is optimal for spheres: no tangent).
    The filters of these cases read one rotation unit as 1 rad/s (``rotation_rate=1``), which keeps the numbers plain."""
    twist_map = np.zeros((6, 6))
    twist_map[:3, :3] = 0.1 * np.eye(3)
    twist_map[0, 5] = 2.0
    link = ProtectedEllipsoid("link5", Ellipsoid.sphere([0.0, 0.0, 1.0], 0.05), np.zeros(3), twist_map)
    return link, Ellipsoid.sphere([0.1 + h_gap, 0.0, 1.0], 0.05)


def test_translational_keep_reduces_a_rotation_that_makes_the_rows_infeasible() -> None:
    link, obstacle = lever_arm_case(0.01)  # h = 0.01: the link may approach at α·h = 0.1 m/s
    action = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0])  # pure ω_z: the link at 2 m/s into the obstacle
    keep = EllipsoidCBF(mode="translational", rotation_rate=1.0)
    safe, report = keep.filter_protected(action, [link], [obstacle])
    # 0.1·v_x + 2·s ≤ 0.1 needs s ≤ 0.1 at v_x = −1: the rows with the full rotation are infeasible.
    assert report.feasible and report.fallback == "none" and 0.0 < report.rotation_scale < 0.1
    assert 0.1 * safe[0] + 2.0 * safe[5] == pytest.approx(0.1, abs=1e-9)  # the row binds
    np.testing.assert_allclose(safe[3:6], [0.0, 0.0, report.rotation_scale], atol=1e-15)
    value = barrier(link.ellipsoid, obstacle, np.array([1.0, 0.0, 0.0]))
    expected = reference_qp(action, np.eye(3), [ReferencePair(value, np.array([1.0, 0.0, 0.0]), link.twist_map)],
                            mode="translational", rotation_rate=1.0)
    np.testing.assert_allclose(safe, expected.action, atol=1e-6)
    zero, zero_report = EllipsoidCBF(mode="translational", rotation="zero", rotation_rate=1.0).filter_protected(
        action, [link], [obstacle])
    assert zero_report.feasible and zero_report.rotation_scale == 0.0 and not zero_report.intervened
    np.testing.assert_array_equal(zero, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


def test_a_row_that_fails_everywhere_is_called_infeasible_only_where_the_solvers_could_only_agree(monkeypatch) -> None:
    """A row that fails everywhere in the (widened) box makes the compiled solve report infeasible without solving:
    the kept rotation's usual way of making translational keep's first QP infeasible. On every such first QP of the
    filter, the active set itself and DAQP report infeasible too."""
    from aegis_gym.cbf import filter as filter_module

    calls = []

    def recorded(*args):
        calls.append(args)
        return qp.solve_motion_rows(*args)

    monkeypatch.setattr(filter_module, "solve_motion_rows", recorded)
    for case in range(40):
        bodies, obstacles = random_scene(overlapping=bool(case % 2))
        action = np.concatenate([RNG.uniform(-1.0, 1.0, 3), RNG.uniform(-3.0, 3.0, 3), [0.4]])  # a strong kept rotation
        cbf = EllipsoidCBF(mode="translational", margin=0.001)
        cbf.filter_protected(np.zeros(7), bodies, obstacles)
        cbf.filter_protected(action, bodies, obstacles)
    decided = 0
    for packed, count, free, keep, weight, rotation_weight, bound, rate in calls:
        rotation = np.clip(packed[-3:], -bound, bound)
        problem = np.empty(qp._layout_size(free, count))
        qp._stage_problem(packed, count, free, False, rotation, weight, rotation_weight, bound, problem)  # the first QP
        weights, reference, lower, upper, rows, norms, bounds = map(np.array, qp.problem_lists(problem, free, count))
        rows = rows.reshape(count, free)
        if not any(qp._certainly_infeasible(rows, norms, bounds, lower, upper, rate, np.eye(count)[i])
                   for i in range(count)):
            continue
        decided += 1
        y, active, certificate = np.empty(free + count), np.zeros(count), np.zeros(count)
        assert qp._active_set(weights, reference, lower, upper, rows, norms, bounds, rate, y, active,
                              certificate) == qp._INFEASIBLE
        assert qp._daqp(problem, free, count, rate)[2] == "infeasible"
    assert decided >= 5, decided


@pytest.mark.parametrize(("excess", "status"), [(1e-12, "optimal"), (1e-3, "infeasible")])
def test_a_row_fails_everywhere_only_past_what_the_checks_accept(excess: float, status: str) -> None:
    """x₁ ≥ 1 + excess (and x₂ ≥ 0.5) in the box |x| ≤ 1: 1e-12 past the box is within the residual an answer is
    accepted with, 1e-3 is not. The compiled solve and DAQP agree on both."""
    weights, reference, lower, upper = [0.04] * 3, [0.0] * 3, [-1.0] * 3, [1.0] * 3
    rows, norms, bounds = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [0.0, 0.0], [1.0 + excess, 0.5]
    x, _, found, _, solver, _ = solve_rows(weights, reference, lower, upper, rows, norms, bounds, 10.0)
    assert solver == "active_set" and found == status
    assert qp._certainly_infeasible(np.array(rows), np.array(norms), np.array(bounds), np.array(lower),
                                    np.array(upper), 10.0, np.array([1.0, 0.0])) == (status == "infeasible")
    assert qp._daqp(packed_problem(weights, reference, lower, upper, rows, norms, bounds), 3, 2, 10.0)[2] == status
    if status == "optimal":
        assert x == [1.0, 0.5, 0.0]


def test_when_even_no_rotation_is_infeasible_the_fallback_minimises_the_violation() -> None:
    link, obstacle = lever_arm_case(-0.05)  # penetrating: needs 0.1·v_x + 2·s ≤ −0.5, at best −0.1
    action = np.array([0.3, 0.2, 0.0, 0.0, 0.0, 1.0, 0.5])
    safe, report = EllipsoidCBF(mode="translational", rotation_rate=1.0).filter_protected(action, [link], [obstacle])
    assert not report.feasible and report.fallback == "infeasible" and report.intervened
    np.testing.assert_allclose(safe, [-1.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.5], atol=1e-9)  # v_y stays nominal
    assert report.rotation_scale == pytest.approx(0.0, abs=1e-12) and report.binding == (("link5", 0),)


def test_full_mode_row_with_bounds_active_matches_the_reference_and_stays_in_the_box() -> None:
    """A hard push into a close obstacle: the correction saturates translation entries at the box."""
    cbf = EllipsoidCBF()
    position, quat = np.array([0.0, 0.0, 0.92]), matrix_to_quat(GRIPPER_DOWN)
    obstacle = Ellipsoid(center=[0.16, 0.02, 1.0], rotation=axis_angle_to_matrix([0.3, 0.1, 0.2]),
                         semi_axes=[0.05, 0.05, 0.05])
    action = np.array([1.0, -1.0, 1.0, 0.09, -0.09, 0.09, 1.0])  # ≈ 0.9 rad/s per axis
    cbf.filter(np.zeros(7), position, quat, [obstacle])
    z = cbf.virtual_states[0, 0]
    value = barrier(cbf.ee_ellipsoid(position, quat), obstacle, z, pivot=position)
    safe, report = cbf.filter(action, position, quat, [obstacle])
    expected = reference_qp(action, GRIPPER_DOWN, [ReferencePair(value, z)], backend="osqp")  # polished: on the bound
    np.testing.assert_allclose(safe, expected.action, atol=1e-9)
    assert report.intervened and report.feasible and report.solver == "closed_form"
    assert np.any(np.abs(safe[:6]) == 1.0) and np.all(np.abs(safe[:6]) <= 1.0)


# --- translational keep: the certificate the rotation used to break ------------------------------------------


def test_translational_keep_never_lets_the_rotation_break_the_condition() -> None:
    """On random states near an obstacle, ḣ + α(h − margin) ≥ 0 holds at every applied action (rotation included).

    Control: the behaviour before ``rotation="keep"`` — the nominal rotation passed through unchecked whenever the
    translation-only row held — breaks the condition on some of these same states."""
    broken_before, checked = 0, 0
    for _ in range(400):
        cbf = EllipsoidCBF(mode="translational")
        position = RNG.normal(size=3) * 0.05 + [0.0, 0.0, 1.0]
        quat = matrix_to_quat(axis_angle_to_matrix(RNG.normal(size=3) * 0.6) @ GRIPPER_DOWN)
        ee = cbf.ee_ellipsoid(position, quat)
        obstacle = near_obstacle(ee, 0.0, 0.03)
        cbf.filter(np.zeros(7), position, quat, [obstacle])
        z = cbf.virtual_states[0, 0]
        value = barrier(ee, obstacle, z, pivot=position)
        action = np.concatenate([RNG.uniform(-0.3, 0.3, 3), RNG.uniform(-1.0, 1.0, 3), [-1.0]])
        safe, report = cbf.filter(action, position, quat, [obstacle])
        z_dot = z_rate(z, cbf.virtual_states[0, 0], cbf.dt)
        turn = cbf.rotation_rate * value.dh_dtheta  # the model's ḣ per rotation unit
        residual = value.dh_dp @ safe[:3] + turn @ safe[3:6] + value.dh_dz @ z_dot + cbf.alpha * value.h
        assert report.feasible and residual >= -1e-9
        checked += 1
        tangent = value.dh_dz - z * (value.dh_dz @ z)
        translation_only = value.dh_dp @ action[:3] + cbf.k * tangent @ tangent + cbf.alpha * value.h
        broken_before += translation_only >= 0.0 and translation_only + turn @ action[3:6] < -1e-9
    assert checked == 400 and broken_before >= 4


def test_an_undecided_problem_goes_to_daqp_and_a_daqp_failure_stops_the_motion(monkeypatch) -> None:
    """Where the active set leaves a problem undecided, DAQP's answer is applied (``solver == "daqp"``). DAQP raising
    inside an episode is a failed solve, never an exception: the fallback (``fallback == "solver"``), and where its
    relaxed QP fails too, the motion stops."""
    position, quat = np.array([0.0, 0.0, 0.92]), matrix_to_quat(GRIPPER_DOWN)
    obstacles = [Ellipsoid.sphere([0.13, 0.0, 1.0], 0.05), Ellipsoid.sphere([0.0, 0.19, 1.0], 0.05)]  # both 2 cm
    action = np.array([1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    safe, report = EllipsoidCBF().filter(action, position, quat, obstacles)
    assert report.feasible and report.solver == "active_set" and len(report.binding) == 2
    compiled = qp._solve_stages

    def undecided(*args):
        compiled(*args)  # the QP is built
        return qp._UNDECIDED

    monkeypatch.setattr(qp, "_solve_stages", undecided)
    daqp_safe, daqp_report = EllipsoidCBF().filter(action, position, quat, obstacles)
    assert daqp_report.feasible and daqp_report.solver == "daqp" and daqp_report.binding == report.binding
    np.testing.assert_allclose(daqp_safe, safe, rtol=0.0, atol=1e-9)

    def broken(*args, **kwargs):
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(qp.daqp, "solve", broken)
    fallback_safe, fallback_report = EllipsoidCBF().filter(action, position, quat, obstacles)
    # the fallback's relaxed QP goes to the active set: the rows were feasible, so it lands on the same answer
    assert not fallback_report.feasible and fallback_report.fallback == "solver"
    np.testing.assert_allclose(fallback_safe, safe, rtol=0.0, atol=1e-6)
    monkeypatch.setattr(qp, "_solve_layout", lambda *args: qp._UNDECIDED)  # the relaxed QP goes to DAQP as well
    stopped, report = EllipsoidCBF().filter(action, position, quat, obstacles)
    assert not report.feasible and report.fallback == "solver" and report.intervened
    np.testing.assert_array_equal(stopped, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
