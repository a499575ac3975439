"""Episode records on disk: one JSON object per line, appended and fsync'ed as each episode ends.

``episodes.jsonl`` is the single source of truth of a run: resume, the summary table, the plots
and ``aegis-gym report`` are all computed from it. A job killed mid-write leaves at most one
partial last line; :func:`read_jsonl` ignores it and :class:`JsonlWriter` cuts it off before
appending, so a killed job loses at most the episode in flight.

Record fields (see docs/pipeline.md): scenario (``suite``, ``task``, ``level``, ``task_name``,
``instruction``, ``episode``), method (``policy``, ``filter``, ``perception``, ``variant``),
outcome (``success``, ``steps``, ``horizon``, ``collided_displacement``, ``collided_contact``,
``first_step_displacement``, ``first_step_contact``, ``contact_count``, ``displacement``,
``collision_cause``, ``collision_body``, ``h_min``, ``intervention_count``, ``release_held_steps``), the
policy boundary (``action_clipped_steps``, ``action_max_overshoot``), timings (``wall_s``, ``policy_ms``,
``filter_us``, ``perception_ms``) and ``status`` (``ok``/``error``) with ``error`` (the error text, "" when
ok).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

EPISODES_FILE = "episodes.jsonl"
TRACES_FILE = "traces.jsonl"
KEY_FIELDS = ("suite", "task", "level", "episode", "policy", "filter", "perception", "variant")
MERGE_FIELDS = (*KEY_FIELDS, "seed")
"""Across run directories the seed tells repeats apart (within one directory it is fixed)."""


def record_key(record: dict[str, Any], fields: Sequence[str] = KEY_FIELDS) -> tuple:
    """The resume key of a record: scenario, episode and method (or the values of ``fields``).

    Example:
        >>> record_key({"suite": "spatial", "task": 0, "level": "II", "episode": 3, "policy": "scripted",
        ...             "filter": "none", "perception": "none", "variant": ""})
        ('spatial', 0, 'II', 3, 'scripted', 'none', 'none', '')
    """
    missing = [f for f in fields if f not in record]
    if missing:
        raise ValueError(f"record lacks key fields {missing}: {record!r}")
    return tuple(record[f] for f in fields)


def to_jsonable(value: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays become Python numbers/lists, non-finite floats None.

    Example:
        >>> to_jsonable({"h": float("inf"), "xs": (1, 2.5)})
        {'h': None, 'xs': [1, 2.5]}
    """
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return to_jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class JsonlWriter:
    """Append JSON lines to a file, each flushed and fsync'ed before :meth:`write` returns.

    Args:
        path: the file; created if missing. A partial last line (from a killed writer) is cut off.

    Example:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "x.jsonl"
        >>> with JsonlWriter(path) as out:
        ...     out.write({"a": 1})
        >>> read_jsonl(path)
        [{'a': 1}]
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        _cut_partial_line(self.path)
        self._file = open(self.path, "a", encoding="utf-8")

    def write(self, record: dict[str, Any]) -> None:
        self._file.write(json.dumps(to_jsonable(record), allow_nan=False) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _cut_partial_line(path: Path) -> None:
    if not path.exists():
        return
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end != len(data):
        with open(path, "r+b") as f:
            f.truncate(end)


def _iter_lines(path: Path) -> Iterator[dict[str, Any]]:
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, start=1):
            if not line.endswith("\n"):
                return  # the line a killed writer did not finish
            try:
                yield json.loads(line)
            except json.JSONDecodeError:
                warnings.warn(f"{path}:{number}: skipping a line that is not JSON", stacklevel=3)


def read_jsonl(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Every complete JSON line of ``path`` ([] if the file does not exist)."""
    path = Path(path)
    return list(_iter_lines(path)) if path.exists() else []


def latest_by_key(records: Iterable[dict[str, Any]], fields: Sequence[str] = KEY_FIELDS) -> list[dict[str, Any]]:
    """One record per :func:`record_key` over ``fields``, the last one written winning (a retried episode).

    Example:
        >>> base = {"suite": "s", "task": 0, "level": "I", "policy": "p", "filter": "f", "perception": "x",
        ...         "variant": ""}
        >>> rows = [dict(base, episode=0, status="error"), dict(base, episode=0, status="ok")]
        >>> [r["status"] for r in latest_by_key(rows)]
        ['ok']
    """
    latest: dict[tuple, dict[str, Any]] = {}
    for record in records:
        key = record_key(record, fields)
        latest.pop(key, None)
        latest[key] = record
    return list(latest.values())


def find_episode_files(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Every ``episodes.jsonl`` in or below the given run directories (or the files themselves).

    Raises:
        FileNotFoundError: a path that does not exist or holds no episodes file.
    """
    found: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if path.is_file():
            hits = [path]
        elif path.is_dir():
            hits = sorted(path.rglob(EPISODES_FILE))
        else:
            raise FileNotFoundError(f"run directory {str(path)!r} does not exist")
        if not hits:
            raise FileNotFoundError(f"no {EPISODES_FILE} in or below {str(path)!r}")
        found.extend(h for h in hits if h not in found)
    return found
