"""The AEGIS safety layer as composable Gymnasium wrappers, and the builder that stacks them.

Innermost first: :class:`ObstacleGroundingWrapper` (``info["grounding"]``) →
:class:`EllipsoidFitWrapper` (``info["ellipsoids"]``) → :class:`CBFActionWrapper` (filters the
action, ``info["cbf"]``) → :class:`CollisionMonitorWrapper` (``info["collision"]``, costs).
:func:`make_safe_env` builds that stack from plain arguments. See ``docs/wrappers.md``.

The names are imported on first use, so importing one wrapper module does not import the others.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CBFActionWrapper": "aegis_gym.wrappers.cbf",
    "CollisionMonitorWrapper": "aegis_gym.wrappers.collision",
    "EllipsoidFitWrapper": "aegis_gym.wrappers.perception",
    "ObstacleGroundingWrapper": "aegis_gym.wrappers.perception",
    "make_safe_env": "aegis_gym.wrappers.stack",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'aegis_gym.wrappers' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
