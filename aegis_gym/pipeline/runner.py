"""The run: ``run(cfg)`` evaluates one policy (with or without the safety layer) into a run directory.

``run.py`` at the repository root is only ``@hydra.main`` around :func:`run`; tests call
:func:`run` directly with a composed config and ``run_dir=...``. One call:

1. parses the config once into :class:`~aegis_gym.pipeline.settings.RunSettings`, selects the
   episodes (:mod:`aegis_gym.pipeline.selection`) and drops those the run directory already
   holds (:mod:`aegis_gym.pipeline.resume`);
2. before any episode, builds the policy and calls its ``check_connection()`` (VLA clients),
   asks the VLM endpoint once (``identify=vlm``) and builds the first scenario's env, so an
   unreachable server or a bad env argument fails fast (:mod:`aegis_gym.pipeline.build`);
3. runs the episodes in this process (``workers=1``) or in ``workers`` spawned processes
   (:mod:`aegis_gym.pipeline.workers`), each building one simulator per scenario and resetting
   it for every episode of that scenario (:class:`~aegis_gym.pipeline.episode.EpisodeRunner`);
4. appends each finished episode to ``episodes.jsonl`` (fsync'ed), its h trace to
   ``traces.jsonl`` for sampled episodes, and finally writes ``summary.json``, ``table.md``,
   ``table.csv`` and the figures.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from aegis_gym.pipeline.build import build_logger, check_perception
from aegis_gym.pipeline.episode import EpisodeRunner
from aegis_gym.pipeline.progress import EpisodeProgress
from aegis_gym.pipeline.report import write_report
from aegis_gym.pipeline.results import EPISODES_FILE, TRACES_FILE, JsonlWriter, latest_by_key, read_jsonl, record_key
from aegis_gym.pipeline.resume import check_resume_config, fingerprint, item_key, pending_items
from aegis_gym.pipeline.selection import EpisodeItem, plan_episodes
from aegis_gym.pipeline.settings import RunSettings
from aegis_gym.pipeline.summary import markdown_table
from aegis_gym.pipeline.video import video_support
from aegis_gym.pipeline.workers import Result, run_in_workers


def sampled_episodes(plan: Sequence[EpisodeItem], per_scenario: int) -> set[tuple[str, int]]:
    """The first ``per_scenario`` selected episodes of every scenario (traces and videos).

    Example:
        >>> from aegis_gym.pipeline.selection import Scenario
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


def _execute(settings: RunSettings, sampled: set[tuple[str, int]], pending: Sequence[EpisodeItem]) -> Iterator[Result]:
    """Check the policy server, the perception server and the first scenario's env, then run.

    Those checks fail fast (an exception, nothing recorded); after them every failure is an
    episode's error record.
    """
    runner = EpisodeRunner(settings, sampled)
    workers = min(settings.workers, len(pending))
    try:
        runner.policy.check_connection()
        check_perception(settings)
        runner.prepare(pending[0].scenario)
        if workers <= 1:
            for item in pending:
                yield runner.run(item)
            return
    finally:
        runner.close()
    yield from run_in_workers(settings, sampled, pending, workers)


def run(cfg: DictConfig) -> dict[str, Any]:
    """Run the episodes a config selects into its run directory and write the table.

    Args:
        cfg: the composed config (``conf/config.yaml`` and its groups). Outside ``@hydra.main``,
            set ``run_dir``.

    Returns:
        The summary (as written to ``summary.json``) of every episode in the run directory.

    Raises:
        aegis_gym.errors.ConfigError: a bad selection or option (the message names the config
            key and the valid options); its subclass
            :class:`~aegis_gym.pipeline.resume.ResumeConflictError` for a run directory filled
            with a different config.
        aegis_gym.policies.PolicyServerUnreachable: a policy server cannot be reached at start.

    Example:
        >>> from hydra import compose, initialize_config_dir
        >>> with initialize_config_dir(str(Path("conf").absolute()), version_base="1.3"):
        ...     cfg = compose("config", ["env=toy", "policy=zero", "env.horizon=5", "progress=false",
        ...                              "output.plots=false", "run_dir=/tmp/aegis_doctest_run"])
        >>> import contextlib, io, shutil
        >>> shutil.rmtree("/tmp/aegis_doctest_run", ignore_errors=True)
        >>> with contextlib.redirect_stderr(io.StringIO()):
        ...     summary = run(cfg)  # doctest: +ELLIPSIS
        | policy | filter | ...
        >>> summary["totals"]["ok"]
        3
    """
    settings = RunSettings.from_config(cfg)
    run_dir = settings.run_dir
    plan = plan_episodes(settings.env.selection())
    method = settings.method
    check_resume_config(run_dir, fingerprint(settings.resolved, settings.resume_ignore))
    episodes_path = run_dir / EPISODES_FILE
    previous = latest_by_key(read_jsonl(episodes_path))
    pending = pending_items(plan, method, previous, retry_errors=settings.retry_errors)
    selected = {item_key(item, method) for item in plan}
    finished = selected - {item_key(item, method) for item in pending}
    done = [r for r in previous if record_key(r) in finished]
    print(f"aegis_gym: {len(plan)} episodes selected, {len(done)} already in {run_dir}, {len(pending)} to run",
          file=sys.stderr)
    outside = sum(record_key(r) not in selected for r in previous)
    if outside:
        print(f"aegis_gym: the table also counts {outside} earlier episodes of this directory outside the "
              f"selection; set hydra.run.dir (or run_dir) to a new directory to leave them out", file=sys.stderr)
    if settings.output.video and video_support() is not None:
        warnings.warn(video_support(), stacklevel=2)
    logger = build_logger(settings)
    logger.start(settings.resolved, str(run_dir))
    try:
        sampled = sampled_episodes(plan, settings.output.sample_episodes)
        progress = EpisodeProgress(len(plan), done, enabled=settings.progress and bool(pending))
        with JsonlWriter(episodes_path) as episodes_out, JsonlWriter(run_dir / TRACES_FILE) as traces_out:
            try:
                for record, trace in _execute(settings, sampled, pending) if pending else ():
                    if trace is not None:
                        traces_out.write(trace)
                    episodes_out.write(record)
                    progress.update(record)
                    logger.log_episode(record)
            finally:
                progress.close()
        records = latest_by_key(read_jsonl(episodes_path))
        traces = latest_by_key(read_jsonl(run_dir / TRACES_FILE))
        summary, paths = write_report(records, run_dir, traces, plots=settings.output.plots)
        logger.log_summary(summary)
    finally:
        logger.close()
    print(markdown_table(summary), end="")
    print(f"table: {paths['table_md']}")
    return summary
