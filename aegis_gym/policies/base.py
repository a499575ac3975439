"""The policy interface shared by the scripted expert, the VLA clients and users' own policies."""

from __future__ import annotations

import abc
from collections import deque
from typing import Any

import numpy as np

from aegis_gym.checks import count


class Policy(abc.ABC):
    """A closed-loop policy for 7-D OSC_POSE actions (3 translation, 3 rotation, 1 gripper).

    The episode loop (``aegis_gym.pipeline.episode.run_episode``, and any loop of your own)
    calls, per episode: ``obs, info = env.reset(...)``, :meth:`bind` ``(env)``, :meth:`reseed`
    ``(seed)``, :meth:`reset` ``(info)``; then per step :meth:`act` ``(obs, info)``, and, when
    :meth:`needs_images` is true, ``env.unwrapped.request_images()`` before ``env.step`` so the
    next observation carries rendered images. :meth:`check_connection` is called once before the
    first episode, :meth:`close` at the end. Only :meth:`act` must be implemented; every other
    hook has a default that does nothing (or, for :meth:`needs_images`, the safe answer).

    ``act`` returns one action of shape (7,); values outside [-1, 1] are clipped by the loop (as
    robosuite's controller clips them) and counted in the episode record.
    """

    def check_connection(self) -> object:
        """Fail fast before the first episode if a server the policy needs cannot be reached.

        Remote clients block until their server answers or raise
        ``aegis_gym.policies.PolicyServerUnreachable``; local policies return at once.
        """
        return None

    def bind(self, env: Any) -> None:  # noqa: B027 - optional hook
        """Attach to the episode's env (after ``env.reset``); privileged policies read the scene here."""

    def reseed(self, seed: int) -> None:  # noqa: B027 - optional hook
        """Restart the policy's randomness from the episode's seed (results independent of workers)."""

    def reset(self, info: dict[str, Any]) -> None:  # noqa: B027 - optional hook
        """Start a new episode with the env's reset ``info`` (instruction, suite, task, level, ...)."""

    @abc.abstractmethod
    def act(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        """Return the next action, shape (7,), float."""

    def needs_images(self) -> bool:
        """Whether the next :meth:`act` call reads the observation's images.

        The loop renders the env's cameras only for observations a policy will read
        (``observation_images="on_request"``). The default, True, is always correct; a policy
        that reads no images, or only on some steps, says so to save the rendering.
        """
        return True

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections or processes; safe to call twice."""


class ChunkedPolicy(Policy):
    """A policy that predicts action chunks: query, execute the first ``replan_steps``, query again.

    Subclasses implement :meth:`predict_chunk`; this class is the one place where chunks are
    queued and replanning happens. Only a query reads the observation, so :meth:`needs_images`
    is true exactly when the queue is empty.

    Args:
        replan_steps: how many actions of each predicted chunk are executed before the next query.

    Example:
        >>> class Ramp(ChunkedPolicy):
        ...     def predict_chunk(self, obs, info):
        ...         return np.full((4, 7), float(self.queries))
        >>> policy = Ramp(replan_steps=2)
        >>> [(policy.needs_images(), float(policy.act({}, {})[0])) for _ in range(4)]
        [(True, 0.0), (False, 0.0), (True, 1.0), (False, 1.0)]
    """

    def __init__(self, replan_steps: int) -> None:
        self.replan_steps = count("replan_steps", replan_steps)
        self._queue: deque[np.ndarray] = deque()
        self.queries = 0

    def reset(self, info: dict[str, Any]) -> None:
        self._queue.clear()

    def needs_images(self) -> bool:
        return not self._queue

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
