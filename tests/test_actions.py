"""The OSC_POSE action boundary: clipped like robosuite's controller, malformed input refused."""

from __future__ import annotations

import numpy as np
import pytest

from aegis_gym.envs.actions import check_pose_action, clip_pose_action


def test_in_range_actions_pass_unchanged_as_a_copy():
    action = np.array([1.0, -1.0, 0.5, 0.0, 0.25, -0.75, -1.0])
    clipped = clip_pose_action(action)
    np.testing.assert_array_equal(clipped.action, action)
    assert clipped.overshoot == 0.0 and clipped.action.dtype == np.float64
    assert clipped.action is not action


def test_out_of_range_entries_are_clipped_and_the_largest_excess_reported():
    clipped = clip_pose_action(np.array([1.03, 0.2, -2.5, 0.0, 0.0, 1.2, 3.0], dtype=np.float32))
    assert clipped.action.tolist() == [1.0, pytest.approx(0.2), -1.0, 0.0, 0.0, 1.0, 1.0]
    assert clipped.overshoot == pytest.approx(2.0)
    assert check_pose_action([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -7.0]).tolist() == [0.0] * 6 + [-1.0]


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros(6), r"action must have shape \(7,\), got \(6,\)"),
        (np.zeros((1, 7)), r"action must have shape \(7,\), got \(1, 7\)"),
        ([0, 0, 0, np.nan, 0, 0, 0], "action must be finite"),
        ([0, 0, 0, 0, 0, np.inf, 0], "action must be finite"),
        (["a"] * 7, "action must be a numeric array of shape"),
    ],
)
def test_malformed_actions_raise(action, message):
    with pytest.raises(ValueError, match=message):
        clip_pose_action(action)
