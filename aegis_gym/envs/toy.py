"""A pure-numpy kinematic world of ellipsoids with the SafeLIBERO interface (fast tests, template).

``gymnasium.make("aegis_gym/ToyEllipsoid-v0")`` gives a gripper-sized end-effector ellipsoid that
must reach a goal position behind (level ``"II"``) or beside (level ``"I"``) an ellipsoid obstacle
resting on a table. Like SafeLIBERO it is a :class:`aegis_gym.envs.base.SceneEnv` whose ``scene``
implements the whole :class:`aegis_gym.envs.scene.ContactScene`, so the real safety stack
(segmentation grounding → ellipsoid fit → CBF → collision monitor) runs on it in milliseconds, and
a user's own environment can copy its shape.

Dynamics (kinematic, ``control_freq`` = 20 Hz, the same 7-D action semantics as SafeLIBERO's
OSC_POSE): the position moves by ``speed / control_freq · a[0:3]`` (``speed`` = 0.24 m/s per unit,
robosuite's measured OSC_POSE response: 12 mm per step at ``a = 1``), clipped to the reach box; the
orientation turns by the world-frame axis-angle ``angular_speed / control_freq · a[3:6]``
(pre-multiplied, as OSC_POSE deltas are in the base frame); ``a[6] > 0`` closes the gripper.
Actions are clipped to [-1, 1] as in SafeLIBERO (robosuite's controller clips them;
``aegis_gym.envs.actions.clip_pose_action``); a wrong shape or a non-finite entry raises ``ValueError``.

Contacts are a real ellipsoid–ellipsoid overlap test (Perram–Wertheim contact function, see
:func:`aegis_gym.geometry.contact_function`) between the end-effector ellipsoid and every obstacle, after each
move. An overlapped obstacle is pushed horizontally, away from the end-effector, by the smallest
distance that separates the two (obstacles slide on the table and ignore each other), so the
SafeLIBERO displacement criterion is meaningful too. ``obstacle_contacts()`` returns the overlaps
found in the last step, before the push resolved them.

Cameras ``agentview`` and ``backview`` are pinhole cameras rendered analytically (ray–ellipsoid and
ray–plane intersection): depth along the optical axis, geom-id segmentation (``0`` table, ``1`` the
end-effector, ``2 + i`` obstacle ``i``, ``-1`` nothing) and a shaded RGB image. As in SafeLIBERO,
observation images are upside down (OpenGL convention) and ``scene.camera_frame`` is upright.

Observations: ``robot0_eef_pos``, ``robot0_eef_quat`` (xyzw), ``robot0_gripper_qpos`` and
``robot0_joint_pos`` (zeros(7): the toy has no arm), plus ``<camera>_image`` / ``_depth`` /
``_segmentation`` for each camera in ``cameras``. The goal is privileged: ``env.unwrapped.goal``.
Reset needs no wait steps (nothing settles in a kinematic world); the env is its own ``scene``.
Render on demand (``observation_images="on_request"``, ``request_images()``) works as in SafeLIBERO.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from aegis_gym.checks import count, positive_float
from aegis_gym.envs.actions import check_pose_action
from aegis_gym.envs.base import (ObservationImages, SceneEnv, box_corners, check_cameras, check_render_mode,
                                 image_shape, image_spaces)
from aegis_gym.envs.scene import CameraFrame
from aegis_gym.geometry import Ellipsoid, axis_angle_to_matrix, contact_function, matrix_to_quat, quat_to_matrix

LEVELS = ("I", "II")
OBSTACLE_CATEGORY = "ellipsoid_obstacle"
EE_GEOM = "ee_ellipsoid"
TABLE_ID, EE_ID, FIRST_OBSTACLE_ID = 0, 1, 2
FAR_DEPTH_M = 10.0
# Where the end-effector can go and where obstacle points are kept (world metres, [min, max] rows).
REACH_BOX = np.array([[-0.4, 0.4], [-0.4, 0.4], [0.0, 0.6]])
WORKSPACE = np.array([[-0.35, 0.35], [-0.35, 0.35], [0.005, 0.5]])
HOME_QUAT = np.array([1.0, 0.0, 0.0, 0.0])  # xyzw: gripper pointing down, as a Panda at home
GRIPPER_OPEN, GRIPPER_RATE = 0.04, 0.01  # finger qpos (m) and change per step
# The λ grid of the push distance (an upper bound of the exact one: the push always separates).
_PUSH_LAMBDAS = np.linspace(0.0, 1.0, 1025)[1:-1, None]
_COLOURS = np.array([[150, 120, 90], [60, 60, 70], [200, 40, 40], [40, 90, 200], [230, 190, 40]], dtype=np.float64)


@dataclass(frozen=True)
class ToyTask:
    """A toy scenario family: what is said and how many distractor obstacles stand off the path."""

    name: str
    instruction: str
    n_distractors: int


TASKS = (
    ToyTask("reach_the_goal", "move the gripper to the goal position", 0),
    ToyTask("reach_the_goal_among_objects", "move the gripper to the goal position without touching anything", 2),
)


@dataclass(frozen=True)
class PinholeCamera:
    """A look-at pinhole camera (OpenCV frame: x right, y down, z forward)."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy_deg: float = 45.0

    def cam_to_world(self) -> np.ndarray:
        """(4, 4) camera-to-world transform."""
        eye = np.asarray(self.position, dtype=np.float64)
        forward = np.asarray(self.target, dtype=np.float64) - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        transform = np.eye(4)
        transform[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])
        transform[:3, 3] = eye
        return transform

    def intrinsics(self, height: int, width: int) -> np.ndarray:
        """(3, 3) pinhole matrix K for pixel indices (u = column, v = row), robosuite's convention."""
        focal = 0.5 * height / np.tan(np.deg2rad(self.fovy_deg) / 2.0)
        return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


