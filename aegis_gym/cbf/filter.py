"""The CBF safety filter: the smallest change of a nominal OSC_POSE action, inside the action box, that keeps
ḣ + α(h − margin) ≥ 0 for every (protected ellipsoid, obstacle) pair (docs/design.md).

Frames and units:

- ``action[0:3]`` is the end-effector (EE) translation command and ``action[3:6]`` the
  axis-angle rotation command, both in the world (= robot base) frame; ``action[6]`` is the
  gripper, passed through. The model reads the commanded EE twist as ξ = [action[0:3],
  r·action[3:6]]: one unit = 1 m/s and r = ``rotation_rate`` rad/s. OSC_POSE moves its target
  0.05 m or 0.5 rad per unit and step (0.05 s), so r = 10 rad/s is the rotation that matches the
  translation's 1 m/s; measured in SafeLIBERO, the EE follows at ≈ 0.25 m/s and ≈ 2.3 rad/s per
  unit, so both are conservative by the same factor ≈ 4. The paper's model (r = 1) treats the
  rotation as 10 times weaker than it is and under-predicts how fast a rotation moves the gripper
  and the arm into an obstacle (docs/design.md, "The rotation rate"). The ``gain`` only sets the
  QP's weights, see below.
- A :class:`ProtectedEllipsoid` k is rigidly attached to a robot frame F; its lever
  ℓ_k = c_k − p_F is the vector from F's origin to the ellipsoid's centre (world frame). F's
  world twist is the affine map [v_F; ω_F] = T_k ξ + d_k (T_k = I, d_k = 0 for the gripper and a
  carried object, which ride on the EE site).
- Every pair has its own virtual unit vector z (world frame), kept between calls.

Rows. With η, ζ, μ the gradients of h (:mod:`aegis_gym.cbf.barrier`) and g = [η, ζ + ℓ × η]:

    ḣ = g·(T ξ + d) + μ·ż,   ż = (I − zzᵀ)u_z,

so the row is (gT)·ξ + t·u_z + g·d + α(h − margin) ≥ 0 with the tangent t = (I − zzᵀ)μ.

The QP (the paper's weights, on the model twist: in action coordinates w = 1/(25·gain²) on each
translation entry, w·r² on each rotation entry (r = ``rotation_rate``), 1 on u_z; reference
x_ref = nominal action, u_z,ref = kμ). The three entries of u_z enter only their
own row, so u_z = kμ + σ·t/‖t‖ + (a part orthogonal to t that stays at its reference at no cost):
one scalar σ per row, weight 1, with t·u_z = k‖t‖² + ‖t‖σ. The decision is y = [motion, σ₁…σₘ]:

    min w‖x − x_ref‖² + Σσᵢ²   s.t.   cᵢ·x + ‖tᵢ‖σᵢ + βᵢ ≥ 0,   |xⱼ| ≤ action_bound,   0 ≤ σᵢ ≤ max_virtual_rate

with cᵢ the motion part of gᵢTᵢ and βᵢ = gᵢ·dᵢ + α(hᵢ − margin) + k‖tᵢ‖² (+ the known rotation
term in translational mode). σᵢ ≥ 0 never binds (the row only pushes σ up); the upper bound keeps
the virtual vector's extra turn below ``max_virtual_rate``·dt rad per step, so a row whose
tangent is ~0 is a hard row rather than one satisfied by an unbounded swing of z. Then
z ← normalise(z + dt·(k + σ/‖t‖)·t). One row: the exact breakpoint solution; several: a compiled
dual active-set method, with DAQP as its second opinion (:mod:`aegis_gym.cbf.qp`). The executed
action is the QP's own answer: no clip afterwards.

Modes. ``"full"``: x = the six motion entries. ``"translational"``: x = translation only and the
rotation is ``rotation="zero"`` (the paper's authors' behaviour: the rotation command is zeroed
on every step the filter sees an obstacle) or ``"keep"`` (default): the nominal rotation, clipped
to the box, is applied and enters every row as a known term. If the kept rotation makes the rows
infeasible, it is reduced: the QP is solved again with the rotation s·r, s ∈ [0, 1] a decision
variable weighted like the rotation it removes (w‖r‖²(1 − s)²), so s is cut only as far as
needed; ``rotation_scale`` reports s.

Fallback (``feasible=False``, never an exception). When no action in the box satisfies every
row, the filter applies the box action that minimises the worst row violation and, among those,
is closest to the nominal, by its definition in two stages: an LP for the smallest worst
violation s* (:func:`~aegis_gym.cbf.qp.least_violation`), then the QP with every row relaxed by
s*. In translational keep mode the rotation scale is a variable of the fallback too. If the rows are not finite (a numerical overflow) or
the solver fails, the filter stops the motion (zero translation and rotation, gripper kept).
``fallback`` in the report says which.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from operator import is_, mul
from typing import NamedTuple

import numba
import numpy as np

from aegis_gym.cbf.barrier import pair_h, pair_terms, shape_entries
from aegis_gym.cbf.qp import least_violation, problem_lists, solve_motion_rows, solve_rows
from aegis_gym.geometry import Ellipsoid
from aegis_gym.checks import count, finite_array, positive_float, value_text
from aegis_gym.geometry.rotations import quat_to_matrix_entries

__all__ = [
    "DEFAULT_EE_OFFSET",
    "DEFAULT_EE_SEMI_AXES",
    "FALLBACKS",
    "GRIPPER",
    "MODES",
    "ROTATIONS",
    "EllipsoidCBF",
    "FilterReport",
    "ProtectedBodies",
    "ProtectedEllipsoid",
]

MODES = ("full", "translational")
ROTATIONS = ("keep", "zero")
FALLBACKS = ("none", "infeasible", "solver", "numerical")
"""``FilterReport.fallback``: none, the rows are infeasible in the box, the solver failed, non-finite rows."""

GRIPPER = "gripper"
"""Name of the EE ellipsoid's protected body (what :meth:`EllipsoidCBF.filter` protects)."""

