"""Reference solvers for the CBF QP, written literally in the paper's coordinates (docs/design.md, "The bounded QP").

The filter eliminates the virtual vector's u_z into one scalar per row and solves in action
coordinates with a closed form (one row) or DAQP (several). This module builds the *same*
problem without those steps — decision u = [u_v (EE frame), u_ω (full mode), u_z (3 per row)],
W = diag(1/25, …, 1 per u_z entry), u_ref = [Rᵀa/gain, a_ω/gain, kμ], the commanded twist
ξ = [gain·R·u_v, gain·u_ω], one row g·(Tξ + d) + μ(I − zzᵀ)u_z + α(h − margin) ≥ 0 per pair, the
action box on ξ and the bound t̂·(u_z − kμ) ≤ max_virtual_rate as general linear constraints —
and hands it to a general solver, rebuilt on every call (how a cvxpy-based implementation runs
per control step). The fallback is written as its definition, two solves: the smallest worst
violation s* (an LP), then the closest action whose rows are violated by at most s*. Tests
compare the filter with it; ``scripts/bench_safety.py`` times it. Not used in the control loop.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from aegis_gym.cbf.barrier import BarrierValue
from aegis_gym.cbf.filter import PAPER_VELOCITY_WEIGHT, ROTATION_RATE

__all__ = ["BACKENDS", "ReferencePair", "ReferenceSolution", "reference_qp"]

BACKENDS = ("clarabel", "osqp", "qpsolvers")
"""cvxpy + Clarabel, cvxpy + OSQP, or qpsolvers + DAQP (dense matrices; feasible problems only)."""


class ReferencePair(NamedTuple):
    """One (protected body, obstacle) row of the reference problem.

    Attributes:
        value: :func:`~aegis_gym.cbf.barrier.barrier` of the body's ellipsoid against the obstacle,
            with ``pivot`` = the body frame's origin.
        z: (3,) the pair's unit virtual vector.
        twist_map: (6, 6) T, or ``None`` for the identity.
        drift: (6,) d, or ``None`` for zero.
    """

    value: BarrierValue
    z: np.ndarray
    twist_map: np.ndarray | None = None
    drift: np.ndarray | None = None


class ReferenceSolution(NamedTuple):
    """The reference answer: the applied action, whether the rows held, the rotation scale, s*."""

    action: np.ndarray
    feasible: bool
    rotation_scale: float
    worst_violation: float


def reference_qp(
    action: np.ndarray,
    ee_rotation: np.ndarray,
    pairs: Sequence[ReferencePair],
    *,
    mode: str = "full",
    rotation: str = "keep",
    alpha: float = 10.0,
    k: float = 10.0,
    gain: float = 0.2,
    margin: float = 0.0,
    action_bound: float = 1.0,
    max_virtual_rate: float = 10.0,
    rotation_rate: float = ROTATION_RATE,
    backend: str = "clarabel",
) -> ReferenceSolution:
    """Solve one control step's QP as the paper writes it (plus box, virtual-rate bound, fallback).

    Args:
        action: (7,) nominal action.
        ee_rotation: (3, 3) end-effector rotation Rᵢ (the frame of u_v).
        pairs: one :class:`ReferencePair` per row.
        mode, rotation, alpha, k, gain, margin, action_bound, max_virtual_rate, rotation_rate: as in
            :class:`~aegis_gym.cbf.filter.EllipsoidCBF` (the model twist's rotation is
            rotation_rate·gain·u_ω, and W weighs u_ω by rotation_rate²/25: the same weights on the twist).
        backend: one of :data:`BACKENDS`. ``"qpsolvers"`` solves only the first QP and raises
            ``RuntimeError`` when it has no answer (a timing reference for feasible steps).

    Returns:
        :class:`ReferenceSolution`.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}")
    action = np.asarray(action, dtype=np.float64)
    full = mode == "full"
    count = len(pairs)
    motion = 6 if full else 3
    kept = np.zeros(3) if full or rotation == "zero" else np.clip(action[3:6], -action_bound, action_bound)
    # ξ = E·u_decision + kept-rotation part; E maps u_v (and u_ω) to the commanded twist; the action is
    # A·u_decision (the model reads its rotation part as rotation_rate rad/s per unit).
    action_of_u = np.zeros((6, motion))
    action_of_u[:3, :3] = gain * ee_rotation
    if full:
        action_of_u[3:, 3:] = gain * np.eye(3)
    twist_of_u = action_of_u.copy()
    twist_of_u[3:] *= rotation_rate
    size = motion + 3 * count
    motion_weights = [PAPER_VELOCITY_WEIGHT] * 3 + [PAPER_VELOCITY_WEIGHT * rotation_rate**2] * (motion - 3)
    weights = np.concatenate([motion_weights, np.ones(3 * count)])
    reference = np.concatenate([ee_rotation.T @ action[:3] / gain, action[3:motion] / gain]
                               + [k * pair.value.dh_dz for pair in pairs])
    rows = np.zeros((count, size))  # rows @ u + constants (+ turns·s) ≥ 0
    constants, turns = np.empty(count), np.empty(count)
    virtual_rows, virtual_bounds = [], []
    for index, pair in enumerate(pairs):
        value, z = pair.value, np.asarray(pair.z, dtype=np.float64)
        gradient = np.concatenate([value.dh_dp, value.dh_dtheta])
        mapped = gradient if pair.twist_map is None else gradient @ pair.twist_map
        rows[index, :motion] = mapped @ twist_of_u
        block = slice(motion + 3 * index, motion + 3 * index + 3)
        tangent = value.dh_dz @ (np.eye(3) - np.outer(z, z))
        rows[index, block] = tangent
        drift = 0.0 if pair.drift is None else float(gradient @ pair.drift)
        constants[index] = drift + alpha * (value.h - margin)
        turns[index] = rotation_rate * float(mapped[3:] @ kept)
        norm = np.linalg.norm(tangent)
        if norm > 0.0:  # t̂·(u_z − kμ) ≤ max_virtual_rate
            virtual_row = np.zeros(size)
            virtual_row[block] = tangent / norm
            virtual_rows.append(virtual_row)
            virtual_bounds.append(max_virtual_rate + k * float(tangent @ value.dh_dz) / norm)
    box = action_of_u if full else action_of_u[:3]  # |actionᵢ| ≤ action_bound for the decided entries
    box_rows = np.hstack([np.vstack([box, -box]), np.zeros((2 * len(box), 3 * count))])
    limits = np.vstack([box_rows] + [row[None] for row in virtual_rows])  # limits @ u ≤ limit_bounds
    limit_bounds = np.concatenate([np.full(len(box_rows), action_bound), virtual_bounds])

    def applied(u: np.ndarray, scale: float) -> np.ndarray:
        commanded = action_of_u @ u[:motion]
        commanded[3:] += scale * kept
        return np.concatenate([commanded, action[6:]])

    if backend == "qpsolvers":
        import qpsolvers

        g_matrix = np.vstack([-rows, limits])
        g_bounds = np.concatenate([constants + turns, limit_bounds])
        u = qpsolvers.solve_qp(np.diag(weights), -weights * reference, g_matrix, g_bounds, solver="daqp")
        if u is None:
            raise RuntimeError("qpsolvers/DAQP found no answer (the qpsolvers backend covers feasible steps only)")
        return ReferenceSolution(applied(u, 1.0), True, 1.0, 0.0)

    solver = _cvxpy_solver(backend)
    scale_weight = PAPER_VELOCITY_WEIGHT * rotation_rate**2 * float(kept @ kept) / gain**2
    u = _solve(weights, reference, rows, constants + turns, limits, limit_bounds, solver)
    if u is not None:
        return ReferenceSolution(applied(u, 1.0), True, 0.0 if rotation == "zero" and not full else 1.0, 0.0)
    reduce = not full and rotation == "keep" and np.any(kept)
    if reduce:  # the rotation becomes s·r, s ∈ [0, 1]: one more variable
        weights_s = np.append(weights, scale_weight)
        reference_s = np.append(reference, 1.0)
        rows_s = np.hstack([rows, turns[:, None]])
        scale_limits = np.zeros((2, size + 1))
        scale_limits[0, -1], scale_limits[1, -1] = 1.0, -1.0  # s ≤ 1, −s ≤ 0
        limits_s = np.vstack([np.hstack([limits, np.zeros((len(limits), 1))]), scale_limits])
        u = _solve(weights_s, reference_s, rows_s, constants, limits_s, np.append(limit_bounds, [1.0, 0.0]), solver)
        if u is not None:
            return ReferenceSolution(applied(u[:size], float(u[size])), True, float(u[size]), 0.0)
        weights, reference, rows, limits = weights_s, reference_s, rows_s, limits_s
        limit_bounds, row_constants = np.append(limit_bounds, [1.0, 0.0]), constants
    else:
        row_constants = constants + turns
    u, worst = _least_violation(weights, reference, rows, row_constants, limits, limit_bounds, solver)
    scale = float(u[size]) if reduce else (0.0 if rotation == "zero" and not full else 1.0)
    return ReferenceSolution(applied(u[:size], scale), False, scale, worst)


