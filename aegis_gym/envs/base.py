"""What the aegis_gym envs (SafeLIBERO, the toy world) share.

:class:`SceneEnv` is the base class of both: the Gymnasium side (episode selection from
``reset(options={"episode": …})`` or the seed, ``render()``, ``request_images()``, the base
``info`` dict of docs/info_contract.md) around a ``scene`` implementing
:class:`aegis_gym.envs.scene.ContactScene`. The module-level helpers check the arguments both envs
take (cameras, image sizes, render mode) and build what both build (image observation entries,
box corners).

Render on demand. Images are the expensive part of an observation (two 128² cameras cost about
150 ms a step on a CPU renderer), and a chunked VLA reads them on one step in five or eight.
``observation_images="on_request"`` renders them only for the step after a call to
``env.unwrapped.request_images()``; on other steps the image entries are zeros of the right shape
and dtype (one shared read-only array each), so the observation space still holds and nothing in a
user's loop has to change shape. ``"every_step"`` (the default) renders every step, as robosuite
does. Resets always render. ``info["images_rendered"]`` says, on every reset and step, whether the
observation's images are fresh (``False`` when the observation has no images).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

OBSERVATION_IMAGE_MODES = ("every_step", "on_request")
IMAGE_SUFFIXES = ("_image", "_depth", "_segmentation")
RENDER_MODES = ("rgb_array",)
MIN_IMAGE_SIDE = 8
BOX_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
"""(8, 3): the corners of the unit cube [-1, 1]³."""


def check_render_mode(render_mode: str | None) -> str | None:
    """``render_mode`` if it is ``None`` or ``"rgb_array"``, else ``ValueError``."""
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
    return render_mode


def check_cameras(cameras: Iterable[str] | None, valid: Iterable[str]) -> tuple[str, ...]:
    """``cameras`` as a tuple of distinct names from ``valid``, else ``ValueError`` listing them."""
    cameras, valid = tuple(cameras or ()), list(valid)
    if any(camera not in valid for camera in cameras) or len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras must be distinct names from {valid}, got {list(cameras)}")
    return cameras


def image_shape(size: int | tuple[int, int], name: str) -> tuple[int, int]:
    """An image size given as an int (square) or a (height, width) pair, each side an int >= 8.

    Example:
        >>> image_shape(64, "camera_size"), image_shape((48, 64), "camera_size")
        ((64, 64), (48, 64))
    """
    sides = (size, size) if np.isscalar(size) else tuple(size)
    if len(sides) != 2 or any(isinstance(s, bool) or int(s) != s or s < MIN_IMAGE_SIDE for s in sides):
        raise ValueError(f"{name} must be an int >= {MIN_IMAGE_SIDE} or a (height, width) pair, got {size!r}")
    return int(sides[0]), int(sides[1])


def image_spaces(cameras: Iterable[str], shape: tuple[int, int], *, rgb: bool, depth: bool, segmentation: bool,
                 max_depth: float) -> dict[str, spaces.Box]:
    """The image entries of an observation: ``<camera>_image`` (uint8 RGB), ``_depth`` (float32
    metres), ``_segmentation`` (int32 geom id, -1 background) for each camera."""
    h, w = shape
    entries: dict[str, spaces.Box] = {}
    for camera in cameras:
        if rgb:
            entries[f"{camera}_image"] = spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8)
        if depth:
            entries[f"{camera}_depth"] = spaces.Box(0.0, max_depth, shape=(h, w), dtype=np.float32)
        if segmentation:
            entries[f"{camera}_segmentation"] = spaces.Box(-1, 2**31 - 2, shape=(h, w), dtype=np.int32)
    return entries


def box_corners(half_extents: np.ndarray, rotation: np.ndarray, position: np.ndarray,
                center: np.ndarray | None = None) -> np.ndarray:
    """(8, 3) world corners of a box with ``half_extents`` about ``center`` (its own frame), posed by
    ``rotation`` (3, 3) and ``position`` (3,).

    Example:
        >>> box_corners(np.array([1.0, 2.0, 3.0]), np.eye(3), np.array([10.0, 0.0, 0.0])).max(axis=0).tolist()
        [11.0, 2.0, 3.0]
    """
    local = BOX_CORNER_SIGNS * half_extents if center is None else center + BOX_CORNER_SIGNS * half_extents
    return local @ np.asarray(rotation).T + position


class ObservationImages:
    """Which steps render the observation's images, and the blank images of the others.

    Args:
        mode: ``"every_step"`` or ``"on_request"``.
        observation_space: the env's ``Dict`` observation space; its image entries are the keys
            ending in ``_image``, ``_depth`` or ``_segmentation``.

    Example:
        >>> from gymnasium import spaces
        >>> import numpy as np
        >>> space = spaces.Dict({"pos": spaces.Box(-1, 1, (3,)), "cam_image": spaces.Box(0, 255, (2, 2, 3), np.uint8)})
        >>> images = ObservationImages("on_request", space)
        >>> images.render_next_step()
        False
        >>> images.request(); images.render_next_step(), images.render_next_step()
        (True, False)
        >>> images.blank["cam_image"].shape, images.blank["cam_image"].flags.writeable
        ((2, 2, 3), False)
    """

    def __init__(self, mode: str, observation_space: spaces.Dict) -> None:
        if mode not in OBSERVATION_IMAGE_MODES:
            raise ValueError(f"observation_images must be one of {list(OBSERVATION_IMAGE_MODES)}, got {mode!r}")
        self.mode = mode
        self.blank: dict[str, np.ndarray] = {}
        for key, space in observation_space.spaces.items():
            if key.endswith(IMAGE_SUFFIXES):
                zeros = np.zeros(space.shape, dtype=space.dtype)
                zeros.flags.writeable = False
                self.blank[key] = zeros
        self._requested = False

    @property
    def has_images(self) -> bool:
        """Whether the observation has image entries at all."""
        return bool(self.blank)

    def request(self) -> None:
        """Render the images of the next step's observation (``on_request``; nothing in ``every_step``)."""
        if self.mode == "on_request":
            self._requested = True

    def reset(self) -> None:
        """A new episode: a pending request is dropped (resets render anyway)."""
        self._requested = False

    def render_next_step(self) -> bool:
        """Whether the step about to run renders its images (consumes a request)."""
        if not self.blank:
            return False
        if self.mode == "every_step":
            return True
        requested, self._requested = self._requested, False
        return requested


