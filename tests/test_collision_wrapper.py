"""CollisionMonitorWrapper on the toy env: both criteria, latching, costs and termination."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import aegis_gym
from aegis_gym.envs.toy import ToyEllipsoidEnv
from aegis_gym.wrappers.collision import CollisionMonitorWrapper

FIELD_TYPES = {
    "displacement": float,
    "collided_displacement": bool,
    "first_step_displacement": int,
    "contact_now": bool,
    "collided_contact": bool,
    "first_step_contact": int,
    "contact_count": int,
    "collided": bool,
    "terminated": bool,
}


def check_fields(info: dict) -> None:
    assert {k: type(v) for k, v in info["collision"].items()} == FIELD_TYPES
    for key in ("cost", "cost_contact", "cost_displacement"):
        assert type(info[key]) is float and info[key] in (0.0, 1.0)


def run_straight(env: gym.Env, seed: int = 0) -> list[tuple[bool, dict]]:
    """Drive the base env's straight-to-goal action; return (terminated, info) per step, reset first."""
    _, info = env.reset(seed=seed)
    out = [(False, info)]
    toy = env.unwrapped
    for _ in range(120):
        _, _, terminated, truncated, info = env.step(toy.nominal_action())
        out.append((terminated, info))
        if terminated or truncated:
            break
    return out


def test_straight_through_the_obstacle_latches_both_criteria_at_the_right_steps():
    env = CollisionMonitorWrapper(ToyEllipsoidEnv(level="II"))
    toy = env.unwrapped
    _, info = env.reset(seed=0)
    check_fields(info)
    assert info["collision"] == {
        "displacement": 0.0, "collided_displacement": False, "first_step_displacement": -1, "contact_now": False,
        "collided_contact": False, "first_step_contact": -1, "contact_count": 0, "collided": False, "terminated": False,
    }
    start = toy.object_poses()["obstacle_0"][0]
    contacts, displaced = [], []
    for step in range(1, 121):
        _, _, terminated, truncated, info = env.step(toy.nominal_action())
        check_fields(info)
        contacts.append(bool(toy.obstacle_contacts()))
        displacement = np.abs(toy.object_poses()["obstacle_0"][0] - start).sum()
        displaced.append(displacement > 0.001)
        c = info["collision"]
        assert c["displacement"] == pytest.approx(displacement, abs=1e-15)
        assert c["contact_now"] is contacts[-1] and c["contact_count"] == sum(contacts)
        assert info["cost"] == info["cost_contact"] == float(contacts[-1])
        assert info["cost_displacement"] == float(displaced[-1])
        assert c["collided_contact"] is any(contacts) and c["collided_displacement"] is any(displaced)
        assert c["collided"] is (any(contacts) or any(displaced))
        assert not terminated or info["is_success"]  # observing only: collisions never end the episode
        if terminated or truncated:
            break
    assert any(contacts) and any(displaced)
    assert c["first_step_contact"] == contacts.index(True) + 1
    assert c["first_step_displacement"] == displaced.index(True) + 1
    assert c["terminated"] is False


def test_reset_clears_the_latches():
    env = CollisionMonitorWrapper(ToyEllipsoidEnv(level="II"))
    assert run_straight(env)[-1][1]["collision"]["collided"] is True
    _, info = env.reset(seed=0)
    assert info["collision"]["collided"] is False and info["collision"]["contact_count"] == 0
    assert info["collision"]["first_step_contact"] == -1


def test_beside_the_path_nothing_collides_and_costs_stay_zero():
    env = CollisionMonitorWrapper(ToyEllipsoidEnv(level="I"))
    steps = run_straight(env, seed=3)
    assert steps[-1][1]["is_success"] is True
    for _, info in steps:
        check_fields(info)
        assert info["collision"]["collided"] is False
        assert info["cost"] == info["cost_displacement"] == 0.0


@pytest.mark.parametrize("criterion", ["any", "contact", "displacement"])
def test_terminate_on_collision_ends_at_the_first_collision_step(criterion):
    observed = run_straight(CollisionMonitorWrapper(ToyEllipsoidEnv(level="II")))[-1][1]["collision"]
    first = {
        "any": min(observed["first_step_contact"], observed["first_step_displacement"]),
        "contact": observed["first_step_contact"],
        "displacement": observed["first_step_displacement"],
    }[criterion]
    env = CollisionMonitorWrapper(ToyEllipsoidEnv(level="II"), terminate_on_collision=True, criterion=criterion)
    steps = run_straight(env)
    terminated, info = steps[-1]
    assert terminated is True and info["is_success"] is False
    assert len(steps) - 1 == first == info["step"]
    assert info["collision"]["terminated"] is True
    assert all(not i["collision"]["terminated"] for _, i in steps[:-1])


def test_spaces_and_rewards_are_unchanged():
    base = gym.make(aegis_gym.TOY_ID)
    env = CollisionMonitorWrapper(base)
    assert env.observation_space == base.observation_space and env.action_space == base.action_space
    env.reset(seed=0)
    _, reward, *_ = env.step(np.zeros(7))
    assert reward == 0.0


def test_constructor_arguments_are_recorded_and_checked():
    env = CollisionMonitorWrapper(gym.make(aegis_gym.TOY_ID), displacement_threshold_m=0.002, criterion="contact")
    spec = env.spec.additional_wrappers[-1]
    assert spec.name == "CollisionMonitorWrapper"
    assert spec.kwargs == {"terminate_on_collision": False, "displacement_threshold_m": 0.002, "criterion": "contact"}
    with pytest.raises(TypeError, match="needs env.unwrapped.scene implementing"):
        CollisionMonitorWrapper(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="displacement_threshold_m must be > 0, got -1"):
        CollisionMonitorWrapper(ToyEllipsoidEnv(), displacement_threshold_m=-1)
    with pytest.raises(ValueError, match="criterion must be one of"):
        CollisionMonitorWrapper(ToyEllipsoidEnv(), criterion="touch")
    with pytest.raises(TypeError, match="terminate_on_collision must be a bool"):
        CollisionMonitorWrapper(ToyEllipsoidEnv(), terminate_on_collision="yes")
