"""make_safe_env on the toy env: layer order, info contract on every step, safety, vector envs."""

from __future__ import annotations

import functools
import importlib.util
import json
import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.passive_env_checker import data_shares_objects

import aegis_gym
from aegis_gym.envs.toy import ToyEllipsoidEnv
from aegis_gym.wrappers import (
    CBFActionWrapper,
    CollisionMonitorWrapper,
    EllipsoidFitWrapper,
    ObstacleGroundingWrapper,
    make_safe_env,
)

LAYER_KEYS = ("grounding", "ellipsoids", "cbf", "collision", "cost", "cost_contact", "cost_displacement")


def wrapper_chain(env: gym.Env) -> list[str]:
    names = []
    while isinstance(env, gym.Wrapper):
        names.append(type(env).__name__)
        env = env.env
    return names + [type(env).__name__]


def value_types(info: dict) -> dict:
    """Key → type, recursively, with array dtypes and ranks (shapes may vary with the scene)."""
    out = {}
    for key, value in info.items():
        if isinstance(value, dict):
            out[key] = value_types(value)
        elif isinstance(value, np.ndarray):
            out[key] = (np.ndarray, value.dtype, value.ndim)
        else:
            out[key] = type(value)
    return out


def rollout(env: gym.Env, seed: int, steps: int = 150) -> list[dict]:
    """Reset, then the toy's straight-to-goal nominal action; the infos, reset first."""
    _, info = env.reset(seed=seed)
    infos = [info]
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(env.unwrapped.nominal_action())
        infos.append(info)
        if terminated or truncated:
            break
    return infos


def test_default_stack_order_spaces_and_info_types_on_every_step():
    base = gym.make(aegis_gym.TOY_ID, level="II")
    env = make_safe_env(aegis_gym.TOY_ID, level="II")
    assert wrapper_chain(env)[:4] == [
        "CollisionMonitorWrapper", "CBFActionWrapper", "EllipsoidFitWrapper", "ObstacleGroundingWrapper",
    ]
    assert env.action_space == base.action_space and env.observation_space == base.observation_space
    infos = rollout(env, seed=0)
    reference = value_types(infos[0])
    for key in LAYER_KEYS:
        assert key in reference
    for info in infos[1:]:
        assert value_types(info) == reference
    assert infos[0]["grounding"]["status"] == "ok" and infos[0]["ellipsoids"]["count"] == 1


@pytest.mark.parametrize("mode", ["full", "translational"])
@pytest.mark.parametrize("seed", range(4))
def test_driving_through_the_obstacle_is_safe_with_the_filter_and_collides_without(mode, seed):
    safe = rollout(make_safe_env(aegis_gym.TOY_ID, cbf={"mode": mode}, level="II"), seed)
    assert all(info["cbf"]["h_min"] >= 0.0 for info in safe)
    assert safe[-1]["collision"]["collided"] is False and all(info["cost"] == 0.0 for info in safe)
    assert safe[-1]["cbf"]["intervention_count"] > 0
    plain = rollout(make_safe_env(aegis_gym.TOY_ID, cbf=None, level="II"), seed)
    assert "cbf" not in plain[-1] and "ellipsoids" in plain[-1]
    assert plain[-1]["collision"]["collided_contact"] and plain[-1]["collision"]["collided_displacement"]
    assert sum(info["cost"] for info in plain) == plain[-1]["collision"]["contact_count"] > 0


def test_every_layer_keeps_the_spaces():
    env = make_safe_env(aegis_gym.TOY_ID, cameras=("agentview",))
    base = env.unwrapped
    layer = env
    while isinstance(layer, gym.Wrapper):
        assert layer.observation_space == base.observation_space, type(layer).__name__
        assert layer.action_space == base.action_space, type(layer).__name__
        layer = layer.env


