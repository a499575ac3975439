"""SafeLIBERO scenarios as Gymnasium environments on LIBERO / robosuite 1.4 / MuJoCo.

``gymnasium.make("aegis_gym/SafeLIBERO-v0", suite="spatial", task=2, level="II")`` builds one of the
32 scenarios (4 suites × 4 tasks × 2 safety levels) of the SafeLIBERO data pack (see
:mod:`aegis_gym.envs.datapack` for where the pack is found).

Episode protocol (SafeLIBERO release): ``reset`` loads init-state row ``episode`` of the scenario's
file exactly, then runs ``wait_steps`` (20) simulator steps with ``[0, 0, 0, 0, 0, 0, -1]``; the
policy then acts until the BDDL goal holds (``terminated``) or the suite horizon (300 policy steps;
550 for ``long``) is reached (``truncated``). Collisions never end an episode.

Stepping: by default (``fast=True``) each control step runs robosuite 1.4's OSC_POSE control law on
MuJoCo directly (:mod:`aegis_gym.envs.stepping`): the same torques, physics and trajectory as
robosuite's own loop, bit for bit, without its redundant forward passes. ``fast=False`` steps
through robosuite's ``env.step`` (the reference).

Observations are sampled as robosuite's observables sample them (:class:`~aegis_gym.envs.stepping.
SamplingClock`): once per control step, at the substep where each observable's 1/20 s timer
restarts (after reset, two substeps before the end of the step for the robot state and one before
the end for the cameras), so a policy sees exactly what it would see through robosuite.

Image orientation: observation images (``<camera>_image``, ``_depth``, ``_segmentation``) are
exactly robosuite's (OpenGL convention, upside down), so every published VLA preprocessing
(openpi, OpenVLA-OFT: rotate 180°) applies verbatim. The scene interface
(``env.unwrapped.scene.camera_frame``) returns *upright* images with matching intrinsics.
"""

from __future__ import annotations

import atexit
import copy
import functools
import os
import weakref
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
from gymnasium import spaces

from aegis_gym.checks import count
from aegis_gym.envs import datapack, reset_cache, stepping
from aegis_gym.envs.actions import check_pose_action
from aegis_gym.envs.base import (ObservationImages, SceneEnv, box_corners, check_cameras, check_render_mode,
                                 image_shape, image_spaces)
from aegis_gym.envs.contacts import IMMOBILE, OTHER, WATCHED, SubstepContactLog
from aegis_gym.envs.robot import ArmKinematics, LinkKinematics, body_points, held_object, rigid_subtree_points
from aegis_gym.envs.scene import CameraFrame
from aegis_gym.envs.stepping import OscPoseStepper, SamplingClock

CAMERAS = ("agentview", "robot0_eye_in_hand", "backview")
WAIT_ACTION = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
FIXTURE_SEED = 0
PLACEMENT_RETRIES = 100
_MJ_OBJ_GEOM = 5  # mujoco.mjtObj.mjOBJ_GEOM
_XYZW = np.array([1, 2, 3, 0])  # MuJoCo's (w, x, y, z) quaternion entries in the scene interface's (x, y, z, w) order
SUPPORT_NORMAL_Z = np.cos(np.deg2rad(45.0))  # a resting contact's normal is within 45° of vertical
_INTEGRATION_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
_STEPPING_CODE_DIGEST = reset_cache.code_digest(Path(__file__), Path(stepping.__file__))


def _seeded_with_retries(fn, *args, **kwargs):
    """Call ``fn`` (LIBERO's build or reset) with numpy's global RNG seeded, retrying failed placements.

    LIBERO samples fixture poses (``model.body_pos``: not part of the init state) from numpy's global
    RNG and raises ``RandomizationError`` when a placement fails. A fixed seed, restored afterwards,
    makes every build and reset place the fixtures alike, so resets are reproducible across runs.
    """
    from robosuite.utils.errors import RandomizationError

    outer_rng = np.random.get_state()
    np.random.seed(FIXTURE_SEED)
    try:
        for _ in range(PLACEMENT_RETRIES - 1):
            try:
                return fn(*args, **kwargs)
            except RandomizationError:
                continue
        return fn(*args, **kwargs)
    finally:
        np.random.set_state(outer_rng)