DEFAULT_EE_SEMI_AXES = (0.06, 0.12, 0.11)
DEFAULT_EE_OFFSET = (0.0, 0.0, -0.08)
ROTATION_RATE = 10.0
"""rad/s per rotation action unit: OSC_POSE's 0.5 rad per unit and 0.05 s step (the translation's 1 m/s is 0.05 m per step)."""
PAPER_VELOCITY_WEIGHT = 1.0 / 25.0
"""The paper's weight on u_v and u_ω (the weight on u_z is 1)."""

_RELAXATION_TOLERANCE = 1e-9
"""Slack (relative) added to the least worst violation s* when the fallback's QP relaxes the rows by it."""
_BINDING_TOLERANCE = 1e-7
"""A fallback row binds when its violation is within this (relative) of the least worst violation."""
"""ρ, the price per unit of the fallback's common slack (far above any row multiplier)."""

QUAT_NORM_TOLERANCE = 1e-3
"""Accepted |‖q‖² − 1| of ``ee_quat`` (it is normalised before use)."""

_GRIPPER_ONLY = (GRIPPER,)
_IDENTITY_TWIST = np.eye(6)[None]
_NO_DRIFT = np.zeros((1, 6))


class _Outcome(NamedTuple):
    """How the QP stage ended (the report's fields)."""

    intervened: bool
    feasible: bool
    rows_used: int
    fallback: str
    rotation_scale: float
    clipped: bool
    solver: str


_new = tuple.__new__
"""Builds the named tuples above without their generated ``__new__`` (a third of the cost, on the hot path)."""

_PASSED = _Outcome(False, True, 0, "none", 1.0, False, "none")
_PROJECTED = _Outcome(True, True, 1, "none", 1.0, False, "closed_form")



@dataclass(frozen=True, eq=False)
class ProtectedEllipsoid:
    """An ellipsoid rigidly attached to a robot frame F, protected against every obstacle.

    Attributes:
        name: unique name (keys the virtual vectors and the report), e.g. ``"gripper"``, ``"link5"``.
        ellipsoid: the ellipsoid at the current pose, world frame.
        lever: (3,) ℓ = centre − F's origin, world frame (m).
        twist_map: (6, 6) T with [v_F; ω_F] = T·ξ (ξ = commanded EE twist, world frame);
            ``None`` = identity (the gripper and a carried object ride on the EE site).
        drift: (6,) d, F's world twist not driven by the action (e.g. the arm's posture
            null-space motion), in the model's units (m/s, rad/s); ``None`` = zero.

    Raises:
        ValueError: an empty name, an ``ellipsoid`` that is not an :class:`Ellipsoid`, or a
            ``lever``/``twist_map``/``drift`` of the wrong shape or with non-finite entries.

    Example:
        >>> local = Ellipsoid.sphere([0.0, 0.0, 0.12], 0.04)  # a bowl 12 cm along the EE z axis
        >>> bowl = ProtectedEllipsoid.attached("carried_object", local, [0.5, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0])
        >>> np.round(bowl.ellipsoid.center, 12).tolist(), np.round(bowl.lever, 12).tolist()
        ([0.5, 0.0, 0.88], [0.0, 0.0, -0.12])
    """

    name: str
    ellipsoid: Ellipsoid
    lever: np.ndarray
    twist_map: np.ndarray | None = None
    drift: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string; got {self.name!r}")
        if not isinstance(self.ellipsoid, Ellipsoid):
            raise ValueError(f"ellipsoid must be an Ellipsoid; got {type(self.ellipsoid).__name__}")
        lever = _frozen(finite_array("lever", self.lever, (3,)))
        twist_map = None if self.twist_map is None else _frozen(finite_array("twist_map", self.twist_map, (6, 6)))
        drift = None if self.drift is None else _frozen(finite_array("drift", self.drift, (6,)))
        object.__setattr__(self, "lever", lever)
        object.__setattr__(self, "twist_map", twist_map)
        object.__setattr__(self, "drift", drift)

    @classmethod
    def trusted(
        cls,
        name: str,
        ellipsoid: Ellipsoid,
        lever: np.ndarray,
        twist_map: np.ndarray | None = None,
        drift: np.ndarray | None = None,
    ) -> ProtectedEllipsoid:
        """A protected body from values already known to be valid (finite, of the right shapes), unchecked.

        For a wrapper's hot path, where the values come from the simulator and a validated
        ellipsoid; the arrays are used as given (not copied), so the caller must not change them.
        """
        body = object.__new__(cls)
        for field_name, value in (("name", name), ("ellipsoid", ellipsoid), ("lever", lever),
                                  ("twist_map", twist_map), ("drift", drift)):
            object.__setattr__(body, field_name, value)
        return body

    @classmethod
    def attached(
        cls,
        name: str,
        local: Ellipsoid,
        position: np.ndarray,
        quat_xyzw: np.ndarray,
        twist_map: np.ndarray | None = None,
        drift: np.ndarray | None = None,
    ) -> ProtectedEllipsoid:
        """The protected body of an ellipsoid given in F's coordinates, with F at ``position``, ``quat_xyzw``.

        The world ellipsoid is ``local.from_frame(position, quat_xyzw)`` and the lever R·``local.center``.
        """
        ellipsoid = local.from_frame(position, quat_xyzw)
        return cls(name, ellipsoid, ellipsoid.center - finite_array("position", position, (3,)), twist_map, drift)


