"""What the websocket and HTTP policy clients share: their settings and their checks."""

from __future__ import annotations

import abc

from aegis_gym.checks import count, positive_float
from aegis_gym.errors import ConfigError
from aegis_gym.policies.base import ChunkedPolicy


class RemoteChunkedPolicy(ChunkedPolicy):
    """A chunked policy whose chunks come from a server: the settings every client has.

    Retries follow :class:`aegis_gym.retry.RetryBudget` (one budget per connection attempt
    and per request).

    Args:
        host: server host name or URL (the subclass forms its URL).
        replan_steps: actions executed from each chunk before the next query.
        resize: side of the square images sent.
        timeout_s: seconds to wait for each reply.
        connect_deadline_s: seconds to keep retrying while the server cannot be reached.
        max_retries: how many times a failed request is resent.

    Raises:
        aegis_gym.errors.ConfigError: an empty host, a non-positive size or timeout, a negative
            deadline or retry count.
    """

    def __init__(
        self, host: str, replan_steps: int, resize: int, timeout_s: float, connect_deadline_s: float, max_retries: int
    ) -> None:
        super().__init__(replan_steps)
        if not isinstance(host, str) or not host:
            raise ConfigError(f"host must be a non-empty host name or URL, got {host!r}")
        self.resize = count("resize", resize)
        self.timeout_s = positive_float("timeout_s", timeout_s)
        self.connect_deadline_s = positive_float("connect_deadline_s", connect_deadline_s, allow_zero=True)
        self.max_retries = count("max_retries", max_retries, minimum=0)

    @abc.abstractmethod
    def check_connection(self) -> object:
        """Block until the server answers (or raise ``PolicyServerUnreachable``); call it at start-up."""