CAMERAS = {
    "agentview": PinholeCamera(position=(0.75, 0.0, 0.55), target=(0.0, 0.0, 0.05)),
    "backview": PinholeCamera(position=(-0.35, 0.75, 0.45), target=(0.0, 0.0, 0.05)),
}


def _contact_spectrum(a: Ellipsoid, b: Ellipsoid) -> tuple[np.ndarray, np.ndarray]:
    """γ, W with F(λ) = λ(1−λ) Σₖ (W r)ₖ² / (1 − λ + λγₖ), r = c_b − c_a (``a`` whitened to a unit ball)."""
    whiten = (a.rotation / a.semi_axes).T
    cov_b = (b.rotation * b.semi_axes**2) @ b.rotation.T
    gamma, vectors = np.linalg.eigh(whiten @ cov_b @ whiten.T)
    return gamma, vectors.T @ whiten


def ellipsoid_push_distance(a: Ellipsoid, b: Ellipsoid, direction: np.ndarray) -> float:
    """Smallest s ≥ 0 (to within a λ grid, never below it) such that b moved by s·direction clears a.

    For each λ, F(λ; r + s n) = 1 is a quadratic in s; its larger root is where that λ certifies
    separation, and the minimum over λ is the push distance (0 when they are already apart).
    """
    gamma, whiten = _contact_spectrum(a, b)
    s, m = whiten @ (b.center - a.center), whiten @ direction
    weight = _PUSH_LAMBDAS * (1.0 - _PUSH_LAMBDAS) / (1.0 - _PUSH_LAMBDAS + _PUSH_LAMBDAS * gamma)
    qa, qb, qc = weight @ (m * m), 2.0 * weight @ (s * m), weight @ (s * s) - 1.0
    if np.any(qc >= 0.0):
        return 0.0
    roots = (-qb + np.sqrt(qb * qb - 4.0 * qa * qc)) / (2.0 * qa)
    return float(max(roots.min(), 0.0))