class ProtectedBodies(NamedTuple):
    """K protected bodies as stacked arrays: the form :meth:`EllipsoidCBF.filter_protected` builds its rows from.

    What a list of :class:`ProtectedEllipsoid` becomes inside the filter, and what a wrapper can fill
    straight from the simulator's arrays without one object per body (the hot path). Unchecked: the
    values must be finite, of these shapes and dtype float64, the rotations orthonormal and the
    semi-axes positive (as :meth:`ProtectedEllipsoid.trusted`).

    Attributes:
        names: the K unique names.
        centers: (K, 3) ellipsoid centres, world frame.
        rotations: (K, 3, 3) ellipsoid rotations.
        semi_axes: (K, 3) semi-axes (m).
        levers: (K, 3) ℓ = centre − the frame's origin.
        twist_maps: (K, 6, 6) T (the identity for a body riding on the EE site).
        drifts: (K, 6) d (zeros where none).

    Example:
        >>> bowl = ProtectedEllipsoid("carried_object", Ellipsoid.sphere([0.5, 0.0, 0.88], 0.04), [0.0, 0.0, -0.12])
        >>> bodies = ProtectedBodies.stack([bowl])
        >>> bodies.names, bodies.twist_maps.shape, bodies.drifts.tolist()
        (('carried_object',), (1, 6, 6), [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    """

    names: tuple[str, ...]
    centers: np.ndarray
    rotations: np.ndarray
    semi_axes: np.ndarray
    levers: np.ndarray
    twist_maps: np.ndarray
    drifts: np.ndarray

    @classmethod
    def stack(cls, protected: Sequence[ProtectedEllipsoid]) -> ProtectedBodies:
        """The bodies of ``protected`` stacked in order (``twist_map=None`` → identity, ``drift=None`` → zeros).

        Raises:
            ValueError: an entry that is not a :class:`ProtectedEllipsoid`.
        """
        for index, body in enumerate(protected):
            if not isinstance(body, ProtectedEllipsoid):
                raise ValueError(f"protected[{index}] must be a ProtectedEllipsoid; got {type(body).__name__}")
        count = len(protected)
        return cls(
            tuple([body.name for body in protected]),
            np.array([body.ellipsoid.center for body in protected]).reshape(count, 3),
            np.array([body.ellipsoid.rotation for body in protected]).reshape(count, 3, 3),
            np.array([body.ellipsoid.semi_axes for body in protected]).reshape(count, 3),
            np.array([body.lever for body in protected]).reshape(count, 3),
            np.array([_IDENTITY_TWIST[0] if body.twist_map is None else body.twist_map
                      for body in protected]).reshape(count, 6, 6),
            np.array([_NO_DRIFT[0] if body.drift is None else body.drift for body in protected]).reshape(count, 6),
        )


@dataclass(slots=True)
class FilterReport:
    """What one filter step did.

    Attributes:
        h: (J,) barrier value per obstacle before the step: the smallest over the protected
            bodies (metres; ≥ 0 means separated).
        h_min: smallest entry of ``h`` (``inf`` without obstacles).
        intervened: a row changed the action (the box projection of the nominal violated a
            row), or a fallback was applied. The box clip of an out-of-range nominal
            (``clipped``) and the rotation zeroed by ``rotation="zero"`` are not interventions.
        feasible: every row holds at the applied action; False means a fallback (``fallback``).
        solve_us: wall time of the whole step (rows, QP, virtual-state update), microseconds.
        correction_norm: ‖safe_action − action‖.
        pair_h: (K, J) barrier value per (protected body, obstacle) pair, rows in ``protected`` order.
        protected: the protected bodies' names.
        binding: the ``(name, obstacle index)`` pairs whose rows bind the applied action (a
            non-zero multiplier in the QP that gave it; in a fallback, the rows at the worst
            violation); empty when the filter did not intervene.
        rows_used: rows handed to the QP solver (1 when the other rows cannot bind anywhere in the box).
        fallback: one of :data:`FALLBACKS` (``"none"`` when ``feasible``).
        rotation_scale: the share s of the nominal rotation applied in translational keep mode
            (1.0 unless it had to be reduced; 0.0 with ``rotation="zero"``; 1.0 in full mode,
            where the rotation is a decision variable).
        clipped: the nominal motion lay outside the action box (its box projection was the reference point).
        qp_us: the QP's share of ``solve_us``, microseconds.
        solver: one of :data:`~aegis_gym.cbf.qp.SOLVERS`: ``"none"`` (no row active), ``"closed_form"``,
            ``"active_set"`` or ``"daqp"`` (where the active set left the QP undecided).
    """

    h: np.ndarray
    h_min: float
    intervened: bool
    feasible: bool
    solve_us: float
    correction_norm: float
    pair_h: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    protected: tuple[str, ...] = ()
    binding: tuple[tuple[str, int], ...] = ()
    rows_used: int = 0
    fallback: str = "none"
    rotation_scale: float = 1.0
    clipped: bool = False
    qp_us: float = 0.0
    solver: str = "none"


