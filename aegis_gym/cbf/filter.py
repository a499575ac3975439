"""The CBF safety filter: the smallest change of a nominal OSC_POSE action that keeps ḣ + α(h − margin) ≥ 0.

Frames and units (DESIGN.md §5):

- ``action[0:3]`` is the end-effector translation command in the world (= robot base) frame,
  ``action[3:6]`` the axis-angle rotation command in the world frame, ``action[6]`` the gripper.
- The model treats one action unit as 1 m/s (translation) and 1 rad/s (rotation): ṗ = gain·R·u_v
  and the applied action is gain·R·u_v, so ṗ equals the action; likewise ω = gain·u_ω = the
  rotation action. Here u_v is the QP's velocity in the EE frame (DESIGN) and u_ω is taken in the
  **world** frame, the frame OSC_POSE reads: the row is gain·ζ·u_ω and the rotation sent to the
  controller is gain·u_ω, with no frame change. DESIGN's ζ is the gradient for a world-frame
  rotation (checked by finite differences), so DESIGN's row ζRᵢu_ω (u_ω in the EE frame) together
  with its applied gain·u_ω (read as world frame) disagree unless Rᵢ = I. Because W is isotropic
  on u_ω, the other consistent choice (EE-frame u_ω, applied gain·Rᵢu_ω) gives the same action.
- The controller rotates about the end-effector site, not about the ellipsoid centre (offset
  0.08 m), so the rotation row is ζ + ℓ × η with ℓ = R·offset (see :mod:`aegis_gym.cbf.barrier`).
- The virtual vector z of each obstacle is in the world frame.

The QP (decision u = [u_v, u_ω, u_z], weights W = diag(1/25 ×6, 1 ×3)) is solved in action
coordinates x = [Δp-command, ω-command, u_z]: W becomes diag(w ×6, 1 ×3) with
w = 1/(25·gain²) (= 1 at the default gain 0.2) and the constraint row is
c = [η, ζ + ℓ × η, (I − zzᵀ)μ], so ``c·x + α(h − margin) ≥ 0``, x_ref = [action[0:6], kμ]. One
obstacle: the weighted projection onto that half-space, x = x_ref + λW⁻¹c,
λ = max(0, −(c·x_ref + α(h − margin))) / (cᵀW⁻¹c). Several obstacles: one row each, solved by
DAQP through qpsolvers, with OSQP as a second try. If neither returns an answer that satisfies
the rows (infeasible rows, solver failure) or the step overflows, the fallback stops translation
and rotation, keeps the gripper command, lets z keep climbing and reports ``feasible=False``.
Translational mode drops the rotation block (x = [translation, u_z]).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
import qpsolvers

from aegis_gym.cbf.barrier import barrier_terms, shape_entries
from aegis_gym.geometry import Ellipsoid
from aegis_gym.geometry._checks import finite_array, positive_float, value_text
from aegis_gym.geometry.rotations import quat_to_matrix_entries

__all__ = ["DEFAULT_EE_OFFSET", "DEFAULT_EE_SEMI_AXES", "MODES", "EllipsoidCBF", "FilterReport"]

MODES = ("full", "translational")
DEFAULT_EE_SEMI_AXES = (0.06, 0.12, 0.11)
DEFAULT_EE_OFFSET = (0.0, 0.0, -0.08)
DESIGN_VELOCITY_WEIGHT = 1.0 / 25.0
"""DESIGN's weight on u_v and u_ω (the weight on u_z is 1)."""

QUAT_NORM_TOLERANCE = 1e-3
"""Accepted |‖q‖² − 1| of ``ee_quat`` (it is normalised before use)."""

_RESIDUAL_TOLERANCE = 1e-7
"""A solver's answer counts as feasible when every row holds to this (times 1 + |αh|)."""


