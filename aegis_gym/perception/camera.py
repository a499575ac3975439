"""Camera geometry of MuJoCo/robosuite renders, converted to the upright :class:`CameraFrame`.

MuJoCo renders through OpenGL, so the raw buffers robosuite returns (``sim.render`` and the
``<camera>_image``/``_depth``/``_segmentation_element`` observations under robosuite's default
``IMAGE_CONVENTION = "opengl"``) are stored bottom row first; depth comes as the non-linear
``[0, 1]`` depth buffer. A MuJoCo camera looks along its −z axis with +y up.

This module turns such raw renders into what the rest of perception expects: images with row 0 at
the top, depth in metres along the optical axis, the pinhole matrix ``K`` for the upright image and
the camera-to-world transform in the OpenCV convention (x right, y down, z forward). The formulas
are those of robosuite 1.4's ``robosuite/utils/camera_utils.py``:

- ``get_real_depth_map``: ``d = near / (1 − b (1 − near/far))`` with ``near = znear·extent``,
  ``far = zfar·extent`` (``model.vis.map`` and ``model.stat.extent``);
- ``get_camera_extrinsic_matrix``: the camera body pose ``(cam_xpos, cam_xmat)`` times
  ``diag(1, −1, −1, 1)``, which turns MuJoCo's (x right, y up, −z forward) axes into OpenCV's;
- ``get_camera_intrinsic_matrix``: ``f = H / (2 tan(fovy/2))`` for both axes (square pixels).

One deliberate difference: robosuite puts the principal point at ``(W/2, H/2)`` in pixel-index
coordinates, half a pixel off. MuJoCo's frustum is centred on the image, i.e. on the continuous
coordinate ``W/2`` where pixel ``j`` covers ``[j, j+1)``; with integer pixel indices as pixel
centres (OpenCV's convention, used by :func:`aegis_gym.perception.pointcloud.back_project`) that
is ``((W−1)/2, (H−1)/2)``. The correction halves the surface error of back-projected renders
(measured: 2.7 mm → 0.7 mm median on a 10 cm sphere 1 m away at 160×120).

Nothing here imports robosuite or MuJoCo: :func:`robosuite_camera_frame` reads only a handful of
attributes of robosuite's ``MjSim`` binding, so it also accepts any object with the same fields.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from aegis_gym.envs.scene import CameraFrame

# MuJoCo's ``mjtObj.mjOBJ_GEOM``: the object type of geoms in a segmentation render.
MJ_OBJ_GEOM = 5
# MuJoCo camera axes (x right, y up, looking along −z) → OpenCV axes (x right, y down, z forward).
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def opengl_to_upright(image: np.ndarray) -> np.ndarray:
    """Flip a raw OpenGL-order render (bottom row first) to the upright image (top row first).

    Works for RGB ``(H, W, 3)``, depth ``(H, W)``/``(H, W, 1)`` and segmentation arrays. Only the
    rows are reversed: MuJoCo's renders are not mirrored left-right.

    Example:
        >>> opengl_to_upright(np.array([[1, 2], [3, 4]])).tolist()
        [[3, 4], [1, 2]]
    """
    image = np.asarray(image)
    if image.ndim < 2:
        raise ValueError(f"image must have at least 2 dimensions (H, W, ...), got shape {image.shape}")
    return np.ascontiguousarray(image[::-1])


def intrinsics_from_fovy(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Pinhole matrix ``K`` of a MuJoCo camera for the upright ``height × width`` image.

    ``f = height / (2 tan(fovy/2))`` (MuJoCo's ``fovy`` is vertical, pixels are square) and the
    principal point is the image centre in pixel-centre coordinates, ``((W−1)/2, (H−1)/2)``.

    Example:
        >>> intrinsics_from_fovy(90.0, 4, 6).round(6).tolist()
        [[2.0, 0.0, 2.5], [0.0, 2.0, 1.5], [0.0, 0.0, 1.0]]
    """
    fovy_deg = float(fovy_deg)
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy_deg must lie in (0, 180), got {fovy_deg!r}")
    if int(height) < 1 or int(width) < 1:
        raise ValueError(f"height and width must be >= 1, got height={height!r}, width={width!r}")
    focal = 0.5 * int(height) / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array(
        [[focal, 0.0, (int(width) - 1) / 2.0], [0.0, focal, (int(height) - 1) / 2.0], [0.0, 0.0, 1.0]]
    )


