"""Perception wrappers: which obstacle, where its points are, and the ellipsoids fitted to them.

- :class:`ObstacleGroundingWrapper` (DESIGN.md §1 steps 1–3): identify the critical obstacle,
  ground it in the cameras' depth images, fuse and clean the cloud → ``info["grounding"]`` (the
  cloud itself is the wrapper's ``points``: its size varies per scene, which vector envs cannot batch).
- :class:`EllipsoidFitWrapper` (step 4): MVEE of that cloud plus the end-effector ellipsoid at the
  current pose → ``info["ellipsoids"]`` (a fixed number of obstacle slots).

Both only translate between the Gymnasium API and :mod:`aegis_gym.perception` /
:mod:`aegis_gym.geometry`; spaces and actions pass through untouched. Field types are listed in
``docs/info_contract.md``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from aegis_gym.envs.scene import CameraFrame
from aegis_gym.geometry import Ellipsoid, fit_mvee
from aegis_gym.perception.clean import DEFAULT_EPS_SCALE, DEFAULT_KEEP_FRACTION, DEFAULT_MIN_POINTS, STAGES, clean_cloud
from aegis_gym.perception.grounding import GroundingDinoDetector, segmentation_mask
from aegis_gym.perception.identify import (
    VLMClient,
    describe_obstacle,
    match_obstacle,
    oracle_obstacle,
    preferred_names_for_suite,
)
from aegis_gym.perception.pointcloud import masked_cloud
from aegis_gym.wrappers._checks import require_count, require_info, require_positive, require_scene

IDENTIFY_METHODS = ("oracle", "vlm")
GROUND_METHODS = ("segmentation", "groundingdino")
FALLBACKS = ("oracle", "none")
DEFAULT_CAMERAS = ("agentview", "backview")
TALL_OBJECT_KEYWORDS = ("orange juice", "milk", "alphabet soup")

Identifier = Callable[[Any, Mapping[str, Any]], str]
Grounder = Callable[[Any, CameraFrame, str], np.ndarray]


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _method_name(method: str | Callable, valid: Sequence[str], argument: str) -> str:
    if callable(method):
        return getattr(method, "__name__", type(method).__name__)
    if method not in valid:
        raise ValueError(f"{argument} must be one of {list(valid)} or a callable, got {method!r}")
    return method


class ObstacleGroundingWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Identify, ground and clean the critical obstacle's point cloud; writes ``info["grounding"]``.

    Runs once after ``reset`` (the base env's reset already ran the wait steps) and, with
    ``update_every = N > 0``, again after every N-th step (re-grounding the name identified at
    reset; identification runs once per episode). Every step carries the latest result; the
    cleaned cloud is not in ``info`` (its (n, 3) shape varies per scene) but the read-only
    :attr:`points`, reachable from outside the stack with ``env.get_wrapper_attr("points")``.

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

    The masked depth pixels are back-projected, fused and cleaned
    (:func:`~aegis_gym.perception.clean.clean_cloud` with the scene's workspace bounds).

    Failures inside an episode are data: a VLM that is down or answers nothing usable, a phrase
    that matches no obstacle, a detector or custom callable that raises. With
    ``fallback="oracle"`` the scenario's active obstacle is used instead, with ``"none"`` the
    cloud stays empty (the CBF then has nothing to avoid). ``status`` is ``"empty"`` when no point
    is left, ``"fallback"`` when points exist but a fallback was taken (including DBSCAN keeping
    its input), ``"ok"`` otherwise; ``reason`` lists what happened.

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
            require_positive("voxel_size (or None)", voxel_size)
        require_positive("eps_scale", eps_scale)
        require_count("min_points", min_points)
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
        self.clean_options = {
            "keep_fraction": float(keep_fraction),
            "voxel_size": None if voxel_size is None else float(voxel_size),
            "eps_scale": float(eps_scale),
            "min_points": int(min_points),
        }
        self._steps = 0
        self._name = ""
        self._identify_notes: tuple[str, ...] = ()
        self._points = _read_only(np.zeros((0, 3)))
        self._grounding = self._result("empty", "not run yet", dict.fromkeys(STAGES, 0), 0.0)

    @property
    def scene(self) -> Any:
        return self.env.unwrapped.scene

    @property
    def points(self) -> np.ndarray:
        """The latest cleaned obstacle cloud: (n, 3) float64, read-only, n = ``info["grounding"]["n_points"]``."""
        return self._points

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._steps = 0
        self._update(info, identify=True)
        info["grounding"] = self._info()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        if self.update_every and self._steps % self.update_every == 0:
            self._update(info, identify=False)
        info["grounding"] = self._info()
        return obs, reward, terminated, truncated, info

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
            bounds = np.asarray(self.scene.workspace_bounds(), dtype=np.float64)
            poses = self.scene.object_poses()
            in_workspace = {
                body: bool(np.all((poses[body][0] >= bounds[:, 0]) & (poses[body][0] <= bounds[:, 1])))
                for body in obstacles
                if body in poses
            }
            body = match_obstacle(name, obstacles, in_workspace)
            if body is None:
                notes.append(f"{name!r} matches no obstacle in the scene")
                return self._fallback_name(info, notes)
            return body
        if isinstance(self._ground, GroundingDinoDetector) and name in obstacles:
            return describe_obstacle(name)
        return name

    def _update(self, info: Mapping[str, Any], *, identify: bool) -> None:
        start = time.perf_counter()
        needs_rgb = self.ground_method != "segmentation"
        needs_segmentation = self.ground_method != "groundingdino"
        frames: dict[str, CameraFrame] = {}
        for camera in self.cameras:
            rgb = needs_rgb or (identify and self._identify == "vlm" and camera == self.identify_camera)
            frames[camera] = self.scene.camera_frame(camera, rgb=rgb, segmentation=needs_segmentation)
        if identify:
            self._name, notes = self._identify_name(info, frames)
            self._identify_notes = tuple(notes)
        notes = list(self._identify_notes)
        target = self._target(self._name, info, notes)
        masks: dict[str, np.ndarray] = {}
        if target:
            for camera, frame in frames.items():
                try:
                    masks[camera] = self._ground(self.scene, frame, target)
                except Exception as error:  # detector or user grounder failing is data, not a crash
                    notes.append(f"ground failed on {camera}: {type(error).__name__}: {error}")
        cloud = masked_cloud([frames[camera] for camera in masks], list(masks.values()))
        cleaned = clean_cloud(cloud, self.scene.workspace_bounds(), **self.clean_options)
        notes += cleaned.notes
        counts = cleaned.stage_counts
        if target and counts["raw"] == 0:
            notes.append(f"no pixels of {target!r} in {', '.join(self.cameras)}")
        elif counts["raw"] and counts["workspace"] == 0:
            notes.append(f"all {counts['raw']} points fell outside the workspace bounds")
        status = "empty" if len(cleaned.points) == 0 else ("fallback" if notes else "ok")
        elapsed = (time.perf_counter() - start) * 1e3
        self._points = _read_only(np.array(cleaned.points, dtype=np.float64).reshape(-1, 3))
        self._grounding = self._result(status, "; ".join(notes), cleaned.stage_counts, elapsed)

    def _result(self, status: str, reason: str, stage_counts: dict[str, int], time_ms: float) -> dict[str, Any]:
        return {
            "status": status,
            "reason": reason,
            "obstacle_name": self._name,
            "identify": self.identify_method,
            "ground": self.ground_method,
            "n_points": int(len(self._points)),
            "stage_counts": {k: int(v) for k, v in stage_counts.items()},
            "time_ms": float(time_ms),
            "updated_at_step": int(self._steps),
        }

    def _info(self) -> dict[str, Any]:
        info = dict(self._grounding)
        info["stage_counts"] = dict(self._grounding["stage_counts"])
        return info


class EllipsoidFitWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Fit the obstacle ellipsoid to the grounded cloud and attach the end-effector ellipsoid.

    Writes ``info["ellipsoids"]`` on reset and every step: the MVEE of the cloud of the
    :class:`ObstacleGroundingWrapper` inside (read with ``env.get_wrapper_attr("points")``) and the
    end-effector ellipsoid at the current ``scene.ee_pose()``: centre ``p + R·ee_offset``, rotation
    ``R``, semi-axes ``ee_semi_axes`` — or ``tall_object_semi_axes`` when the instruction mentions
    one of ``tall_object_keywords`` (the grasped object hangs below the gripper). The MVEE is
    refitted only when the grounding's ``updated_at_step`` changes, so a step costs one pose read.

    The obstacle arrays have ``max_obstacles`` slots whatever the scene (``center``
    (max_obstacles, 3), ``rotation`` (max_obstacles, 3, 3), ``semi_axes`` (max_obstacles, 3)), so
    they batch in vector envs: the first ``count`` rows are the fitted ellipsoids, the other rows
    are NaN. The grounding identifies one obstacle, so ``count`` is 1, or 0 when fewer than
    ``min_points`` points were grounded. Every info carries fresh copies.

    Args:
        env: an env whose info carries ``"grounding"`` (wrap an :class:`ObstacleGroundingWrapper`).
        ee_semi_axes: end-effector ellipsoid semi-axes in the end-effector frame (m).
        ee_offset: its centre in the end-effector frame (m).
        tall_object_semi_axes: semi-axes used for tall grasped objects.
        tall_object_keywords: instruction phrases that select ``tall_object_semi_axes``.
        min_points: fewest grounded points that get an ellipsoid.
        min_semi_axis: smallest obstacle semi-axis (flat or thin clouds), see ``fit_mvee``.
        max_obstacles: number of obstacle slots in ``info["ellipsoids"]`` (int ≥ 1).

    Raises:
        RuntimeError: on reset/step when the inner env's info has no ``"grounding"`` or no inner
            wrapper has ``points``.

    Example:
        >>> import gymnasium as gym, aegis_gym
        >>> env = EllipsoidFitWrapper(ObstacleGroundingWrapper(gym.make("aegis_gym/ToyEllipsoid-v0")), max_obstacles=2)
        >>> obs, info = env.reset(seed=0)
        >>> info["ellipsoids"]["count"], info["ellipsoids"]["ee_semi_axes"].tolist()
        (1, [0.06, 0.12, 0.11])
        >>> info["ellipsoids"]["center"].shape, bool(np.isnan(info["ellipsoids"]["center"][1]).all())
        ((2, 3), True)
    """

    def __init__(
        self,
        env: gym.Env,
        ee_semi_axes: Sequence[float] = (0.06, 0.12, 0.11),
        ee_offset: Sequence[float] = (0.0, 0.0, -0.08),
        tall_object_semi_axes: Sequence[float] = (0.06, 0.12, 0.2),
        tall_object_keywords: Sequence[str] = TALL_OBJECT_KEYWORDS,
        min_points: int = 10,
        min_semi_axis: float = 0.005,
        max_obstacles: int = 1,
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
        require_count("min_points", min_points)
        require_positive("min_semi_axis", min_semi_axis)
        require_count("max_obstacles", max_obstacles)
        gym.utils.RecordConstructorArgs.__init__(
            self,
            ee_semi_axes=ee_semi_axes,
            ee_offset=ee_offset,
            tall_object_semi_axes=tall_object_semi_axes,
            tall_object_keywords=keywords,
            min_points=min_points,
            min_semi_axis=min_semi_axis,
            max_obstacles=max_obstacles,
        )
        gym.Wrapper.__init__(self, env)
        self.ee_semi_axes = semi_axes["ee_semi_axes"]
        self.tall_object_semi_axes = semi_axes["tall_object_semi_axes"]
        self.ee_offset = offset
        self.tall_object_keywords = tuple(k.lower() for k in keywords)
        self.min_points = int(min_points)
        self.min_semi_axis = float(min_semi_axis)
        self.max_obstacles = int(max_obstacles)
        self._episode_semi_axes = self.ee_semi_axes
        self._fitted_at: int | None = None
        self._count, self._obstacles = self._slots([])
        self._fit_ms = 0.0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        instruction = str(info.get("instruction", "")).lower()
        tall = any(keyword in instruction for keyword in self.tall_object_keywords)
        self._episode_semi_axes = self.tall_object_semi_axes if tall else self.ee_semi_axes
        self._fitted_at = None
        self._write(info)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._write(info)
        return obs, reward, terminated, truncated, info

    def _slots(self, ellipsoids: list[Ellipsoid]) -> tuple[int, dict[str, np.ndarray]]:
        """The count and the (max_obstacles, ...) arrays: the ellipsoids first, NaN rows after."""
        arrays = {
            "center": np.full((self.max_obstacles, 3), np.nan),
            "rotation": np.full((self.max_obstacles, 3, 3), np.nan),
            "semi_axes": np.full((self.max_obstacles, 3), np.nan),
        }
        for row, ellipsoid in enumerate(ellipsoids):
            for key, array in arrays.items():
                array[row] = getattr(ellipsoid, key)
        return len(ellipsoids), arrays

    def _cloud(self) -> np.ndarray:
        try:
            return np.asarray(self.env.get_wrapper_attr("points"), dtype=np.float64)
        except AttributeError as error:
            raise RuntimeError(
                "EllipsoidFitWrapper reads the cleaned cloud with env.get_wrapper_attr('points'), which no wrapper "
                "inside it has: put ObstacleGroundingWrapper inside EllipsoidFitWrapper"
            ) from error

    def _write(self, info: dict[str, Any]) -> None:
        grounding = require_info(info, "grounding", "EllipsoidFitWrapper", "ObstacleGroundingWrapper")
        if grounding["updated_at_step"] != self._fitted_at:
            start = time.perf_counter()
            points = self._cloud()
            fitted = [fit_mvee(points, min_semi_axis=self.min_semi_axis)] if len(points) >= self.min_points else []
            self._count, self._obstacles = self._slots(fitted)
            self._fit_ms = (time.perf_counter() - start) * 1e3
            self._fitted_at = grounding["updated_at_step"]
        position, quat = self.env.unwrapped.scene.ee_pose()
        ee = Ellipsoid.attached(position, quat, self._episode_semi_axes, self.ee_offset)
        info["ellipsoids"] = {
            "count": self._count,
            **{key: array.copy() for key, array in self._obstacles.items()},
            "ee_center": ee.center.copy(),
            "ee_rotation": ee.rotation.copy(),
            "ee_semi_axes": ee.semi_axes.copy(),
            "fit_ms": float(self._fit_ms),
        }