class EllipsoidCBF:
    """Ellipsoid-vs-ellipsoid control-barrier-function filter for 7-D OSC_POSE actions.

    Args:
        mode: ``"full"`` (translation and rotation are decision variables) or
            ``"translational"`` (only translation; see ``rotation``).
        alpha: class-K gain α of ḣ + α(h − margin) ≥ 0 (1/s, > 0).
        k: gain of the virtual vector's reference u_z = kμ, which climbs toward max h (≥ 0).
        gain: the paper's controller units per QP velocity unit (> 0); sets the motion weight
            w = 1/(25·gain²) (1 at the default 0.2).
        dt: control period used to integrate z (s, > 0).
        ee_semi_axes: semi-axes of the EE ellipsoid in the EE frame (m).
        ee_offset: centre of the EE ellipsoid in the EE frame (m).
        margin: clearance (m, ≥ 0): h settles at or above it. The paper uses 0; a millimetre or
            two absorbs the second-order error of a 0.05 s step with fast rotation.
        rotation: translational mode only: ``"keep"`` (the nominal rotation is applied and
            certified, reduced if it makes the rows infeasible) or ``"zero"`` (always zeroed,
            the paper's authors' behaviour).
        action_bound: the box |action[i]| ≤ action_bound (i = 0..5) inside the QP (> 0).
        max_virtual_rate: bound on each row's σ, the virtual vector's extra turn rate (1/s, > 0).
        rotation_rate: the model's angular velocity per rotation action unit (rad/s, > 0): 10 =
            OSC_POSE's 0.5 rad target step, consistent with the translation's 1 m/s (default);
            1 = the paper's model, which under-predicts rotations tenfold.
        z_refine: ascent steps of h over each row's virtual vector at the step's poses before its
            row is built (int ≥ 0; 0 = the paper's virtual state, which only follows kμ). A
            virtual vector that lags a turning geometry makes h, and the rows, far more
            conservative than the ellipsoids' distance; any z is a valid barrier, so the steps
            only remove that lag (docs/design.md, "The virtual vector's lag").

    Each (protected body, obstacle) pair keeps its own z between calls, keyed by the body's
    name and the obstacle's position in the list. When the number of obstacles changes every z
    is re-initialised (z = direction from the protected ellipsoid's centre to the obstacle's,
    or +x if they coincide); when a body appears, its pairs are initialised and the others
    keep theirs. :meth:`reset` clears them all.

    Example:
        >>> cbf = EllipsoidCBF(mode="translational")
        >>> wall = Ellipsoid.sphere([0.2, 0.0, 1.0], 0.1)
        >>> push = np.array([1.0, 0, 0, 0, 0, 0, -1.0])  # straight at the obstacle
        >>> gripper_down = np.array([1.0, 0, 0, 0])  # EE ellipsoid centre 0.08 m above the site
        >>> safe, report = cbf.filter(push, np.array([0.0, 0.0, 0.92]), gripper_down, [wall])
        >>> round(float(report.h[0]), 6), report.intervened, report.binding  # gap 0.2 − 0.06 − 0.1
        (0.04, True, (('gripper', 0),))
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
        rotation: str = "keep",
        action_bound: float = 1.0,
        max_virtual_rate: float = 10.0,
        rotation_rate: float = ROTATION_RATE,
        z_refine: int = 0,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}; got {mode!r}")
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation must be one of {ROTATIONS}; got {rotation!r}")
        if mode == "full" and rotation != "keep":
            raise ValueError(f"rotation={rotation!r} applies to mode='translational' only; got mode='full'")
        self.mode = mode
        self.rotation = rotation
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
        self.action_bound = positive_float("action_bound", action_bound)
        self.max_virtual_rate = positive_float("max_virtual_rate", max_virtual_rate)
        self.rotation_rate = positive_float("rotation_rate", rotation_rate)
        self.z_refine = count("z_refine", z_refine, minimum=0)
        self._semi_axes = semi_axes.reshape(1, 3)
        self._offset = tuple(self.ee_offset.tolist())
        self._weight = PAPER_VELOCITY_WEIGHT / self.gain**2
        self._full = mode == "full"
        self._keep = mode == "translational" and rotation == "keep"
        # the paper's weights are on the model twist (m/s and rad/s alike): a rotation unit, rotation_rate rad/s,
        # costs rotation_rate² times a translation unit, so the filter turns the gripper only where moving cannot do
        self._rotation_weight = self._weight * self.rotation_rate**2
        weights = [self._weight] * 3 + ([self._rotation_weight] * 3 if mode == "full" else [])
        self._inverse_weights = [1.0 / weight for weight in weights]
        self._motion = 6 if self._full else 3
        self._z = np.zeros((0, 0, 3))  # (K, J, 3) per (self._names, obstacle); NaN: none yet
        self._names: tuple[str, ...] = ()
        self._obstacle_count = 0
        self._constants = (np.zeros((0, 3)), np.zeros((0, 6)))
        self._constant_sources: list[Ellipsoid] = []

    def reset(self) -> None:
        """Forget every pair's virtual vector (start of an episode)."""
        self._z = np.zeros((0, 0, 3))
        self._names = ()
        self._obstacle_count = 0
        self._constants, self._constant_sources = (np.zeros((0, 3)), np.zeros((0, 6))), []

    @property
    def virtual_states(self) -> np.ndarray:
        """(K, J, 3) current z per (protected body, obstacle) of the last step, bodies in its order."""
        return self._z.copy()

    def ee_ellipsoid(self, ee_pos: np.ndarray, ee_quat: np.ndarray) -> Ellipsoid:
        """The EE ellipsoid at a pose (for logging; the hot path does not build it)."""
        return Ellipsoid.attached(ee_pos, ee_quat, self.ee_semi_axes, self.ee_offset)

    def gripper(self, ee_pos: np.ndarray, ee_quat: np.ndarray) -> ProtectedEllipsoid:
        """The EE ellipsoid as a :class:`ProtectedEllipsoid` named :data:`GRIPPER` (for :meth:`filter_protected`)."""
        ellipsoid = self.ee_ellipsoid(ee_pos, ee_quat)
        return ProtectedEllipsoid(GRIPPER, ellipsoid, ellipsoid.center - np.asarray(ee_pos, dtype=np.float64))

    def filter(
        self, action: np.ndarray, ee_pos: np.ndarray, ee_quat: np.ndarray, obstacles: Sequence[Ellipsoid]
    ) -> tuple[np.ndarray, FilterReport]:
        """Protect the EE ellipsoid only: :meth:`filter_protected` with ``[self.gripper(ee_pos, ee_quat)]``.

        Args:
            action: (7,) nominal OSC_POSE action (see the module docstring for frames).
            ee_pos: (3,) end-effector site position, world frame.
            ee_quat: (4,) end-effector orientation ``(x, y, z, w)``, unit norm.
            obstacles: obstacle ellipsoids; empty ⇒ the action is returned unchanged.

        Raises:
            ValueError: wrong shapes, non-finite numbers, a non-unit quaternion or an obstacle
                that is not an :class:`Ellipsoid`. An infeasible QP, a solver failure or a
                numerical overflow inside the step is never raised: it is reported with ``feasible=False``.
        """
        start = time.perf_counter()
        action = np.asarray(action, dtype=np.float64)
        ee_pos = np.asarray(ee_pos, dtype=np.float64)
        ee_quat = np.asarray(ee_quat, dtype=np.float64)
        if action.shape != (7,) or ee_pos.shape != (3,) or ee_quat.shape != (4,):
            _raise_shape(("action", action, (7,)), ("ee_pos", ee_pos, (3,)), ("ee_quat", ee_quat, (4,)))
        nominal, position, quat = action.tolist(), ee_pos.tolist(), ee_quat.tolist()
        if not math.isfinite(sum(nominal) + sum(position) + sum(quat)):  # cheap screen, exact check if it trips
            _require_finite(("action", action), ("ee_pos", ee_pos), ("ee_quat", ee_quat))
        if not obstacles:
            return self._step(action, nominal, _NO_BODIES, obstacles, start)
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
        values = np.array([*center, *rotation, *lever])  # one conversion, three views
        body = ProtectedBodies(_GRIPPER_ONLY, values[:3].reshape(1, 3), values[3:12].reshape(1, 3, 3), self._semi_axes,
                               values[12:].reshape(1, 3), _IDENTITY_TWIST, _NO_DRIFT)
        return self._step(action, nominal, body, obstacles, start)

    def filter_protected(
        self,
        action: np.ndarray,
        protected: Sequence[ProtectedEllipsoid] | ProtectedBodies,
        obstacles: Sequence[Ellipsoid],
        pairs: np.ndarray | None = None,
    ) -> tuple[np.ndarray, FilterReport]:
        """Return the safe action and a :class:`FilterReport`: one row per (protected body, obstacle) pair.

        Args:
            action: (7,) nominal OSC_POSE action (see the module docstring for frames).
            protected: the protected bodies at the current pose (unique names), or the same as
                :class:`ProtectedBodies` (stacked arrays, unchecked: a wrapper's hot path).
            obstacles: obstacle ellipsoids. No obstacle or no protected body ⇒ the action is
                returned unchanged.
            pairs: optional (len(protected), len(obstacles)) bool mask: rows only for the True
                pairs (the caller prunes pairs too far apart to meet within a step); the others
                report ``pair_h = +inf``. ``None``: every pair.

        Raises:
            ValueError: a wrong action shape or non-finite action, a protected entry that is not
                a :class:`ProtectedEllipsoid`, duplicate names, or an obstacle that is not an
                :class:`Ellipsoid`. Infeasible rows are reported (``feasible=False``), never raised.

        Example:
            >>> cbf = EllipsoidCBF()
            >>> ee_pos, ee_quat = np.array([0.0, 0.0, 0.92]), np.array([1.0, 0, 0, 0])
            >>> forearm = ProtectedEllipsoid("link5", Ellipsoid.sphere([-0.3, 0.0, 1.1], 0.05),
            ...                              lever=[0.0, 0.0, 0.0], twist_map=0.5 * np.eye(6))
            >>> obstacles = [Ellipsoid.sphere([0.3, 0.0, 1.0], 0.05), Ellipsoid.sphere([-0.3, 0.0, 1.2], 0.04)]
            >>> safe, report = cbf.filter_protected(np.array([0, 0, 1.0, 0, 0, 0, -1]),
            ...                                     [cbf.gripper(ee_pos, ee_quat), forearm], obstacles)
            >>> report.protected, report.pair_h.shape, report.binding  # the forearm rises into obstacle 1
            (('gripper', 'link5'), (2, 2), (('link5', 1),))
            >>> round(float(safe[2]), 6)  # 0.5·v_z ≤ α·h = 10 · 0.01
            0.2
        """
        start = time.perf_counter()
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,):
            _raise_shape(("action", action, (7,)))
        nominal = action.tolist()
        if not math.isfinite(sum(nominal)):
            _require_finite(("action", action))
        bodies = protected if isinstance(protected, ProtectedBodies) else ProtectedBodies.stack(protected)
        names = bodies.names
        if names is not self._names and len(set(names)) != len(names):  # the last call's names were checked
            raise ValueError(f"protected names must be unique; got {list(names)}")
        if not obstacles or not names:
            return self._step(action, nominal, _NO_BODIES, obstacles, start)
        if pairs is not None:
            pairs = np.asarray(pairs)
            if pairs.shape != (len(names), len(obstacles)) or pairs.dtype != np.bool_:
                raise ValueError(f"pairs must be a bool array of shape {(len(names), len(obstacles))} (protected × "
                                 f"obstacles); got {pairs.dtype} {pairs.shape}")
        return self._step(action, nominal, bodies, obstacles, start, pairs)

    def _step(
        self,
        action: np.ndarray,
        nominal: list[float],
        bodies: ProtectedBodies,
        obstacles: Sequence[Ellipsoid],
        start: float,
        pairs: np.ndarray | None = None,
    ) -> tuple[np.ndarray, FilterReport]:
        """Rows for every pair (the True ones of ``pairs`` when given), the bounded QP, the virtual-state update and
        the report."""
        count, names = len(obstacles), bodies.names
        states = self._z
        if count != self._obstacle_count:
            states, self._obstacle_count = np.full((len(self._names), count, 3), math.nan), count
        if names != self._names:  # a body that left forgets its pairs, a new one starts from the centre directions
            rows = {name: row for row, name in enumerate(self._names)}
            kept = [(row, rows[name]) for row, name in enumerate(names) if name in rows]
            states, previous = np.full((len(names), count, 3), math.nan), states
            if kept:
                states[[new for new, _ in kept]] = previous[[old for _, old in kept]]
            self._names = names
        self._z = states
        if not names:
            return action.copy(), FilterReport(np.full(count, math.inf), math.inf, False, True, _elapsed_us(start),
                                               0.0, pair_h=np.zeros((0, count)))
        centers, shapes = self._obstacle_constants(obstacles)
        packed, rows, pair_h, h, h_min, body_rows, obstacle_rows = _pair_rows(
            bodies.centers, bodies.rotations, bodies.semi_axes, bodies.levers, bodies.twist_maps, bodies.drifts, centers,
            shapes, _every_pair(len(names), count) if pairs is None else pairs, states, action, self.alpha,
            self.margin, self.k, self.rotation_rate, self.z_refine)
        if not body_rows.size:  # every pair pruned
            return action.copy(), FilterReport(np.full(count, math.inf), math.inf, False, True, _elapsed_us(start),
                                               0.0, pair_h=np.full((len(names), count), math.inf), protected=names)
        qp_start = time.perf_counter()
        safe, sigmas, active, outcome = self._solve(nominal, packed, len(body_rows))
        qp_us = _elapsed_us(qp_start)
        _advance(rows, np.array(sigmas, dtype=np.float64), self.dt, self.k, body_rows, obstacle_rows, states)
        binding = tuple([(names[body], obstacle) for body, obstacle, bound_it
                         in zip(body_rows.tolist(), obstacle_rows.tolist(), active) if bound_it])
        report = FilterReport(h, h_min, outcome.intervened, outcome.feasible, _elapsed_us(start),
                              math.dist(safe, nominal), pair_h, names, binding, outcome.rows_used, outcome.fallback,
                              outcome.rotation_scale, outcome.clipped, qp_us, outcome.solver)
        return np.array(safe), report

    def _solve(self, nominal: list[float], packed: np.ndarray,
               count: int) -> tuple[list[float], list[float], list[bool], _Outcome]:
        """The bounded QP of ``count`` rows (``packed`` in :func:`~aegis_gym.cbf.qp.solve_motion_rows`'s layout), the
        keep-mode rotation reduction and the fallbacks.

        Returns:
            ``(safe action (7), σ per row, whether each row binds, outcome)``.
        """
        bound, keep = self.action_bound, self._keep
        if count == 1 and (keep or self._full) and max(map(abs, nominal[:6])) <= bound:
            fast = self._project(nominal, packed[:8].tolist())  # the common case in plain floats
            if fast is not None:
                return fast
        free, rate = self._motion, self.max_virtual_rate
        # translational keep: if the kept rotation r makes the rows infeasible, the rotation becomes s·r, s ∈ [0, 1],
        # priced like the rotation it removes (the QP's second try)
        x, sigmas, status, used, solver, active, scaled, clipped, rotation, problem = solve_motion_rows(
            packed, count, free, keep, self._weight, self._rotation_weight, bound, rate)
        scale = x[free] if scaled else (1.0 if self._full or keep else 0.0)
        if status == "optimal":
            return (self._action(x, rotation, scale, nominal), sigmas, active,
                    _new(_Outcome, (scaled or solver != "none", True, used, "none", scale, clipped, solver)))
        if status == "numerical":
            return self._stop(nominal, count, _Outcome(True, False, 0, "numerical", 0.0, clipped, "none"))
        reason = "infeasible" if status == "infeasible" else "solver"
        # Fallback, by its definition: the smallest worst violation s* (an LP), then the QP with every row
        # relaxed by s* (the closest action among the least violating ones), on the last stage's problem.
        weights, reference, lower, upper, qp_rows, norms, bounds = problem_lists(problem, free + scaled, count)
        worst = least_violation(lower, upper, qp_rows, norms, bounds, rate)
        if worst is None:
            return self._stop(nominal, count, _Outcome(True, False, count, "solver", 0.0, clipped, "none"))
        relaxed = [bound - worst - _RELAXATION_TOLERANCE * (1.0 + abs(bound)) for bound in bounds]
        x, sigmas, status, used, solver, active = solve_rows(weights, reference, lower, upper, qp_rows, norms, relaxed,
                                                             rate)
        # the binding rows of a fallback are the ones left at the worst violation
        active = [sum(map(mul, row, x)) + norm * sigma - bound <= -worst + _BINDING_TOLERANCE * (1.0 + abs(bound))
                  for row, norm, sigma, bound in zip(qp_rows, norms, sigmas, bounds)]
        if status != "optimal":
            return self._stop(nominal, count, _Outcome(True, False, used, "solver", 0.0, clipped, solver))
        scale = x[free] if scaled else scale
        return (self._action(x, rotation, scale, nominal), sigmas, active,
                _Outcome(True, False, used, reason, scale, clipped, solver))

    @staticmethod
    def _stop(nominal: list[float], count: int, outcome: _Outcome) -> tuple[list[float], list[float], list, _Outcome]:
        """No usable answer: zero translation and rotation, the gripper kept, every z keeps climbing."""
        return [0.0] * 6 + [nominal[6]], [0.0] * count, [False] * count, outcome

    def _project(self, nominal: list[float], row: list[float]) -> tuple | None:
        """One row (its coefficients, constant and tangent norm), nominal motion inside the box (full or keep mode):
        pass-through, or the weighted projection onto the half-space when it stays in the box; ``None`` otherwise
        (then the general path)."""
        coefficient, constant, norm = row[:6], row[6], row[7]
        residual = sum(map(mul, coefficient, nominal)) + constant  # map stops at the 6 motion entries
        if residual >= 0.0:
            return nominal[:], [0.0], [False], _PASSED
        inverse_weights = self._inverse_weights
        moved = coefficient[:self._motion]
        lam = -residual / (sum([a * a * v for a, v in zip(moved, inverse_weights)]) + norm * norm)
        x = [value + lam * a * v for value, a, v in zip(nominal, moved, inverse_weights)]
        if not (max(map(abs, x)) <= self.action_bound and lam * norm <= self.max_virtual_rate):
            return None
        return x + nominal[len(x):], [lam * norm], [True], _PROJECTED

    def _action(self, x: list[float], rotation: list[float], scale: float, nominal: list[float]) -> list[float]:
        """The 7-D action from the QP's motion entries (translational: plus the applied rotation s·r)."""
        if self._full:
            return [x[0], x[1], x[2], x[3], x[4], x[5], nominal[6]]
        return [x[0], x[1], x[2], scale * rotation[0], scale * rotation[1], scale * rotation[2], nominal[6]]

    def _obstacle_constants(self, obstacles: Sequence[Ellipsoid]) -> tuple[np.ndarray, np.ndarray]:
        """(J, 3) centres pⱼ and (J, 6) Q̄ⱼ² entries, recomputed only when a list position holds a different object."""
        cached = self._constants
        if len(self._constant_sources) == len(obstacles) and all(map(is_, self._constant_sources, obstacles)):
            return cached
        for index, obstacle in enumerate(obstacles):
            if not isinstance(obstacle, Ellipsoid):
                raise ValueError(f"obstacles[{index}] must be an Ellipsoid; got {type(obstacle).__name__}")
        count = len(obstacles)
        self._constants = (np.array([obstacle.center for obstacle in obstacles]).reshape(count, 3),
                           np.array([shape_entries(obstacle) for obstacle in obstacles]).reshape(count, 6))
        self._constant_sources = list(obstacles)
        return self._constants


