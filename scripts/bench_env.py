"""SafeLIBERO env timings against raw MuJoCo physics in the same process. Prints one JSON object.

Usage: python scripts/bench_env.py [--suite spatial --task 0 --level II --steps 60 --resets 4]

The reference is raw physics: ``control_timestep / model_timestep`` (25) ``mujoco.mj_step`` calls on
the env's own model, from the state the env step starts from (saved and restored around it), timed
step by step, interleaved with the env steps. Reported for each configuration:

- ``step_ms``: median ``env.step`` (random OSC_POSE actions in [-0.3, 0.3], the same in every
  configuration) and ``step_ratio_vs_physics``, the median of the per-step ratios;
- ``reset_ms``: median reset after the first, to new episodes (1, 2, …: the 20 wait steps run), and
  ``reset_ratio_vs_physics`` (against the control step's physics before the reset); on the fast
  path ``reset_wait_physics_ms`` is the time its ``mj_step1``/``mj_step2`` calls took inside those
  resets (objects settle during the wait: its physics costs more than a mid-episode step's); ``reset_again_ms``: the same episodes once more (the fast path restores
  their cached post-wait states, :mod:`aegis_gym.envs.reset_cache`; the reference runs the wait);
- ``profile_ms`` (fast path, state only): where one step's time goes — ``physics`` (raw),
  ``controller`` (the OSC law of :class:`aegis_gym.envs.stepping.OscPoseStepper` around the same
  physics, of which ``opspace_matrices``: robosuite's numba operational-space matrices, 25 calls),
  ``env`` (substep callbacks: contact log and observation clocks; success check, info).

Configurations: ``state_only`` (default fast path, no cameras), ``reference_state_only``
(``fast=False``: robosuite's loop), ``rgbd_2x128`` (agentview + wrist, RGB + depth 128², rendered
every step), ``rgbd_2x128_on_request_every_5`` (the same cameras with ``observation_images=
"on_request"``, images requested for one step in five as a chunked VLA does: the median step is a
physics-only step, ``step_ms_mean`` the average over the chunk).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import gymnasium as gym
import mujoco
import numpy as np

import aegis_gym
from aegis_gym.envs import stepping
from aegis_gym.envs.stepping import _measure, control_utils

opspace_matrices = control_utils.opspace_matrices

RGBD_2X128 = dict(cameras=("agentview", "robot0_eye_in_hand"), camera_size=128, depth=True)
CONFIGS = {  # name: (env kwargs, request images every n steps (on_request envs))
    "state_only": (dict(cameras=()), None),
    "reference_state_only": (dict(cameras=(), fast=False), None),
    "rgbd_2x128": (RGBD_2X128, None),
    "rgbd_2x128_on_request_every_5": (dict(RGBD_2X128, observation_images="on_request"), 5),
}
STATE = mujoco.mjtState.mjSTATE_INTEGRATION
STEP_RATIO_TARGET, RESET_RATIO_TARGET = 1.5, 30.0


class PhysicsInside:
    """Within the block, times the fast path's own ``mj_step1``/``mj_step2`` calls (the physics of a reset's wait)."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def __enter__(self) -> PhysicsInside:
        self._module = stepping.mujoco
        stepping.mujoco = self
        return self

    def __exit__(self, *exc) -> None:
        stepping.mujoco = self._module

    def __getattr__(self, name: str):
        function = getattr(self._module, name)
        if name not in ("mj_step1", "mj_step2"):
            return function

        def timed(*args):
            start = time.perf_counter()
            function(*args)
            self.seconds += time.perf_counter() - start

        return timed


class RawPhysics:
    """Times 25 ``mj_step`` from the current state and puts the state back exactly."""

    def __init__(self, sim_env) -> None:
        self.model, self.data = sim_env.sim.model._model, sim_env.sim.data._data
        self.substeps = int(round(sim_env.control_timestep / sim_env.model_timestep))
        self._saved = np.empty(mujoco.mj_stateSize(self.model, STATE))
        self._scratch = mujoco.MjData(self.model)

    def time_step(self) -> float:
        model, data = self.model, self.data
        mujoco.mj_getState(model, data, self._saved, STATE)
        mujoco.mj_setState(model, self._scratch, self._saved, STATE)
        start = time.perf_counter()
        for _ in range(self.substeps):
            mujoco.mj_step(model, self._scratch)
        return time.perf_counter() - start


