"""The whole-robot layer's per-step cost in two source trees, interleaved in one run: which is cheaper.

The machine's speed drifts by tens of percent within minutes (docs/benchmarks.md, "The layer's per-step
cost"), so two ``bench_stack.py`` runs minutes apart cannot resolve a change of a few percent. This runs one
episode process per tree (each imports ``aegis_gym`` and its ``aegis_wb`` preset from its own tree), both
pinned to the same core, and steps them in alternation, ``--chunk`` steps at a time, through the scripted
expert's episodes of ``bench_stack.py``'s four level II scenarios. Each step's safety-layer time (the stack
step minus its base-env step, the collision monitor excluded, as ``bench_stack.py``'s
``safety_layers_ms``) is divided by that step's base-env step, so the ratio is measured against the
machine's speed of the same moment. Code that filters the same way gives the same trajectories, so the
steps also pair up one to one. Prints one JSON object: per tree the median safety-layer time (µs), base
step (ms) and per-step ratio; ``ratio_change`` (new / old − 1 of the median ratios) and the paired median
difference (µs)::

    git worktree add /tmp/aegis-old HEAD~1           # the reference checkout
    python scripts/ab_stack.py --old /tmp/aegis-old --new .

Both trees must have their numba caches warm (``scripts/warm_kernels.py``) or the first steps compile.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPTS = Path(__file__).resolve().parent
"""This tree's scripts: ``bench_stack.py`` gives the expert episodes and the timed stack (imported only once the
tree to measure is the ``aegis_gym`` on the path, as it imports the package)."""


def _import_tree(tree: Path) -> None:
    """Make ``import aegis_gym`` load ``tree``'s package (ahead of an editable install's finder)."""
    sys.meta_path[:] = [finder for finder in sys.meta_path if "editable" not in getattr(finder, "__module__", "")
                        and "editable" not in type(finder).__module__]
    sys.path.insert(0, str(tree))


def child(tree: Path, core: int, out: Path, episode_steps: int, scenarios: int | None) -> None:
    """Step the tree's aegis_wb stack on command (``go N`` on stdin, ``end``); save (safety s, base s) per step."""
    os.sched_setaffinity(0, {core})
    _import_tree(tree)
    import gymnasium as gym
    from threadpoolctl import threadpool_limits

    import aegis_gym
    from aegis_gym.pipeline.build import safety_layers
    from aegis_gym.policies.scripted import ScriptedExpert

    if not Path(aegis_gym.__file__).resolve().is_relative_to(tree.resolve()):
        raise RuntimeError(f"imported aegis_gym from {aegis_gym.__file__}, not from {tree}")

    sys.path.append(str(SCRIPTS))
    from bench_stack import EXPERT_SCENARIOS, safe_stack

    layers = {**safety_layers(tree / "conf", "aegis_wb"), "monitor": {}}
    stacks = [safe_stack(gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level=level, cameras=()), layers)
              for suite, task, level in EXPERT_SCENARIOS[:scenarios]]
    times: list[tuple[float, float]] = []
    episode = {"index": -1, "left": 0}
    with threadpool_limits(1, user_api="blas"):
        print("ready", flush=True)
        for line in sys.stdin:
            if line.strip() == "end":
                break
            for _ in range(int(line.split()[1])):
                if episode["left"] == 0:
                    episode["index"] = (episode["index"] + 1) % len(stacks)
                    stack = stacks[episode["index"]][0]
                    obs, info = stack.reset(options={"episode": 0})
                    expert = ScriptedExpert()
                    expert.bind(stack)
                    expert.reset(info)
                    episode.update(obs=obs, info=info, expert=expert, left=episode_steps)
                stack, base, inner = stacks[episode["index"]]
                action = episode["expert"].act(episode["obs"], episode["info"])
                obs, _, terminated, truncated, info = stack.step(action)
                times.append((inner.last_step_s - base.last_step_s, base.last_step_s))
                episode.update(obs=obs, info=info, left=0 if terminated or truncated else episode["left"] - 1)
            print("ok", flush=True)
    np.save(out, np.array(times))
    for stack, _, _ in stacks:
        stack.close()


def _summary(times: np.ndarray) -> dict[str, float]:
    return {"safety_us": float(np.median(times[:, 0])) * 1e6, "base_step_ms": float(np.median(times[:, 1])) * 1e3,
            "ratio": float(np.median(times[:, 0] / times[:, 1]))}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", type=Path, required=True, help="the reference source tree (a checkout)")
    parser.add_argument("--new", type=Path, required=True, help="the source tree measured against it")
    parser.add_argument("--chunks", type=int, default=60, help="alternations (each tree steps once per chunk)")
    parser.add_argument("--chunk", type=int, default=25, help="steps per tree per chunk")
    parser.add_argument("--episode-steps", type=int, default=300, help="steps of each expert episode at most")
    parser.add_argument("--scenarios", type=int, help="only the first N of bench_stack.py's expert scenarios (default: all)")
    parser.add_argument("--core", type=int, default=max(os.sched_getaffinity(0)), help="the core both run on")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        child(args.child, args.core, args.out, args.episode_steps, args.scenarios)
        return {}
    for name in ("old", "new"):
        if not (getattr(args, name) / "aegis_gym" / "__init__.py").is_file():
            parser.error(f"--{name} {getattr(args, name)} is not a source tree (no aegis_gym/__init__.py in it)")
    if min(args.chunks, args.chunk, args.episode_steps) < 1 or (args.scenarios is not None and args.scenarios < 1):
        parser.error("--chunks, --chunk, --episode-steps and --scenarios must be >= 1")
    out_dir = Path(os.environ.get("TMPDIR", "/tmp"))
    procs, outs = {}, {}
    for name in ("old", "new"):
        outs[name] = out_dir / f"ab_stack_{os.getpid()}_{name}.npy"
        procs[name] = subprocess.Popen(
            [sys.executable, __file__, "--old", str(args.old), "--new", str(args.new), "--child",
             str(getattr(args, name)), "--out", str(outs[name]), "--core", str(args.core),
             "--episode-steps", str(args.episode_steps), *(["--scenarios", str(args.scenarios)] if args.scenarios is not None else [])],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        for name, proc in procs.items():
            if proc.stdout.readline().strip() != "ready":
                raise RuntimeError(f"the {name} tree's process failed to start (its error is above)")
        for chunk in range(args.chunks):
            for name in (("old", "new") if chunk % 2 == 0 else ("new", "old")):
                procs[name].stdin.write(f"go {args.chunk}\n")
                procs[name].stdin.flush()
                if procs[name].stdout.readline().strip() != "ok":
                    raise RuntimeError(f"the {name} tree's process stopped (its error is above)")
        for proc in procs.values():
            proc.stdin.write("end\n")
            proc.stdin.flush()
            proc.wait()
        times = {name: np.load(path) for name, path in outs.items()}
    finally:
        for proc in procs.values():
            proc.kill()
        for path in outs.values():
            path.unlink(missing_ok=True)
    paired = min(len(times["old"]), len(times["new"]))
    result = {"old": {"tree": str(args.old), **_summary(times["old"])},
              "new": {"tree": str(args.new), **_summary(times["new"])}, "steps": paired, "core": args.core}
    result["ratio_change"] = result["new"]["ratio"] / result["old"]["ratio"] - 1.0
    result["paired_median_difference_us"] = float(np.median(times["new"][:paired, 0] - times["old"][:paired, 0])) * 1e6
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
