"""The run's settings: the Hydra config parsed and checked once into frozen dataclasses.

The Hydra config (``conf/``) is the user interface; :meth:`RunSettings.from_config` turns its
resolved form into typed objects, so a missing key or a bad value fails here, before anything
runs, with a message naming the key. Everything downstream (building the env and the policy,
the workers, the run) reads attributes, never strings. The nested constructor arguments
(``env.kwargs``, ``filter.cbf``, ``perception.grounding``, ...) stay plain dicts: they are
passed on as keyword arguments and checked by the classes that take them.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from aegis_gym.checks import count
from aegis_gym.errors import ConfigError

NO_FILTER = "none"
MAKE_POLICY = "aegis_gym.policies.make_policy"
ENV_FACING_POLICY_KEYS = ("cameras", "camera_size")
"""Keys of the ``policy`` node that describe the observation the policy reads: the env config
interpolates them (``env.kwargs.cameras: ${policy.cameras}``), the policy's constructor never sees them."""


def _dotted(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _get(node: Mapping[str, Any], key: str, where: str) -> Any:
    """``node[key]``; ``where`` is the dotted path of ``node`` in the config ("" = the root)."""
    if not isinstance(node, Mapping):
        raise ConfigError(f"{where} must be a mapping, got {type(node).__name__} {node!r}")
    if key not in node:
        raise ConfigError(f"the config has no key {_dotted(where, key)}")
    return node[key]


def _flag(node: Mapping[str, Any], key: str, where: str) -> bool:
    value = _get(node, key, where)
    if not isinstance(value, bool):
        raise ConfigError(f"{_dotted(where, key)} must be true or false, got {value!r}")
    return value


def method_names(config: Mapping[str, Any]) -> dict[str, str]:
    """``policy``, ``filter``, ``perception`` and ``variant`` of a resolved config (the record's method).

    Without a ``filter`` node the bare policy runs: filter and perception are ``"none"``.

    Example:
        >>> method_names({"policy": {"name": "scripted"}, "perception": {"name": "oracle_seg"}, "variant": ""})
        {'policy': 'scripted', 'filter': 'none', 'perception': 'none', 'variant': ''}
    """
    safety = config.get("filter")
    return {
        "policy": str(_get(_get(config, "policy", ""), "name", "policy")),
        "filter": str(_get(safety, "name", "filter")) if safety else NO_FILTER,
        "perception": str(_get(_get(config, "perception", ""), "name", "perception")) if safety else NO_FILTER,
        "variant": str(config.get("variant") or ""),
    }


@dataclass(frozen=True)
class EnvSettings:
    """The ``env`` group: which env, its scenario list and selection, its constructor arguments."""

    id: str
    name: str
    scenarios: Any
    """The env's valid ``(suite, task, level)`` triples, or the dotted path of a function returning them."""
    scenario_args: tuple[str, ...]
    """Scenario fields passed to ``gymnasium.make`` (SafeLIBERO: suite, task, level)."""
    episodes_per_scenario: int
    suites: Any
    tasks: Any
    levels: Any
    episodes: Any
    horizon: int | None
    kwargs: dict[str, Any]

    @classmethod
    def parse(cls, node: Mapping[str, Any]) -> EnvSettings:
        horizon = _get(node, "horizon", "env")
        scenario_args = _get(node, "scenario_args", "env")
        if not isinstance(scenario_args, (list, tuple)) or not all(isinstance(a, str) for a in scenario_args):
            raise ConfigError(f"env.scenario_args must be a list of field names, got {scenario_args!r}")
        kwargs = _get(node, "kwargs", "env")
        if not isinstance(kwargs, Mapping):
            raise ConfigError(f"env.kwargs must be a mapping of constructor arguments, got {kwargs!r}")
        return cls(
            id=str(_get(node, "id", "env")),
            name=str(_get(node, "name", "env")),
            scenarios=_get(node, "scenarios", "env"),
            scenario_args=tuple(scenario_args),
            episodes_per_scenario=count("env.episodes_per_scenario", _get(node, "episodes_per_scenario", "env")),
            suites=_get(node, "suites", "env"),
            tasks=_get(node, "tasks", "env"),
            levels=_get(node, "levels", "env"),
            episodes=_get(node, "episodes", "env"),
            horizon=None if horizon is None else count("env.horizon", horizon),
            kwargs=dict(kwargs),
        )

    def selection(self) -> dict[str, Any]:
        """The fields :func:`aegis_gym.pipeline.selection.plan_episodes` reads."""
        return {"scenarios": self.scenarios, "episodes_per_scenario": self.episodes_per_scenario,
                "suites": self.suites, "tasks": self.tasks, "levels": self.levels, "episodes": self.episodes}


@dataclass(frozen=True)
class PolicySettings:
    """The ``policy`` group: the label in records and what to instantiate."""

    name: str
    target: dict[str, Any]
    """``_target_`` plus constructor arguments, for ``hydra.utils.instantiate``."""

    @classmethod
    def parse(cls, node: Mapping[str, Any]) -> PolicySettings:
        name = str(_get(node, "name", "policy"))
        if "_target_" not in node:
            raise ConfigError("policy._target_ is missing: set it to aegis_gym.policies.make_policy or your class")
        target = {k: v for k, v in node.items() if k not in ENV_FACING_POLICY_KEYS}
        if target["_target_"] != MAKE_POLICY:
            target.pop("name")  # a user's class: the name is only the label in records and tables
        cameras = node.get("cameras", [])
        if not isinstance(cameras, (list, tuple)) or not all(isinstance(c, str) for c in cameras):
            raise ConfigError(f"policy.cameras must be a list of camera names, got {cameras!r}")
        return cls(name=name, target=target)


@dataclass(frozen=True)
class SafetySettings:
    """``filter`` and ``perception`` together: the AEGIS layer's wrapper arguments.

    ``grounding`` is ``perception.grounding`` with ``filter.grounding`` (optional) merged over it: the
    perception preset says how to see, the filter what to protect against (its obstacle set).
    """

    name: str
    perception: str
    grounding: dict[str, Any]
    fit: dict[str, Any]
    cbf: dict[str, Any]

    @classmethod
    def parse(cls, safety: Mapping[str, Any], perception: Mapping[str, Any]) -> SafetySettings:
        return cls(
            name=str(_get(safety, "name", "filter")),
            perception=str(_get(perception, "name", "perception")),
            # the filter may add grounding arguments (its obstacle set, the carried object) over the perception's
            grounding={**_get(perception, "grounding", "perception"), **(safety.get("grounding") or {})},
            fit=dict(_get(safety, "fit", "filter")),
            cbf=dict(_get(safety, "cbf", "filter")),
        )


@dataclass(frozen=True)
class OutputSettings:
    """The ``output`` node: traces, plots and videos."""

    sample_episodes: int
    plots: bool
    video: bool
    video_fps: int

    @classmethod
    def parse(cls, node: Mapping[str, Any]) -> OutputSettings:
        return cls(
            sample_episodes=count("output.sample_episodes", _get(node, "sample_episodes", "output"), minimum=0),
            plots=_flag(node, "plots", "output"),
            video=_flag(node, "video", "output"),
            video_fps=count("output.video_fps", _get(node, "video_fps", "output")),
        )


@dataclass(frozen=True)
class RunSettings:
    """Everything one run (one Hydra job) needs, parsed from its config.

    Build it with :meth:`from_config`. Picklable: the worker processes receive it.
    """

    run_dir: Path
    workers: int
    seed: int
    progress: bool
    env: EnvSettings
    policy: PolicySettings
    safety: SafetySettings | None
    """``None`` without ``+filter=...``: the bare policy under the collision monitor only."""
    monitor: dict[str, Any]
    output: OutputSettings
    retry_errors: bool
    resume_ignore: tuple[str, ...]
    logger: dict[str, Any]
    method: dict[str, str]
    """``policy``, ``filter``, ``perception``, ``variant``: the method fields of every record."""
    resolved: dict[str, Any]
    """The whole resolved config (less ``hydra``): the resume fingerprint and the loggers' record of it."""

    @classmethod
    def from_config(cls, cfg: DictConfig | Mapping[str, Any], run_dir: str | os.PathLike | None = None) -> RunSettings:
        """Parse a composed config (or its resolved container).

        Args:
            cfg: the config of ``conf/config.yaml`` and its groups.
            run_dir: where the run writes; default ``cfg.run_dir``, else Hydra's output directory.

        Raises:
            aegis_gym.errors.ConfigError: a missing key or a bad value (the message names the key).

        Example:
            >>> from hydra import compose, initialize_config_dir
            >>> with initialize_config_dir(str(Path("conf").absolute()), version_base="1.3"):
            ...     cfg = compose("config", ["env=toy", "policy=random", "workers=2"])
            >>> settings = RunSettings.from_config(cfg, run_dir="/tmp/aegis_run")
            >>> settings.workers, settings.env.id, settings.safety, settings.method["policy"]
            (2, 'aegis_gym/ToyEllipsoid-v0', None, 'random')
        """
        if isinstance(cfg, DictConfig):
            resolved = OmegaConf.to_container(cfg, resolve=True)
        else:
            resolved = dict(cfg)
        resolved.pop("hydra", None)
        safety = resolved.get("filter")
        resume = _get(resolved, "resume", "")
        ignore = _get(resume, "ignore", "resume")
        if not isinstance(ignore, (list, tuple)):
            raise ConfigError(f"resume.ignore must be a list of dotted keys, got {ignore!r}")
        monitor = _get(resolved, "monitor", "")
        return cls(
            run_dir=_run_dir(resolved, run_dir),
            workers=count("workers", _get(resolved, "workers", "")),
            seed=count("seed", _get(resolved, "seed", ""), minimum=0),
            progress=_flag(resolved, "progress", ""),
            env=EnvSettings.parse(_get(resolved, "env", "")),
            policy=PolicySettings.parse(_get(resolved, "policy", "")),
            safety=SafetySettings.parse(safety, _get(resolved, "perception", "")) if safety else None,
            monitor=dict(monitor),
            output=OutputSettings.parse(_get(resolved, "output", "")),
            retry_errors=_flag(resume, "retry_errors", "resume"),
            resume_ignore=tuple(str(key) for key in ignore),
            logger=dict(_get(resolved, "logger", "")),
            method=method_names(resolved),
            resolved=resolved,
        )


def _run_dir(resolved: Mapping[str, Any], run_dir: str | os.PathLike | None) -> Path:
    if run_dir is not None:
        return Path(run_dir)
    if resolved.get("run_dir"):
        return Path(resolved["run_dir"])
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return Path(HydraConfig.get().runtime.output_dir)
    raise ConfigError("run_dir is not set: pass run_dir=<directory> when calling run(cfg) outside @hydra.main")
