"""Resume: which selected episodes a run directory still lacks, and a guard against mixing configs.

Rerunning into an existing run directory skips every episode already recorded with
``status="ok"`` (and, with ``resume.retry_errors=false``, those recorded as errors too), keyed by
:data:`aegis_gym.pipeline.results.KEY_FIELDS`. The directory also keeps ``resume_config.json``:
the result-relevant part of the config (everything except the keys in ``resume.ignore``, such
as the episode selection, server addresses and worker count). Resuming with a config that
changes any other value (say ``filter.alpha``) would mix two experiments in one table, so it
fails with the differing keys instead.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from aegis_gym.errors import ConfigError
from aegis_gym.pipeline.results import record_key
from aegis_gym.pipeline.selection import EpisodeItem

RESUME_CONFIG_FILE = "resume_config.json"
FINGERPRINT_SECTIONS = ("env", "policy", "filter", "perception", "monitor", "variant", "seed")


class ResumeConflictError(ConfigError):
    """The run directory holds episodes of a different config; resuming would mix two experiments."""


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, Mapping):
        flat: dict[str, Any] = {}
        for key, value in tree.items():
            flat |= _flatten(value, f"{prefix}{key}.")
        return flat
    return {prefix.rstrip("."): tree}


def fingerprint(settings: Mapping[str, Any], ignore: Iterable[str] = ()) -> dict[str, Any]:
    """The dotted ``key -> value`` map that must stay equal for a run directory to be resumed.

    Args:
        settings: the resolved config as plain containers.
        ignore: dotted keys (or key prefixes) left out, e.g. ``env.episodes`` or ``policy.host``.

    Example:
        >>> fingerprint({"env": {"id": "x", "episodes": [0]}, "seed": 0, "workers": 2}, ignore=["env.episodes"])
        {'env.id': 'x', 'seed': 0}
    """
    ignored = tuple(ignore)
    flat = _flatten({k: settings.get(k) for k in FINGERPRINT_SECTIONS if k in settings})
    return {
        k: v for k, v in sorted(flat.items())
        if not any(k == i or k.startswith(i + ".") for i in ignored)
    }


def check_resume_config(run_dir: str | os.PathLike, current: dict[str, Any]) -> None:
    """Store ``current`` in a new run directory, or check it equals the stored one.

    Raises:
        ResumeConflictError: the run directory was filled with a different config; the message
            lists the differing keys and how to start a fresh directory.
    """
    path = Path(run_dir) / RESUME_CONFIG_FILE
    current = json.loads(json.dumps(current))  # tuples -> lists, as stored
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(current, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        return
    stored = json.loads(path.read_text(encoding="utf-8"))
    unset = "<unset>"
    differing = sorted(k for k in stored.keys() | current.keys() if stored.get(k, unset) != current.get(k, unset))
    if differing:
        changes = "; ".join(f"{k}: {stored.get(k, unset)!r} -> {current.get(k, unset)!r}" for k in differing)
        raise ResumeConflictError(
            f"run directory {str(run_dir)!r} holds episodes of a different config ({changes}); "
            "resuming would mix them. Use another experiment_name (or hydra.run.dir / run_dir), "
            "or delete the directory to start over."
        )


def pending_items(
    plan: Sequence[EpisodeItem], method: Mapping[str, str], previous: Iterable[dict[str, Any]], *, retry_errors: bool
) -> list[EpisodeItem]:
    """The episodes of ``plan`` that ``previous`` records do not cover yet, in plan order.

    Example:
        >>> from aegis_gym.pipeline.selection import Scenario
        >>> plan = [EpisodeItem(Scenario("s", 0, "I"), e) for e in range(3)]
        >>> method = {"policy": "p", "filter": "none", "perception": "none", "variant": ""}
        >>> done = [{"suite": "s", "task": 0, "level": "I", "episode": 1, "status": "ok", **method}]
        >>> [i.episode for i in pending_items(plan, method, done, retry_errors=True)]
        [0, 2]
    """
    finished = {record_key(r) for r in previous if r["status"] == "ok" or not retry_errors}
    return [item for item in plan if item_key(item, method) not in finished]


def item_key(item: EpisodeItem, method: Mapping[str, str]) -> tuple:
    """The :func:`~aegis_gym.pipeline.results.record_key` the episode's record will have."""
    s = item.scenario
    return record_key({"suite": s.suite, "task": s.task, "level": s.level, "episode": item.episode, **method})
