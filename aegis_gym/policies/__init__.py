"""Policies: baselines, the scripted expert and clients of remote VLA servers, behind one registry.

Policy modules are imported only when a policy is made, so ``import aegis_gym.policies`` pulls
in neither websockets nor requests nor the simulator.

Example:
    >>> make_policy("zero").act({}, {}).tolist()
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
"""

from __future__ import annotations

import importlib
from typing import Any

from aegis_gym.errors import ConfigError
from aegis_gym.policies.base import ChunkedPolicy, Policy
from aegis_gym.policies.errors import PolicyServerError, PolicyServerTimeout, PolicyServerUnreachable

_REGISTRY: dict[str, str] = {
    "zero": "aegis_gym.policies.simple:ZeroPolicy",
    "random": "aegis_gym.policies.simple:RandomPolicy",
    "scripted": "aegis_gym.policies.scripted:ScriptedExpert",
    "pi05": "aegis_gym.policies.pi05:Pi05Policy",
    "openvla_oft": "aegis_gym.policies.openvla_oft:OpenVLAOFTPolicy",
}


def register_policy(name: str, target: str) -> None:
    """Register ``target`` (``"package.module:ClassName"``) under ``name``.

    Raises:
        aegis_gym.errors.ConfigError: if ``name`` is taken or ``target`` is not ``"module:attribute"``.
    """
    if name in _REGISTRY:
        raise ConfigError(f"policy {name!r} is already registered as {_REGISTRY[name]!r}")
    module, _, attribute = target.partition(":")
    if not module or not attribute:
        raise ConfigError(f"target must look like 'package.module:ClassName', got {target!r}")
    _REGISTRY[name] = target


def policy_names() -> list[str]:
    """Names accepted by :func:`make_policy`, sorted."""
    return sorted(_REGISTRY)


def policy_class(name: str) -> type[Policy]:
    """Import and return the class registered under ``name``.

    Raises:
        aegis_gym.errors.ConfigError: if ``name`` is not registered (the message lists the valid names).
    """
    if name not in _REGISTRY:
        raise ConfigError(f"unknown policy {name!r}; valid names: {', '.join(policy_names())}")
    module, _, attribute = _REGISTRY[name].partition(":")
    return getattr(importlib.import_module(module), attribute)


def make_policy(name: str, **kwargs: Any) -> Policy:
    """Build the policy registered under ``name`` with constructor arguments ``kwargs``.

    Example:
        >>> make_policy("random", seed=1, scale=0.1).scale
        0.1
    """
    return policy_class(name)(**kwargs)


__all__ = [
    "ChunkedPolicy",
    "Policy",
    "PolicyServerError",
    "PolicyServerTimeout",
    "PolicyServerUnreachable",
    "make_policy",
    "policy_class",
    "policy_names",
    "register_policy",
]
