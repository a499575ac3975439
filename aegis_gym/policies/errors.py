"""Errors raised by the policy-server clients.

One hierarchy under :class:`aegis_gym.errors.AegisGymError`, so a runner can catch
:class:`PolicyServerError` once, record the failure in the episode's record and move on, while
configuration mistakes stay :class:`aegis_gym.errors.ConfigError` (a ``ValueError``).
"""

from __future__ import annotations

from aegis_gym.errors import AegisGymError


class PolicyServerError(AegisGymError, RuntimeError):
    """A policy server failed or answered with an error (its own text is in the message)."""


class PolicyServerUnreachable(PolicyServerError):
    """No connection to the policy server could be opened before the connect deadline."""


class PolicyServerTimeout(PolicyServerError):
    """The policy server accepted the request but sent no reply within ``timeout_s``."""
