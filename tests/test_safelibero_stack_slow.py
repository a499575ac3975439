"""The safety layer on the real simulator (slow): perception accuracy, the CBF preventing a collision,
the scripted expert solving one task per suite, and the stack under AsyncVectorEnv."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import aegis_gym
from aegis_gym.policies.scripted import ScriptedExpert
from aegis_gym.wrappers import make_safe_env

ORACLE_SEG = {"identify": "oracle", "ground": "segmentation", "keep_fraction": 1.0}  # as conf/perception/oracle_seg.yaml
PERCEPTION_SCENARIOS = [("spatial", 2, "II", 7), ("object", 1, "I", 0), ("goal", 1, "II", 3), ("long", 3, "II", 0)]


@pytest.mark.slow
@pytest.mark.parametrize(("suite", "task", "level", "episode"), PERCEPTION_SCENARIOS,
                         ids=["-".join(map(str, s)) for s in PERCEPTION_SCENARIOS])
def test_oracle_segmentation_ellipsoid_encloses_the_obstacle(suite, task, level, episode):
    env = make_safe_env(aegis_gym.SAFELIBERO_ID, grounding=ORACLE_SEG, fit={}, cbf=None, monitor=None,
                        suite=suite, task=task, level=level, cameras=())
    try:
        _, info = env.reset(options={"episode": episode})
        grounding, ellipsoids = info["grounding"], info["ellipsoids"]
        assert grounding["status"] == "ok", grounding["reason"]
        assert grounding["obstacle_name"] == info["obstacle"]["name"]
        assert ellipsoids["count"] == 1
        position = info["obstacle"]["position"]
        centre = ellipsoids["center"][0]
        # The body origin sits at the obstacle's base/centre; compare horizontally and check enclosure.
        assert np.linalg.norm(centre[:2] - position[:2]) < 0.03
        from aegis_gym.geometry import Ellipsoid
        fitted = Ellipsoid(ellipsoids["center"][0], ellipsoids["rotation"][0], ellipsoids["semi_axes"][0])
        assert fitted.contains(position[None])[0]
    finally:
        env.close()


def _straight_line_rollout(filtered: bool, steps: int = 90) -> dict:
    """Drive the gripper in a straight line through the obstacle's position (a nominal P-controller)."""
    cbf = {"mode": "translational"} if filtered else None
    env = make_safe_env(aegis_gym.SAFELIBERO_ID, grounding=ORACLE_SEG if filtered else None,
                        fit={} if filtered else None, cbf=cbf, monitor={},
                        suite="spatial", task=2, level="II", cameras=())
    try:
        obs, info = env.reset(options={"episode": 7})
        target = info["obstacle"]["position"] + np.array([0.0, 0.0, 0.05])
        start = obs["robot0_eef_pos"]
        beyond = start + 2.0 * (target - start)
        h_min = np.inf
        for _ in range(steps):
            action = np.zeros(7)
            action[:3] = np.clip(10.0 * (beyond - obs["robot0_eef_pos"]), -1, 1)
            action[6] = -1.0
            obs, _, _, _, info = env.step(action)
            if filtered:
                h_min = min(h_min, info["cbf"]["h_min"])
        return {"collision": info["collision"], "h_min": h_min}
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.ci
def test_cbf_prevents_the_straight_line_collision():
    bare = _straight_line_rollout(filtered=False)
    assert bare["collision"]["collided_contact"] and bare["collision"]["collided_displacement"]
    safe = _straight_line_rollout(filtered=True)
    assert not safe["collision"]["collided_contact"], safe["collision"]
    assert not safe["collision"]["collided_displacement"], safe["collision"]
    assert safe["h_min"] > -1e-3


@pytest.mark.slow
@pytest.mark.parametrize(("suite", "task"), [("spatial", 1), ("object", 1), ("goal", 0), ("long", 0)])
def test_scripted_expert_solves_one_task_per_suite(suite, task):
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level="I", cameras=(), offscreen=False)
    expert = ScriptedExpert()
    expert.bind(env)
    try:
        obs, info = env.reset(options={"episode": 0})
        expert.reset(info)
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        assert terminated, f"{suite} task {task}: no success within {info['step']} steps"
    finally:
        env.close()


def _make_stacked():
    return make_safe_env(aegis_gym.SAFELIBERO_ID, grounding=ORACLE_SEG, fit={}, cbf={}, monitor={},
                         suite="spatial", task=0, level="II", cameras=(), horizon=3)


@pytest.mark.slow
def test_stack_runs_under_async_vector_env_with_two_workers():
    envs = gym.vector.AsyncVectorEnv([_make_stacked, _make_stacked], context="spawn")
    try:
        _, infos = envs.reset(seed=[0, 1])
        assert list(infos["episode"]) == [0, 1]
        for _ in range(2):
            _, _, _, _, infos = envs.step(np.zeros((2, 7)))
        assert infos["cbf"]["h_min"].shape == (2,)
        assert np.all(np.isfinite(infos["cbf"]["h_min"]))
        assert infos["collision"]["collided"].dtype == bool
    finally:
        envs.close()
