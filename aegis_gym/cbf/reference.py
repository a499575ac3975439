"""Reference solvers for the CBF QP, written literally in DESIGN.md §5's coordinates.

The filter solves the QP in action coordinates with a closed form (one obstacle) or DAQP
(several). This module builds the *same* problem the way DESIGN writes it — decision
u = [u_v (EE frame), u_ω, u_z per obstacle], W = diag(1/25 ×6, 1 ×3 per obstacle),
u_ref = [Rᵀa/gain, a_ω/gain, kμ] — and hands it to a general solver, rebuilt on every call
(how a cvxpy-based implementation runs per control step). Tests compare the filter with it;
``scripts/bench_safety.py`` times it. Not used in the control loop.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from aegis_gym.cbf.barrier import BarrierValue
from aegis_gym.cbf.filter import DESIGN_VELOCITY_WEIGHT

__all__ = ["design_qp"]


def design_qp(
    action: np.ndarray,
    ee_rotation: np.ndarray,
    values: Sequence[BarrierValue],
    virtual_states: Sequence[np.ndarray],
    *,
    mode: str = "full",
    alpha: float = 10.0,
    k: float = 10.0,
    gain: float = 0.2,
    margin: float = 0.0,
    backend: str = "cvxpy",
) -> np.ndarray:
    """Solve DESIGN's QP for one control step and return the applied action (7,).

    Args:
        action: (7,) nominal action.
        ee_rotation: (3, 3) end-effector rotation Rᵢ.
        values: per obstacle, :func:`~aegis_gym.cbf.barrier.barrier` evaluated with
            ``pivot`` = the end-effector site (the rotation gradient the controller sees).
        virtual_states: per obstacle, the unit vector z.
        mode: ``"full"`` or ``"translational"`` (rotation zeroed when the QP changes the action).
        alpha, k, gain, margin: as in :class:`~aegis_gym.cbf.filter.EllipsoidCBF`.
        backend: ``"cvxpy"`` (cvxpy + OSQP, problem rebuilt each call) or ``"qpsolvers"``
            (dense matrices, DAQP).

    Returns:
        The applied action [gain·R·u_v, gain·u_ω (or 0), gripper].
    """
    action = np.asarray(action, dtype=np.float64)
    full = mode == "full"
    motion = 6 if full else 3
    count = len(values)
    size = motion + 3 * count
    reference = np.concatenate([ee_rotation.T @ action[:3] / gain, action[3:motion] / gain]
                               + [k * value.dh_dz for value in values])
    rows = np.zeros((count, size))
    bounds = np.array([alpha * (value.h - margin) for value in values])
    for index, (value, z) in enumerate(zip(values, virtual_states)):
        rows[index, :3] = gain * value.dh_dp @ ee_rotation
        if full:
            rows[index, 3:6] = gain * value.dh_dtheta
        rows[index, motion + 3 * index: motion + 3 * index + 3] = value.dh_dz @ (np.eye(3) - np.outer(z, z))
    if np.all(rows @ reference + bounds >= 0.0):
        return action.copy()
    weights = np.concatenate([np.full(motion, DESIGN_VELOCITY_WEIGHT), np.ones(3 * count)])
    if backend == "cvxpy":
        import cvxpy as cp

        u = cp.Variable(size)
        problem = cp.Problem(cp.Minimize(cp.sum(cp.multiply(weights, cp.square(u - reference)))),
                             [rows @ u + bounds >= 0.0])
        problem.solve(solver=cp.OSQP, eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=100000)
        solution = np.asarray(u.value)
    elif backend == "qpsolvers":
        import qpsolvers

        solution = qpsolvers.solve_qp(np.diag(weights), -weights * reference, -rows, bounds, solver="daqp")
    else:
        raise ValueError(f"backend must be 'cvxpy' or 'qpsolvers'; got {backend!r}")
    rotation = gain * solution[3:6] if full else np.zeros(3)
    return np.concatenate([gain * ee_rotation @ solution[:3], rotation, action[6:]])
