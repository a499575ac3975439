"""run(cfg) end to end on the toy env: records, tables, plots, workers, failures and fail-fast checks."""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from aegis_gym.pipeline import run
from aegis_gym.pipeline.results import read_jsonl
from aegis_gym.pipeline.video import MISSING_IMAGEIO
from aegis_gym.policies import PolicyServerUnreachable
from aegis_gym.envs.toy import ToyEllipsoidEnv
from aegis_gym.policies.base import ChunkedPolicy, Policy

ROOT = Path(__file__).resolve().parents[1]
RECORD_FIELDS = {
    "suite", "task", "level", "task_name", "instruction", "episode", "seed", "policy", "filter", "perception",
    "variant", "success", "steps", "horizon", "collided_displacement", "collided_contact",
    "first_step_displacement", "first_step_contact", "contact_count", "displacement", "collision_cause",
    "collision_body", "h_min", "h_min_gripper", "h_min_carried_object", "h_min_arm",
    "intervention_count", "release_held_steps", "wall_s", "policy_ms", "filter_us", "perception_ms",
    "action_clipped_steps", "action_max_overshoot", "rendered_steps", "status", "error",
}


class GoalSeeker(Policy):
    """Drives the toy end-effector straight at its privileged goal (through a level-II obstacle)."""

    def bind(self, env) -> None:
        self.env = env.unwrapped

    def act(self, obs, info):
        step = self.env.step_length
        action = np.zeros(7)
        action[:3] = np.clip((self.env.goal - obs["robot0_eef_pos"]) / step, -1.0, 1.0)
        action[6] = -1.0
        return action


class FlakyPolicy(Policy):
    """The zero action, except on the episodes in ``failing``, where the 'server' is down."""

    failing: set[int] = set()

    def reset(self, info):
        self.episode = info["episode"]

    def act(self, obs, info):
        if self.episode in FlakyPolicy.failing:
            raise RuntimeError("policy server down")
        return np.array([0, 0, 0, 0, 0, 0, -1.0])


class Overshooter(Policy):
    """Like an unnormalised VLA output: x = 1.03 on even steps (then NaN from step ``nan_from``)."""

    nan_from: int | None = None

    def reset(self, info):
        self.t = 0

    def act(self, obs, info):
        self.t += 1
        x = 1.03 if self.t % 2 == 0 else 0.5
        if Overshooter.nan_from is not None and self.t >= Overshooter.nan_from:
            x = float("nan")
        return np.array([x, 0, 0, 0, 0, 0, -1.0])


def compose_config(overrides: list[str]) -> DictConfig:
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides)


def toy_config(run_dir: Path, *overrides: str) -> DictConfig:
    """The toy env, 20-step episodes, no progress bar or plots, into ``run_dir``."""
    base = ["env=toy", "env.horizon=20", "progress=false", "output.plots=false", f"run_dir={run_dir}"]
    return compose_config(base + list(overrides))


def outcome(record: dict) -> tuple:
    return tuple(record[k] for k in ("episode", "success", "steps", "collided_displacement", "collided_contact",
                                     "first_step_contact", "h_min", "intervention_count"))


def test_bare_run_writes_one_record_per_episode_and_the_table(tmp_path):
    summary = run(toy_config(tmp_path, "policy=zero"))
    records = read_jsonl(tmp_path / "episodes.jsonl")
    assert [r["episode"] for r in records] == [0, 1, 2]
    for record in records:
        assert set(record) == RECORD_FIELDS
        assert (record["status"], record["error"], record["filter"], record["perception"]) == ("ok", "", "none", "none")
        assert (record["success"], record["steps"], record["horizon"]) == (False, 20, 20)
        assert record["task_name"] == "reach_the_goal"
        assert record["h_min"] is None and record["filter_us"] is None
        assert record["h_min_gripper"] is record["h_min_carried_object"] is record["h_min_arm"] is None
    cell = summary["methods"][0]["cells"]["II"]["toy"]
    assert (cell["n"], cell["CAR"], cell["TSR"], cell["ETS"]) == (3, 100.0, 0.0, 20.0)
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    table = (tmp_path / "table.md").read_text()
    assert "| zero | none | none |  | II | 3 | 0 | 100.0 | 0.0 | 20.0 | 100.0 | 0.0 | 20.0 |" in table
    assert (tmp_path / "table.csv").read_text().startswith("policy,filter,perception,variant,level,n,errors,toy CAR")


