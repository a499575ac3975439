"""The worker pool: episodes in spawned processes, records back to the one writing process.

The parent assigns every episode itself (:class:`Dispatcher`), keeping each worker on the
scenario whose simulator it has built, so it always knows what a worker holds: a worker that
dies (a simulator segfault, the OOM killer) is replaced and its episode recorded as an error.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from aegis_gym.errors import AegisGymError
from aegis_gym.pipeline.episode import EpisodeRunner, episode_seed, mark_failed, new_record
from aegis_gym.pipeline.selection import EpisodeItem, Scenario
from aegis_gym.pipeline.settings import RunSettings

WORKER_RESTARTS_PER_WORKER = 3
RESULT_POLL_S = 1.0

Result = tuple[dict[str, Any], "dict[str, Any] | None"]


class WorkerCrashError(AegisGymError, RuntimeError):
    """Worker processes kept dying (more than ``WORKER_RESTARTS_PER_WORKER`` per worker)."""


class Dispatcher:
    """Hands out pending episodes, keeping a worker on the scenario whose simulator it has built.

    Example:
        >>> a, b = Scenario("s", 0, "I"), Scenario("s", 1, "I")
        >>> d = Dispatcher([EpisodeItem(a, 0), EpisodeItem(a, 1), EpisodeItem(b, 0)])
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


def _worker_main(settings: RunSettings, sampled: set, tasks: Any, results: Any, worker_id: int) -> None:
    runner = EpisodeRunner(settings, sampled)
    try:
        while (item := tasks.get()) is not None:
            results.put((worker_id, runner.run(item)))
    finally:
        runner.close()


@dataclass
class _Worker:
    process: Any
    tasks: Any
    scenario: Scenario | None = None
    item: EpisodeItem | None = None


def run_in_workers(
    settings: RunSettings, sampled: set[tuple[str, int]], pending: Sequence[EpisodeItem], workers: int
) -> Iterator[Result]:
    """Run ``pending`` in ``workers`` spawned processes; yield ``(record, trace)`` as episodes end.

    Raises:
        WorkerCrashError: more than ``WORKER_RESTARTS_PER_WORKER × workers`` workers died.
    """
    context = mp.get_context("spawn")
    results = context.Queue()
    dispatcher = Dispatcher(pending)
    pool: dict[int, _Worker] = {}

    def give(worker: _Worker) -> None:
        busy = {w.scenario for w in pool.values() if w is not worker and w.item is not None}
        worker.item = dispatcher.next_for(worker.scenario, busy)
        if worker.item is not None:
            worker.scenario = worker.item.scenario
        worker.tasks.put(worker.item)

    def start(worker_id: int) -> None:
        tasks = context.Queue()
        process = context.Process(
            target=_worker_main, args=(settings, sampled, tasks, results, worker_id), daemon=True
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
                    record = new_record(worker.item, settings.method, episode_seed(settings.seed, worker.item))
                    yield mark_failed(record, died), None
                    restarts += 1
                    if restarts > WORKER_RESTARTS_PER_WORKER * workers:
                        raise WorkerCrashError(f"{restarts} worker processes died; see their errors above") from None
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
