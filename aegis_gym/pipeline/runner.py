"""The experiment runner: ``run(cfg)`` evaluates one policy (with or without the safety layer).

``run.py`` at the repository root is only ``@hydra.main`` around :func:`run`; tests call
:func:`run` directly with a composed config and ``run_dir=...``. One call:

1. selects the episodes (:mod:`aegis_gym.pipeline.selection`) and drops those the run
   directory already holds (:mod:`aegis_gym.pipeline.resume`);
2. before any episode, builds the policy and calls its ``check_connection()`` (VLA clients),
   asks the VLM endpoint once (``identify=vlm``) and builds the first scenario's env, so an
   unreachable server or a bad env argument fails fast;
3. runs the episodes in this process (``workers=1``) or in ``workers`` spawned processes, each
   building one simulator per scenario and resetting it for every episode of that scenario;
4. appends each finished episode to ``episodes.jsonl`` (fsync'ed), its h trace to
   ``traces.jsonl`` for sampled episodes, and finally writes ``summary.json``, ``table.md``,
   ``table.csv`` and the figures.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import sys
import warnings
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from aegis_gym.pipeline.episode import episode_seed, mark_failed, new_record, run_episode
from aegis_gym.pipeline.progress import EpisodeProgress
from aegis_gym.pipeline.report import write_report
from aegis_gym.pipeline.results import EPISODES_FILE, TRACES_FILE, JsonlWriter, latest_by_key, read_jsonl, record_key
from aegis_gym.pipeline.resume import check_resume_config, fingerprint, item_key, pending_items
from aegis_gym.pipeline.selection import EpisodeItem, Scenario, plan_episodes
from aegis_gym.pipeline.summary import markdown_table
from aegis_gym.pipeline.video import VideoRecorder, video_support

NO_FILTER = "none"
MAKE_POLICY = "aegis_gym.policies.make_policy"
WORKER_RESTARTS_PER_WORKER = 3
RESULT_POLL_S = 1.0


def _instantiate(node: Mapping[str, Any]) -> Any:
    from hydra.utils import instantiate

    return instantiate(dict(node), _convert_="all")


def method_names(settings: Mapping[str, Any]) -> dict[str, str]:
    """``policy``, ``filter``, ``perception`` and ``variant`` of a resolved config.

    Without a ``filter`` node the bare policy runs: filter and perception are ``"none"``.

    Example:
        >>> method_names({"policy": {"name": "scripted"}, "perception": {"name": "oracle_seg"}, "variant": ""})
        {'policy': 'scripted', 'filter': 'none', 'perception': 'none', 'variant': ''}
    """
    safety = settings.get("filter")
    return {
        "policy": str(settings["policy"]["name"]),
        "filter": str(safety["name"]) if safety else NO_FILTER,
        "perception": str(settings["perception"]["name"]) if safety else NO_FILTER,
        "variant": str(settings.get("variant") or ""),
    }


def build_policy(settings: Mapping[str, Any]) -> Any:
    """Instantiate ``settings["policy"]``: ``_target_`` plus constructor arguments.

    With the registry's ``aegis_gym.policies.make_policy`` as target, ``name`` picks the policy;
    with any other target (a user's class, ``policy._target_=my_pkg.MyPolicy``) ``name`` is only
    the label in records and tables and is not passed on. ``cameras`` (the observation images the
    policy reads, which SafeLIBERO then renders) is for the env, never for the policy.
    """
    node = dict(settings["policy"])
    node.pop("cameras", None)
    if node.get("_target_") != MAKE_POLICY:
        node.pop("name", None)
    return _instantiate(node)


def build_env(settings: Mapping[str, Any], scenario: Scenario) -> Any:
    """The environment of ``scenario`` with the safety stack of the config.

    The base env is ``gymnasium.make(env.id, **{field: scenario.field for field in
    env.scenario_args}, **env.kwargs)`` (plus ``horizon`` when set, and ``render_mode`` when
    videos are on). :func:`aegis_gym.wrappers.make_safe_env` then adds grounding, ellipsoid fit
    and CBF from ``perception`` and ``filter`` — or, without ``filter``, only the collision
    monitor, so the bare policy is measured the same way.
    """
    import gymnasium as gym

    import aegis_gym  # noqa: F401 - registers the env ids
    from aegis_gym.wrappers.stack import make_safe_env

    env_cfg = settings["env"]
    kwargs = {field: getattr(scenario, field) for field in env_cfg["scenario_args"]} | dict(env_cfg["kwargs"])
    if env_cfg.get("horizon") is not None:
        kwargs["horizon"] = int(env_cfg["horizon"])
    if settings["output"]["video"]:
        kwargs["render_mode"] = "rgb_array"
    base = gym.make(env_cfg["id"], **kwargs)
    safety = settings.get("filter")
    if not safety:
        return make_safe_env(base, grounding=None, fit=None, cbf=None, monitor=dict(settings["monitor"]))
    return make_safe_env(
        base,
        grounding=dict(settings["perception"]["grounding"]),
        fit=dict(safety["fit"]),
        cbf=dict(safety["cbf"]),
        monitor=dict(settings["monitor"]),
    )


def check_connection(policy: Any) -> None:
    """Call ``policy.check_connection()`` when the policy has one (remote VLA clients)."""
    check = getattr(policy, "check_connection", None)
    if callable(check):
        check()


class EpisodeRunner:
    """Runs episodes with one policy, keeping the current scenario's env for the next episode.

    Args:
        settings: the resolved config (plain containers).
        run_dir: where videos go.
        sampled: ``(scenario slug, episode)`` pairs whose h trace (and video) is kept.
    """

    def __init__(self, settings: Mapping[str, Any], run_dir: str | os.PathLike, sampled: set[tuple[str, int]]) -> None:
        self.settings = settings
        self.run_dir = Path(run_dir)
        self.sampled = sampled
        self.method = method_names(settings)
        self.policy = build_policy(settings)
        self._env: Any = None
        self._scenario: Scenario | None = None
        self.videos = bool(settings["output"]["video"]) and video_support() is None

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
        seed = episode_seed(int(self.settings["seed"]), item)
        try:
            env = self._env_for(item.scenario)
        except Exception as error:  # noqa: BLE001 - a scenario that cannot be built is recorded, the run goes on
            self._close_env()
            return mark_failed(new_record(item, self.method, seed), error), None
        sampled = (item.scenario.slug, item.episode) in self.sampled
        video = None
        if sampled and self.videos:
            video = VideoRecorder(self.run_dir / "videos" / f"{item.scenario.slug}-ep{item.episode}.mp4",
                                  fps=int(self.settings["output"]["video_fps"]))
        record, trace = run_episode(env, self.policy, item, self.method, seed=seed, keep_trace=sampled, video=video)
        if record["status"] != "ok":
            self._close_env()  # the simulator may be in a broken state; rebuild it for the next episode
        return record, trace

    def close(self) -> None:
        self._close_env()
        self.policy.close()


def sampled_episodes(plan: Sequence[EpisodeItem], per_scenario: int) -> set[tuple[str, int]]:
    """The first ``per_scenario`` selected episodes of every scenario (traces and videos).

    Example:
        >>> plan = [EpisodeItem(Scenario("s", 0, "I"), e) for e in (4, 2, 9)]
        >>> sorted(sampled_episodes(plan, 2))
        [('s-t0-I', 2), ('s-t0-I', 4)]
    """
    counts: dict[str, int] = {}
    sampled = set()
    for item in plan:
        slug = item.scenario.slug
        if counts.get(slug, 0) < per_scenario:
            sampled.add((slug, item.episode))
            counts[slug] = counts.get(slug, 0) + 1
    return sampled


def _worker_main(settings: dict, run_dir: str, sampled: set, tasks: Any, results: Any, worker_id: int) -> None:
    runner = EpisodeRunner(settings, run_dir, sampled)
    try:
        while (item := tasks.get()) is not None:
            results.put((worker_id, runner.run(item)))
    finally:
        runner.close()


class _Dispatcher:
    """Hands out pending episodes, keeping a worker on the scenario whose simulator it has built.

    Example:
        >>> a, b = Scenario("s", 0, "I"), Scenario("s", 1, "I")
        >>> d = _Dispatcher([EpisodeItem(a, 0), EpisodeItem(a, 1), EpisodeItem(b, 0)])
        >>> first = d.next_for(None, busy={a})  # a free scenario before a busy one
        >>> (first.scenario == b, d.next_for(b, busy=set()).episode, d.next_for(a, busy=set()).episode)
        (True, 0, 1)
        >>> d.next_for(a, busy=set()) is None
        True
    """

    def __init__(self, pending: Sequence[EpisodeItem]) -> None:
        self._items: dict[Scenario, deque[EpisodeItem]] = {}
        for item in pending:
            self._items.setdefault(item.scenario, deque()).append(item)

    def next_for(self, current: Scenario | None, busy: set[Scenario]) -> EpisodeItem | None:
        """The next episode for a worker holding ``current``; ``busy``: scenarios other workers hold."""
        if self._items.get(current):
            return self._items[current].popleft()
        left = [scenario for scenario, items in self._items.items() if items]
        if not left:
            return None
        free = [scenario for scenario in left if scenario not in busy]
        return self._items[(free or left)[0]].popleft()


@dataclass
class _Worker:
    process: Any
    tasks: Any
    scenario: Scenario | None = None
    item: EpisodeItem | None = None


def _run_in_workers(
    settings: dict, run_dir: Path, sampled: set, pending: Sequence[EpisodeItem], workers: int
) -> Iterator[tuple[dict[str, Any], dict[str, Any] | None]]:
    """Episodes in ``workers`` spawned processes, results back to this (the only writing) process.

    The parent assigns every episode itself, so it always knows what a worker holds: a worker
    that dies (a simulator segfault, the OOM killer) is replaced and its episode recorded as an
    error.
    """
    context = mp.get_context("spawn")
    results = context.Queue()
    dispatcher = _Dispatcher(pending)
    pool: dict[int, _Worker] = {}
    method = method_names(settings)

    def give(worker: _Worker) -> None:
        busy = {w.scenario for w in pool.values() if w is not worker and w.item is not None}
        worker.item = dispatcher.next_for(worker.scenario, busy)
        if worker.item is not None:
            worker.scenario = worker.item.scenario
        worker.tasks.put(worker.item)

    def start(worker_id: int) -> None:
        tasks = context.Queue()
        process = context.Process(
            target=_worker_main, args=(settings, str(run_dir), sampled, tasks, results, worker_id), daemon=True
        )
        process.start()
        pool[worker_id] = worker = _Worker(process, tasks)
        give(worker)

    for worker_id in range(workers):
        start(worker_id)
    next_id, restarts, remaining = workers, 0, len(pending)
    try:
        while remaining:
            try:
                worker_id, result = results.get(timeout=RESULT_POLL_S)
            except queue.Empty:
                for worker_id, worker in list(pool.items()):
                    if worker.process.is_alive():
                        continue
                    del pool[worker_id]
                    if worker.item is None:
                        continue
                    remaining -= 1
                    died = RuntimeError(f"worker process died (exit code {worker.process.exitcode}) during the episode")
                    record = new_record(worker.item, method, episode_seed(int(settings["seed"]), worker.item))
                    yield mark_failed(record, died), None
                    restarts += 1
                    if restarts > WORKER_RESTARTS_PER_WORKER * workers:
                        raise RuntimeError(f"{restarts} worker processes died; see their errors above") from None
                    if remaining:
                        start(next_id)
                        next_id += 1
                continue
            worker = pool[worker_id]
            remaining -= 1
            give(worker)
            yield result
    finally:
        for worker in pool.values():
            if worker.item is not None and worker.process.is_alive():
                worker.process.terminate()  # stopped early (an exception or a closed generator)
            worker.process.join(timeout=10.0)
            if worker.process.is_alive():
                worker.process.terminate()


def check_perception(settings: Mapping[str, Any]) -> None:
    """With the filter on and ``identify=vlm``, ask the VLM endpoint once (no retries) before starting."""
    grounding = settings["perception"]["grounding"] if settings.get("filter") else {}
    if grounding.get("identify") == "vlm":
        from aegis_gym.perception.identify import VLMClient

        vlm = dict(grounding["vlm"])
        VLMClient(vlm.pop("base_url"), vlm.pop("model"), **vlm).check()


def _execute(
    settings: dict, run_dir: Path, sampled: set, pending: Sequence[EpisodeItem]
) -> Iterator[tuple[dict[str, Any], dict[str, Any] | None]]:
    """Check the policy server, the perception server and the first scenario's env, then run.

    Those checks fail fast (an exception, nothing recorded); after them every failure is an
    episode's error record.
    """
    runner = EpisodeRunner(settings, run_dir, sampled)
    workers = min(int(settings["workers"]), len(pending))
    try:
        check_connection(runner.policy)
        check_perception(settings)
        runner.prepare(pending[0].scenario)
        if workers <= 1:
            for item in pending:
                yield runner.run(item)
            return
    finally:
        runner.close()
    yield from _run_in_workers(settings, run_dir, sampled, pending, workers)


def resolve_run_dir(cfg: DictConfig) -> Path:
    """``cfg.run_dir`` if set, else Hydra's output directory of this job."""
    if cfg.get("run_dir"):
        return Path(cfg.run_dir)
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return Path(HydraConfig.get().runtime.output_dir)
    raise ValueError("run_dir is not set: pass run_dir=<directory> when calling run(cfg) outside @hydra.main")


def _validate(settings: Mapping[str, Any]) -> None:
    workers = settings["workers"]
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    per_scenario = settings["output"]["sample_episodes"]
    if isinstance(per_scenario, bool) or not isinstance(per_scenario, int) or per_scenario < 0:
        raise ValueError(f"output.sample_episodes must be an integer >= 0, got {per_scenario!r}")


def run(cfg: DictConfig) -> dict[str, Any]:
    """Run the episodes a config selects into its run directory and write the table.

    Args:
        cfg: the composed config (``conf/config.yaml`` and its groups). Outside ``@hydra.main``,
            set ``run_dir``.

    Returns:
        The summary (as written to ``summary.json``) of every episode in the run directory.

    Raises:
        ValueError: a bad selection or option (the message names the config key and the valid
            options), or a run directory filled with a different config.
        aegis_gym.policies.PolicyServerUnreachable: a policy server cannot be reached at start.

    Example:
        >>> from hydra import compose, initialize_config_dir  # doctest: +SKIP
        >>> with initialize_config_dir(str(Path("conf").absolute()), version_base="1.3"):  # doctest: +SKIP
        ...     cfg = compose("config", ["env=toy", "run_dir=/tmp/aegis_run"])
        >>> run(cfg)["totals"]["ok"]  # doctest: +SKIP
        3
    """
    run_dir = resolve_run_dir(cfg)
    settings: dict[str, Any] = OmegaConf.to_container(cfg, resolve=True)  # type: ignore[assignment]
    settings.pop("hydra", None)
    _validate(settings)
    plan = plan_episodes(settings["env"])
    method = method_names(settings)
    check_resume_config(run_dir, fingerprint(settings, settings["resume"]["ignore"]))
    episodes_path = run_dir / EPISODES_FILE
    previous = latest_by_key(read_jsonl(episodes_path))
    pending = pending_items(plan, method, previous, retry_errors=bool(settings["resume"]["retry_errors"]))
    finished = {item_key(item, method) for item in plan} - {item_key(item, method) for item in pending}
    done = [r for r in previous if record_key(r) in finished]
    print(f"aegis_gym: {len(plan)} episodes selected, {len(done)} already in {run_dir}, {len(pending)} to run",
          file=sys.stderr)
    if settings["output"]["video"] and video_support() is not None:
        warnings.warn(video_support(), stacklevel=2)
    logger = _instantiate(settings["logger"])
    logger.start(settings, str(run_dir))
    try:
        sampled = sampled_episodes(plan, int(settings["output"]["sample_episodes"]))
        progress = EpisodeProgress(len(plan), done, enabled=bool(settings["progress"]) and bool(pending))
        with JsonlWriter(episodes_path) as episodes_out, JsonlWriter(run_dir / TRACES_FILE) as traces_out:
            try:
                for record, trace in _execute(settings, run_dir, sampled, pending) if pending else ():
                    if trace is not None:
                        traces_out.write(trace)
                    episodes_out.write(record)
                    progress.update(record)
                    logger.log_episode(record)
            finally:
                progress.close()
        records = latest_by_key(read_jsonl(episodes_path))
        summary, paths = write_report(
            records, run_dir, latest_by_key(read_jsonl(run_dir / TRACES_FILE)), plots=bool(settings["output"]["plots"])
        )
        logger.log_summary(summary)
    finally:
        logger.close()
    print(markdown_table(summary), end="")
    print(f"table: {paths['table_md']}")
    return summary
