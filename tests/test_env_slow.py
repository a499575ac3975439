"""SafeLIBERO on the real simulator (slow). CI runs the scenarios marked ``ci``: one per suite."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import aegis_gym
from aegis_gym.envs import datapack

CI_SCENARIOS = {("spatial", 2, "II"), ("object", 1, "I"), ("goal", 3, "II"), ("long", 0, "II")}


def _scenario_params():
    for scenario in datapack.list_scenarios():
        marks = [pytest.mark.slow] + ([pytest.mark.ci] if scenario in CI_SCENARIOS else [])
        yield pytest.param(*scenario, marks=marks, id="-".join(map(str, scenario)))


@pytest.mark.parametrize(("suite", "task", "level"), list(_scenario_params()))
def test_scenario_builds_loads_and_renders(suite, task, level):
    size = (48, 64)
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level=level,
                   cameras=("agentview", "robot0_eye_in_hand", "backview"), camera_size=size,
                   depth=True, segmentation=True)
    try:
        base = env.unwrapped
        obs, info = env.reset(options={"episode": 0})
        assert base.flat_state_size == base.init_states.shape[1]
        # Row 0 was loaded exactly: with no wait, the simulator state is the file's row.
        base.wait_steps = 0
        env.reset(options={"episode": 0})
        np.testing.assert_allclose(base.sim.get_state().flatten()[1:], base.init_states[0][1:], atol=1e-9)
        for camera in ("agentview", "robot0_eye_in_hand", "backview"):
            assert obs[f"{camera}_image"].shape == (*size, 3)
            depth = obs[f"{camera}_depth"]
            assert depth.shape == size and np.all(np.isfinite(depth)) and depth.min() > 0
        assert env.observation_space.contains(obs)
        obstacle = info["obstacle"]
        assert obstacle["category"] in base.benchmark["obstacle_categories"]
        assert obstacle["name"].startswith(obstacle["category"])
        bounds = base.scene.workspace_bounds()
        assert np.all(obstacle["position"][:2] >= bounds[:2, 0]) and np.all(obstacle["position"][:2] <= bounds[:2, 1])
        assert bounds[2, 0] - 0.1 <= obstacle["position"][2] <= bounds[2, 1]
        assert info["suite"] == suite and info["task"] == task and info["level"] == level
        assert info["instruction"] and info["episode"] == 0 and info["step"] == 0
    finally:
        env.close()


@pytest.fixture(scope="module")
def spatial_env():
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite="spatial", task=2, level="II",
                   cameras=("agentview",), camera_size=32)
    yield env
    env.close()


@pytest.mark.slow
@pytest.mark.ci
def test_check_env_passes(spatial_env):
    check_env(spatial_env.unwrapped, skip_render_check=True)


@pytest.mark.slow
@pytest.mark.ci
def test_resets_are_deterministic_and_steps_count(spatial_env):
    first, info = spatial_env.reset(options={"episode": 7})
    assert info["obstacle"]["name"] == "wine_bottle_obstacle_1"
    for _ in range(3):
        _, _, terminated, truncated, info = spatial_env.step(np.array([0.5, 0, 0, 0, 0, 0, 1.0]))
    assert info["step"] == 3 and not terminated and not truncated
    spatial_env.reset(options={"episode": 3})
    again, _ = spatial_env.reset(options={"episode": 7})
    for key in first:
        np.testing.assert_array_equal(first[key], again[key], err_msg=key)
    _, info = spatial_env.reset(seed=57)
    assert info["episode"] == 57 % 50


@pytest.mark.slow
@pytest.mark.ci
def test_bad_actions_and_episodes_raise(spatial_env):
    spatial_env.reset(options={"episode": 0})
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        spatial_env.step(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        spatial_env.step(np.array([np.nan, 0, 0, 0, 0, 0, 0]))
    spatial_env.step(np.array([1.5, 0, 0, 0, 0, 0, 0]))  # clipped to [-1, 1] like robosuite's controller
    with pytest.raises(ValueError, match=r"valid episodes: 0..49"):
        spatial_env.reset(options={"episode": 50})
    with pytest.raises(ValueError, match="unknown reset options"):
        spatial_env.reset(options={"episodes": 1})


@pytest.mark.slow
@pytest.mark.ci
def test_truncation_at_horizon_counts_policy_steps_only():
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite="spatial", task=0, level="I", cameras=(), horizon=3)
    try:
        env.reset(options={"episode": 0})
        flags = [env.step(np.zeros(7))[3] for _ in range(3)]
        assert flags == [False, False, True]
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.ci
def test_scene_interface_frames_masks_and_corners(spatial_env):
    _, info = spatial_env.reset(options={"episode": 7})
    scene = spatial_env.unwrapped.scene
    name = info["obstacle"]["name"]
    frame = scene.camera_frame("agentview", rgb=True, segmentation=True)
    mask = scene.obstacle_mask(frame, name)
    assert frame.depth.shape == mask.shape == frame.rgb.shape[:2] == (256, 256)
    assert mask.sum() > 100
    # The masked depth pixels back-project near the obstacle's position.
    v, u = np.nonzero(mask)
    z = frame.depth[v, u]
    k_inv = np.linalg.inv(frame.intrinsics)
    cam = (k_inv @ np.stack([u, v, np.ones_like(u)]).astype(float)) * z
    world = (frame.cam_to_world[:3, :3] @ cam).T + frame.cam_to_world[:3, 3]
    assert np.linalg.norm(world.mean(axis=0)[:2] - info["obstacle"]["position"][:2]) < 0.05
    corners = scene.obstacle_geom_corners(name)
    assert corners.shape[1] == 3 and len(corners) % 8 == 0
    assert np.linalg.norm(corners.mean(axis=0)[:2] - info["obstacle"]["position"][:2]) < 0.05
    pos, quat = scene.ee_pose()
    obs, _ = spatial_env.reset(options={"episode": 7})
    np.testing.assert_allclose(pos, obs["robot0_eef_pos"])
    np.testing.assert_allclose(quat, obs["robot0_eef_quat"])
    assert scene.obstacle_contacts() == []
    assert set(scene.obstacle_names()) >= {name}