def test_the_fit_layer_without_grounding_raises_the_documented_error():
    message = r"EllipsoidFitWrapper needs info\['grounding'\].*put ObstacleGroundingWrapper inside EllipsoidFitWrapper"
    with pytest.raises(RuntimeError, match=message):
        EllipsoidFitWrapper(ToyEllipsoidEnv()).reset(seed=0)
    with pytest.raises(RuntimeError, match=message):  # grounding outside the fit: the wrong order
        ObstacleGroundingWrapper(EllipsoidFitWrapper(ToyEllipsoidEnv())).reset(seed=0)


def test_layers_can_be_left_out():
    env = make_safe_env(aegis_gym.TOY_ID, grounding=None, fit=None, cbf=None)
    assert wrapper_chain(env)[0] == "CollisionMonitorWrapper" and "CBFActionWrapper" not in wrapper_chain(env)
    _, info = env.reset(seed=0)
    assert "collision" in info and "grounding" not in info and "ellipsoids" not in info
    env = make_safe_env(aegis_gym.TOY_ID, monitor=None)
    _, info = env.reset(seed=0)
    assert "cbf" in info and "collision" not in info and "cost" not in info


def test_layer_arguments_reach_the_wrappers_and_are_recorded_in_the_spec():
    env = make_safe_env(
        aegis_gym.TOY_ID,
        grounding={"cameras": ("agentview",)},
        fit={"min_points": 5},
        cbf={"mode": "translational", "alpha": 5.0},
        monitor={"terminate_on_collision": True},
        level="I",
    )
    specs = {w.name: w.kwargs for w in env.spec.additional_wrappers}
    assert list(specs) == wrapper_chain(env)[3::-1]
    assert specs["ObstacleGroundingWrapper"]["cameras"] == ("agentview",)
    assert specs["EllipsoidFitWrapper"]["min_points"] == 5
    assert specs["CBFActionWrapper"]["mode"] == "translational" and specs["CBFActionWrapper"]["alpha"] == 5.0
    assert specs["CollisionMonitorWrapper"]["terminate_on_collision"] is True
    assert env.spec.kwargs == {"level": "I"} and env.unwrapped.level == "I"
    rebuilt = gym.make(env.spec)  # the spec alone rebuilds the same stack
    assert wrapper_chain(rebuilt) == wrapper_chain(env)
    assert rebuilt.get_wrapper_attr("filter").alpha == 5.0


def test_an_env_instance_is_wrapped_as_is():
    toy = ToyEllipsoidEnv(level="I")
    env = make_safe_env(toy, cbf={"mode": "full"})
    assert env.unwrapped is toy and isinstance(env.env, CBFActionWrapper)
    assert isinstance(env, CollisionMonitorWrapper) and isinstance(env.env.env, EllipsoidFitWrapper)
    assert isinstance(env.env.env.env, ObstacleGroundingWrapper)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"grounding": None}, ValueError, "fit reads what the grounding layer writes: keep grounding"),
        ({"fit": None}, ValueError, "cbf reads what the fit layer writes: keep fit"),
        ({"cbf": "full"}, TypeError, "cbf must be a dict of wrapper arguments or None, got 'full'"),
        ({"level": "I", "env_or_id": ToyEllipsoidEnv()}, ValueError, r"env kwargs \['level'\] need an env id"),
        ({"env_or_id": 3}, TypeError, "env_or_id must be an env id"),
    ],
)
def test_bad_stacks_raise(kwargs, error, message):
    env_or_id = kwargs.pop("env_or_id", aegis_gym.TOY_ID)
    with pytest.raises(error, match=message):
        make_safe_env(env_or_id, **kwargs)


def test_the_top_level_export_is_the_same_builder():
    assert aegis_gym.make_safe_env is make_safe_env


def test_infos_pickle():
    _, info = make_safe_env(aegis_gym.TOY_ID).reset(seed=0)
    restored = pickle.loads(pickle.dumps(info))
    assert value_types(restored) == value_types(info) and restored["cbf"]["h_min"] == info["cbf"]["h_min"]