@dataclass(slots=True)
class FilterReport:
    """What one filter step did.

    Attributes:
        h: (k,) barrier value per obstacle before the step (metres; ≥ 0 means separated).
        h_min: smallest entry of ``h`` (``inf`` without obstacles).
        intervened: the safe action differs from the nominal one (a row was active, or the fallback).
        feasible: the QP was solved; False means the fallback (translation and rotation
            stopped, gripper kept) was applied.
        solve_us: wall time of the whole step (barrier, QP, virtual-state update), microseconds.
        correction_norm: ‖safe_action − action‖.
    """

    h: np.ndarray
    h_min: float
    intervened: bool
    feasible: bool
    solve_us: float
    correction_norm: float


class EllipsoidCBF:
    """Ellipsoid-vs-ellipsoid control-barrier-function filter for 7-D OSC_POSE actions.

    Args:
        mode: ``"full"`` (translation and rotation are decision variables) or
            ``"translational"`` (only translation; the rotation command is zeroed while the
            filter intervenes and passed through otherwise).
        alpha: class-K gain α of ḣ + αh ≥ 0 (1/s, > 0).
        k: gain of the virtual vector's reference u_z = kμ, which climbs toward max h (≥ 0).
        gain: controller units per QP velocity unit (action = gain·R·u_v), > 0.
        dt: control period used to integrate z (s, > 0).
        ee_semi_axes: semi-axes of the EE ellipsoid in the EE frame (m).
        ee_offset: centre of the EE ellipsoid in the EE frame (m).
        margin: clearance (m, ≥ 0): the rows are ḣ + α(h − margin) ≥ 0, so h settles at or
            above ``margin``. DESIGN uses 0; a millimetre or two absorbs the second-order error of
            a 0.05 s step with fast rotation, which the continuous-time condition ignores.

    Each obstacle keeps its own z between calls, keyed by its position in the list; all are
    re-initialised (z = direction from the EE ellipsoid's centre to the obstacle's, or +x if
    they coincide) when the number of obstacles changes, and cleared by :meth:`reset`.

    Example:
        >>> cbf = EllipsoidCBF(mode="translational")
        >>> wall = Ellipsoid.sphere([0.2, 0.0, 1.0], 0.1)
        >>> push = np.array([1.0, 0, 0, 0, 0, 0, -1.0])  # straight at the obstacle
        >>> gripper_down = np.array([1.0, 0, 0, 0])  # EE ellipsoid centre 0.08 m above the site
        >>> safe, report = cbf.filter(push, np.array([0.0, 0.0, 0.92]), gripper_down, [wall])
        >>> round(float(report.h[0]), 6), report.intervened  # gap 0.2 − 0.06 − 0.1
        (0.04, True)
        >>> safe.round(6).tolist()  # approach speed cut to α·h = 0.4; gripper kept
        [0.4, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
    """

    def __init__(
        self,
        mode: str = "full",
        alpha: float = 10.0,
        k: float = 10.0,
        gain: float = 0.2,
        dt: float = 0.05,
        ee_semi_axes: tuple[float, float, float] = DEFAULT_EE_SEMI_AXES,
        ee_offset: tuple[float, float, float] = DEFAULT_EE_OFFSET,
        margin: float = 0.0,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}; got {mode!r}")
        self.mode = mode
        self.alpha = positive_float("alpha", alpha)
        self.k = positive_float("k", k, allow_zero=True)
        self.gain = positive_float("gain", gain)
        self.dt = positive_float("dt", dt)
        semi_axes = finite_array("ee_semi_axes", ee_semi_axes, (3,))
        if np.any(semi_axes <= 0.0):
            raise ValueError(f"ee_semi_axes must be > 0; got {value_text(semi_axes)}")
        self.ee_semi_axes = semi_axes
        self.ee_offset = finite_array("ee_offset", ee_offset, (3,))
        self.margin = positive_float("margin", margin, allow_zero=True)
        self._inv_semi_axes = tuple((1.0 / semi_axes).tolist())
        self._offset = tuple(self.ee_offset.tolist())
        self._inv_weight = 1.0 / (DESIGN_VELOCITY_WEIGHT / self.gain**2)
        self._full = mode == "full"
        self._z: list[tuple[float, float, float] | None] = []
        self._constants: list[tuple[Ellipsoid, tuple[float, ...], tuple[float, ...]]] = []

    def reset(self) -> None:
        """Forget every obstacle's virtual vector (start of an episode)."""
        self._z = []
        self._constants = []

    @property
    def virtual_states(self) -> np.ndarray:
        """(k, 3) current z per obstacle (NaN rows for obstacles not seen yet)."""
        return np.array([(math.nan,) * 3 if z is None else z for z in self._z]).reshape(-1, 3)

    def ee_ellipsoid(self, ee_pos: np.ndarray, ee_quat: np.ndarray) -> Ellipsoid:
        """The EE ellipsoid at a pose (for logging; the hot path does not build it)."""
        return Ellipsoid.attached(ee_pos, ee_quat, self.ee_semi_axes, self.ee_offset)

    def filter(
        self, action: np.ndarray, ee_pos: np.ndarray, ee_quat: np.ndarray, obstacles: list[Ellipsoid]
    ) -> tuple[np.ndarray, FilterReport]:
        """Return the safe action and a :class:`FilterReport`.

        Args:
            action: (7,) nominal OSC_POSE action (see the module docstring for frames).
            ee_pos: (3,) end-effector site position, world frame.
            ee_quat: (4,) end-effector orientation ``(x, y, z, w)``, unit norm.
            obstacles: obstacle ellipsoids; empty ⇒ the action is returned unchanged.

        Raises:
            ValueError: wrong shapes, non-finite numbers, a non-unit quaternion or an obstacle
                that is not an :class:`Ellipsoid`. A failed or infeasible QP, or a numerical
                overflow inside the step, is never raised: it is reported with ``feasible=False``.
        """
        start = time.perf_counter()
        action = np.asarray(action, dtype=np.float64)
        ee_pos = np.asarray(ee_pos, dtype=np.float64)
        ee_quat = np.asarray(ee_quat, dtype=np.float64)
        if action.shape != (7,) or ee_pos.shape != (3,) or ee_quat.shape != (4,):
            _raise_shape(action, ee_pos, ee_quat)
        nominal, position, quat = action.tolist(), ee_pos.tolist(), ee_quat.tolist()
        if not math.isfinite(sum(nominal) + sum(position) + sum(quat)):  # cheap screen, exact check if it trips
            _require_finite(action, ee_pos, ee_quat)
        count = len(obstacles)
        if count != len(self._z):
            self._z = [None] * count
            self._constants = []
        if count == 0:
            return action.copy(), FilterReport(np.zeros(0), math.inf, False, True, _elapsed_us(start), 0.0)

        qx, qy, qz, qw = quat
        norm_sq = qx * qx + qy * qy + qz * qz + qw * qw
        if not abs(norm_sq - 1.0) <= QUAT_NORM_TOLERANCE:
            raise ValueError(f"ee_quat must be a unit quaternion (x, y, z, w); got {quat} (squared norm {norm_sq:.6g})")
        rotation = quat_to_matrix_entries(qx, qy, qz, qw, norm_sq)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rotation
        o0, o1, o2 = self._offset
        lever = (r00 * o0 + r01 * o1 + r02 * o2, r10 * o0 + r11 * o1 + r12 * o2, r20 * o0 + r21 * o1 + r22 * o2)
        px, py, pz = position
        center = (px + lever[0], py + lever[1], pz + lever[2])

        rows = []
        for index, obstacle in enumerate(obstacles):
            obstacle_center, obstacle_shape = self._obstacle_constants(index, obstacle)
            z = self._z[index]
            if z is None:
                z = _unit((obstacle_center[0] - center[0], obstacle_center[1] - center[1], obstacle_center[2] - center[2]))
            try:
                terms = barrier_terms(rotation, self._inv_semi_axes, center, obstacle_center, obstacle_shape, z, lever)
            except ZeroDivisionError:  # degenerate floats (an obstacle far below float resolution): no usable row
                terms = (math.nan,) * 10
            mu_z = terms[7] * z[0] + terms[8] * z[1] + terms[9] * z[2]
            tangent = (terms[7] - mu_z * z[0], terms[8] - mu_z * z[1], terms[9] - mu_z * z[2])
            rows.append((terms, z, tangent))

        if count == 1:
            safe, z_rates, intervened, feasible = self._project(nominal, rows[0])
        else:
            safe, z_rates, intervened, feasible = self._solve_qp(nominal, rows)
        h_values = [row[0][0] for row in rows]
        if not math.isfinite(sum(safe) + sum(h_values)) and not all(map(math.isfinite, h_values + safe)):
            safe, z_rates, intervened, feasible = self._fallback(nominal, rows)
        dt = self.dt
        for index, ((_, z, tangent), rate) in enumerate(zip(rows, z_rates)):
            step = dt * rate
            z_next = (z[0] + step * tangent[0], z[1] + step * tangent[1], z[2] + step * tangent[2])
            self._z[index] = _unit(z_next) if math.isfinite(sum(z_next)) else z
        correction = math.dist(safe, nominal) if intervened else 0.0
        report = FilterReport(np.array(h_values), min(h_values), intervened, feasible, _elapsed_us(start), correction)
        return np.array(safe), report

    def _obstacle_constants(self, index: int, obstacle: Ellipsoid) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(pⱼ, Q̄ⱼ² entries), recomputed only when a different object sits at this list position."""
        if index < len(self._constants) and self._constants[index][0] is obstacle:
            return self._constants[index][1], self._constants[index][2]
        if not isinstance(obstacle, Ellipsoid):
            raise ValueError(f"obstacles[{index}] must be an Ellipsoid; got {type(obstacle).__name__}")
        entry = (obstacle, tuple(obstacle.center.tolist()), shape_entries(obstacle))
        if index < len(self._constants):
            self._constants[index] = entry
        else:
            self._constants.append(entry)
        return entry[1], entry[2]

    def _residual(self, nominal: list[float], row: tuple) -> float:
        """c·x_ref + αh of one row: ≥ 0 means the nominal action already satisfies it."""
        (h, n0, n1, n2, k0, k1, k2, *_), _, (t0, t1, t2) = row
        residual = n0 * nominal[0] + n1 * nominal[1] + n2 * nominal[2] + self.k * (t0 * t0 + t1 * t1 + t2 * t2)
        if self._full:
            residual += k0 * nominal[3] + k1 * nominal[4] + k2 * nominal[5]
        return residual + self.alpha * (h - self.margin)

    def _project(self, nominal: list[float], row: tuple) -> tuple[list[float], list[float], bool, bool]:
        """Closed-form weighted projection of x_ref onto the single half-space c·x + αh ≥ 0."""
        residual = self._residual(nominal, row)
        if residual >= 0.0:
            return nominal, [self.k], False, True
        (_, n0, n1, n2, k0, k1, k2, *_), _, (t0, t1, t2) = row
        v0, v1, v2, w0, w1, w2, grip = nominal
        inv_weight = self._inv_weight
        norm_sq = n0 * n0 + n1 * n1 + n2 * n2
        if self._full:
            norm_sq += k0 * k0 + k1 * k1 + k2 * k2
        lam = -residual / (inv_weight * norm_sq + t0 * t0 + t1 * t1 + t2 * t2)
        scale = lam * inv_weight
        if self._full:
            rotation = [w0 + scale * k0, w1 + scale * k1, w2 + scale * k2]
        else:
            rotation = [0.0, 0.0, 0.0]
        return [v0 + scale * n0, v1 + scale * n1, v2 + scale * n2, *rotation, grip], [self.k + lam], True, True

    def _solve_qp(self, nominal: list[float], rows: list[tuple]) -> tuple[list[float], list[float], bool, bool]:
        """Several rows: a dense QP in x = [translation, (rotation,) u_z per obstacle]."""
        count = len(rows)
        if all(self._residual(nominal, row) >= 0.0 for row in rows):
            return nominal, [self.k] * count, False, True
        motion = 6 if self._full else 3
        size = motion + 3 * count
        constraint = np.zeros((count, size))
        bound = np.empty(count)
        reference = np.empty(size)
        reference[:motion] = nominal[:motion]
        for index, (terms, _, tangent) in enumerate(rows):
            constraint[index, :motion] = terms[1:1 + motion]
            constraint[index, motion + 3 * index: motion + 3 * index + 3] = tangent
            reference[motion + 3 * index: motion + 3 * index + 3] = [self.k * value for value in terms[7:10]]
            bound[index] = self.alpha * (terms[0] - self.margin)
        weights = np.concatenate([np.full(motion, 1.0 / self._inv_weight), np.ones(3 * count)])
        solution = _solve_rows(np.diag(weights), -weights * reference, -constraint, bound)
        if solution is None:
            return self._fallback(nominal, rows)
        translation_rotation = solution[:motion].tolist() + ([] if self._full else [0.0, 0.0, 0.0])
        # ż = (I − zzᵀ)u_z; the part of u_z along the tangent row is what moves z.
        rates = []
        for index, (_, _, tangent) in enumerate(rows):
            u_z = solution[motion + 3 * index: motion + 3 * index + 3]
            tangent_sq = sum(value * value for value in tangent)
            rates.append(float(u_z @ tangent) / tangent_sq if tangent_sq > 0.0 else self.k)
        return translation_rotation + [nominal[6]], rates, True, True

    def _fallback(self, nominal: list[float], rows: list[tuple]) -> tuple[list[float], list[float], bool, bool]:
        """Infeasible or failed solve: stop translation and rotation, keep the gripper, z keeps climbing."""
        return [0.0] * 6 + [nominal[6]], [self.k] * len(rows), True, False


def _solve_rows(weights: np.ndarray, linear: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray | None:
    """min ½xᵀPx + qᵀx s.t. Gx ≤ h with DAQP, then OSQP; None unless an answer satisfies the rows."""
    for solver, options in (("daqp", {}), ("osqp", {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True})):
        try:
            with warnings.catch_warnings():  # an infeasible step is reported in FilterReport, not logged
                warnings.simplefilter("ignore")
                x = qpsolvers.solve_qp(weights, linear, g, h, solver=solver, **options)
        except Exception:  # noqa: BLE001 - a solver crash is one more reason to try the next one
            x = None
        if x is not None and np.all(np.isfinite(x)) and np.all(g @ x <= h + _RESIDUAL_TOLERANCE * (1.0 + np.abs(h))):
            return x
    return None


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    norm = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if not norm > 0.0:
        return (1.0, 0.0, 0.0)
    return (v[0] / norm, v[1] / norm, v[2] / norm)


def _elapsed_us(start: float) -> float:
    return (time.perf_counter() - start) * 1e6


def _raise_shape(action: np.ndarray, ee_pos: np.ndarray, ee_quat: np.ndarray) -> None:
    for name, value, shape in (("action", action, (7,)), ("ee_pos", ee_pos, (3,)), ("ee_quat", ee_quat, (4,))):
        if value.shape != shape:
            raise ValueError(f"{name} must have shape {shape}; got shape {value.shape}")


def _require_finite(action: np.ndarray, ee_pos: np.ndarray, ee_quat: np.ndarray) -> None:
    for name, value in (("action", action), ("ee_pos", ee_pos), ("ee_quat", ee_quat)):
        if not np.isfinite(value).all():
            raise ValueError(f"{name} must be finite; got {value.tolist()}")