class SafeLiberoEnv(SceneEnv):
    """One SafeLIBERO scenario.

    Args:
        suite: ``"spatial"``, ``"object"``, ``"goal"`` or ``"long"``.
        task: 0–3 in ``benchmark.yaml`` order (goal task 3 at level II is the cream-cheese task).
        level: ``"I"`` (obstacle near the target) or ``"II"`` (obstacle on the motion path).
        cameras: cameras rendered into the observation, any of ``agentview``,
            ``robot0_eye_in_hand``, ``backview``; ``()`` renders nothing per step (fastest).
        camera_size: observation image size, int or (height, width).
        rgb, depth, segmentation: which images each observation camera gives (depth in metres,
            float32; segmentation = MuJoCo geom id per pixel, -1 background, int32).
        shadows, reflections: rendering quality; off roughly halves render time.
        scene_camera_size: size of the on-demand frames of ``scene.camera_frame`` (perception).
        offscreen: build MuJoCo's offscreen renderer (needed by cameras, ``render()`` and
            ``scene.camera_frame``). ``None`` = always (default); ``False`` only for state-only use.
        horizon: policy steps before ``truncated``; ``None`` = the suite's (300, long 550).
        wait_steps: dummy steps after loading the init state; ``None`` = the pack's (20).
        data_root: the SafeLIBERO data pack; ``None`` = ``$AEGIS_SAFELIBERO_ROOT`` or the default dir.
        render_mode: ``None`` or ``"rgb_array"`` (upright agent view, ``scene_camera_size``).
        fast: step robosuite's control law on MuJoCo directly (default; identical results) instead
            of through robosuite's ``env.step`` (``False``: the reference, about 4× slower).
        post_wait_cache: (fast path) where the states after each episode's wait steps are kept, so
            that a later reset of the same episode restores one instead of running the wait
            (:mod:`aegis_gym.envs.reset_cache`): ``True`` = on disk in the default cache directory
            (``$AEGIS_GYM_CACHE_DIR``, else ``$XDG_CACHE_HOME/aegis_gym/post_wait``), shared by every
            env, worker and run; a directory; ``"memory"`` = this env only; ``False`` = always wait.
        observation_images: ``"every_step"`` (default) or ``"on_request"``: render the cameras only for
            the step after :meth:`request_images` (other steps: zero images; see :mod:`aegis_gym.envs.base`).

    Example:
        >>> import gymnasium as gym, aegis_gym  # doctest: +SKIP
        >>> env = gym.make("aegis_gym/SafeLIBERO-v0", suite="spatial", task=2, level="II")  # doctest: +SKIP
        >>> obs, info = env.reset(options={"episode": 7})  # doctest: +SKIP
        >>> info["obstacle"]["name"]  # doctest: +SKIP
    """

    def __init__(
        self,
        suite: str = "spatial",
        task: int = 0,
        level: str = "II",
        cameras: tuple[str, ...] | list[str] = ("agentview", "robot0_eye_in_hand"),
        camera_size: int | tuple[int, int] = 128,
        rgb: bool = True,
        depth: bool = False,
        segmentation: bool = False,
        shadows: bool = False,
        reflections: bool = False,
        scene_camera_size: int | tuple[int, int] = 256,
        offscreen: bool | None = None,
        horizon: int | None = None,
        wait_steps: int | None = None,
        data_root: str | os.PathLike | None = None,
        render_mode: str | None = None,
        fast: bool = True,
        post_wait_cache: bool | str | os.PathLike = True,
        observation_images: str = "every_step",
    ) -> None:
        datapack.validate_scenario_args(suite, task, level)
        cameras = check_cameras(cameras, CAMERAS)
        check_render_mode(render_mode)
        if horizon is not None:
            count("horizon", horizon)
        if wait_steps is not None:
            count("wait_steps", wait_steps, minimum=0)
        if offscreen is False and (cameras or render_mode):
            raise ValueError("offscreen=False cannot render cameras or render_mode; drop them or use offscreen=None")

        self.scenario = datapack.get_scenario(suite, int(task), level, data_root)
        self.benchmark = datapack.load_benchmark(data_root)
        self._data_root = datapack.resolve_data_root(data_root)
        self.init_states = datapack.read_init_states(self.scenario.init_path)
        self.cameras = cameras
        self.camera_shape = image_shape(camera_size, "camera_size")
        self.scene_camera_shape = image_shape(scene_camera_size, "scene_camera_size")
        self.rgb, self.depth, self.segmentation = bool(rgb), bool(depth), bool(segmentation)
        self.shadows, self.reflections = bool(shadows), bool(reflections)
        self.offscreen = True if offscreen is None else bool(offscreen)
        self.horizon = int(horizon) if horizon is not None else self.scenario.horizon
        self.wait_steps = int(wait_steps) if wait_steps is not None else int(self.benchmark["episode"]["wait_steps"])
        self.render_mode = render_mode
        self.fast = bool(fast)
        self._post_wait = reset_cache.make_cache(post_wait_cache) if self.fast else None

        self.action_space = spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)
        self.observation_space = self._make_observation_space()
        self._images = ObservationImages(observation_images, self.observation_space)

        self._sim_env = None
        self._scene: SafeLiberoScene | None = None
        self._stepper: OscPoseStepper | None = None
        self._sampler: _ObservationSampler | None = None
        self._on_substep = _ignore
        self._fresh_controller = None
        self._model_digest = ""
        self._episode = -1
        self._steps = 0
        self._instruction = ""

    # ------------------------------------------------------------------ spaces and building
    def _make_observation_space(self) -> spaces.Dict:
        unbounded = dict(low=-np.inf, high=np.inf, dtype=np.float64)
        entries: dict[str, spaces.Space] = {
            "robot0_eef_pos": spaces.Box(shape=(3,), **unbounded),
            "robot0_eef_quat": spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float64),
            "robot0_gripper_qpos": spaces.Box(shape=(2,), **unbounded),
            "robot0_joint_pos": spaces.Box(shape=(7,), **unbounded),
        }
        entries.update(image_spaces(self.cameras, self.camera_shape, rgb=self.rgb, depth=self.depth,
                                    segmentation=self.segmentation, max_depth=np.inf))
        return spaces.Dict(entries)

    def _build(self) -> None:
        """Create the simulator once (about 5 s); later resets reuse it."""
        import robosuite

        from aegis_gym.envs import libero_compat

        libero_compat.register_obstacle_objects(self._data_root / "assets" / "obstacle_objects")
        backview = self.benchmark["backview_camera"][self.scenario.scene_xml]
        problem_cls = libero_compat.problem_class_with_camera(
            self.scenario.bddl_path, "backview", backview["pos"], backview["quat"]
        )
        self._sim_env = _seeded_with_retries(
            problem_cls,
            bddl_file_name=str(self.scenario.bddl_path),
            robots=["Panda"],
            initialization_noise=None,  # as LIBERO: the OSC nullspace target stays deterministic
            controller_configs=robosuite.load_controller_config(default_controller="OSC_POSE"),
            use_camera_obs=False,  # observation images are rendered here, when they are sampled
            has_renderer=False,
            has_offscreen_renderer=self.offscreen,
            render_camera=None,
            control_freq=int(self.benchmark["episode"]["control_freq_hz"]),
            horizon=10**9,
            ignore_done=True,
            hard_reset=False,
        )
        model = self._sim_env.sim.model
        if not self.shadows:
            model.light_castshadow[:] = 0
        if not self.reflections:
            model.mat_reflectance[:] = 0.0
        self._instruction = libero_compat.instruction(self.scenario.bddl_path)
        self._scene = SafeLiberoScene(self)
        self._sampler = _ObservationSampler(self)
        self._stepper = OscPoseStepper(self._sim_env) if self.fast else None
        self._call_back_from_robosuite_loop()
        _OPEN_ENVS.add(self)
        _close_open_envs_at_exit()
        expected = 1 + model.nq + model.nv
        if self.init_states.shape[1] != expected:
            raise datapack.DataPackError(
                f"{self.scenario.init_path.name}: rows have {self.init_states.shape[1]} values but the model's "
                f"flattened state has {expected}; the obstacle assets of the pack do not match its init files"
            )

    def _call_back_from_robosuite_loop(self) -> None:
        """Run :attr:`_on_substep` after every physics substep of robosuite's own loop (``fast=False``).

        robosuite's ``step`` calls ``_update_observables()`` right after every ``sim.step()``; this
        instance's method is wrapped so the env sees each substep as the fast path does (forced
        updates, made outside the loop, are not substeps).
        """
        update_observables = self._sim_env._update_observables

        def _update_observables(force: bool = False) -> None:
            update_observables(force)
            if not force:
                self._on_substep()

        self._sim_env._update_observables = _update_observables

    def _control_step(self, action: np.ndarray, contact_log: SubstepContactLog | None = None,
                      at_substep: dict[int, Any] | None = None) -> None:
        """One control step: the contacts of every substep into ``contact_log``, ``at_substep[i]()``
        after substep ``i`` (the observation's samples)."""
        if self._stepper is not None:
            self._stepper.step(action, contact_log, at_substep)
            self._sim_env._post_process()  # robosuite's _post_action: LIBERO's object-state tracking
            return
        data, substep = self._sim_env.sim.data._data, iter(range(self._sampler.substeps))

        def after_substep() -> None:
            index = next(substep)
            if contact_log is not None and data.ncon:
                contact_log.record(index, data.contact.geom)
            if at_substep and index in at_substep:
                at_substep[index]()

        self._on_substep = after_substep
        try:
            self._sim_env.step(action)
        finally:
            self._on_substep = _ignore

    @property
    def scene(self) -> SafeLiberoScene:
        """The scene interface (builds the simulator on first access)."""
        if self._sim_env is None:
            self._build()
        return self._scene

    @property
    def sim(self):
        """robosuite's ``MjSim`` (for advanced use; the safety layer uses :attr:`scene`)."""
        return self.scene.sim

    @property
    def flat_state_size(self) -> int:
        model = self.scene.sim.model
        return 1 + model.nq + model.nv

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Load an init state and run the wait steps.

        The episode index is ``options["episode"]`` (0–49) if given; otherwise ``seed % 50`` when a
        seed is given, else drawn from ``self.np_random``.
        """
        super().reset(seed=seed)
        episode = self._select_episode(seed, options, self.init_states.shape[0])
        scene = self.scene
        sim_env = self._sim_env
        sampler = self._sampler
        self._reset_simulator()
        sampler.robosuite_reset()
        sim = sim_env.sim
        sim.set_state_from_flattened(self.init_states[episode])
        sim.forward()
        sim_env._check_success()
        sim_env._post_process()
        key = self._post_wait_key(episode)
        cached = self._post_wait.get(key) if key else None
        if cached is None:
            self._run_wait_steps()
        else:
            self._restore_post_wait(cached)
        mujoco.mj_forward(sim.model._model, sim.data._data)  # the scene and the observation read a consistent state
        if key and cached is None:
            self._post_wait.put(key, self._capture_post_wait())
        scene.make_render_context_current()
        if not self.fast:  # robosuite's observables take the same two forced samples (same timers)
            sim_env._update_observables(force=True)
            sim_env._get_observations(force_update=True)
        sampler.after_wait(images=self._images.has_images)
        self._episode = episode
        self._steps = 0
        scene.mark_episode_start()
        return sampler.observation(), self._info(bool(sim_env._check_success()), self._images.has_images)

    def _reset_simulator(self) -> None:
        """robosuite's ``reset``, then a clean slate for everything the flattened state does not hold.

        The fast path runs robosuite's reset once. Afterwards it reproduces its effect directly:
        ``mj_resetData``, a copy of the controller robosuite builds at reset (its goal, nullspace
        target and the readings it takes then), the env's step counters. robosuite's own reset spends
        about 0.4 s in ``mj_forward`` calls on the objects' overlapping default poses; what it places
        (fixture poses, seeded) is the same at every reset, and the init row overwrites the rest.
        """
        sim_env = self._sim_env
        if self._fresh_controller is None:
            _seeded_with_retries(sim_env.reset)
            if self.fast:
                self._fresh_controller = _clone_controller(sim_env.robots[0].controller)
                self._model_digest = reset_cache.model_digest(sim_env.sim.model._model)
        else:
            mujoco.mj_resetData(sim_env.sim.model._model, sim_env.sim.data._data)
            sim_env.robots[0].controller = _clone_controller(self._fresh_controller)
            sim_env.timestep, sim_env.cur_time, sim_env.done = 0, 0, False
        data = sim_env.sim.data
        # Solver warm start and leftover controls are not part of the flattened state; clearing them
        # makes two resets to the same episode bit-identical.
        for buffer in (data.qacc_warmstart, data.ctrl, data.qfrc_applied, data.xfrc_applied, data.act):
            buffer[...] = 0.0
        # robosuite never resets the gripper's rate-limited command; a fresh env starts it at zero.
        gripper = sim_env.robots[0].gripper
        gripper.current_action = np.zeros_like(gripper.current_action)

    def _run_wait_steps(self) -> None:
        for _ in range(self.wait_steps):
            self._control_step(WAIT_ACTION)
        self._sampler.advance(self.wait_steps)

    def _post_wait_key(self, episode: int) -> str:
        """The post-wait cache key of ``episode`` (``""``: no cache for this env, or no wait)."""
        if self._post_wait is None or self.wait_steps == 0:
            return ""
        scenario = self.scenario
        return reset_cache.post_wait_key(
            scenario=(scenario.suite, scenario.task, scenario.level), episode=episode,
            init_row=self.init_states[episode], wait_steps=self.wait_steps, model=self._model_digest,
            code=_STEPPING_CODE_DIGEST,
        )

    def _capture_post_wait(self) -> reset_cache.PostWaitState:
        sim_env = self._sim_env
        model, data = sim_env.sim.model._model, sim_env.sim.data._data
        state = np.empty(mujoco.mj_stateSize(model, _INTEGRATION_STATE))
        mujoco.mj_getState(model, data, state, _INTEGRATION_STATE)
        controller = sim_env.robots[0].controller
        return reset_cache.PostWaitState(state, np.array(controller.goal_pos), np.array(controller.goal_ori),
                                         np.array(sim_env.robots[0].gripper.current_action))

    def _restore_post_wait(self, entry: reset_cache.PostWaitState) -> None:
        """Leave the env as running the wait steps would (the caller runs ``mj_forward``)."""
        sim_env = self._sim_env
        mujoco.mj_setState(sim_env.sim.model._model, sim_env.sim.data._data, entry.integration_state,
                           _INTEGRATION_STATE)
        controller = sim_env.robots[0].controller
        controller.goal_pos, controller.goal_ori = entry.goal_pos.copy(), entry.goal_ori.copy()
        controller.new_update = True
        sim_env.robots[0].gripper.current_action = entry.gripper_action.copy()
        for _ in range(self.wait_steps):
            sim_env.timestep += 1
            sim_env.cur_time += sim_env.control_timestep
        self._sampler.advance(self.wait_steps)
        sim_env._post_process()

    def step(self, action):
        action = self._check_action(action)
        scene = self._scene
        scene.begin_control_step()
        render = self._images.render_next_step()
        self._control_step(action, scene.contact_log, self._sampler.plan_step(images=render))
        self._steps += 1
        success = bool(self._sim_env._check_success())
        truncated = self._steps >= self.horizon and not success
        obs = self._sampler.observation() if render else {**self._sampler.observation(), **self._images.blank}
        return obs, float(success), success, truncated, self._info(success, render)

    def close(self) -> None:
        """Free the simulator and its GL context (also done at interpreter exit for envs left open)."""
        _OPEN_ENVS.discard(self)
        if self._sim_env is not None:
            self._sim_env.close()
            self._sim_env = None
            self._scene = self._stepper = self._sampler = None

    # ------------------------------------------------------------------ helpers
    def _check_action(self, action) -> np.ndarray:
        self._require_reset()
        return check_pose_action(action)

    def _scenario_info(self) -> dict[str, Any]:
        scenario = self.scenario
        return {"suite": scenario.suite, "task": scenario.task, "task_name": scenario.task_name,
                "instruction": self._instruction, "level": scenario.level}


def _ignore() -> None:
    """The substep callback outside a control step."""


_OPEN_ENVS: weakref.WeakSet[SafeLiberoEnv] = weakref.WeakSet()


@functools.lru_cache(maxsize=None)
def _close_open_envs_at_exit() -> None:
    """Close the envs still open when the interpreter exits, while EGL still works.

    An env that lives until interpreter teardown (held by a traceback, a global) would otherwise
    free its EGL context after PyOpenGL is gone, printing ``EGLError`` tracebacks. Registered after
    the first simulator exists, i.e. after robosuite's own ``atexit`` that terminates the EGL
    display, so it runs before it (``atexit`` runs last-in, first-out). Works alike in spawned
    worker processes (each registers on its first build).
    """
    atexit.register(lambda: [env.close() for env in list(_OPEN_ENVS)])


def _clone_controller(controller):
    """An independent copy of a robosuite controller (its arrays copied; the simulator shared)."""
    clone = copy.copy(controller)
    for name, value in vars(controller).items():
        if isinstance(value, np.ndarray):
            setattr(clone, name, value.copy())
    return clone


class _ObservationSampler:
    """The observation of a step, sampled the way robosuite's observables would sample it.

    Two :class:`SamplingClock` s stand for robosuite's observables: the robot state's (never disabled;
    reset by robosuite's ``reset``, which also takes one forced sample) and the cameras' (disabled
    until the wait steps end, as the env has always done, so their timer restarts there). After
    the wait both take two forced samples. A step's substeps tick both (:meth:`plan_step`, in
    advance: the clocks depend on nothing else); the robot state is read, and the cameras rendered,
    after the substep where its clock samples. The sensors are
    robosuite's: ``site_xpos`` of the end-effector site, the hand body's ``xquat`` as xyzw, the
    gripper and arm joints' ``qpos``; images exactly as ``sim.render`` returns them (OpenGL, upside
    down), segmentation = the rendered object id (``-1`` background).
    """

    def __init__(self, env: SafeLiberoEnv) -> None:
        sim_env = env._sim_env
        robot = sim_env.robots[0]
        self._env = env
        self._sim = sim_env.sim
        data = self._sim.data._data
        rate = int(env.benchmark["episode"]["control_freq_hz"])
        self._state_clock = SamplingClock(sim_env.model_timestep, rate)
        self._camera_clock = SamplingClock(sim_env.model_timestep, rate)
        self.substeps = int(round(sim_env.control_timestep / sim_env.model_timestep))
        self._eef_pos = data.site_xpos[robot.eef_site_id]
        self._eef_quat = data.xquat[self._sim.model.body_name2id(robot.robot_model.eef_name)]
        self._qpos = data.qpos
        self._gripper_qpos = list(robot._ref_gripper_joint_pos_indexes)
        self._joint_pos = list(robot._ref_joint_pos_indexes)
        self._state: dict[str, np.ndarray] = {}
        self._images: dict[str, np.ndarray] = {}
        self._render_this_step = False
        self._rendered = False

    def robosuite_reset(self) -> None:
        """robosuite's ``reset`` restarted every observable and took one forced sample."""
        self._state_clock.reset()
        self._state_clock.tick(force=True)

    def advance(self, steps: int) -> None:
        """``steps`` control steps in which nothing is observed (the wait)."""
        for _ in range(steps * self.substeps):
            self._state_clock.tick()
            self._camera_clock.tick()

    def plan_step(self, images: bool) -> dict[int, Any]:
        """Tick the clocks through the coming control step: ``{substep: sample}`` for its samples.

        ``images``: render the cameras when their clock samples (else the step renders nothing).
        """
        self._render_this_step = images
        self._rendered = False
        plan: dict[int, Any] = {}
        for substep in range(self.substeps):
            state, camera = self._state_clock.tick(), self._camera_clock.tick() and images
            if state and camera:
                plan[substep] = self._sample_all
            elif state or camera:
                plan[substep] = self._sample_state if state else self._render
        return plan

    def after_wait(self, images: bool) -> None:
        """The end of reset: the camera timer restarts, and two forced samples of everything."""
        self._render_this_step = False
        self._camera_clock.reset()
        for _ in range(2):
            self._state_clock.tick(force=True)
            self._camera_clock.tick(force=True)
        self._sample_state()
        if images:
            self._render()

    def observation(self) -> dict[str, np.ndarray]:
        """The last samples. A step that wanted images but whose camera clock did not sample
        (robosuite's timer can skip a step; with 25 substeps per period it does not) renders now."""
        if self._render_this_step and not self._rendered:
            self._render()
        return {**self._state, **self._images}

    def _sample_all(self) -> None:
        self._sample_state()
        self._render()

    def _sample_state(self) -> None:
        qpos = self._qpos
        self._state = {
            "robot0_eef_pos": np.array(self._eef_pos),
            "robot0_eef_quat": self._eef_quat[_XYZW],
            "robot0_gripper_qpos": qpos[self._gripper_qpos],
            "robot0_joint_pos": qpos[self._joint_pos],
        }

    def _render(self) -> None:
        env = self._env
        self._rendered = True
        env._scene.make_render_context_current()
        h, w = env.camera_shape
        images: dict[str, np.ndarray] = {}
        for cam in env.cameras:
            if env.rgb or env.depth:
                rgb, depth = self._sim.render(camera_name=cam, width=w, height=h, depth=True)
                if env.rgb:
                    images[f"{cam}_image"] = np.ascontiguousarray(rgb, dtype=np.uint8)
                if env.depth:
                    images[f"{cam}_depth"] = env._scene.depth_to_metres(depth).astype(np.float32)
            if env.segmentation:
                seg = self._sim.render(camera_name=cam, width=w, height=h, depth=False, segmentation=True)
                images[f"{cam}_segmentation"] = np.ascontiguousarray(seg[:, :, 1], dtype=np.int32)
        self._images = images