def flip_intrinsics_vertically(intrinsics: np.ndarray, height: int) -> np.ndarray:
    """``K`` of the same camera for the vertically flipped image (raw OpenGL order ↔ upright).

    Row ``r`` of the flipped image is row ``H − 1 − r`` of the other, so ``fy → −fy`` and
    ``cy → H − 1 − cy``; back-projecting either image with its own ``K`` gives the same rays.

    Example:
        >>> K = intrinsics_from_fovy(90.0, 4, 6)
        >>> flip_intrinsics_vertically(K, 4)[1].round(9).tolist()
        [0.0, -2.0, 1.5]
    """
    intrinsics = _check_matrix(intrinsics, (3, 3), "intrinsics")
    flipped = intrinsics.copy()
    flipped[1, :] = intrinsics[2, :] * (int(height) - 1) - intrinsics[1, :]
    return flipped


def depth_buffer_to_metres(depth_buffer: np.ndarray, znear: float, zfar: float, extent: float) -> np.ndarray:
    """Convert MuJoCo's normalised ``[0, 1]`` depth buffer to metres along the optical axis.

    ``near = znear·extent``, ``far = zfar·extent`` (the model's ``vis.map.znear``/``zfar`` are
    fractions of ``stat.extent``); ``d = near / (1 − b (1 − near/far))``. A trailing channel axis
    of size 1 is dropped.

    Example:
        >>> depth_buffer_to_metres(np.array([0.0, 1.0]), znear=0.01, zfar=50.0, extent=2.0).round(9).tolist()
        [0.02, 100.0]
    """
    buffer = np.asarray(depth_buffer, dtype=np.float64)
    if buffer.ndim == 3 and buffer.shape[-1] == 1:
        buffer = buffer[..., 0]
    if buffer.size and (np.nanmin(buffer) < 0.0 or np.nanmax(buffer) > 1.0):
        raise ValueError(
            f"depth_buffer must hold normalised values in [0, 1], got range "
            f"[{np.nanmin(buffer):.4g}, {np.nanmax(buffer):.4g}] (is it already in metres?)"
        )
    near, far = float(znear) * float(extent), float(zfar) * float(extent)
    if not 0.0 < near < far:
        raise ValueError(f"need 0 < znear*extent < zfar*extent, got near={near!r}, far={far!r}")
    return near / (1.0 - buffer * (1.0 - near / far))


