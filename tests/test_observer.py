"""The tracking observer: zero while the end effector follows the model at the tracking ratio, the
unexplained twist otherwise, nothing before a first step, clear errors for bad input."""

from __future__ import annotations

import numpy as np
import pytest

from aegis_gym.cbf.observer import TrackingObserver
from aegis_gym.geometry import axis_angle_to_matrix, matrix_to_quat


def test_an_end_effector_that_tracks_at_the_ratio_has_no_disturbance():
    rng = np.random.default_rng(3)
    observer = TrackingObserver(dt=0.05, rotation_rate=10.0, tracking_ratio=0.25)
    position, rotation = np.array([0.1, -0.2, 1.0]), axis_angle_to_matrix(rng.normal(size=3))
    assert observer.estimate(position, matrix_to_quat(rotation)) is None
    for _ in range(5):
        action = np.concatenate([rng.uniform(-1.0, 1.0, 6), [1.0]])
        observer.applied(action)
        position = position + 0.05 * 0.25 * action[:3]  # 0.25 of 1 m/s per unit
        rotation = axis_angle_to_matrix(0.05 * 0.25 * 10.0 * action[3:6]) @ rotation  # 0.25 of 10 rad/s per unit
        assert np.allclose(observer.estimate(position, matrix_to_quat(rotation)), 0.0, atol=1e-9)


def test_motion_against_the_command_is_reported_in_model_units():
    observer = TrackingObserver(dt=0.05, rotation_rate=10.0, tracking_ratio=0.25)
    quat = matrix_to_quat(np.eye(3))
    observer.estimate(np.zeros(3), quat)
    observer.applied(np.array([0.0, -0.6, 0.0, 0.0, 0.0, 0.0, -1.0]))
    # it moved +y at 0.2 m/s and turned about z at 1 rad/s with no rotation commanded
    turned = matrix_to_quat(axis_angle_to_matrix([0.0, 0.0, 0.05]))
    w = observer.estimate(np.array([0.0, 0.01, 0.0]), turned)
    assert np.allclose(w, [0.0, 0.2 / 0.25 + 0.6, 0.0, 0.0, 0.0, 1.0 / 0.25])


def test_no_estimate_without_a_recorded_action_or_after_reset():
    observer = TrackingObserver(dt=0.05, rotation_rate=10.0)
    quat = np.array([0.0, 0.0, 0.0, 1.0])
    observer.estimate(np.zeros(3), quat)
    assert observer.estimate(np.zeros(3), quat) is None  # no action was applied in between
    observer.applied(np.zeros(7))
    observer.reset()
    assert observer.estimate(np.zeros(3), quat) is None


@pytest.mark.parametrize("position, quat, match", [
    (np.array([0.0, np.nan, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]), "position"),
    (np.zeros(2), np.array([0.0, 0.0, 0.0, 1.0]), "position"),
    (np.zeros(3), np.zeros(3), "quat_xyzw"),
])
def test_bad_poses_are_rejected_with_their_name(position, quat, match):
    with pytest.raises(ValueError, match=match):
        TrackingObserver(dt=0.05, rotation_rate=10.0).estimate(position, quat)


def test_bad_settings_are_rejected():
    with pytest.raises(ValueError, match="tracking_ratio"):
        TrackingObserver(dt=0.05, rotation_rate=10.0, tracking_ratio=0.0)
    with pytest.raises(ValueError, match="action"):
        TrackingObserver(dt=0.05, rotation_rate=10.0).applied(np.zeros(6))
