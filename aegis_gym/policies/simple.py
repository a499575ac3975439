"""Baseline policies that need no model: the zero policy and a seeded uniform-random policy."""

from __future__ import annotations

from typing import Any

import numpy as np

from aegis_gym.checks import count, float_in
from aegis_gym.policies.base import Policy

GRIPPER_OPEN = -1.0


class ZeroPolicy(Policy):
    """Hold still with the gripper open: always ``[0, 0, 0, 0, 0, 0, -1]`` (LIBERO's wait action).

    Example:
        >>> ZeroPolicy().act({}, {}).tolist()
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
    """

    def act(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        action = np.zeros(7)
        action[6] = GRIPPER_OPEN
        return action

    def needs_images(self) -> bool:
        return False


class RandomPolicy(Policy):
    """Uniform random motion: the six pose deltas from U[−scale, scale], the gripper fixed or random.

    The generator is seeded once here, so a sequence of actions is reproducible from ``seed``;
    :meth:`reseed` restarts it (e.g. per episode, for results independent of worker order).

    Args:
        seed: seed of the ``numpy.random.Generator``.
        scale: half-width of the uniform range of the six pose deltas, in (0, 1].
        gripper: the constant gripper command in [−1, 1] (−1 open, +1 close), or ``None`` to
            draw −1 or +1 with equal probability at every step.

    Example:
        >>> a, b = RandomPolicy(seed=3, scale=0.5), RandomPolicy(seed=3, scale=0.5)
        >>> bool(np.array_equal(a.act({}, {}), b.act({}, {})))
        True
        >>> float(a.act({}, {})[6])
        -1.0
    """

    def __init__(self, seed: int = 0, scale: float = 1.0, gripper: float | None = GRIPPER_OPEN) -> None:
        self.scale = float_in("scale", scale, 0.0, 1.0, low_open=True)
        self.gripper = None if gripper is None else float_in("gripper", gripper, -1.0, 1.0)
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """Restart the generator from ``seed``."""
        self.seed = count("seed", seed, minimum=0)
        self.np_random = np.random.default_rng(self.seed)

    def needs_images(self) -> bool:
        return False

    def act(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        action = np.empty(7)
        action[:6] = self.np_random.uniform(-self.scale, self.scale, size=6)
        action[6] = self.np_random.choice((-1.0, 1.0)) if self.gripper is None else self.gripper
        return action
