"""Stall escape: when the filter keeps cancelling a policy's motion, steer the reference over the obstacle.

A CBF filter is a projection: a nominal motion that points into an obstacle keeps only its
component along the obstacle's surface, and when that component is small (the policy aims
straight through, or into the corner between an obstacle and its pedestal) the robot stalls in
front of it until the episode times out. A safety-blind policy (the scripted expert, a VLA that
never saw obstacles) does not replan, so the stall is permanent.

:class:`StallEscape` watches the filter's results and, after ``window`` consecutive *blocked*
steps (the filter intervened and left less than ``blocked_ratio`` of the nominal translation,
and the nominal translation ran mostly across ``direction``: a blocked *descent* onto a grasp next to
an obstacle is not helped by climbing),
raises the **reference**'s velocity along ``direction`` (default: straight up, over obstacles that
stand on a table) to at least ``speed``, keeping its other components, until the filter has not intervened for ``release_steps``
steps (the way is clear) or ``max_steps`` have passed. When the policy's gripper command changes sign
(it closes or opens the gripper), the count starts again and the next ``grasp_steps`` steps do not
count: a policy that grasps or releases means to stay where it is, and lifting the hand then would
close the fingers on nothing. Only the reference changes: the action
that is sent is still the filter's certified solution, so the escape cannot break the barrier
condition; it only chooses which safe action is closest to what the policy wants.

Example:
    >>> escape = StallEscape(window=2, release_steps=1)
    >>> push = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
    >>> for _ in range(2):  # the filter cancels the push twice: blocked
    ...     escape.update(push, np.array([0.05, 0.0, 0.0, 0, 0, 0, -1.0]), intervened=True)
    >>> escape.active, escape.reference(push)[:3].tolist()
    (True, [1.0, 0.0, 1.0])
    >>> escape.reference(np.array([1.0, 0.0, -0.8, 0, 0, 0, -1.0]))[:3].tolist()  # a descent becomes a climb
    [1.0, 0.0, 1.0]
    >>> escape.update(push, push, intervened=False); escape.active  # free again
    False
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from aegis_gym.checks import finite_array, positive_float

__all__ = ["StallEscape"]


@dataclass
class StallEscape:
    """Reference shaping for a filter that keeps blocking a policy (see the module docstring).

    Args:
        window: consecutive blocked steps that engage the escape (≥ 1).
        blocked_ratio: a step is blocked when the filter intervened and the safe translation is
            shorter than this share of the nominal one.
        min_speed: nominal translations shorter than this (action units) are not attempts to move.
        min_across: the least share of the nominal translation's length that must lie across
            ``direction`` for a blocked step to count (0.5: at least as much sideways as along).
        speed: the least velocity along ``direction`` of the escaping reference (action units, > 0).
        direction: (3,) world direction of the escape (normalised); up by default.
        max_steps: longest escape (steps, ≥ 1); then it waits for a new stall.
        release_steps: consecutive steps without intervention that end an escape (≥ 1).
        grasp_steps: after the nominal gripper command changes sign (the policy closes or opens the
            gripper) no step counts as blocked for this many steps and the count starts again
            (≥ 0; 0: off): a policy that grasps or releases means to stay where it is.

    Attributes:
        active: escaping now (the next :meth:`reference` includes the escape).
        count: escapes engaged since :meth:`reset`.
    """

    window: int = 10
    blocked_ratio: float = 0.25
    min_speed: float = 0.1
    min_across: float = 0.5
    speed: float = 1.0
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    max_steps: int = 60
    release_steps: int = 5
    grasp_steps: int = 15
    active: bool = field(default=False, init=False)
    count: int = field(default=0, init=False)
    _blocked: int = field(default=0, init=False, repr=False)
    _free: int = field(default=0, init=False, repr=False)
    _escaping: int = field(default=0, init=False, repr=False)
    _gripper: float = field(default=0.0, init=False, repr=False)
    _since_gripper: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        for name, least in (("window", 1), ("max_steps", 1), ("release_steps", 1), ("grasp_steps", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
                raise ValueError(f"{name} must be an int >= {least}; got {value!r}")
        self.blocked_ratio = positive_float("blocked_ratio", self.blocked_ratio)
        self.min_speed = positive_float("min_speed", self.min_speed, allow_zero=True)
        self.min_across = positive_float("min_across", self.min_across, allow_zero=True)
        self.speed = positive_float("speed", self.speed)
        direction = finite_array("direction", self.direction, (3,))
        norm = float(np.linalg.norm(direction))
        if not norm > 0.0:
            raise ValueError(f"direction must be non-zero; got {direction.tolist()}")
        self.direction = tuple((direction / norm).tolist())
        self.reset()

    def reset(self) -> None:
        """Start an episode: no stall, no escape."""
        self.active, self.count = False, 0
        self._blocked = self._free = self._escaping = 0
        self._gripper, self._since_gripper = 0.0, self.grasp_steps

    def reference(self, nominal: np.ndarray) -> np.ndarray:
        """The action the filter should project: ``nominal``, its velocity along ``direction`` raised to
        at least ``speed`` while :attr:`active` (the other components kept; inside the box [-1, 1])."""
        if not self.active:
            return nominal
        reference = np.array(nominal, dtype=np.float64)
        direction = np.asarray(self.direction)
        along = float(reference[:3] @ direction)
        reference[:3] = np.clip(reference[:3] + max(self.speed - along, 0.0) * direction, -1.0, 1.0)
        return reference

    def update(self, nominal: np.ndarray, safe: np.ndarray, *, intervened: bool) -> None:
        """Feed one filter step (the nominal action, the safe one, whether the filter intervened)."""
        gripper = float(nominal[6])
        if gripper * self._gripper < 0.0:  # the policy closes or opens the gripper
            self._since_gripper = 0
        elif self._since_gripper < self.grasp_steps:
            self._since_gripper += 1
        if gripper != 0.0:
            self._gripper = gripper
        if self.active:
            self._escaping += 1
            self._free = 0 if intervened else self._free + 1
            if self._free >= self.release_steps or self._escaping >= self.max_steps:
                self.active = False
                self._blocked = self._free = self._escaping = 0
            return
        n0, n1, n2 = np.asarray(nominal, dtype=np.float64)[:3].tolist()
        s0, s1, s2 = np.asarray(safe, dtype=np.float64)[:3].tolist()
        wanted = math.sqrt(n0 ** 2 + n1 ** 2 + n2 ** 2)
        got = math.sqrt(s0 ** 2 + s1 ** 2 + s2 ** 2)
        along = n0 * self.direction[0] + n1 * self.direction[1] + n2 * self.direction[2]
        across = math.sqrt(max(wanted * wanted - along * along, 0.0))
        blocked = (intervened and wanted >= self.min_speed and got < self.blocked_ratio * wanted
                   and across >= self.min_across * wanted and self._since_gripper >= self.grasp_steps)
        self._blocked = self._blocked + 1 if blocked else 0
        if self._blocked >= self.window:
            self.active = True
            self.count += 1
            self._escaping = self._free = 0
