"""Depth images to world point clouds: ``x_world = T_cam→world · [K⁻¹ · d · (u, v, 1)ᵀ ; 1]``.

Pixel ``(row v, column u)`` is taken at its centre, i.e. at image coordinates ``(u, v)`` with
integer indices (OpenCV's convention; :mod:`aegis_gym.perception.camera` builds ``K`` to match).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from aegis_gym.envs.scene import CameraFrame


def back_project(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_world: np.ndarray,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """World points of the masked pixels of a depth image.

    Pixels whose depth is not finite or not positive (no surface, far plane cut) are skipped.

    Args:
        depth: (H, W) metres along the optical axis, upright image.
        intrinsics: (3, 3) pinhole matrix ``K`` of that image.
        cam_to_world: (4, 4) transform of the OpenCV camera frame (x right, y down, z forward).
        mask: optional (H, W) bool selection; all pixels when ``None``.

    Returns:
        (n, 3) float64 world points, row-major pixel order.

    Example:
        >>> K = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])
        >>> back_project(np.full((2, 2), 2.0), K, np.eye(4))[0].tolist()
        [-1.0, -1.0, 2.0]
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    if intrinsics.shape != (3, 3):
        raise ValueError(f"intrinsics must have shape (3, 3), got {intrinsics.shape}")
    cam_to_world = np.asarray(cam_to_world, dtype=np.float64)
    if cam_to_world.shape != (4, 4):
        raise ValueError(f"cam_to_world must have shape (4, 4), got {cam_to_world.shape}")
    valid = np.isfinite(depth) & (depth > 0.0)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != depth.shape:
            raise ValueError(f"mask must have the depth's shape {depth.shape}, got {mask.shape}")
        valid &= mask.astype(bool)
    rows, cols = np.nonzero(valid)
    z = depth[rows, cols]
    pixels = np.stack([cols * z, rows * z, z], axis=1)
    camera_points = np.linalg.solve(intrinsics, pixels.T).T
    return camera_points @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


def frame_points(frame: CameraFrame, mask: np.ndarray | None = None) -> np.ndarray:
    """:func:`back_project` of one :class:`CameraFrame` (optionally restricted to ``mask``).

    Example:
        >>> frame = CameraFrame("cam", np.full((2, 2), 1.0), np.eye(3), np.eye(4))
        >>> frame_points(frame, np.array([[True, False], [False, False]])).tolist()
        [[0.0, 0.0, 1.0]]
    """
    return back_project(frame.depth, frame.intrinsics, frame.cam_to_world, mask)


def fuse_clouds(clouds: Iterable[np.ndarray]) -> np.ndarray:
    """Union of several cameras' world clouds (all in the same world frame): one (n, 3) array.

    Example:
        >>> fuse_clouds([np.zeros((2, 3)), np.ones((1, 3))]).shape
        (3, 3)
    """
    arrays = [np.asarray(cloud, dtype=np.float64) for cloud in clouds]
    for array in arrays:
        if array.ndim != 2 or array.shape[1] != 3:
            raise ValueError(f"every cloud must have shape (n, 3), got {array.shape}")
    return np.concatenate(arrays, axis=0) if arrays else np.zeros((0, 3))


def masked_cloud(frames: Sequence[CameraFrame], masks: Sequence[np.ndarray]) -> np.ndarray:
    """Fused world cloud of each frame's masked pixels (one mask per frame).

    Example:
        >>> frame = CameraFrame("cam", np.full((1, 2), 1.0), np.eye(3), np.eye(4))
        >>> masked_cloud([frame, frame], [np.array([[True, False]]), np.array([[True, True]])]).shape
        (3, 3)
    """
    if len(frames) != len(masks):
        raise ValueError(f"need one mask per frame, got {len(frames)} frames and {len(masks)} masks")
    return fuse_clouds(frame_points(frame, mask) for frame, mask in zip(frames, masks))
