"""The policy interface shared by the scripted expert, the VLA clients and test policies."""

from __future__ import annotations

import abc
from collections import deque
from typing import Any

import numpy as np


class Policy(abc.ABC):
    """A closed-loop policy for 7-D OSC_POSE actions (3 translation, 3 rotation, 1 gripper).

    ``reset(info)`` is called once per episode with the env's reset ``info`` (instruction, suite,
    task, level, episode, ...); ``act(obs, info)`` returns one action of shape (7,) in [-1, 1].
    ``close()`` releases connections or processes; it is safe to call twice.
    """

    def reset(self, info: dict[str, Any]) -> None:  # noqa: B027 - optional hook
        """Start a new episode."""

    @abc.abstractmethod
    def act(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        """Return the next action, shape (7,), float."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources."""


class ChunkedPolicy(Policy):
    """A policy that predicts action chunks: query, execute the first ``replan_steps``, query again.

    Subclasses implement :meth:`predict_chunk`; this class is the one place where chunks are
    queued and replanning happens.

    Args:
        replan_steps: how many actions of each predicted chunk are executed before the next query.
    """

    def __init__(self, replan_steps: int) -> None:
        if int(replan_steps) < 1:
            raise ValueError(f"replan_steps must be >= 1, got {replan_steps!r}")
        self.replan_steps = int(replan_steps)
        self._queue: deque[np.ndarray] = deque()
        self.queries = 0

    def reset(self, info: dict[str, Any]) -> None:
        self._queue.clear()

    @abc.abstractmethod
    def predict_chunk(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        """Return an (H, 7) chunk of actions for the current observation."""

    def act(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        if not self._queue:
            chunk = np.asarray(self.predict_chunk(obs, info), dtype=np.float64)
            if chunk.ndim != 2 or chunk.shape[1] != 7 or chunk.shape[0] < 1:
                raise ValueError(f"{type(self).__name__} returned a chunk of shape {chunk.shape}; expected (H, 7)")
            self.queries += 1
            self._queue.extend(chunk[: self.replan_steps])
        return self._queue.popleft()
