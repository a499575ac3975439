"""One episode: reset, drive the policy to the end, and turn the final ``info`` into a record.

The loop is the episode protocol of docs/pipeline.md:

1. ``obs, info = env.reset(seed=seed, options={"episode": k})`` (the env runs the wait steps and
   renders the first observation);
2. ``policy.bind(env)`` (the scripted expert reads the privileged scene from
   ``env.unwrapped.scene``), ``policy.reseed(seed)`` (random policies: results independent of
   which worker ran the episode), ``policy.reset(info)``;
3. ``action = policy.act(obs, info)``, clipped to the action space like robosuite's controller
   clips it (:func:`aegis_gym.envs.actions.clip_pose_action`: the safety layer then filters the
   action that will run, and the record counts the clipped steps); if ``policy.needs_images()``,
   ``env.unwrapped.request_images()`` so the next observation is rendered (envs built with
   ``observation_images="on_request"`` render nothing otherwise); ``env.step(action)``; until
   ``terminated`` (goal) or ``truncated`` (horizon).

Any exception inside the episode (a policy server down past its deadline, a simulator error, a
NaN action) is caught and becomes a record with ``status="error"`` and the error text: the run
goes on. :class:`EpisodeRunner` runs many episodes with one policy, keeping the simulator of the
current scenario between them.
"""

from __future__ import annotations

import math
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from aegis_gym.envs.actions import clip_pose_action
from aegis_gym.pipeline.build import build_env, build_policy
from aegis_gym.pipeline.selection import EpisodeItem, Scenario
from aegis_gym.pipeline.settings import RunSettings
from aegis_gym.pipeline.video import VideoRecorder, video_support
from aegis_gym.policies.base import Policy

_MONITOR_HINT = "info has no 'collision' key: the CollisionMonitorWrapper must be the outermost wrapper"

BLAS_THREADS = 1
"""BLAS threads in a process that runs episodes (see :class:`EpisodeRunner`)."""


def episode_seed(base_seed: int, item: EpisodeItem) -> int:
    """A seed fixed by the run seed and the episode's identity, not by the worker that runs it.

    Example:
        >>> from aegis_gym.pipeline.selection import Scenario
        >>> item = EpisodeItem(Scenario("spatial", 0, "II"), 3)
        >>> episode_seed(0, item) == episode_seed(0, item) != episode_seed(1, item)
        True
    """
    words = [int(base_seed), *item.scenario.suite.encode(), item.scenario.task, *item.scenario.level.encode(),
             item.episode]
    return int(np.random.SeedSequence(words).generate_state(1)[0])


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


class _Stats:
    """Per-step accumulators of one episode (and the optional per-step trace)."""

    def __init__(self, keep_trace: bool) -> None:
        self.keep_trace = keep_trace
        self.h_min = math.inf
        from aegis_gym.wrappers.perception import PROTECTED_PARTS  # imported by the env's wrappers already

        self.h_min_parts = dict.fromkeys(PROTECTED_PARTS, math.inf)  # per protected part: gripper, carried_object, arm
        self.solve_us: list[float] = []
        self.clipped_steps = 0
        self.max_overshoot = 0.0
        self.rendered_steps = 0
        self.trace: dict[str, list] = {"h": [], "displacement": [], "intervened": []}

    def add_action(self, overshoot: float) -> None:
        if overshoot > 0.0:
            self.clipped_steps += 1
            self.max_overshoot = max(self.max_overshoot, overshoot)

    def add(self, info: dict[str, Any]) -> None:
        self.rendered_steps += bool(info.get("images_rendered", False))
        cbf = info.get("cbf")
        h = math.inf
        if cbf is not None:
            h = float(cbf["h_min"])
            self.h_min = min(self.h_min, h)
            names = info.get("ellipsoids", {}).get("protected_names", ())
            if names and "h_pairs" in cbf:
                for name, row in zip(names, np.min(cbf["h_pairs"], axis=1, initial=math.inf)):
                    part = name.split("#")[0]  # gripper#i: a gripper part; robot0_link5#i and robot0_link5: the arm
                    part = part if part in self.h_min_parts else "arm"
                    self.h_min_parts[part] = min(self.h_min_parts[part], float(row))
            if cbf["active"]:
                self.solve_us.append(float(cbf["solve_us"]))
        if self.keep_trace:
            self.trace["h"].append(_finite_or_none(h))
            self.trace["displacement"].append(float(info["collision"]["displacement"]) if "collision" in info else None)
            self.trace["intervened"].append(bool(cbf["intervened"]) if cbf is not None else False)


