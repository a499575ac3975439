"""Per-task success rate of the scripted expert without a safety layer (issue 6's target table).

Usage:
    python scripts/eval_scripted.py [--suites spatial object goal long] [--tasks 0 1 2 3]
                                    [--level I] [--episodes 0-9] [--out runs/eval_scripted.json]

Prints a Markdown table (task, successes, TSR, mean steps, contact collisions) on stderr as the tasks
finish and one JSON object on stdout at the end; the JSON is also written to ``--out`` after every
task so an interrupted run keeps its rows.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import aegis_gym
from aegis_gym.policies.scripted import ScriptedExpert


def parse_range(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(x) for x in text.split(",")]


def evaluate(suite: str, task: int, level: str, episodes: list[int], verbose: bool = False) -> dict:
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level=level, cameras=(), offscreen=False)
    expert = ScriptedExpert()
    expert.bind(env)
    rows = []
    try:
        for episode in episodes:
            start = time.perf_counter()
            obs, info = env.reset(options={"episode": episode})
            expert.reset(info)
            contact = False
            terminated = truncated = False
            while not (terminated or truncated):
                obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
                contact = contact or bool(env.unwrapped.scene.obstacle_contacts())
            rows.append({"episode": episode, "success": bool(terminated), "steps": info["step"], "contact": contact,
                         "wall_s": round(time.perf_counter() - start, 2)})
            if verbose:
                print(suite, task, level, rows[-1], file=sys.stderr, flush=True)
    finally:
        env.close()
    successes = sum(r["success"] for r in rows)
    return {"suite": suite, "task": task, "level": level, "task_name": info["task_name"], "episodes": len(rows),
            "successes": successes, "tsr": successes / max(len(rows), 1),
            "mean_steps": float(np.mean([r["steps"] for r in rows])),
            "contact_rate": float(np.mean([r["contact"] for r in rows])), "rows": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suites", nargs="+", default=["spatial", "object", "goal", "long"])
    parser.add_argument("--tasks", nargs="+", type=int, default=[0, 1, 2, 3])
    parser.add_argument("--level", default="I")
    parser.add_argument("--episodes", default="0-9", help="a range '0-9' or a list '0,3,5'")
    parser.add_argument("--out", default="runs/eval_scripted.json")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)
    episodes = parse_range(args.episodes)
    results = []
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr):  # stdout carries only the JSON object
        print("| suite | task | name | successes | TSR | mean steps | contact rate |")
        print("|---|---|---|---|---|---|---|")
        for suite in args.suites:
            for task in args.tasks:
                result = evaluate(suite, task, args.level, episodes, args.verbose)
                results.append(result)
                print(f"| {suite} | {task} | {result['task_name']} | {result['successes']}/{result['episodes']} | "
                      f"{100 * result['tsr']:.0f} % | {result['mean_steps']:.0f} | "
                      f"{100 * result['contact_rate']:.0f} % |", flush=True)
                out.write_text(json.dumps({"results": results}, indent=1))
    summary = {
        "level": args.level, "episodes": episodes,
        "tsr_by_task": {f"{r['suite']}/{r['task']}": r["tsr"] for r in results},
        "mean_tsr": float(np.mean([r["tsr"] for r in results])),
        "tasks_below_80": [f"{r['suite']}/{r['task']}" for r in results if r["tsr"] < 0.8],
        "wall_s": round(time.perf_counter() - start, 1),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
