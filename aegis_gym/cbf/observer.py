"""Tracking observer: the end effector's measured motion that the last command does not explain.

The filter's model reads the commanded action as the end-effector twist ξ (1 unit = 1 m/s, and
``rotation_rate`` rad/s; :mod:`aegis_gym.cbf.filter`). The real end effector follows OSC_POSE
with a lag and, in steady state, at about a quarter of that twist (measured in SafeLIBERO: 0.25 m/s
and 2.3 rad/s per unit; the model is conservative by that factor). It can also move where the
command does not point for many steps: a large rotation command saturates the arm's torques and
drags the translation along, or a contact pushes the hand. Then the model predicts the barrier
rising while it falls, and h goes negative although every row held (measured: −1.6 cm on a
goal-suite episode whose end effector moved +0.2 m/s along y for ten steps of −0.6 commands).

:class:`TrackingObserver` estimates that unexplained part, in the model's units, from the last
control step:

    ŵ = ξ̄_measured / γ − ξ_model(u_prev),

with ξ̄_measured the end effector's mean twist over the last step (finite differences of its
pose), γ = ``tracking_ratio`` (the share of the model's twist the end effector reaches in steady
state) and ξ_model(u) = [u₀₋₂, rotation_rate·u₃₋₅] the model twist of the action applied then.
When the end effector tracks its commands ŵ ≈ 0; otherwise the filter adds it as the drift d of
the bodies that ride on the end effector (the gripper and the carried object: ḣ = g·(ξ + ŵ)), so
the next rows see the motion the robot is really making. It is a one-step disturbance estimate:
the QP still certifies every row with it, only the model is corrected.

Example:
    >>> observer = TrackingObserver(dt=0.05, rotation_rate=10.0, tracking_ratio=0.25)
    >>> quat = np.array([0.0, 0.0, 0.0, 1.0])
    >>> observer.estimate(np.zeros(3), quat) is None  # no previous step yet
    True
    >>> observer.applied(np.array([-1.0, 0, 0, 0, 0, 0, 1.0]))  # commanded −x at full speed ...
    >>> w = observer.estimate(np.array([0.0, 0.0125, 0.0]), quat)  # ... it moved +y at 0.25 m/s
    >>> np.round(w, 6).tolist()  # model units: +1 along y, and the −x it did not make
    [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
"""

from __future__ import annotations

import numba
import numpy as np

from aegis_gym.checks import finite_array, positive_float
from aegis_gym.geometry.products import matmul3
from aegis_gym.geometry.rotations import (
    matrix_entries_to_quat,
    quat_entries_to_axis_angle,
    quat_into_matrix,
    quat_to_matrix,
)

__all__ = ["TRACKING_RATIO", "TrackingObserver"]

TRACKING_RATIO = 0.25
"""γ: the end effector's steady-state twist per action unit over the model's (0.25 m/s per 1 m/s; 2.3 per 10 rad/s)."""


class TrackingObserver:
    """Per-episode estimate of the end effector's twist that the applied commands do not explain.

    Args:
        dt: control period (s, > 0).
        rotation_rate: the model's rad/s per rotation action unit (the filter's, > 0).
        tracking_ratio: γ in the module docstring (> 0).

    Call :meth:`reset` at the start of an episode, :meth:`estimate` with the end-effector pose
    before each filter step and :meth:`applied` with the action that step sent to the robot.
    """

    def __init__(self, dt: float, rotation_rate: float, tracking_ratio: float = TRACKING_RATIO) -> None:
        self.dt = positive_float("dt", dt)
        self.rotation_rate = positive_float("rotation_rate", rotation_rate)
        self.tracking_ratio = positive_float("tracking_ratio", tracking_ratio)
        self._pose: tuple[np.ndarray, np.ndarray] | None = None
        self._action: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous pose and action (start of an episode)."""
        self._pose = self._action = None

    def estimate(self, position: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray | None:
        """ŵ (6,) in the model's units (m/s, rad/s) from the last step, or ``None`` before the first one.

        Args:
            position: (3,) end-effector position now, world frame.
            quat_xyzw: (4,) its orientation now.
        """
        position = finite_array("position", position, (3,))
        quat = finite_array("quat_xyzw", quat_xyzw, (4,))
        previous, action = self._pose, self._action
        known = previous is not None and action is not None
        rotation, unexplained, nonzero = _unexplained_twist(
            position, quat, *(previous if known else (position, _NO_ROTATION)), action if known else _NO_MOTION, known,
            self.dt, self.rotation_rate, self.tracking_ratio)
        if not nonzero:
            quat_to_matrix(quat)  # raises its error for a zero quaternion
        self._pose, self._action = (position, rotation), None
        return unexplained if known else None

    def applied(self, action: np.ndarray) -> None:
        """Record the action sent to the robot this step (its first six entries: the motion)."""
        self._action = finite_array("action", action, (7,))[:6].copy()


_NO_ROTATION = np.eye(3)
_NO_MOTION = np.zeros(6)


@numba.njit(cache=True)
def _unexplained_twist(position, quat, previous_position, previous_rotation, action, known, dt, rotation_rate,
                       tracking_ratio):
    """The rotation matrix of ``quat`` and, when the previous pose and action are ``known``, ŵ (zeros otherwise), in
    one compiled call: the operations of ``quat_to_matrix``, ``matrix_to_quat`` and ``quat_to_axis_angle`` on the
    mean twist of the step; False instead of the rotation's validity for a quaternion quat_to_matrix refuses."""
    rotation, unexplained = np.empty((3, 3)), np.zeros(6)
    if not quat_into_matrix(quat, rotation):
        return rotation, unexplained, False
    if known:
        relative = np.empty((3, 3))
        matmul3(rotation, previous_rotation.T, relative)
        qx, qy, qz, qw = matrix_entries_to_quat(relative)
        angular = quat_entries_to_axis_angle(qx, qy, qz, qw)
        for axis in range(3):
            unexplained[axis] = (position[axis] - previous_position[axis]) / dt / tracking_ratio - action[axis]
            unexplained[3 + axis] = angular[axis] / dt / tracking_ratio - rotation_rate * action[3 + axis]
    return rotation, unexplained, True
