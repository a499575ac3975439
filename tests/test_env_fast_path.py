"""The fast stepping path against robosuite's own loop: same clocks, same trajectories, same outcomes."""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import aegis_gym
from aegis_gym.envs import datapack
from aegis_gym.envs.stepping import SamplingClock, _check_replicable
from aegis_gym.policies.scripted import ScriptedExpert

TOLERANCE = 1e-5  # m, rad (the bound; on the reference machine the paths agree bit for bit)
DISPLACEMENT_L1_M = 0.001


def test_sampling_clock_samples_at_robosuite_observable_updates():
    from robosuite.utils.observables import Observable, sensor

    @sensor(modality="test")
    def constant(obs_cache):
        return np.zeros(1)

    observable = Observable("x", constant, sampling_rate=20)
    clock = SamplingClock(model_timestep=0.002, sampling_rate=20)
    rng = np.random.default_rng(0)
    sampled_at = []
    for update in range(5000):
        if rng.random() < 0.002:  # robosuite resets observables (env reset, set_enabled)
            observable.reset()
            clock.reset()
        force = bool(rng.random() < 0.003)  # forced updates (reset observations)
        before = observable._current_observed_value
        observable._current_observed_value = None
        observable.update(timestep=0.002, obs_cache={}, force=force)
        sampled = observable._current_observed_value is not None
        if not sampled:
            observable._current_observed_value = before
        assert clock.tick(force=force) == sampled, f"update {update}"
        assert clock.state() == (observable._time_since_last_sample, observable._sampled)
        sampled_at.append(sampled)
    assert 180 < sum(sampled_at) < 260  # about one sample per 25 updates


def test_unsupported_robots_are_refused_with_the_reason():
    gripper = SimpleNamespace(dof=2)
    with pytest.raises(ValueError, match=r"controller object \(needs OSC_POSE\).*gripper SimpleNamespace.*fast=False"):
        _check_replicable(object(), gripper)


def _drive(suite: str, task: int, level: str, episode: int, steps: int, fast: bool, cameras=()):
    """The scripted expert for ``steps`` steps (or until success).

    Per step: the full qpos, the observation, the substep contact rows, the info, whether a robot geom
    touched a watched body during the step, and the height of the first goal object.
    """
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level=level, cameras=cameras, camera_size=32,
                   fast=fast, post_wait_cache=False)  # the fast path runs the wait too (the cache: test_env_resets)
    try:
        obs, info = env.reset(options={"episode": episode})
        scene = env.unwrapped.scene
        robot_geom = np.array([scene.geom_owner(g)[0] in ("gripper", "arm") for g in range(scene.sim.model.ngeom)])
        target = scene.goal_predicates()[0][1]
        expert = ScriptedExpert()
        expert.bind(env)
        expert.reset(info)

        def record():
            if not fast:  # the reference path: the env samples what robosuite's own observables sampled
                raw = env.unwrapped._sim_env._get_observations()
                for key in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "robot0_joint_pos"):
                    np.testing.assert_array_equal(obs[key], raw[key], err_msg=key)
            rows = scene.substep_contacts().copy()
            touched = bool(robot_geom[rows[:, 1:]].any())
            return scene.sim.data.qpos.copy(), obs, rows, info, touched, scene.body_position(target)[2]

        out = [record()]
        for _ in range(steps):
            obs, _, terminated, _, info = env.step(expert.act(obs, info))
            out.append(record())
            if terminated:
                break
        return out
    finally:
        env.close()


def _assert_same_trajectory(reference, fast):
    assert len(reference) == len(fast)
    for step, ((q_ref, obs_ref, rows_ref, *_), (q_fast, obs_fast, rows_fast, *_)) in enumerate(zip(reference, fast)):
        assert np.abs(q_ref - q_fast).max() <= TOLERANCE, f"step {step}"
        assert obs_ref.keys() == obs_fast.keys()
        for key in obs_ref:
            if key.endswith("_image"):
                assert np.abs(obs_ref[key].astype(float) - obs_fast[key]).mean() < 1.0, f"step {step} {key}"
            else:
                assert np.abs(obs_ref[key] - obs_fast[key]).max() <= TOLERANCE, f"step {step} {key}"
        np.testing.assert_array_equal(rows_ref, rows_fast, err_msg=f"step {step}")


@pytest.mark.slow
@pytest.mark.ci
def test_fast_path_follows_robosuite_through_a_grasp_and_a_collision():
    """spatial/2/II episode 7: the expert lifts the bowl, then the carried bowl and the gripper hit the obstacle."""
    reference = _drive("spatial", 2, "II", 7, 120, fast=False, cameras=("agentview",))
    fast = _drive("spatial", 2, "II", 7, 120, fast=True, cameras=("agentview",))
    _assert_same_trajectory(reference, fast)
    # what the trajectory went through, so the comparison covers grasping and contacts
    heights = np.array([record[5] for record in reference])
    assert heights.max() - heights[0] > 0.05  # the bowl was lifted 5 cm
    start = reference[0][3]["obstacle"]["position"]
    assert np.abs(reference[-1][3]["obstacle"]["position"] - start).sum() > DISPLACEMENT_L1_M
    assert any(record[4] for record in reference)  # the robot touched the obstacle or its pedestal


@pytest.mark.slow
@pytest.mark.parametrize(
    ("suite", "task", "level", "episode", "steps"),
    [("object", 1, "I", 0, 170), ("goal", 3, "II", 7, 150), ("long", 0, "II", 7, 100)],
)
def test_fast_path_follows_robosuite_on_other_suites(suite, task, level, episode, steps):
    reference = _drive(suite, task, level, episode, steps, fast=False)
    fast = _drive(suite, task, level, episode, steps, fast=True)
    assert len(reference) >= 81
    _assert_same_trajectory(reference, fast)


def _outcome(suite: str, task: int, level: str, episode: int, fast: bool) -> tuple[bool, bool, int]:
    """(success, collided by displacement, steps) of one scripted episode."""
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level=level, cameras=(), fast=fast,
                   post_wait_cache=False)
    try:
        obs, info = env.reset(options={"episode": episode})
        expert = ScriptedExpert()
        expert.bind(env)
        expert.reset(info)
        start, collided = info["obstacle"]["position"], False
        for step in range(1, env.unwrapped.horizon + 1):
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            collided |= bool(np.abs(info["obstacle"]["position"] - start).sum() > DISPLACEMENT_L1_M)
            if terminated or truncated:
                return bool(terminated), collided, step
        raise AssertionError("the horizon did not truncate")
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize(("suite", "task", "level"), datapack.list_scenarios(),
                         ids=["-".join(map(str, scenario)) for scenario in datapack.list_scenarios()])
def test_episode_outcomes_are_the_same_on_both_paths(suite, task, level):
    """One scripted episode per scenario (32 in all), episode index = task + 4·(level == "II")."""
    episode = task + (4 if level == "II" else 0)
    assert _outcome(suite, task, level, episode, fast=True) == _outcome(suite, task, level, episode, fast=False)