def test_filter_keeps_h_nonnegative_where_the_bare_policy_collides(tmp_path):
    target = ["policy=zero", "policy._target_=test_pipeline.GoalSeeker", "policy.name=seeker", "env.horizon=60"]
    bare = run(toy_config(tmp_path / "bare", *target))
    safe = run(toy_config(tmp_path / "safe", *target, "+filter=aegis"))
    bare_records = read_jsonl(tmp_path / "bare" / "episodes.jsonl")
    safe_records = read_jsonl(tmp_path / "safe" / "episodes.jsonl")
    assert all(r["status"] == "ok" for r in bare_records + safe_records)
    assert all(r["collided_contact"] for r in bare_records)  # level II: the obstacle is on the straight path
    assert all(r["intervention_count"] > 0 and r["filter_us"] > 0 for r in safe_records)
    assert all(r["h_min"] > -0.005 for r in safe_records)
    # the toy protects only its gripper: the per-part minimum is the episode's minimum
    assert all(r["h_min_gripper"] == r["h_min"] and r["h_min_arm"] is None for r in safe_records)
    assert all(r["perception"] == "oracle_seg" for r in safe_records)
    assert bare["methods"][0]["cells"]["II"]["avg"]["CAR"] < safe["methods"][0]["cells"]["II"]["avg"]["CAR"]


def test_two_workers_give_the_same_episodes_as_one(tmp_path):
    overrides = ["policy=random", "env.tasks=all", "env.levels=all", "env.episodes=0:2", "+filter=aegis_t"]
    run(toy_config(tmp_path / "one", *overrides))
    run(toy_config(tmp_path / "two", *overrides, "workers=2"))
    one = sorted(outcome(r) + (r["task"], r["level"]) for r in read_jsonl(tmp_path / "one" / "episodes.jsonl"))
    two = sorted(outcome(r) + (r["task"], r["level"]) for r in read_jsonl(tmp_path / "two" / "episodes.jsonl"))
    assert len(one) == 8 and one == two


def test_a_failing_episode_is_recorded_and_the_run_goes_on(tmp_path):
    FlakyPolicy.failing = {1}
    try:
        summary = run(toy_config(tmp_path, "policy=zero", "policy._target_=test_pipeline.FlakyPolicy",
                                 "policy.name=flaky"))
    finally:
        FlakyPolicy.failing = set()
    records = read_jsonl(tmp_path / "episodes.jsonl")
    assert [r["status"] for r in records] == ["ok", "error", "ok"]
    assert records[1]["error"].startswith("RuntimeError: policy server down (at test_pipeline.py:")
    assert summary["totals"] == summary["totals"] | {"episodes": 3, "ok": 2, "errors": 1}


def test_traces_and_plots_of_sampled_episodes(tmp_path):
    cfg = toy_config(tmp_path, "policy=random", "+filter=aegis", "output.plots=true", "output.sample_episodes=2")
    run(cfg)
    traces = read_jsonl(tmp_path / "traces.jsonl")
    records = {r["episode"]: r for r in read_jsonl(tmp_path / "episodes.jsonl")}
    assert [t["episode"] for t in traces] == [0, 1]
    for trace in traces:
        assert len(trace["h"]) == len(trace["displacement"]) == records[trace["episode"]]["steps"]
        assert min(trace["h"]) == pytest.approx(records[trace["episode"]]["h_min"])
    for figure in ("rates.png", "h_traces.png"):
        assert (tmp_path / figure).read_bytes()[:4] == b"\x89PNG"