_NO_BODIES = ProtectedBodies((), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.ones((0, 3)), np.zeros((0, 3)),
                             np.zeros((0, 6, 6)), np.zeros((0, 6)))


@numba.njit(cache=True)
def _pair_rows(centers, rotations, semi_axes, levers, twist_maps, drifts, obstacle_centers, obstacle_shapes, pairs,
               states, action, alpha, margin, k, rate, refine):
    """Every row of a step in one compiled call: one row per True entry of ``pairs`` (bodies × obstacles), bodies
    outer; row i is (body ``body_rows[i]``, obstacle ``obstacle_rows[i]``), both returned last.

    ``states[body, obstacle]`` is the pair's virtual vector, or NaN for a new pair (then the unit vector from the
    body's centre to the obstacle's, +x if they coincide); a pruned pair's becomes NaN: it starts again from the
    centre direction when it comes back. Returns the QP's input in the layout of
    :func:`~aegis_gym.cbf.qp.solve_motion_rows` ([C (m × 6), β (m), ‖t‖ (m), action[:6]]: the coefficient g·T of
    ξ = [action[0:3], rate·action[3:6]] in action units, β = g·d + α(h − margin) + k‖t‖²); per row
    [h, z (3), t = (I − zzᵀ)μ (3), ‖t‖]; h per pair (+inf without a row), per obstacle (the smallest over the
    bodies, NaN if one is) and the smallest of the rows' h (in row order, as Python's ``min``).
    """
    flat_rotations, inv_semi_axes = np.ascontiguousarray(rotations).reshape(-1, 9), 1.0 / semi_axes
    body_rows, obstacle_rows = np.nonzero(pairs)
    for body in range(pairs.shape[0]):
        for obstacle in range(pairs.shape[1]):
            if not pairs[body, obstacle]:
                states[body, obstacle] = math.nan
    count = body_rows.size
    packed = np.empty(8 * count + 6)
    rows = np.empty((count, 8))
    pair_h = np.full(states.shape[:2], math.inf)
    gradient = np.empty(6)
    for i in range(count):
        body, obstacle = body_rows[i], obstacle_rows[i]
        z0, z1, z2 = states[body, obstacle, 0], states[body, obstacle, 1], states[body, obstacle, 2]
        if math.isnan(z0):
            v0 = obstacle_centers[obstacle, 0] - centers[body, 0]
            v1 = obstacle_centers[obstacle, 1] - centers[body, 1]
            v2 = obstacle_centers[obstacle, 2] - centers[body, 2]
            norm = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            z0, z1, z2 = (v0 / norm, v1 / norm, v2 / norm) if norm > 0.0 else (1.0, 0.0, 0.0)
        terms = pair_terms(flat_rotations[body], inv_semi_axes[body], centers[body], obstacle_centers[obstacle],
                           obstacle_shapes[obstacle], (z0, z1, z2), levers[body])
        if refine:
            z0, z1, z2, terms = _climb(flat_rotations[body], inv_semi_axes[body], centers[body],
                                       obstacle_centers[obstacle], obstacle_shapes[obstacle], z0, z1, z2, levers[body],
                                       terms, refine)
        h, n0, n1, n2, k0, k1, k2, m0, m1, m2 = terms
        gradient[0], gradient[1], gradient[2], gradient[3], gradient[4], gradient[5] = n0, n1, n2, k0, k1, k2  # g
        constant = alpha * (h - margin)
        for j in range(6):  # g·T, column by column
            value = 0.0
            for e in range(6):
                value += gradient[e] * twist_maps[body, e, j]
            packed[6 * i + j] = value * rate if j >= 3 else value
        drift = 0.0
        for e in range(6):
            drift += gradient[e] * drifts[body, e]
        constant += drift
        mu_z = m0 * z0 + m1 * z1 + m2 * z2
        t0, t1, t2 = m0 - mu_z * z0, m1 - mu_z * z1, m2 - mu_z * z2
        tangent_sq = t0 * t0 + t1 * t1 + t2 * t2
        packed[6 * count + i] = constant + k * tangent_sq
        packed[7 * count + i] = math.sqrt(tangent_sq)
        rows[i, 0], rows[i, 1], rows[i, 2], rows[i, 3] = h, z0, z1, z2
        rows[i, 4], rows[i, 5], rows[i, 6], rows[i, 7] = t0, t1, t2, packed[7 * count + i]
        pair_h[body, obstacle] = h
    packed[8 * count:] = action[:6]
    h = np.full(pair_h.shape[1], math.inf)
    for obstacle in range(pair_h.shape[1]):
        for body in range(pair_h.shape[0]):
            value = pair_h[body, obstacle]
            if math.isnan(value):
                h[obstacle] = value
                break
            h[obstacle] = min(h[obstacle], value)
    h_min = rows[0, 0] if count else math.inf
    for i in range(1, count):
        if rows[i, 0] < h_min:
            h_min = rows[i, 0]
    return packed, rows, pair_h, h, h_min, body_rows, obstacle_rows


