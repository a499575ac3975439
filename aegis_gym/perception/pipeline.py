"""Ground → clean → fit as pure functions: what the perception wrappers call.

The wrappers (:mod:`aegis_gym.wrappers.perception`) only render frames, keep per-episode state and
write ``info``; every decision about points lives here:

- :func:`ground_cloud`: one target's masks in every camera (a *grounder*: segmentation or
  GroundingDINO) → fused world cloud → :func:`~aegis_gym.perception.clean.clean_cloud`.
- :func:`support_cloud`: the object an obstacle stands on, without a mask: the depth points under
  the obstacle's footprint (for grounders that have no instance segmentation).
- :func:`grasp_region_cloud`: what the gripper carries, without a mask: the depth points in a box
  in the end-effector frame, minus the robot's own geometry.
- :func:`fit_ellipsoid`: the MVEE of a cleaned cloud, ``None`` below ``min_points``.

Failures are data: a grounder that raises, no pixels, points outside the workspace all end in a
:class:`GroundedCloud` whose ``status`` and ``notes`` say what happened.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aegis_gym.envs.scene import CameraFrame
from aegis_gym.geometry import Ellipsoid, fit_mvee
from aegis_gym.perception.clean import (
    DEFAULT_EPS_SCALE,
    DEFAULT_KEEP_FRACTION,
    DEFAULT_MIN_POINTS,
    STAGES,
    clean_cloud,
    crop_to_bounds,
)
from aegis_gym.perception.pointcloud import frame_points, fuse_clouds

__all__ = [
    "CleanOptions",
    "GraspTracker",
    "GroundedCloud",
    "fit_ellipsoid",
    "grasp_region_cloud",
    "ground_cloud",
    "read_only_points",
    "support_cloud",
]

Grounder = Callable[[Any, CameraFrame, str], np.ndarray]
ROLES = ("obstacle", "support", "non_task", "carried")


@dataclass(frozen=True)
class CleanOptions:
    """Arguments of :func:`~aegis_gym.perception.clean.clean_cloud` (see there)."""

    keep_fraction: float = DEFAULT_KEEP_FRACTION
    voxel_size: float | None = None
    eps_scale: float = DEFAULT_EPS_SCALE
    min_points: int = DEFAULT_MIN_POINTS

    def kwargs(self) -> dict[str, Any]:
        return {"keep_fraction": self.keep_fraction, "voxel_size": self.voxel_size,
                "eps_scale": self.eps_scale, "min_points": self.min_points}


@dataclass(frozen=True)
class GroundedCloud:
    """One grounded object's cleaned cloud and how it came about.

    Attributes:
        name: what was grounded (a body name, or the detector's phrase).
        role: ``"obstacle"`` (the identified one), ``"support"`` (what it stands on),
            ``"non_task"`` (another object that is not part of the task) or ``"carried"``.
        points: (n, 3) float64 world points (read-only), possibly empty.
        status: ``"ok"``, ``"fallback"`` (points, but something fell back: see ``notes``) or
            ``"empty"``.
        notes: what happened, in order.
        stage_counts: points after each cleaning stage (keys of ``clean.STAGES``).
    """

    name: str
    role: str
    points: np.ndarray
    status: str
    notes: tuple[str, ...] = ()
    stage_counts: Mapping[str, int] = field(default_factory=lambda: dict.fromkeys(STAGES, 0))

    @classmethod
    def empty(cls, name: str, role: str, reason: str) -> GroundedCloud:
        """A cloud with no points, for a target that could not be grounded at all."""
        return cls(name, role, read_only_points(np.zeros((0, 3))), "empty", (reason,) if reason else ())


def read_only_points(points: np.ndarray) -> np.ndarray:
    """A read-only float64 (n, 3) copy (clouds handed out by the wrappers must not change under their holder)."""
    points = np.array(points, dtype=np.float64).reshape(-1, 3)
    points.setflags(write=False)
    return points


def _cleaned(name: str, role: str, raw: np.ndarray, workspace: np.ndarray, options: CleanOptions,
             notes: list[str]) -> GroundedCloud:
    cleaned = clean_cloud(raw, workspace, **options.kwargs())
    notes = notes + list(cleaned.notes)
    counts = dict(cleaned.stage_counts)
    if counts["raw"] and counts["workspace"] == 0:
        notes.append(f"all {counts['raw']} points of {name!r} fell outside the workspace bounds")
    status = "empty" if len(cleaned.points) == 0 else ("fallback" if notes else "ok")
    return GroundedCloud(name, role, read_only_points(cleaned.points), status, tuple(notes), counts)


def ground_cloud(
    scene: Any,
    frames: Mapping[str, CameraFrame],
    target: str,
    grounder: Grounder,
    workspace: np.ndarray,
    options: CleanOptions = CleanOptions(),
    *,
    role: str = "obstacle",
) -> GroundedCloud:
    """Mask ``target`` in every frame, back-project, fuse and clean.

    Args:
        scene: passed to the grounder (segmentation reads the scene's instance ids).
        frames: camera name → frame (with the RGB or segmentation the grounder needs).
        target: a body name (segmentation) or a phrase (detector).
        grounder: ``(scene, frame, target) -> (H, W) bool mask``.
        workspace: (3, 2) world [min, max] box kept by the cleaning.
        options: cleaning options.
        role: the cloud's role (see :class:`GroundedCloud`).

    Returns:
        The cleaned cloud; a grounder that raises on a camera leaves that camera out (noted).

    Example:
        >>> frame = CameraFrame("cam", np.full((2, 2), 1.0), np.eye(3), np.eye(4))
        >>> everything = lambda scene, frame, name: np.ones(frame.depth.shape, dtype=bool)
        >>> cloud = ground_cloud(None, {"cam": frame}, "box", everything, np.array([[-1.0, 2.0]] * 3),
        ...                      CleanOptions(keep_fraction=1.0, min_points=1))
        >>> cloud.status, len(cloud.points)
        ('ok', 4)
    """
    notes: list[str] = []
    clouds = []
    for camera, frame in frames.items():
        try:
            mask = np.asarray(grounder(scene, frame, target), dtype=bool)
        except Exception as error:  # noqa: BLE001 - a detector or user grounder failing is data
            notes.append(f"ground failed on {camera}: {type(error).__name__}: {error}")
            continue
        clouds.append(frame_points(frame, mask))
    raw = fuse_clouds(clouds)
    if len(raw) == 0:
        notes.append(f"no pixels of {target!r} in {', '.join(frames)}")
    return _cleaned(target, role, raw, workspace, options, notes)


def support_cloud(
    frames: Mapping[str, CameraFrame],
    obstacle_points: np.ndarray,
    workspace: np.ndarray,
    options: CleanOptions = CleanOptions(),
    *,
    margin: float = 0.02,
    gap: float = 0.005,
) -> GroundedCloud:
    """The object under an obstacle, from unmasked depth: the points beneath its footprint.

    Keeps the depth points whose horizontal position lies in the obstacle cloud's axis-aligned
    footprint grown by ``margin`` and whose height lies between the workspace floor and ``gap``
    below the obstacle's lowest point, then cleans them (the largest DBSCAN cluster is the
    support). With nothing there (the obstacle stands on the table, below the workspace floor)
    the result is empty.

    Example:
        >>> depth = np.full((1, 3), 1.0)
        >>> to_world = np.eye(4); to_world[:3, :3] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]; to_world[2, 3] = 1.2
        >>> frame = CameraFrame("top", depth, np.array([[1.0, 0, 1], [0, 1.0, 0], [0, 0, 1]]), to_world)
        >>> cloud = support_cloud({"top": frame}, np.array([[0.0, 0.0, 0.25], [0.1, 0.0, 0.3]]),
        ...                       np.array([[-1.0, 1.0]] * 3), CleanOptions(keep_fraction=1.0, min_points=1))
        >>> cloud.points.round(3).tolist()  # the depth points are at z = 0.2, below the obstacle
        [[0.0, 0.0, 0.2]]
    """
    obstacle_points = np.asarray(obstacle_points, dtype=np.float64).reshape(-1, 3)
    if len(obstacle_points) == 0:
        return GroundedCloud.empty("support", "support", "no obstacle points to find a support under")
    low, high = obstacle_points.min(axis=0), obstacle_points.max(axis=0)
    raw = fuse_clouds(frame_points(frame) for frame in frames.values())
    box = np.array([[low[0] - margin, high[0] + margin], [low[1] - margin, high[1] + margin],
                    [workspace[2][0], low[2] - gap]])
    below = crop_to_bounds(raw, box) if box[2, 0] <= box[2, 1] else np.zeros((0, 3))
    return _cleaned("support", "support", below, workspace, options, [])


def grasp_region_cloud(
    frames: Mapping[str, CameraFrame],
    ee_position: np.ndarray,
    ee_rotation: np.ndarray,
    region: np.ndarray,
    robot_points: np.ndarray,
    workspace: np.ndarray,
    options: CleanOptions = CleanOptions(),
    *,
    robot_clearance: float = 0.01,
) -> GroundedCloud:
    """What the gripper holds, from unmasked depth: points in a box of the EE frame, robot removed.

    Args:
        frames: camera frames rendered with the object held (lifted clear of its support).
        ee_position, ee_rotation: (3,) and (3, 3) end-effector pose (world).
        region: (3, 2) [min, max] box in the EE frame where a held object can be.
        robot_points: (m, 3) world points of the robot's own geometry (fingers, hand); depth
            points within ``robot_clearance`` of them are the robot, not the object.
        workspace: (3, 2) world box kept by the cleaning.
        options: cleaning options.

    Example:
        >>> frame = CameraFrame("cam", np.full((1, 2), 1.0), np.eye(3), np.eye(4))  # points (0,0,1), (1,0,1)
        >>> region = np.array([[-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5]])
        >>> cloud = grasp_region_cloud({"cam": frame}, np.array([0.0, 0.0, 1.0]), np.eye(3), region, np.zeros((0, 3)),
        ...                            np.array([[-2.0, 2.0]] * 3), CleanOptions(keep_fraction=1.0, min_points=1))
        >>> cloud.points.tolist()
        [[0.0, 0.0, 1.0]]
    """
    raw = fuse_clouds(frame_points(frame) for frame in frames.values())
    local = (raw - np.asarray(ee_position, dtype=np.float64)) @ np.asarray(ee_rotation, dtype=np.float64)
    region = np.asarray(region, dtype=np.float64)
    inside = raw[np.all((local >= region[:, 0]) & (local <= region[:, 1]), axis=1)]
    robot_points = np.asarray(robot_points, dtype=np.float64).reshape(-1, 3)
    if len(inside) and len(robot_points):
        from scipy.spatial import cKDTree

        distance, _ = cKDTree(robot_points).query(inside, distance_upper_bound=robot_clearance)
        inside = inside[~np.isfinite(distance)]
    notes = [] if len(inside) else ["no depth points in the grasp region besides the robot"]
    return _cleaned("carried", "carried", inside, workspace, options, notes)


def fit_ellipsoid(points: np.ndarray, *, min_points: int = 10, min_semi_axis: float = 0.005) -> Ellipsoid | None:
    """MVEE of ``points`` (every point enclosed), or ``None`` with fewer than ``min_points``.

    Example:
        >>> cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
        >>> fit_ellipsoid(cube, min_points=8).semi_axes.round(3).tolist()
        [0.866, 0.866, 0.866]
        >>> fit_ellipsoid(cube, min_points=9) is None
        True
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) < min_points:
        return None
    return fit_mvee(points, min_semi_axis=min_semi_axis)