def measure(scenario: dict, kwargs: dict, request_every: int | None, actions: np.ndarray, resets: int) -> dict:
    start = time.perf_counter()
    env = gym.make(aegis_gym.SAFELIBERO_ID, **scenario, **kwargs,
                   **({} if kwargs.get("fast") is False else {"post_wait_cache": "memory"}))  # cold, then cached
    base = env.unwrapped
    base.scene  # build
    build_s = time.perf_counter() - start
    raw = RawPhysics(base._sim_env)
    env.reset(options={"episode": 0})
    reset_s, cached_s, reset_physics_s, wait_physics_s = [], [], [], []
    for times in (reset_s, cached_s):  # new episodes (the wait runs), then the same again (cached on the fast path)
        for episode in range(1, resets + 1):
            reset_physics_s.append(raw.time_step())
            with PhysicsInside() as inside:
                start = time.perf_counter()
                env.reset(options={"episode": episode})
                times.append(time.perf_counter() - start)
            wait_physics_s.append(inside.seconds)
    cold_physics, cached_physics = reset_physics_s[:resets], reset_physics_s[resets:]
    step_s, physics_s = [], []
    for index, action in enumerate(actions):
        physics_s.append(raw.time_step())
        start = time.perf_counter()
        if request_every and index % request_every == 0:
            base.request_images()
        env.step(action)
        step_s.append(time.perf_counter() - start)
    out = {
        "build_s": round(build_s, 2),
        "step_ms": round(1e3 * statistics.median(step_s), 2),
        "step_ms_mean": round(1e3 * statistics.fmean(step_s), 2),
        "physics_ms": round(1e3 * statistics.median(physics_s), 2),
        "step_ratio_vs_physics": round(float(np.median(np.divide(step_s, physics_s))), 3),
        "reset_ms": round(1e3 * statistics.median(reset_s), 1),
        "reset_ratio_vs_physics": round(float(np.median(np.divide(reset_s, cold_physics))), 1),
        **({"reset_wait_physics_ms": round(1e3 * statistics.median(wait_physics_s[:resets]), 1)} if base.fast else {}),
        "reset_again_ms": round(1e3 * statistics.median(cached_s), 1),
        "reset_again_ratio_vs_physics": round(float(np.median(np.divide(cached_s, cached_physics))), 1),
    }
    if base.fast and not base.cameras:
        out["profile_ms"] = profile(base, raw, actions)
    env.close()
    return out


def profile(base, raw: RawPhysics, actions: np.ndarray) -> dict:
    """Median split of a fast state-only step: physics, the controller around it, the env's own work."""
    stepper = base._stepper
    controller_s, physics_s, env_s, opspace_s = [], [], [], []
    for action in actions:
        physics_s.append(raw.time_step())
        mujoco.mj_getState(raw.model, raw.data, raw._saved, STATE)
        start = time.perf_counter()
        stepper.step(action)
        controller_s.append(time.perf_counter() - start)
        mujoco.mj_setState(raw.model, raw.data, raw._saved, STATE)
        start = time.perf_counter()
        base.step(action)
        env_s.append(time.perf_counter() - start)
        mujoco.mj_jacSite(raw.model, raw.data, stepper._jacp, stepper._jacr, stepper._site)
        state = _measure(stepper._jacp, stepper._jacr, stepper._qvel, stepper._qpos, stepper._qm, stepper._mass_address,
                         stepper._qpos_index, stepper._qvel_index)
        start = time.perf_counter()
        for _ in range(raw.substeps):
            opspace_matrices(state[7], state[4], state[5], state[6])
        opspace_s.append(time.perf_counter() - start)
    physics, stepped, full = (1e3 * statistics.median(x) for x in (physics_s, controller_s, env_s))
    return {"physics": round(physics, 2), "controller": round(stepped - physics, 2),
            "controller_opspace_matrices": round(1e3 * statistics.median(opspace_s), 2),
            "env": round(full - stepped, 2)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--level", default="II")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--resets", type=int, default=4)
    args = parser.parse_args(argv)
    scenario = dict(suite=args.suite, task=args.task, level=args.level)
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(args.steps, 7))
    results = {name: measure(scenario, kwargs, every, actions, args.resets) for name, (kwargs, every) in CONFIGS.items()}
    fast, reference = results["state_only"], results["reference_state_only"]
    out = {
        "scenario": scenario, "steps": args.steps, "resets": args.resets,
        "load_average_1min": round(os.getloadavg()[0], 2),
        **results,
        "fast_vs_reference_step_speedup": round(reference["step_ms"] / fast["step_ms"], 2),
        "targets": {
            "step_ratio_vs_physics_max": STEP_RATIO_TARGET, "step_met": fast["step_ratio_vs_physics"] <= STEP_RATIO_TARGET,
            "reset_ratio_vs_physics_max": RESET_RATIO_TARGET,
            "reset_new_episode_met": fast["reset_ratio_vs_physics"] <= RESET_RATIO_TARGET,
            "reset_cached_met": fast["reset_again_ratio_vs_physics"] <= RESET_RATIO_TARGET,
        },
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
