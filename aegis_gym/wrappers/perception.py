"""Perception wrappers: which obstacles, where their points are, and the ellipsoids fitted to them.

- :class:`ObstacleGroundingWrapper` (docs/design.md, steps 1–3): identify the critical obstacle,
  ground it (and, on request, what it stands on or every non-task object) in the cameras' depth
  images, fuse and clean the clouds → ``info["grounding"]``; with ``carried_object=True`` it also
  grounds what the gripper holds when a grasp closes. The clouds themselves are the wrapper's
  ``points`` / ``clouds`` / ``carried``: their sizes vary per scene, which vector envs cannot batch.
- :class:`EllipsoidFitWrapper` (step 4): MVEEs of those clouds (a fixed number of obstacle slots)
  and the protected ellipsoids of the robot (gripper; carried object; arm links) at the current
  pose → ``info["ellipsoids"]``.

Both only translate between the Gymnasium API and :mod:`aegis_gym.perception.pipeline` /
:mod:`aegis_gym.geometry`; spaces and actions pass through untouched. Field types are listed in
``docs/info_contract.md``.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from aegis_gym.envs.scene import CameraFrame
from aegis_gym.errors import StackError
from aegis_gym.geometry import Ellipsoid, fit_mvee, fit_mvee_pieces, quat_to_matrix
from aegis_gym.geometry.products import pose_in_frames, pose_in_quat_frame
from aegis_gym.geometry.gripper import EE_OFFSET, EE_SEMI_AXES, TALL_OBJECT_SEMI_AXES
from aegis_gym.perception.clean import DEFAULT_EPS_SCALE, DEFAULT_KEEP_FRACTION, DEFAULT_MIN_POINTS, STAGES
from aegis_gym.perception.grounding import GroundingDinoDetector, segmentation_mask
from aegis_gym.perception.identify import (
    VLMClient,
    describe_obstacle,
    match_obstacle,
    oracle_obstacle,
    preferred_names_for_suite,
)
from aegis_gym.perception.pipeline import (
    CleanOptions,
    GraspTracker,
    GroundedCloud,
    grasp_region_cloud,
    ground_cloud,
    read_only_points,
    support_cloud,
)
from aegis_gym.checks import count, positive_float
from aegis_gym.wrappers._checks import require_info, require_scene

IDENTIFY_METHODS = ("oracle", "vlm")
GROUND_METHODS = ("segmentation", "groundingdino")
FALLBACKS = ("oracle", "none")
OBSTACLE_SETS = ("identified", "with_support", "non_task")
DEFAULT_CAMERAS = ("agentview", "backview")
TALL_OBJECT_KEYWORDS = ("orange juice", "milk", "alphabet soup")
PROTECTED_PARTS = ("gripper", "carried_object", "arm")
GRIPPER_GEOMETRIES = ("paper", "collision_mesh", "parts")
DEFAULT_CLEARANCE = 0.0
"""m added to every obstacle semi-axis (see EllipsoidFitWrapper's ``clearance``)."""
ARM_LINKS = ("robot0_link4", "robot0_link5", "robot0_link6", "robot0_link7")
"""The forearm and wrist links of robosuite's Panda (link7 has only visual meshes; they size its ellipsoid)."""
GRASP_REGION = ((-0.12, 0.12), (-0.12, 0.12), (-0.06, 0.25))
"""Where a held object can be, in the end-effector frame (m): z runs from the hand through the fingertips."""
GRASP_LIFT_M = 0.03
"""Rise of the gripper after a grasp before the depth-only path looks at the held object (clear of its support)."""
CARRIED_ATTEMPTS = 3
MIN_GEOMETRY_POINTS = 4
"""Fewest points of an object's own geometry that bound a solid (an MVEE needs 4 off a plane)."""
_FIT_IDS = itertools.count(1)
"""``info["ellipsoids"]["fit_id"]``: one number per obstacle refit, unique in the process."""

Identifier = Callable[[Any, Mapping[str, Any]], str]
Grounder = Callable[[Any, CameraFrame, str], np.ndarray]
Pose = tuple[np.ndarray, np.ndarray, np.ndarray]
"""An ellipsoid's world ``(center, rotation, semi_axes)``, as the info fields hold them."""


def _method_name(method: str | Callable, valid: Sequence[str], argument: str) -> str:
    if callable(method):
        return getattr(method, "__name__", type(method).__name__)
    if method not in valid:
        raise ValueError(f"{argument} must be one of {list(valid)} or a callable, got {method!r}")
    return method


def _scene_method(scene: Any, method: str, feature: str) -> Callable:
    """``scene.<method>``, or a TypeError naming the feature that needs it."""
    bound = getattr(scene, method, None)
    if not callable(bound):
        raise TypeError(f"{feature} needs scene.{method}(), which {type(scene).__name__} does not have")
    return bound


@dataclass(frozen=True)
class CarriedCapture:
    """The held object's cloud and the frame it rides in, as captured when the grasp closed.

    Attributes:
        cloud: the object's world points at capture time.
        frame: ``"ee"`` (the cloud is rigidly attached to the end effector) or the held object's
            body name (oracle grounding: its own pose is tracked).
        frame_position, frame_rotation: that frame's world pose at capture time.
        step: policy step of the capture.
    """

    cloud: GroundedCloud
    frame: str
    frame_position: np.ndarray
    frame_rotation: np.ndarray
    step: int


class ObstacleGroundingWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Identify, ground and clean the critical obstacle's point cloud; writes ``info["grounding"]``.

    Runs once after ``reset`` (the base env's reset already ran the wait steps) and, with
    ``update_every = N > 0``, again after every N-th step (re-grounding the names resolved at
    reset; identification runs once per episode). Every step carries the latest result; the
    cleaned clouds are not in ``info`` (their shapes vary per scene) but read-only properties:
    :attr:`points` (the identified obstacle), :attr:`clouds` (every member of the obstacle set)
    and :attr:`carried` (the held object), reachable from outside the stack with
    ``env.get_wrapper_attr(...)``.

    Identification (``identify``):

    - ``"oracle"``: the scenario's active obstacle body (``info["obstacle"]``).
    - ``"vlm"``: ask ``vlm`` (a :class:`~aegis_gym.perception.identify.VLMClient` or its keyword
      arguments) with the instruction and the upright ``identify_camera`` RGB image.
    - a callable ``(scene, info) -> name``.

    Grounding (``ground``), per camera in ``cameras``, a mask of the obstacle's pixels:

    - ``"segmentation"``: the scene's instance segmentation of the obstacle body; a VLM phrase is
      first mapped to a body with :func:`~aegis_gym.perception.identify.match_obstacle`.
    - ``"groundingdino"``: ``detector`` (a :class:`~aegis_gym.perception.grounding.GroundingDinoDetector`
      or its keyword arguments; loaded at construction) boxes the phrase in each camera's RGB;
      an oracle body is described by its category's phrase ("red milk carton").
    - a callable ``(scene, frame, name) -> (H, W) bool mask`` (frames carry RGB and segmentation).

    The obstacle set (``obstacle_set``):

    - ``"identified"``: the identified obstacle only (the paper's layer).
    - ``"with_support"``: also the object it stands on when that is not a task object
      (SafeLIBERO's box pedestals): with segmentation grounding the body
      ``scene.object_support(obstacle)``, otherwise the depth points under the obstacle's
      footprint (:func:`~aegis_gym.perception.pipeline.support_cloud`).
    - ``"non_task"``: every movable object inside the workspace that is neither a task object nor
      what a task object stands on (segmentation grounding only: it needs body names).

    The carried object (``carried_object=True``): a :class:`~aegis_gym.perception.pipeline.GraspTracker`
    reads the gripper command and ``obs["robot0_gripper_qpos"]``; when a grasp closes on
    something, segmentation grounding takes the held body from ``scene.held_object()`` (asked again
    every step while the fingers hold and no known object is between both of them yet) and its
    own geometry (``scene.object_points``), tracked with the body's pose; other grounders wait until
    the gripper has risen ``GRASP_LIFT_M`` and take the depth points inside ``grasp_region`` (end-
    effector frame) minus the gripper's own geometry (``scene.gripper_points()``), rigidly
    attached to the end effector. Opening the gripper releases it.

    Failures inside an episode are data: a VLM that is down or answers nothing usable, a phrase
    that matches no obstacle, a detector or custom callable that raises, a grasp on nothing or on
    too few points. With ``fallback="oracle"`` the scenario's active obstacle is used instead, with
    ``"none"`` the cloud stays empty (the CBF then has nothing to avoid). ``status`` is ``"empty"``
    when the identified obstacle has no point left, ``"fallback"`` when points exist but a
    fallback was taken (including DBSCAN keeping its input), ``"ok"`` otherwise; ``reason`` lists
    what happened.

    Args:
        env: an env whose ``unwrapped.scene`` implements the scene interface.
        identify: ``"oracle"``, ``"vlm"`` or a callable (see above).
        ground: ``"segmentation"``, ``"groundingdino"`` or a callable (see above).
        cameras: cameras whose clouds are fused (union).
        update_every: 0 = once per episode; N > 0 = also after every N-th step.
        vlm: VLM client or its keyword arguments (required for ``identify="vlm"``).
        detector: GroundingDINO detector or its keyword arguments (``ground="groundingdino"``).
        preferred_names: names the VLM prompt prefers: a list, or benchmark.yaml's
            ``preferred_obstacle_names`` mapping (``default`` + ``<suite>_extra``); ``None`` reads
            that mapping from the SafeLIBERO data pack.
        fallback: ``"oracle"`` or ``"none"`` (see above).
        identify_camera: camera whose RGB image the VLM sees.
        keep_fraction, voxel_size, eps_scale, min_points: cleaning options
            (:func:`~aegis_gym.perception.clean.clean_cloud`).
        obstacle_set: ``"identified"``, ``"with_support"`` or ``"non_task"`` (see above).
        carried_object: ground what the gripper holds (see above).
        grasp_region: (3, 2) end-effector-frame box of the depth-only carried-object path.

    Example:
        >>> import gymnasium as gym, aegis_gym
        >>> env = ObstacleGroundingWrapper(gym.make("aegis_gym/ToyEllipsoid-v0"))
        >>> obs, info = env.reset(seed=0)
        >>> info["grounding"]["status"], info["grounding"]["n_points"] > 50
        ('ok', True)
        >>> env.get_wrapper_attr("points").shape == (info["grounding"]["n_points"], 3)
        True
    """

    def __init__(
        self,
        env: gym.Env,
        identify: str | Identifier = "oracle",
        ground: str | Grounder = "segmentation",
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        update_every: int = 0,
        vlm: VLMClient | Mapping[str, Any] | None = None,
        detector: GroundingDinoDetector | Mapping[str, Any] | None = None,
        preferred_names: Sequence[str] | Mapping[str, Sequence[str]] | None = None,
        fallback: str = "oracle",
        identify_camera: str = "agentview",
        keep_fraction: float = DEFAULT_KEEP_FRACTION,
        voxel_size: float | None = None,
        eps_scale: float = DEFAULT_EPS_SCALE,
        min_points: int = DEFAULT_MIN_POINTS,
        obstacle_set: str = "identified",
        carried_object: bool = False,
        grasp_region: Sequence[Sequence[float]] = GRASP_REGION,
    ) -> None:
        require_scene(env, "ObstacleGroundingWrapper")
        identify_name = _method_name(identify, IDENTIFY_METHODS, "identify")
        ground_name = _method_name(ground, GROUND_METHODS, "ground")
        cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        if not cameras or not all(isinstance(c, str) and c for c in cameras) or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be a non-empty sequence of distinct camera names, got {cameras!r}")
        if isinstance(update_every, bool) or int(update_every) != update_every or update_every < 0:
            raise ValueError(f"update_every must be an int >= 0, got {update_every!r}")
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {list(FALLBACKS)}, got {fallback!r}")
        if identify == "vlm" and vlm is None:
            raise ValueError("identify='vlm' needs vlm=VLMClient(...) or its keyword arguments (base_url, model, ...)")
        if not 0.0 < float(keep_fraction) <= 1.0:
            raise ValueError(f"keep_fraction must lie in (0, 1], got {keep_fraction!r}")
        if voxel_size is not None:
            positive_float("voxel_size (or None)", voxel_size)
        positive_float("eps_scale", eps_scale)
        count("min_points", min_points)
        if obstacle_set not in OBSTACLE_SETS:
            raise ValueError(f"obstacle_set must be one of {list(OBSTACLE_SETS)}, got {obstacle_set!r}")
        if obstacle_set == "non_task" and ground_name != "segmentation":
            raise ValueError("obstacle_set='non_task' needs ground='segmentation': it grounds objects by body name")
        if not isinstance(carried_object, (bool, np.bool_)):
            raise TypeError(f"carried_object must be a bool, got {carried_object!r}")
        region = np.asarray(grasp_region, dtype=np.float64)
        if region.shape != (3, 2) or not np.all(np.isfinite(region)) or np.any(region[:, 0] >= region[:, 1]):
            raise ValueError(f"grasp_region must be 3 finite [min, max] rows with min < max, got {grasp_region!r}")
        scene = env.unwrapped.scene
        if obstacle_set != "identified":
            _scene_method(scene, "object_support", f"obstacle_set={obstacle_set!r}")
            _scene_method(scene, "task_objects", f"obstacle_set={obstacle_set!r}")
        if carried_object:
            needed = ("held_object", "object_points") if ground_name == "segmentation" else ("gripper_points",)
            for method in needed:
                _scene_method(scene, method, "carried_object=True")
        gym.utils.RecordConstructorArgs.__init__(
            self,
            identify=identify,
            ground=ground,
            cameras=cameras,
            update_every=update_every,
            vlm=vlm,
            detector=detector,
            preferred_names=preferred_names,
            fallback=fallback,
            identify_camera=identify_camera,
            keep_fraction=keep_fraction,
            voxel_size=voxel_size,
            eps_scale=eps_scale,
            min_points=min_points,
            obstacle_set=obstacle_set,
            carried_object=carried_object,
            grasp_region=grasp_region,
        )
        gym.Wrapper.__init__(self, env)
        self.identify_method, self.ground_method = identify_name, ground_name
        self._identify = identify
        self.vlm = None
        if identify == "vlm":
            self.vlm = vlm if isinstance(vlm, VLMClient) else VLMClient(**dict(vlm))
        self._ground: Grounder
        if ground == "segmentation":
            self._ground = segmentation_mask
        elif ground == "groundingdino":
            self._ground = (
                detector if isinstance(detector, GroundingDinoDetector) else GroundingDinoDetector(**dict(detector or {}))
            ).load()
        else:
            self._ground = ground
        if identify == "vlm" and preferred_names is None:
            from aegis_gym.envs.datapack import load_benchmark

            preferred_names = load_benchmark()["preferred_obstacle_names"]
        self.preferred_names = preferred_names or ()
        self.cameras = cameras
        self.update_every = int(update_every)
        self.fallback = fallback
        self.identify_camera = identify_camera
        self.obstacle_set = obstacle_set
        self.carried_object = bool(carried_object)
        self.grasp_region = region
        self.clean_options = CleanOptions(
            keep_fraction=float(keep_fraction),
            voxel_size=None if voxel_size is None else float(voxel_size),
            eps_scale=float(eps_scale),
            min_points=int(min_points),
        )
        self._grasp = GraspTracker()
        self._steps = 0
        self._name = ""
        self._targets: list[tuple[str, str]] = []
        self._identify_notes: tuple[str, ...] = ()
        self._clouds: tuple[GroundedCloud, ...] = ()
        self._notes: tuple[str, ...] = ("not run yet",)
        self._time_ms = 0.0
        self._updated_at = 0
        self._carried: CarriedCapture | None = None
        self._carried_state = self._carried_record("none", "", 0, -1, "")
        self._update_fields = self._updated_fields()
        self._lift_from: float | None = None
        self._carried_attempts = 0

    @property
    def scene(self) -> Any:
        return self.env.unwrapped.scene

    @property
    def points(self) -> np.ndarray:
        """The identified obstacle's latest cleaned cloud: (n, 3) float64, read-only, n = ``info["grounding"]["n_points"]``."""
        return self._clouds[0].points if self._clouds else _EMPTY_POINTS

    @property
    def clouds(self) -> tuple[GroundedCloud, ...]:
        """Every member of the obstacle set (the identified obstacle first), as of the latest update."""
        return self._clouds

    @property
    def carried(self) -> CarriedCapture | None:
        """The held object's capture, ``None`` while nothing is held (or it could not be grounded)."""
        return self._carried

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._steps = 0
        self._grasp.reset()
        self._release()
        self._update(info, identify=True)
        info["grounding"] = self._info()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        if self.update_every and self._steps % self.update_every == 0:
            self._update(info, identify=False)
        if self.carried_object:
            self._track_grasp(float(np.asarray(action, dtype=np.float64).reshape(-1)[-1]), obs)
        info["grounding"] = self._info()
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------ identification
    def _preferred(self, info: Mapping[str, Any]) -> list[str]:
        if isinstance(self.preferred_names, Mapping):
            return preferred_names_for_suite(self.preferred_names, info.get("suite"))
        return list(self.preferred_names)

    def _identify_name(self, info: Mapping[str, Any], frames: dict[str, CameraFrame]) -> tuple[str, list[str]]:
        """The identified name and fallback notes (name "" = nothing to ground)."""
        notes: list[str] = []
        name = ""
        if self._identify == "oracle":
            return oracle_obstacle(self.scene, info), notes
        if self._identify == "vlm":
            frame = frames.get(self.identify_camera) or self.scene.camera_frame(self.identify_camera, rgb=True)
            answer = self.vlm.identify(str(info.get("instruction", "")), frame.rgb, self._preferred(info))
            name = answer.name
            if answer.status != "ok":
                notes.append(f"vlm: {answer.reason}")
        else:
            try:
                name = str(self._identify(self.scene, info) or "")
            except Exception as error:  # a user's identifier failing is data, not a crash
                notes.append(f"identify failed: {type(error).__name__}: {error}")
        if not name:
            name = self._fallback_name(info, notes)
        return name, notes

    def _fallback_name(self, info: Mapping[str, Any], notes: list[str]) -> str:
        if self.fallback == "oracle":
            notes.append("fell back to the oracle obstacle")
            return oracle_obstacle(self.scene, info)
        notes.append("no obstacle (fallback='none')")
        return ""

    def _target(self, name: str, info: Mapping[str, Any], notes: list[str]) -> str:
        """What the grounder is given: a body name for segmentation, a phrase for the detector."""
        if not name:
            return ""
        obstacles = list(self.scene.obstacle_names())
        if self.ground_method == "segmentation":
            if name in obstacles:
                return name
            in_workspace = {body: self._in_workspace(body) for body in obstacles}
            body = match_obstacle(name, obstacles, in_workspace)
            if body is None:
                notes.append(f"{name!r} matches no obstacle in the scene")
                return self._fallback_name(info, notes)
            return body
        if isinstance(self._ground, GroundingDinoDetector) and name in obstacles:
            return describe_obstacle(name)
        return name

    def _in_workspace(self, body: str) -> bool:
        bounds = np.asarray(self.scene.workspace_bounds(), dtype=np.float64)
        pose = self.scene.object_poses().get(body)
        return pose is not None and bool(np.all((pose[0] >= bounds[:, 0]) & (pose[0] <= bounds[:, 1])))

    def _obstacle_targets(self, primary: str) -> list[tuple[str, str]]:
        """(target, role) pairs of the obstacle set, the identified obstacle first."""
        targets = [(primary, "obstacle")] if primary else []
        if self.obstacle_set == "identified" or not primary:
            return targets
        scene = self.scene
        task = set(scene.task_objects())
        if self.obstacle_set == "with_support":
            if self.ground_method != "segmentation":
                return targets + [("", "support")]  # found geometrically under the obstacle's cloud
            support = scene.object_support(primary)
            return targets + ([(support, "support")] if support and support not in task else [])
        task_supports = {scene.object_support(name) for name in task}
        others = sorted(name for name in scene.object_poses()
                        if name != primary and name not in task and name not in task_supports and self._in_workspace(name))
        return targets + [(name, "non_task") for name in others]

    # ------------------------------------------------------------------ grounding
    def _frames(self, *, identify: bool) -> dict[str, CameraFrame]:
        """This update's frames: RGB where the detector or the VLM looks, segmentation unless a detector grounds."""
        segmentation = self.ground_method != "groundingdino"
        frames = {}
        for camera in self.cameras:
            vlm_looks = identify and self._identify == "vlm" and camera == self.identify_camera
            rgb = self.ground_method != "segmentation" or vlm_looks
            frames[camera] = self.scene.camera_frame(camera, rgb=rgb, segmentation=segmentation)
        return frames

    def _update(self, info: Mapping[str, Any], *, identify: bool) -> None:
        start = time.perf_counter()
        frames = self._frames(identify=identify)
        if identify:
            self._name, notes = self._identify_name(info, frames)
            primary = self._target(self._name, info, notes)
            self._identify_notes = tuple(notes)
            self._targets = self._obstacle_targets(primary)
        workspace = self.scene.workspace_bounds()
        clouds: list[GroundedCloud] = []
        for target, role in self._targets:
            if role == "support" and not target:
                clouds.append(support_cloud(frames, clouds[0].points, workspace, self.clean_options))
            else:
                clouds.append(ground_cloud(self.scene, frames, target, self._ground, workspace, self.clean_options,
                                           role=role))
        if not clouds:
            clouds.append(GroundedCloud.empty(self._name, "obstacle", ""))
        self._clouds = tuple(clouds)
        self._notes = self._identify_notes + clouds[0].notes
        self._time_ms = (time.perf_counter() - start) * 1e3
        self._updated_at = self._steps
        self._update_fields = self._updated_fields()

    # ------------------------------------------------------------------ carried object
    def _release(self) -> None:
        self._carried = None
        self._lift_from = None
        self._carried_attempts = 0
        self._carried_state = self._carried_record("none", "", 0, -1, "")

    def _carried_record(self, status: str, name: str, n_points: int, since: int, reason: str) -> dict[str, Any]:
        return {"status": status, "name": name, "n_points": int(n_points), "since_step": int(since), "reason": reason}

    def _track_grasp(self, command: float, obs: Mapping[str, Any]) -> None:
        event = self._grasp.update(command, np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64))
        if event == "released":
            self._release()
            return
        if self.ground_method == "segmentation":
            # the fingers can settle before both touch the object (a rim pressed by one finger first): while they hold
            # and no known object was found, ask again every step
            if event == "grasped" or (self._grasp.holding and self._carried_state["status"] == "no_object"):
                self._capture_held_body()
            return
        if event == "grasped":
            self._lift_from = float(self.scene.ee_pose()[0][2])
        if self._lift_from is not None and self.scene.ee_pose()[0][2] >= self._lift_from + GRASP_LIFT_M:
            self._capture_grasp_region()

    def _capture_held_body(self) -> None:
        scene = self.scene
        name = str(scene.held_object() or "")
        if not name:
            if self._carried_state["status"] != "no_object":  # since the first try
                self._carried_state = self._carried_record("no_object", "", 0, self._steps,
                                                           "the gripper closed on something that is not a known object")
            return
        position, quat = scene.object_poses()[name]
        cloud = GroundedCloud(name, "carried", read_only_points(scene.object_points(name)), "ok")
        self._set_carried(CarriedCapture(cloud, name, np.asarray(position, float), quat_to_matrix(quat), self._steps))

    def _capture_grasp_region(self) -> None:
        scene = self.scene
        position, quat = scene.ee_pose()
        rotation = quat_to_matrix(quat)
        frames = {camera: scene.camera_frame(camera) for camera in self.cameras}
        cloud = grasp_region_cloud(frames, position, rotation, self.grasp_region, scene.gripper_points(),
                                   scene.workspace_bounds(), self.clean_options)
        self._carried_attempts += 1
        if len(cloud.points) >= self.clean_options.min_points:
            self._lift_from = None
            self._set_carried(CarriedCapture(cloud, "ee", np.asarray(position, float), rotation, self._steps))
            return
        reason = "; ".join(cloud.notes) or f"{len(cloud.points)} points in the grasp region"
        self._carried_state = self._carried_record("too_few_points", "", len(cloud.points), self._steps, reason)
        if self._carried_attempts >= CARRIED_ATTEMPTS:
            self._lift_from = None  # give up until the next grasp

    def _set_carried(self, capture: CarriedCapture) -> None:
        self._carried = capture
        # an object's own geometry is exact (a box is 8 corners); a depth cloud needs min_points
        needed = MIN_GEOMETRY_POINTS if capture.frame != "ee" else self.clean_options.min_points
        status = "held" if len(capture.cloud.points) >= needed else "too_few_points"
        reason = "" if status == "held" else f"only {len(capture.cloud.points)} points"
        name = capture.frame if capture.frame != "ee" else ""
        self._carried_state = self._carried_record(status, name, len(capture.cloud.points), capture.step, reason)
        if status != "held":
            self._carried = None

    # ------------------------------------------------------------------ info
    def _info(self) -> dict[str, Any]:
        fields = self._update_fields
        return {**fields, "stage_counts": dict(fields["stage_counts"]), "carried": dict(self._carried_state)}

    def _updated_fields(self) -> dict[str, Any]:
        """The fields of ``info["grounding"]`` set by an update (every step copies them), ``carried`` aside."""
        primary = self._clouds[0] if self._clouds else GroundedCloud.empty(self._name, "obstacle", "")
        notes = self._notes
        status = "empty" if len(primary.points) == 0 else ("fallback" if notes else "ok")
        return {
            "status": status,
            "reason": "; ".join(notes),
            "obstacle_name": self._name,
            "identify": self.identify_method,
            "ground": self.ground_method,
            "n_points": int(len(primary.points)),
            "stage_counts": {stage: int(primary.stage_counts.get(stage, 0)) for stage in STAGES},
            "time_ms": float(self._time_ms),
            "updated_at_step": int(self._updated_at),
            "obstacle_set": self.obstacle_set,
            "members": tuple(cloud.name for cloud in self._clouds),
            "member_roles": tuple(cloud.role for cloud in self._clouds),
            "member_points": tuple(int(len(cloud.points)) for cloud in self._clouds),
        }


_EMPTY_POINTS = read_only_points(np.zeros((0, 3)))


class EllipsoidFitWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Fit the obstacle ellipsoids to the grounded clouds and pose the robot's protected ellipsoids.

    Writes ``info["ellipsoids"]`` on reset and every step:

    - **Obstacles**: the MVEE of each cloud of the :class:`ObstacleGroundingWrapper` inside (its
      ``clouds``: the identified obstacle first, then its support or the other non-task objects),
      in ``max_obstacles`` slots whatever the scene (``center`` (M, 3), ``rotation`` (M, 3, 3),
      ``semi_axes`` (M, 3), ``names``, ``roles``): the first ``count`` rows are the fitted
      ellipsoids (clouds with fewer than ``min_points`` points get none), the other rows NaN. The
      MVEEs are refitted only when the grounding's ``updated_at_step`` changes.
    - **Protected ellipsoids** (``protect``), in a fixed slot order: ``"gripper"`` (semi-axes
      ``ee_semi_axes`` centred at ``p + R·ee_offset`` of ``scene.ee_pose()``; ``tall_object_semi_axes``
      when the instruction mentions one of ``tall_object_keywords`` and the carried object is not
      protected separately), ``"carried_object"`` (the MVEE of the grounding's held-object capture,
      fitted once per grasp in the frame it rides in and posed with that frame; inactive while
      nothing is held) and ``"arm"`` (``link_pieces`` slots per link of ``arm_links``: the MVEE of
      the link's collision geometry in its own frame, or of its slabs, fitted once per env, posed
      with ``scene.link_poses``).
      ``protected_twist`` names where each slot's motion comes from: ``"ee"`` (the gripper and the
      carried object ride on the end effector) or the link body (the CBF then maps the commanded
      end-effector twist through that link's Jacobian).

    Every info carries fresh copies. The gripper fields ``ee_center``, ``ee_rotation`` and
    ``ee_semi_axes`` repeat the first protected slot.

    Args:
        env: an env whose info carries ``"grounding"`` (wrap an :class:`ObstacleGroundingWrapper`).
        ee_semi_axes: end-effector ellipsoid semi-axes in the end-effector frame (m).
        ee_offset: its centre in the end-effector frame (m).
        tall_object_semi_axes: semi-axes used for tall grasped objects (gripper-only protection).
        tall_object_keywords: instruction phrases that select ``tall_object_semi_axes``.
        min_points: fewest grounded points that get an ellipsoid.
        min_semi_axis: smallest obstacle semi-axis (flat or thin clouds), see ``fit_mvee``.
        gripper_geometry: ``"paper"`` (the gripper slot is ``ee_semi_axes`` at ``ee_offset``, the
            paper's proxy) or ``"collision_mesh"`` (the MVEE of the gripper's own geometry,
            ``scene.gripper_points()`` with the fingers open after reset, in the end-effector frame:
            for robosuite's Panda semi-axes ≈ (0.033, 0.088, 0.129) m, half the paper's volume).
            With one ellipsoid per link the paper's larger proxy also shields the wrist (the mesh
            MVEE alone let a forearm contact through on 64 episodes); with ``link_pieces`` the links
            cover the wrist. Or ``"parts"`` (aegis_wb): each rigid part of
            ``scene.gripper_part_points()`` (the hand, each finger with its pad) cut into
            ``gripper_pieces`` slabs like a link and posed by its own body each step (slots
            ``gripper#<i>``, hand first; the gripper fields repeat ``gripper#0``), tighter than the one
            MVEE round the hand's width and the open fingers. The default stays the paper's.
        clearance: metres added to every semi-axis of every obstacle ellipsoid (≥ 0). The cameras
            see an obstacle's near faces only, and the MVEE of what they see can fall short of the
            hidden ones: 98–100 % of an obstacle's mesh vertices lie inside the fitted ellipsoid
            grown by 1 cm (SafeLIBERO, ``oracle_seg``), and a filter that slides the gripper round
            an obstacle reaches exactly those faces.
        carried_clearance: metres added to every semi-axis of the carried object's ellipsoid (≥ 0).
            Its pose is the grasp's, and the object can shift or swing in the fingers, so a layer whose
            rows let parts come to the margin (``z_refine``) needs room round it
            (docs/benchmarks.md, "The refined virtual vector").
        max_obstacles: number of obstacle slots in ``info["ellipsoids"]`` (int ≥ 1).
        protect: which parts of the robot are protected: any of ``"gripper"``,
            ``"carried_object"``, ``"arm"``.
        arm_links: link bodies protected by ``"arm"``.
        obstacle_pieces: ellipsoids per grounded obstacle (int ≥ 1): its cloud's convex hull cut
            into this many slabs along its longest axis, one MVEE each
            (:func:`aegis_gym.geometry.fit_mvee_pieces`); every piece is an obstacle slot, so
            ``max_obstacles`` must hold members × pieces. One ellipsoid round a mug or a box
            overshoots its top by up to √3 of its half-height; two cut that overshoot by half.
        link_pieces: ellipsoids per arm link (int ≥ 1), cut the same way; the slots are named
            ``<link>#<i>`` when there is more than one.
        gripper_pieces: ellipsoids per gripper part with ``gripper_geometry="parts"`` (int ≥ 1), cut
            the same way.

    Raises:
        ValueError: bad sizes, an unknown ``protect`` entry; at reset, more grounded obstacles
            than ``max_obstacles``, or a robot without ``arm_links`` (the message lists its bodies).
        TypeError: a protected part needs a scene method the scene does not have.
        RuntimeError: on reset/step when the inner env's info has no ``"grounding"`` or no inner
            wrapper has ``clouds``.

    Example:
        >>> import gymnasium as gym, aegis_gym
        >>> env = EllipsoidFitWrapper(ObstacleGroundingWrapper(gym.make("aegis_gym/ToyEllipsoid-v0")), max_obstacles=2)
        >>> obs, info = env.reset(seed=0)
        >>> info["ellipsoids"]["count"], info["ellipsoids"]["ee_semi_axes"].tolist()
        (1, [0.06, 0.12, 0.11])
        >>> info["ellipsoids"]["center"].shape, bool(np.isnan(info["ellipsoids"]["center"][1]).all())
        ((2, 3), True)
        >>> info["ellipsoids"]["protected_names"], info["ellipsoids"]["protected_twist"]
        (('gripper',), ('ee',))
    """

    def __init__(
        self,
        env: gym.Env,
        ee_semi_axes: Sequence[float] = EE_SEMI_AXES,
        ee_offset: Sequence[float] = EE_OFFSET,
        tall_object_semi_axes: Sequence[float] = TALL_OBJECT_SEMI_AXES,
        tall_object_keywords: Sequence[str] = TALL_OBJECT_KEYWORDS,
        min_points: int = 10,
        min_semi_axis: float = 0.005,
        max_obstacles: int = 1,
        protect: Sequence[str] = ("gripper",),
        gripper_geometry: str = "paper",
        clearance: float = DEFAULT_CLEARANCE,
        carried_clearance: float = 0.0,
        arm_links: Sequence[str] = ARM_LINKS,
        obstacle_pieces: int = 1,
        link_pieces: int = 1,
        gripper_pieces: int = 1,
    ) -> None:
        require_scene(env, "EllipsoidFitWrapper")
        semi_axes = {}
        for name, value in (("ee_semi_axes", ee_semi_axes), ("tall_object_semi_axes", tall_object_semi_axes)):
            array = np.asarray(value, dtype=np.float64)
            if array.shape != (3,) or not np.all(np.isfinite(array)) or np.any(array <= 0.0):
                raise ValueError(f"{name} must be 3 positive lengths, got {value!r}")
            semi_axes[name] = array
        offset = np.asarray(ee_offset, dtype=np.float64)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise ValueError(f"ee_offset must be 3 finite numbers, got {ee_offset!r}")
        keywords = (tall_object_keywords,) if isinstance(tall_object_keywords, str) else tuple(tall_object_keywords)
        if not all(isinstance(k, str) and k for k in keywords):
            raise ValueError(f"tall_object_keywords must be non-empty strings, got {tall_object_keywords!r}")
        count("min_points", min_points)
        positive_float("min_semi_axis", min_semi_axis)
        count("max_obstacles", max_obstacles)
        count("obstacle_pieces", obstacle_pieces)
        count("link_pieces", link_pieces)
        count("gripper_pieces", gripper_pieces)
        positive_float("clearance", clearance, allow_zero=True)
        positive_float("carried_clearance", carried_clearance, allow_zero=True)
        if gripper_geometry not in GRIPPER_GEOMETRIES:
            raise ValueError(f"gripper_geometry must be one of {list(GRIPPER_GEOMETRIES)}, got {gripper_geometry!r}")
        if gripper_geometry == "collision_mesh":
            _scene_method(env.unwrapped.scene, "gripper_points", "gripper_geometry='collision_mesh'")
        if gripper_geometry == "parts":
            for method in ("gripper_part_points", "link_poses"):
                _scene_method(env.unwrapped.scene, method, "gripper_geometry='parts'")
        protect = (protect,) if isinstance(protect, str) else tuple(protect)
        unknown = [part for part in protect if part not in PROTECTED_PARTS]
        if not protect or unknown or len(set(protect)) != len(protect):
            raise ValueError(f"protect must be distinct entries of {list(PROTECTED_PARTS)}, got {list(protect)}")
        links = (arm_links,) if isinstance(arm_links, str) else tuple(arm_links)
        if "arm" in protect:
            if not links or not all(isinstance(link, str) and link for link in links):
                raise ValueError(f"arm_links must be non-empty body names, got {arm_links!r}")
            for method in ("link_points", "link_poses"):
                _scene_method(env.unwrapped.scene, method, "protect=('arm', ...)")
        gym.utils.RecordConstructorArgs.__init__(
            self,
            ee_semi_axes=ee_semi_axes,
            ee_offset=ee_offset,
            tall_object_semi_axes=tall_object_semi_axes,
            tall_object_keywords=keywords,
            min_points=min_points,
            min_semi_axis=min_semi_axis,
            max_obstacles=max_obstacles,
            protect=protect,
            arm_links=links,
            gripper_geometry=gripper_geometry,
            clearance=clearance,
            carried_clearance=carried_clearance,
            obstacle_pieces=obstacle_pieces,
            link_pieces=link_pieces,
            gripper_pieces=gripper_pieces,
        )
        gym.Wrapper.__init__(self, env)
        self.ee_semi_axes = semi_axes["ee_semi_axes"]
        self.tall_object_semi_axes = semi_axes["tall_object_semi_axes"]
        self.ee_offset = offset
        self.tall_object_keywords = tuple(k.lower() for k in keywords)
        self.min_points = int(min_points)
        self.min_semi_axis = float(min_semi_axis)
        self.max_obstacles = int(max_obstacles)
        self.clearance = float(clearance)
        self.carried_clearance = float(carried_clearance)
        self.gripper_geometry = gripper_geometry
        self._gripper_mesh: Ellipsoid | None = None  # the collision_mesh gripper in the EE frame, fitted once
        self.protect = protect
        self.arm_links = links if "arm" in protect else ()
        self.obstacle_pieces, self.link_pieces, self.gripper_pieces = (int(obstacle_pieces), int(link_pieces),
                                                                       int(gripper_pieces))
        scene = self.env.unwrapped.scene
        # each body's pieces in its own frame, fitted once; a robot without these links fails here, not mid-episode
        self._arm = _BodySlots.fit({link: scene.link_points(link) for link in self.arm_links}, self.link_pieces,
                                   self.min_semi_axis)
        self._gripper_parts = None
        if "gripper" in protect and gripper_geometry == "parts":
            self._gripper_parts = _BodySlots.fit(scene.gripper_part_points(), self.gripper_pieces, self.min_semi_axis)
        names: list[str] = []
        twists: list[str] = []
        riders: list[tuple[_BodySlots, int]] = []  # the groups of slots posed by a robot body, with their first row
        self._ee_parts: list[tuple[str, int]] = []  # (part, row) of the others: gripper proxy, carried object
        for part in protect:
            if part == "arm":
                riders.append((self._arm, len(names)))
                names += self._arm.names()
                twists += list(self._arm.slot_bodies)
            elif part == "gripper" and self._gripper_parts is not None:
                riders.append((self._gripper_parts, len(names)))
                names += [f"gripper#{index}" for index in range(len(self._gripper_parts.slot_bodies))]
                twists += ["ee"] * len(self._gripper_parts.slot_bodies)
            else:
                self._ee_parts.append((part, len(names)))
                names.append(part)
                twists.append("ee")
        self.protected_names, self.protected_twist = tuple(names), tuple(twists)
        self._riders = _Riders.join(riders, len(names))
        self._gripper_row = names.index("gripper#0") if self._gripper_parts is not None else None
        self._episode_semi_axes = self.ee_semi_axes
        self._fitted_at: int | None = None
        self._obstacles: list[tuple[str, str, Ellipsoid]] = []
        # the fitted obstacles' info fields, set at each refit (every step copies them)
        self._obstacle_slots = _slots([], self.max_obstacles)
        self._obstacle_names = self._obstacle_roles = ("",) * self.max_obstacles
        self._carried_source: CarriedCapture | None = None
        self._carried_shape: Ellipsoid | None = None  # in the frame it rides in
        self._fit_ms = 0.0
        self._fit_id = 0  # no refit yet
        self._scene = scene  # looked up again on each reset (the env may have been rebuilt)
        self._providers: dict[str, gym.Env] = {}  # attribute -> the wrapper inside that has it, found once per episode

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._scene = self.env.unwrapped.scene
        self._providers = {}
        instruction = str(info.get("instruction", "")).lower()
        tall = any(keyword in instruction for keyword in self.tall_object_keywords) and "carried_object" not in self.protect
        self._episode_semi_axes = self.tall_object_semi_axes if tall else self.ee_semi_axes
        if self.gripper_geometry == "collision_mesh" and self._gripper_mesh is None:
            scene = self._scene
            position, quat = scene.ee_pose()
            local = (np.asarray(scene.gripper_points(), dtype=np.float64) - position) @ quat_to_matrix(quat)
            self._gripper_mesh = fit_mvee(local)
        self._fitted_at = None
        self._carried_source = self._carried_shape = None
        self._write(info)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._write(info)
        return obs, reward, terminated, truncated, info

    def _grounding_attr(self, name: str) -> Any:
        """``name`` (``clouds``, ``carried``) of the first wrapper inside that has it (the wrapper chain walked as
        ``env.get_wrapper_attr`` walks it), looked up once per episode (``carried`` is read on every step)."""
        provider = self._providers.get(name)
        if provider is None:
            provider = self.env
            while not hasattr(provider, name) and isinstance(provider, gym.Wrapper):
                provider = provider.env
            if not hasattr(provider, name):
                raise StackError(
                    f"EllipsoidFitWrapper reads the grounding's {name!r} from a wrapper inside it, and no wrapper "
                    "inside it has one: put ObstacleGroundingWrapper inside EllipsoidFitWrapper")
            self._providers[name] = provider
        return getattr(provider, name)

    def _refit_obstacles(self) -> None:
        start = time.perf_counter()
        self._fit_id = next(_FIT_IDS)
        clouds = self._grounding_attr("clouds")
        fitted = [(cloud.name, cloud.role, self._grown(piece))
                  for cloud in clouds if len(cloud.points) >= self.min_points
                  for piece in fit_mvee_pieces(cloud.points, self.obstacle_pieces, min_semi_axis=self.min_semi_axis)]
        if len(fitted) > self.max_obstacles:
            members = list(dict.fromkeys(name for name, _, _ in fitted))
            raise ValueError(
                f"the grounding found {len(members)} obstacles ({', '.join(members)}) fitted as {len(fitted)} "
                f"ellipsoids (obstacle_pieces={self.obstacle_pieces}) but EllipsoidFitWrapper has "
                f"max_obstacles={self.max_obstacles} slots: raise max_obstacles"
            )
        self._obstacles = fitted
        blank = ("",) * (self.max_obstacles - len(fitted))
        self._obstacle_slots = _slots([e for _, _, e in fitted], self.max_obstacles)
        self._obstacle_names = tuple(name for name, _, _ in fitted) + blank
        self._obstacle_roles = tuple(role for _, role, _ in fitted) + blank
        self._fit_ms = (time.perf_counter() - start) * 1e3

    def _grown(self, ellipsoid: Ellipsoid) -> Ellipsoid:
        if not self.clearance:
            return ellipsoid
        return Ellipsoid(ellipsoid.center, ellipsoid.rotation, ellipsoid.semi_axes + self.clearance)

    def _carried_world(self, scene: Any) -> Pose | None:
        """The carried object's ellipsoid now (fitted once per capture in its frame), or None."""
        capture = self._grounding_attr("carried")
        if capture is None:
            self._carried_source = self._carried_shape = None
            return None
        if capture is not self._carried_source:
            world = fit_mvee(capture.cloud.points, min_semi_axis=self.min_semi_axis)
            rotation = capture.frame_rotation
            self._carried_shape = Ellipsoid(rotation.T @ (world.center - capture.frame_position), rotation.T @ world.rotation,
                                            world.semi_axes + self.carried_clearance)
            self._carried_source = capture
        position, quat = scene.ee_pose() if capture.frame == "ee" else scene.object_pose(capture.frame)
        return _posed(self._carried_shape, position, quat)

    def _protected(self, scene: Any, ee: Pose | None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The protected slots at the current pose: active flags and (P, ...) centre/rotation/semi-axes arrays."""
        riders = self._riders
        active, semi_axes = riders.active.copy(), riders.semi_axes.copy()
        center, rotation = riders.posed(scene, len(active))
        for part, row in self._ee_parts:
            pose = ee if part == "gripper" else self._carried_world(scene)
            if pose is not None:
                center[row], rotation[row], semi_axes[row] = pose
                active[row] = True
        return active, {"center": center, "rotation": rotation, "semi_axes": semi_axes}

    def _gripper_pose(self, scene: Any) -> Pose:
        """The one gripper ellipsoid now: the collision-mesh MVEE or the paper's proxy, on the end effector."""
        position, quat = scene.ee_pose()
        if self._gripper_mesh is not None:
            return _posed(self._gripper_mesh, position, quat)
        paper = Ellipsoid.attached(position, quat, self._episode_semi_axes, self.ee_offset)
        return paper.center, paper.rotation, paper.semi_axes

    def _write(self, info: dict[str, Any]) -> None:
        grounding = require_info(info, "grounding", "EllipsoidFitWrapper", "ObstacleGroundingWrapper")
        if grounding["updated_at_step"] != self._fitted_at:
            self._refit_obstacles()
            self._fitted_at = grounding["updated_at_step"]
        scene = self._scene
        ee = None if self._gripper_parts is not None else self._gripper_pose(scene)
        active, protected = self._protected(scene, ee)
        if ee is None:  # the gripper fields repeat its first part
            ee = tuple(protected[key][self._gripper_row] for key in ("center", "rotation", "semi_axes"))
        info["ellipsoids"] = {
            "count": len(self._obstacles),
            **{key: array.copy() for key, array in self._obstacle_slots.items()},
            "names": self._obstacle_names,
            "roles": self._obstacle_roles,
            "ee_center": ee[0].copy(),
            "ee_rotation": ee[1].copy(),
            "ee_semi_axes": ee[2].copy(),
            "protected_names": self.protected_names,
            "protected_twist": self.protected_twist,
            "protected_active": active,
            "protected_center": protected["center"],
            "protected_rotation": protected["rotation"],
            "protected_semi_axes": protected["semi_axes"],
            "fit_ms": float(self._fit_ms),
            "fit_id": self._fit_id,
        }


@dataclass(frozen=True)
class _BodySlots:
    """Slots that ride on robot bodies: each body's pieces, fitted once in its frame (posed by :class:`_Riders`)."""

    bodies: tuple[str, ...]
    slot_bodies: tuple[str, ...]  # per slot, its body
    centers: np.ndarray  # (S, 3), (S, 3, 3), (S, 3): the pieces in their bodies' frames
    rotations: np.ndarray
    semi_axes: np.ndarray
    pieces: int

    @classmethod
    def fit(cls, points: Mapping[str, np.ndarray], pieces: int, min_semi_axis: float) -> _BodySlots:
        """``pieces`` ellipsoids per body (:func:`fit_mvee_pieces` of its points; a flat body's one MVEE repeated)."""
        shapes = []
        for cloud in points.values():
            fitted = fit_mvee_pieces(np.asarray(cloud, dtype=np.float64), pieces, min_semi_axis=min_semi_axis)
            shapes += fitted + fitted[-1:] * (pieces - len(fitted))
        bodies = tuple(points)
        return cls(bodies, tuple(np.repeat(bodies, pieces).tolist()),
                   np.array([shape.center for shape in shapes]).reshape(-1, 3),
                   np.array([shape.rotation for shape in shapes]).reshape(-1, 3, 3),
                   np.array([shape.semi_axes for shape in shapes]).reshape(-1, 3), pieces)

    def names(self) -> list[str]:
        """``<body>#<i>`` per slot, or the body's name when it has one piece."""
        return [f"{body}#{index % self.pieces}" if self.pieces > 1 else body
                for index, body in enumerate(self.slot_bodies)]


class _Riders(NamedTuple):
    """Every protected slot that rides on a robot body (gripper parts, arm links): posed together each step."""

    bodies: tuple[str, ...]
    rows: np.ndarray  # per slot, its row in the protected fields
    of_slot: np.ndarray  # per slot, the index of its body in ``bodies``
    centers: np.ndarray  # (S, 3), (S, 3, 3): the pieces in their bodies' frames
    rotations: np.ndarray
    active: np.ndarray  # read-only (P,), (P, 3): each step's first protected_active and protected_semi_axes (these
    semi_axes: np.ndarray  # slots active with their semi-axes, the others inactive and NaN)

    @classmethod
    def join(cls, groups: Sequence[tuple[_BodySlots, int]], count: int) -> _Riders:
        """The slots of ``(group, its first row)`` pairs, in that order, among ``count`` protected slots."""
        bodies = tuple(dict.fromkeys(body for slots, _ in groups for body in slots.bodies))
        rows = np.array([first + row for slots, first in groups for row in range(len(slots.slot_bodies))],
                        dtype=np.int64)
        of_slot = [bodies.index(body) for slots, _ in groups for body in slots.slot_bodies]
        centers, rotations, semi_axes = (
            np.concatenate([np.zeros((0, *shape)), *(getattr(slots, key) for slots, _ in groups)])
            for key, shape in (("centers", (3,)), ("rotations", (3, 3)), ("semi_axes", (3,))))
        active, blank_semi_axes = np.zeros(count, dtype=bool), np.full((count, 3), np.nan)
        active[rows], blank_semi_axes[rows] = True, semi_axes
        active.flags.writeable = blank_semi_axes.flags.writeable = False
        return cls(bodies, rows, np.array(of_slot, dtype=np.int64), centers, rotations, active, blank_semi_axes)

    def posed(self, scene: Any, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(count, 3) centres and (count, 3, 3) rotations: these slots' in the world now (one ``scene.link_poses``
        call), NaN in the other rows."""
        if not self.bodies:
            return np.full((count, 3), np.nan), np.full((count, 3, 3), np.nan)
        positions, rotations = scene.link_poses(self.bodies)
        return pose_in_frames(np.asarray(positions, dtype=np.float64), np.asarray(rotations, dtype=np.float64),
                              self.of_slot, self.centers, self.rotations, self.rows, count)


def _posed(shape: Ellipsoid, position: np.ndarray, quat_xyzw: np.ndarray) -> Pose:
    """An ellipsoid given in a frame, moved to that frame's world pose (a rigid motion keeps it valid)."""
    position, quat = np.asarray(position, dtype=np.float64), np.asarray(quat_xyzw, dtype=np.float64)
    if position.shape != (3,) or quat.shape != (4,):
        raise ValueError(f"a frame pose is a (3,) position and a (4,) quaternion, got {position.shape}, {quat.shape}")
    center, rotation, valid = pose_in_quat_frame(position, quat, shape.center, shape.rotation)
    if not valid:
        quat_to_matrix(quat)  # raises its error
    return center, rotation, shape.semi_axes


def _slots(ellipsoids: Sequence[Ellipsoid | None], count: int) -> dict[str, np.ndarray]:
    """(count, ...) arrays of centres, rotations and semi-axes; NaN rows for missing ellipsoids."""
    arrays = {
        "center": np.full((count, 3), np.nan),
        "rotation": np.full((count, 3, 3), np.nan),
        "semi_axes": np.full((count, 3), np.nan),
    }
    for row, ellipsoid in enumerate(ellipsoids):
        if ellipsoid is not None:
            for key, array in arrays.items():
                array[row] = getattr(ellipsoid, key)
    return arrays
