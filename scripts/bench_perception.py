"""Benchmark perception (no neural networks): grounding + ellipsoid fit time, accuracy, points per stage.

For each sampled scenario it builds the env with both depth cameras at 256², stacks
``ObstacleGroundingWrapper(identify="oracle", ground="segmentation")`` and ``EllipsoidFitWrapper``,
resets (the wrappers run once), then re-times the same stages on the frames of that state:

- ``render_ms``: ``scene.camera_frame`` for every camera (depth + segmentation) — the reference;
- ``grounding_ms``: masks → back-projection → fusion → cleaning (``masked_cloud`` + ``clean_cloud``);
- ``fit_ms``: the MVEE of the cleaned cloud (``fit_mvee``);

and measures the fitted ellipsoid against the simulator's truth: the distance from its centre to
the active obstacle's position (the body origin) and to the centre of the obstacle's collision-geom
corners, and the share of those corners (``scene.obstacle_geom_corners``) it encloses.
Prints one JSON object; targets: grounding + fit ≤ 30 ms, centre error ≤ 3 cm, ≥ 95 % corners.

    python scripts/bench_perception.py                        # SafeLIBERO: 4 suites x 2 levels x tasks 0-3
    python scripts/bench_perception.py --tasks 0 --repeats 5   # 8 scenarios
    python scripts/bench_perception.py --env toy               # the numpy toy env (no simulator)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time

import gymnasium as gym
import numpy as np

import aegis_gym  # noqa: F401 - registers the env ids
from aegis_gym.geometry import fit_mvee
from aegis_gym.perception import clean_cloud, masked_cloud
from aegis_gym.wrappers.perception import EllipsoidFitWrapper, ObstacleGroundingWrapper

SUITES = ("spatial", "object", "goal", "long")
LEVELS = ("I", "II")
CAMERAS = ("agentview", "backview")
TARGETS = {"grounding_fit_ms": 30.0, "center_error_m": 0.03, "corners_enclosed": 0.95}


def make_env(args: argparse.Namespace, suite: str, task: int, level: str) -> gym.Env:
    if args.env == "toy":
        return gym.make("aegis_gym/ToyEllipsoid-v0", task=task, level=level, scene_camera_size=args.camera_size)
    return gym.make(
        "aegis_gym/SafeLIBERO-v0",
        suite=suite,
        task=task,
        level=level,
        cameras=CAMERAS,
        camera_size=args.camera_size,
        scene_camera_size=args.camera_size,
        depth=True,
        segmentation=True,
    )


def measure(args: argparse.Namespace, suite: str, task: int, level: str, episode: int) -> dict:
    clean_options = {"keep_fraction": args.keep_fraction, "voxel_size": args.voxel_size}
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(make_env(args, suite, task, level), cameras=CAMERAS, **clean_options))
    try:
        _, info = env.reset(seed=episode, options={"episode": episode})
        scene = env.unwrapped.scene
        name = info["grounding"]["obstacle_name"]
        render, grounding, fit = [], [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            frames = [scene.camera_frame(camera, segmentation=True) for camera in CAMERAS]
            render.append((time.perf_counter() - start) * 1e3)
            start = time.perf_counter()
            cloud = masked_cloud(frames, [scene.obstacle_mask(frame, name) for frame in frames])
            cleaned = clean_cloud(cloud, scene.workspace_bounds(), **clean_options)
            grounding.append((time.perf_counter() - start) * 1e3)
            start = time.perf_counter()
            ellipsoid = fit_mvee(cleaned.points) if len(cleaned.points) else None
            fit.append((time.perf_counter() - start) * 1e3)
        corners = scene.obstacle_geom_corners(name)
        truth = np.asarray(scene.active_obstacle()["position"], dtype=np.float64)
        geom_center = (corners.min(axis=0) + corners.max(axis=0)) / 2 if len(corners) else truth
        fitted = ellipsoid is not None
        return {
            "suite": suite,
            "task": task,
            "level": level,
            "episode": episode,
            "obstacle": name,
            "status": info["grounding"]["status"],
            "stage_counts": cleaned.stage_counts,
            "render_ms": statistics.median(render),
            "grounding_ms": statistics.median(grounding),
            "fit_ms": statistics.median(fit),
            "grounding_fit_ms": statistics.median(g + f for g, f in zip(grounding, fit)),
            "wrapper_time_ms": info["grounding"]["time_ms"],
            "center_error_m": float(np.linalg.norm(ellipsoid.center - truth)) if fitted else None,
            "geom_center_error_m": float(np.linalg.norm(ellipsoid.center - geom_center)) if fitted else None,
            "corners_enclosed": float(np.mean(ellipsoid.contains(corners))) if fitted and len(corners) else 0.0,
            "semi_axes_m": ellipsoid.semi_axes.round(4).tolist() if fitted else None,
        }
    finally:
        env.close()


def summarise(rows: list[dict], key: str) -> dict:
    values = [row[key] for row in rows if row[key] is not None]
    if not values:
        return {"n": 0}
    return {"n": len(values), "mean": statistics.fmean(values), "median": statistics.median(values), "min": min(values), "max": max(values)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=("safelibero", "toy"), default="safelibero")
    parser.add_argument("--suites", nargs="+", choices=SUITES, default=list(SUITES))
    parser.add_argument("--levels", nargs="+", choices=LEVELS, default=list(LEVELS))
    parser.add_argument("--tasks", nargs="+", type=int, default=[0, 1, 2, 3])
    parser.add_argument("--episodes", nargs="+", type=int, default=[0], help="init-state rows per scenario")
    parser.add_argument("--repeats", type=int, default=10, help="timed repetitions per scenario (median kept)")
    parser.add_argument("--camera-size", type=int, default=256)
    parser.add_argument("--keep-fraction", type=float, default=0.8)
    parser.add_argument("--voxel-size", type=float, default=None)
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    suites = ["toy"] if args.env == "toy" else args.suites
    tasks = [t for t in args.tasks if t in (0, 1)] if args.env == "toy" else args.tasks
    with contextlib.redirect_stdout(sys.stderr):  # stdout carries only the JSON object
        rows = [
            measure(args, suite, task, level, episode)
            for suite in suites
            for level in args.levels
            for task in tasks
            for episode in args.episodes
        ]
    summary = {key: summarise(rows, key) for key in (*TARGETS, "render_ms", "grounding_ms", "fit_ms", "geom_center_error_m")}
    stages = {stage: statistics.fmean(row["stage_counts"][stage] for row in rows) for stage in rows[0]["stage_counts"]}
    report = {
        "benchmark": "perception",
        "env": args.env,
        "cameras": list(CAMERAS),
        "camera_size": args.camera_size,
        "identify": "oracle",
        "ground": "segmentation",
        "keep_fraction": args.keep_fraction,
        "voxel_size": args.voxel_size,
        "scenarios": len(rows),
        "summary": summary,
        "mean_points_per_stage": stages,
        "targets": TARGETS,
        "meets_targets": {
            "grounding_fit_ms": summary["grounding_fit_ms"].get("median", np.inf) <= TARGETS["grounding_fit_ms"],
            "center_error_m": summary["center_error_m"].get("max", np.inf) <= TARGETS["center_error_m"],
            "corners_enclosed": summary["corners_enclosed"].get("mean", 0.0) >= TARGETS["corners_enclosed"],
        },
        "rows": rows,
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
