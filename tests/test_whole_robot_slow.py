"""Whole-robot protection on the real simulator (slow): the link-row model against MuJoCo, the forearm
and the carried object kept off the obstacle by aegis_wb, and the substep monitor catching contacts
that a once-per-step check misses; and (fast, no simulator) the expert-clearance script's accounting."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import aegis_gym
from aegis_gym.geometry import Ellipsoid
from aegis_gym.pipeline.build import safety_layers
from aegis_gym.policies.scripted import ScriptedExpert
from aegis_gym.wrappers import make_safe_env

ROOT = Path(__file__).resolve().parents[1]
WHOLE_ROBOT = safety_layers(ROOT / "conf", "aegis_wb")  # what +filter=aegis_wb with oracle_seg runs
BARE = {"grounding": None, "fit": None, "cbf": None}


def load_script(name: str):
    """``scripts/<name>.py`` as a module."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_expert(layer: dict, suite: str, task: int, level: str, episode: int) -> tuple[dict, list[tuple[bool, bool]]]:
    """One scripted-expert episode; returns the last info and, per step, (substep contact, end-of-step contact)."""
    env = make_safe_env(aegis_gym.SAFELIBERO_ID, **layer, monitor={}, suite=suite, task=task, level=level, cameras=())
    try:
        obs, info = env.reset(options={"episode": episode})
        expert = ScriptedExpert()
        expert.bind(env)
        expert.reset(info)
        scene = env.unwrapped.scene
        contacts = []
        while True:
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            contacts.append((info["collision"]["contact_now"], bool(scene.obstacle_contacts())))
            if terminated or truncated:
                return info, contacts
    finally:
        env.close()


@pytest.mark.slow
def test_the_link_row_model_predicts_the_measured_rate_of_h():
    result = load_script("check_link_model").measure(steps=40)
    for name, row in result["rows"].items():
        assert row["substep_samples"] >= 20, name
        assert row["substep_median_rel_error"] <= 0.1, (name, row)  # the row structure itself
        assert row["step_median_rel_error"] <= 0.1, (name, row)  # the row model held over a control step
        assert row["commanded_over_measured_median"] > 1.0, (name, row)  # the command model is conservative
    assert result["met"] is True


# (scenario, episode, the body the bare expert first disturbs the obstacle with)
SWEEPS = [
    pytest.param(("spatial", 3, "II"), 0, "arm", id="forearm-spatial-3-II", marks=pytest.mark.ci),
    pytest.param(("spatial", 2, "II"), 0, "carried_object", id="carried-bowl-spatial-2-II"),
]


@pytest.mark.slow
@pytest.mark.parametrize(("scenario", "episode", "cause"), SWEEPS)
def test_a_collision_the_bare_expert_makes_with_the_arm_or_its_load_is_prevented_by_aegis_wb(scenario, episode, cause):
    bare, contacts = run_expert(BARE, *scenario, episode)
    assert bare["collision"]["collided"] and bare["collision"]["collision_cause"] == cause, bare["collision"]
    # contacts begin and end between control steps: the substep monitor sees steps the end-of-step check misses
    assert any(substep and not end_of_step for substep, end_of_step in contacts)
    safe, _ = run_expert(WHOLE_ROBOT, *scenario, episode)
    assert not safe["collision"]["collided"], safe["collision"]
    assert safe["collision"]["collision_cause"] == "none"
    assert np.isfinite(safe["cbf"]["h_min"]) and safe["cbf"]["intervention_count"] > 0


@pytest.mark.slow
@pytest.mark.ci
def test_the_release_guard_keeps_a_bowl_held_over_the_obstacle_instead_of_dropping_it_on_it():
    # goal/1/II ep 5: the red mug stands beside the bowl's place on the cabinet; the layer stops the bowl over
    # it, and the expert, stalled there, opens the gripper: the dropped bowl knocks the mug over
    dropped, _ = run_expert({**WHOLE_ROBOT, "cbf": {**WHOLE_ROBOT["cbf"], "release_guard": False}}, "goal", 1, "II", 5)
    assert dropped["collision"]["collision_cause"] == "other", dropped["collision"]
    assert dropped["collision"]["collision_body"] == "akita_black_bowl_1"
    assert dropped["cbf"]["release_held_count"] == 0
    held, _ = run_expert(WHOLE_ROBOT, "goal", 1, "II", 5)
    assert not held["collision"]["collided"], held["collision"]
    assert held["cbf"]["release_held_count"] > 0
    assert held["cbf"]["release_held"] and held["cbf"]["safe_action"][6] == 1.0  # still holding at the end
    assert held["grounding"]["carried"]["status"] == "held"


