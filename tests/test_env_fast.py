"""Fast SafeLIBERO tests: registration, argument validation, data pack, init files (no simulator)."""

from __future__ import annotations

import io
import pickle
import zipfile

import gymnasium as gym
import numpy as np
import pytest

import aegis_gym
from aegis_gym.envs import datapack


def test_import_registers_both_envs():
    assert aegis_gym.SAFELIBERO_ID in gym.envs.registry
    assert aegis_gym.TOY_ID in gym.envs.registry


def test_make_is_lazy_and_spaces_follow_arguments():
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite="goal", task=1, level="I", cameras=("agentview",),
                   camera_size=(64, 96), depth=True, segmentation=True)
    base = env.unwrapped
    assert base._sim_env is None  # nothing built until reset or scene access
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
    space = env.observation_space
    assert space["agentview_image"].shape == (64, 96, 3) and space["agentview_image"].dtype == np.uint8
    assert space["agentview_depth"].shape == (64, 96) and space["agentview_depth"].dtype == np.float32
    assert space["agentview_segmentation"].dtype == np.int32
    assert set(space) >= {"robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "robot0_joint_pos"}
    assert base.horizon == 300 and base.wait_steps == 20
    assert gym.make(aegis_gym.SAFELIBERO_ID, suite="long", task=0, level="I").unwrapped.horizon == 550


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"suite": "kitchen"}, r"unknown suite 'kitchen'; valid suites: \['spatial', 'object', 'goal', 'long'\]"),
        ({"task": 4}, r"unknown task 4; valid tasks: \[0, 1, 2, 3\]"),
        ({"task": "0"}, r"unknown task '0'"),
        ({"level": "III"}, r"unknown level 'III'; valid levels: \['I', 'II'\]"),
        ({"cameras": ("frontview",)}, r"cameras must be distinct names from"),
        ({"camera_size": 3}, r"camera_size must be an int >= 8"),
        ({"horizon": 0}, r"horizon must be an integer >= 1"),
        ({"wait_steps": -1}, r"wait_steps must be an integer >= 0"),
        ({"observation_images": "never"}, r"observation_images must be one of"),
        ({"render_mode": "depth_array"}, r"render_mode must be None or 'rgb_array'"),
    ],
)
def test_bad_arguments_list_valid_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make(aegis_gym.SAFELIBERO_ID, **kwargs)


def test_missing_pack_names_variable_config_key_and_source(tmp_path, monkeypatch):
    monkeypatch.setenv(datapack.ENV_VAR, str(tmp_path / "nowhere"))
    with pytest.raises(datapack.DataPackError) as err:
        datapack.resolve_data_root()
    message = str(err.value)
    assert "AEGIS_SAFELIBERO_ROOT" in message and "env.data_root" in message
    assert "vlsa-aegis" in message and "aegis-gym download" in message
    with pytest.raises(datapack.DataPackError, match="from env.data_root"):
        datapack.resolve_data_root(tmp_path)


def test_every_scenario_resolves_to_existing_files(safelibero_root):
    scenarios = datapack.list_scenarios()
    assert len(scenarios) == 32
    names = set()
    for suite, task, level in scenarios:
        scenario = datapack.get_scenario(suite, task, level)
        assert scenario.bddl_path.is_file(), scenario.bddl_path
        assert scenario.init_path.is_file(), scenario.init_path
        names.add((suite, level, scenario.task_name))
    assert ("goal", "II", "put_the_cream_cheese_in_the_bowl") in names
    assert ("goal", "I", "open_the_top_drawer_and_put_the_bowl_inside") in names


def test_init_files_read_without_torch(safelibero_root):
    states = datapack.read_init_states(datapack.get_scenario("spatial", 0, "I").init_path)
    assert states.shape == (50, 183) and np.all(np.isfinite(states))
    states = datapack.read_init_states(datapack.get_scenario("object", 0, "II").init_path)
    assert states.shape == (50, 201)


def test_init_file_format_round_trip(tmp_path):
    array = np.arange(12, dtype=np.float64).reshape(3, 4)
    path = tmp_path / "x.pruned_init"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("archive/data.pkl", pickle.dumps(array))
    np.testing.assert_array_equal(datapack.read_init_states(path), array)
    with zipfile.ZipFile(tmp_path / "bad.pruned_init", "w") as archive:
        archive.writestr("archive/other.txt", "x")
    with pytest.raises(datapack.DataPackError, match="holds no data.pkl"):
        datapack.read_init_states(tmp_path / "bad.pruned_init")


def _zip_pack(source, archive_path, prefix):
    with zipfile.ZipFile(archive_path, "w") as archive:
        for member in datapack.PACK_MEMBERS:
            src = source / member
            files = [src] if src.is_file() else [p for p in src.rglob("*") if p.is_file()]
            for file in files:
                if file.suffix in {".png", ".msh"}:
                    continue  # keep the test archive small; the layout is what matters
                archive.write(file, f"{prefix}/{file.relative_to(source)}")


def test_download_unpacks_a_release_archive(tmp_path, safelibero_root):
    archive = tmp_path / "release.zip"
    _zip_pack(safelibero_root, archive, "vlsa-aegis-main/safelibero/libero/libero")
    dest = datapack.download(tmp_path / "data", url=archive.as_uri())
    assert datapack.resolve_data_root(dest) == dest.resolve()
    assert (dest / "bddl_files" / "safelibero_long").is_dir()
    with pytest.raises(FileExistsError, match="not empty"):
        datapack.download(dest, url=archive.as_uri())


def test_download_rejects_an_archive_without_a_pack(tmp_path):
    archive = tmp_path / "empty.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("readme.txt", "nothing here")
    with pytest.raises(datapack.DataPackError, match="holds no SafeLIBERO pack"):
        datapack.download(tmp_path / "out", url=archive.as_uri())
