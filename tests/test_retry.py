"""RetryBudget: the one retry policy of every network client (policy servers, the VLM endpoint)."""

from __future__ import annotations

import time

import pytest

from aegis_gym import retry
from aegis_gym.errors import ConfigError
from aegis_gym.retry import RetryBudget


def test_failed_requests_back_off_exponentially_up_to_the_cap_and_the_count(monkeypatch):
    sleeps: list[float] = []
    monkeypatch.setattr(retry.time, "sleep", sleeps.append)
    budget = RetryBudget(deadline_s=10.0, max_retries=3, initial_delay_s=0.1, max_delay_s=0.3)
    assert [budget.wait_after_failure() for _ in range(4)] == [True, True, True, False]
    assert sleeps == pytest.approx([0.1, 0.2, 0.3])


def test_unreachable_server_is_retried_until_the_deadline_and_sleeps_are_cut_short():
    budget = RetryBudget(deadline_s=0.2, max_retries=0, initial_delay_s=0.05, max_delay_s=1.0)
    start = time.monotonic()
    waits = 0
    while budget.wait_after_unreachable():
        waits += 1
    elapsed = time.monotonic() - start
    assert 0.2 <= elapsed < 0.35  # 0.05 + 0.1, then the third sleep is cut at the deadline
    assert waits == 3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"deadline_s": 1.0, "max_retries": -1}, "max_retries must be an integer >= 0; got -1"),
        ({"deadline_s": 1.0, "max_retries": True}, "max_retries must be an integer >= 0; got True"),
        ({"deadline_s": float("inf"), "max_retries": 1}, "deadline_s must be a finite number >= 0; got inf"),
        ({"deadline_s": -1.0, "max_retries": 1}, "deadline_s must be a finite number >= 0; got -1.0"),
    ],
)
def test_bad_budgets_are_config_errors(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        RetryBudget(**kwargs)