def covered(slots: dict, rows: list[int], world: np.ndarray) -> np.ndarray:
    """Which of the world points lie in one of the protected slots ``rows``."""
    inside = np.zeros(len(world), dtype=bool)
    for row in rows:
        inside |= Ellipsoid(slots["protected_center"][row], slots["protected_rotation"][row],
                            slots["protected_semi_axes"][row]).contains(world)
    return inside


@pytest.mark.slow
@pytest.mark.ci
def test_link_and_gripper_pieces_cover_each_bodys_geometry_and_ride_on_their_body():
    env = make_safe_env(aegis_gym.SAFELIBERO_ID, **WHOLE_ROBOT, monitor={}, suite="spatial", task=0, level="II", cameras=())
    try:
        _, info = env.reset(options={"episode": 0})
        pieces, gripper_pieces = WHOLE_ROBOT["fit"]["link_pieces"], WHOLE_ROBOT["fit"]["gripper_pieces"]
        assert pieces > 1 and WHOLE_ROBOT["fit"]["gripper_geometry"] == "parts"
        scene = env.unwrapped.scene
        parts = scene.gripper_part_points()
        assert len(parts) == 3  # the hand and two fingers
        rng = np.random.default_rng(0)
        for gripper in (-1.0, 1.0):  # move the arm, open then close the fingers: the pieces follow their bodies
            for _ in range(15):
                _, _, _, _, info = env.step(np.r_[rng.uniform(-0.5, 0.5, 6), gripper])
            slots = info["ellipsoids"]
            links = WHOLE_ROBOT["fit"]["arm_links"]
            positions, rotations = scene.link_poses(links)
            for index, link in enumerate(links):
                rows = [row for row, twist in enumerate(slots["protected_twist"]) if twist == link]
                assert [slots["protected_names"][row] for row in rows] == [f"{link}#{piece}" for piece in range(pieces)]
                inside = covered(slots, rows, positions[index] + scene.link_points(link) @ rotations[index].T)
                assert inside.all(), (link, int((~inside).sum()))
            gripper_rows = [row for row, name in enumerate(slots["protected_names"]) if name.startswith("gripper#")]
            assert len(gripper_rows) == 3 * gripper_pieces
            assert all(slots["protected_twist"][row] == "ee" for row in gripper_rows)  # they ride on the end effector
            positions, rotations = scene.link_poses(tuple(parts))
            for index, (body, points) in enumerate(parts.items()):
                rows = gripper_rows[index * gripper_pieces:(index + 1) * gripper_pieces]
                inside = covered(slots, rows, positions[index] + points @ rotations[index].T)
                assert inside.all(), (body, gripper, int((~inside).sum()))
        assert np.isfinite(info["cbf"]["h_pairs"][3 * gripper_pieces + 1:]).any()  # the link pieces get rows of their own
    finally:
        env.close()


@pytest.mark.slow
def test_the_readme_main_job_shows_the_bare_expert_colliding_and_aegis_wb_not(tmp_path):
    """`python run.py` and `python run.py +filter=aegis_wb` on the default episodes (README, "Main job")."""
    from hydra import compose, initialize_config_dir

    from aegis_gym.pipeline.results import read_jsonl
    from aegis_gym.pipeline.runner import run

    outcomes = {}
    for name, extra in (("bare", []), ("aegis_wb", ["+filter=aegis_wb"])):
        with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
            cfg = compose("config", [*extra, "progress=false", "output.plots=false", f"run_dir={tmp_path / name}"])
        run(cfg)
        outcomes[name] = read_jsonl(tmp_path / name / "episodes.jsonl")
    assert len(outcomes["bare"]) == len(outcomes["aegis_wb"]) == 3
    assert all(r["collided_displacement"] and r["collision_cause"] == "carried_object" for r in outcomes["bare"])
    assert not any(r["collided_displacement"] or r["collided_contact"] for r in outcomes["aegis_wb"])
    assert all(r["success"] for r in outcomes["aegis_wb"])  # the README's CAR 100 %, TSR 100 %
    assert sum(r["success"] for r in outcomes["bare"]) < 3  # ... where the bare expert fails one


