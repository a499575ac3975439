"""CBFActionWrapper: every action through the ellipsoid CBF filter before it reaches the env."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numba
import numpy as np

from aegis_gym.cbf import EllipsoidCBF, FilterReport, ProtectedBodies, barrier
from aegis_gym.cbf.escape import StallEscape
from aegis_gym.cbf.filter import ROTATION_RATE
from aegis_gym.cbf.observer import TrackingObserver
from aegis_gym.envs.actions import clip_pose_action
from aegis_gym.checks import positive_float
from aegis_gym.errors import StackError
from aegis_gym.geometry import Ellipsoid, quat_to_matrix
from aegis_gym.wrappers._checks import require_info, require_pose_actions, require_scene

OBSTACLE_FIELDS = ("center", "rotation", "semi_axes")
PROTECTED_FIELDS = ("protected_names", "protected_twist", "protected_active", "protected_center",
                    "protected_rotation", "protected_semi_axes")
_PROTECTED_KEYS = frozenset(PROTECTED_FIELDS)
EE_TWIST = "ee"
CARRIED_SLOT = "carried_object"
"""The protected slot of the held object (:class:`~aegis_gym.wrappers.EllipsoidFitWrapper` names it so)."""
NEAR_DISTANCE = 0.15
"""m. OSC_POSE moves the arm ≈ 0.25 m/s per action unit (the forearm up to ≈ 0.5 m/s with a fast wrist
turn): 0.15 m is more than a control step can cover several times over."""


class CBFActionWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter each nominal action through :class:`aegis_gym.cbf.EllipsoidCBF` (docs/design.md).

    The obstacles are the first ``count`` rows of the latest ``info["ellipsoids"]`` the inner env
    returned (from reset or the previous step; an :class:`EllipsoidFitWrapper` inside this wrapper
    writes them), and so are the protected ellipsoids (``protected_*``: the gripper, the carried
    object while held, the arm links, as the fit layer's ``protect`` chose). Each protected
    ellipsoid gets one row per obstacle: a slot riding on the end effector (``protected_twist ==
    "ee"``) moves with the commanded end-effector twist; an arm link moves with it through the
    link's twist map J_L J⁺ and its posture drift, read from ``scene.link_kinematics`` at the
    step (docs/design.md, "Whole-robot protection"). With no obstacle known the action passes
    through unchanged (``active = False``).

    The nominal action is first clipped to the action space as robosuite's controller would
    (:func:`aegis_gym.envs.actions.clip_pose_action`; NaN or a wrong shape raise), and the action
    box is a constraint of the filter's QP, so ``safe_action`` is exactly what the filter
    certified and what is sent. Infeasible or failed solves are the filter's documented fallback,
    flagged by ``feasible = False`` and ``fallback``; they never raise.

    Writes ``info["cbf"]`` on reset and every step (fields in ``docs/info_contract.md``): ``h``
    (per obstacle slot, the smallest over the protected ellipsoids; ``+inf`` in unused slots),
    ``h_min``, ``h_pairs`` (protected slot × obstacle slot), ``binding`` (the protected slot
    whose row bound the action, "" if none), ``intervened``, ``feasible``, ``fallback``,
    ``rows_used``, ``nominal_action``, ``safe_action``, ``correction_norm``, ``solve_us``,
    ``active``, ``intervention_count``, ``escaping``, ``escape_count``, ``release_held``,
    ``release_held_count`` and ``enforced``. On a step, the barrier values are those
    *before* the step: the values the step's action was filtered with. On reset the action fields
    are zeros, ``active`` is False and the barrier values are the reset state's with the filter's
    initial virtual vectors (the centre-to-centre directions).

    Args:
        env: an env whose info carries ``"ellipsoids"`` (wrap an :class:`EllipsoidFitWrapper`),
            with a (7,) Box action space (OSC_POSE deltas) and the scene interface.
        mode: ``"full"`` (translation and rotation) or ``"translational"``.
        alpha: class-K gain α of the barrier condition ḣ ≥ −α (h − margin).
        k: gain of the virtual state's reference (climbs towards the maximal h).
        gain: the action-to-velocity factor of the paper's QP weights (0.2).
        dt: step of the virtual-state update (s).
        enforce: ``False`` = measure only: the filter runs and is recorded, but the nominal
            action is applied (the baseline run that records h).
        margin: clearance (m) the rows keep (0 = the paper's).
        rotation: translational mode: ``"keep"`` (the nominal rotation is applied and certified)
            or ``"zero"`` (the paper's authors' code: rotation always zeroed).
        drift: include the arm links' posture null-space drift in their rows.
        rotation_rate: the model's rad/s per rotation action unit (10 = OSC_POSE's, consistent with
            the translation's 1 m/s; 1 = the paper's model, see :class:`~aegis_gym.cbf.EllipsoidCBF`).
        near_distance: a (protected ellipsoid, obstacle) pair farther apart than this (m, a lower
            bound of their distance) gets no row that step; ``None`` = rows for every pair, always.
        escape: keyword arguments of :class:`aegis_gym.cbf.escape.StallEscape` (``{}`` = its
            defaults: after 10 blocked steps, steer the reference up over the obstacle), or
            ``None`` (the paper's filter: a blocked policy stays blocked). The sent action is
            always the filter's certified one.
        observer: keyword arguments of :class:`aegis_gym.cbf.observer.TrackingObserver` other than
            ``dt`` and ``rotation_rate`` (``{}`` = its defaults, ``tracking_ratio`` 0.25): the end
            effector's measured twist that the last applied action does not explain becomes the
            drift of the bodies riding on it (gripper, carried object); ``None`` (the paper's
            filter): the command is taken as the motion.
        z_refine: ascent steps of h over each row's virtual vector before the row is built
            (:class:`~aegis_gym.cbf.EllipsoidCBF`; 0 = the paper's virtual state).
        release_guard: keep the gripper closed while opening it would drop the carried object onto an
            obstacle: the policy commands open (gripper ≤ 0) while the ``carried_object`` slot is
            active, and the carried ellipsoid's centre lies over an obstacle ellipsoid (the vertical
            line through it meets that ellipsoid, whose top is below the centre). The layer then
            sends +1 (closed) instead, flags ``release_held`` and counts the step as an intervention;
            the object is let go as soon as the policy opens with it elsewhere. ``False`` = the
            paper's layer (the gripper command always passes).

    Raises:
        TypeError: the action space is not a (7,) Box, the env has no scene interface, or
            ``enforce``/``drift`` is not a bool.
        ValueError: a bad ``mode``, ``rotation``, ``alpha``, ``k``, ``gain``, ``dt``, ``margin``,
            ``rotation_rate`` or ``z_refine`` (checked by the filter).
        RuntimeError: on reset/step when the inner env's info has no ``"ellipsoids"``.

    Example:
        >>> import aegis_gym
        >>> from aegis_gym.wrappers import CBFActionWrapper, EllipsoidFitWrapper, ObstacleGroundingWrapper
        >>> env = gym.make("aegis_gym/ToyEllipsoid-v0")
        >>> env = CBFActionWrapper(EllipsoidFitWrapper(ObstacleGroundingWrapper(env)), mode="translational")
        >>> obs, info = env.reset(seed=0)
        >>> obs, reward, terminated, truncated, info = env.step(env.unwrapped.nominal_action())
        >>> info["cbf"]["active"], bool(info["cbf"]["h_min"] > 0.0), info["cbf"]["h"].shape
        (True, True, (1,))
    """

    def __init__(
        self,
        env: gym.Env,
        mode: str = "full",
        alpha: float = 10.0,
        k: float = 10.0,
        gain: float = 0.2,
        dt: float = 0.05,
        enforce: bool = True,
        margin: float = 0.0,
        rotation: str = "keep",
        drift: bool = True,
        escape: dict[str, Any] | None = None,
        rotation_rate: float = ROTATION_RATE,
        near_distance: float | None = NEAR_DISTANCE,
        observer: dict[str, Any] | None = None,
        z_refine: int = 0,
        release_guard: bool = False,
    ) -> None:
        require_pose_actions(env, "CBFActionWrapper")
        require_scene(env, "CBFActionWrapper")
        for name, value in (("enforce", enforce), ("drift", drift), ("release_guard", release_guard)):
            if not isinstance(value, (bool, np.bool_)):
                raise TypeError(f"{name} must be a bool, got {value!r}")
        self._filter_kwargs = {"mode": mode, "alpha": alpha, "k": k, "gain": gain, "dt": dt, "margin": margin,
                               "rotation": rotation, "rotation_rate": rotation_rate, "z_refine": z_refine}
        self.filter = EllipsoidCBF(**self._filter_kwargs)  # checks mode, rotation and the numbers
        if escape is not None and not isinstance(escape, dict):
            raise TypeError(f"escape must be a dict of StallEscape arguments or None, got {escape!r}")
        self.escape = None if escape is None else StallEscape(**escape)
        if observer is not None and not isinstance(observer, dict):
            raise TypeError(f"observer must be a dict of TrackingObserver arguments or None, got {observer!r}")
        self.observer = None if observer is None else TrackingObserver(dt=dt, rotation_rate=rotation_rate, **observer)
        gym.utils.RecordConstructorArgs.__init__(
            self, mode=mode, alpha=alpha, k=k, gain=gain, dt=dt, enforce=enforce, margin=margin, rotation=rotation,
            drift=drift, escape=escape, rotation_rate=rotation_rate, near_distance=near_distance, observer=observer,
            z_refine=z_refine, release_guard=release_guard,
        )
        gym.Wrapper.__init__(self, env)
        self.enforce = bool(enforce)
        self.drift = bool(drift)
        self.release_guard = bool(release_guard)
        self._held_count = 0
        self.near_distance = None if near_distance is None else positive_float("near_distance", near_distance)
        self._scene = env.unwrapped.scene  # looked up again on each reset (the env may have been rebuilt)
        self._fit_id: object = None  # the producer's ``fit_id`` of the obstacles below (None: compare the rows)
        self._obstacle_rows: bytes | None = None  # the valid obstacle rows the obstacles below were built from
        self._obstacles: list[Ellipsoid] = []
        self._obstacle_centers = np.zeros((0, 3))
        self._reach = np.zeros(0)
        self._far_gaps: np.ndarray | None = None
        self._slots = 0
        self._protected: dict[str, Any] = {}
        self._slot_names: tuple[str, ...] = ()
        self._slot_twists: tuple[str, ...] = ()
        self._slot_rows: dict[str, int] = {}
        self._body_names: tuple[str, ...] = ()  # the protected bodies last handed to the filter, and their slots
        self._body_rows = np.zeros(0, dtype=np.int64)
        self._body_row_list: list[int] | None = None  # ``_body_rows`` as the list ``_body_names`` was built from
        self._slot_links = np.zeros(0, dtype=np.int64)  # per slot, its link's index in ``_links``; -1 on the EE
        self._links: tuple[str, ...] = ()
        self._intervention_count = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._scene = self.env.unwrapped.scene
        ellipsoids = self._read(info)
        position, quat = self._scene.ee_pose()
        offset = quat_to_matrix(quat).T @ (np.asarray(ellipsoids["ee_center"]) - position)
        self.filter = EllipsoidCBF(**self._filter_kwargs, ee_semi_axes=ellipsoids["ee_semi_axes"], ee_offset=offset)
        self._intervention_count = 0
        self._held_count = 0
        if self.escape is not None:
            self.escape.reset()
        if self.observer is not None:
            self.observer.reset()
        protected, _ = self._protected_bodies(position, every_slot=True)
        ellipsoids = [Ellipsoid.trusted(*fields) for fields in zip(protected.centers, protected.rotations,
                                                                   protected.semi_axes)]
        pairs = np.array([[barrier(ellipsoid, obstacle, _initial_z(ellipsoid, obstacle)).h
                           for obstacle in self._obstacles] for ellipsoid in ellipsoids]).reshape(len(ellipsoids),
                                                                                                  len(self._obstacles))
        h = pairs.min(axis=0) if ellipsoids else np.full(len(self._obstacles), np.inf)
        report = FilterReport(h, float(h.min(initial=np.inf)), False, True, 0.0, 0.0, pair_h=pairs,
                              protected=protected.names)
        info["cbf"] = self._record(np.zeros(7), np.zeros(7), report, active=False, intervened=False, escaping=False,
                                   held=False)
        return obs, info

    def step(self, action):
        received = np.array(action, dtype=np.float64)
        if received.shape != (7,):
            raise ValueError(f"action must have shape (7,), got {received.shape}")
        nominal = clip_pose_action(received).action
        active = bool(self._obstacles)
        escaping = self.escape is not None and self.escape.active
        reference = self.escape.reference(nominal) if escaping else nominal
        pose = self._scene.ee_pose() if active or self.observer is not None else None
        disturbance = None if self.observer is None else self.observer.estimate(*pose)
        if active:
            bodies, pairs = self._protected_bodies(pose[0], disturbance=disturbance)
            safe, report = self.filter.filter_protected(reference, bodies, self._obstacles, pairs)
        else:
            self._far_gaps = None
            safe, report = self.filter.filter_protected(reference, (), ())
        if self.escape is not None:
            self.escape.update(nominal, safe, intervened=report.intervened)
        held = self.release_guard and float(safe[6]) <= 0.0 and self._drop_lands_on_obstacle()
        if held:
            safe = safe.copy()
            safe[6] = 1.0
            self._held_count += 1
        intervened = bool(report.intervened) or escaping or held
        self._intervention_count += intervened
        applied = safe if self.enforce else nominal
        if self.observer is not None:
            self.observer.applied(applied)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        self._read(info)
        info["cbf"] = self._record(received, safe, report, active=active, intervened=intervened, escaping=escaping,
                                   held=held, disturbance=disturbance)
        return obs, reward, terminated, truncated, info

    def _read(self, info: dict[str, Any]) -> dict[str, Any]:
        """Keep the valid obstacles (first ``count`` rows) and the protected slots of ``info["ellipsoids"]``: the rows are
        read again only when its ``fit_id`` changes (every step for a producer without one)."""
        producer = "EllipsoidFitWrapper (inside ObstacleGroundingWrapper)"
        ellipsoids = require_info(info, "ellipsoids", "CBFActionWrapper", producer)
        if not ellipsoids.keys() >= _PROTECTED_KEYS:
            missing = [key for key in PROTECTED_FIELDS if key not in ellipsoids]
            raise StackError(f"info['ellipsoids'] lacks {missing}: its producer must write the protected "
                               "ellipsoids (see docs/info_contract.md; EllipsoidFitWrapper does)")
        fit_id = ellipsoids.get("fit_id")
        if fit_id is None or fit_id != self._fit_id:  # the same fit: the same obstacles (the filter keeps its cache)
            self._fit_id = fit_id
            count = int(ellipsoids["count"])
            center, rotation, semi_axes = (np.asarray(ellipsoids[key], dtype=np.float64)[:count]
                                           for key in OBSTACLE_FIELDS)
            rows = center.tobytes() + rotation.tobytes() + semi_axes.tobytes()
            if rows != self._obstacle_rows:  # without a fit_id, the rows themselves say whether the fit changed
                self._obstacle_rows = rows
                self._obstacles = [Ellipsoid(*fields) for fields in zip(center, rotation, semi_axes)]
                self._obstacle_centers = center.reshape(-1, 3)
                self._reach = semi_axes.max(axis=1) if count else np.zeros(0)
        self._slots = len(ellipsoids["center"])
        self._protected = {key: ellipsoids[key] for key in PROTECTED_FIELDS}
        names, twists = ellipsoids["protected_names"], ellipsoids["protected_twist"]
        if names != self._slot_names or twists != self._slot_twists:  # fixed by the fit layer: set up once
            self._slot_names, self._slot_twists = tuple(names), tuple(twists)
            self._body_row_list = None
            self._slot_rows = {name: row for row, name in enumerate(self._slot_names)}
            self._links = tuple(dict.fromkeys(twist for twist in self._slot_twists if twist != EE_TWIST))
            self._slot_links = np.array([-1 if twist == EE_TWIST else self._links.index(twist)
                                         for twist in self._slot_twists], dtype=np.int64)
        return ellipsoids

    def _protected_bodies(self, ee_position: np.ndarray, *, every_slot: bool = False,
                          disturbance: np.ndarray | None = None) -> tuple[ProtectedBodies, np.ndarray | None]:
        """The active protected slots near an obstacle (all active ones with ``every_slot``), with their
        levers, twist maps and drift, and the (bodies, obstacles) mask of the pairs that get rows
        (``None``: every pair). ``ee_position`` is the end-effector site now; ``disturbance`` (the
        tracking observer's ŵ) is the drift of the slots that ride on the end effector.

        A pair farther apart than ``near_distance`` (a lower bound: centre distance minus both
        largest semi-axes) gets no row this step, and a slot with no near pair no rows at all: no
        part of the robot moves that far in one control step, and a row returns as soon as its pair
        comes closer. Only the links with a near slot get their Jacobians computed (none at all
        when no link is near).
        """
        slots = self._protected
        prune = bool(self._obstacles) and self.near_distance is not None and not every_slot
        rows, pairs, far_gaps, any_far, on_link, body_links = _near_slots(
            slots["protected_center"], slots["protected_semi_axes"], slots["protected_active"], self._obstacle_centers,
            self._reach, self.near_distance if prune else math.inf, prune, self._slot_links, len(self._links))
        self._far_gaps = far_gaps if any_far else None  # what the record reports for them: a lower bound of h
        links = tuple(link for link, kinematics_row in zip(self._links, on_link.tolist()) if kinematics_row >= 0)
        link_arrays = _NO_LINKS
        if links:
            kinematics = self._scene.link_kinematics(links)
            link_arrays = tuple(np.asarray(array, dtype=np.float64)
                                for array in (kinematics.positions, kinematics.twist_maps, kinematics.drift))
        arrays = _rows_bodies(rows, body_links, slots["protected_center"], slots["protected_rotation"],
                              slots["protected_semi_axes"], np.asarray(ee_position, dtype=np.float64),
                              _NO_TWIST if disturbance is None else disturbance, *link_arrays, self.drift)
        self._body_rows = rows  # the record's slot of each body (its names are the filter report's ``protected``)
        row_list = rows.tolist()
        if row_list != self._body_row_list:  # the same bodies keep the same names tuple (the filter checked it)
            names = slots["protected_names"]
            self._body_row_list, self._body_names = row_list, tuple([names[row] for row in row_list])
        return ProtectedBodies(self._body_names, *arrays), pairs if prune else None

    def _drop_lands_on_obstacle(self) -> bool:
        """Whether the carried object, let go now, would land on an obstacle (``release_guard``): its ellipsoid's
        centre lies over an obstacle ellipsoid (inside its shadow on the horizontal plane, above its top)."""
        row = self._slot_rows.get(CARRIED_SLOT)
        slots = self._protected
        if row is None or not self._obstacles or not slots["protected_active"][row]:
            return False
        center = np.asarray(slots["protected_center"][row], dtype=np.float64)
        return any(_over(center, obstacle) for obstacle in self._obstacles)

    def _record(self, nominal: np.ndarray, safe: np.ndarray, report: FilterReport, *, active: bool, intervened: bool,
                escaping: bool, held: bool, disturbance: np.ndarray | None = None) -> dict[str, Any]:
        """``info["cbf"]``; ``nominal`` and ``disturbance`` are fresh arrays nothing else keeps."""
        rows = (self._body_rows if report.protected is self._body_names
                else np.array([self._slot_rows[name] for name in report.protected], dtype=np.int64))
        far = self._far_gaps  # pairs beyond near_distance: their distance's lower bound
        h, h_min, pairs = _recorded_h(self._slots, len(self._slot_names), np.asarray(report.h, dtype=np.float64),
                                      rows, np.asarray(report.pair_h, dtype=np.float64),
                                      _NO_GAPS if far is None else far)
        safe_action = np.array(safe, dtype=np.float64)
        correction = safe_action - nominal
        return {
            "h": h,
            "h_min": h_min,
            "h_pairs": pairs,
            "binding": report.binding[0][0] if report.binding else "",
            "intervened": intervened,
            "feasible": bool(report.feasible),
            "fallback": str(report.fallback),
            "rows_used": int(report.rows_used),
            "nominal_action": nominal,
            "safe_action": safe_action,
            "correction_norm": math.sqrt(correction.dot(correction)),  # np.linalg.norm's own sum, without its checks
            "solve_us": float(report.solve_us),
            "active": active,
            "intervention_count": self._intervention_count,
            "escaping": escaping,
            "escape_count": self.escape.count if self.escape is not None else 0,
            "release_held": held,
            "release_held_count": self._held_count,
            "disturbance": _NO_TWIST.copy() if disturbance is None else disturbance,
            "enforced": self.enforce,
        }