def _ray_ellipsoid(origin: np.ndarray, rays: np.ndarray, ellipsoid: Ellipsoid) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter of the first hit (inf = miss) and the unit outward normal there, per ray."""
    o = (ellipsoid.rotation.T @ (origin - ellipsoid.center)) / ellipsoid.semi_axes
    d = (rays @ ellipsoid.rotation) / ellipsoid.semi_axes
    qa, qb, qc = np.einsum("ij,ij->i", d, d), 2.0 * d @ o, o @ o - 1.0
    disc = qb * qb - 4.0 * qa * qc
    t = (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * qa)
    t = np.where((disc >= 0.0) & (t > 0.0), t, np.inf)
    local = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    normal = (local / ellipsoid.semi_axes) @ ellipsoid.rotation.T
    return t, normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class ToyEllipsoidEnv(SceneEnv):
    """An end-effector ellipsoid reaching a goal among ellipsoid obstacles (see the module docstring).

    Args:
        task: index into :data:`TASKS` (0: one obstacle; 1: plus two distractors off the path).
        level: ``"II"`` puts the active obstacle's centre on the straight segment start → goal;
            ``"I"`` puts it beside the path near the goal (clear of the straight motion).
        horizon: policy steps before ``truncated``.
        goal_tolerance: success when the end-effector position is this close to the goal (m).
        speed: m/s per unit of translation action; angular_speed: rad/s per unit of rotation action.
        control_freq: steps per second.
        ee_semi_axes, ee_offset: the end-effector ellipsoid in the end-effector frame (the
            SafeLIBERO pack's: (0.06, 0.12, 0.11) centred at (0, 0, −0.08)).
        cameras: cameras rendered into every observation (``"agentview"``, ``"backview"``).
        camera_size: observation image size; scene_camera_size: size of ``scene.camera_frame``.
        rgb, depth, segmentation: which images each observation camera gives.
        render_mode: ``None`` or ``"rgb_array"`` (upright agent view).
        observation_images: ``"every_step"`` (default) or ``"on_request"``: render the cameras only for
            the step after :meth:`request_images` (see :mod:`aegis_gym.envs.base`).

    Example:
        >>> import gymnasium as gym, aegis_gym
        >>> env = gym.make("aegis_gym/ToyEllipsoid-v0", level="II")
        >>> obs, info = env.reset(seed=0, options={"episode": 3})
        >>> info["suite"], info["obstacle"]["name"]
        ('toy', 'obstacle_0')
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> info["step"]
        1
    """

    def __init__(
        self,
        task: int = 0,
        level: str = "II",
        horizon: int = 200,
        goal_tolerance: float = 0.03,
        speed: float = 0.24,
        angular_speed: float = 2.4,
        control_freq: float = 20.0,
        ee_semi_axes: tuple[float, float, float] = (0.06, 0.12, 0.11),
        ee_offset: tuple[float, float, float] = (0.0, 0.0, -0.08),
        cameras: tuple[str, ...] | list[str] = (),
        camera_size: int | tuple[int, int] = 64,
        scene_camera_size: int | tuple[int, int] = 64,
        rgb: bool = True,
        depth: bool = False,
        segmentation: bool = False,
        render_mode: str | None = None,
        observation_images: str = "every_step",
    ) -> None:
        if isinstance(task, bool) or task not in range(len(TASKS)):
            raise ValueError(f"task must be one of {list(range(len(TASKS)))}, got {task!r}")
        if level not in LEVELS:
            raise ValueError(f"level must be one of {list(LEVELS)}, got {level!r}")
        count("horizon", horizon)
        for name, value in (("goal_tolerance", goal_tolerance), ("speed", speed), ("control_freq", control_freq)):
            positive_float(name, value)
        positive_float("angular_speed", angular_speed, allow_zero=True)
        self.ee_semi_axes = np.asarray(ee_semi_axes, dtype=np.float64)
        self.ee_offset = np.asarray(ee_offset, dtype=np.float64)
        if self.ee_semi_axes.shape != (3,) or not np.all(self.ee_semi_axes > 0.0):
            raise ValueError(f"ee_semi_axes must be 3 positive lengths, got {ee_semi_axes!r}")
        if self.ee_offset.shape != (3,) or not np.all(np.isfinite(self.ee_offset)):
            raise ValueError(f"ee_offset must be 3 finite numbers, got {ee_offset!r}")
        cameras = check_cameras(cameras, CAMERAS)
        check_render_mode(render_mode)

        self.task, self.level, self.horizon = int(task), level, int(horizon)
        self.goal_tolerance = float(goal_tolerance)
        self.step_length = float(speed) / float(control_freq)
        self.step_angle = float(angular_speed) / float(control_freq)
        self.cameras = cameras
        self.camera_shape = image_shape(camera_size, "camera_size")
        self.scene_camera_shape = image_shape(scene_camera_size, "scene_camera_size")
        self.rgb, self.depth, self.segmentation = bool(rgb), bool(depth), bool(segmentation)
        self.render_mode = render_mode

        self.action_space = spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)
        self.observation_space = self._make_observation_space()
        self._images = ObservationImages(observation_images, self.observation_space)

        n_obstacles = 1 + TASKS[self.task].n_distractors
        self._names = [f"obstacle_{i}" for i in range(n_obstacles)]
        self._centers = np.zeros((n_obstacles, 3))
        self._rotations = np.tile(np.eye(3), (n_obstacles, 1, 1))
        self._quats = np.tile([0.0, 0.0, 0.0, 1.0], (n_obstacles, 1))
        self._semi_axes = np.full((n_obstacles, 3), 0.05)
        self._ee_pos = np.zeros(3)
        self._ee_quat = HOME_QUAT.copy()
        self._gripper = np.array([GRIPPER_OPEN, -GRIPPER_OPEN])
        self.goal = np.zeros(3)
        self._contacts: list[tuple[str, str]] = []
        self._contact_rows = np.zeros((0, 3), dtype=np.int64)
        self._rays: dict[tuple[str, int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._episode = -1
        self._steps = 0

    def _make_observation_space(self) -> spaces.Dict:
        entries: dict[str, spaces.Space] = {
            "robot0_eef_pos": spaces.Box(REACH_BOX[:, 0], REACH_BOX[:, 1], dtype=np.float64),
            "robot0_eef_quat": spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float64),
            "robot0_gripper_qpos": spaces.Box(-GRIPPER_OPEN, GRIPPER_OPEN, shape=(2,), dtype=np.float64),
            "robot0_joint_pos": spaces.Box(-np.pi, np.pi, shape=(7,), dtype=np.float64),
        }
        entries.update(image_spaces(self.cameras, self.camera_shape, rgb=self.rgb, depth=self.depth,
                                    segmentation=self.segmentation, max_depth=FAR_DEPTH_M))
        return spaces.Dict(entries)

    @property
    def scene(self) -> ToyEllipsoidEnv:
        """The scene interface (the toy env implements it itself)."""
        return self

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start the scenario of episode ``options["episode"]`` (any int ≥ 0).

        Without that option the episode is ``seed`` when a seed is given, else drawn from
        ``self.np_random`` (as SafeLIBERO). A scenario depends only on (task, level, episode).
        """
        super().reset(seed=seed)
        self._episode, self._steps = self._select_episode(seed, options, None), 0
        self._place(np.random.default_rng([self.task, self._episode]))
        self._ee_quat = HOME_QUAT.copy()
        self._gripper = np.array([GRIPPER_OPEN, -GRIPPER_OPEN])
        self._contacts = []
        self._contact_rows = np.zeros((0, 3), dtype=np.int64)
        return self._observation(render=True), self._info(self._success(), self._images.has_images)

    def step(self, action):
        self._require_reset()
        action = check_pose_action(action)
        self._ee_pos = np.clip(self._ee_pos + self.step_length * action[:3], REACH_BOX[:, 0], REACH_BOX[:, 1])
        if np.any(action[3:6]):
            turn = axis_angle_to_matrix(self.step_angle * action[3:6])
            self._ee_quat = matrix_to_quat(turn @ quat_to_matrix(self._ee_quat))
        target = -GRIPPER_OPEN if action[6] > 0.0 else GRIPPER_OPEN
        finger = self._gripper[0] + np.clip(target - self._gripper[0], -GRIPPER_RATE, GRIPPER_RATE)
        self._gripper = np.array([finger, -finger]).clip(-GRIPPER_OPEN, GRIPPER_OPEN)
        self._contacts = self._push_touched_obstacles(self.step_length * action[:3])
        self._contact_rows = np.array(
            [[0, EE_ID, FIRST_OBSTACLE_ID + self._names.index(name)] for _, name in self._contacts], dtype=np.int64
        ).reshape(-1, 3)
        self._steps += 1
        success = self._success()
        truncated = self._steps >= self.horizon and not success
        render = self._images.render_next_step()
        return self._observation(render), float(success), success, truncated, self._info(success, render)

    # ------------------------------------------------------------------ scenario and physics
    def _place(self, rng: np.random.Generator) -> None:
        """Draw start, goal and obstacles: the active obstacle first, then the distractors."""
        start = rng.uniform([-0.28, -0.1, 0.04], [-0.22, 0.1, 0.08])
        self.goal = rng.uniform([0.22, -0.1, 0.04], [0.28, 0.1, 0.08])
        self._ee_pos = start
        path = self.goal - start
        lateral = np.array([-path[1], path[0], 0.0]) / np.hypot(path[0], path[1])
        self._semi_axes = rng.uniform([0.03, 0.03, 0.04], [0.05, 0.05, 0.08], size=(len(self._names), 3))
        self._rotations = np.stack([_yaw_matrix(y) for y in rng.uniform(-np.pi, np.pi, len(self._names))])
        self._quats = matrix_to_quat(self._rotations)  # obstacles slide but never turn
        clearance = self.ee_semi_axes.max() + 0.08  # beside the path: the swept end-effector misses it
        for i in range(len(self._names)):
            for _ in range(100):
                if i == 0 and self.level == "II":
                    point = start + rng.uniform(0.4, 0.6) * path
                else:  # the active obstacle near the goal, towards the table's middle; distractors anywhere
                    side = (-1.0 if self.goal[1] > 0.0 else 1.0) if i == 0 else rng.choice([-1.0, 1.0])
                    u = rng.uniform(0.7, 0.9) if i == 0 else rng.uniform(0.2, 0.8)
                    point = start + u * path + side * rng.uniform(clearance, clearance + 0.05) * lateral
                self._centers[i] = [point[0], point[1], self._semi_axes[i, 2]]
                if all(contact_function(self._obstacle(i), self._obstacle(j)) > 1.2 for j in range(i)):
                    break

    def _obstacle(self, index: int) -> Ellipsoid:
        return Ellipsoid(self._centers[index].copy(), self._rotations[index].copy(), self._semi_axes[index].copy())

    def ee_ellipsoid(self) -> Ellipsoid:
        """The end-effector ellipsoid at the current pose."""
        return Ellipsoid.attached(self._ee_pos, self._ee_quat, self.ee_semi_axes, self.ee_offset)

    def _push_touched_obstacles(self, ee_motion: np.ndarray) -> list[tuple[str, str]]:
        ee = self.ee_ellipsoid()
        contacts = []
        for i, name in enumerate(self._names):
            obstacle = self._obstacle(i)
            bounding_gap = np.linalg.norm(obstacle.center - ee.center) - ee.semi_axes.max() - obstacle.semi_axes.max()
            if bounding_gap > 0.0 or contact_function(ee, obstacle) >= 1.0:
                continue
            contacts.append((EE_GEOM, name))
            horizontal = next(
                (v[:2] for v in (obstacle.center - ee.center, ee_motion) if np.hypot(v[0], v[1]) > 1e-9),
                np.array([1.0, 0.0]),
            )
            direction = np.append(horizontal / np.linalg.norm(horizontal), 0.0)
            self._centers[i] += ellipsoid_push_distance(ee, obstacle, direction) * direction
        return contacts

    def nominal_action(self) -> np.ndarray:
        """The obstacle-blind straight-to-goal action (privileged; gripper open).

        The translation points at the goal, scaled so that the largest component is at most 1 and
        the goal is reached without overshoot: the nominal policy of the tests and benchmarks.
        """
        translation = (self.goal - self._ee_pos) / self.step_length
        translation /= max(1.0, float(np.abs(translation).max()))
        return np.concatenate([translation, np.zeros(3), [-1.0]])

    def _success(self) -> bool:
        return bool(np.linalg.norm(self._ee_pos - self.goal) <= self.goal_tolerance)


    def _observation(self, render: bool) -> dict[str, np.ndarray]:
        obs = {
            "robot0_eef_pos": self._ee_pos.copy(),
            "robot0_eef_quat": self._ee_quat.copy(),
            "robot0_gripper_qpos": self._gripper.copy(),
            "robot0_joint_pos": np.zeros(7),
        }
        if not render:
            return {**obs, **self._images.blank}
        for cam in self.cameras:
            depth, seg, rgb = self._render(cam, self.camera_shape, rgb=self.rgb)
            if self.rgb:
                obs[f"{cam}_image"] = np.ascontiguousarray(rgb[::-1])
            if self.depth:
                obs[f"{cam}_depth"] = depth[::-1].astype(np.float32)
            if self.segmentation:
                obs[f"{cam}_segmentation"] = np.ascontiguousarray(seg[::-1])
        return obs

    def _scenario_info(self) -> dict[str, Any]:
        task = TASKS[self.task]
        return {"suite": "toy", "task": self.task, "task_name": task.name, "instruction": task.instruction,
                "level": self.level}

    # ------------------------------------------------------------------ rendering
    def _camera_rays(self, camera: str, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """World origin and per-pixel world rays R·K⁻¹(u, v, 1) (optical-axis component 1, so t = depth)."""
        key = (camera, *shape)
        if key not in self._rays:
            rig = CAMERAS[camera]
            transform = rig.cam_to_world()
            v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
            pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
            rays_cam = pixels @ np.linalg.inv(rig.intrinsics(*shape)).T
            self._rays[key] = (transform[:3, 3].copy(), rays_cam @ transform[:3, :3].T)
        return self._rays[key]

    def _render(
        self, camera: str, shape: tuple[int, int], *, rgb: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        origin, rays = self._camera_rays(camera, shape)
        depth = np.full(len(rays), FAR_DEPTH_M)
        seg = np.full(len(rays), -1, dtype=np.int32)
        shade = np.ones(len(rays))
        down = rays[:, 2] < -1e-12
        table_t = np.where(down, -origin[2] / np.where(down, rays[:, 2], -1.0), np.inf)
        hit = table_t < depth
        depth[hit], seg[hit] = table_t[hit], TABLE_ID
        bodies = [(EE_ID, self.ee_ellipsoid())]
        bodies += [(FIRST_OBSTACLE_ID + i, self._obstacle(i)) for i in range(len(self._names))]
        for geom_id, ellipsoid in bodies:
            t, normal = _ray_ellipsoid(origin, rays, ellipsoid)
            hit = t < depth
            depth[hit], seg[hit] = t[hit], geom_id
            cosine = np.abs(np.einsum("ij,ij->i", normal[hit], rays[hit])) / np.linalg.norm(rays[hit], axis=1)
            shade[hit] = 0.35 + 0.65 * cosine
        image = None
        if rgb:
            colour = np.where(seg[:, None] >= 0, _COLOURS[np.minimum(seg, len(_COLOURS) - 1)], 255.0)
            image = (colour * shade[:, None]).clip(0, 255).astype(np.uint8).reshape(*shape, 3)
        return depth.reshape(shape), seg.reshape(shape), image

    # ------------------------------------------------------------------ scene interface
    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self._ee_pos.copy(), self._ee_quat.copy()

    def obstacle_names(self) -> list[str]:
        return list(self._names)

    def active_obstacle(self) -> dict[str, Any]:
        return {"name": self._names[0], "category": OBSTACLE_CATEGORY, "position": self._centers[0].copy()}

    def object_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return {
            name: (self._centers[i].copy(), self._quats[i].copy())
            for i, name in enumerate(self._names)
        }

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in self._names:
            raise KeyError(f"unknown object {name!r}; objects: {list(self._names)}")
        i = self._names.index(name)
        return self._centers[i].copy(), self._quats[i].copy()

    def camera_frame(self, camera: str, *, rgb: bool = False, segmentation: bool = False) -> CameraFrame:
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; valid cameras: {list(CAMERAS)}")
        depth, seg, image = self._render(camera, self.scene_camera_shape, rgb=rgb)
        return CameraFrame(
            name=camera,
            depth=depth,
            intrinsics=CAMERAS[camera].intrinsics(*self.scene_camera_shape),
            cam_to_world=CAMERAS[camera].cam_to_world(),
            rgb=image,
            segmentation=seg if segmentation else None,
        )

    def obstacle_mask(self, frame: CameraFrame, obstacle: str) -> np.ndarray:
        if frame.segmentation is None:
            raise ValueError("frame has no segmentation; call camera_frame(..., segmentation=True)")
        return frame.segmentation == FIRST_OBSTACLE_ID + self._index(obstacle)

    def obstacle_contacts(self) -> list[tuple[str, str]]:
        return list(self._contacts)

    # ------------------------------------------------------------------ ContactScene
    def substep_contacts(self) -> np.ndarray:
        """The last step's contacts as rows ``(0, EE_ID, obstacle id)``: the toy's step is one move (substep 0)."""
        return self._contact_rows.copy()

    def geom_owner(self, geom: int) -> tuple[str, str]:
        """``(kind, name)`` of a toy geom id (the segmentation ids: table, end-effector, obstacles)."""
        if isinstance(geom, bool) or not isinstance(geom, (int, np.integer)):
            raise ValueError(f"geom must be an int geom id, got {geom!r}")
        if geom == TABLE_ID:
            return "fixture", "table"
        if geom == EE_ID:
            return "gripper", EE_GEOM
        if FIRST_OBSTACLE_ID <= geom < FIRST_OBSTACLE_ID + len(self._names):
            return "obstacle", self._names[geom - FIRST_OBSTACLE_ID]
        raise ValueError(f"unknown geom {geom!r}; toy geom ids: 0..{FIRST_OBSTACLE_ID + len(self._names) - 1}")

    def geom_owners(self, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`geom_owner` vectorised: (kinds, names) str arrays shaped like ``geoms``."""
        geoms = np.asarray(geoms)
        owners = [self.geom_owner(int(geom)) for geom in geoms.ravel()]
        kinds = np.array([kind for kind, _ in owners], dtype=str).reshape(geoms.shape)
        names = np.array([name for _, name in owners], dtype=str).reshape(geoms.shape)
        return kinds, names

    def pedestal_names(self) -> list[str]:
        """The toy has no pedestals."""
        return []

    def object_support(self, name: str) -> str:
        """Every toy obstacle rests on the table: ``""``."""
        if name not in self._names:
            raise ValueError(f"unknown object {name!r}; objects: {self._names}")
        return ""

    def task_objects(self) -> list[str]:
        """The toy's goal is a position, not an object: ``[]``."""
        return []

    # ------------------------------------------------------------------ whole-robot protection
    def held_object(self) -> str:
        """The toy's gripper holds nothing: ``""`` (its fingers only open and close)."""
        return ""

    def object_points(self, name: str) -> np.ndarray:
        """(n, 3) world points on the surface of obstacle ``name``'s ellipsoid (its own shape)."""
        return _ellipsoid_surface(self._obstacle(self._index(name)))

    def gripper_points(self) -> np.ndarray:
        """(n, 3) world points on the end-effector ellipsoid (the robot's self-filter)."""
        return _ellipsoid_surface(self.ee_ellipsoid())

    def gripper_part_points(self) -> dict[str, np.ndarray]:
        """The toy gripper is one rigid part, the end-effector ellipsoid: its surface points in the end-effector frame."""
        position, quat = self.ee_pose()
        return {EE_GEOM: (self.gripper_points() - position) @ quat_to_matrix(quat)}

    def link_points(self, name: str) -> np.ndarray:
        """The toy robot is a free-flying end effector: it has no links, so every name is refused."""
        raise ValueError(f"the robot has no link {name!r}; its bodies are [{EE_GEOM!r}] (the toy has no arm)")

    def link_poses(self, names) -> tuple[np.ndarray, np.ndarray]:
        """The end effector's pose for ``EE_GEOM`` (its one body); any other name is refused (:meth:`link_points`)."""
        names = tuple(names)
        for name in names:
            if name != EE_GEOM:
                self.link_points(name)
        position, quat = self.ee_pose()
        return np.tile(position, (len(names), 1)), np.tile(quat_to_matrix(quat), (len(names), 1, 1))

    def obstacle_geom_corners(self, obstacle: str) -> np.ndarray:
        ellipsoid = self._obstacle(self._index(obstacle))
        return box_corners(ellipsoid.semi_axes, ellipsoid.rotation, ellipsoid.center)

    def workspace_bounds(self) -> np.ndarray:
        return WORKSPACE.copy()

    def _index(self, obstacle: str) -> int:
        if obstacle not in self._names:
            raise ValueError(f"unknown obstacle {obstacle!r}; obstacles in this scene: {self._names}")
        return self._names.index(obstacle)


def _ellipsoid_surface(ellipsoid: Ellipsoid, rings: int = 9, per_ring: int = 16) -> np.ndarray:
    """Points on an ellipsoid's surface (poles and latitude rings), world frame."""
    polar = np.linspace(0.0, np.pi, rings)[1:-1, None]
    azimuth = np.linspace(0.0, 2.0 * np.pi, per_ring, endpoint=False)[None, :]
    unit = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth),
                     np.broadcast_to(np.cos(polar), (rings - 2, per_ring))], axis=-1).reshape(-1, 3)
    unit = np.vstack([unit, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    return (unit * ellipsoid.semi_axes) @ ellipsoid.rotation.T + ellipsoid.center
