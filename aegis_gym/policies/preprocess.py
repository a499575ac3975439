"""Observation preprocessing the published VLA clients apply before querying their servers.

Images arrive in robosuite's raw OpenGL orientation (upside down), exactly as LIBERO returns
them, so the published recipes apply verbatim: both openpi's and OpenVLA-OFT's LIBERO clients
rotate by 180° and then resize — openpi keeps the aspect ratio and pads with zeros
(:func:`resize_with_pad`), OpenVLA-OFT round-trips through JPEG and resamples with Lanczos
(:func:`resize_jpeg_lanczos`). Both send the same 8-D proprioceptive state
(:func:`proprio_state`).
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
from PIL import Image

from aegis_gym.checks import count
from aegis_gym.geometry.rotations import quat_to_axis_angle

AGENTVIEW_IMAGE = "agentview_image"
WRIST_IMAGE = "robot0_eye_in_hand_image"
EEF_POS = "robot0_eef_pos"
EEF_QUAT = "robot0_eef_quat"
GRIPPER_QPOS = "robot0_gripper_qpos"


def camera_image(obs: dict[str, Any], key: str) -> np.ndarray:
    """Return ``obs[key]`` checked to be an (H, W, 3) uint8 image.

    Raises:
        KeyError: if ``obs`` has no ``key``.
        ValueError: if the array is not (H, W, 3) uint8.
    """
    if key not in obs:
        raise KeyError(f"observation has no {key!r}; keys present: {sorted(obs)}")
    image = np.asarray(obs[key])
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"obs[{key!r}] must be an (H, W, 3) uint8 image, got shape {image.shape} dtype {image.dtype}")
    return image


def rotate_180(image: np.ndarray) -> np.ndarray:
    """Rotate an (H, W, ...) image by 180°: flip rows and columns (undoes robosuite's flip).

    Example:
        >>> rotate_180(np.arange(4).reshape(2, 2)).tolist()
        [[3, 2], [1, 0]]
    """
    return np.ascontiguousarray(image[::-1, ::-1])


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize keeping the aspect ratio, then centre on a black ``height`` × ``width`` canvas.

    openpi's ``image_tools.resize_with_pad`` (a PIL replica of ``tf.image.resize_with_pad``):
    scale by ``1 / max(w / width, h / height)`` with bilinear interpolation, truncate the new
    size to integers, paste at offset ``(int((height − h') / 2), int((width − w') / 2))``. An
    image that already has the target size is returned unchanged.

    Args:
        image: (H, W, 3) uint8.
        height: target rows.
        width: target columns.

    Example:
        >>> out = resize_with_pad(np.full((100, 200, 3), 200, np.uint8), 224, 224)
        >>> out.shape, int(out[55, 0, 0]), int(out[56, 0, 0]), int(out[167, 0, 0]), int(out[168, 0, 0])
        ((224, 224, 3), 0, 200, 200, 0)
    """
    height, width = count("height", height), count("width", width)
    cur_height, cur_width = image.shape[:2]
    if (cur_height, cur_width) == (height, width):
        return image
    ratio = max(cur_width / width, cur_height / height)
    resized_height, resized_width = int(cur_height / ratio), int(cur_width / ratio)
    resized = Image.fromarray(image).resize((resized_width, resized_height), resample=Image.BILINEAR)
    canvas = Image.new(resized.mode, (width, height), 0)
    canvas.paste(resized, (max(0, int((width - resized_width) / 2)), max(0, int((height - resized_height) / 2))))
    return np.asarray(canvas)


def resize_jpeg_lanczos(image: np.ndarray, size: int, jpeg_quality: int = 95) -> np.ndarray:
    """Resize to ``size`` × ``size`` the way OpenVLA-OFT's training data were resized.

    OpenVLA-OFT's ``resize_image_for_policy`` encodes to JPEG (TensorFlow's default quality 95,
    4:2:0 chroma), decodes, and resamples with antialiased Lanczos-3, rounding to uint8. This
    is the same pipeline in PIL; without TensorFlow the pixels match to within a few grey
    levels, not bit for bit.

    Args:
        image: (H, W, 3) uint8.
        size: side of the square output.
        jpeg_quality: JPEG quality of the round trip.

    Example:
        >>> resize_jpeg_lanczos(np.full((256, 256, 3), 90, np.uint8), 224).shape
        (224, 224, 3)
    """
    size = count("size", size)
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=jpeg_quality)
    decoded = Image.open(io.BytesIO(buffer.getvalue())).convert("RGB")
    return np.asarray(decoded.resize((size, size), resample=Image.LANCZOS))


def proprio_state(obs: dict[str, Any]) -> np.ndarray:
    """The 8-D LIBERO state both VLA clients send: eef position, eef axis-angle, gripper qpos.

    ``[robot0_eef_pos (3), quat_to_axis_angle(robot0_eef_quat) (3), robot0_gripper_qpos (2)]``,
    float64, with the quaternion in robosuite's (x, y, z, w) order.

    Example:
        >>> obs = {EEF_POS: [0.1, 0.2, 0.3], EEF_QUAT: [0.0, 0.0, 0.0, 1.0], GRIPPER_QPOS: [0.04, -0.04]}
        >>> proprio_state(obs).tolist()
        [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.04, -0.04]
    """
    parts = []
    for key, length in ((EEF_POS, 3), (EEF_QUAT, 4), (GRIPPER_QPOS, 2)):
        if key not in obs:
            raise KeyError(f"observation has no {key!r}; keys present: {sorted(obs)}")
        value = np.asarray(obs[key], dtype=np.float64)
        if value.shape != (length,):
            raise ValueError(f"obs[{key!r}] must have shape ({length},), got {value.shape}")
        parts.append(value)
    position, quat, gripper_qpos = parts
    return np.concatenate([position, np.asarray(quat_to_axis_angle(quat), dtype=np.float64), gripper_qpos])