def _over(point: np.ndarray, obstacle: Ellipsoid) -> bool:
    """Whether ``point`` lies over ``obstacle``: the vertical line through it meets the ellipsoid (the point's
    horizontal offset d from the centre has dᵀ S⁻¹ d ≤ 1, S the xy block of Q̄², the shadow's ellipse) and the
    ellipsoid's top (its centre's height plus √(Q̄²)₂₂) is below the point.

    Example:
        >>> mug = Ellipsoid(np.array([0.0, 0.0, 1.0]), np.eye(3), np.array([0.04, 0.04, 0.06]))
        >>> _over(np.array([0.03, 0.0, 1.1]), mug), _over(np.array([0.05, 0.0, 1.1]), mug)  # in its 4 cm shadow?
        (True, False)
        >>> _over(np.array([0.0, 0.0, 1.05]), mug)  # beside its top (1.06), not over it
        False
    """
    spread = obstacle.radius_matrix @ obstacle.radius_matrix
    offset = point[:2] - obstacle.center[:2]
    return bool(obstacle.center[2] + math.sqrt(spread[2, 2]) < point[2]
                and offset @ np.linalg.solve(spread[:2, :2], offset) <= 1.0)


# never written: inputs of the kernels below (writable, so that they share the compiled code of the other inputs)
_NO_TWIST = np.zeros(6)
_NO_LINKS = (np.zeros((0, 3)), np.zeros((0, 6, 6)), np.zeros((0, 6)))
_NO_GAPS = np.zeros((0, 0))