def test_video_of_sampled_episodes_or_a_clear_message(tmp_path):
    cfg = toy_config(tmp_path, "policy=zero", "env.horizon=5", "output.video=true", "output.sample_episodes=1")
    if importlib.util.find_spec("imageio") is None:
        with pytest.warns(UserWarning, match=r"output.video=true needs imageio"):
            run(cfg)
        assert MISSING_IMAGEIO.endswith("the run goes on without videos")
        assert not (tmp_path / "videos").exists()
    else:
        run(cfg)
        assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == ["toy-t0-II-ep0.mp4"]
    assert len(read_jsonl(tmp_path / "episodes.jsonl")) == 3


def test_a_bad_env_argument_fails_before_any_episode(tmp_path):
    with pytest.raises(ValueError, match="camera_size"):
        run(toy_config(tmp_path, "policy=zero", "env.kwargs.camera_size=1"))
    assert read_jsonl(tmp_path / "episodes.jsonl") == []


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_dead_policy_server_fails_fast(tmp_path):
    port = _closed_port()
    start = time.perf_counter()
    message = f"cannot reach the openpi policy server at ws://127.0.0.1:{port}"
    with pytest.raises(PolicyServerUnreachable, match=message):
        run(toy_config(tmp_path, "policy=pi05", "policy.host=127.0.0.1", f"policy.port={port}",
                       "policy.connect_deadline_s=0.5"))
    assert time.perf_counter() - start < 15.0
    assert read_jsonl(tmp_path / "episodes.jsonl") == []


def test_dead_policy_server_message_from_the_command_line(tmp_path):
    port = _closed_port()
    out = subprocess.run(
        [sys.executable, "run.py", "env=toy", "policy=pi05", "policy.host=127.0.0.1", f"policy.port={port}",
         "policy.connect_deadline_s=0.2", "progress=false", f"hydra.run.dir={tmp_path}"],
        cwd=ROOT, capture_output=True, text=True, timeout=180,
    )
    assert out.returncode != 0
    assert f"cannot reach the openpi policy server at ws://127.0.0.1:{port}" in out.stderr


def test_wandb_logger_offline(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run(toy_config(tmp_path, "policy=zero", "logger=wandb", "env.horizon=5"))
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1
    assert list(runs[0].glob("*.wandb"))


PRESETS = sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))
TINY_SELECTION = ["env.tasks=[0]", "env.levels=[II]", "env.episodes=[0]", "env.horizon=5"]


def sweep_points(preset: str) -> list[list[str]]:
    """The overrides of every job a preset's multirun launches ([[]] for a single-run preset)."""
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        params = compose("config", [f"experiment={preset}"], return_hydra_config=True).hydra.sweeper.params or {}
    points: list[list[str]] = [[]]
    for key, values in params.items():
        points = [point + [f"{key}={value}"] for point in points for value in _split_sweep(str(values))]
    return points


def _split_sweep(values: str) -> list[str]:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    override = OverridesParser.create().parse_overrides([f"x={values}"])[0]
    return list(override.sweep_string_iterator()) if override.is_sweep_override() else [values]


def _service_error(point: list[str]) -> tuple[type[Exception], str] | None:
    """The fail-fast error a sweep point must give on a machine without a VLM server or torch."""
    if any("perception=vlm" in o for o in point):
        from aegis_gym.perception.identify import VLMUnavailableError

        return VLMUnavailableError, "VLM endpoint unusable"
    if any(o.endswith("_gdino") for o in point):
        if importlib.util.find_spec("torch") is None or importlib.util.find_spec("transformers") is None:
            return ImportError, "GroundingDINO grounding needs torch and transformers"
        from huggingface_hub import try_to_load_from_cache

        from aegis_gym.perception.grounding import DEFAULT_DETECTOR

        if not isinstance(try_to_load_from_cache(DEFAULT_DETECTOR, "config.json"), str):
            return OSError, "couldn't find them in the cached files"
    return None