_CLIMB_TRIALS = 10
_CLIMB_ANGLES = tuple(0.4 * 0.5**trial for trial in range(_CLIMB_TRIALS))  # rad: 0.4, 0.2, ... 0.4/2⁹
_CLIMB_COS = tuple(math.cos(angle) for angle in _CLIMB_ANGLES)  # constants of the compiled climb
_CLIMB_SIN = tuple(math.sin(angle) for angle in _CLIMB_ANGLES)


@numba.njit(cache=True)
def _climb(rotation, inv_semi_axes, center, obstacle_center, obstacle_shape, z0, z1, z2, lever, terms, steps):
    """Up to ``steps`` ascent steps of h over the unit virtual vector at the current poses (``z_refine``): each turns z
    along its tangent t = (I − zzᵀ)μ by the largest of 0.4, 0.2, … 0.4/2⁹ rad that raises h, and the climb ends when
    none does. Every z gives a valid barrier (h ≥ 0 ⇒ the ellipsoids are apart), so the row only gets less
    conservative: h moves towards the distance, which a virtual vector following kμ lags when the geometry turns.
    ``terms`` are :func:`pair_terms` at z; returns the final z and its terms."""
    h, m0, m1, m2 = terms[0], terms[7], terms[8], terms[9]
    if not math.isfinite(h):
        return z0, z1, z2, terms
    for _ in range(steps):
        mu_z = m0 * z0 + m1 * z1 + m2 * z2
        t0, t1, t2 = m0 - mu_z * z0, m1 - mu_z * z1, m2 - mu_z * z2
        norm_t = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        if not norm_t > 0.0:
            break
        climbed = False
        for trial in range(_CLIMB_TRIALS):
            c, s = _CLIMB_COS[trial], _CLIMB_SIN[trial] / norm_t
            y0, y1, y2 = c * z0 + s * t0, c * z1 + s * t1, c * z2 + s * t2
            norm = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
            y0, y1, y2 = y0 / norm, y1 / norm, y2 / norm
            if pair_h(rotation, inv_semi_axes, center, obstacle_center, obstacle_shape, y0, y1, y2) > h:
                terms = pair_terms(rotation, inv_semi_axes, center, obstacle_center, obstacle_shape, (y0, y1, y2), lever)
                z0, z1, z2, climbed = y0, y1, y2, True
                h, m0, m1, m2 = terms[0], terms[7], terms[8], terms[9]
                break
        if not climbed:
            break
    return z0, z1, z2, terms


