"""Every Hydra config composes; the defaults, run directories, help and config errors are as documented."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf import OmegaConf, open_dict

from aegis_gym.pipeline.settings import method_names
from aegis_gym.pipeline.selection import parse_episodes, plan_episodes

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
GROUPS = sorted(p.name for p in CONF.iterdir() if p.is_dir() and p.name != "hydra")
ADDED_GROUPS = {"filter"}  # not in the defaults list: added with +group=option


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def _override(group: str, option: str) -> str:
    return f"{'+' if group in ADDED_GROUPS else ''}{group}={option}"


def _compose(overrides: list[str], hydra: bool = False):
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("config", overrides, return_hydra_config=hydra)


ALL_OPTIONS = [(g, o) for g in GROUPS for o in _options(g)]


def test_every_group_has_options():
    assert set(GROUPS) == {"env", "policy", "filter", "perception", "launcher", "logger", "experiment"}
    assert _options("policy") == ["openvla_oft", "pi05", "random", "scripted", "zero"]
    assert _options("perception") == ["oracle_gdino", "oracle_seg", "vlm_gdino", "vlm_seg"]
    assert _options("launcher") == ["basic", "joblib", "slurm", "submitit_local"]
    assert {"safelibero", "smoke"} <= set(_options("experiment"))


@pytest.mark.parametrize(("group", "option"), ALL_OPTIONS, ids=[f"{g}={o}" for g, o in ALL_OPTIONS])
def test_every_config_file_composes_and_resolves(group, option):
    cfg = _compose([_override(group, option)], hydra=True)
    with open_dict(cfg):
        hydra_node = cfg.pop("hydra")
    container = OmegaConf.to_container(cfg, resolve=True)
    assert container["policy"]["_target_"] == "aegis_gym.policies.make_policy"
    assert plan_episodes(container["env"])  # the selection of every config is valid
    assert hydra_node.run.dir.startswith(f"runs/{container['experiment_name']}/")
    if group == "launcher":
        expected = {"basic": "BasicLauncher", "joblib": "JoblibLauncher", "submitit_local": "LocalLauncher",
                    "slurm": "SlurmLauncher"}[option]
        assert hydra_node.launcher._target_.endswith(expected)


def test_default_is_scripted_spatial_task2_level_ii_three_episodes_without_filter():
    cfg = OmegaConf.to_container(_compose([]), resolve=True)
    assert "filter" not in cfg
    plan = plan_episodes(cfg["env"])
    assert [(i.scenario.suite, i.scenario.task, i.scenario.level, i.episode) for i in plan] == [
        ("spatial", 2, "II", 1), ("spatial", 2, "II", 4), ("spatial", 2, "II", 6)]
    assert method_names(cfg) == {"policy": "scripted", "filter": "none", "perception": "none", "variant": ""}
    with_filter = OmegaConf.to_container(_compose(["+filter=aegis"]), resolve=True)
    assert method_names(with_filter) == {"policy": "scripted", "filter": "aegis", "perception": "oracle_seg",
                                         "variant": ""}


def test_run_directories_are_deterministic_names():
    assert _compose([], hydra=True).hydra.run.dir == "runs/safelibero/scripted-none"
    assert _compose(["+filter=aegis_t", "policy=pi05"], hydra=True).hydra.run.dir == "runs/safelibero/pi05-aegis_t"
    assert _compose(["env=toy", "experiment=smoke"], hydra=True).hydra.run.dir == "runs/smoke-toy/scripted-none"
    assert _compose(["experiment=ablation_alpha"], hydra=True).hydra.sweep.dir == "runs/ablation_alpha"


def test_full_protocol_preset_selects_1600_episodes():
    cfg = OmegaConf.to_container(_compose(["experiment=safelibero"]), resolve=True)
    plan = plan_episodes(cfg["env"])
    assert len(plan) == 4 * 4 * 2 * 50
    assert len({i.scenario for i in plan}) == 32


def test_ablation_presets_are_multiruns_over_one_parameter():
    expected = {
        "ablation_alpha": "filter.cbf.alpha", "ablation_k": "filter.cbf.k", "ablation_ee_size": "filter.fit.ee_semi_axes",
        "ablation_perception": "perception", "ablation_action_space": "filter",
    }
    for preset, swept in expected.items():
        cfg = _compose([f"experiment={preset}"], hydra=True)
        assert cfg.hydra.mode.name == "MULTIRUN", preset
        assert list(cfg.hydra.sweeper.params) == [swept], preset
        assert cfg.filter.name == "aegis", preset


def test_slurm_launcher_exposes_the_documented_fields():
    launcher = _compose(["launcher=slurm"], hydra=True).hydra.launcher
    for field in ("partition", "timeout_min", "cpus_per_task", "mem_gb", "gpus_per_node", "array_parallelism"):
        assert field in launcher, field
    assert launcher.array_parallelism == 32


def test_unknown_policy_names_the_group_and_the_valid_options():
    with pytest.raises(MissingConfigException) as caught:
        _compose(["policy=gpt5"])
    message = str(caught.value)
    assert "policy/gpt5" in message
    for option in _options("policy"):
        assert option in message


def test_filter_is_not_in_the_defaults_so_plain_override_fails():
    with pytest.raises(ConfigCompositionException, match="filter"):
        _compose(["filter=aegis"])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["env.suites=[kitchen]"], "env.suites: unknown value 'kitchen'; valid options: spatial, object, goal, long"),
        (["env.tasks=[7]"], "env.tasks: unknown value 7; valid options: 0, 1, 2, 3"),
        (["env.levels=[III]"], "env.levels: unknown value 'III'; valid options: I, II"),
        (["env.episodes=40:60"], "env.episodes: range '40:60' must satisfy 0 <= start < stop <= 50"),
        (["env.episodes=[0,50]"], "env.episodes: episode 50 out of range; valid: 0..49"),
        (["env.episodes=3"], "env.episodes: got the integer 3; give a list like [3], a range like '0:3' or 'all'"),
        (["env.episodes=first"], "env.episodes: cannot parse 'first'"),
    ],
)
def test_bad_selection_names_the_field_and_the_valid_options(overrides, message):
    cfg = OmegaConf.to_container(_compose(overrides), resolve=True)
    with pytest.raises(ValueError) as caught:
        plan_episodes(cfg["env"])
    assert str(caught.value).startswith(message)


def test_episode_specs():
    assert parse_episodes("all", 4) == [0, 1, 2, 3]
    assert parse_episodes("2:5", 50) == [2, 3, 4]
    assert parse_episodes("0:10:4", 50) == [0, 4, 8]
    assert parse_episodes([3, 1, 3], 50) == [3, 1]
    cfg = OmegaConf.to_container(_compose(["env=toy", "env.levels=all", "env.tasks=all", "env.episodes=0:2"]),
                                 resolve=True)
    assert [(i.scenario.slug, i.episode) for i in plan_episodes(cfg["env"])] == [
        ("toy-t0-I", 0), ("toy-t0-I", 1), ("toy-t0-II", 0), ("toy-t0-II", 1),
        ("toy-t1-I", 0), ("toy-t1-I", 1), ("toy-t1-II", 0), ("toy-t1-II", 1)]


def test_help_lists_groups_and_presets():
    out = subprocess.run([sys.executable, "run.py", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for line in ("env: safelibero, toy", "filter: aegis, aegis_t", "launcher: basic, joblib, slurm, submitit_local",
                 "logger: none, wandb", "perception: oracle_gdino, oracle_seg, vlm_gdino, vlm_seg",
                 "policy: openvla_oft, pi05, random, scripted, zero"):
        assert line in out.stdout
    for preset in _options("experiment"):
        assert f"\n{preset} " in out.stdout, preset


def _flat(tree: dict, prefix: str = "") -> dict:
    """Dotted leaf keys; an empty dict is a leaf value (``escape: {}`` sets the escape's defaults)."""
    out = {}
    for key, value in tree.items():
        out |= _flat(value, f"{prefix}{key}.") if isinstance(value, dict) and value else {f"{prefix}{key}": value}
    return out


def _own_keys(path: Path) -> dict:
    """The dotted keys a config file sets itself (its defaults list left out)."""
    own = OmegaConf.to_container(OmegaConf.load(path))
    own.pop("defaults", None)
    return _flat(own)


def _flat_filter(option: str) -> dict:
    return _flat(OmegaConf.to_container(_compose([f"+filter={option}"]).filter, resolve=True))


@pytest.mark.parametrize("option", [o for o in _options("filter") if o != "aegis"])
def test_every_other_filter_inherits_aegis_and_changes_only_what_it_sets(option):
    defaults = OmegaConf.load(CONF / "filter" / f"{option}.yaml").defaults
    assert list(defaults)[:1] == ["aegis"] and list(defaults)[-1] == "_self_"
    base, derived, own = _flat_filter("aegis"), _flat_filter(option), _own_keys(CONF / "filter" / f"{option}.yaml")
    assert set(own) <= set(derived)
    assert {k: v for k, v in derived.items() if k not in own} == {k: v for k, v in base.items() if k not in own}
    assert derived["name"] == option


def test_aegis_t_is_aegis_in_translational_mode():
    base, derived = _flat_filter("aegis"), _flat_filter("aegis_t")
    assert {k for k in base if base[k] != derived[k]} == {"name", "cbf.mode"}
    assert derived["cbf.mode"] == "translational"


PIECES = {"oracle_seg": ("oracle", "segmentation"), "oracle_gdino": ("oracle", "groundingdino"),
          "vlm_seg": ("vlm", "segmentation"), "vlm_gdino": ("vlm", "groundingdino")}


@pytest.mark.parametrize("preset", sorted(PIECES))
def test_perception_presets_are_identify_times_ground_pieces(preset):
    from inspect import signature

    from aegis_gym.wrappers.perception import ObstacleGroundingWrapper

    identify, ground = PIECES[preset]
    grounding = OmegaConf.to_container(_compose([f"perception={preset}"]).perception.grounding, resolve=True)
    assert (grounding["identify"], grounding["ground"]) == (identify, ground)
    assert ("vlm" in grounding) == (identify == "vlm") and ("detector" in grounding) == (ground == "groundingdino")
    assert ("keep_fraction" in grounding) == (ground == "segmentation")
    assert grounding["fallback"] == ("oracle" if preset == "oracle_seg" else "none")
    assert grounding["cameras"] == ["agentview", "backview"] and grounding["voxel_size"] == 0.005
    assert set(grounding) <= set(signature(ObstacleGroundingWrapper).parameters)  # every key is an argument


def test_vla_policies_render_at_the_reference_resolution():
    for policy, size in (("pi05", 256), ("openvla_oft", 256), ("scripted", 128)):
        cfg = OmegaConf.to_container(_compose([f"policy={policy}"]), resolve=True)
        assert cfg["env"]["kwargs"]["camera_size"] == size, policy
