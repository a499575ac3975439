"""Benchmark of the safety core: CBF filter steps, the bounded multi-row QP, MVEE, each against a generic reference.

Prints ONE JSON object.

- Filter, gripper only: per-step wall time called in a tight loop on one state where it
  intervenes every call (warm caches: the number the ≤ 10 µs target refers to) and over kinematic
  rollouts in which a nominal controller drives through the obstacles (all steps, and the steps
  where the filter intervened; other work between calls leaves caches cold, so these run slower);
  on the intervening steps the same QP is also built and solved per step with cvxpy + OSQP and
  with qpsolvers + DAQP in the paper's coordinates (:mod:`aegis_gym.cbf.reference`).
- Bounded 8-row QP: 4 protected ellipsoids (random twist maps and drift) × 2 obstacles, all
  close, nominal actions in the box; the filter's QP stage (``FilterReport.qp_us``: assembly from
  the rows, the solve, any reduction or fallback) on the steps where it intervened, against
  cvxpy + OSQP and cvxpy + Clarabel solving the same problem (box, virtual-rate bound and fallback
  included), with the largest difference of the applied actions (the ≤ 30 µs target).
- Whole-robot step: 6 protected bodies (gripper, carried object, 4 links with twist maps and
  drift) × 2 obstacles: building the :class:`ProtectedEllipsoid` objects from frame poses, and the
  filter step (rows + QP + virtual states).
- MVEE: ``fit_mvee`` against the cvxpy log-det reference on the same clouds (noisy box surfaces,
  like a depth scan).

Usage: ``python scripts/bench_safety.py [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from aegis_gym.cbf import EllipsoidCBF, ProtectedEllipsoid, barrier
from aegis_gym.cbf.reference import ReferencePair, reference_qp
from aegis_gym.geometry import Ellipsoid, axis_angle_to_matrix, contact_function, fit_mvee, matrix_to_quat
from aegis_gym.geometry.mvee import mvee_reference

GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])
FILTER_TARGET_US = 10.0
MULTI_ROW_TARGET_US = 30.0
MVEE_TARGET_MS = 3.0
LINKS = ("link4", "link5", "link6", "link7")


def percentiles(samples_s: list[float], scale: float, blocks: int = 1) -> dict[str, float]:
    """median / p99 / min of the samples; with ``blocks`` > 1 also the smallest per-block median.

    The machine is shared, so other processes inflate whole stretches of a run; the best
    block's median estimates the uncontended cost (consecutive samples, nothing discarded inside).
    """
    values = np.asarray(samples_s) * scale
    stats = {"median": round(float(np.median(values)), 3), "p99": round(float(np.percentile(values, 99)), 3),
             "min": round(float(values.min()), 3), "n": int(values.size)}
    if blocks > 1:
        stats["best_block_median"] = round(float(min(np.median(part) for part in np.array_split(values, blocks))), 3)
    return stats


def rollouts(mode: str, obstacle_count: int, episodes: int, rng: np.random.Generator) -> tuple[list[float], list]:
    """Run the filter in its kinematic model; return every step's time and the intervening states."""
    times, active_states = [], []
    for _ in range(episodes):
        cbf = EllipsoidCBF(mode=mode)
        position = np.array([0.0, 0.0, 1.0])
        rotation = axis_angle_to_matrix(rng.normal(size=3) * 0.5) @ GRIPPER_DOWN
        goal = np.array([0.6, 0.0, 1.0]) + rng.normal(size=3) * 0.05
        obstacles = [Ellipsoid(center=position + (goal - position) * rng.uniform(0.4, 0.6) + rng.normal(size=3) * 0.03,
                               rotation=axis_angle_to_matrix(rng.normal(size=3)), semi_axes=rng.uniform(0.02, 0.08, 3))
                     for _ in range(obstacle_count)]
        for _ in range(60):
            action = np.concatenate([np.clip(3.0 * (goal - position), -1.0, 1.0), rng.uniform(-0.2, 0.2, 3), [-1.0]])
            quat = matrix_to_quat(rotation)
            z_before = cbf.virtual_states
            start = time.perf_counter()
            safe, report = cbf.filter(action, position, quat, obstacles)
            times.append(time.perf_counter() - start)
            if report.intervened and report.feasible and z_before.shape == (1, obstacle_count, 3):
                active_states.append((times[-1], action, position, quat, obstacles, z_before, cbf))
            position = position + cbf.dt * safe[:3]
            rotation = axis_angle_to_matrix(cbf.dt * safe[3:6]) @ rotation
    return times, active_states


