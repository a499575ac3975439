"""What the websocket and HTTP policy clients share: settings checks and retry budgets."""

from __future__ import annotations

import abc
import time

from aegis_gym.policies.base import ChunkedPolicy


class RetryBudget:
    """How long a failing call may keep being retried, and how long to sleep in between.

    Two budgets, because the two failures mean different things: a server that refuses or cannot
    be reached is probably starting (or being tunnelled), so it is retried until ``deadline_s``
    seconds after the budget was created; a request that timed out or whose connection dropped
    is resent at most ``max_retries`` times. The sleep before retry ``k`` is
    ``min(initial_delay_s · 2ᵏ, max_delay_s)``, cut short at the deadline.

    Args:
        deadline_s: seconds, from creation, during which unreachable-server failures are retried.
        max_retries: how many failed requests may be resent.
        initial_delay_s: first sleep.
        max_delay_s: longest sleep.

    Example:
        >>> budget = RetryBudget(deadline_s=0.0, max_retries=1, initial_delay_s=0.0)
        >>> budget.wait_after_unreachable()
        False
        >>> budget.wait_after_failure(), budget.wait_after_failure()
        (True, False)
    """

    def __init__(
        self, deadline_s: float, max_retries: int, initial_delay_s: float = 0.05, max_delay_s: float = 2.0
    ) -> None:
        if deadline_s < 0:
            raise ValueError(f"deadline_s must be >= 0, got {deadline_s!r}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries!r}")
        self._deadline = time.monotonic() + deadline_s
        self._retries_left = int(max_retries)
        self._delay_s = float(initial_delay_s)
        self._max_delay_s = float(max_delay_s)

    def _sleep(self, limit_s: float) -> None:
        time.sleep(max(0.0, min(self._delay_s, limit_s)))
        self._delay_s = min(2.0 * self._delay_s, self._max_delay_s)

    def wait_after_unreachable(self) -> bool:
        """Sleep before the next connection attempt; False once the deadline has passed."""
        remaining = self._deadline - time.monotonic()
        if remaining <= 0:
            return False
        self._sleep(remaining)
        return True

    def wait_after_failure(self) -> bool:
        """Sleep before resending a failed request; False once ``max_retries`` are used up."""
        if self._retries_left <= 0:
            return False
        self._retries_left -= 1
        self._sleep(self._max_delay_s)
        return True


class RemoteChunkedPolicy(ChunkedPolicy):
    """A chunked policy whose chunks come from a server: the settings every client has.

    Args:
        host: server host name or URL (the subclass forms its URL).
        replan_steps: actions executed from each chunk before the next query.
        resize: side of the square images sent.
        timeout_s: seconds to wait for each reply.
        connect_deadline_s: seconds to keep retrying while the server cannot be reached.
        max_retries: how many times a failed request is resent.
    """

    def __init__(
        self, host: str, replan_steps: int, resize: int, timeout_s: float, connect_deadline_s: float, max_retries: int
    ) -> None:
        super().__init__(replan_steps)
        if not isinstance(host, str) or not host:
            raise ValueError(f"host must be a non-empty host name or URL, got {host!r}")
        if resize < 1:
            raise ValueError(f"resize must be >= 1, got {resize!r}")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        if connect_deadline_s < 0:
            raise ValueError(f"connect_deadline_s must be >= 0, got {connect_deadline_s!r}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries!r}")
        self.resize = int(resize)
        self.timeout_s = float(timeout_s)
        self.connect_deadline_s = float(connect_deadline_s)
        self.max_retries = int(max_retries)

    @abc.abstractmethod
    def check_connection(self) -> object:
        """Block until the server answers (or raise ``PolicyServerUnreachable``); call it at start-up."""