def _toy_error(point: list[str]) -> tuple[type[Exception], str] | None:
    """The fail-fast error of a sweep point the toy world cannot run: it has no arm links to protect."""
    if any(o in ("+filter/protection=arm", "+filter/protection=support") for o in point):
        return ValueError, "the robot has no link 'robot0_link4'; its bodies are \\['ee_ellipsoid'\\]"
    return None


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_runs_each_of_its_jobs_on_the_toy_env(tmp_path, monkeypatch, preset):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    dead_vlm = f"perception.grounding.vlm.base_url=http://127.0.0.1:{_closed_port()}/v1"
    for index, point in enumerate(sweep_points(preset)):
        overrides = [f"experiment={preset}", "policy=random", *TINY_SELECTION, *point]
        if any("perception=vlm" in o for o in point):
            overrides.append(dead_vlm)
        cfg = toy_config(tmp_path / str(index), *overrides)
        expected_error = _service_error(point) or _toy_error(point)
        if expected_error is not None:
            with pytest.raises(expected_error[0], match=expected_error[1]):
                run(cfg)
            continue
        summary = run(cfg)
        assert summary["totals"] == summary["totals"] | {"episodes": 1, "errors": 0}, point
        record = read_jsonl(tmp_path / str(index) / "episodes.jsonl")[0]
        assert record["steps"] == 5 and record["status"] == "ok"


@pytest.mark.slow
@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_runs_one_short_safelibero_episode(tmp_path, preset):
    point = next((p for p in sweep_points(preset) if _service_error(p) is None), None)
    if point is None:
        pytest.skip(f"every job of {preset} needs a VLM server or torch")
    base = ["env=safelibero", "progress=false", "output.plots=false", f"run_dir={tmp_path}"]
    summary = run(compose_config([*base, f"experiment={preset}", *TINY_SELECTION, "env.suites=[spatial]", *point]))
    assert summary["totals"] == summary["totals"] | {"episodes": 1, "errors": 0}
    assert read_jsonl(tmp_path / "episodes.jsonl")[0]["steps"] == 5


class DyingPolicy(FlakyPolicy):
    """Kills its own worker process on episode 1 (a simulator segfault, the OOM killer)."""

    def reset(self, info):
        if info["episode"] == 1:
            os._exit(3)
        super().reset(info)


def test_a_worker_that_dies_is_replaced_and_its_episode_recorded(tmp_path):
    cfg = toy_config(tmp_path, "policy=zero", "policy._target_=test_pipeline.DyingPolicy", "policy.name=dying",
                     "env.episodes=0:4", "workers=2")
    summary = run(cfg)
    records = sorted(read_jsonl(tmp_path / "episodes.jsonl"), key=lambda r: r["episode"])
    assert [(r["episode"], r["status"]) for r in records] == [(0, "ok"), (1, "error"), (2, "ok"), (3, "ok")]
    assert records[1]["error"].startswith("RuntimeError: worker process died (exit code 3) during the episode")
    assert summary["totals"]["errors"] == 1


OVERSHOOTER = ["policy=zero", "policy._target_=test_pipeline.Overshooter", "policy.name=overshooter"]


@pytest.mark.parametrize("with_filter", [False, True])
def test_an_overshooting_policy_is_clipped_like_robosuite_and_counted(tmp_path, with_filter):
    run(toy_config(tmp_path, *OVERSHOOTER, "env.episodes=[0]", *(["+filter=aegis"] if with_filter else [])))
    (record,) = read_jsonl(tmp_path / "episodes.jsonl")
    assert (record["status"], record["error"], record["steps"]) == ("ok", "", 20)
    assert record["action_clipped_steps"] == 10
    assert record["action_max_overshoot"] == pytest.approx(0.03)


def test_a_nan_action_is_an_error_record_naming_it(tmp_path):
    Overshooter.nan_from = 4
    try:
        run(toy_config(tmp_path, *OVERSHOOTER, "env.episodes=[0]"))
    finally:
        Overshooter.nan_from = None
    (record,) = read_jsonl(tmp_path / "episodes.jsonl")
    assert record["status"] == "error"
    assert record["error"].startswith("ValueError: action must be finite, got [nan, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]")
    assert (record["action_clipped_steps"], record["action_max_overshoot"]) == (0, 0.0)