def hot_loop_times(mode: str, obstacle_count: int, repeats: int) -> tuple[list[float], float]:
    """The filter called repeatedly on one state that stays active (warm caches).

    The EE pushes at full speed into obstacles 1 cm away whose centres line up with the EE
    ellipsoid's, so z starts at its optimum and every call projects. Returns times and the
    share of calls that intervened (1.0 expected).
    """
    position, quat = np.array([0.0, 0.0, 0.92]), matrix_to_quat(GRIPPER_DOWN)  # EE ellipsoid centred at z = 1.0
    directions = [np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.0]),
                  np.array([0.0, 0.0, -1.0])][:obstacle_count]
    reach = {0: 0.06, 1: 0.12, 2: 0.12, 3: 0.11}  # EE semi-axis along each direction
    obstacles = [Ellipsoid.sphere(np.array([0.0, 0.0, 1.0]) + direction * (reach[index] + 0.01 + 0.05), 0.05)
                 for index, direction in enumerate(directions)]
    action = np.concatenate([directions[0], np.zeros(3), [-1.0]])
    cbf = EllipsoidCBF(mode=mode)
    times, intervened = [], 0
    for _ in range(repeats):
        start = time.perf_counter()
        _, report = cbf.filter(action, position, quat, obstacles)
        times.append(time.perf_counter() - start)
        intervened += report.intervened
    return times, intervened / repeats


def reference_times(states: list, mode: str, backend: str, limit: int) -> list[float]:
    """Per-step time of building and solving the paper's QP from scratch (barrier evaluation included)."""
    times = []
    for _, action, position, quat, obstacles, z_before, cbf in states[:limit]:
        start = time.perf_counter()
        ee = cbf.ee_ellipsoid(position, quat)
        pairs = [ReferencePair(barrier(ee, obstacle, z, pivot=position), z)
                 for obstacle, z in zip(obstacles, z_before[0])]
        try:
            reference_qp(action, ee.rotation, pairs, mode=mode, backend=backend)
        except RuntimeError:  # qpsolvers found no answer on a step the filter solved: not timed
            continue
        times.append(time.perf_counter() - start)
    return times


def random_body(name: str, center: np.ndarray, rng: np.random.Generator, *, linked: bool) -> ProtectedEllipsoid:
    """A protected ellipsoid near ``center``; ``linked`` gives it an arm link's twist map and posture drift."""
    ellipsoid = Ellipsoid(center=center, rotation=axis_angle_to_matrix(rng.normal(size=3)),
                          semi_axes=rng.uniform(0.03, 0.08, 3))
    twist_map = np.eye(6) * rng.uniform(0.3, 1.0) + rng.normal(scale=0.2, size=(6, 6)) if linked else None
    drift = rng.normal(scale=0.05, size=6) if linked else None
    return ProtectedEllipsoid(name, ellipsoid, rng.normal(scale=0.1, size=3), twist_map, drift)


def close_obstacles(bodies: list[ProtectedEllipsoid], count: int, rng: np.random.Generator) -> list[Ellipsoid]:
    """``count`` obstacles among the bodies, each disjoint from all of them (gaps of a few centimetres)."""
    obstacles = []
    while len(obstacles) < count:
        center = np.mean([body.ellipsoid.center for body in bodies], axis=0) + rng.normal(scale=0.08, size=3)
        candidate = Ellipsoid(center=center, rotation=axis_angle_to_matrix(rng.normal(size=3)),
                              semi_axes=rng.uniform(0.03, 0.08, 3))
        if all(contact_function(body.ellipsoid, candidate) > 1.0 for body in bodies):
            obstacles.append(candidate)
    return obstacles


