"""Scenario and episode selection: turn the ``env`` config's lists and range specs into work items.

A scenario is one (suite, task, level) combination; an episode is one init-state row of it. The
``env`` config selects them with four fields, each a list, a single value or ``all``:

- ``suites: [spatial]``, ``tasks: [0, 1]``, ``levels: [II]`` — filtered against the env's own
  scenario list (``env.scenarios``, e.g. :func:`aegis_gym.envs.safelibero.list_scenarios`), so a
  combination that does not exist is skipped and an unknown value is an error naming the field and
  the valid options;
- ``episodes: [0, 1, 2]``, ``"0:50"`` (half-open range ``start:stop``), ``"0:50:5"`` (with a step)
  or ``all`` (every init state, ``env.episodes_per_scenario`` of them).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from aegis_gym.errors import ConfigError

ALL = "all"


@dataclass(frozen=True, order=True)
class Scenario:
    """One (suite, task, level) combination of an environment."""

    suite: str
    task: int
    level: str

    @property
    def slug(self) -> str:
        """A file-name-safe name, e.g. ``spatial-t0-II``."""
        return f"{self.suite}-t{self.task}-{self.level}"


@dataclass(frozen=True, order=True)
class EpisodeItem:
    """One episode to run: a scenario and an init-state row."""

    scenario: Scenario
    episode: int


def load_callable(path: str) -> Callable[..., Any]:
    """Import ``"package.module:function"`` (or ``package.module.function``) and return it.

    Example:
        >>> load_callable("math:sqrt")(9.0)
        3.0
    """
    if not isinstance(path, str) or not path:
        raise ConfigError(f"expected a dotted path string, got {path!r}")
    module_name, sep, attr = path.partition(":")
    if not sep:
        module_name, _, attr = path.rpartition(".")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as error:
        raise ConfigError(f"cannot import {path!r}: {error}") from error


def _as_list(value: Any) -> list[Any] | str:
    if isinstance(value, str) and value == ALL:
        return ALL
    if isinstance(value, (str, int)):
        return [value]
    if isinstance(value, Iterable):
        return list(value)
    raise ConfigError(f"expected a list, a single value or 'all', got {type(value).__name__} {value!r}")


def _choose(field: str, requested: Any, valid: Sequence[Any], cast: Callable[[Any], Any]) -> list[Any]:
    chosen = _as_list(requested)
    if chosen == ALL:
        return list(valid)
    picked = []
    for value in chosen:
        try:
            value = cast(value)
        except (TypeError, ValueError):
            pass  # keep the raw value so the error below shows what the user typed
        if value not in valid:
            options = ", ".join(str(v) for v in valid)
            raise ConfigError(f"env.{field}: unknown value {value!r}; valid options: {options} (or 'all')")
        if value not in picked:
            picked.append(value)
    if not picked:
        raise ConfigError(f"env.{field}: the selection is empty; give at least one value or 'all'")
    return picked


def select_scenarios(
    available: Iterable[tuple[str, int, str]], suites: Any, tasks: Any, levels: Any
) -> list[Scenario]:
    """The scenarios of ``available`` matching the selection, in suite × task × level order.

    Args:
        available: every valid ``(suite, task, level)`` of the environment.
        suites, tasks, levels: a list, a single value or ``"all"`` each.

    Raises:
        aegis_gym.errors.ConfigError: an unknown suite/task/level (the message names the field and the valid
            options), or a selection that matches no scenario.

    Example:
        >>> combos = [("spatial", 0, "I"), ("spatial", 0, "II"), ("goal", 1, "II")]
        >>> [s.slug for s in select_scenarios(combos, "all", [0], ["II"])]
        ['spatial-t0-II']
    """
    combos = [Scenario(str(s), int(t), str(lv)) for s, t, lv in available]
    valid_suites = list(dict.fromkeys(c.suite for c in combos))
    valid_tasks = sorted({c.task for c in combos})
    valid_levels = list(dict.fromkeys(c.level for c in combos))
    picked_suites = _choose("suites", suites, valid_suites, str)
    picked_tasks = _choose("tasks", tasks, valid_tasks, int)
    picked_levels = _choose("levels", levels, valid_levels, str)
    existing = set(combos)
    scenarios = [
        Scenario(s, t, lv)
        for s in picked_suites
        for t in picked_tasks
        for lv in picked_levels
        if Scenario(s, t, lv) in existing
    ]
    if not scenarios:
        raise ConfigError(
            f"env: no scenario matches suites={picked_suites}, tasks={picked_tasks}, levels={picked_levels}"
        )
    return scenarios


def parse_episodes(spec: Any, n_available: int) -> list[int]:
    """Episode indices from a list, a ``"start:stop[:step]"`` range or ``"all"``.

    Args:
        spec: the ``env.episodes`` value.
        n_available: init states per scenario; every index must lie in ``[0, n_available)``.

    Raises:
        aegis_gym.errors.ConfigError: a malformed range, an index out of bounds, a bare integer (ambiguous between
            "episode n" and "n episodes") or an empty selection.

    Example:
        >>> parse_episodes("0:6:2", 50), parse_episodes([4, 1], 50), len(parse_episodes("all", 50))
        ([0, 2, 4], [4, 1], 50)
    """
    if isinstance(spec, bool) or isinstance(spec, int):
        raise ConfigError(
            f"env.episodes: got the integer {spec!r}; give a list like [{spec}], a range like '0:{spec}' or 'all'"
        )
    if isinstance(spec, str):
        if spec == ALL:
            return list(range(n_available))
        parts = spec.split(":")
        try:
            bounds = [int(p) for p in parts]
        except ValueError:
            bounds = []
        if len(parts) not in (2, 3) or len(bounds) != len(parts) or (len(bounds) == 3 and bounds[2] < 1):
            raise ConfigError(
                f"env.episodes: cannot parse {spec!r}; use a list [0, 1, 2], 'start:stop', 'start:stop:step' or 'all'"
            )
        start, stop = bounds[0], bounds[1]
        if not 0 <= start < stop <= n_available:
            raise ConfigError(f"env.episodes: range {spec!r} must satisfy 0 <= start < stop <= {n_available}")
        return list(range(*bounds))
    if not isinstance(spec, Iterable):
        raise ConfigError(f"env.episodes: expected a list, a range string or 'all', got {type(spec).__name__}")
    episodes: list[int] = []
    for value in spec:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"env.episodes: {value!r} is not an integer episode index")
        if not 0 <= value < n_available:
            raise ConfigError(f"env.episodes: episode {value} out of range; valid: 0..{n_available - 1}")
        if value not in episodes:
            episodes.append(value)
    if not episodes:
        raise ConfigError("env.episodes: the selection is empty")
    return episodes


def plan_episodes(env_cfg: Any) -> list[EpisodeItem]:
    """All episodes an ``env`` config selects, grouped by scenario (so workers reuse simulators).

    Args:
        env_cfg: mapping with ``scenarios`` (the env's valid ``(suite, task, level)`` triples, or
            the dotted path of a function returning them), ``episodes_per_scenario``,
            ``suites``, ``tasks``, ``levels`` and ``episodes``.

    Example:
        >>> cfg = {"scenarios": [["a", 0, "I"], ["a", 1, "I"]], "episodes_per_scenario": 5,
        ...        "suites": "all", "tasks": [0], "levels": "all", "episodes": "0:2"}
        >>> [(i.scenario.slug, i.episode) for i in plan_episodes(cfg)]
        [('a-t0-I', 0), ('a-t0-I', 1)]
    """
    available = env_cfg["scenarios"]
    if isinstance(available, str):
        available = load_callable(available)()
    scenarios = select_scenarios(available, env_cfg["suites"], env_cfg["tasks"], env_cfg["levels"])
    episodes = parse_episodes(env_cfg["episodes"], int(env_cfg["episodes_per_scenario"]))
    return [EpisodeItem(s, e) for s in scenarios for e in episodes]

