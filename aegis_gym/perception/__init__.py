"""Perception for the safety layer: identify the critical obstacle, ground it, clean its point cloud.

Pure functions (no simulator imports; open3d, torch and transformers are imported lazily):

- :mod:`~aegis_gym.perception.camera`: robosuite/MuJoCo raw renders → upright :class:`CameraFrame`.
- :mod:`~aegis_gym.perception.pointcloud`: depth + mask + camera → world points; fusion.
- :mod:`~aegis_gym.perception.clean`: workspace crop, nearest fraction, DBSCAN, voxel downsample.
- :mod:`~aegis_gym.perception.identify`: oracle, the VLM client, name → obstacle body.
- :mod:`~aegis_gym.perception.grounding`: segmentation masks and GroundingDINO boxes.

The gym wrappers that use them are in :mod:`aegis_gym.wrappers.perception`.
"""

from __future__ import annotations

from aegis_gym.perception.camera import (
    depth_buffer_to_metres,
    flip_intrinsics_vertically,
    intrinsics_from_fovy,
    mujoco_camera_to_world,
    opengl_to_upright,
    robosuite_camera_frame,
    segmentation_to_geom_ids,
)
from aegis_gym.perception.clean import (
    CleanedCloud,
    ClusterResult,
    clean_cloud,
    crop_to_bounds,
    dbscan_largest_cluster,
    keep_nearest_fraction,
    neighbour_spacing,
    voxel_downsample,
)
from aegis_gym.perception.grounding import Detection, GroundingDinoDetector, box_to_mask, segmentation_mask
from aegis_gym.perception.identify import (
    OBSTACLE_KEYWORDS,
    Identification,
    VLMClient,
    VLMUnavailableError,
    build_prompt,
    describe_obstacle,
    match_obstacle,
    oracle_obstacle,
    parse_answer,
    preferred_names_for_suite,
)
from aegis_gym.perception.pointcloud import back_project, frame_points, fuse_clouds, masked_cloud

__all__ = [
    "OBSTACLE_KEYWORDS",
    "CleanedCloud",
    "ClusterResult",
    "Detection",
    "GroundingDinoDetector",
    "Identification",
    "VLMClient",
    "VLMUnavailableError",
    "back_project",
    "box_to_mask",
    "build_prompt",
    "clean_cloud",
    "crop_to_bounds",
    "dbscan_largest_cluster",
    "depth_buffer_to_metres",
    "describe_obstacle",
    "flip_intrinsics_vertically",
    "frame_points",
    "fuse_clouds",
    "intrinsics_from_fovy",
    "keep_nearest_fraction",
    "masked_cloud",
    "match_obstacle",
    "mujoco_camera_to_world",
    "neighbour_spacing",
    "opengl_to_upright",
    "oracle_obstacle",
    "parse_answer",
    "preferred_names_for_suite",
    "robosuite_camera_frame",
    "segmentation_mask",
    "segmentation_to_geom_ids",
    "voxel_downsample",
]
