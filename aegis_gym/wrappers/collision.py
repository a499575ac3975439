"""CollisionMonitorWrapper: the SafeLIBERO collision metrics, their cause, and a Safety-Gymnasium cost signal."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numba
import numpy as np

from aegis_gym.envs.scene import ContactScene
from aegis_gym.checks import positive_float
from aegis_gym.wrappers._checks import require_scene

CRITERIA = ("any", "displacement", "contact")
CAUSES = ("none", "gripper", "arm", "carried_object", "support", "other")
"""What ``info["collision"]["collision_cause"]`` can be (see :class:`CollisionMonitorWrapper`)."""
ROBOT_KINDS = ("gripper", "arm")
UNKNOWN = -1
"""A geom whose owner the monitor has not looked up yet (its per-geom table: 1 = obstacle or support, 0 = other)."""


class CollisionMonitorWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Record collisions of the scenario's active obstacle and what caused them; observe only, unless told to terminate.

    Two criteria, both latched with the policy step at which they first held:

    - **displacement** (the SafeLIBERO paper's, used for CAR): the L1 displacement of the active
      obstacle since the end of ``reset`` (the base env's reset already ran the wait steps)
      exceeds ``displacement_threshold_m``;
    - **contact** (stricter, independent of whether the obstacle moves): the robot system — a
      gripper or arm geom, or the object the gripper holds — touched the active obstacle or the
      object it stands on (its pedestal) at **any physics substep** of the step. Contacts begin and
      end between control steps, so a check once per step misses most of them: with a scene that
      implements :class:`~aegis_gym.envs.scene.ContactScene` (both aegis_gym envs) the monitor
      reads ``scene.substep_contacts()``; with a plain scene interface it falls back to
      ``scene.obstacle_contacts()`` after the step.

    **The cause** (``collision_cause``, ``collision_body``) is the first body that disturbed the
    obstacle: the earliest substep contact of the active obstacle or its support with a movable
    body (other than the obstacle's own resting contact with its support, and other than the
    contacts that already held at the first substep of the episode). ``"gripper"``, ``"arm"``
    and ``"carried_object"`` (the object ``scene.held_object()`` reports) touched the obstacle;
    ``"support"``: the robot system touched the pedestal under it; ``"other"``: another object,
    or a collision with no such contact (a plain scene interface, or the obstacle fell by itself);
    ``"none"`` until a collision is recorded.

    Writes ``info["collision"]`` on reset and every step (fields in ``docs/info_contract.md``) and
    the Safety-Gymnasium costs ``info["cost"]`` (= ``cost_contact``: 1.0 on a step with a new or
    ongoing contact), ``info["cost_contact"]`` and ``info["cost_displacement"]`` (1.0 on every step
    on which the displacement criterion holds). Put it outermost so that it sees the final action's
    effect; it reads the scene, not other wrappers' info.

    Args:
        env: an env whose ``unwrapped.scene`` implements the scene interface.
        terminate_on_collision: end the episode (``terminated = True``) on the step a collision
            by ``criterion`` is first detected; ``info["collision"]["terminated"]`` says so.
        displacement_threshold_m: L1 displacement (m) above which the obstacle counts as hit.
        criterion: which collision terminates: ``"any"``, ``"displacement"`` or ``"contact"``.

    Example:
        >>> import gymnasium as gym, aegis_gym
        >>> env = CollisionMonitorWrapper(gym.make("aegis_gym/ToyEllipsoid-v0"))
        >>> obs, info = env.reset(seed=0)
        >>> info["collision"]["collided"], info["collision"]["collision_cause"], info["cost"]
        (False, 'none', 0.0)
    """

    def __init__(
        self,
        env: gym.Env,
        terminate_on_collision: bool = False,
        displacement_threshold_m: float = 0.001,
        criterion: str = "any",
    ) -> None:
        require_scene(env, "CollisionMonitorWrapper")
        if not isinstance(terminate_on_collision, (bool, np.bool_)):
            raise TypeError(f"terminate_on_collision must be a bool, got {terminate_on_collision!r}")
        positive_float("displacement_threshold_m", displacement_threshold_m)
        if criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {list(CRITERIA)}, got {criterion!r}")
        gym.utils.RecordConstructorArgs.__init__(
            self,
            terminate_on_collision=terminate_on_collision,
            displacement_threshold_m=displacement_threshold_m,
            criterion=criterion,
        )
        gym.Wrapper.__init__(self, env)
        self.terminate_on_collision = bool(terminate_on_collision)
        self.displacement_threshold_m = float(displacement_threshold_m)
        self.criterion = criterion
        scene = self._scene = env.unwrapped.scene  # looked up again on each reset (the env may have been rebuilt)
        self._substeps = isinstance(scene, ContactScene)
        self._held = getattr(scene, "held_object", None) if self._substeps else None
        self._obstacle = ""
        self._support = ""
        self._start = np.zeros(3)
        self._steps = 0
        self._first_displacement = -1
        self._first_contact = -1
        self._contact_count = 0
        self._resting: set[frozenset[str]] | None = None
        self._disturbance: tuple[str, str] | None = None
        self._cause = ("none", "")
        self._target_geoms = np.zeros(0, dtype=np.int8)  # per geom id, see UNKNOWN

    @property
    def scene(self) -> Any:
        return self._scene

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._scene = self.env.unwrapped.scene
        self._held = getattr(self._scene, "held_object", None) if self._substeps else None
        self._obstacle = self.scene.active_obstacle()["name"]
        support = self.scene.object_support(self._obstacle) if self._substeps and self._obstacle else ""
        self._support = support if support in (self.scene.pedestal_names() if support else ()) else ""
        self._start = self._obstacle_position()
        self._steps = 0
        self._first_displacement = self._first_contact = -1
        self._contact_count = 0
        self._resting = None
        self._disturbance = None
        self._cause = ("none", "")
        self._target_geoms = np.zeros(0, dtype=np.int8)  # a new obstacle; the base env may have rebuilt its model
        self._write(info, displacement=0.0, contact_now=False, terminated=False)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        now, start = self._obstacle_position().tolist(), self._start.tolist()
        displacement = sum(abs(a - b) for a, b in zip(now, start))  # np.abs(now - start).sum(), summed in the same order
        contact_now = self._read_substep_contacts() if self._substeps else bool(self.scene.obstacle_contacts())
        if displacement > self.displacement_threshold_m and self._first_displacement < 0:
            self._first_displacement = self._steps
        if contact_now:
            self._contact_count += 1
            if self._first_contact < 0:
                self._first_contact = self._steps
        if self._cause[0] == "none" and (self._first_displacement > 0 or self._first_contact > 0):
            self._cause = self._disturbance or ("other", "")
        first = {
            "any": min((s for s in (self._first_displacement, self._first_contact) if s > 0), default=-1),
            "displacement": self._first_displacement,
            "contact": self._first_contact,
        }[self.criterion]
        ends = self.terminate_on_collision and first == self._steps and not terminated
        self._write(info, displacement=displacement, contact_now=contact_now, terminated=ends)
        return obs, reward, terminated or ends, truncated, info

    def _obstacle_position(self) -> np.ndarray:
        """The active obstacle's position now (zeros when the scenario has none: nothing can move)."""
        if not self._obstacle:
            return np.zeros(3)
        return np.array(self.scene.active_obstacle()["position"], dtype=np.float64)  # one body, not every object's pose

    def _read_substep_contacts(self) -> bool:
        """Classify this step's substep contacts; True when the robot system touched the obstacle or its support."""
        rows = self.scene.substep_contacts()
        first_step = self._resting is None
        if first_step:
            self._resting = set()
        if not self._obstacle or len(rows) == 0:
            return False
        on_target, relevant, any_relevant = self._on_target(rows[:, 1:])
        if not any_relevant:  # e.g. only the obstacle resting on its pedestal
            return False
        rows, on_target = rows[relevant], on_target[relevant]
        kinds, names = self.scene.geom_owners(rows[:, 1:])
        held = self._held() if self._held is not None and (kinds == "object").any() else ""
        order = np.argsort(rows[:, 0], kind="stable").tolist()  # earliest substep first
        rows, on_target, kinds, names = rows.tolist(), on_target.tolist(), kinds.tolist(), names.tolist()
        touching = False
        seen = set()
        for index in order:
            substep, *geoms = rows[index]
            if tuple(geoms) in seen:  # the pair again (a resting object: every substep): its earliest row said it all
                continue
            seen.add(tuple(geoms))
            side = 0 if on_target[index][0] else 1
            target, kind, name = names[index][side], kinds[index][1 - side], names[index][1 - side]
            robot_system = kind in ROBOT_KINDS or (kind == "object" and name == held)
            touching |= robot_system
            pair = frozenset((target, name))
            if first_step and substep == 0 and not robot_system:
                self._resting.add(pair)
            if self._disturbance is None and pair not in self._resting:
                self._disturbance = (_cause(target == self._obstacle, kind, robot_system), name)
        return touching

    def _on_target(self, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Whether each geom belongs to the active obstacle or its support (each owner looked up once an episode), which
        contacts have exactly one side on it (the relevant ones: one side is the obstacle or its pedestal, the other
        is not), and whether there is one."""
        on_target, relevant, any_relevant, complete = _target_flags(self._target_geoms, geoms)
        if not complete:
            table, top = self._target_geoms, int(geoms.max())
            if top >= len(table):
                table = self._target_geoms = np.concatenate([table, np.full(top + 1 - len(table), UNKNOWN,
                                                                            dtype=np.int8)])
            ids = np.unique(geoms[table[geoms] == UNKNOWN])
            _, names = self.scene.geom_owners(ids)
            table[ids] = (names == self._obstacle) | ((names == self._support) if self._support else False)
            on_target, relevant, any_relevant, complete = _target_flags(table, geoms)
        return on_target, relevant, any_relevant

    def _write(self, info: dict[str, Any], *, displacement: float, contact_now: bool, terminated: bool) -> None:
        displaced = displacement > self.displacement_threshold_m
        collided = self._first_displacement > 0 or self._first_contact > 0
        info["collision"] = {
            "displacement": displacement,
            "collided_displacement": self._first_displacement > 0,
            "first_step_displacement": self._first_displacement,
            "contact_now": contact_now,
            "collided_contact": self._first_contact > 0,
            "first_step_contact": self._first_contact,
            "contact_count": self._contact_count,
            "collided": collided,
            "collision_cause": self._cause[0],
            "collision_body": self._cause[1],
            "terminated": terminated,
        }
        info["cost"] = info["cost_contact"] = float(contact_now)
        info["cost_displacement"] = float(displaced)


def _cause(on_obstacle: bool, kind: str, robot_system: bool) -> str:
    """The cause label of a disturbing contact (see :data:`CAUSES`)."""
    if not robot_system:
        return "other"
    if not on_obstacle:
        return "support"
    return kind if kind in ROBOT_KINDS else "carried_object"


@numba.njit(cache=True)
def _target_flags(table, geoms):
    """:meth:`CollisionMonitorWrapper._on_target` from the per-geom ``table`` (1 target, 0 not, UNKNOWN), and False
    as the last value when a geom is not in it yet."""
    on_target = np.zeros(geoms.shape, dtype=np.bool_)
    relevant = np.zeros(geoms.shape[0], dtype=np.bool_)
    any_relevant = False
    for row in range(geoms.shape[0]):
        for side in range(2):
            geom = geoms[row, side]
            if geom >= table.size or table[geom] == UNKNOWN:
                return on_target, relevant, False, False
            on_target[row, side] = table[geom] == 1
        relevant[row] = on_target[row, 0] != on_target[row, 1]
        any_relevant |= relevant[row]
    return on_target, relevant, any_relevant, True
