"""Benchmark the experiment pipeline: episodes per hour with 1 and 2 workers, bare and with AEGIS.

Runs ``run(cfg)`` (the same code as ``python run.py``) into temporary run directories and prints
one JSON object: for each filter (``none``, ``aegis``) the wall time and episodes per hour with
1 and 2 worker processes, the parallel efficiency ``eph(2) / (2 · eph(1))``, and the projected
time of the full 1 600-episode protocol at the best rate.

    python scripts/bench_pipeline.py                    # SafeLIBERO, scripted expert, 6 episodes per setting
    python scripts/bench_pipeline.py --env toy --policy random --episodes 20
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from hydra import compose, initialize_config_dir

from aegis_gym.pipeline import run

ROOT = Path(__file__).resolve().parents[1]
FULL_PROTOCOL_EPISODES = 1600
FILTERS = ("none", "aegis")
WORKERS = (1, 2)


def time_run(overrides: list[str], run_dir: Path) -> tuple[float, dict]:
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", [*overrides, f"run_dir={run_dir}", "progress=false", "output.plots=false"])
    start = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr):  # stdout carries only the JSON object
        summary = run(cfg)
    return time.perf_counter() - start, summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=("safelibero", "toy"), default="safelibero")
    parser.add_argument("--policy", default="scripted")
    parser.add_argument("--episodes", type=int, default=6, help="episodes per setting (spread over the workers)")
    parser.add_argument("--horizon", type=int, default=None, help="shorter episodes (default: the env's)")
    args = parser.parse_args()
    if args.episodes < 2:
        parser.error("--episodes must be >= 2 so that both workers get work")
    suites = "[spatial]" if args.env == "safelibero" else "all"
    selection = [f"env={args.env}", f"policy={args.policy}", f"env.suites={suites}", "env.tasks=[0]",
                 "env.levels=[II]", f"env.episodes=0:{args.episodes}"]
    if args.horizon is not None:
        selection.append(f"env.horizon={args.horizon}")
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        for safety in FILTERS:
            entry: dict[str, dict | float] = {}
            for workers in WORKERS:
                overrides = [*selection, f"workers={workers}"] + ([] if safety == "none" else [f"+filter={safety}"])
                wall, summary = time_run(overrides, Path(tmp) / f"{safety}-{workers}")
                totals = summary["totals"]
                entry[f"workers_{workers}"] = {
                    "wall_s": wall,
                    "episodes": totals["episodes"],
                    "errors": totals["errors"],
                    "episodes_per_hour": 3600.0 * totals["episodes"] / wall,
                    "mean_episode_wall_s": totals["mean_wall_s"],
                    "TSR": summary["methods"][0]["cells"]["I+II"]["avg"]["TSR"],
                    "CAR": summary["methods"][0]["cells"]["I+II"]["avg"]["CAR"],
                }
            one, two = entry["workers_1"]["episodes_per_hour"], entry["workers_2"]["episodes_per_hour"]
            entry["parallel_efficiency"] = two / (2.0 * one)
            entry["projected_full_protocol_h"] = FULL_PROTOCOL_EPISODES / max(one, two)
            results[safety] = entry
    print(json.dumps({
        "benchmark": "pipeline_episodes_per_hour",
        "env": args.env,
        "policy": args.policy,
        "episodes_per_setting": args.episodes,
        "horizon": args.horizon,
        "cpu_count": os.cpu_count(),
        "results": results,
    }, indent=2))


if __name__ == "__main__":
    main()
