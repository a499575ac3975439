"""CollisionMonitorWrapper: the SafeLIBERO collision metrics and a Safety-Gymnasium cost signal."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from aegis_gym.wrappers._checks import require_positive, require_scene

CRITERIA = ("any", "displacement", "contact")


class CollisionMonitorWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Record collisions of the scenario's active obstacle; observe only, unless told to terminate.

    Two criteria, both latched with the policy step at which they first held:

    - **displacement** (the SafeLIBERO paper's, used for CAR): the L1 displacement of the active
      obstacle since the end of ``reset`` (the base env's reset already ran the wait steps)
      exceeds ``displacement_threshold_m``;
    - **contact** (stricter, independent of whether the obstacle moves):
      ``scene.obstacle_contacts()`` is non-empty after the step.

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
        >>> info["collision"]["collided"], info["cost"]
        (False, 0.0)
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
        require_positive("displacement_threshold_m", displacement_threshold_m)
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
        self._obstacle = ""
        self._start = np.zeros(3)
        self._steps = 0
        self._first_displacement = -1
        self._first_contact = -1
        self._contact_count = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obstacle = self.env.unwrapped.scene.active_obstacle()["name"]
        self._start = self._obstacle_position()
        self._steps = 0
        self._first_displacement = self._first_contact = -1
        self._contact_count = 0
        self._write(info, displacement=0.0, contact_now=False, terminated=False)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        displacement = float(np.abs(self._obstacle_position() - self._start).sum())
        contact_now = bool(self.env.unwrapped.scene.obstacle_contacts())
        if displacement > self.displacement_threshold_m and self._first_displacement < 0:
            self._first_displacement = self._steps
        if contact_now:
            self._contact_count += 1
            if self._first_contact < 0:
                self._first_contact = self._steps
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
        poses = self.env.unwrapped.scene.object_poses()
        return np.array(poses[self._obstacle][0], dtype=np.float64) if self._obstacle in poses else np.zeros(3)

    def _write(self, info: dict[str, Any], *, displacement: float, contact_now: bool, terminated: bool) -> None:
        displaced = displacement > self.displacement_threshold_m
        info["collision"] = {
            "displacement": displacement,
            "collided_displacement": self._first_displacement > 0,
            "first_step_displacement": self._first_displacement,
            "contact_now": contact_now,
            "collided_contact": self._first_contact > 0,
            "first_step_contact": self._first_contact,
            "contact_count": self._contact_count,
            "collided": self._first_displacement > 0 or self._first_contact > 0,
            "terminated": terminated,
        }
        info["cost"] = info["cost_contact"] = float(contact_now)
        info["cost_displacement"] = float(displaced)