class SafeLiberoScene:
    """:class:`aegis_gym.envs.scene.SceneInterface` on top of a built :class:`SafeLiberoEnv`."""

    def __init__(self, env: SafeLiberoEnv) -> None:
        self._env = env
        self.sim_env = env._sim_env
        self.sim = self.sim_env.sim
        self._data = self.sim.data._data
        model = self.sim.model
        raw_model = model._model
        categories = set(env.benchmark["obstacle_categories"])
        self._objects = dict(self.sim_env.objects_dict)
        self.obstacles = {
            name: obj for name, obj in self._objects.items() if getattr(obj, "category_name", None) in categories
        }
        self._root_body = {name: model.body_name2id(obj.root_body) for name, obj in self._objects.items()}
        self._root_bodies = np.array(list(self._root_body.values()), dtype=np.int64)
        body_root = np.asarray(raw_model.body_rootid)
        geom_root = body_root[np.asarray(raw_model.geom_bodyid)]
        robot = self.sim_env.robots[0]
        robot_root = body_root[model.body_name2id(robot.robot_model.root_body)]
        self.robot_geoms = np.flatnonzero(geom_root == robot_root)
        self._is_robot_geom = np.zeros(raw_model.ngeom, dtype=bool)
        self._is_robot_geom[self.robot_geoms] = True
        self._geom_obstacle = np.full(raw_model.ngeom, -1, dtype=np.int64)
        self._obstacle_list = sorted(self.obstacles)
        self.obstacle_geoms: dict[str, np.ndarray] = {}
        collides = (np.asarray(raw_model.geom_contype) | np.asarray(raw_model.geom_conaffinity)) != 0
        self.obstacle_collision_geoms: dict[str, np.ndarray] = {}
        for index, name in enumerate(self._obstacle_list):
            geoms = np.flatnonzero(geom_root == self._root_body[name])
            self.obstacle_geoms[name] = geoms
            self.obstacle_collision_geoms[name] = geoms[collides[geoms]]
            self._geom_obstacle[geoms] = index
        self._eef_site = robot.eef_site_id
        self._eef_body = model.body_name2id(robot.robot_model.eef_name)
        # views into MuJoCo's MjData, kept (each attribute read builds a new array): the per-step pose reads
        self._xpos, self._xquat = self._data.xpos, self._data.xquat
        self._ee_position, self._ee_quat = self._data.site_xpos[self._eef_site], self._xquat[self._eef_body]
        self._active: str | None = None

        pedestal_categories = set(env.benchmark["pedestals"])
        self.pedestals = sorted(
            name for name, obj in self._objects.items() if getattr(obj, "category_name", None) in pedestal_categories
        )
        self._geom_owner, self._geom_object = self._owner_table(robot_root)
        self._owner_kinds = np.array([kind for kind, _ in self._geom_owner])
        self._owner_names = np.array([name for _, name in self._geom_owner])
        codes = np.full(raw_model.ngeom, OTHER, dtype=np.int8)
        codes[np.isin(geom_root, [self._root_body[name] for name in [*self._obstacle_list, *self.pedestals]])] = WATCHED
        codes[np.asarray(raw_model.body_weldid)[np.asarray(raw_model.geom_bodyid)] == 0] = IMMOBILE
        self.contact_log = SubstepContactLog(codes)
        self._support: dict[str, str] = {}

    def _owner_table(self, robot_root: int) -> tuple[list[tuple[str, str]], np.ndarray]:
        """Per geom: ``(kind, name)`` and the index of its movable object in ``self._movable`` (-1: none)."""
        model = self.sim.model
        raw_model = model._model
        parents = np.asarray(raw_model.body_parentid)
        in_gripper = np.zeros(raw_model.nbody, dtype=bool)
        in_gripper[self._eef_body] = True
        for body in range(raw_model.nbody):  # parents precede children in MuJoCo's body order
            in_gripper[body] |= body > 0 and in_gripper[parents[body]]
        obstacles, pedestals = set(self._obstacle_list), set(self.pedestals)
        self._movable = sorted(self._root_body)
        object_of_root = {self._root_body[name]: index for index, name in enumerate(self._movable)}
        fixture_of_root = {model.body_name2id(f.root_body): name for name, f in self.sim_env.fixtures_dict.items()}
        owners: list[tuple[str, str]] = []
        geom_object = np.full(raw_model.ngeom, -1, dtype=np.int64)
        for geom, body in enumerate(np.asarray(raw_model.geom_bodyid)):
            root = int(raw_model.body_rootid[body])
            if in_gripper[body]:
                owners.append(("gripper", model.body_id2name(int(body))))
            elif root == robot_root:
                owners.append(("arm", model.body_id2name(int(body))))
            elif root in object_of_root:
                name = self._movable[object_of_root[root]]
                kind = "obstacle" if name in obstacles else "pedestal" if name in pedestals else "object"
                owners.append((kind, name))
                geom_object[geom] = object_of_root[root]
            elif root == 0:
                owners.append(("world", "world"))
            else:
                owners.append(("fixture", fixture_of_root.get(root) or model.body_id2name(root)))
        return owners, geom_object

    # ------------------------------------------------------------------ episode bookkeeping
    def begin_control_step(self) -> None:
        """Start a new control step: the substep contact log restarts."""
        self.contact_log.clear()

    def mark_episode_start(self) -> None:
        """After the wait steps: pick the active obstacle (SafeLIBERO rule: z > 0, |x|, |y| < 0.5),
        find what each object rests on, and empty the substep contact log."""
        self.begin_control_step()
        self._support = self._find_supports()
        self._active = None
        best, best_dist = None, np.inf
        for name in self._obstacle_list:
            p = self.body_position(name)
            if p[2] > 0 and abs(p[0]) < 0.5 and abs(p[1]) < 0.5:
                dist = float(np.hypot(p[0], p[1]))
                if dist < best_dist:
                    best, best_dist = name, dist
        self._active = best

    def make_render_context_current(self) -> None:
        """Bind this env's GL context: robosuite renders into whichever context is current, so with
        several envs in one process (or one closed) frames would otherwise come from the wrong one."""
        context = self.sim._render_context_offscreen
        if context is not None:
            context.gl_ctx.make_current()

    def body_position(self, name: str) -> np.ndarray:
        return np.array(self._data.xpos[self._root_body[name]], dtype=np.float64)

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``object_poses()[name]``, reading that one body."""
        if name not in self._root_body:
            raise KeyError(f"unknown object {name!r}; objects: {list(self._root_body)}")
        body = self._root_body[name]
        return self._xpos[body].copy(), self._xquat[body, _XYZW]

    # ------------------------------------------------------------------ SceneInterface
    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self._ee_position.copy(), self._ee_quat[_XYZW]

    def obstacle_names(self) -> list[str]:
        return list(self._obstacle_list)

    def active_obstacle(self) -> dict[str, Any]:
        if self._active is None:
            return {"name": "", "category": "", "position": np.full(3, np.nan)}
        return {
            "name": self._active,
            "category": self.obstacles[self._active].category_name,
            "position": self.body_position(self._active),
        }

    def object_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        data = self._data
        positions, quats = data.xpos[self._root_bodies], data.xquat[self._root_bodies][:, _XYZW]  # fresh copies
        return dict(zip(self._root_body, zip(positions, quats)))

    def depth_to_metres(self, depth_buffer: np.ndarray) -> np.ndarray:
        """MuJoCo's normalised depth buffer → metres (robosuite's ``get_real_depth_map``)."""
        model = self.sim.model
        extent = model.stat.extent
        near, far = model.vis.map.znear * extent, model.vis.map.zfar * extent
        return near / (1.0 - np.asarray(depth_buffer, dtype=np.float64) * (1.0 - near / far))

    def camera_frame(self, camera: str, *, rgb: bool = False, segmentation: bool = False) -> CameraFrame:
        from robosuite.utils import camera_utils

        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; valid cameras: {list(CAMERAS)}")
        if not self._env.offscreen:
            raise RuntimeError("this env was built with offscreen=False and cannot render camera frames")
        h, w = self._env.scene_camera_shape
        self.make_render_context_current()
        seg_img = None
        if segmentation:
            seg_raw, depth_raw = self.sim.render(width=w, height=h, camera_name=camera, depth=True, segmentation=True)
            seg_img = np.where(seg_raw[::-1, :, 0] == _MJ_OBJ_GEOM, seg_raw[::-1, :, 1], -1).astype(np.int32)
        rgb_img = None
        if rgb or not segmentation:
            rgb_raw, depth_raw = self.sim.render(width=w, height=h, camera_name=camera, depth=True)
            rgb_img = np.ascontiguousarray(rgb_raw[::-1]) if rgb else None
        depth = self.depth_to_metres(depth_raw[::-1])
        return CameraFrame(
            name=camera,
            depth=depth,
            intrinsics=self.intrinsics(camera, h, w),
            cam_to_world=camera_utils.get_camera_extrinsic_matrix(self.sim, camera),
            rgb=rgb_img,
            segmentation=seg_img,
        )

    def intrinsics(self, camera: str, height: int, width: int) -> np.ndarray:
        """Pinhole K with pixel centres at integer (column, row) indices.

        robosuite's ``get_camera_intrinsic_matrix`` puts the principal point at (W/2, H/2), which is
        right for pixel *corners*; back-projecting integer pixel indices needs ((W-1)/2, (H-1)/2).
        """
        fovy = np.deg2rad(self.sim.model.cam_fovy[self.sim.model.camera_name2id(camera)])
        focal = 0.5 * height / np.tan(fovy / 2)
        return np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])

    def obstacle_mask(self, frame: CameraFrame, obstacle: str) -> np.ndarray:
        """Mask of an obstacle's geoms in ``frame``; any movable object (a pedestal, a bowl) works too."""
        if frame.segmentation is None:
            raise ValueError("frame has no segmentation; call camera_frame(..., segmentation=True)")
        geoms = self.obstacle_geoms.get(obstacle)
        if geoms is None:
            if obstacle not in self._root_body:
                raise ValueError(f"unknown obstacle {obstacle!r}; obstacles in this scene: {self._obstacle_list}, "
                                 f"other objects: {sorted(set(self._root_body) - set(self._obstacle_list))}")
            geoms = np.flatnonzero(self._geom_object == self._movable.index(obstacle))
        return np.isin(frame.segmentation, geoms)

    def obstacle_contacts(self) -> list[tuple[str, str]]:
        data = self.sim.data
        ncon = data.ncon
        if ncon == 0:
            return []
        g1 = np.asarray(data.contact.geom1[:ncon])
        g2 = np.asarray(data.contact.geom2[:ncon])
        robot_first = self._is_robot_geom[g1] & (self._geom_obstacle[g2] >= 0)
        robot_second = self._is_robot_geom[g2] & (self._geom_obstacle[g1] >= 0)
        model = self.sim.model
        pairs = []
        for robot_geom, obstacle_geom in zip(
            np.concatenate([g1[robot_first], g2[robot_second]]), np.concatenate([g2[robot_first], g1[robot_second]])
        ):
            name = model.geom_id2name(int(robot_geom)) or f"geom{int(robot_geom)}"
            pairs.append((name, self._obstacle_list[self._geom_obstacle[obstacle_geom]]))
        return pairs

    # ------------------------------------------------------------------ ContactScene
    def substep_contacts(self) -> np.ndarray:
        return self.contact_log.rows()

    def geom_owner(self, geom: int) -> tuple[str, str]:
        """``(kind, name)`` of geom id ``geom`` (a table lookup).

        Kinds: ``gripper`` (the hand and its subtree; name = body), ``arm`` (the other robot links and
        the mount; name = body), ``object`` / ``obstacle`` / ``pedestal`` (name = the object's BDDL
        name), ``fixture`` (name = the fixture's name, ``table`` for the arena table), ``world``.
        """
        if isinstance(geom, bool) or not isinstance(geom, (int, np.integer)) or not 0 <= geom < len(self._geom_owner):
            raise ValueError(f"geom must be a geom id in 0..{len(self._geom_owner) - 1}, got {geom!r}")
        return self._geom_owner[int(geom)]

    def geom_owners(self, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`geom_owner` vectorised: (kinds, names) str arrays shaped like ``geoms`` (e.g. a
        ``substep_contacts()`` column or the whole (n, 2) pair block)."""
        geoms = np.asarray(geoms)
        if geoms.size and (geoms.dtype.kind not in "iu" or geoms.min() < 0 or geoms.max() >= len(self._geom_owner)):
            raise ValueError(f"geoms must be geom ids in 0..{len(self._geom_owner) - 1}, got {geoms!r}")
        return self._owner_kinds[geoms], self._owner_names[geoms]

    def pedestal_names(self) -> list[str]:
        return list(self.pedestals)

    def object_support(self, name: str) -> str:
        """The movable object or pedestal ``name`` rested on after the wait steps (``""``: none).

        A support touches ``name`` through a contact whose normal is within 45° of vertical, and its
        collision geometry's centre lies lower; with several, the one with the most such contacts.
        """
        if name not in self._root_body:
            raise ValueError(f"unknown object {name!r}; objects: {self._movable}")
        return self._support.get(name, "")

    def task_objects(self) -> list[str]:
        """Objects and fixtures named in the BDDL goal (a region counts as the object it belongs to)."""
        states = self.sim_env.object_states_dict
        names: list[str] = []
        for predicate in self.goal_predicates():
            for argument in predicate[1:]:
                if argument not in self._root_body and argument not in self.sim_env.fixtures_dict:
                    argument = getattr(states.get(argument), "parent_name", None)
                if argument and argument not in names:
                    names.append(argument)
        return names

    def _find_supports(self) -> dict[str, str]:
        data = self.sim.data._data
        if data.ncon == 0:
            return {}
        geom = np.asarray(data.contact.geom)
        first, second = self._geom_object[geom[:, 0]], self._geom_object[geom[:, 1]]
        vertical = np.abs(np.asarray(data.contact.frame)[:, 2]) >= SUPPORT_NORMAL_Z
        pairs = (first >= 0) & (second >= 0) & (first != second) & vertical
        if not pairs.any():
            return {}
        involved = np.unique(np.concatenate([first[pairs], second[pairs]]))
        centre_z = {int(i): float(self.object_bounds(self._movable[i]).mean(axis=0)[2]) for i in involved}
        votes: dict[tuple[int, int], int] = {}
        for a, b in zip(first[pairs].tolist(), second[pairs].tolist()):
            upper, lower = (a, b) if centre_z[a] > centre_z[b] else (b, a)
            votes[upper, lower] = votes.get((upper, lower), 0) + 1
        support: dict[str, str] = {}
        for (upper, lower), _ in sorted(votes.items(), key=lambda item: -item[1]):
            support.setdefault(self._movable[upper], self._movable[lower])
        return support

    def obstacle_geom_corners(self, obstacle: str) -> np.ndarray:
        if obstacle not in self.obstacle_collision_geoms:
            raise ValueError(f"unknown obstacle {obstacle!r}; obstacles in this scene: {self._obstacle_list}")
        corners = [self._geom_box_corners(geom) for geom in self.obstacle_collision_geoms[obstacle]]
        return np.concatenate(corners) if corners else np.zeros((0, 3))

    def _geom_box_corners(self, geom: int) -> np.ndarray:
        """(8, 3) world corners of a geom's bounding box (MuJoCo's ``geom_aabb``: centre, half sizes)."""
        aabb = np.asarray(self.sim.model._model.geom_aabb[geom])
        data = self.sim.data
        return box_corners(aabb[3:], np.asarray(data.geom_xmat[geom]).reshape(3, 3), np.asarray(data.geom_xpos[geom]),
                           center=aabb[:3])

    def workspace_bounds(self) -> np.ndarray:
        return self._env.scenario.workspace.copy()

    # ------------------------------------------------------------------ privileged (scripted expert)
    def goal_predicates(self) -> list[tuple[str, ...]]:
        """The BDDL goal as tuples, e.g. ``[("on", "akita_black_bowl_1", "plate_1")]``."""
        return [tuple(predicate) for predicate in self.sim_env.parsed_problem["goal_state"]]

    def object_bounds(self, name: str) -> np.ndarray:
        """(2, 3) world axis-aligned [min, max] of an object's or fixture's collision geoms."""
        model = self.sim.model
        raw_model = model._model
        if name in self._root_body:
            root = self._root_body[name]
        else:
            fixture = self.sim_env.fixtures_dict.get(name)
            if fixture is None:
                raise ValueError(f"unknown object {name!r}; objects: {sorted(self._root_body)}")
            root = model.body_name2id(fixture.root_body)
        body_ids = [root] + [b for b in range(raw_model.nbody) if self._is_descendant(b, root)]
        geoms = np.flatnonzero(np.isin(np.asarray(raw_model.geom_bodyid), body_ids))
        collides = (np.asarray(raw_model.geom_contype)[geoms] | np.asarray(raw_model.geom_conaffinity)[geoms]) != 0
        geoms = geoms[collides] if collides.any() else geoms
        points = np.concatenate([self._geom_box_corners(geom) for geom in geoms])
        return np.stack([points.min(axis=0), points.max(axis=0)])

    def _is_descendant(self, body: int, root: int) -> bool:
        parents = self.sim.model._model.body_parentid
        while body > 0:
            body = int(parents[body])
            if body == root:
                return True
        return False

    def region_position(self, name: str) -> np.ndarray:
        """World position of a BDDL region site (e.g. ``basket_1_contain_region``) or object."""
        if name in self._root_body:
            return self.body_position(name)
        model = self.sim.model
        try:
            return np.array(self.sim.data.site_xpos[model.site_name2id(name)], dtype=np.float64)
        except ValueError:
            fixture = self.sim_env.fixtures_dict.get(name)
            if fixture is None:
                raise ValueError(f"unknown region or object {name!r}") from None
            return np.array(self.sim.data.xpos[model.body_name2id(fixture.root_body)], dtype=np.float64)

    # ------------------------------------------------------------------ whole-robot protection
    @functools.cached_property
    def _fingers(self) -> tuple[np.ndarray, np.ndarray]:
        """(ngeom,) bool masks of the left and right finger geoms (pads included)."""
        model = self.sim.model
        important = self.sim_env.robots[0].gripper.important_geoms
        masks = []
        for side in ("left_finger", "right_finger"):
            mask = np.zeros(model._model.ngeom, dtype=bool)
            mask[[model.geom_name2id(name) for name in important[side]]] = True
            masks.append(mask)
        return masks[0], masks[1]

    def held_object(self) -> str:
        """The movable object both fingers touch now (the gripper holds it), ``""`` for none."""
        data = self.sim.data._data
        left, right = self._fingers
        index = held_object(np.asarray(data.contact.geom[: data.ncon]), left, right, self._geom_object)
        return self._movable[index] if index >= 0 else ""

    def object_points(self, name: str) -> np.ndarray:
        """(n, 3) world points bounding a movable object's collision geometry (its own shape, privileged)."""
        if name not in self._root_body:
            raise ValueError(f"unknown object {name!r}; objects: {self._movable}")
        model, data = self.sim.model._model, self.sim.data._data
        return body_points(model, data, self._root_body[name], subtree=True)

    def gripper_points(self) -> np.ndarray:
        """(n, 3) world points bounding the gripper's geometry (hand and fingers): the robot's self-filter."""
        model, data = self.sim.model._model, self.sim.data._data
        return body_points(model, data, self._eef_body, collision=False, subtree=True)

    def gripper_part_points(self) -> dict[str, np.ndarray]:
        """The gripper's rigid parts: body name → (n, 3) points bounding its collision geometry in that body's frame.

        The parts are the hand (the gripper's root body, without the fingers) and each finger (its
        link with the pad it carries); each is posed by its own body (:meth:`link_poses`), so the
        finger parts follow the fingers as they open and close.
        """
        model, data = self.sim.model._model, self.sim.data._data
        parents = np.asarray(model.body_parentid)
        hand = next(b for b in range(model.nbody) if int(parents[b]) == self._eef_body)
        parts = {model.body(hand).name: body_points(model, None, hand)}
        for mask in self._fingers:
            bodies = set(np.asarray(model.geom_bodyid)[mask].tolist())
            finger = next(b for b in bodies if int(parents[b]) not in bodies)  # the link the pad hangs on
            parts[model.body(finger).name] = rigid_subtree_points(model, data, finger)
        return {name: points for name, points in parts.items() if len(points)}

    def link_points(self, name: str) -> np.ndarray:
        """(n, 3) points bounding robot link ``name``'s collision geometry (its visual one if it has none), in the link frame."""
        model = self.sim.model._model
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body < 0 or not self._is_robot_body(body):
            links = [model.body(b).name for b in range(model.nbody) if self._is_robot_body(b)]
            raise ValueError(f"the robot has no link {name!r}; its bodies are {links}")
        return body_points(model, None, body)

    def _is_robot_body(self, body: int) -> bool:
        model = self.sim.model._model
        return int(model.body_rootid[body]) == int(model.body_rootid[self._eef_body])

    @functools.cached_property
    def _arm_cache(self) -> dict[tuple[str, ...], ArmKinematics]:
        return {}

    def _arm(self, names: tuple[str, ...]) -> ArmKinematics:
        cache = self._arm_cache
        if names not in cache:
            robot = self.sim_env.robots[0]
            model, data = self.sim.model._model, self.sim.data._data
            cache[names] = ArmKinematics(model, data, model.site(self._eef_site).name, robot.robot_model.joints, names)
        return cache[names]

    def link_poses(self, names) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) world positions and (n, 3, 3) rotations of robot link bodies (their frames' origins)."""
        return self._arm(tuple(names)).poses()

    def link_kinematics(self, names) -> LinkKinematics:
        """Poses, twist maps T_L = J_L J⁺ and null-space drift of robot links (:mod:`aegis_gym.envs.robot`)."""
        return self._arm(tuple(names)).compute()