def test_consecutive_infos_share_no_array():
    # gymnasium's data-reuse check: a kept info must not change under the caller on the next step
    infos = rollout(make_safe_env(aegis_gym.TOY_ID, level="II"), seed=0, steps=5)
    for previous, info in zip(infos, infos[1:]):
        assert not data_shares_objects(previous, info)


def run_async(seeds: list[int], scenarios: list[dict], steps: int = 30) -> tuple[list[dict], tuple]:
    """Spawned workers (fork after OpenMP, which open3d starts, can deadlock); the infos and each worker's cloud."""
    makes = [functools.partial(make_safe_env, aegis_gym.TOY_ID, **scenario) for scenario in scenarios]
    envs = gym.vector.AsyncVectorEnv(makes, context="spawn")
    n = len(makes)
    try:
        _, infos = envs.reset(seed=seeds)
        history = [infos]
        assert infos["cbf"]["h_min"].shape == (n,) and infos["collision"]["collided"].dtype == bool
        assert list(infos["suite"]) == ["toy"] * n
        forward = np.tile(np.array([1.0, 0, 0, 0, 0, 0, -1.0], dtype=np.float32), (n, 1))
        for _ in range(steps):
            _, _, _, _, infos = envs.step(forward)
            history.append(infos)
            assert np.all(infos["cbf"]["h_min"] >= 0.0) and np.all(np.abs(infos["cbf"]["safe_action"]) <= 1.0)
        return history, envs.get_attr("points")
    finally:
        envs.close(terminate=True)


def test_the_stack_runs_in_an_async_vector_env():
    history, _ = run_async([3, 3], [{"level": "II"}, {"level": "II"}])
    infos = history[-1]
    assert np.all(infos["cbf"]["intervention_count"] > 0) and not np.any(infos["collision"]["collided"])
    assert infos["cbf"]["h"].shape == (2, 1)


def test_the_stack_runs_in_an_async_vector_env_on_different_scenarios():
    scenarios = [{"task": 0, "level": "II"}, {"task": 1, "level": "I"}]
    history, points = run_async([0, 1], scenarios, steps=5)
    for infos in history:
        ellipsoids = infos["ellipsoids"]
        assert ellipsoids["center"].shape == ellipsoids["semi_axes"].shape == (2, 1, 3)
        assert ellipsoids["rotation"].shape == (2, 1, 3, 3) and infos["cbf"]["h"].shape == (2, 1)
        np.testing.assert_array_equal(infos["ellipsoids"]["count"], [1, 1])
        np.testing.assert_array_equal(infos["cbf"]["h"][:, 0], infos["cbf"]["h_min"])
        assert np.all(infos["grounding"]["n_points"] > 0)
    first = history[0]["ellipsoids"]["center"]
    assert not np.allclose(first[0], first[1])  # the workers really are on different scenes
    assert list(history[-1]["task_name"]) == ["reach_the_goal", "reach_the_goal_among_objects"]
    assert [cloud.shape for cloud in points] == [(n, 3) for n in history[-1]["grounding"]["n_points"]]
    assert len(points[0]) != len(points[1])  # clouds of different sizes: what a vector info could not batch


def test_the_benchmark_prints_one_json_object(capsys):
    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_stack.py"
    spec = importlib.util.spec_from_file_location("bench_stack", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    result = bench.main(["--steps", "20", "--repeats", "1"])
    assert json.loads(capsys.readouterr().out) == result
    toy = result["toy"]
    assert toy["steps"] == 20 and toy["bare_step_ms"] > 0 and toy["stack_step_ms"] > 0
    assert toy["overhead_ratio"] == pytest.approx(toy["layers_ms"] / toy["bare_step_ms"])
    assert toy["safety_overhead_ratio"] == pytest.approx(toy["safety_layers_ms"] / toy["bare_step_ms"])
    assert 0 < toy["safety_layers_ms"] < toy["layers_ms"] and toy["monitor_ms"] > 0  # the monitor split off
    assert toy["cbf_interventions"] > 0 and "safelibero" not in result
