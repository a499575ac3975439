"""What the aegis_gym envs (SafeLIBERO, the toy world) share.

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

import numpy as np
from gymnasium import spaces

OBSERVATION_IMAGE_MODES = ("every_step", "on_request")
IMAGE_SUFFIXES = ("_image", "_depth", "_segmentation")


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
