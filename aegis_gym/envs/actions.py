"""The 7-D OSC_POSE action check shared by every aegis_gym env."""

from __future__ import annotations

import numpy as np

ACTION_TOLERANCE = 1e-6  # float32 round-off of a value at the bound is accepted


def check_pose_action(action) -> np.ndarray:
    """Validate a (7,) action in [-1, 1] and return it as float64.

    Raises:
        ValueError: not numeric, wrong shape, non-finite, or outside [-1, 1] (nothing is clipped
            beyond ``ACTION_TOLERANCE``).
    """
    try:
        action = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"action must be a numeric array of shape (7,), got {action!r}") from exc
    if action.shape != (7,):
        raise ValueError(f"action must have shape (7,), got {action.shape}")
    if not np.all(np.isfinite(action)):
        raise ValueError(f"action must be finite, got {action}")
    if np.any(np.abs(action) > 1.0 + ACTION_TOLERANCE):
        raise ValueError(f"action must lie in [-1, 1] (the action space; nothing is clipped), got {action}")
    return np.clip(action, -1.0, 1.0)
