"""Check the whole-robot row model in the simulator: predicted ḣ against the measured change of h.

For every protected ellipsoid (the gripper, the forearm/wrist links robot0_link4..7) against the
scenario's active obstacle, along random OSC_POSE steps: h and its gradient g = [η, ζ + ℓ×η]
(docs/design.md) at step t with the virtual vector z held at its maximising direction, the
predicted rate ḣ = g·(T ξ + d) with the link's twist map T = J_L J⁺, its posture drift d and the
end-effector twist ξ, and the measured rate (h(t+1) − h(t)) / dt with the same z. Four comparisons:

- ``substep``: ξ = the EE twist measured at t, against the change of h over one physics substep
  (2 ms, the simulator state restored afterwards) — the row structure itself (gradients, levers,
  T, drift), free of the discretisation of a control step;
- ``step``: ξ = the EE's mean twist over the control step (its displacement and rotation from t to
  t+1, over 50 ms), against the change of h over that step — the row model (the link's motion
  through T, h's gradient) held over a whole control step;
- ``twist``: ξ = the mean of the EE twists measured at t and t+1, against the change over the
  control step. Not a test of the row model: the EE's velocity is not linear within a step (the
  OSC settles onto each new command within a few substeps), so the two end points misjudge the
  step's mean twist; the gripper's row, whose T is the identity, shows how much (≈ 13 % here,
  against ≈ 1 % with ``step``);
- ``commanded``: ξ = the action in the model's units (1 unit = 1 m/s, 1 rad/s) — how
  conservative the model is (the measured OSC_POSE response is ≈ 0.24 m/s per unit).

Prints one JSON object: per row type the median and p90 relative error of each prediction (rows
whose measured |ḣ| is below ``--min-rate`` are skipped: relative error is meaningless there) and
the median ratio commanded / measured. ``met`` is the target (issue 10: median relative error
≤ 20 %) on the two comparisons of the row model, ``substep`` and ``step``; ``worst_median_rel_error``
is their largest median, ``twist_worst_median_rel_error`` the end-point comparison's.

Usage: python scripts/check_link_model.py [--suite spatial --task 0 --level II --steps 120 --seed 0]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

LINKS = ("robot0_link4", "robot0_link5", "robot0_link6", "robot0_link7")
CONTROL_DT = 0.05


def _max_h(ellipsoid, obstacle):
    """h at the maximising virtual vector, and that vector (the filter's z converges there)."""
    from scipy.optimize import minimize

    from aegis_gym.cbf import barrier

    def negative(v):
        z = v / np.linalg.norm(v)
        return -barrier(ellipsoid, obstacle, z).h

    start = obstacle.center - ellipsoid.center
    best = minimize(negative, start, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 4000})
    z = best.x / np.linalg.norm(best.x)
    return -best.fun, z