def bench_multi_row(quick: bool, rng: np.random.Generator) -> dict:
    """The 8-row bounded QP (4 protected × 2 obstacles), the filter against cvxpy on the same problems."""
    problems = 40 if quick else 300
    reference_limit = 20 if quick else 100
    results = {}
    for mode in ("full", "translational"):
        qp_times, step_times, rows_used, fallbacks, cases = [], [], [], 0, []
        while len(cases) < problems:
            spine = rng.normal(scale=0.05, size=3)
            bodies = [random_body(f"body{index}", spine + rng.normal(scale=0.12, size=3), rng, linked=index > 0)
                      for index in range(4)]
            obstacles = close_obstacles(bodies, 2, rng)
            cbf = EllipsoidCBF(mode=mode)
            cbf.filter_protected(np.zeros(7), bodies, obstacles)  # z set and one climb step taken
            action = np.concatenate([rng.uniform(-1.0, 1.0, 6), [-1.0]])
            for _ in range(5):  # repeated calls on the same problem (z moves a little each time)
                z_before = cbf.virtual_states
                safe, report = cbf.filter_protected(action, bodies, obstacles)
            if report.solver == "none":
                continue
            qp_times.append(report.qp_us * 1e-6)
            step_times.append(report.solve_us * 1e-6)
            rows_used.append(report.rows_used)
            fallbacks += not report.feasible
            cases.append((action, bodies, obstacles, z_before, safe))
        timings = {"osqp": [], "clarabel": []}
        differences = {"osqp": [], "clarabel": []}
        for action, bodies, obstacles, z_before, safe in cases[:reference_limit]:
            for backend in timings:
                start = time.perf_counter()
                pairs = [ReferencePair(barrier(body.ellipsoid, obstacle, z_before[k, j],
                                               pivot=body.ellipsoid.center - body.lever), z_before[k, j],
                                       body.twist_map, body.drift)
                         for k, body in enumerate(bodies) for j, obstacle in enumerate(obstacles)]
                expected = reference_qp(action, np.eye(3), pairs, mode=mode, backend=backend)
                timings[backend].append(time.perf_counter() - start)
                differences[backend].append(float(np.abs(expected.action - safe).max()))
        qp_stats = percentiles(qp_times, 1e6, blocks=5)
        results[mode] = {
            "rows": 8,
            "filter_qp_us": qp_stats,
            "filter_step_us": percentiles(step_times, 1e6),
            "rows_used_median": float(np.median(rows_used)),
            "fallback_share": round(fallbacks / len(cases), 3),
            "cvxpy_osqp_us": percentiles(timings["osqp"], 1e6),
            "cvxpy_clarabel_us": percentiles(timings["clarabel"], 1e6),
            "max_action_difference_vs_osqp": max(differences["osqp"]),
            "max_action_difference_vs_clarabel": max(differences["clarabel"]),
            "speedup_vs_cvxpy_clarabel": round(float(np.median(timings["clarabel"])) * 1e6 / qp_stats["median"], 1),
        }
    return results


