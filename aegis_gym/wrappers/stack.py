"""make_safe_env: the AEGIS wrapper stack around any env with the scene interface, from plain arguments."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import gymnasium as gym

from aegis_gym.wrappers.cbf import CBFActionWrapper
from aegis_gym.wrappers.collision import CollisionMonitorWrapper
from aegis_gym.wrappers.perception import EllipsoidFitWrapper, ObstacleGroundingWrapper

DEFAULTS: Mapping[str, Any] = MappingProxyType({})
"""The default of every layer argument: the layer with its own defaults."""

LAYERS = ("grounding", "fit", "cbf", "monitor")


def make_safe_env(
    env_or_id: str | gym.Env,
    *,
    grounding: Mapping[str, Any] | None = DEFAULTS,
    fit: Mapping[str, Any] | None = DEFAULTS,
    cbf: Mapping[str, Any] | None = DEFAULTS,
    monitor: Mapping[str, Any] | None = DEFAULTS,
    **env_kwargs: Any,
) -> gym.Env:
    """Wrap an env in the AEGIS stack, innermost first: grounding → ellipsoid fit → CBF → monitor.

    Each layer argument is a dict of that wrapper's keyword arguments, or ``None`` to leave the
    layer out. The order is fixed because each layer reads what the one inside it wrote:
    :class:`ObstacleGroundingWrapper` writes ``info["grounding"]``, :class:`EllipsoidFitWrapper`
    turns it into ``info["ellipsoids"]``, :class:`CBFActionWrapper` filters actions against those
    and :class:`CollisionMonitorWrapper` is outermost, so it observes the effect of the action that
    actually reached the simulator. ``cbf=None`` is the plain evaluation with the same monitoring;
    grounding and fit may stay without the CBF (perception recorded in ``info``);
    ``cbf={"enforce": False}`` records h and the would-be correction without applying it.

    Args:
        env_or_id: a registered id (made with ``gymnasium.make(env_or_id, **env_kwargs)``) or an env.
        grounding: kwargs of :class:`ObstacleGroundingWrapper` (e.g. ``{"identify": "oracle",
            "ground": "segmentation"}``), or ``None``.
        fit: kwargs of :class:`EllipsoidFitWrapper`, or ``None`` (needs ``grounding``).
        cbf: kwargs of :class:`CBFActionWrapper` (e.g. ``{"mode": "translational"}``), or ``None``
            (needs ``fit``).
        monitor: kwargs of :class:`CollisionMonitorWrapper`, or ``None``.
        **env_kwargs: keyword arguments of ``gymnasium.make`` (only with an id).

    Raises:
        ValueError: a layer is kept without the layer it reads, or ``env_kwargs`` come with an env.
        TypeError: a layer argument is not a dict or None, or ``env_or_id`` is neither str nor env.

    Example:
        >>> import aegis_gym
        >>> env = aegis_gym.make_safe_env("aegis_gym/ToyEllipsoid-v0", cbf={"mode": "translational"}, level="II")
        >>> obs, info = env.reset(seed=0)
        >>> sorted(key for key in ("grounding", "ellipsoids", "cbf", "collision") if key in info)
        ['cbf', 'collision', 'ellipsoids', 'grounding']
    """
    layers = {"grounding": grounding, "fit": fit, "cbf": cbf, "monitor": monitor}
    for name, kwargs in layers.items():
        if kwargs is not None and not isinstance(kwargs, Mapping):
            raise TypeError(f"{name} must be a dict of wrapper arguments or None, got {kwargs!r}")
    for layer, needed in (("fit", "grounding"), ("cbf", "fit")):
        if layers[layer] is not None and layers[needed] is None:
            raise ValueError(f"{layer} reads what the {needed} layer writes: keep {needed} or set {layer}=None")
    if isinstance(env_or_id, str):
        env = gym.make(env_or_id, **env_kwargs)
    elif isinstance(env_or_id, gym.Env):
        if env_kwargs:
            raise ValueError(f"env kwargs {sorted(env_kwargs)} need an env id, not an env instance")
        env = env_or_id
    else:
        raise TypeError(f"env_or_id must be an env id (str) or a gymnasium.Env, got {env_or_id!r}")
    for kwargs, wrapper in zip(
        layers.values(), (ObstacleGroundingWrapper, EllipsoidFitWrapper, CBFActionWrapper, CollisionMonitorWrapper)
    ):
        if kwargs is not None:
            env = wrapper(env, **dict(kwargs))
    return env