def supports_image_requests(env: Any) -> bool:
    """Whether the base env renders on request (``env.unwrapped.request_images``, both aegis_gym envs).

    A user's env without the method renders as it always does; the loop then asks nothing.
    """
    return callable(getattr(env.unwrapped, "request_images", None))


def run_episode(
    env: Any,
    policy: Policy,
    item: EpisodeItem,
    method: dict[str, str],
    *,
    seed: int,
    keep_trace: bool = False,
    video: VideoRecorder | None = None,
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Run one episode and return its record (and its per-step trace when ``keep_trace``).

    Args:
        env: the (wrapped) environment of ``item.scenario``.
        policy: an :class:`aegis_gym.policies.base.Policy`.
        item: scenario and episode index.
        method: ``policy``, ``filter``, ``perception``, ``variant`` names copied into the record.
        seed: passed to ``env.reset`` and to ``policy.reseed``.
        keep_trace: also return per-step ``h``, ``displacement`` and ``intervened`` lists.
        video: a recorder to which the upright agent view of every step is added.

    Returns:
        ``(record, trace)``; ``trace`` is ``None`` unless ``keep_trace``. On an exception the
        record has ``status="error"`` and ``error`` = the exception text.
    """
    record = new_record(item, method, seed)
    stats = _Stats(keep_trace)
    policy_s = 0.0
    acts = 0
    start = time.perf_counter()
    request_images = env.unwrapped.request_images if supports_image_requests(env) else None
    try:
        obs, info = env.reset(seed=seed, options={"episode": item.episode})
        record["task_name"], record["instruction"] = str(info["task_name"]), str(info["instruction"])
        policy.bind(env)
        policy.reseed(seed)
        policy.reset(info)
        if video is not None:
            video.add(env.render())
        while True:
            tick = time.perf_counter()
            action = clip_pose_action(policy.act(obs, info))
            policy_s += time.perf_counter() - tick
            acts += 1
            stats.add_action(action.overshoot)
            if request_images is not None and policy.needs_images():
                request_images()
            obs, _, terminated, truncated, info = env.step(action.action)
            stats.add(info)
            if video is not None:
                video.add(env.render())
            if terminated or truncated:
                break
        record.update(_outcome(env, info, stats), status="ok", error="")
    except Exception as error:  # noqa: BLE001 - an episode's failure is data, the run goes on
        mark_failed(record, error)
    record["wall_s"] = time.perf_counter() - start
    record["policy_ms"] = 1e3 * policy_s / acts if acts else None
    if video is not None:
        video.close()
    trace = None
    if keep_trace:
        trace = {k: record[k] for k in ("suite", "task", "level", "episode", "seed", *method)} | stats.trace
    return record, trace


def _outcome(env: Any, info: dict[str, Any], stats: _Stats) -> dict[str, Any]:
    if "collision" not in info:
        raise KeyError(_MONITOR_HINT)
    collision = info["collision"]
    cbf = info.get("cbf")
    grounding = info.get("grounding")
    steps = int(info["step"])
    return {
        "success": bool(info["is_success"]),
        "steps": steps,
        "horizon": int(getattr(env.unwrapped, "horizon", steps)),
        "collided_displacement": bool(collision["collided_displacement"]),
        "collided_contact": bool(collision["collided_contact"]),
        "first_step_displacement": int(collision["first_step_displacement"]),
        "first_step_contact": int(collision["first_step_contact"]),
        "contact_count": int(collision["contact_count"]),
        "displacement": float(collision["displacement"]),
        "collision_cause": str(collision["collision_cause"]),
        "collision_body": str(collision["collision_body"]),
        "h_min": _finite_or_none(stats.h_min),
        **{f"h_min_{part}": _finite_or_none(value) for part, value in stats.h_min_parts.items()},
        "intervention_count": int(cbf["intervention_count"]) if cbf is not None else 0,
        "release_held_steps": int(cbf["release_held_count"]) if cbf is not None else 0,
        "filter_us": float(np.mean(stats.solve_us)) if stats.solve_us else None,
        "perception_ms": float(grounding["time_ms"]) if grounding is not None else None,
        "action_clipped_steps": stats.clipped_steps,
        "action_max_overshoot": stats.max_overshoot,
        "rendered_steps": stats.rendered_steps,
    }


def new_record(item: EpisodeItem, method: dict[str, str], seed: int) -> dict[str, Any]:
    """The identity part of an episode record (scenario, episode, method, seed)."""
    scenario = item.scenario
    return {
        "suite": scenario.suite, "task": scenario.task, "level": scenario.level, "episode": item.episode,
        **method, "task_name": "", "instruction": "", "seed": seed,
    }


def mark_failed(record: dict[str, Any], error: BaseException) -> dict[str, Any]:
    """Fill ``record`` as a failed episode: neutral outcome, ``status="error"`` and the error text.

    Example:
        >>> mark_failed({}, ValueError("boom"))["error"]
        'ValueError: boom'
    """
    record.update(
        success=False, steps=0, horizon=0, collided_displacement=False, collided_contact=False,
        first_step_displacement=-1, first_step_contact=-1, contact_count=0, displacement=0.0,
        collision_cause="none", collision_body="", h_min=None,
        intervention_count=0, release_held_steps=0, filter_us=None, perception_ms=None, action_clipped_steps=0,
        action_max_overshoot=0.0, rendered_steps=0, status="error", error=_error_text(error),
    )
    record.setdefault("wall_s", 0.0)
    record.setdefault("policy_ms", None)
    return record


def _error_text(error: BaseException) -> str:
    where = traceback.extract_tb(error.__traceback__)[-1] if error.__traceback__ else None
    at = f" (at {Path(where.filename).name}:{where.lineno})" if where else ""
    return f"{type(error).__name__}: {error}{at}"


class EpisodeRunner:
    """Runs episodes with one policy, keeping the current scenario's env for the next episode.

    Used in the run's own process (``workers=1``) and in each worker process. It limits the
    process's BLAS to one thread (:data:`BLAS_THREADS`) until :meth:`close`: a step makes dozens of tiny linear-algebra
    calls (7×7 solves for the link Jacobians, 3×3 products), which a threaded BLAS only slows down,
    and with one worker per core its threads fight the other workers: on 2 cores, with 2 workers
    running, ``scene.link_kinematics`` took 124 µs median and 4.0 ms at the 90th percentile with
    OpenBLAS's default threads, 108 µs and 0.25 ms with one.

    Args:
        settings: the run's settings.
        sampled: ``(scenario slug, episode)`` pairs whose h trace (and video) is kept.
    """

    def __init__(self, settings: RunSettings, sampled: set[tuple[str, int]]) -> None:
        self._blas = threadpool_limits(BLAS_THREADS, user_api="blas")  # until close()
        self.settings = settings
        self.sampled = sampled
        self.policy = build_policy(settings.policy)
        self._env: Any = None
        self._scenario: Scenario | None = None
        self.videos = settings.output.video and video_support() is None

    def prepare(self, scenario: Scenario) -> None:
        """Build ``scenario``'s env now; errors propagate (the pre-start check of the run)."""
        self._env_for(scenario)

    def _env_for(self, scenario: Scenario) -> Any:
        if scenario != self._scenario:
            self._close_env()
            self._env = build_env(self.settings, scenario)
            self._scenario = scenario
        return self._env

    def _close_env(self) -> None:
        if self._env is not None:
            self._env.close()
        self._env, self._scenario = None, None

    def run(self, item: EpisodeItem) -> tuple[dict[str, Any], dict[str, Any] | None]:
        """Run one episode; a failure (also while building its env) comes back as an error record."""
        seed = episode_seed(self.settings.seed, item)
        try:
            env = self._env_for(item.scenario)
        except Exception as error:  # noqa: BLE001 - a scenario that cannot be built is recorded, the run goes on
            self._close_env()
            return mark_failed(new_record(item, self.settings.method, seed), error), None
        sampled = (item.scenario.slug, item.episode) in self.sampled
        video = None
        if sampled and self.videos:
            video = VideoRecorder(self.settings.run_dir / "videos" / f"{item.scenario.slug}-ep{item.episode}.mp4",
                                  fps=self.settings.output.video_fps)
        record, trace = run_episode(env, self.policy, item, self.settings.method, seed=seed, keep_trace=sampled,
                                    video=video)
        if record["status"] != "ok":
            self._close_env()  # the simulator may be in a broken state; rebuild it for the next episode
        return record, trace

    def close(self) -> None:
        self._close_env()
        self.policy.close()
        self._blas.restore_original_limits()