class SceneEnv(gym.Env):
    """The base of the aegis_gym envs: Gymnasium plumbing around a ``scene`` (ContactScene).

    A subclass sets in ``__init__`` ``self.render_mode`` (see :func:`check_render_mode`),
    ``self._images`` (:class:`ObservationImages`), ``self._episode = -1`` and ``self._steps = 0``;
    it provides :attr:`scene` and :meth:`_scenario_info`; its ``reset`` calls
    ``super().reset(seed=seed)`` and then :meth:`_select_episode`.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 20}

    @property
    def scene(self):
        """The scene interface (:class:`aegis_gym.envs.scene.ContactScene`)."""
        raise NotImplementedError

    def request_images(self) -> None:
        """Render the cameras into the next step's observation (``observation_images="on_request"``).

        One-shot: the step after that has zero images again unless requested too. Does nothing in
        ``"every_step"`` mode, where every step renders.
        """
        self._images.request()

    def render(self):
        """The upright agent view at ``scene_camera_size`` (``render_mode="rgb_array"``), else ``None``."""
        if self.render_mode != "rgb_array":
            return None
        return self.scene.camera_frame("agentview", rgb=True).rgb

    def _select_episode(self, seed: int | None, options: dict[str, Any] | None, count: int | None) -> int:
        """The episode to start: ``options["episode"]``, else ``seed`` (modulo ``count``), else a draw
        from ``self.np_random``. ``count`` = how many episodes exist (``None``: any int >= 0)."""
        options = dict(options or {})
        unknown = set(options) - {"episode"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid: ['episode']")
        episode = options.get("episode")
        if episode is None:
            if seed is not None:
                episode = seed % count if count is not None else seed
            else:
                episode = int(self.np_random.integers(count if count is not None else 2**31 - 1))
        if isinstance(episode, bool) or not isinstance(episode, (int, np.integer)) or episode < 0 or (
                count is not None and episode >= count):
            valid = f"0..{count - 1}" if count is not None else "any int >= 0"
            raise ValueError(f"unknown episode {episode!r}; valid episodes: {valid}")
        self._images.reset()
        return int(episode)

    def _scenario_info(self) -> dict[str, Any]:
        """``suite``, ``task``, ``task_name``, ``instruction``, ``level`` of this env."""
        raise NotImplementedError

    def _info(self, success: bool, images_rendered: bool) -> dict[str, Any]:
        """The base env's ``info`` (docs/info_contract.md, "Base env")."""
        return {
            **self._scenario_info(),
            "episode": self._episode,
            "step": self._steps,
            "is_success": success,
            "obstacle": self.scene.active_obstacle(),
            "images_rendered": images_rendered,
        }

    def _require_reset(self) -> None:
        if self._episode < 0:
            raise RuntimeError("call reset() before step()")
