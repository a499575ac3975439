"""Per-step cost of the AEGIS wrapper stack against the bare env, measured in the same run.

For each env the bare env and the full stack (oracle identification, segmentation grounding,
ellipsoid fit, CBF, collision monitor) start the same scenario and receive the same action
sequence; their ``step`` calls are timed one by one (resets, which include the one-off
grounding, are not), interleaved over ``--repeats`` rounds. Inside the stack a timer around the
base env also times the base env's own step, so ``layers_ms`` (stack step − its base-env step,
per step) is what the wrappers cost even though the filtered trajectory differs from the bare
one (avoiding contacts is cheaper in the toy env than pushing obstacles). Prints one JSON object:

    python scripts/bench_stack.py                 # the toy env
    python scripts/bench_stack.py --safelibero    # and SafeLIBERO spatial task 0, level II: the paper's
                                                  # layer (aegis) and the whole-robot one (aegis_wb) under
                                                  # random actions beside the obstacle, and aegis_wb driven
                                                  # by the scripted expert on four level II scenarios

``overhead_ratio`` = median ``layers_ms`` / median bare step (targets on SafeLIBERO: ≤ 0.03 for the
paper's layer, docs/design.md; ≤ 0.05 for the whole-robot layer, issue 10; the toy env's bare step is
far cheaper than a simulator's, so its ratio is large by construction); ``direct_ratio`` = median
stack step / median bare step − 1. The layers include the collision monitor, which a bare run needs too.
BLAS runs on one thread, as in the pipeline's episode processes (``--blas-threads`` to change it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from threadpoolctl import threadpool_limits

import aegis_gym
from aegis_gym.pipeline.build import safety_layers
from aegis_gym.pipeline.episode import BLAS_THREADS

# No observation cameras: the cheapest bare step (state only), so the ratio is the strictest. The
# grounding renders its own depth frames once per episode through the scene interface.
ROOT = Path(__file__).resolve().parents[1]
SAFELIBERO_KWARGS = {"suite": "spatial", "task": 0, "level": "II", "cameras": ()}
TOY_KWARGS = {"level": "II"}
STACK_LAYERS = {"grounding": {"identify": "oracle", "ground": "segmentation"}, "fit": {}, "cbf": {}, "monitor": {}}
WHOLE_ROBOT_LAYERS = {**safety_layers(ROOT / "conf", "aegis_wb"), "monitor": {}}  # what +filter=aegis_wb runs


class BaseStepTimer(gym.Wrapper):
    """Records the wall time of each inner ``step`` in ``last_step_s``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.last_step_s = 0.0

    def step(self, action):
        start = time.perf_counter()
        result = self.env.step(action)
        self.last_step_s = time.perf_counter() - start
        return result


def toy_actions(steps: int, seed: int) -> np.ndarray:
    """The bare toy env's straight-to-goal actions (through the level-II obstacle), repeated per episode."""
    env = gym.make(aegis_gym.TOY_ID, **TOY_KWARGS)
    env.reset(seed=seed, options={"episode": 0})
    actions = []
    for _ in range(steps):
        actions.append(env.unwrapped.nominal_action())
        *_, terminated, truncated, _ = env.step(actions[-1])
        if terminated or truncated:
            env.reset(seed=seed, options={"episode": 0})
    return np.array(actions)


def random_actions(steps: int, seed: int, scale: float = 0.3) -> np.ndarray:
    """Uniform(−scale, scale) motion with the gripper open, from a seeded generator."""
    actions = np.random.default_rng(seed).uniform(-scale, scale, size=(steps, 7))
    actions[:, 6] = -1.0
    return actions


def timed_run(env: gym.Env, actions: np.ndarray, seed: int, timer: BaseStepTimer | None = None) -> dict[str, Any]:
    """Step and base-env step times (s), the first reset's time (s) and the infos; untimed resets on episode end."""
    start = time.perf_counter()
    env.reset(seed=seed, options={"episode": 0})
    run = {"reset_s": time.perf_counter() - start, "step_s": np.empty(len(actions)), "base_s": np.empty(len(actions))}
    run["infos"] = []
    for i, action in enumerate(actions):
        start = time.perf_counter()
        *_, terminated, truncated, info = env.step(action)
        run["step_s"][i] = time.perf_counter() - start
        run["base_s"][i] = timer.last_step_s if timer is not None else run["step_s"][i]
        run["infos"].append(info)
        if terminated or truncated:
            env.reset(seed=seed, options={"episode": 0})
    return run