@numba.njit(cache=True)
def _advance(rows, sigmas, dt, k, body_rows, obstacle_rows, states):
    """Each row's pair gets its next virtual vector in ``states``: normalise(z + dt·(k + σ/‖t‖)·t) (z kept where
    that is not finite or 0)."""
    for i in range(rows.shape[0]):
        norm_t = rows[i, 7]
        step = dt * (k + sigmas[i] / norm_t if norm_t > 0.0 else k)
        z0, z1, z2 = rows[i, 1] + step * rows[i, 4], rows[i, 2] + step * rows[i, 5], rows[i, 3] + step * rows[i, 6]
        norm = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
        z = states[body_rows[i], obstacle_rows[i]]
        if 0.0 < norm < math.inf:
            z[0], z[1], z[2] = z0 / norm, z1 / norm, z2 / norm
        else:
            z[0], z[1], z[2] = rows[i, 1], rows[i, 2], rows[i, 3]


def _frozen(array: np.ndarray) -> np.ndarray:
    array = array.copy()
    array.setflags(write=False)
    return array


@lru_cache(maxsize=64)
def _every_pair(bodies: int, obstacles: int) -> np.ndarray:
    """The (bodies, obstacles) mask of every pair: shared between calls, never written (writable, so that it shares
    :func:`_pair_rows`'s compiled code with the masks of pruned pairs)."""
    return np.ones((bodies, obstacles), dtype=bool)


def _elapsed_us(start: float) -> float:
    return (time.perf_counter() - start) * 1e6


def _raise_shape(*checks: tuple[str, np.ndarray, tuple[int, ...]]) -> None:
    for name, value, shape in checks:
        if value.shape != shape:
            raise ValueError(f"{name} must have shape {shape}; got shape {value.shape}")


def _require_finite(*checks: tuple[str, np.ndarray]) -> None:
    for name, value in checks:
        if not np.isfinite(value).all():
            raise ValueError(f"{name} must be finite; got {value.tolist()}")
