"""The 7-D OSC_POSE action boundary shared by every aegis_gym env, the pipeline and the CBF wrapper.

robosuite does not refuse an action outside the action space: its controller clips the six pose
inputs to ``[input_min, input_max] = [-1, 1]`` (``Controller.scale_action``) and the Panda gripper
reads only the sign of its input. VLA policies rely on it (openpi's and OpenVLA-OFT's LIBERO
evaluations step robosuite with the raw, unclipped network outputs). aegis_gym clips the same way,
in this one function, so an overshooting policy is measured as its reference harness measures it.
Malformed input (not numeric, a wrong shape, NaN or ±inf) is a bug, not a saturated command, and
raises ``ValueError``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

ACTION_SHAPE = (7,)
ACTION_LOW, ACTION_HIGH = -1.0, 1.0


class ClippedAction(NamedTuple):
    """An action clipped to the action space and how far it lay outside it."""

    action: np.ndarray
    """(7,) float64 in [-1, 1]: what robosuite's controller would execute."""
    overshoot: float
    """``max(0, max_i |a_i| - 1)``: 0.0 when nothing was clipped."""


def clip_pose_action(action) -> ClippedAction:
    """Validate a (7,) OSC_POSE action and clip it to [-1, 1] like robosuite's controller.

    Args:
        action: 3 translation, 3 rotation deltas and the gripper command; any numeric sequence.

    Returns:
        The clipped float64 action and its overshoot (largest excess over the bound, ≥ 0).

    Raises:
        ValueError: not numeric, a shape other than (7,), or a non-finite entry.

    Example:
        >>> clipped = clip_pose_action([1.03, 0, 0, 0, 0, -1.5, 1.0])
        >>> clipped.action.tolist(), round(clipped.overshoot, 6)
        ([1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0], 0.5)
        >>> clip_pose_action([0.0] * 6 + [-1.0]).overshoot
        0.0
    """
    try:
        array = np.array(action, dtype=np.float64)  # a copy: the caller's array is never returned
    except (TypeError, ValueError) as exc:
        raise ValueError(f"action must be a numeric array of shape (7,), got {action!r}") from exc
    if array.shape != ACTION_SHAPE:
        raise ValueError(f"action must have shape (7,), got {array.shape}")
    values = array.tolist()  # seven plain floats: cheaper than numpy's reductions on the per-step path
    if not math.isfinite(sum(values)) and not np.all(np.isfinite(array)):  # the sum can overflow: then look closer
        raise ValueError(f"action must be finite, got {values}")
    overshoot = max(map(abs, values)) - ACTION_HIGH
    if overshoot <= 0.0:
        return ClippedAction(array, 0.0)
    return ClippedAction(np.clip(array, ACTION_LOW, ACTION_HIGH), overshoot)


def check_pose_action(action) -> np.ndarray:
    """The action an env executes: :func:`clip_pose_action`'s clipped array (errors as there).

    Example:
        >>> check_pose_action(np.full(7, 2.0)).tolist()
        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    """
    return clip_pose_action(action).action
