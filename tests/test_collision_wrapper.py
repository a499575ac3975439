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
    "collision_cause": str,
    "collision_body": str,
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
        "collided_contact": False, "first_step_contact": -1, "contact_count": 0, "collided": False,
        "collision_cause": "none", "collision_body": "", "terminated": False,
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
    with pytest.raises(ValueError, match="displacement_threshold_m must be a finite number > 0; got -1"):
        CollisionMonitorWrapper(ToyEllipsoidEnv(), displacement_threshold_m=-1)
    with pytest.raises(ValueError, match="criterion must be one of"):
        CollisionMonitorWrapper(ToyEllipsoidEnv(), criterion="touch")
    with pytest.raises(TypeError, match="terminate_on_collision must be a bool"):
        CollisionMonitorWrapper(ToyEllipsoidEnv(), terminate_on_collision="yes")


def test_driving_through_names_the_gripper_as_the_cause():
    info = run_straight(CollisionMonitorWrapper(ToyEllipsoidEnv(level="II")))[-1][1]
    assert info["collision"]["collided"] is True
    assert (info["collision"]["collision_cause"], info["collision"]["collision_body"]) == ("gripper", "ee_ellipsoid")


class ScriptedContactScene(ToyEllipsoidEnv):
    """The toy world, with substep contacts played from a script: {step: [(substep, owner_a, owner_b), ...]}.

    Owners are ``(kind, name)``; the obstacle ``obstacle_0`` stands on the pedestal ``box_base_1``.
    """

    OWNERS = [("obstacle", "obstacle_0"), ("pedestal", "box_base_1"), ("gripper", "gripper0_leftfinger"),
              ("arm", "robot0_link5"), ("object", "bowl_1"), ("object", "plate_1")]

    def __init__(self, script, held="bowl_1"):
        super().__init__(level="II")
        self.script, self.held = script, held

    def substep_contacts(self):
        rows = [(s, self.OWNERS.index(a), self.OWNERS.index(b)) for s, a, b in self.script.get(self._steps, [])]
        return np.array(rows, dtype=np.int64).reshape(-1, 3)

    def geom_owner(self, geom):
        return self.OWNERS[geom]

    def object_support(self, name):
        return "box_base_1" if name == "obstacle_0" else ""

    def pedestal_names(self):
        return ["box_base_1"]

    def held_object(self):
        return self.held

    def active_obstacle(self):
        return {**super().active_obstacle(), "name": "obstacle_0"}


OBSTACLE, PEDESTAL, FINGER, LINK5, BOWL, PLATE = ScriptedContactScene.OWNERS


@pytest.mark.parametrize(
    ("script", "cause", "body", "contact_steps"),
    [
        # resting on the pedestal is never a disturbance; the arm's touch at step 3 substep 7 is the cause
        ({1: [(0, OBSTACLE, PEDESTAL)], 3: [(7, LINK5, OBSTACLE), (9, FINGER, OBSTACLE)]}, "arm", "robot0_link5", [3]),
        # the held bowl hits first (substep 2), the finger later in the same step
        ({2: [(12, FINGER, OBSTACLE), (2, OBSTACLE, BOWL)]}, "carried_object", "bowl_1", [2]),
        # the robot pushes the pedestal: the support is the cause
        ({4: [(0, PEDESTAL, FINGER)]}, "support", "gripper0_leftfinger", [4]),
        # an object resting against the obstacle from the start is not a disturbance; a later plate is "other"
        ({1: [(0, PLATE, OBSTACLE)], 2: [(5, PLATE, OBSTACLE)], 5: [(3, FINGER, OBSTACLE)]}, "gripper",
         "gripper0_leftfinger", [5]),
        # ... also when it touches at four points on every substep of every step
        ({step: [(s, PLATE, OBSTACLE) for s in range(25) for _ in range(4)] + [(9, FINGER, OBSTACLE)] * 3 * (step == 3)
          for step in range(1, 7)}, "gripper", "gripper0_leftfinger", [3]),
        # a pair's earliest substep counts, wherever its rows come in the log: the bowl at 0 before the finger at 1
        ({2: [(5, BOWL, OBSTACLE), (1, FINGER, OBSTACLE), (0, OBSTACLE, BOWL), (1, FINGER, OBSTACLE)]},
         "carried_object", "bowl_1", [2]),
    ],
)
def test_the_first_disturbing_body_is_the_cause(script, cause, body, contact_steps):
    env = CollisionMonitorWrapper(ScriptedContactScene(script))
    _, info = env.reset(seed=0)
    contacts = []
    for step in range(1, 7):
        _, _, _, _, info = env.step(np.zeros(7))
        if info["collision"]["contact_now"]:
            contacts.append(step)
        if step < contact_steps[0]:
            assert info["collision"]["collision_cause"] == "none"
    assert contacts == contact_steps
    assert (info["collision"]["collision_cause"], info["collision"]["collision_body"]) == (cause, body)
    assert info["collision"]["first_step_contact"] == contact_steps[0]


def test_a_non_robot_object_moving_the_obstacle_is_other_and_no_contact():
    env = CollisionMonitorWrapper(ScriptedContactScene({2: [(4, PLATE, OBSTACLE)]}, held=""))
    env.reset(seed=0)
    infos = [env.step(np.zeros(7))[-1] for _ in range(3)]
    assert not any(i["collision"]["contact_now"] for i in infos)  # the plate is not the robot system
    assert infos[-1]["collision"]["collision_cause"] == "none"  # nothing moved: no collision to explain


class ChangingObstacleScene(ScriptedContactScene):
    """The scripted scene whose active obstacle alternates between episodes: ``obstacle_0``, then ``plate_1``."""

    def __init__(self, script):
        super().__init__(script, held="")
        self.episodes = 0

    def reset(self, **kwargs):
        self.episodes += 1
        return super().reset(**kwargs)

    def active_obstacle(self):
        return {**super().active_obstacle(), "name": "obstacle_0" if self.episodes % 2 else "plate_1"}


def test_each_episode_classifies_contacts_against_its_own_obstacle():
    env = CollisionMonitorWrapper(ChangingObstacleScene({1: [(3, FINGER, PLATE)]}))
    for episode, touched in enumerate([False, True, False]):
        env.reset(seed=0)
        info = env.step(np.zeros(7))[-1]
        assert info["collision"]["contact_now"] is touched, episode  # the plate is the obstacle in episode 2 only
        assert info["collision"]["collision_cause"] == ("gripper" if touched else "none")
