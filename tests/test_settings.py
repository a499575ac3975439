"""RunSettings: the config parsed once into frozen, typed, picklable settings; bad values name their key."""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from aegis_gym.errors import ConfigError
from aegis_gym.pipeline import run
from aegis_gym.pipeline.build import build_policy
from aegis_gym.pipeline.settings import MAKE_POLICY, RunSettings

ROOT = Path(__file__).resolve().parents[1]


def settings(*overrides: str, run_dir: str = "/tmp/unused") -> RunSettings:
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", list(overrides))
    return RunSettings.from_config(cfg, run_dir=run_dir)


def test_the_default_config_parses_into_typed_fields():
    s = settings()
    assert (s.workers, s.seed, s.progress, s.safety, s.retry_errors) == (1, 0, True, None, True)
    assert (s.env.id, s.env.scenario_args, s.env.horizon, s.env.episodes) == (
        "aegis_gym/SafeLIBERO-v0", ("suite", "task", "level"), None, [1, 4, 6])
    assert s.policy.name == "scripted" and s.policy.target == {"_target_": MAKE_POLICY, "name": "scripted"}
    assert s.method == {"policy": "scripted", "filter": "none", "perception": "none", "variant": ""}
    assert s.output.sample_episodes == 2 and s.output.video is False and "policy.host" in s.resume_ignore
    assert s.run_dir == Path("/tmp/unused")


def test_the_filter_brings_its_perception_and_wrapper_arguments():
    s = settings("+filter=aegis_t", "perception=vlm_seg")
    assert (s.safety.name, s.safety.perception, s.safety.cbf["mode"]) == ("aegis_t", "vlm_seg", "translational")
    assert s.safety.grounding["identify"] == "vlm" and s.safety.grounding["ground"] == "segmentation"
    assert s.method["filter"] == "aegis_t" and s.method["perception"] == "vlm_seg"


def test_the_policy_never_gets_the_env_facing_keys_and_a_user_class_not_its_label():
    vla = settings("policy=pi05")
    assert "cameras" not in vla.policy.target and "camera_size" not in vla.policy.target
    assert vla.policy.target["replan_steps"] == 5
    user = settings("policy=zero", "policy._target_=aegis_gym.policies.simple.ZeroPolicy", "policy.name=mine")
    assert user.policy.target == {"_target_": "aegis_gym.policies.simple.ZeroPolicy"} and user.method["policy"] == "mine"


def test_settings_are_frozen_and_picklable_for_the_workers():
    s = settings("env=toy", "+filter=aegis")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.workers = 4
    assert pickle.loads(pickle.dumps(s)) == s


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("workers=0", "workers must be an integer >= 1; got 0"),
        ("workers=true", "workers must be an integer >= 1; got True"),
        ("workers=1.5", "workers must be an integer >= 1; got 1.5"),
        ("seed=-1", "seed must be an integer >= 0; got -1"),
        ("env.horizon=0", "env.horizon must be an integer >= 1; got 0"),
        ("output.sample_episodes=-1", "output.sample_episodes must be an integer >= 0; got -1"),
        ("output.plots=maybe", "output.plots must be true or false, got 'maybe'"),
        ("progress=1", "progress must be true or false, got 1"),
        ("~env.kwargs", "the config has no key env.kwargs"),
        ("~policy._target_", "policy._target_ is missing"),
        ("policy.cameras=agentview", "policy.cameras must be a list of camera names, got 'agentview'"),
    ],
)
def test_bad_values_are_config_errors_naming_the_key(override, message):
    with pytest.raises(ConfigError) as caught:
        settings("env=toy", override)
    assert str(caught.value).startswith(message)


def test_run_without_a_run_dir_outside_hydra_says_what_to_set():
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", ["env=toy"])
    with pytest.raises(ConfigError, match=r"run_dir is not set: pass run_dir=<directory>"):
        run(cfg)
    assert RunSettings.from_config(OmegaConf.to_container(cfg, resolve=True), run_dir="/x").run_dir == Path("/x")


class NotAPolicy:
    def act(self, obs, info):
        return [0.0] * 7


def test_a_target_that_is_not_a_policy_is_refused_before_any_episode(tmp_path):
    s = settings("env=toy", "policy=zero", "policy._target_=test_settings.NotAPolicy", "policy.name=x")
    with pytest.raises(ConfigError, match=r"built a NotAPolicy, not an aegis_gym.policies.Policy: subclass it"):
        build_policy(s.policy)
