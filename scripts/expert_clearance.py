"""How close the scripted expert's own path comes to the obstacle, with the obstacle a ghost for the robot.

Can a collision-free run of the expert succeed at all? This replays the bare scripted expert with
the scenario's active obstacle made a ghost for the robot (its geoms keep their contacts with the
table and the other objects but no longer with the robot's, so it never moves and never pushes the
arm aside) and measures, after every control step, the smallest distance between the robot's
collision geoms (arm and gripper) and the obstacle's (``mujoco.mj_geomDistance``; < 0 = the robot
is inside the obstacle's geometry, by that depth; distances are capped at ``DISTANCE_CAP_M``). An
episode whose ghost run passes through the obstacle cannot be done along the expert's path without
a collision: a safety layer must take the robot off that path, and the task may fail for it.

Prints one JSON object: per episode the ghost run's success, the lowest distance and the robot
geom and step where it occurred, the steps spent inside, how far the obstacle moved (≈ 0: the ghost
held), and per expert stage (``subtask/waypoint``,
:attr:`aegis_gym.policies.scripted.ScriptedExpert.stage`: 0 above the grasp, 1 grasp, 2 close,
3 lift, 4 carry, 5 place, 6 open, 7 retreat) the lowest distance.

With ``--runs`` (pipeline run directories) it also joins their ``episodes.jsonl`` to the ghost runs and
prints the ``accounting``: every episode falls in one class (:func:`ghost_class`), ``clear`` (the ghost run
succeeds and no robot geometry is inside the obstacle at a close, the only class a collision-free layer
that keeps the expert's grasps can count on), ``grasp_inside`` (it succeeds, but a close lies inside
the obstacle: only a collision buys that grasp) or ``ghost_fails`` (the ghost run fails: a task the
expert does not do, a place out of its reach, or a carried object that runs into the obstacle, which
is a ghost for the robot only); per level and run, the successes in each class; and every episode
whose outcome differs between the runs.

Usage:

    python scripts/expert_clearance.py --suite spatial --task 0 --level I --episodes 0 2 3
    python scripts/expert_clearance.py --suite spatial object goal long --task 0 1 2 3 --level I \
        --episodes 0 1 2 3 4 --runs runs/bare runs/aegis_wb     # the level I accounting of the README
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np

import aegis_gym
from aegis_gym.pipeline.results import read_jsonl
from aegis_gym.policies.scripted import ScriptedExpert

DISTANCE_CAP_M = 0.05
"""mj_geomDistance's distmax: farther pairs report this."""
CLOSE_WAYPOINT = 2
"""The expert's waypoint that closes the gripper at the grasp point (its ``stage`` is ``(subtask, 2)``)."""
GHOST_CLASSES = ("clear", "grasp_inside", "ghost_fails")


def geom_distance(model: mujoco.MjModel, data: mujoco.MjData, geom1: int, geom2: int, cap: float = DISTANCE_CAP_M) -> float:
    """Signed distance of two geoms (< 0: penetration depth), capped at ``cap``.

    MuJoCo 3.3.7's ``mj_geomDistance`` returns exactly 0 for some mesh–box pairs that are centimetres
    apart (seen on the Panda hand and the moka pot, more often the larger the distmax): a 0 is asked
    again with half the cap until the answer is not 0 (then a lower bound when it equals that cap)
    or the cap is below 1 mm.
    """
    segment = np.zeros(6)
    while True:
        distance = mujoco.mj_geomDistance(model, data, geom1, geom2, cap, segment)
        if distance != 0.0 or cap < 1e-3:
            return float(distance)
        cap /= 2.0


def ghost_obstacle(scene) -> tuple[np.ndarray, np.ndarray]:
    """Make the active obstacle's geoms collide with everything but the robot; (robot geoms, obstacle geoms).

    Call it after the reset (the episode picks the active obstacle) on a model whose contact bits are
    the original ones (:func:`clearance_run` restores them).
    """
    model = scene.sim.model._model
    kinds, names = scene.geom_owners(np.arange(model.ngeom))
    colliding = (np.asarray(model.geom_contype) | np.asarray(model.geom_conaffinity)) != 0
    robot = np.flatnonzero(colliding & np.isin(kinds, ["gripper", "arm"]))
    obstacle = np.flatnonzero(colliding & (kinds == "obstacle") & (names == scene.active_obstacle()["name"]))
    used = int(np.bitwise_or.reduce(np.concatenate([model.geom_contype[robot], model.geom_conaffinity[robot]])))
    bit = next(1 << k for k in range(31) if not used & (1 << k))  # a contact bit no robot geom has
    others = np.setdiff1d(np.flatnonzero(colliding), np.concatenate([robot, obstacle]))
    model.geom_conaffinity[others] |= bit  # they still touch the obstacle, which now collides only through `bit`
    model.geom_contype[obstacle] = bit
    model.geom_conaffinity[obstacle] = 0
    return robot, obstacle


def clearance_run(env: gym.Env, episode: int) -> dict:
    """One bare expert episode with its active obstacle a ghost: the robot-obstacle distance after every step."""
    scene = env.unwrapped.scene
    model = scene.sim.model._model
    contype, conaffinity = model.geom_contype.copy(), model.geom_conaffinity.copy()
    obs, info = env.reset(options={"episode": episode})
    robot, obstacle = ghost_obstacle(scene)
    try:
        return {"episode": episode} | _ghost_episode(env, obs, info, robot, obstacle)
    finally:
        model.geom_contype[:], model.geom_conaffinity[:] = contype, conaffinity


