"""The root of aegis_gym's own exceptions: catch :class:`AegisGymError` to catch any of them.

Each layer derives its errors from these, keeping the matching built-in class as a second base
so code that catches ``ValueError`` or ``OSError`` keeps working:

- :class:`ConfigError` (also a ``ValueError``): a bad argument or configuration value; the
  message names it and says what is valid. Raised before anything runs (fail fast).
- ``aegis_gym.policies.errors.PolicyServerError`` (``RuntimeError``) and its subclasses: a
  policy server that cannot be reached, times out or reports an error.
- ``aegis_gym.envs.datapack.DataPackError`` (``FileNotFoundError``): the SafeLIBERO data pack
  is missing or incomplete.
- :class:`StackError` (also a ``RuntimeError``): a wrapper stack missing the layer a wrapper reads
  (the message names the wrapper to add and where).
- the pipeline's ``ResumeConflictError`` (a ``ConfigError``: the run directory holds another
  config; :mod:`aegis_gym.pipeline.resume`) and ``WorkerCrashError`` (``RuntimeError``: worker
  processes keep dying; :mod:`aegis_gym.pipeline.workers`).

Failures *inside* an episode (an infeasible QP, an empty point cloud, a VLM timeout) are not
exceptions but data in ``info`` (see docs/info_contract.md).

Example:
    >>> from aegis_gym.policies import PolicyServerUnreachable
    >>> issubclass(PolicyServerUnreachable, AegisGymError), issubclass(ConfigError, ValueError)
    (True, True)
"""

from __future__ import annotations


class AegisGymError(Exception):
    """Base class of every exception aegis_gym raises on purpose."""


class ConfigError(AegisGymError, ValueError):
    """A bad argument or configuration value: the message names it and what would be valid."""


class StackError(AegisGymError, RuntimeError):
    """A safety-layer wrapper whose producer is missing from the stack (or sits outside it)."""
