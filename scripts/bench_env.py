"""SafeLIBERO env timings: build, reset, and step with and without cameras. Prints one JSON object.

Usage: python scripts/bench_env.py [--suite spatial --task 0 --level II --steps 40 --resets 3]

Step configurations, measured in the same run on the same scenario and actions:
``state_only`` (no cameras), ``rgbd_2x128_shadows_on`` and ``rgbd_2x128_shadows_off`` (agentview +
wrist, RGB + depth at 128²). Ratios are relative to ``state_only``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import gymnasium as gym
import numpy as np

import aegis_gym

CONFIGS = {
    "state_only": dict(cameras=()),
    "rgbd_2x128_shadows_on": dict(cameras=("agentview", "robot0_eye_in_hand"), camera_size=128, depth=True,
                                  shadows=True, reflections=True),
    "rgbd_2x128_shadows_off": dict(cameras=("agentview", "robot0_eye_in_hand"), camera_size=128, depth=True),
}


def measure(scenario: dict, kwargs: dict, steps: int, resets: int, actions: np.ndarray) -> dict:
    start = time.perf_counter()
    env = gym.make(aegis_gym.SAFELIBERO_ID, **scenario, **kwargs)
    env.unwrapped.scene  # build
    build_s = time.perf_counter() - start
    reset_s = []
    for episode in range(resets):
        start = time.perf_counter()
        env.reset(options={"episode": episode})
        reset_s.append(time.perf_counter() - start)
    step_s = []
    for action in actions[:steps]:
        start = time.perf_counter()
        env.step(action)
        step_s.append(time.perf_counter() - start)
    env.close()
    step_median = statistics.median(step_s)
    return {"build_s": round(build_s, 3), "reset_s": round(statistics.median(reset_s), 3),
            "step_ms_median": round(1e3 * step_median, 2), "steps_per_s": round(1.0 / step_median, 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--level", default="II")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--resets", type=int, default=3)
    args = parser.parse_args(argv)
    scenario = dict(suite=args.suite, task=args.task, level=args.level)
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(args.steps, 7))
    results = {name: measure(scenario, kwargs, args.steps, args.resets, actions) for name, kwargs in CONFIGS.items()}
    base = results["state_only"]["step_ms_median"]
    out = {
        "scenario": scenario, "steps": args.steps, "load_average_1min": round(os.getloadavg()[0], 2),
        **results,
        "step_ratio_vs_state_only": {name: round(r["step_ms_median"] / base, 2) for name, r in results.items()},
        "shadows_off_speedup": round(results["rgbd_2x128_shadows_on"]["step_ms_median"]
                                     / results["rgbd_2x128_shadows_off"]["step_ms_median"], 2),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
