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
paper's layer, docs/wrappers.md; ≤ 0.05 for the whole-robot layer, issue 10; the toy env's bare step is
far cheaper than a simulator's, so its ratio is large by construction); ``direct_ratio`` = median
stack step / median bare step − 1. ``layers_ms`` includes the collision monitor, which a bare run needs
too (the pipeline measures every run with it); a second timer just inside the monitor splits it into
``safety_layers_ms`` (grounding, fit and CBF: what a filter adds to a bare run) and ``monitor_ms``, and
``safety_overhead_ratio`` = median ``safety_layers_ms`` / median bare step. The expert episodes run
``--expert-rounds`` times (the same steps each round); ``best_round`` is the round with the lowest
median, as machine noise only adds time, and ``per_round`` lists them all.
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
from aegis_gym.wrappers import CollisionMonitorWrapper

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


def safe_stack(base: gym.Env, layers: dict[str, Any]) -> tuple[gym.Env, BaseStepTimer, BaseStepTimer]:
    """``make_safe_env(base timer, **layers)`` with a second timer just inside the collision monitor (the outermost
    wrapper): returns the stack, the base env's timer and the safety layers' timer (monitor excluded)."""
    timer = BaseStepTimer(base)
    stack = aegis_gym.make_safe_env(timer, **layers)
    if not isinstance(stack, CollisionMonitorWrapper):
        raise RuntimeError(f"expected the collision monitor outermost, got {type(stack).__name__}")
    inner = stack.env = BaseStepTimer(stack.env)
    return stack, timer, inner


def timed_run(env: gym.Env, actions: np.ndarray, seed: int, timer: BaseStepTimer | None = None,
              inner: BaseStepTimer | None = None) -> dict[str, Any]:
    """Step, safety-layer (``inner``) and base-env step times (s), the first reset's time (s) and the infos; untimed
    resets on episode end."""
    start = time.perf_counter()
    env.reset(seed=seed, options={"episode": 0})
    run = {"reset_s": time.perf_counter() - start, "infos": [],
           **{key: np.empty(len(actions)) for key in ("step_s", "inner_s", "base_s")}}
    for i, action in enumerate(actions):
        start = time.perf_counter()
        *_, terminated, truncated, info = env.step(action)
        run["step_s"][i] = time.perf_counter() - start
        run["base_s"][i] = timer.last_step_s if timer is not None else run["step_s"][i]
        run["inner_s"][i] = inner.last_step_s if inner is not None else run["step_s"][i]
        run["infos"].append(info)
        if terminated or truncated:
            env.reset(seed=seed, options={"episode": 0})
    return run


def _split(runs: list[dict[str, np.ndarray]], reference_ms: float) -> dict[str, float]:
    """Median per-step times (ms) of the layers with and without the monitor, and of the monitor, over ``runs``, and
    the layers' ratios to ``reference_ms`` (the bare step)."""
    step, inner, base = (np.concatenate([run[key] for run in runs]) for key in ("step_s", "inner_s", "base_s"))
    layers_ms, safety_ms = float(np.median(step - base)) * 1e3, float(np.median(inner - base)) * 1e3
    return {"layers_ms": layers_ms, "safety_layers_ms": safety_ms, "monitor_ms": float(np.median(step - inner)) * 1e3,
            "overhead_ratio": layers_ms / reference_ms, "safety_overhead_ratio": safety_ms / reference_ms}


def _against_base(runs: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """The median base-env step (ms) over ``runs`` and :func:`_split` against it."""
    base_ms = float(np.median(np.concatenate([run["base_s"] for run in runs]))) * 1e3
    return {"base_step_ms": base_ms, **_split(runs, base_ms)}


def compare(env_id: str, env_kwargs: dict[str, Any], actions: np.ndarray, seed: int, repeats: int,
            layers: dict[str, Any] = STACK_LAYERS) -> dict:
    """Interleaved bare/stack rounds on the same actions; medians over every timed step."""
    bare = gym.make(env_id, **env_kwargs)
    stack, timer, inner = safe_stack(gym.make(env_id, **env_kwargs), layers)
    bare_runs, stack_runs = [], []
    for _ in range(repeats):
        bare_runs.append(timed_run(bare, actions, seed))
        stack_runs.append(timed_run(stack, actions, seed, timer, inner))
    bare.close()
    stack.close()
    bare_s = np.concatenate([run["step_s"] for run in bare_runs])
    stack_s = np.concatenate([run["step_s"] for run in stack_runs])
    infos = stack_runs[-1]["infos"]
    bare_ms, stack_ms = (float(np.median(t)) * 1e3 for t in (bare_s, stack_s))
    return {
        "bare_step_ms": bare_ms,
        "stack_step_ms": stack_ms,
        **_split(stack_runs, bare_ms),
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


def expert_layers(layers: dict[str, Any], steps: int, rounds: int) -> dict:
    """The whole-robot stack driven by the scripted expert (the protocol's own motion: transport, grasp,
    place, near and far from the obstacle) on one episode of several level II scenarios, ``rounds`` times (the
    episodes are deterministic: the same steps each round): per step, the layers' own time (stack step − base-env
    step, with and without the monitor) against the base-env step. The round with the lowest median is reported
    too: machine noise only ever adds time."""
    from aegis_gym.policies.scripted import ScriptedExpert

    envs = [safe_stack(gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level=level, cameras=()), layers)
            for suite, task, level in EXPERT_SCENARIOS]
    round_runs = []
    for _ in range(rounds):
        runs = []
        for env, timer, inner in envs:
            obs, info = env.reset(options={"episode": 0})
            expert = ScriptedExpert()
            expert.bind(env)
            expert.reset(info)
            run: dict[str, list[float]] = {"step_s": [], "inner_s": [], "base_s": []}
            for _ in range(steps):
                action = expert.act(obs, info)
                start = time.perf_counter()
                obs, _, terminated, truncated, info = env.step(action)
                run["step_s"].append(time.perf_counter() - start)
                run["inner_s"].append(inner.last_step_s)
                run["base_s"].append(timer.last_step_s)
                if terminated or truncated:
                    break
            runs.append({key: np.array(values) for key, values in run.items()})
        round_runs.append(runs)
    for env, _, _ in envs:
        env.close()
    every = [run for runs in round_runs for run in runs]
    per_round = [_against_base(runs) for runs in round_runs]
    return {"scenarios": ["/".join(map(str, s)) for s in EXPERT_SCENARIOS], "rounds": rounds,
            "steps": sum(len(run["step_s"]) for run in round_runs[0]), **_against_base(every),
            "best_round": min(per_round, key=lambda r: r["overhead_ratio"]), "per_round": per_round,
            "layers_ms_mean": float(np.mean(np.concatenate([run["step_s"] - run["base_s"] for run in every]))) * 1e3}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="timed steps per round")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved bare/stack rounds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--expert-rounds", type=int, default=3, help="rounds of the scripted-expert episodes")
    parser.add_argument("--safelibero", action="store_true", help="also SafeLIBERO spatial/0/II (needs the data pack)")
    parser.add_argument("--blas-threads", type=int, default=BLAS_THREADS,
                        help="BLAS threads (default: the pipeline's, aegis_gym.pipeline.episode.BLAS_THREADS)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or args.expert_rounds < 1:
        parser.error("--steps, --repeats and --expert-rounds must be >= 1")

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
            result["safelibero_whole_robot_expert"] = expert_layers(WHOLE_ROBOT_LAYERS, args.steps,
                                                                     args.expert_rounds)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