def bench_whole_robot(quick: bool, rng: np.random.Generator) -> dict:
    """6 protected bodies × 2 obstacles per step: building the bodies from poses, then the filter."""
    steps = 300 if quick else 3000
    position, rotation = np.array([0.0, 0.0, 1.0]), GRIPPER_DOWN
    cbf = EllipsoidCBF(mode="full")
    gripper_local = Ellipsoid(center=cbf.ee_offset, rotation=np.eye(3), semi_axes=cbf.ee_semi_axes)
    carried_local = Ellipsoid.sphere([0.0, 0.0, 0.15], 0.05)
    link_locals = [Ellipsoid(center=[0.0, 0.0, 0.05], rotation=np.eye(3), semi_axes=[0.05, 0.05, 0.1]) for _ in LINKS]
    link_offsets = [np.array([-0.1 * (index + 1), 0.0, 0.1 * (index + 1)]) for index in range(len(LINKS))]
    twist_maps = [np.eye(6) * (0.8 - 0.15 * index) + rng.normal(scale=0.1, size=(6, 6)) for index in range(len(LINKS))]
    obstacles = [Ellipsoid.sphere([0.25, 0.0, 1.05], 0.06), Ellipsoid.sphere([-0.1, 0.15, 1.3], 0.06)]
    build_times, filter_times, total_times, interventions = [], [], [], 0
    goal = np.array([0.45, 0.05, 1.0])
    for step in range(steps):
        if step % 100 == 0:
            position, rotation = np.array([0.0, 0.0, 1.0]) + rng.normal(scale=0.02, size=3), GRIPPER_DOWN
            cbf.reset()
        action = np.concatenate([np.clip(3.0 * (goal - position), -1.0, 1.0), rng.uniform(-0.3, 0.3, 3), [1.0]])
        quat = matrix_to_quat(rotation)
        start = time.perf_counter()
        bodies = [ProtectedEllipsoid.attached("gripper", gripper_local, position, quat),
                  ProtectedEllipsoid.attached("carried_object", carried_local, position, quat)]
        for name, local, offset, twist_map in zip(LINKS, link_locals, link_offsets, twist_maps):
            bodies.append(ProtectedEllipsoid.attached(name, local, position + offset, quat, twist_map,
                                                      np.full(6, 0.01)))
        built = time.perf_counter()
        safe, report = cbf.filter_protected(action, bodies, obstacles)
        done = time.perf_counter()
        build_times.append(built - start)
        filter_times.append(done - built)
        total_times.append(done - start)
        interventions += report.intervened
        position = position + cbf.dt * safe[:3]
        rotation = axis_angle_to_matrix(cbf.dt * safe[3:6]) @ rotation
    return {
        "protected": 6,
        "obstacles": 2,
        "build_bodies_us": percentiles(build_times, 1e6),
        "filter_step_us": percentiles(filter_times, 1e6, blocks=5),
        "total_us": percentiles(total_times, 1e6, blocks=5),
        "intervening_share": round(interventions / steps, 3),
    }


def box_surface_cloud(count: int, rng: np.random.Generator) -> np.ndarray:
    """Points on the faces of a rotated 8×6×20 cm box with 1 mm noise (a depth-scan stand-in)."""
    unit = rng.uniform(-1.0, 1.0, size=(count, 3))
    face = rng.integers(0, 3, size=count)
    unit[np.arange(count), face] = np.sign(unit[np.arange(count), face])
    points = unit * [0.04, 0.03, 0.10] + rng.normal(scale=1e-3, size=(count, 3))
    return points @ axis_angle_to_matrix(rng.normal(size=3)).T + [0.5, 0.1, 0.9]


