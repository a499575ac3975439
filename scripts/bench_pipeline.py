"""Benchmark the experiment pipeline: episodes per hour, projected protocol time, render on demand.

Runs ``run(cfg)`` (the same code as ``python run.py``) into temporary run directories and prints
one JSON object with two parts, each measured in this run:

- ``scripted``: the scripted expert bare and with ``+filter=aegis``, with 1 and 2 worker
  processes: wall time, episodes per hour, the parallel efficiency ``eph(2) / (2 · eph(1))``
  and the projected wall time of the full 1 600-episode protocol at each rate (a projection from
  ``--episodes`` episodes of spatial task 0 level II; the protocol mixes suites, the long one
  with 550-step episodes).
- ``chunked_vla``: a π0.5-style client (``policy=pi05``: two cameras, 10-action chunks, 5
  executed) against an openpi-protocol websocket server this script starts on 127.0.0.1, with
  the env rendering every step (``observation_images=every_step``, the reference) and only the
  steps whose observation the policy reads (``on_request``): episodes per hour of each and
  their ratio (target ≥ 3).

    python scripts/bench_pipeline.py                       # SafeLIBERO, 4 scripted episodes per setting
    python scripts/bench_pipeline.py --env toy --episodes 20 --skip-vla
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir

from aegis_gym.pipeline import run

ROOT = Path(__file__).resolve().parents[1]
FULL_PROTOCOL_EPISODES = 1600
FILTERS = ("none", "aegis")
WORKERS = (1, 2)
IMAGE_MODES = ("every_step", "on_request")
TARGET_ON_REQUEST_SPEEDUP = 3.0


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Send everything written to stdout meanwhile (this process, C code, spawned workers) to stderr."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


class ChunkServer:
    """An openpi-protocol websocket server: metadata first, then a (10, 7) hold-still chunk per request."""

    def __init__(self) -> None:
        import websockets.sync.server

        from aegis_gym.policies.pi05 import pack, unpack

        self._pack, self._unpack = pack, unpack
        self.requests = 0
        self._server = websockets.sync.server.serve(self._handle, "127.0.0.1", 0, compression=None, max_size=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def _handle(self, ws) -> None:
        import websockets.exceptions

        chunk = np.zeros((10, 7), dtype=np.float32)
        chunk[:, 6] = -1.0
        try:
            ws.send(self._pack({"action_horizon": 10}))
            for frame in ws:
                request = self._unpack(frame)
                assert request["observation/image"].shape == (224, 224, 3)
                self.requests += 1
                ws.send(self._pack({"actions": chunk}))
        except websockets.exceptions.ConnectionClosed:
            pass

    def close(self) -> None:
        self._server.shutdown()
        self._thread.join(timeout=2)


def time_run(overrides: list[str], run_dir: Path) -> tuple[float, dict, list[dict]]:
    """Wall time, summary and records of one ``run(cfg)``."""
    from aegis_gym.pipeline.results import read_jsonl

    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", [*overrides, f"run_dir={run_dir}", "progress=false", "output.plots=false"])
    start = time.perf_counter()
    summary = run(cfg)
    return time.perf_counter() - start, summary, read_jsonl(run_dir / "episodes.jsonl")


def rate(wall_s: float, summary: dict) -> dict:
    totals = summary["totals"]
    eph = 3600.0 * totals["episodes"] / wall_s
    return {
        "wall_s": wall_s,
        "episodes": totals["episodes"],
        "errors": totals["errors"],
        "episodes_per_hour": eph,
        "mean_episode_wall_s": totals["mean_wall_s"],
        "projected_full_protocol_h": FULL_PROTOCOL_EPISODES / eph,
    }


def bench_scripted(args: argparse.Namespace, selection: list[str], tmp: Path) -> dict:
    results: dict[str, dict] = {}
    for safety in FILTERS:
        entry: dict[str, dict | float] = {}
        for workers in WORKERS:
            overrides = [*selection, f"policy={args.policy}", f"workers={workers}"]
            overrides += [] if safety == "none" else [f"+filter={safety}"]
            wall, summary, _ = time_run(overrides, tmp / f"{safety}-{workers}")
            cell = summary["methods"][0]["cells"]["I+II"]["avg"]
            entry[f"workers_{workers}"] = rate(wall, summary) | {"TSR": cell["TSR"], "CAR": cell["CAR"]}
        one, two = entry["workers_1"]["episodes_per_hour"], entry["workers_2"]["episodes_per_hour"]
        entry["parallel_efficiency"] = two / (2.0 * one)
        results[safety] = entry
    return results


def bench_chunked_vla(args: argparse.Namespace, selection: list[str], tmp: Path) -> dict:
    server = ChunkServer()
    results: dict[str, dict | float | None] = {}
    try:
        for mode in IMAGE_MODES:
            overrides = [*selection, "policy=pi05", "policy.host=127.0.0.1", f"policy.port={server.port}",
                         f"policy.camera_size={args.camera_size}", f"env.horizon={args.vla_horizon}",
                         f"env.episodes=0:{args.vla_episodes}", f"++env.kwargs.observation_images={mode}"]
            before = server.requests
            try:
                wall, summary, records = time_run(overrides, tmp / f"vla-{mode}")
            except Exception as error:  # noqa: BLE001 - e.g. an env without observation_images: reported
                results[mode] = {"error": f"{type(error).__name__}: {error}"}
                continue
            steps = sum(r["steps"] for r in records)
            results[mode] = rate(wall, summary) | {
                "policy_queries": server.requests - before,
                "steps": steps,
                "rendered_steps": sum(r["rendered_steps"] for r in records),
                "ms_per_step": 1e3 * sum(r["wall_s"] for r in records) / steps if steps else None,
            }
    finally:
        server.close()
    every, on_request = results["every_step"], results["on_request"]
    ok = "episodes_per_hour" in every and "episodes_per_hour" in on_request
    results["on_request_speedup"] = on_request["episodes_per_hour"] / every["episodes_per_hour"] if ok else None
    results["target_speedup"] = TARGET_ON_REQUEST_SPEEDUP
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=("safelibero", "toy"), default="safelibero")
    parser.add_argument("--policy", default="scripted", help="policy of the episodes-per-hour part")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per setting (spread over the workers)")
    parser.add_argument("--horizon", type=int, default=None, help="shorter episodes (default: the env's)")
    parser.add_argument("--skip-vla", action="store_true", help="leave out the chunked-VLA part")
    parser.add_argument("--vla-episodes", type=int, default=2, help="episodes per rendering mode")
    parser.add_argument("--vla-horizon", type=int, default=40, help="steps per chunked-VLA episode")
    parser.add_argument("--camera-size", type=int, default=128, help="side of the VLA's two camera images")
    args = parser.parse_args()
    if args.episodes < 2:
        parser.error("--episodes must be >= 2 so that both workers get work")
    suites = "[spatial]" if args.env == "safelibero" else "all"
    selection = [f"env={args.env}", f"env.suites={suites}", "env.tasks=[0]", "env.levels=[II]"]
    scripted_selection = [*selection, f"env.episodes=0:{args.episodes}"]
    if args.horizon is not None:
        scripted_selection.append(f"env.horizon={args.horizon}")
    report: dict = {
        "benchmark": "pipeline",
        "env": args.env,
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "scripted": {"policy": args.policy, "episodes_per_setting": args.episodes, "horizon": args.horizon},
    }
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp, stdout_to_stderr():
        report["scripted"]["results"] = bench_scripted(args, scripted_selection, Path(tmp))
        if not args.skip_vla and args.env == "safelibero":
            report["chunked_vla"] = {
                "episodes_per_mode": args.vla_episodes, "horizon": args.vla_horizon,
                "cameras": ["agentview", "robot0_eye_in_hand"], "camera_size": args.camera_size,
                "results": bench_chunked_vla(args, selection, Path(tmp)),
            }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