def _ghost_episode(env: gym.Env, obs: dict, info: dict, robot: np.ndarray, obstacle: np.ndarray) -> dict:
    scene = env.unwrapped.scene
    model, data = scene.sim.model._model, scene.sim.data._data
    start = np.array(scene.active_obstacle()["position"], dtype=np.float64)
    expert = ScriptedExpert()
    expert.bind(env)
    expert.reset(info)
    lowest = (np.inf, "", -1)
    inside = 0
    by_stage: dict[str, float] = {}
    step = 0
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        step += 1
        distance, geom = min((geom_distance(model, data, int(r), int(o)), int(r)) for r in robot for o in obstacle)
        inside += distance < 0.0
        if distance < lowest[0]:
            lowest = (distance, model.geom(geom).name, step)
        if expert.stage is not None:
            key = "/".join(map(str, expert.stage))
            by_stage[key] = min(by_stage.get(key, np.inf), round(distance, 4))
        if terminated or truncated:
            break
    return {"obstacle": scene.active_obstacle()["name"], "success": bool(info["is_success"]),
            "steps": step, "lowest_m": round(lowest[0], 4), "lowest_geom": lowest[1], "lowest_step": lowest[2],
            "steps_inside": int(inside), "lowest_by_stage_m": by_stage,
            "obstacle_moved_m": round(float(np.linalg.norm(scene.active_obstacle()["position"] - start)), 4)}


def ghost_class(run: Mapping) -> str:
    """``ghost_fails`` (the ghost run fails), ``grasp_inside`` (it succeeds, but the robot is inside the obstacle
    at a close: ``lowest_by_stage_m`` < 0 at a waypoint :data:`CLOSE_WAYPOINT`) or ``clear``."""
    if not run["success"]:
        return "ghost_fails"
    closes = [depth for stage, depth in run["lowest_by_stage_m"].items() if stage.endswith(f"/{CLOSE_WAYPOINT}")]
    return "grasp_inside" if min(closes, default=np.inf) < 0.0 else "clear"


def accounting(scenarios: Sequence[Mapping], runs: Mapping[str, Iterable[Mapping]]) -> dict:
    """Per level: each ghost class's episodes and, per run (name → its episode records), the successes in each
    class; and the episodes whose success differs between the runs (with their class). Raises ``ValueError``
    when a run lacks a ghost-run episode."""
    ghost = {(scenario["scenario"], run["episode"]): run for scenario in scenarios for run in scenario["episodes"]}
    success = {name: {(f"{r['suite']}/{r['task']}/{r['level']}", r["episode"]): bool(r["success"]) for r in records}
               for name, records in runs.items()}
    for name, outcomes in success.items():
        missing = sorted(set(ghost) - set(outcomes))
        if missing:
            raise ValueError(f"run {name!r} has no record of {len(missing)} ghost-run episodes, e.g. "
                             f"{missing[0][0]} episode {missing[0][1]}: give runs of the same episodes")
    levels: dict[str, dict] = {}
    for (scenario, episode), run in sorted(ghost.items()):
        level = levels.setdefault(scenario.rsplit("/", 1)[1], {
            "episodes": dict.fromkeys(GHOST_CLASSES, 0),
            "successes": {name: dict.fromkeys(GHOST_CLASSES, 0) for name in runs}, "differ": []})
        kind = ghost_class(run)
        level["episodes"][kind] += 1
        outcomes = {name: success[name][(scenario, episode)] for name in runs}
        for name, succeeded in outcomes.items():
            level["successes"][name][kind] += succeeded
        if len(set(outcomes.values())) > 1:
            level["differ"].append({"scenario": scenario, "episode": episode, "class": kind, **outcomes,
                                    "lowest_m": run["lowest_m"]})
    for level in levels.values():
        for counts in level["successes"].values():
            counts["total"] = sum(counts[kind] for kind in GHOST_CLASSES)
    return levels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", nargs="+", default=["spatial"])
    parser.add_argument("--task", type=int, nargs="+", default=[0])
    parser.add_argument("--level", nargs="+", default=["I"])
    parser.add_argument("--episodes", type=int, nargs="+", default=[0])
    parser.add_argument("--runs", type=Path, nargs="*", default=[],
                        help="pipeline run directories to account for (their episodes.jsonl)")
    args = parser.parse_args()
    runs = {}
    for run_dir in args.runs:
        records = read_jsonl(run_dir / "episodes.jsonl")
        if not records:
            parser.error(f"{run_dir} has no episodes.jsonl with records: give a pipeline run directory")
        runs[str(run_dir)] = records
    scenarios = []
    for suite, task, level in itertools.product(args.suite, args.task, args.level):
        env = gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level=level, cameras=())
        try:
            scenarios.append({"scenario": f"{suite}/{task}/{level}",
                              "episodes": [clearance_run(env, episode) for episode in args.episodes]})
        finally:
            env.close()
    print(json.dumps({"scenarios": scenarios, **({"accounting": accounting(scenarios, runs)} if runs else {})}))


if __name__ == "__main__":
    main()
