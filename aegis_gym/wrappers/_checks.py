"""Checks shared by the wrappers: the scene they read and the info keys their producers write."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium import spaces

from aegis_gym.envs.scene import SceneInterface
from aegis_gym.errors import StackError


def require_scene(env: gym.Env, wrapper: str) -> None:
    """Raise TypeError unless ``env.unwrapped.scene`` implements :class:`SceneInterface`."""
    scene = getattr(env.unwrapped, "scene", None)
    if not isinstance(scene, SceneInterface):
        raise TypeError(
            f"{wrapper} needs env.unwrapped.scene implementing aegis_gym.envs.scene.SceneInterface; "
            f"{type(env.unwrapped).__name__} has scene={type(scene).__name__}"
        )


def require_pose_actions(env: gym.Env, wrapper: str) -> None:
    """Raise TypeError unless the action space is a 7-D Box (OSC_POSE: 3 translation, 3 rotation, gripper)."""
    space = env.action_space
    if not isinstance(space, spaces.Box) or space.shape != (7,):
        raise TypeError(f"{wrapper} needs a Box action space of shape (7,) (OSC_POSE deltas); got {space}")


def require_info(info: dict[str, Any], key: str, consumer: str, producer: str) -> Any:
    """``info[key]``, or a :class:`~aegis_gym.errors.StackError` that says which wrapper to add and where."""
    if key not in info:
        raise StackError(
            f"{consumer} needs info[{key!r}], which the inner env did not return: put {producer} inside "
            f"{consumer} (aegis_gym.make_safe_env builds the stack in the right order)"
        )
    return info[key]