def compare(env_id: str, env_kwargs: dict[str, Any], actions: np.ndarray, seed: int, repeats: int,
            layers: dict[str, Any] = STACK_LAYERS) -> dict:
    """Interleaved bare/stack rounds on the same actions; medians over every timed step."""
    timer = BaseStepTimer(gym.make(env_id, **env_kwargs))
    bare, stack = gym.make(env_id, **env_kwargs), aegis_gym.make_safe_env(timer, **layers)
    bare_runs, stack_runs = [], []
    for _ in range(repeats):
        bare_runs.append(timed_run(bare, actions, seed))
        stack_runs.append(timed_run(stack, actions, seed, timer))
    bare.close()
    stack.close()
    bare_s = np.concatenate([run["step_s"] for run in bare_runs])
    stack_s = np.concatenate([run["step_s"] for run in stack_runs])
    layers_s = np.concatenate([run["step_s"] - run["base_s"] for run in stack_runs])
    infos = stack_runs[-1]["infos"]
    bare_ms, stack_ms, layers_ms = (float(np.median(t)) * 1e3 for t in (bare_s, stack_s, layers_s))
    return {
        "bare_step_ms": bare_ms,
        "stack_step_ms": stack_ms,
        "layers_ms": layers_ms,
        "overhead_ratio": layers_ms / bare_ms,
        "direct_ratio": stack_ms / bare_ms - 1.0,
        "bare_step_ms_mean": float(np.mean(bare_s)) * 1e3,
        "stack_step_ms_mean": float(np.mean(stack_s)) * 1e3,
        "stack_reset_ms": float(np.median([run["reset_s"] for run in stack_runs])) * 1e3,
        "cbf_solve_us_median": float(np.median([info["cbf"]["solve_us"] for info in infos])),
        "cbf_interventions": int(sum(info["cbf"]["intervened"] for info in infos)),
        "steps": int(len(actions)),
        "repeats": int(repeats),
    }


EXPERT_SCENARIOS = (("spatial", 1, "II"), ("object", 1, "II"), ("goal", 1, "II"), ("long", 2, "II"))


def expert_layers(layers: dict[str, Any], steps: int) -> dict:
    """The whole-robot stack driven by the scripted expert (the protocol's own motion: transport, grasp,
    place, near and far from the obstacle) on one episode of several level II scenarios: per step, the
    layers' own time (stack step − base-env step) against the base-env step."""
    from aegis_gym.policies.scripted import ScriptedExpert

    layers_s, base_s = [], []
    for suite, task, level in EXPERT_SCENARIOS:
        timer = BaseStepTimer(gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level=level, cameras=()))
        env = aegis_gym.make_safe_env(timer, **layers)
        obs, info = env.reset(options={"episode": 0})
        expert = ScriptedExpert()
        expert.bind(env)
        expert.reset(info)
        for _ in range(steps):
            action = expert.act(obs, info)
            start = time.perf_counter()
            obs, _, terminated, truncated, info = env.step(action)
            total = time.perf_counter() - start
            layers_s.append(total - timer.last_step_s)
            base_s.append(timer.last_step_s)
            if terminated or truncated:
                break
        env.close()
    layers_ms, base_ms = float(np.median(layers_s)) * 1e3, float(np.median(base_s)) * 1e3
    return {"scenarios": ["/".join(map(str, s)) for s in EXPERT_SCENARIOS], "steps": len(layers_s),
            "base_step_ms": base_ms, "layers_ms": layers_ms, "overhead_ratio": layers_ms / base_ms,
            "layers_ms_mean": float(np.mean(layers_s)) * 1e3}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="timed steps per round")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved bare/stack rounds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--safelibero", action="store_true", help="also SafeLIBERO spatial/0/II (needs the data pack)")
    parser.add_argument("--blas-threads", type=int, default=BLAS_THREADS,
                        help="BLAS threads (default: the pipeline's, aegis_gym.pipeline.episode.BLAS_THREADS)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        parser.error("--steps and --repeats must be >= 1")

    benches = {"toy": (aegis_gym.TOY_ID, TOY_KWARGS, toy_actions, "straight to the goal through the obstacle",
                       STACK_LAYERS)}
    if args.safelibero:
        for name, layers in (("safelibero", STACK_LAYERS), ("safelibero_whole_robot", WHOLE_ROBOT_LAYERS)):
            benches[name] = (aegis_gym.SAFELIBERO_ID, SAFELIBERO_KWARGS, random_actions,
                             "uniform(-0.3, 0.3), gripper open", layers)
    result: dict[str, Any] = {"target_overhead_ratio": 0.03, "target_overhead_ratio_whole_robot": 0.05,
                              "blas_threads": args.blas_threads}
    with contextlib.redirect_stdout(sys.stderr), threadpool_limits(args.blas_threads, user_api="blas"):
        # stdout carries only the JSON object
        for name, (env_id, env_kwargs, make_actions, description, layers) in benches.items():
            actions = make_actions(args.steps, args.seed)
            result[name] = {**compare(env_id, env_kwargs, actions, args.seed, args.repeats, layers),
                            "actions": description}
        if args.safelibero:
            result["safelibero_whole_robot_expert"] = expert_layers(WHOLE_ROBOT_LAYERS, args.steps)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