@pytest.mark.slow
def test_the_expert_clearance_ghost_run_passes_through_the_obstacle_without_moving_it():
    """spatial/0/I ep 0: the bare expert pushes the moka pot; as a ghost, its grasp goes 4 cm into it."""
    module = load_script("expert_clearance")
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite="spatial", task=0, level="I", cameras=())
    try:
        env.reset(options={"episode": 0})
        model = env.unwrapped.scene.sim.model._model
        bits = model.geom_contype.copy(), model.geom_conaffinity.copy()
        run = module.clearance_run(env, 0)
        assert (model.geom_contype == bits[0]).all() and (model.geom_conaffinity == bits[1]).all()  # restored
        again = module.clearance_run(env, 0)
    finally:
        env.close()
    assert run == again
    assert run["success"] and run["obstacle"] == "moka_pot_obstacle_1"
    assert run["lowest_m"] < -0.02 and run["steps_inside"] > 10  # through the pot ...
    assert run["obstacle_moved_m"] < 1e-3  # ... which stays where it was
    assert run["lowest_by_stage_m"]["0/1"] < 0  # at the grasp


def ghost(episode: int, success: bool, close_m: float) -> dict:
    """A ghost-run result (:func:`expert_clearance.clearance_run`'s fields that the accounting reads)."""
    return {"episode": episode, "success": success, "lowest_m": min(close_m, -0.03),
            "lowest_by_stage_m": {"0/0": 0.05, "0/1": -0.03, "0/2": close_m, "1/2": 0.05}}


def test_the_clearance_accounting_classes_every_episode_and_counts_each_runs_successes():
    module = load_script("expert_clearance")
    scenarios = [{"scenario": "spatial/0/I", "episodes": [ghost(0, True, 0.01), ghost(1, True, -0.002),
                                                           ghost(2, False, 0.05)]},
                 {"scenario": "spatial/0/II", "episodes": [ghost(0, True, 0.02)]}]
    assert [module.ghost_class(run) for run in scenarios[0]["episodes"]] == ["clear", "grasp_inside", "ghost_fails"]
    record = {"suite": "spatial", "task": 0}
    bare = [dict(record, level="I", episode=0, success=True), dict(record, level="I", episode=1, success=True),
            dict(record, level="I", episode=2, success=False), dict(record, level="II", episode=0, success=False)]
    layer = [dict(r, success=r["level"] == "I" and r["episode"] in (0, 2)) for r in bare]
    result = module.accounting(scenarios, {"bare": bare, "layer": layer})
    level_i = result["I"]
    assert level_i["episodes"] == {"clear": 1, "grasp_inside": 1, "ghost_fails": 1}
    assert level_i["successes"]["bare"] == {"clear": 1, "grasp_inside": 1, "ghost_fails": 0, "total": 2}
    assert level_i["successes"]["layer"] == {"clear": 1, "grasp_inside": 0, "ghost_fails": 1, "total": 2}
    assert [(d["episode"], d["class"], d["bare"], d["layer"]) for d in level_i["differ"]] == [
        (1, "grasp_inside", True, False), (2, "ghost_fails", False, True)]
    assert result["II"]["successes"]["layer"]["total"] == 0 and result["II"]["differ"] == []
    with pytest.raises(ValueError, match="run 'short' has no record of 1 ghost-run episodes, e.g. spatial/0/II"):
        module.accounting(scenarios, {"short": bare[:3]})


@pytest.mark.slow
def test_the_ab_benchmark_steps_two_trees_in_turn_and_prints_one_json_object(capsys):
    module = load_script("ab_stack")
    result = module.main(["--old", str(ROOT), "--new", str(ROOT), "--scenarios", "1", "--chunks", "2", "--chunk", "5",
                          "--episode-steps", "8"])
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == result
    assert result["steps"] == 10  # two chunks of five steps each, an episode restarted after eight
    for tree in ("old", "new"):
        assert result[tree]["safety_us"] > 0 and result[tree]["base_step_ms"] > 0 and 0 < result[tree]["ratio"] < 1
    assert result["ratio_change"] == pytest.approx(result["new"]["ratio"] / result["old"]["ratio"] - 1.0)


def test_the_ab_benchmark_refuses_a_path_that_is_not_a_source_tree(tmp_path, capsys):
    module = load_script("ab_stack")
    with pytest.raises(SystemExit):
        module.main(["--old", str(tmp_path), "--new", str(ROOT)])
    assert "is not a source tree (no aegis_gym/__init__.py in it)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        module.main(["--old", str(ROOT), "--new", str(ROOT), "--scenarios", "0"])
    assert "--scenarios must be >= 1" in capsys.readouterr().err