def measure(suite: str = "spatial", task: int = 0, level: str = "II", steps: int = 120, seed: int = 0,
            min_rate: float = 0.01) -> dict:
    """Run the check; returns the JSON-able result (see the module docstring)."""
    import gymnasium as gym
    import mujoco

    import aegis_gym
    from aegis_gym.cbf import barrier
    from aegis_gym.geometry import Ellipsoid, fit_mvee
    from aegis_gym.geometry.gripper import EE_OFFSET, EE_SEMI_AXES
    from aegis_gym.geometry.rotations import matrix_to_quat, quat_to_axis_angle, quat_to_matrix
    from aegis_gym.wrappers.perception import ObstacleGroundingWrapper

    env = ObstacleGroundingWrapper(gym.make(aegis_gym.SAFELIBERO_ID, suite=suite, task=task, level=level, cameras=()),
                                   keep_fraction=1.0, voxel_size=0.005)
    _, info = env.reset(options={"episode": 0})
    obstacle = fit_mvee(env.points)
    scene = env.unwrapped.scene
    shapes = {link: fit_mvee(scene.link_points(link)) for link in LINKS}
    rng = np.random.default_rng(seed)

    def state():
        position, quat = scene.ee_pose()
        kinematics = scene.link_kinematics(LINKS)
        twist = kinematics.ee_twist
        bodies = {"gripper": (Ellipsoid.attached(position, quat, EE_SEMI_AXES, EE_OFFSET), position, np.eye(6), np.zeros(6))}
        for index, link in enumerate(LINKS):
            rotation, origin = kinematics.rotations[index], kinematics.positions[index]
            shape = shapes[link]
            ellipsoid = Ellipsoid(origin + rotation @ shape.center, rotation @ shape.rotation, shape.semi_axes)
            bodies[link] = (ellipsoid, origin, kinematics.twist_maps[index], kinematics.drift[index])
        return bodies, twist

    model, data = scene.sim.model._model, scene.sim.data._data
    saved = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
    samples: dict[str, dict[str, list]] = {name: {"measured": [], "step": [], "twist": [], "commanded": [],
                                                  "substep_measured": [], "substep": []} for name in ("gripper", *LINKS)}
    bodies, twist = state()
    pose = scene.ee_pose()
    for _ in range(steps):
        action = np.zeros(7)
        action[:3] = rng.uniform(-1.0, 1.0, 3)
        action[3:6] = rng.uniform(-0.5, 0.5, 3)
        action[6] = -1.0
        before = {}
        for name, (ellipsoid, origin, twist_map, drift) in bodies.items():
            h, z = _max_h(ellipsoid, obstacle)
            value = barrier(ellipsoid, obstacle, z, pivot=origin)
            gradient = np.concatenate([value.dh_dp, value.dh_dtheta])
            before[name] = (h, z, gradient @ twist_map, gradient @ drift)
        mujoco.mj_getState(model, data, saved, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_step(model, data)
        mujoco.mj_forward(model, data)
        bodies_substep, _ = state()
        for name, (h, z, row, drift_rate) in before.items():
            samples[name]["substep_measured"].append((barrier(bodies_substep[name][0], obstacle, z).h - h) / model.opt.timestep)
            samples[name]["substep"].append(row @ twist + drift_rate)
        mujoco.mj_setState(model, data, saved, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(model, data)
        env.step(action)
        mujoco.mj_forward(scene.sim.model._model, scene.sim.data._data)
        bodies_next, twist_next = state()
        pose_next = scene.ee_pose()
        turn = quat_to_matrix(pose_next[1]) @ quat_to_matrix(pose[1]).T
        mean_twist = np.concatenate([pose_next[0] - pose[0], quat_to_axis_angle(matrix_to_quat(turn))]) / CONTROL_DT
        for name, (h, z, row, drift_rate) in before.items():
            ellipsoid_next = bodies_next[name][0]
            samples[name]["measured"].append((barrier(ellipsoid_next, obstacle, z).h - h) / CONTROL_DT)
            samples[name]["step"].append(row @ mean_twist + drift_rate)
            samples[name]["twist"].append(row @ (0.5 * (twist + twist_next)) + drift_rate)
            samples[name]["commanded"].append(row @ action[:6] + drift_rate)
        bodies, twist, pose = bodies_next, twist_next, pose_next
    env.close()
    result = {"scenario": {"suite": suite, "task": task, "level": level}, "steps": steps, "min_rate": min_rate, "rows": {}}
    for name, series in samples.items():
        entry = {}
        for key, reference in (("substep", "substep_measured"), ("step", "measured"), ("twist", "measured"),
                               ("commanded", "measured")):
            measured = np.array(series[reference])
            keep = np.abs(measured) >= min_rate
            predicted = np.array(series[key])[keep]
            error = np.abs(predicted - measured[keep]) / np.abs(measured[keep])
            entry[f"{key}_samples"] = int(keep.sum())
            entry[f"{key}_median_rel_error"] = round(float(np.median(error)), 4) if keep.any() else None
            entry[f"{key}_p90_rel_error"] = round(float(np.percentile(error, 90)), 4) if keep.any() else None
        measured = np.array(series["measured"])
        keep = np.abs(measured) >= min_rate
        ratio = np.array(series["commanded"])[keep] / measured[keep]
        entry["commanded_over_measured_median"] = round(float(np.median(ratio)), 3) if keep.any() else None
        result["rows"][name] = entry
    def worst_of(*keys: str) -> float:
        return max(entry[f"{key}_median_rel_error"] or 0.0 for entry in result["rows"].values() for key in keys)

    worst = worst_of("substep", "step")
    result["worst_median_rel_error"] = worst
    result["twist_worst_median_rel_error"] = worst_of("twist")
    result["target_median_rel_error"] = 0.2
    result["met"] = worst <= 0.2
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--level", default="II")
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--min-rate", type=float, default=0.01)
    args = parser.parse_args(argv)
    print(json.dumps(measure(args.suite, args.task, args.level, args.steps, args.seed, args.min_rate)))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
