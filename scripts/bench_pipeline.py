"""Benchmark the experiment pipeline: episodes per hour, projected protocol time, render on demand.

Runs ``run(cfg)`` (the same code as ``python run.py``) into temporary run directories and prints
one JSON object with two parts, each measured in this run:

- ``scripted``: the scripted expert bare and with each filter of ``--filters`` (default: the
  paper's ``aegis`` and the whole-robot ``aegis_wb``), with 1 and 2 worker processes: wall time
  and episodes per hour end to end (process start and simulator builds included, which a run of
  a few episodes cannot amortise), the mean episode wall time (reset to last step), and the
  projected wall time of the full 1 600-episode protocol, ``1600 · mean episode wall / workers``
  (per-episode cost under the measured CPU contention; the 32 one-off simulator builds per
  worker are left out). The episodes are ``--episodes`` of spatial task 0 level II at the
  suite's horizon; the protocol mixes suites (the long one has 550-step episodes).
- ``chunked_vla``: a π0.5-style client (``policy=pi05``: two cameras, 10-action chunks, 5
  executed) against an openpi-protocol websocket server this script starts on 127.0.0.1, in
  three settings: ``today`` (robosuite's own stepping, ``fast=False``, rendering every step: the
  pipeline before issue 11), ``every_step`` (the fast path, rendering every step) and
  ``on_request`` (the fast path, rendering only the steps whose observation the policy reads):
  episodes per hour of each and the ratios of ``on_request`` to the other two (target ≥ 3 over
  today's), at the suite's horizon (the server's chunks hold still, so every episode runs to it).

    python scripts/bench_pipeline.py                       # SafeLIBERO, 4 scripted episodes per setting
    python scripts/bench_pipeline.py --env toy --episodes 20 --parts scripted
    python scripts/bench_pipeline.py --parts chunked_vla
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
FILTERS = ("none", "aegis", "aegis_wb")
WORKERS = (1, 2)
VLA_SETTINGS = {
    "today": ["env.kwargs.observation_images=every_step", "+env.kwargs.fast=false"],
    "every_step": ["env.kwargs.observation_images=every_step"],
    "on_request": ["env.kwargs.observation_images=on_request"],
}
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


def rate(wall_s: float, summary: dict, workers: int) -> dict:
    totals = summary["totals"]
    return {
        "wall_s": wall_s,
        "episodes": totals["episodes"],
        "errors": totals["errors"],
        "episodes_per_hour": 3600.0 * totals["episodes"] / wall_s,
        "mean_episode_wall_s": totals["mean_wall_s"],
        "projected_full_protocol_h": FULL_PROTOCOL_EPISODES * totals["mean_wall_s"] / workers / 3600.0,
    }


def bench_scripted(args: argparse.Namespace, selection: list[str], tmp: Path) -> dict:
    results: dict[str, dict] = {}
    for safety in args.filters:
        entry: dict[str, dict | float] = {}
        for workers in WORKERS:
            overrides = [*selection, f"policy={args.policy}", f"workers={workers}"]
            overrides += [] if safety == "none" else [f"+filter={safety}"]
            wall, summary, _ = time_run(overrides, tmp / f"{safety}-{workers}")
            cell = summary["methods"][0]["cells"]["I+II"]["avg"]
            entry[f"workers_{workers}"] = rate(wall, summary, workers) | {"TSR": cell["TSR"], "CAR": cell["CAR"]}
        one, two = entry["workers_1"]["episodes_per_hour"], entry["workers_2"]["episodes_per_hour"]
        entry["parallel_efficiency"] = two / (2.0 * one)
        results[safety] = entry
    return results


def bench_chunked_vla(args: argparse.Namespace, selection: list[str], tmp: Path) -> dict:
    server = ChunkServer()
    results: dict[str, dict | float | None] = {}
    try:
        for mode, setting in VLA_SETTINGS.items():
            overrides = [*selection, "policy=pi05", "policy.host=127.0.0.1", f"policy.port={server.port}",
                         f"policy.camera_size={args.camera_size}", f"env.episodes=0:{args.vla_episodes}", *setting]
            if args.vla_horizon is not None:
                overrides.append(f"env.horizon={args.vla_horizon}")
            before = server.requests
            try:
                wall, summary, records = time_run(overrides, tmp / f"vla-{mode}")
            except Exception as error:  # noqa: BLE001 - e.g. an env without observation_images: reported
                results[mode] = {"error": f"{type(error).__name__}: {error}"}
                continue
            steps = sum(r["steps"] for r in records)
            results[mode] = rate(wall, summary, workers=1) | {
                "policy_queries": server.requests - before,
                "steps": steps,
                "rendered_steps": sum(r["rendered_steps"] for r in records),
                "ms_per_step": 1e3 * sum(r["wall_s"] for r in records) / steps if steps else None,
            }
    finally:
        server.close()
    on_request = results["on_request"]
    for reference in ("today", "every_step"):
        ok = "episodes_per_hour" in results[reference] and "episodes_per_hour" in on_request
        results[f"on_request_over_{reference}"] = (
            on_request["episodes_per_hour"] / results[reference]["episodes_per_hour"] if ok else None
        )
    results["target_over_today"] = TARGET_ON_REQUEST_SPEEDUP
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=("safelibero", "toy"), default="safelibero")
    parser.add_argument("--policy", default="scripted", help="policy of the episodes-per-hour part")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per setting (spread over the workers)")
    parser.add_argument("--horizon", type=int, default=None, help="shorter episodes (default: the env's)")
    parser.add_argument("--filters", type=lambda text: text.split(","), default=list(FILTERS),
                        help="comma-separated: none and filter configs (default: none,aegis,aegis_wb)")
    parser.add_argument("--parts", type=lambda text: text.split(","), default=["scripted", "chunked_vla"],
                        help="comma-separated parts to run: scripted, chunked_vla (the latter on SafeLIBERO only)")
    parser.add_argument("--vla-episodes", type=int, default=1, help="episodes per rendering mode")
    parser.add_argument("--vla-horizon", type=int, default=None, help="steps per chunked-VLA episode (default: the suite's)")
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
        if "scripted" in args.parts:
            report["scripted"]["results"] = bench_scripted(args, scripted_selection, Path(tmp))
        if "chunked_vla" in args.parts and args.env == "safelibero":
            report["chunked_vla"] = {
                "episodes_per_mode": args.vla_episodes, "horizon": args.vla_horizon,
                "cameras": ["agentview", "robot0_eye_in_hand"], "camera_size": args.camera_size,
                "results": bench_chunked_vla(args, selection, Path(tmp)),
            }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