@numba.njit(cache=True)
def _near_slots(centers, semi_axes, active, obstacle_centers, reach, near_distance, prune, slot_links, link_count):
    """Which protected slots get rows (:meth:`CBFActionWrapper._protected_bodies`), in one compiled call.

    Returns ``rows``: the active slots, with ``prune`` only those with a pair whose gap (centre distance minus both
    largest semi-axes) is at most ``near_distance``; ``pairs`` (len(rows), J): those pairs; ``far_gaps`` (P, J): the
    gap of every other active pair, +inf elsewhere, and whether there is one; ``on_link`` (L,): per link, its row
    among the links with a near slot (in link order), -1 without one; ``body_links``: per row, its link's row, -1
    for a slot on the end effector.
    """
    count, obstacles = centers.shape[0], obstacle_centers.shape[0]
    near = active.copy()
    close = np.zeros((count, obstacles), dtype=np.bool_)
    far_gaps = np.full((count, obstacles), math.inf)
    any_far = False
    if prune:
        for slot in range(count):
            largest = 0.0  # an inactive slot's NaN semi-axes count as 0 (its NaN centre keeps its gaps NaN: never close)
            for axis in range(3):
                if semi_axes[slot, axis] > largest:
                    largest = semi_axes[slot, axis]
            near_pair = False
            for obstacle in range(obstacles):
                d0 = centers[slot, 0] - obstacle_centers[obstacle, 0]
                d1 = centers[slot, 1] - obstacle_centers[obstacle, 1]
                d2 = centers[slot, 2] - obstacle_centers[obstacle, 2]
                gap = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - (largest + reach[obstacle])
                is_close = gap <= near_distance and active[slot]
                close[slot, obstacle] = is_close
                near_pair |= is_close
                if active[slot] and not is_close:
                    far_gaps[slot, obstacle] = gap
                    any_far = True
            near[slot] = near_pair
    rows = np.nonzero(near)[0]
    on_link = np.full(link_count, -1)
    for slot in rows:
        if slot_links[slot] >= 0:
            on_link[slot_links[slot]] = 0
    used = 0
    for link in range(link_count):
        if on_link[link] == 0:
            on_link[link] = used
            used += 1
    body_links = np.full(rows.size, -1)
    for body in range(rows.size):
        if slot_links[rows[body]] >= 0:
            body_links[body] = on_link[slot_links[rows[body]]]
    pairs = np.empty((rows.size, obstacles), dtype=np.bool_)
    for body in range(rows.size):
        pairs[body] = close[rows[body]]
    return rows, pairs, far_gaps, any_far, on_link, body_links


