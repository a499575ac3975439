"""Compile the safety layer's numba kernels once, so that the first run does not wait for them.

The per-step geometry, kinematics and filter rows are numba kernels cached on disk
(``__pycache__``). Each compiles on its first call: about 50 s in all on a 2-core machine, paid by
whatever runs first (``run.py``, the tests). ``scripts/setup.sh`` calls this script once; rerun it
after changing a kernel. It runs the main job's layer (``+filter=aegis_wb``, oracle perception)
for a few scripted-expert steps on the main job's scenario, which reaches every kernel the pipeline
uses (the carried object's once the expert holds the bowl), or on the toy env when the SafeLIBERO
data pack is not found (with the gripper-only ``aegis`` layer: the toy has no arm, so the arm's
kernels then compile on the first SafeLIBERO run instead).
Prints one JSON object:

    python scripts/warm_kernels.py             # SafeLIBERO if AEGIS_SAFELIBERO_ROOT points at the pack
    python scripts/warm_kernels.py --toy       # the toy env only
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym

import aegis_gym
from aegis_gym.envs import datapack
from aegis_gym.pipeline.build import safety_layers
from aegis_gym.policies.scripted import ScriptedExpert

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = {"suite": "spatial", "task": 2, "level": "II"}  # the main job's default (conf/env/safelibero.yaml)
STEPS = 70  # the expert closes on the bowl at about step 45 and carries it from there


def warm(toy: bool) -> dict:
    layers = {**safety_layers(ROOT / "conf", "aegis" if toy else "aegis_wb"), "monitor": {}}  # the toy has no arm
    start = time.perf_counter()
    if toy:
        env = aegis_gym.make_safe_env(gym.make("aegis_gym/ToyEllipsoid-v0"), **layers)
        obs, info = env.reset(seed=0)
        for _ in range(STEPS):
            obs, _, terminated, truncated, info = env.step(env.unwrapped.nominal_action())
            if terminated or truncated:
                break
    else:
        env = aegis_gym.make_safe_env(gym.make(aegis_gym.SAFELIBERO_ID, cameras=(), **SCENARIO), **layers)
        obs, info = env.reset(options={"episode": 0})
        expert = ScriptedExpert()
        expert.bind(env)
        expert.reset(info)
        for _ in range(STEPS):
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            if terminated or truncated:
                break
    env.close()
    return {"env": "toy" if toy else "safelibero " + "/".join(map(str, SCENARIO.values())),
            "seconds": round(time.perf_counter() - start, 1)}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--toy", action="store_true", help="warm on the toy env only (no data pack needed)")
    args = parser.parse_args(argv)
    toy = args.toy
    if not toy:
        try:
            datapack.resolve_data_root()
        except datapack.DataPackError as error:
            print(f"warm_kernels: {error}; warming on the toy env", file=sys.stderr)
            toy = True
    result = warm(toy)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
