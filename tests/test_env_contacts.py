"""The substep contact log and the ownership/support queries (ContactScene) of both envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import aegis_gym
from aegis_gym.envs.contacts import IMMOBILE, OTHER, OWNER_KINDS, WATCHED, SubstepContactLog
from aegis_gym.envs.scene import ContactScene
from aegis_gym.envs.toy import EE_GEOM, EE_ID, FIRST_OBSTACLE_ID, ToyEllipsoidEnv


def test_log_keeps_watched_contacts_without_immobile_geoms_in_substep_order():
    log = SubstepContactLog(np.array([IMMOBILE, OTHER, WATCHED, WATCHED, OTHER], dtype=np.int8))
    assert log.rows().shape == (0, 3) and log.rows().dtype == np.int64
    log.record(0, np.array([[0, 2], [1, 4]], dtype=np.int32))  # watched on the floor; two unwatched
    log.record(1, np.zeros((0, 2), dtype=np.int32))
    log.record(2, np.array([[4, 3], [2, 3], [3, 0]], dtype=np.int32))
    log.record(7, np.array([[1, 2]], dtype=np.int32))
    np.testing.assert_array_equal(log.rows(), [[2, 4, 3], [2, 2, 3], [7, 1, 2]])
    assert log.rows().dtype == np.int64
    log.clear()
    assert log.rows().shape == (0, 3)
    with pytest.raises(ValueError, match="geom_codes must be a 1-D array"):
        SubstepContactLog(np.array([0, 5]))


def test_toy_contact_log_matches_its_contacts_and_owners():
    env = ToyEllipsoidEnv(level="II")
    _, info = env.reset(seed=0)
    assert isinstance(env.scene, ContactScene)
    assert env.substep_contacts().shape == (0, 3)
    seen = 0
    for _ in range(120):
        _, _, terminated, _, info = env.step(env.nominal_action())
        rows = env.substep_contacts()
        expected = [[0, EE_ID, FIRST_OBSTACLE_ID + env.obstacle_names().index(name)] for _, name in env.obstacle_contacts()]
        np.testing.assert_array_equal(rows.reshape(-1, 3), np.array(expected, dtype=np.int64).reshape(-1, 3))
        for _, geom1, geom2 in rows:
            assert env.geom_owner(int(geom1)) == ("gripper", EE_GEOM)
            assert env.geom_owner(int(geom2)) == ("obstacle", info["obstacle"]["name"])
        seen += len(rows)
        if terminated:
            break
    assert seen > 0
    assert env.geom_owner(0) == ("fixture", "table")
    assert all(env.geom_owner(g)[0] in OWNER_KINDS for g in range(FIRST_OBSTACLE_ID + 1))
    with pytest.raises(ValueError, match="unknown geom 9"):
        env.geom_owner(9)
    assert env.pedestal_names() == [] and env.task_objects() == [] and env.object_support("obstacle_0") == ""
    with pytest.raises(ValueError, match="unknown object 'cup'"):
        env.object_support("cup")
    env.reset(seed=0)
    assert env.substep_contacts().shape == (0, 3)


@pytest.fixture(scope="module")
def pedestal_env():
    """spatial task 2 level II, episode 7: the wine bottle stands on the box_base_1 pedestal."""
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite="spatial", task=2, level="II", cameras=())
    yield env
    env.close()


def _sweep_into_obstacle(env, steps: int = 12):
    """Drive the end effector straight at the active obstacle's origin; per step the substep rows and
    the end-of-step ``obstacle_contacts()``."""
    obs, info = env.reset(options={"episode": 7})
    scene = env.unwrapped.scene
    target = info["obstacle"]["position"]
    out = []
    for _ in range(steps):
        action = np.zeros(7)
        action[:3] = np.clip(20.0 * (target - obs["robot0_eef_pos"]), -1.0, 1.0)
        action[6] = -1.0
        obs, *_ = env.step(action)
        out.append((scene.substep_contacts().copy(), scene.obstacle_contacts()))
    return out


@pytest.mark.slow
@pytest.mark.ci
def test_safelibero_supports_owners_and_task_objects(pedestal_env):
    _, info = pedestal_env.reset(options={"episode": 7})
    scene = pedestal_env.unwrapped.scene
    assert isinstance(scene, ContactScene)
    obstacle = info["obstacle"]["name"]
    assert obstacle == "wine_bottle_obstacle_1"
    assert scene.pedestal_names() == ["box_base_1"]
    assert scene.object_support(obstacle) == "box_base_1"
    assert scene.object_support("box_base_1") == ""  # on the table
    assert scene.object_support("plate_1") == ""
    assert scene.task_objects() == ["akita_black_bowl_1", "plate_1"]
    with pytest.raises(ValueError, match="unknown object 'cup'"):
        scene.object_support("cup")
    assert scene.substep_contacts().shape == (0, 3)

    model = scene.sim.model
    owner = {name: scene.geom_owner(model.geom_name2id(name)) for name in (
        "gripper0_finger1_pad_collision", "gripper0_hand_collision", "robot0_link5_collision", "table_collision",
        "floor", "akita_black_bowl_1_g0", "box_base_1_g0", "wine_bottle_obstacle_1_g0", "wooden_cabinet_1_g0")}
    assert owner == {
        "gripper0_finger1_pad_collision": ("gripper", "gripper0_finger_joint1_tip"),
        "gripper0_hand_collision": ("gripper", "gripper0_right_gripper"),
        "robot0_link5_collision": ("arm", "robot0_link5"),
        "table_collision": ("fixture", "table"),
        "floor": ("world", "world"),
        "akita_black_bowl_1_g0": ("object", "akita_black_bowl_1"),
        "box_base_1_g0": ("pedestal", "box_base_1"),
        "wine_bottle_obstacle_1_g0": ("obstacle", "wine_bottle_obstacle_1"),
        "wooden_cabinet_1_g0": ("fixture", "wooden_cabinet_1"),
    }
    kinds = {scene.geom_owner(g)[0] for g in range(model.ngeom)}
    assert kinds == set(OWNER_KINDS)
    with pytest.raises(ValueError, match="geom must be a geom id"):
        scene.geom_owner(model.ngeom)


@pytest.mark.slow
@pytest.mark.ci
def test_substep_log_sees_robot_contacts_the_end_of_step_check_misses(pedestal_env):
    scene = pedestal_env.unwrapped.scene
    missed_steps = 0
    for rows, end_contacts in _sweep_into_obstacle(pedestal_env):
        assert rows.dtype == np.int64 and rows.ndim == 2 and rows.shape[1] == 3
        assert np.all((rows[:, 0] >= 0) & (rows[:, 0] < 25))
        assert np.all(np.diff(rows[:, 0]) >= 0)
        owners = [(scene.geom_owner(int(a)), scene.geom_owner(int(b))) for _, a, b in rows]
        for pair in owners:
            assert {"obstacle", "pedestal"} & {kind for kind, _ in pair}  # a watched body in every row
            assert ("world", "world") not in pair and ("fixture", "table") not in pair  # immobile: not kept
        robot_hits = {
            model_geom
            for (_, a, b), (owner_a, owner_b) in zip(rows, owners)
            for model_geom, mine, other in ((a, owner_a, owner_b), (b, owner_b, owner_a))
            if mine[0] in ("gripper", "arm") and other == ("obstacle", "wine_bottle_obstacle_1")
        }
        seen_at_end = {robot_geom for robot_geom, _ in end_contacts}
        names = {scene.sim.model.geom_id2name(int(g)) for g in robot_hits}
        missed_steps += bool(names - seen_at_end)
    assert missed_steps >= 1


@pytest.mark.parametrize("env_id", [
    pytest.param(aegis_gym.TOY_ID, id="toy"),
    pytest.param(aegis_gym.SAFELIBERO_ID, id="safelibero", marks=[pytest.mark.slow, pytest.mark.ci]),
])
def test_every_registered_env_implements_the_contact_scene_alike(env_id):
    """The same contract on every aegis_gym env: types, shapes and the errors for unknown names."""
    assert {aegis_gym.TOY_ID, aegis_gym.SAFELIBERO_ID} == {i for i in gym.envs.registry if i.startswith("aegis_gym/")}
    env = gym.make(env_id, cameras=(), scene_camera_size=32)
    try:
        _, info = env.reset(options={"episode": 0})
        scene = env.unwrapped.scene
        assert isinstance(scene, ContactScene)
        rows = scene.substep_contacts()
        assert rows.shape == (0, 3) and rows.dtype == np.int64
        name = info["obstacle"]["name"]
        assert name in scene.obstacle_names()
        assert scene.object_support(name) in ["", *scene.pedestal_names(), *scene.object_poses()]
        assert all(isinstance(n, str) for n in scene.task_objects())
        corners = scene.obstacle_geom_corners(name)
        assert corners.ndim == 2 and corners.shape[1] == 3 and len(corners) % 8 == 0
        frame = scene.camera_frame("agentview", segmentation=True)
        assert scene.obstacle_mask(frame, name).any()
        seen = np.unique(frame.segmentation[frame.segmentation >= 0])
        kinds = {scene.geom_owner(int(g))[0] for g in seen}
        assert "obstacle" in kinds and kinds <= set(OWNER_KINDS)
        pairs = np.stack([seen, seen[::-1]], axis=1)
        vector_kinds, vector_names = scene.geom_owners(pairs)
        assert vector_kinds.shape == vector_names.shape == pairs.shape
        assert [(k, n) for k, n in zip(vector_kinds.ravel(), vector_names.ravel())] == [
            scene.geom_owner(int(g)) for g in pairs.ravel()]
        assert scene.geom_owners(np.zeros((0, 2), dtype=np.int64))[0].shape == (0, 2)
        for call, match in (
            (lambda: scene.obstacle_mask(frame, "cup"), "unknown obstacle 'cup'"),
            (lambda: scene.obstacle_geom_corners("cup"), "unknown obstacle 'cup'"),
            (lambda: scene.object_support("cup"), "unknown object 'cup'"),
            (lambda: scene.camera_frame("frontview"), "unknown camera 'frontview'"),
            (lambda: scene.geom_owner(-1), "geom"),
        ):
            with pytest.raises(ValueError, match=match):
                call()
    finally:
        env.close()
