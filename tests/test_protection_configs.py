"""The whole-robot filter presets: aegis_wb, the protection ablation, and one source for the gripper ellipsoid."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from aegis_gym.geometry.gripper import EE_OFFSET, EE_SEMI_AXES, TALL_OBJECT_SEMI_AXES
from aegis_gym.pipeline.settings import RunSettings

CONF = Path(__file__).resolve().parents[1] / "conf"


def _resolved(overrides: list[str]) -> dict:
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return OmegaConf.to_container(compose("config", overrides), resolve=True)


def test_aegis_wb_protects_the_whole_robot_against_the_obstacle_and_its_pedestal():
    cfg = _resolved(["+filter=aegis_wb"])
    safety = cfg["filter"]
    assert safety["name"] == "aegis_wb" and safety["cbf"]["mode"] == "full"
    assert safety["fit"]["protect"] == ["gripper", "carried_object", "arm"] and safety["fit"]["max_obstacles"] == 4
    assert safety["fit"]["obstacle_pieces"] == 2 and safety["fit"]["link_pieces"] == 3  # obstacle + pedestal, 2 pieces each
    assert safety["fit"]["gripper_geometry"] == "parts" and safety["cbf"]["escape"] == {}
    assert safety["cbf"]["z_refine"] == 4 and safety["fit"]["carried_clearance"] == 0.01  # the virtual vector's lag
    settings = RunSettings.from_config(cfg, run_dir="/tmp/unused")
    # the filter's grounding arguments are merged over the perception preset's
    assert settings.safety.grounding["obstacle_set"] == "with_support"
    assert settings.safety.grounding["carried_object"] is True
    assert settings.safety.grounding["identify"] == "oracle" and settings.safety.grounding["ground"] == "segmentation"


@pytest.mark.parametrize("name", ["aegis", "aegis_t"])
def test_the_papers_layers_stay_gripper_only(name):
    settings = RunSettings.from_config(_resolved([f"+filter={name}"]), run_dir="/tmp/unused")
    assert settings.safety.fit["protect"] == ["gripper"] and settings.safety.fit["max_obstacles"] == 1
    assert settings.safety.fit["gripper_geometry"] == "paper" and settings.safety.cbf.get("escape") is None
    assert settings.safety.fit["obstacle_pieces"] == 1 and settings.safety.fit["link_pieces"] == 1
    assert settings.safety.grounding["obstacle_set"] == "identified" and settings.safety.grounding["carried_object"] is False
    assert settings.safety.cbf["z_refine"] == 0 and settings.safety.fit["carried_clearance"] == 0.0  # the paper's virtual state


@pytest.mark.parametrize(
    ("step", "protect", "obstacle_set", "slots"),
    [
        ("gripper", ["gripper"], "identified", 2),
        ("carried_object", ["gripper", "carried_object"], "identified", 2),
        ("arm", ["gripper", "carried_object", "arm"], "identified", 2),
        ("support", ["gripper", "carried_object", "arm"], "with_support", 4),
    ],
)
def test_the_protection_ablation_adds_one_part_per_step(step, protect, obstacle_set, slots):
    cfg = _resolved(["experiment=ablation_protection", f"+filter/protection={step}"])
    assert cfg["variant"] == f"protection={step}" and cfg["filter"]["name"] == "aegis_wb"
    assert cfg["filter"]["fit"]["protect"] == protect and cfg["filter"]["fit"]["max_obstacles"] == slots
    assert cfg["filter"]["grounding"]["obstacle_set"] == obstacle_set
    assert cfg["filter"]["grounding"]["carried_object"] is (step != "gripper")


def test_the_ablation_sweeps_every_protection_step():
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", ["experiment=ablation_protection"], return_hydra_config=True)
    params = cfg.hydra.sweeper.params["+filter/protection"].split(",")
    assert params == ["gripper", "carried_object", "arm", "support"]  # cumulative, in this order
    assert set(params) == {p.stem for p in (CONF / "filter" / "protection").glob("*.yaml")}


def test_the_gripper_ellipsoid_is_the_same_in_code_configs_and_the_data_pack(safelibero_root):
    aegis = yaml.safe_load((CONF / "filter" / "aegis.yaml").read_text())
    assert tuple(aegis["fit"]["ee_semi_axes"]) == EE_SEMI_AXES and tuple(aegis["fit"]["ee_offset"]) == EE_OFFSET
    pack = yaml.safe_load((safelibero_root / "benchmark.yaml").read_text())["ee_ellipsoid"]
    assert tuple(pack["semi_axes"]) == EE_SEMI_AXES and tuple(pack["offset_ee_frame"]) == EE_OFFSET
    assert tuple(pack["semi_axes_tall_object"]) == TALL_OBJECT_SEMI_AXES