@dataclass
class GraspTracker:
    """Whether the gripper holds something, from its command and finger positions (no contacts).

    Holding starts when the gripper has been commanded closed, its fingers have stopped moving
    (the opening changed by less than ``settle`` for ``settle_steps`` consecutive steps of the
    close command: the still steps of an open gripper do not count, nor does the first step of a
    close, in which the fingers have barely started) and they stopped more than ``min_gap`` apart
    (something is between them; an empty Panda gripper closes to ≈ 1 mm, a bowl rim leaves ≈ 8 mm).
    It ends when the gripper is commanded open or the opening collapses below ``min_gap`` (the
    object slipped out).

    Args:
        min_gap: smallest finger opening (m) that means an object is held.
        settle: largest change of the opening per step (m) for the fingers to count as stopped.
        settle_steps: steps the fingers must stay stopped.

    Example:
        >>> tracker = GraspTracker()
        >>> [tracker.update(1.0, np.array([g, -g])) for g in (0.04, 0.02, 0.004, 0.004, 0.004)][-1]
        'grasped'
        >>> tracker.holding, tracker.update(-1.0, np.array([0.004, -0.004])), tracker.holding
        (True, 'released', False)
        >>> tracker.reset()  # open and still, then a close whose first steps barely move the fingers
        >>> [tracker.update(c, np.array([g, -g])) for c, g in ((-1.0, 0.04), (-1.0, 0.04), (1.0, 0.0398))]
        ['', '', '']
    """

    min_gap: float = 0.003
    settle: float = 0.0005
    settle_steps: int = 2
    holding: bool = field(default=False, init=False)
    _gap: float = field(default=float("nan"), init=False, repr=False)
    _still: int = field(default=0, init=False, repr=False)
    _closing: bool = field(default=False, init=False, repr=False)

    def reset(self) -> None:
        """Start an episode with nothing held."""
        self.holding, self._gap, self._still, self._closing = False, float("nan"), 0, False

    def update(self, command: float, finger_qpos: np.ndarray) -> str:
        """Feed one step's gripper command (> 0 closes) and finger positions; returns the event.

        Returns:
            ``"grasped"`` on the step holding starts, ``"released"`` on the step it ends, else ``""``.
        """
        gap = sum(map(abs, np.asarray(finger_qpos, dtype=np.float64).ravel().tolist()))  # numpy's sum, in order
        closing = command > 0.0
        # still steps count from the second step of a close: an open gripper's, and the first close step's (the fingers
        # have barely started), would report a grasp before the fingers reach the object
        self._still = self._still + 1 if closing and self._closing and abs(gap - self._gap) < self.settle else 0
        self._gap, self._closing = gap, closing
        if self.holding:
            if not closing or gap < self.min_gap:
                self.holding = False
                return "released"
            return ""
        if closing and gap > self.min_gap and self._still >= self.settle_steps:
            self.holding = True
            return "grasped"
        return ""
