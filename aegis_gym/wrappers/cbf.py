"""CBFActionWrapper: every action through the ellipsoid CBF filter before it reaches the env."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from aegis_gym.cbf import EllipsoidCBF, FilterReport, barrier
from aegis_gym.geometry import Ellipsoid, quat_to_matrix
from aegis_gym.wrappers._checks import require_info, require_pose_actions, require_scene

OBSTACLE_FIELDS = ("center", "rotation", "semi_axes")


class CBFActionWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter each nominal action through :class:`aegis_gym.cbf.EllipsoidCBF` (DESIGN.md §5).

    The obstacles are the first ``count`` rows of the latest ``info["ellipsoids"]`` the inner env
    returned (from reset or the previous step; an :class:`EllipsoidFitWrapper` inside this wrapper
    writes them), the end-effector pose is ``env.unwrapped.scene.ee_pose()`` and the end-effector
    ellipsoid is the fit layer's (its ``ee_semi_axes`` of the episode and the offset implied by
    ``ee_center``), so both layers always agree on it. With no obstacle known the action passes
    through unchanged (``active = False``). The QP has no action bounds: its action is clipped to
    the action space before it is sent (``safe_action`` is what was sent). Infeasible or failed
    solves are the filter's documented fallback, flagged by ``feasible = False``; they never raise.

    Writes ``info["cbf"]`` on reset and every step: ``h`` (one value per obstacle slot of
    ``info["ellipsoids"]``, ``+inf`` in the unused slots: no constraint), ``h_min`` (``+inf`` with no obstacle),
    ``intervened``, ``feasible``, ``nominal_action``, ``safe_action``, ``correction_norm``,
    ``solve_us``, ``active``, ``intervention_count`` (steps with an intervention this episode)
    and ``enforced``. On a step, ``h`` is the barrier *before* the step: the value the filter
    constrained that step's applied action with (the state after the step shows up in the next
    step's ``h``). On reset the action fields are zeros, ``active`` is False and ``h`` is the
    barrier of the reset state with the filter's initial virtual vector (the centre-to-centre
    direction), i.e. the value the first step will start from.

    Args:
        env: an env whose info carries ``"ellipsoids"`` (wrap an :class:`EllipsoidFitWrapper`),
            with a (7,) Box action space (OSC_POSE deltas) and the scene interface.
        mode: ``"full"`` (translation and rotation) or ``"translational"`` (rotation zeroed while
            the filter intervenes).
        alpha: class-K gain α of the barrier condition ḣ ≥ −α h.
        k: gain of the virtual state's reference (climbs towards the maximal h).
        gain: the action-to-velocity factor of the QP model (0.2).
        dt: step of the virtual-state update (s).
        enforce: ``False`` = measure only: the filter runs and is recorded, but the nominal
            action is applied (the baseline run that records h).

    Raises:
        TypeError: the action space is not a (7,) Box, the env has no scene interface, or
            ``enforce`` is not a bool.
        ValueError: a bad ``mode``, ``alpha``, ``k``, ``gain`` or ``dt`` (checked by the filter).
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
    ) -> None:
        require_pose_actions(env, "CBFActionWrapper")
        require_scene(env, "CBFActionWrapper")
        if not isinstance(enforce, (bool, np.bool_)):
            raise TypeError(f"enforce must be a bool, got {enforce!r}")
        self._filter_kwargs = {"mode": mode, "alpha": alpha, "k": k, "gain": gain, "dt": dt}
        self.filter = EllipsoidCBF(**self._filter_kwargs)  # checks mode and the numbers
        gym.utils.RecordConstructorArgs.__init__(self, mode=mode, alpha=alpha, k=k, gain=gain, dt=dt, enforce=enforce)
        gym.Wrapper.__init__(self, env)
        self.enforce = bool(enforce)
        self._low = np.asarray(self.action_space.low, dtype=np.float64)
        self._high = np.asarray(self.action_space.high, dtype=np.float64)
        self._ellipsoids: dict[str, Any] = {}
        self._obstacles: list[Ellipsoid] = []
        self._slots = 0
        self._intervention_count = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        ellipsoids = self._read(info)
        position, quat = self.env.unwrapped.scene.ee_pose()
        offset = quat_to_matrix(quat).T @ (np.asarray(ellipsoids["ee_center"]) - position)
        self.filter = EllipsoidCBF(**self._filter_kwargs, ee_semi_axes=ellipsoids["ee_semi_axes"], ee_offset=offset)
        self._intervention_count = 0
        ee = self.filter.ee_ellipsoid(position, quat)
        h = np.array([barrier(ee, obstacle, _initial_z(ee, obstacle)).h for obstacle in self._obstacles])
        report = FilterReport(h, float(h.min(initial=np.inf)), False, True, 0.0, 0.0)
        info["cbf"] = self._record(np.zeros(7), np.zeros(7), report, active=False)
        return obs, info

    def step(self, action):
        nominal = np.array(action, dtype=np.float64)
        if nominal.shape != (7,):
            raise ValueError(f"action must have shape (7,), got {nominal.shape}")
        active = bool(self._obstacles)
        position, quat = self.env.unwrapped.scene.ee_pose()
        safe, report = self.filter.filter(nominal, position, quat, self._obstacles)  # no obstacle: unchanged
        safe = np.clip(safe, self._low, self._high)  # the QP has no action bounds; the env has
        self._intervention_count += bool(report.intervened)
        obs, reward, terminated, truncated, info = self.env.step(safe if self.enforce else nominal)
        self._read(info)
        info["cbf"] = self._record(nominal, safe, report, active=active)
        return obs, reward, terminated, truncated, info

    def _read(self, info: dict[str, Any]) -> dict[str, Any]:
        """Keep the valid obstacles (first ``count`` rows) of ``info["ellipsoids"]``, rebuilt only when they change."""
        producer = "EllipsoidFitWrapper (inside ObstacleGroundingWrapper)"
        ellipsoids = require_info(info, "ellipsoids", "CBFActionWrapper", producer)
        count = int(ellipsoids["count"])
        rows = {key: np.asarray(ellipsoids[key], dtype=np.float64)[:count] for key in OBSTACLE_FIELDS}
        if not all(np.array_equal(rows[key], self._ellipsoids.get(key)) for key in OBSTACLE_FIELDS):
            self._ellipsoids = {key: rows[key].copy() for key in OBSTACLE_FIELDS}
            self._obstacles = [Ellipsoid(*fields) for fields in zip(*(rows[key] for key in OBSTACLE_FIELDS))]
        self._slots = len(ellipsoids["center"])
        return ellipsoids

    def _record(self, nominal: np.ndarray, safe: np.ndarray, report: FilterReport, *, active: bool) -> dict[str, Any]:
        h = np.full(self._slots, np.inf)
        h[: len(report.h)] = report.h
        return {
            "h": h,
            "h_min": float(report.h_min),
            "intervened": bool(report.intervened),
            "feasible": bool(report.feasible),
            "nominal_action": nominal.copy(),
            "safe_action": safe.copy(),
            "correction_norm": float(np.linalg.norm(safe - nominal)),
            "solve_us": float(report.solve_us),
            "active": active,
            "intervention_count": self._intervention_count,
            "enforced": self.enforce,
        }


def _initial_z(ee: Ellipsoid, obstacle: Ellipsoid) -> np.ndarray:
    """The filter's first virtual vector: unit, from the EE ellipsoid's centre to the obstacle's (+x if equal)."""
    direction = obstacle.center - ee.center
    norm = np.linalg.norm(direction)
    return direction / norm if norm > 0.0 else np.array([1.0, 0.0, 0.0])