def bench_filter(quick: bool, rng: np.random.Generator) -> dict:
    episodes = 10 if quick else 60
    reference_limit = 30 if quick else 150
    results = {}
    for mode in ("full", "translational"):
        for count in (1, 4):
            times, states = rollouts(mode, count, episodes, rng)
            active_times = [state[0] for state in states]
            loop_times, loop_share = hot_loop_times(mode, count, 500 if quick else 5000)
            cvxpy_times = reference_times(states, mode, "osqp", reference_limit // 3)
            qpsolvers_times = reference_times(states, mode, "qpsolvers", reference_limit)
            filter_active = percentiles(active_times, 1e6)
            cvxpy_stats, qpsolvers_stats = percentiles(cvxpy_times, 1e6), percentiles(qpsolvers_times, 1e6)
            results[f"{mode}_{count}_obstacle{'s' if count > 1 else ''}"] = {
                "filter_hot_loop_us": percentiles(loop_times, 1e6, blocks=10),
                "hot_loop_intervening_share": round(loop_share, 3),
                "filter_all_steps_us": percentiles(times, 1e6),
                "filter_intervening_steps_us": filter_active,
                "intervening_share": round(len(states) / len(times), 3),
                "cvxpy_osqp_per_step_us": cvxpy_stats,
                "qpsolvers_daqp_per_step_us": qpsolvers_stats,
                "speedup_vs_cvxpy_osqp": round(cvxpy_stats["median"] / filter_active["median"], 1),
                "speedup_vs_qpsolvers_daqp": round(qpsolvers_stats["median"] / filter_active["median"], 1),
            }
    return results


def bench_mvee(quick: bool, rng: np.random.Generator) -> dict:
    results = {}
    for count in (1000, 5000, 20000):
        points = box_surface_cloud(count, rng)
        repeats = 5 if quick else 30
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            ellipsoid = fit_mvee(points)
            times.append(time.perf_counter() - start)
        reference_repeats = 1 if quick or count > 1000 else 3
        reference_times_s = []
        for _ in range(reference_repeats):
            start = time.perf_counter()
            reference = mvee_reference(points)
            reference_times_s.append(time.perf_counter() - start)
        fit_stats = percentiles(times, 1e3, blocks=5)
        results[str(count)] = {
            "fit_mvee_ms": fit_stats,
            "cvxpy_logdet_ms": percentiles(reference_times_s, 1e3),
            "speedup": round(float(np.median(reference_times_s) * 1e3 / fit_stats["median"]), 1),
            "volume_ratio": float(ellipsoid.volume / reference.volume),
            "all_points_enclosed": bool(ellipsoid.contains(points).all()),
        }
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer rollouts and repeats (a smoke run)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    filter_results = bench_filter(args.quick, rng)
    multi_row_results = bench_multi_row(args.quick, rng)
    whole_robot_results = bench_whole_robot(args.quick, rng)
    mvee_results = bench_mvee(args.quick, rng)
    eight_rows = [multi_row_results[mode]["filter_qp_us"] for mode in ("full", "translational")]
    one_obstacle = [filter_results[f"{mode}_1_obstacle"]["filter_hot_loop_us"] for mode in ("full", "translational")]
    mvee_5000 = mvee_results["5000"]["fit_mvee_ms"]
    report = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "load_average_1min": round(os.getloadavg()[0], 2)},
        "filter": filter_results,
        "multi_row_8": multi_row_results,
        "whole_robot_step": whole_robot_results,
        "mvee": mvee_results,
        "targets": {
            "filter_one_obstacle_median_us": FILTER_TARGET_US,
            "filter_one_obstacle_worst_mode_median_us": max(stats["median"] for stats in one_obstacle),
            "filter_one_obstacle_worst_mode_best_block_median_us": max(stats["best_block_median"]
                                                                       for stats in one_obstacle),
            "filter_one_obstacle_met": bool(max(stats["median"] for stats in one_obstacle) <= FILTER_TARGET_US),
            "multi_row_8_median_us": MULTI_ROW_TARGET_US,
            "multi_row_8_worst_mode_median_us": max(stats["median"] for stats in eight_rows),
            "multi_row_8_worst_mode_best_block_median_us": max(stats["best_block_median"] for stats in eight_rows),
            "multi_row_8_met": bool(max(stats["median"] for stats in eight_rows) <= MULTI_ROW_TARGET_US),
            "mvee_5000_points_median_ms": MVEE_TARGET_MS,
            "mvee_5000_points_measured_median_ms": mvee_5000["median"],
            "mvee_5000_points_best_block_median_ms": mvee_5000["best_block_median"],
            "mvee_5000_points_met": bool(mvee_5000["median"] <= MVEE_TARGET_MS),
        },
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
