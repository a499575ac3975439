"""Objects from settings: the policy, the env of a scenario with its safety stack, the logger.

Every function here takes :class:`~aegis_gym.pipeline.settings.RunSettings` (or a part of it)
and builds one thing; heavy imports (Gymnasium envs, wrappers, the VLM client) happen inside
the function that needs them, in the process that uses them.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from aegis_gym.errors import ConfigError
from aegis_gym.pipeline.selection import Scenario
from aegis_gym.pipeline.settings import PolicySettings, RunSettings
from aegis_gym.policies.base import Policy


def instantiate(node: Mapping[str, Any]) -> Any:
    """``hydra.utils.instantiate`` of a plain ``{_target_: ..., **kwargs}`` mapping (containers converted)."""
    from hydra.utils import instantiate as hydra_instantiate

    return hydra_instantiate(dict(node), _convert_="all")


def build_policy(settings: PolicySettings) -> Policy:
    """Instantiate the policy: ``_target_`` plus its constructor arguments.

    With the registry's ``aegis_gym.policies.make_policy`` as target, ``name`` picks the policy;
    with any other target (a user's class, ``policy._target_=my_pkg.MyPolicy``) ``name`` is only
    the label in records and tables.

    Raises:
        aegis_gym.errors.ConfigError: the target does not build an
            :class:`aegis_gym.policies.Policy` (the episode loop calls its hooks).
    """
    policy = instantiate(settings.target)
    if not isinstance(policy, Policy):
        raise ConfigError(
            f"policy._target_={settings.target['_target_']!r} built a {type(policy).__name__}, not an "
            "aegis_gym.policies.Policy: subclass it (only act() is required)"
        )
    return policy


def build_env(settings: RunSettings, scenario: Scenario) -> Any:
    """The environment of ``scenario`` with the safety stack of the settings.

    The base env is ``gymnasium.make(env.id, **{field: scenario.field for field in
    env.scenario_args}, **env.kwargs)`` (plus ``horizon`` when set, and ``render_mode`` when
    videos are on). :func:`aegis_gym.wrappers.make_safe_env` then adds grounding, ellipsoid fit
    and CBF from ``perception`` and ``filter`` — or, without ``filter``, only the collision
    monitor, so the bare policy is measured the same way.
    """
    import gymnasium as gym

    import aegis_gym  # noqa: F401 - registers the env ids
    from aegis_gym.wrappers.stack import make_safe_env

    env = settings.env
    kwargs = {field: getattr(scenario, field) for field in env.scenario_args} | env.kwargs
    if env.horizon is not None:
        kwargs["horizon"] = env.horizon
    if settings.output.video:
        kwargs["render_mode"] = "rgb_array"
    base = gym.make(env.id, **kwargs)
    safety = settings.safety
    if safety is None:
        return make_safe_env(base, grounding=None, fit=None, cbf=None, monitor=settings.monitor)
    return make_safe_env(base, grounding=safety.grounding, fit=safety.fit, cbf=safety.cbf, monitor=settings.monitor)


def build_logger(settings: RunSettings) -> Any:
    """The experiment logger of ``logger=...`` (``NullLogger`` or ``WandbLogger``)."""
    return instantiate(settings.logger)


def check_perception(settings: RunSettings) -> None:
    """With the filter on and ``identify=vlm``, ask the VLM endpoint once (no retries) before starting.

    Raises:
        aegis_gym.perception.identify.VLMUnavailableError: the endpoint does not answer.
    """
    grounding = settings.safety.grounding if settings.safety is not None else {}
    if grounding.get("identify") == "vlm":
        from aegis_gym.perception.identify import VLMClient

        vlm = dict(grounding["vlm"])
        VLMClient(vlm.pop("base_url"), vlm.pop("model"), **vlm).check()


def safety_layers(conf_dir: str | os.PathLike, filter_name: str, perception: str = "oracle_seg") -> dict[str, dict[str, Any]]:
    """``make_safe_env``'s ``grounding``, ``fit`` and ``cbf`` arguments of ``+filter=<filter_name>``
    with ``perception=<perception>``, composed from the Hydra configs in ``conf_dir``: scripts and
    tests build the layer from the same files as ``run.py``, never from a copy.

    Example:
        >>> from pathlib import Path
        >>> layers = safety_layers(Path("conf").absolute(), "aegis_wb")
        >>> sorted(layers), layers["fit"]["protect"], layers["grounding"]["obstacle_set"]
        (['cbf', 'fit', 'grounding'], ['gripper', 'carried_object', 'arm'], 'with_support')
    """
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(Path(conf_dir).absolute()), version_base="1.3"):
        cfg = compose("config", [f"+filter={filter_name}", f"perception={perception}"])
    safety = RunSettings.from_config(cfg, run_dir=os.devnull).safety
    return {"grounding": dict(safety.grounding), "fit": dict(safety.fit), "cbf": dict(safety.cbf)}
