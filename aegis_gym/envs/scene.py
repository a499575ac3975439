"""The scene interface: everything the safety layer may ask of a simulator.

Wrappers (perception, CBF, collision monitor) never reach into MuJoCo or robosuite directly.
They call ``env.unwrapped.scene``, an object implementing :class:`SceneInterface`. SafeLIBERO
implements it on top of robosuite; :mod:`aegis_gym.envs.toy` implements it in pure numpy, and a
user's own environment only has to provide the same methods to get the whole stack.

Conventions: positions in world metres, quaternions ``(x, y, z, w)``, images in the
*upright* orientation (row 0 is the top of the picture; robosuite's OpenGL flip is undone by the
implementation), depth in metres along the camera's optical axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class CameraFrame:
    """One camera's depth image with the geometry to back-project it.

    Attributes:
        name: camera name.
        depth: (H, W) float array, metres along the optical axis, upright image.
        intrinsics: (3, 3) pinhole matrix K for the upright image (u = column, v = row, pixel
            centres at integer indices).
        cam_to_world: (4, 4) homogeneous transform of the camera frame (x right, y down,
            z forward: the OpenCV convention) to world coordinates.
        rgb: optional (H, W, 3) uint8 upright image.
        segmentation: optional (H, W) int32 geom-id image (-1 = background), upright.
    """

    name: str
    depth: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    rgb: np.ndarray | None = None
    segmentation: np.ndarray | None = None


@runtime_checkable
class SceneInterface(Protocol):
    """What the safety layer reads from a scene. See the module docstring for conventions."""

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position (3,) and orientation quaternion (4,) xyzw, world frame."""

    def obstacle_names(self) -> list[str]:
        """Body names of every obstacle object in the scene (active or parked)."""

    def active_obstacle(self) -> dict:
        """The scenario's active obstacle: ``{"name": str, "category": str, "position": (3,)}``, the position
        read now (the collision monitor calls this every step to measure the obstacle's displacement)."""

    def object_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Privileged poses of every movable object: ``name -> (position (3,), quat xyzw (4,))``."""

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``object_poses()[name]``, read for that one object (the carried object's frame, every step)."""

    def camera_frame(self, camera: str, *, rgb: bool = False, segmentation: bool = False) -> CameraFrame:
        """Render ``camera`` now and return depth (metres), intrinsics and extrinsics."""

    def obstacle_mask(self, frame: CameraFrame, obstacle: str) -> np.ndarray:
        """(H, W) bool mask of ``obstacle``'s geoms in ``frame`` (needs ``frame.segmentation``)."""

    def obstacle_contacts(self) -> list[tuple[str, str]]:
        """Pairs ``(robot_or_gripper_geom, obstacle_body)`` in contact at this instant."""

    def obstacle_geom_corners(self, obstacle: str) -> np.ndarray:
        """(8·n_geoms, 3) world corners of the obstacle's collision-geom bounding boxes."""

    def workspace_bounds(self) -> np.ndarray:
        """(3, 2) world-frame [min, max] box in which obstacle points are kept."""


@runtime_checkable
class ContactScene(SceneInterface, Protocol):
    """A scene that also reports what touched what between control steps, and who owns each geom.

    What a collision monitor reads to find the body that first disturbed an obstacle. Both aegis_gym
    scenes implement it; the perception and CBF wrappers need only :class:`SceneInterface`.
    """

    def substep_contacts(self) -> np.ndarray:
        """(n, 3) int64 rows ``(substep, geom1, geom2)``: every contact after any physics substep of the
        last control step in which a watched geom (obstacles, pedestals) took part; (0, 3) after reset.
        See :mod:`aegis_gym.envs.contacts` for which contacts are kept."""

    def geom_owner(self, geom: int) -> tuple[str, str]:
        """``(kind, name)`` of a geom id; kind is one of :data:`aegis_gym.envs.contacts.OWNER_KINDS`."""

    def geom_owners(self, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`geom_owner` of an array of geom ids at once: (kinds, names), str arrays of its shape."""

    def pedestal_names(self) -> list[str]:
        """Names of the pedestal objects (movable supports that are not obstacles)."""

    def object_support(self, name: str) -> str:
        """The movable object or pedestal that ``name`` rested on after the wait; ``""`` for a fixture/the table."""

    def task_objects(self) -> list[str]:
        """The objects named in the task's goal, in order of first mention."""