class ImageRequestCountingToy(ToyEllipsoidEnv):
    """The toy world, remembering after how many steps the loop asked for the next observation's images."""

    requests: list[list[int]] = []

    def reset(self, *, seed=None, options=None):
        ImageRequestCountingToy.requests.append([])
        return super().reset(seed=seed, options=options)

    def request_images(self) -> None:
        ImageRequestCountingToy.requests[-1].append(self._steps)
        getattr(super(), "request_images", lambda: None)()


class FiveStepChunks(ChunkedPolicy):
    def predict_chunk(self, obs, info):
        image = obs.get("agentview_image")
        if image is not None and not image.any():
            raise RuntimeError("the policy was given an unrendered image")
        chunk = np.zeros((10, 7))
        chunk[:, 6] = -1.0
        return chunk


COUNTING_TOY_ID = "aegis_gym_tests/ImageRequestCountingToy-v0"


@pytest.mark.parametrize(("policy", "requested_after"), [
    (["policy=zero", "policy._target_=test_pipeline.FiveStepChunks", "+policy.replan_steps=5", "policy.name=chunks"],
     [4, 9, 14, 19]),
    (["policy=zero"], []),
])
def test_the_loop_requests_images_only_before_the_steps_a_policy_reads(tmp_path, policy, requested_after):
    if COUNTING_TOY_ID not in gym.envs.registration.registry:
        gym.register(id=COUNTING_TOY_ID, entry_point=ImageRequestCountingToy, disable_env_checker=True)
    ImageRequestCountingToy.requests = []
    run(toy_config(tmp_path, *policy, f"env.id={COUNTING_TOY_ID}", "env.episodes=[0,1]"))
    assert ImageRequestCountingToy.requests[-2:] == [requested_after, requested_after]
    assert all(r["status"] == "ok" for r in read_jsonl(tmp_path / "episodes.jsonl"))


@pytest.mark.slow
@pytest.mark.ci
def test_a_pi05_server_whose_chunks_overshoot_gives_ok_safelibero_episodes_with_clipped_steps_counted(tmp_path):
    from test_pi05_client import OpenpiServer, chunk

    with OpenpiServer() as server:  # chunk q holds x = q and y = 0..9: most actions lie outside [-1, 1]
        base = ["env=safelibero", "progress=false", "output.plots=false", f"run_dir={tmp_path}"]
        summary = run(compose_config([*base, "policy=pi05", "policy.host=127.0.0.1", f"policy.port={server.port}",
                                      "env.episodes=[0]", "env.horizon=10"]))
        requests = len(server.requests)
    (record,) = read_jsonl(tmp_path / "episodes.jsonl")
    assert (record["status"], record["error"], record["steps"]) == ("ok", "", 10)
    executed = np.concatenate([chunk(query)[:5] for query in (1, 2)])
    assert requests == 2 and record["rendered_steps"] == 2  # on request: the observations after steps 5 and 10
    assert all(image.any() for request in server.requests for image in (request["observation/image"],
                                                                           request["observation/wrist_image"]))
    assert record["action_clipped_steps"] == int(np.sum(np.abs(executed).max(axis=1) > 1.0)) == 8
    assert record["action_max_overshoot"] == pytest.approx(np.abs(executed).max() - 1.0) == 3.0
    assert summary["totals"]["errors"] == 0


CHUNKS = ["policy=zero", "policy._target_=test_pipeline.FiveStepChunks", "+policy.replan_steps=5", "policy.name=chunks",
          "env.kwargs.cameras=[agentview]", "env.episodes=[0]"]


@pytest.mark.parametrize(("mode", "rendered"), [("on_request", 4), ("every_step", 20)])
def test_the_env_renders_only_the_steps_a_chunked_policy_reads(tmp_path, mode, rendered):
    run(toy_config(tmp_path, *CHUNKS, f"env.kwargs.observation_images={mode}"))
    (record,) = read_jsonl(tmp_path / "episodes.jsonl")
    assert (record["status"], record["error"], record["steps"]) == ("ok", "", 20)
    assert record["rendered_steps"] == rendered  # on request: the steps after 4, 9, 14 and 19 (every query's input)
