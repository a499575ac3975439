"""The toy ellipsoid env: Gymnasium API, scene interface, kinematics, rendering and contacts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import aegis_gym
from aegis_gym.envs.scene import SceneInterface
from aegis_gym.envs.toy import CAMERAS, TASKS, ToyEllipsoidEnv, ellipsoid_push_distance
from aegis_gym.geometry import Ellipsoid, axis_angle_to_matrix, contact_function, quat_to_matrix


def drive_to_goal(env: ToyEllipsoidEnv, steps: int = 120) -> list[tuple[dict, dict]]:
    """Step the straight-to-goal nominal action; return (obs, info) per step."""
    out = []
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(env.nominal_action())
        out.append((obs, info))
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"task": 1, "level": "I"}, {"cameras": ("agentview", "backview"), "depth": True, "segmentation": True}],
)
def test_check_env_passes(kwargs):
    env = gym.make(aegis_gym.TOY_ID, **kwargs)
    check_env(env.unwrapped)
    assert isinstance(env.unwrapped.scene, SceneInterface)


def test_info_matches_the_base_env_contract():
    env = ToyEllipsoidEnv(task=1, level="I")
    _, info = env.reset(seed=4)
    for key in ("suite", "task_name", "instruction", "level"):
        assert isinstance(info[key], str)
    for key in ("task", "episode", "step"):
        assert type(info[key]) is int
    assert info["suite"] == "toy" and info["level"] == "I" and info["task"] == 1 and info["episode"] == 4
    assert info["task_name"] == TASKS[1].name and info["instruction"] == TASKS[1].instruction
    assert info["is_success"] is False
    assert set(info["obstacle"]) == {"name", "category", "position"}
    assert info["obstacle"]["name"] == "obstacle_0" and info["obstacle"]["category"] == "ellipsoid_obstacle"
    assert info["obstacle"]["position"].dtype == np.float64 and info["obstacle"]["position"].shape == (3,)
    _, _, _, _, info = env.step(np.zeros(7))
    assert info["step"] == 1 and isinstance(info["is_success"], bool)
    assert env.obstacle_names() == ["obstacle_0", "obstacle_1", "obstacle_2"]


def test_reset_is_deterministic_per_episode_and_seeded_otherwise():
    env = ToyEllipsoidEnv()
    obs_a, info_a = env.reset(seed=1, options={"episode": 9})
    obs_b, info_b = env.reset(seed=2, options={"episode": 9})  # the scenario depends on the episode only
    assert info_a["episode"] == info_b["episode"] == 9
    np.testing.assert_array_equal(obs_a["robot0_eef_pos"], obs_b["robot0_eef_pos"])
    np.testing.assert_array_equal(info_a["obstacle"]["position"], info_b["obstacle"]["position"])
    _, info_seed = env.reset(seed=9)
    assert info_seed["episode"] == 9
    _, info_other = env.reset(options={"episode": 10})
    assert not np.array_equal(info_other["obstacle"]["position"], info_a["obstacle"]["position"])
    # without the option: the seed, then draws from the seeded np_random (reproducible)
    first = [env.reset(seed=5)[1]["episode"], env.reset()[1]["episode"], env.reset()[1]["episode"]]
    again = [env.reset(seed=5)[1]["episode"], env.reset()[1]["episode"], env.reset()[1]["episode"]]
    assert first == again and first[0] == 5 and len(set(first)) == 3


def test_level_two_puts_the_obstacle_on_the_straight_path_and_level_one_beside_it():
    for episode in range(10):
        env = ToyEllipsoidEnv(level="II")
        obs, info = env.reset(options={"episode": episode})
        start, goal, centre = obs["robot0_eef_pos"], env.goal, info["obstacle"]["position"]
        direction = (goal - start)[:2] / np.linalg.norm((goal - start)[:2])
        offset = (centre - start)[:2]
        assert abs(offset[0] * direction[1] - offset[1] * direction[0]) < 1e-12  # on the line in plan view
        assert 0.4 <= offset @ direction / np.linalg.norm((goal - start)[:2]) <= 0.6
        side = ToyEllipsoidEnv(level="I")
        side.reset(options={"episode": episode})
        assert all(not side.obstacle_contacts() for _ in drive_to_goal(side)), f"episode {episode}"
        assert side._success()


def test_translation_and_rotation_follow_the_documented_scale():
    env = ToyEllipsoidEnv(speed=0.24, angular_speed=2.4, control_freq=20.0)
    obs, _ = env.reset(seed=0)
    obs2, *_ = env.step(np.array([1.0, -0.5, 0.25, 0.0, 0.0, 0.0, -1.0]))
    np.testing.assert_allclose(obs2["robot0_eef_pos"] - obs["robot0_eef_pos"], [0.012, -0.006, 0.003], atol=1e-15)
    rotvec = np.array([0.0, 0.3, 1.0])
    obs3, *_ = env.step(np.concatenate([np.zeros(3), rotvec, [-1.0]]))
    expected = axis_angle_to_matrix(0.12 * rotvec) @ quat_to_matrix(obs2["robot0_eef_quat"])  # world-frame delta
    np.testing.assert_allclose(quat_to_matrix(obs3["robot0_eef_quat"]), expected, atol=1e-12)
    np.testing.assert_allclose(obs["robot0_eef_quat"], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(obs["robot0_joint_pos"], np.zeros(7))


def test_gripper_closes_at_the_documented_rate():
    env = ToyEllipsoidEnv()
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs["robot0_gripper_qpos"], [0.04, -0.04])
    obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    np.testing.assert_allclose(obs["robot0_gripper_qpos"], [0.03, -0.03])


def test_reaching_the_goal_terminates_and_the_horizon_truncates():
    env = ToyEllipsoidEnv(level="I", horizon=300)
    env.reset(seed=3)
    steps = drive_to_goal(env, 300)
    assert steps[-1][1]["is_success"] is True and np.linalg.norm(steps[-1][0]["robot0_eef_pos"] - env.goal) <= 0.03
    short = ToyEllipsoidEnv(horizon=2)
    short.reset(seed=3)
    assert short.step(np.zeros(7))[3] is False
    _, reward, terminated, truncated, _ = short.step(np.zeros(7))
    assert (reward, terminated, truncated) == (0.0, False, True)


def test_straight_drive_through_the_obstacle_contacts_and_pushes_it_clear():
    env = ToyEllipsoidEnv(level="II")
    _, info = env.reset(seed=0)
    start = info["obstacle"]["position"]
    contact_steps = 0
    for _, info in drive_to_goal(env):
        contacts = env.obstacle_contacts()
        contact_steps += bool(contacts)
        assert contacts in ([], [("ee_ellipsoid", "obstacle_0")])
        # after the push the end-effector never stays inside the obstacle
        assert contact_function(env.ee_ellipsoid(), env._obstacle(0)) >= 1.0 - 1e-9
    assert contact_steps > 0
    moved = info["obstacle"]["position"] - start
    assert np.abs(moved).sum() > 0.001 and moved[2] == 0.0  # slid on the table
    np.testing.assert_array_equal(env.object_poses()["obstacle_0"][0], info["obstacle"]["position"])
    for got, want in zip(env.object_pose("obstacle_0"), env.object_poses()["obstacle_0"]):
        np.testing.assert_array_equal(got, want)  # the one object's pose, as the dict gives it
    with pytest.raises(KeyError, match="obstacle_0"):
        env.object_pose("bowl")


def test_push_distance_known_answers():
    a, b = Ellipsoid.sphere([0.0, 0.0, 0.0], 1.0), Ellipsoid.sphere([1.0, 0.0, 0.0], 1.0)
    assert ellipsoid_push_distance(a, b, np.array([1.0, 0.0, 0.0])) == pytest.approx(1.0, abs=1e-4)
    # along y from (1, 0): centres 2 apart when s = √3; the grid bound never undershoots
    s = ellipsoid_push_distance(a, b, np.array([0.0, 1.0, 0.0]))
    assert np.sqrt(3.0) <= s <= np.sqrt(3.0) + 1e-3
    far = Ellipsoid.sphere([3.0, 0.0, 0.0], 1.0)
    assert ellipsoid_push_distance(a, far, np.array([1.0, 0.0, 0.0])) == 0.0
    long = Ellipsoid([0.5, 0.0, 0.0], np.eye(3), [2.0, 0.5, 0.5])
    s = ellipsoid_push_distance(long, Ellipsoid.sphere([0.5, 0.0, 0.0], 0.25), np.array([0.0, 0.0, 1.0]))
    assert 0.75 <= s <= 0.75 + 1e-3


def test_camera_frames_back_project_onto_the_rendered_surfaces():
    env = ToyEllipsoidEnv(scene_camera_size=48)
    env.reset(seed=2)
    obstacle = env._obstacle(0)
    seen = 0
    for camera in CAMERAS:
        frame = env.camera_frame(camera, rgb=True, segmentation=True)
        assert frame.depth.shape == (48, 48) and frame.rgb.shape == (48, 48, 3) and frame.segmentation.dtype == np.int32
        mask = env.obstacle_mask(frame, "obstacle_0")
        v, u = np.nonzero(mask)
        rays = np.stack([u, v, np.ones_like(u)], axis=1) @ np.linalg.inv(frame.intrinsics).T
        points_cam = rays * frame.depth[v, u][:, None]
        points = points_cam @ frame.cam_to_world[:3, :3].T + frame.cam_to_world[:3, 3]
        local = ((points - obstacle.center) @ obstacle.rotation) / obstacle.semi_axes
        np.testing.assert_allclose(np.einsum("ij,ij->i", local, local), 1.0, atol=1e-9)  # on the surface
        seen += mask.sum()
        v, u = np.nonzero(frame.segmentation == 0)  # the table plane z = 0
        rays = np.stack([u, v, np.ones_like(u)], axis=1) @ np.linalg.inv(frame.intrinsics).T
        heights = (rays * frame.depth[v, u][:, None]) @ frame.cam_to_world[2, :3] + frame.cam_to_world[2, 3]
        np.testing.assert_allclose(heights, 0.0, atol=1e-9)
        assert len(heights) > 100
    assert seen > 20
    with pytest.raises(ValueError, match="no segmentation"):
        env.obstacle_mask(env.camera_frame("agentview"), "obstacle_0")
    with pytest.raises(ValueError, match="unknown obstacle 'cup'"):
        env.obstacle_mask(frame, "cup")
    with pytest.raises(ValueError, match="unknown camera 'frontview'"):
        env.camera_frame("frontview")


def test_observation_images_are_upside_down_like_robosuite():
    env = ToyEllipsoidEnv(cameras=("agentview",), camera_size=32, scene_camera_size=32, depth=True, segmentation=True)
    obs, _ = env.reset(seed=1)
    frame = env.camera_frame("agentview", rgb=True, segmentation=True)
    np.testing.assert_array_equal(obs["agentview_image"], frame.rgb[::-1])
    np.testing.assert_array_equal(obs["agentview_segmentation"], frame.segmentation[::-1])
    np.testing.assert_allclose(obs["agentview_depth"], frame.depth[::-1].astype(np.float32))
    assert obs in env.observation_space


def test_render_rgb_array():
    env = ToyEllipsoidEnv(render_mode="rgb_array", scene_camera_size=40)
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (40, 40, 3) and image.dtype == np.uint8
    assert ToyEllipsoidEnv().render() is None


def test_geom_corners_and_workspace():
    env = ToyEllipsoidEnv()
    env.reset(seed=0)
    corners = env.obstacle_geom_corners("obstacle_0")
    obstacle = env._obstacle(0)
    local = (corners - obstacle.center) @ obstacle.rotation
    np.testing.assert_allclose(np.abs(local), np.tile(obstacle.semi_axes, (8, 1)), atol=1e-12)
    bounds = env.workspace_bounds()
    assert bounds.shape == (3, 2) and np.all(bounds[:, 0] < bounds[:, 1])
    assert np.all((obstacle.center >= bounds[:, 0]) & (obstacle.center <= bounds[:, 1]))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": 5}, "task must be one of"),
        ({"level": "III"}, "level must be one of"),
        ({"horizon": 0}, "horizon must be an integer >= 1"),
        ({"horizon": True}, "horizon must be an integer >= 1; got True"),
        ({"speed": 0.0}, "speed must be"),
        ({"goal_tolerance": float("nan")}, "goal_tolerance must be"),
        ({"ee_semi_axes": (0.1, 0.0, 0.1)}, "ee_semi_axes must be 3 positive"),
        ({"cameras": ("wrist",)}, "cameras must be distinct names"),
        ({"camera_size": 4}, "camera_size must be an int >= 8"),
        ({"render_mode": "human"}, "render_mode must be None"),
    ],
)
def test_bad_arguments_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ToyEllipsoidEnv(**kwargs)


def test_bad_actions_and_options_raise():
    env = ToyEllipsoidEnv()
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(7))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(7,\)"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.full(7, np.nan))
    overshoot = env.step(np.full(7, 1.5))[0]["robot0_eef_pos"]  # clipped to [-1, 1] like robosuite's controller
    env.reset(seed=0)
    np.testing.assert_array_equal(env.step(np.ones(7))[0]["robot0_eef_pos"], overshoot)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"level": "I"})
    with pytest.raises(ValueError, match=r"unknown episode -1; valid episodes: any int >= 0"):
        env.reset(options={"episode": -1})
