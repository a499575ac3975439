"""StallEscape: when it engages, what it does to the reference, when it lets go; and that it never breaks the filter."""

from __future__ import annotations

import numpy as np
import pytest

from aegis_gym.cbf import EllipsoidCBF
from aegis_gym.cbf.escape import StallEscape
from aegis_gym.geometry import Ellipsoid

PUSH = np.array([1.0, 0.0, -0.4, 0.0, 0.0, 0.0, -1.0])
CANCELLED = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


def test_it_engages_only_after_a_full_window_of_blocked_steps():
    escape = StallEscape(window=3)
    for _ in range(2):
        escape.update(PUSH, CANCELLED, intervened=True)
    assert not escape.active
    escape.update(PUSH, PUSH, intervened=False)  # one free step restarts the count
    for _ in range(2):
        escape.update(PUSH, CANCELLED, intervened=True)
    assert not escape.active
    escape.update(PUSH, CANCELLED, intervened=True)
    assert escape.active and escape.count == 1


@pytest.mark.parametrize(
    ("safe", "intervened", "nominal"),
    [
        (PUSH, True, PUSH),  # the filter intervened but left the motion: not blocked
        (CANCELLED, False, PUSH),  # no intervention (the policy itself slowed down)
        (CANCELLED, True, 0.05 * PUSH),  # the policy barely moves: nothing to unblock
        (CANCELLED, True, np.array([0.1, 0.0, -0.9, 0.0, 0.0, 0.0, -1.0])),  # a blocked descent: climbing won't help
    ],
)
def test_what_is_not_a_stall(safe, intervened, nominal):
    escape = StallEscape(window=2)
    for _ in range(5):
        escape.update(nominal, safe, intervened=intervened)
    assert not escape.active


def test_the_reference_climbs_at_the_escape_speed_and_keeps_the_rest():
    escape = StallEscape(window=1, speed=0.6)
    assert escape.reference(PUSH) is PUSH  # inactive: the nominal itself
    escape.update(PUSH, CANCELLED, intervened=True)
    reference = escape.reference(PUSH)
    np.testing.assert_allclose(reference, [1.0, 0.0, 0.6, 0.0, 0.0, 0.0, -1.0])  # descent replaced by the climb
    climbing = np.array([0.2, 0.3, 0.9, 0.1, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(escape.reference(climbing), climbing)  # already faster than the escape
    sideways = StallEscape(window=1, direction=(0.0, 2.0, 0.0), speed=0.5)
    sideways.update(PUSH, CANCELLED, intervened=True)
    np.testing.assert_allclose(sideways.reference(PUSH)[:3], [1.0, 0.5, -0.4])


def test_it_lets_go_when_the_way_is_clear_or_after_max_steps():
    escape = StallEscape(window=1, release_steps=2, max_steps=4)
    escape.update(PUSH, CANCELLED, intervened=True)
    escape.update(PUSH, PUSH, intervened=False)
    assert escape.active
    escape.update(PUSH, PUSH, intervened=False)
    assert not escape.active
    escape.update(PUSH, CANCELLED, intervened=True)
    for _ in range(3):
        escape.update(PUSH, CANCELLED, intervened=True)
        assert escape.active
    escape.update(PUSH, CANCELLED, intervened=True)  # the 4th escaping step
    assert not escape.active and escape.count == 2
    escape.reset()
    assert (escape.active, escape.count) == (False, 0)


def test_the_sent_action_is_still_certified():
    """Filter the escaping reference: the barrier condition holds whatever the reference is."""
    cbf = EllipsoidCBF(mode="full")
    wall = Ellipsoid.sphere([0.25, 0.0, 1.0], 0.1)
    position, quat = np.array([0.0, 0.0, 0.92]), np.array([1.0, 0.0, 0.0, 0.0])
    escape = StallEscape(window=1)
    escape.update(PUSH, CANCELLED, intervened=True)
    safe, report = cbf.filter(escape.reference(PUSH), position, quat, [wall])
    assert report.feasible and np.all(np.abs(safe[:6]) <= 1.0 + 1e-12)
    assert safe[2] > 0.5  # it climbs while the approach is cut to alpha * h


def test_a_grasp_or_a_release_restarts_the_count():
    """The blocked steps before the gripper command changes sign, and grasp_steps after it, do not add up to a
    stall: a policy that closes (or opens) the gripper means to stay where it is."""
    closing, cancelled_closing = PUSH.copy(), CANCELLED.copy()
    closing[6] = cancelled_closing[6] = 1.0
    escape = StallEscape(window=3, grasp_steps=4)
    escape.reset()
    for _ in range(2):
        escape.update(PUSH, CANCELLED, intervened=True)  # two blocked steps with the gripper open
    for _ in range(4):  # the policy closes: these steps do not count
        escape.update(closing, cancelled_closing, intervened=True)
    assert not escape.active
    for _ in range(2):
        escape.update(closing, cancelled_closing, intervened=True)
    assert not escape.active  # the count started again at the grasp: 2 of 3
    escape.update(closing, cancelled_closing, intervened=True)
    assert escape.active and escape.count == 1
    off = StallEscape(window=3, grasp_steps=0)  # 0: the gripper is not looked at
    for action in (PUSH, closing, PUSH):
        off.update(action, CANCELLED, intervened=True)
    assert off.active


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"window": 0}, "window must be an int >= 1"),
        ({"max_steps": True}, "max_steps must be an int >= 1"),
        ({"speed": 0.0}, "speed must be a finite number > 0"),
        ({"min_across": -0.1}, "min_across must be a finite number >= 0"),
        ({"direction": (0.0, 0.0, 0.0)}, "direction must be non-zero"),
        ({"direction": (0.0, np.nan, 1.0)}, "direction must be finite"),
        ({"grasp_steps": -1}, "grasp_steps must be an int >= 0"),
        ({"grasp_steps": 2.5}, "grasp_steps must be an int >= 0"),
    ],
)
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        StallEscape(**kwargs)