@numba.njit(cache=True)
def _rows_bodies(rows, body_links, centers, rotations, semi_axes, ee_position, disturbance, link_positions,
                 link_twist_maps, link_drift, drift):
    """The :class:`ProtectedBodies` arrays of slots ``rows``: a slot on the end effector (``body_links`` -1) moves with
    its twist (the identity map, lever from the EE site, ``disturbance`` as drift), one on a link with that row of the
    ``link_*`` kinematics (its drift only with ``drift``)."""
    count = rows.size
    body_centers, body_rotations, body_semi_axes = np.empty((count, 3)), np.empty((count, 3, 3)), np.empty((count, 3))
    levers, twist_maps, drifts = np.empty((count, 3)), np.zeros((count, 6, 6)), np.zeros((count, 6))
    for body in range(count):
        row, link = rows[body], body_links[body]
        body_centers[body], body_rotations[body], body_semi_axes[body] = centers[row], rotations[row], semi_axes[row]
        if link >= 0:
            for axis in range(3):
                levers[body, axis] = centers[row, axis] - link_positions[link, axis]
            twist_maps[body] = link_twist_maps[link]
            if drift:
                drifts[body] = link_drift[link]
        else:
            for axis in range(3):
                levers[body, axis] = centers[row, axis] - ee_position[axis]
            for axis in range(6):
                twist_maps[body, axis, axis] = 1.0
            drifts[body] = disturbance
    return body_centers, body_rotations, body_semi_axes, levers, twist_maps, drifts