def _cvxpy_solver(backend: str) -> str:
    import cvxpy as cp

    return {"clarabel": cp.CLARABEL, "osqp": cp.OSQP}[backend]


def _options(solver: str) -> dict:
    """Tight tolerances: the reference is compared with exact answers to ~1e-6."""
    if solver == "OSQP":
        return {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": True, "max_iter": 200_000}
    return {"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11, "tol_feas": 1e-11}


def _solve(weights, reference, rows, constants, limits, limit_bounds, solver) -> np.ndarray | None:
    """min Σ w(u − u_ref)² s.t. rows·u + constants ≥ 0, limits·u ≤ limit_bounds; None when infeasible."""
    import cvxpy as cp

    u = cp.Variable(len(weights))
    problem = cp.Problem(cp.Minimize(cp.sum(cp.multiply(weights, cp.square(u - reference)))),
                         [rows @ u + constants >= 0.0, limits @ u <= limit_bounds])
    with warnings.catch_warnings():  # "may be inaccurate" at these tolerances: the status says it
        warnings.simplefilter("ignore")
        problem.solve(solver=solver, **_options(solver))
    if problem.status not in ("optimal", "optimal_inaccurate"):
        return None
    return np.asarray(u.value)


def _least_violation(weights, reference, rows, constants, limits, limit_bounds, solver) -> tuple[np.ndarray, float]:
    """The fallback by its definition: s* = min worst violation (LP), then the closest u with violation ≤ s*."""
    import cvxpy as cp

    u, s = cp.Variable(len(weights)), cp.Variable()
    feasible = [rows @ u + constants + s >= 0.0, limits @ u <= limit_bounds, s >= 0.0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cp.Problem(cp.Minimize(s), feasible).solve(solver=solver, **_options(solver))
        worst = float(s.value)
        problem = cp.Problem(cp.Minimize(cp.sum(cp.multiply(weights, cp.square(u - reference)))),
                             [rows @ u + constants + worst * (1.0 + 1e-9) + 1e-10 >= 0.0, limits @ u <= limit_bounds])
        problem.solve(solver=solver, **_options(solver))
    return np.asarray(u.value), worst