def mujoco_camera_to_world(position: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    """4×4 OpenCV-convention camera-to-world transform from MuJoCo's ``cam_xpos``/``cam_xmat``.

    Example:
        >>> T = mujoco_camera_to_world(np.zeros(3), np.eye(3))
        >>> T[:3, 2].tolist()  # the optical axis is MuJoCo's −z
        [0.0, 0.0, -1.0]
    """
    position = np.asarray(position, dtype=np.float64).reshape(-1)
    if position.shape != (3,):
        raise ValueError(f"position must have shape (3,), got {np.shape(position)}")
    rotation = np.asarray(xmat, dtype=np.float64)
    if rotation.size != 9:
        raise ValueError(f"xmat must hold 9 values (3x3 rotation), got shape {rotation.shape}")
    transform = np.eye(4)
    transform[:3, :3] = rotation.reshape(3, 3) @ MUJOCO_TO_OPENCV
    transform[:3, 3] = position
    return transform


def segmentation_to_geom_ids(segmentation: np.ndarray) -> np.ndarray:
    """Per-pixel geom ids (``int32``, −1 where no geom is seen) from a MuJoCo segmentation render.

    Accepts the ``(H, W, 2)`` ``[object type, object id]`` array of ``MjSim.render(...,
    segmentation=True)`` (pixels of other object types, e.g. sites, become −1) or an ``(H, W)``
    / ``(H, W, 1)`` geom-id image such as robosuite's ``<camera>_segmentation_element``
    observation. The orientation is left unchanged.

    Example:
        >>> seg = np.array([[[5, 3], [-1, -1]], [[6, 0], [5, 7]]])
        >>> segmentation_to_geom_ids(seg).tolist()
        [[3, -1], [-1, 7]]
    """
    segmentation = np.asarray(segmentation)
    if segmentation.ndim == 3 and segmentation.shape[-1] == 2:
        is_geom = segmentation[..., 0] == MJ_OBJ_GEOM
        return np.where(is_geom, segmentation[..., 1], -1).astype(np.int32)
    if segmentation.ndim == 3 and segmentation.shape[-1] == 1:
        segmentation = segmentation[..., 0]
    if segmentation.ndim != 2:
        raise ValueError(
            f"segmentation must have shape (H, W, 2), (H, W, 1) or (H, W), got {segmentation.shape}"
        )
    return segmentation.astype(np.int32)


def robosuite_camera_frame(
    sim: Any,
    camera: str,
    depth_buffer: np.ndarray,
    *,
    rgb: np.ndarray | None = None,
    segmentation: np.ndarray | None = None,
) -> CameraFrame:
    """Build an upright :class:`CameraFrame` from robosuite's raw (OpenGL-order) renders.

    Args:
        sim: robosuite's ``MjSim`` (reads ``model.camera_name2id``, ``model.cam_fovy``,
            ``model.stat.extent``, ``model.vis.map.znear``/``zfar``, ``data.cam_xpos``/``cam_xmat``;
            call ``sim.forward()`` first so the camera poses are current).
        camera: camera name.
        depth_buffer: raw ``(H, W)`` or ``(H, W, 1)`` normalised depth buffer.
        rgb: optional raw ``(H, W, 3)`` uint8 image.
        segmentation: optional raw segmentation (see :func:`segmentation_to_geom_ids`).

    Example:
        >>> from types import SimpleNamespace as NS
        >>> sim = NS(model=NS(camera_name2id=lambda name: 0, cam_fovy=np.array([45.0]),
        ...                   stat=NS(extent=1.0), vis=NS(map=NS(znear=0.01, zfar=50.0))),
        ...          data=NS(cam_xpos=np.zeros((1, 3)), cam_xmat=np.eye(3).reshape(1, 9)))
        >>> robosuite_camera_frame(sim, "agentview", np.full((4, 6), 0.5)).depth.shape
        (4, 6)
    """
    depth = opengl_to_upright(
        depth_buffer_to_metres(depth_buffer, sim.model.vis.map.znear, sim.model.vis.map.zfar, sim.model.stat.extent)
    )
    height, width = depth.shape
    cam_id = sim.model.camera_name2id(camera)
    return CameraFrame(
        name=camera,
        depth=depth,
        intrinsics=intrinsics_from_fovy(float(sim.model.cam_fovy[cam_id]), height, width),
        cam_to_world=mujoco_camera_to_world(sim.data.cam_xpos[cam_id], sim.data.cam_xmat[cam_id]),
        rgb=None if rgb is None else opengl_to_upright(np.asarray(rgb, dtype=np.uint8)),
        segmentation=None if segmentation is None else opengl_to_upright(segmentation_to_geom_ids(segmentation)),
    )


def _check_matrix(matrix: np.ndarray, shape: tuple[int, int], name: str) -> np.ndarray:
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{name} must be finite")
    return matrix