@numba.njit(cache=True)
def _recorded_h(slots, protected, report_h, rows, pair_h, far_gaps):
    """``h`` (M,), ``h_min`` and ``h_pairs`` (P, M) of the record: the filter's values (its pair rows are slots
    ``rows``), +inf elsewhere, lowered to the ``far_gaps`` (P, J) of the pruned pairs (numpy's NaN-propagating
    minimum)."""
    h = np.full(slots, math.inf)
    h[:report_h.size] = report_h
    pairs = np.full((protected, slots), math.inf)
    if pair_h.size:
        for body in range(rows.size):
            pairs[rows[body], :pair_h.shape[1]] = pair_h[body]
    for obstacle in range(far_gaps.shape[1]):
        lowest = far_gaps[0, obstacle]
        for slot in range(protected):
            pairs[slot, obstacle] = _minimum(pairs[slot, obstacle], far_gaps[slot, obstacle])
            lowest = _minimum(lowest, far_gaps[slot, obstacle])
        h[obstacle] = _minimum(h[obstacle], lowest)
    h_min = math.inf
    for value in h:
        h_min = _minimum(h_min, value)
    return h, h_min, pairs


@numba.njit(cache=True, inline="always")
def _minimum(a, b):
    return a if a < b or a != a else b


def _initial_z(ee: Ellipsoid, obstacle: Ellipsoid) -> np.ndarray:
    """The filter's first virtual vector: unit, from the protected ellipsoid's centre to the obstacle's (+x if equal)."""
    direction = obstacle.center - ee.center
    norm = np.linalg.norm(direction)
    return direction / norm if norm > 0.0 else np.array([1.0, 0.0, 0.0])
