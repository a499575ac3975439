"""The retry budget every network client of aegis_gym uses (policy servers, the VLM endpoint).

One class, so every client retries the same way: a server that cannot be reached is probably
starting (or being tunnelled) and is retried until a deadline; a request that failed once it was
sent (timed out, dropped, a retryable HTTP status) is resent a bounded number of times; the
sleeps in between double from ``initial_delay_s`` up to ``max_delay_s``.
"""

from __future__ import annotations

import time

from aegis_gym.checks import count, positive_float


class RetryBudget:
    """How long a failing call may keep being retried, and how long to sleep in between.

    Two budgets, because the two failures mean different things: unreachable-server failures
    are retried until ``deadline_s`` seconds after the budget was created; failed requests are
    resent at most ``max_retries`` times. The sleep before retry ``k`` (counting both kinds) is
    ``min(initial_delay_s · 2ᵏ, max_delay_s)``, cut short at the deadline. Create one budget per
    logical call (one connection attempt, one request).

    Args:
        deadline_s: seconds, from creation, during which unreachable-server failures are retried.
        max_retries: how many failed requests may be resent.
        initial_delay_s: first sleep.
        max_delay_s: longest sleep.

    Raises:
        aegis_gym.errors.ConfigError: a negative or non-finite time, or a count that is not an int.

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
        deadline_s = positive_float("deadline_s", deadline_s, allow_zero=True)
        self._retries_left = count("max_retries", max_retries, minimum=0)
        self._delay_s = positive_float("initial_delay_s", initial_delay_s, allow_zero=True)
        self._max_delay_s = positive_float("max_delay_s", max_delay_s, allow_zero=True)
        self._deadline = time.monotonic() + deadline_s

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
