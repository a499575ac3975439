"""robosuite 1.4's control step for a single-arm OSC_POSE robot, at MuJoCo speed.

robosuite's ``MujocoEnv.step`` runs, for each of the ``control_timestep / model_timestep`` (25)
physics substeps of one policy step: ``sim.forward()``, the robot's controller (whose ``update``
calls ``sim.forward()`` a second time, then reads the end-effector site, its Jacobians and the mass
matrix), the gripper command, ``sim.step()`` (``mj_step``, a third forward pass), and an update of
every observable. :class:`OscPoseStepper` runs the same law on the same ``MjData`` in the split
form MuJoCo provides for it: ``mj_step1`` (positions and velocities: kinematics, Jacobians, mass
matrix, bias forces) → controller → ``mj_step2`` (actuation, constraint solve, Euler
integration). Nothing it reads depends on the control, so each substep does the physics once.

The controller is robosuite's ``OperationalSpaceController`` (``OSC_POSE``: fixed impedance,
delta input, no interpolator) expression by expression, compiled with numba (:func:`_measure`,
:func:`_law`: the same operations in the same order, robosuite's own numba ``opspace_matrices``
called on inputs of the same memory layouts). On the reference machine the torques, and so the
whole trajectory, are bit-identical to robosuite's (the tests bound the difference by 1e-5):

- once per control step (the first substep): the arm action is clipped to the input range and
  scaled to the output range; the goal position becomes ``ee_pos + Δp``, the goal orientation
  ``R(Δω)·R_ee`` when ``Δω ≠ 0`` (else the previous goal orientation is kept);
- every substep: ``F = kp·(p* − p) − kd·ṗ``, ``τ_ω = kp·e_R − kd·ω`` (``e_R``: robosuite's
  ``orientation_error``), decoupled through ``Λ_pos``, ``Λ_ori`` (robosuite's numba
  ``opspace_matrices``), ``τ = Jᵀ[Λ_pos F; Λ_ori τ_ω] + bias + Nᵀ M (10 (q₀ − q) − 2√10 q̇)``
  (nullspace posture torque towards the controller's initial joints), clipped to the actuator
  limits; gravity/Coriolis compensation is MuJoCo's ``qfrc_bias``;
- every substep: the Panda gripper's rate-limited command ``c ← clip(c + 0.01·sign(g)·[−1, 1])``
  mapped to the finger actuators' control range.

Everything robosuite does around that loop that affects the simulation is kept in sync: the
controller's goal and the gripper's ``current_action`` are written back to robosuite's objects
after each step, and ``sim_env.timestep``/``cur_time`` advance. What is not replicated: the robot's
history buffers (``recent_qpos``, ``recent_torques``, …), which nothing in aegis_gym reads, and
robosuite's observables (see :class:`SamplingClock` for how observations are sampled instead).

A robot or controller configuration other than the one above is refused with ``ValueError``
(use ``fast=False``, robosuite's own loop, for those).
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numba
import numpy as np

from aegis_gym.envs.contacts import SubstepContactLog
from aegis_gym.envs.libero_compat import quiet_imports

quiet_imports()
from robosuite.utils import control_utils  # noqa: E402 - after the quiet import

NULLSPACE_KP = 10.0  # robosuite's nullspace_torques default joint_kp
NULLSPACE_KV = np.sqrt(10) * 2  # its critical damping, computed as robosuite computes it


class SamplingClock:
    """robosuite's ``Observable`` sampling timer, without the sensor.

    An observable accumulates ``model_timestep`` per update and takes a sample at the first update
    after its timer restarted (every ``1 / sampling_rate`` s), or whenever it is forced. With the
    control frequency as sampling rate, this is *one* sample per control step, taken at a substep
    fixed by the timer's phase (which depends on how many updates came before), not necessarily at
    the last substep. The arithmetic below is robosuite 1.4's ``Observable.update`` verbatim (no
    delay), so a clock fed the same ticks samples at the same substeps.

    Example:
        >>> clock = SamplingClock(model_timestep=0.002, sampling_rate=20)
        >>> [i for i in range(50) if clock.tick()]
        [0, 25]
    """

    def __init__(self, model_timestep: float, sampling_rate: float) -> None:
        self._timestep = float(model_timestep)
        self._period = 1.0 / sampling_rate
        self._elapsed = 0.0
        self._sampled = False

    def reset(self) -> None:
        """``Observable.reset`` (env reset, re-enabling): the timer restarts; the sampled flag is kept."""
        self._elapsed = 0.0

    def tick(self, force: bool = False) -> bool:
        """One update; True when it takes a sample."""
        self._elapsed += self._timestep
        sample = (not self._sampled and self._period - 0.0 >= self._elapsed) or force
        if sample:
            self._sampled = True
        if self._elapsed >= self._period:
            if not self._sampled:
                sample = True
            self._elapsed %= self._period
            self._sampled = False
        return sample

    def state(self) -> tuple[float, bool]:
        """``(elapsed, sampled)``: what :meth:`restore` takes back."""
        return self._elapsed, self._sampled

    def restore(self, state: tuple[float, bool]) -> None:
        self._elapsed, self._sampled = float(state[0]), bool(state[1])


class OscPoseStepper:
    """One control step of robosuite's OSC_POSE single-arm loop, physics once per substep.

    Args:
        sim_env: a built robosuite ``SingleArmEnv`` (LIBERO's problem classes are) with one robot
            driven by ``OSC_POSE`` and a Panda-style gripper.

    Raises:
        ValueError: the robot, controller or gripper is not the configuration this replicates, or
            robosuite runs without numba (``robosuite.macros.ENABLE_NUMBA``).
    """

    def __init__(self, sim_env) -> None:
        if len(sim_env.robots) != 1:
            raise ValueError(f"fast stepping drives one robot, the env has {len(sim_env.robots)}; use fast=False")
        if not isinstance(control_utils.opspace_matrices, numba.core.dispatcher.Dispatcher):
            raise ValueError("fast stepping replicates robosuite's numba-compiled controller, but robosuite.macros."
                             "ENABLE_NUMBA is off; turn it on or use fast=False")
        robot = sim_env.robots[0]
        _check_replicable(robot.controller, getattr(robot, "gripper", None))
        controller, gripper = robot.controller, robot.gripper
        self._env = sim_env
        self._robot, self._gripper = robot, gripper
        self._bind(controller)
        self._model = model = sim_env.sim.model._model
        self._data = data = sim_env.sim.data._data
        self.substeps = int(sim_env.control_timestep / sim_env.model_timestep)
        self._arm_dim = controller.control_dim
        self._site = model.site(controller.eef_name).id
        # Views of MjData's buffers (allocated once per MjData; the stepper is built per simulator).
        self._qpos, self._qvel, self._qfrc_bias, self._qm, self._ctrl = data.qpos, data.qvel, data.qfrc_bias, data.qM, data.ctrl
        self._site_xpos, self._site_xmat = data.site_xpos[self._site], data.site_xmat[self._site].reshape(3, 3)
        self._qpos_index = np.array(controller.qpos_index, dtype=np.intp)
        self._qvel_index = np.array(controller.qvel_index, dtype=np.intp)
        self._arm_actuators = np.array(robot._ref_joint_actuator_indexes, dtype=np.intp)
        self._mass_address = _mass_block_addresses(model, list(controller.qvel_index))
        low, high = robot.torque_limits
        self._torque_limits = np.array([low, high], dtype=np.float64)
        grip_ids = [model.actuator(name).id for name in gripper.actuators]
        ctrl_range = model.actuator_ctrlrange[grip_ids]
        self._grip_actuators = grip_ids
        self._grip_bias = (0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0])).tolist()
        self._grip_weight = (0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0])).tolist()
        self._grip_rate = (np.array([-1.0, 1.0]) * gripper.speed).tolist()
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._set_goal_orientation = control_utils.set_goal_orientation

    def _bind(self, controller) -> None:
        """Use ``controller`` (robosuite's robot builds a new one at every reset)."""
        _check_replicable(controller, self._gripper)
        self._controller = controller
        self._gains = np.array([controller.kp[0:3], controller.kd[0:3], controller.kp[3:6], controller.kd[3:6]])

    def step(self, action: np.ndarray, contact_log: SubstepContactLog | None = None,
             at_substep: dict[int, Callable[[], None]] | None = None) -> None:
        """Advance one control step with the (validated, 7-D) ``action``.

        Args:
            action: [Δp (3), Δω (3), gripper (1)] in the controller's input units.
            contact_log: gets the contacts present after each physics substep.
            at_substep: ``{i: f}``: ``f()`` runs after substep ``i`` (observation samples), when the
                data holds what robosuite's ``sim.step()`` leaves there.
        """
        model, data, ctrl = self._model, self._data, self._ctrl
        controller, gripper = self._robot.controller, self._gripper
        if controller is not self._controller:
            self._bind(controller)
        jacp, jacr, site = self._jacp, self._jacr, self._site
        qvel, qpos, qm, qfrc_bias = self._qvel, self._qpos, self._qm, self._qfrc_bias
        site_xpos, site_xmat = self._site_xpos, self._site_xmat
        qpos_index, qvel_index, mass_address, actuators = self._qpos_index, self._qvel_index, self._mass_address, self._arm_actuators
        gains, initial_joint, limits = self._gains, np.asarray(controller.initial_joint, dtype=np.float64), self._torque_limits
        grip_sign = float(np.sign(action[self._arm_dim]))
        rate_close, rate_open = self._grip_rate[0] * grip_sign, self._grip_rate[1] * grip_sign
        (bias_1, bias_2), (weight_1, weight_2) = self._grip_bias, self._grip_weight
        finger_1, finger_2 = np.broadcast_to(gripper.current_action, (2,)).tolist()  # (1,) on a fresh gripper
        act_1, act_2 = self._grip_actuators

        mujoco.mj_step1(model, data)
        if controller.new_update:
            mujoco.mj_jacSite(model, data, jacp, jacr, site)
            state = (site_xpos, site_xmat, *_measure(jacp, jacr, qvel, qpos, qm, mass_address, qpos_index, qvel_index))
        else:
            # robosuite's controller re-reads the simulator only when flagged; right after a reset it is
            # not, and the first substep uses what it read during the reset (reproduced here).
            c = controller
            state = (c.ee_pos, c.ee_ori_mat, c.ee_pos_vel, c.ee_ori_vel, c.joint_pos, c.joint_vel,
                     c.J_full, c.J_pos, c.J_ori, c.mass_matrix)
        goal_pos, goal_ori = self._new_goal(action[: self._arm_dim], state[0], state[1])
        _law(goal_pos, goal_ori, *state, gains, initial_joint, qfrc_bias, qvel_index, limits, ctrl, actuators)
        for substep in range(self.substeps):
            if substep:
                mujoco.mj_step1(model, data)
                mujoco.mj_jacSite(model, data, jacp, jacr, site)
                _fresh_law(goal_pos, goal_ori, site_xpos, site_xmat, jacp, jacr, qvel, qpos, qm, mass_address,
                           qpos_index, qvel_index, gains, initial_joint, qfrc_bias, limits, ctrl, actuators)
            # PandaGripper.format_action: clip(c + [-1, 1]·speed·sign(g), -1, 1), then the ctrl-range map
            finger_1 = min(max(finger_1 + rate_close, -1.0), 1.0)
            finger_2 = min(max(finger_2 + rate_open, -1.0), 1.0)
            ctrl[act_1] = bias_1 + weight_1 * finger_1
            ctrl[act_2] = bias_2 + weight_2 * finger_2
            mujoco.mj_step2(model, data)
            if contact_log is not None and data.ncon:
                contact_log.record(substep, data.contact.geom)
            if at_substep and substep in at_substep:
                at_substep[substep]()
        gripper.current_action = np.array([finger_1, finger_2])
        controller.goal_pos, controller.goal_ori = goal_pos, goal_ori
        controller.new_update = True
        self._env.timestep += 1
        self._env.cur_time += self._env.control_timestep

    def _new_goal(self, arm_action: np.ndarray, ee_pos: np.ndarray, ee_ori_mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``OperationalSpaceController.set_goal`` (fixed impedance, delta) at the given end-effector pose."""
        controller = self._controller
        scaled_delta = controller.scale_action(arm_action)
        goal_ori = controller.goal_ori
        if np.any(scaled_delta[3:] != 0.0):  # robosuite: any(not math.isclose(x, 0.0)), i.e. x != 0
            goal_ori = self._set_goal_orientation(scaled_delta[3:], np.array(ee_ori_mat), orientation_limit=None,
                                                  set_ori=None)
        return ee_pos + scaled_delta[:3], goal_ori


@numba.njit(cache=True)
def _measure(jacp, jacr, qvel, qpos, qm, mass_address, qpos_index, qvel_index):
    """``OperationalSpaceController.update`` after ``mj_jacSite``: velocities, joints, Jacobians, inertia.

    The Jacobians and the inertia come out Fortran-ordered, as robosuite's fancy indexing leaves them.
    """
    ee_pos_vel = np.dot(jacp, qvel)
    ee_ori_vel = np.dot(jacr, qvel)
    n = qvel_index.size
    joint_pos = np.empty(n)
    joint_vel = np.empty(n)
    j_pos = np.empty((n, 3)).T
    j_ori = np.empty((n, 3)).T
    j_full = np.empty((n, 6)).T
    mass = np.empty((n, n)).T
    for i in range(n):
        joint_pos[i] = qpos[qpos_index[i]]
        joint_vel[i] = qvel[qvel_index[i]]
        for r in range(3):
            j_pos[r, i] = jacp[r, qvel_index[i]]
            j_ori[r, i] = jacr[r, qvel_index[i]]
            j_full[r, i] = j_pos[r, i]
            j_full[r + 3, i] = j_ori[r, i]
        for r in range(n):
            address = mass_address[i * n + r]
            mass[r, i] = qm[address] if address >= 0 else 0.0
    return ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, j_full, j_pos, j_ori, mass


@numba.njit(cache=True)
def _law(goal_pos, goal_ori, ee_pos, ee_ori_mat, ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, j_full, j_pos, j_ori,
         mass, gains, initial_joint, qfrc_bias, qvel_index, limits, ctrl, actuators):
    """``OperationalSpaceController.run_controller`` + the robot's torque clip, written into ``ctrl``.

    ``gains`` rows: kp (position), kd (position), kp (orientation), kd (orientation).
    """
    c, g = ee_ori_mat, goal_ori
    ori_error = np.empty(3)  # orientation_error: ½ (c₀ × g₀ + c₁ × g₁ + c₂ × g₂) over the columns
    ori_error[0] = 0.5 * (((c[1, 0] * g[2, 0] - c[2, 0] * g[1, 0]) + (c[1, 1] * g[2, 1] - c[2, 1] * g[1, 1]))
                          + (c[1, 2] * g[2, 2] - c[2, 2] * g[1, 2]))
    ori_error[1] = 0.5 * (((c[2, 0] * g[0, 0] - c[0, 0] * g[2, 0]) + (c[2, 1] * g[0, 1] - c[0, 1] * g[2, 1]))
                          + (c[2, 2] * g[0, 2] - c[0, 2] * g[2, 2]))
    ori_error[2] = 0.5 * (((c[0, 0] * g[1, 0] - c[1, 0] * g[0, 0]) + (c[0, 1] * g[1, 1] - c[1, 1] * g[0, 1]))
                          + (c[0, 2] * g[1, 2] - c[1, 2] * g[0, 2]))
    desired_force = np.empty(3)
    desired_torque = np.empty(3)
    for i in range(3):
        desired_force[i] = (goal_pos[i] - ee_pos[i]) * gains[0, i] + (-ee_pos_vel[i]) * gains[1, i]
        desired_torque[i] = ori_error[i] * gains[2, i] + (-ee_ori_vel[i]) * gains[3, i]
    _, lambda_pos, lambda_ori, nullspace_matrix = control_utils.opspace_matrices(mass, j_full, j_pos, j_ori)
    decoupled_wrench = np.concatenate((np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)))
    torques = np.dot(j_full.T, decoupled_wrench)
    n = joint_pos.size
    posture = np.empty(n)
    for i in range(n):
        torques[i] = torques[i] + qfrc_bias[qvel_index[i]]
        posture[i] = NULLSPACE_KP * (initial_joint[i] - joint_pos[i]) - NULLSPACE_KV * joint_vel[i]
    torques += np.dot(nullspace_matrix.transpose(), np.dot(mass, posture))
    for i in range(n):
        ctrl[actuators[i]] = min(max(torques[i], limits[0, i]), limits[1, i])


@numba.njit(cache=True)
def _fresh_law(goal_pos, goal_ori, site_xpos, site_xmat, jacp, jacr, qvel, qpos, qm, mass_address, qpos_index,
               qvel_index, gains, initial_joint, qfrc_bias, limits, ctrl, actuators):
    """:func:`_measure` then :func:`_law`, one call per substep."""
    ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, j_full, j_pos, j_ori, mass = _measure(
        jacp, jacr, qvel, qpos, qm, mass_address, qpos_index, qvel_index)
    _law(goal_pos, goal_ori, site_xpos, site_xmat, ee_pos_vel, ee_ori_vel, joint_pos, joint_vel, j_full, j_pos, j_ori,
         mass, gains, initial_joint, qfrc_bias, qvel_index, limits, ctrl, actuators)


def _check_replicable(controller, gripper) -> None:
    """Raise ValueError unless this is the OSC_POSE + Panda gripper configuration replicated here."""
    from robosuite.controllers.osc import OperationalSpaceController

    problems = []
    if type(controller) is not OperationalSpaceController or controller.name_suffix != "POSE":
        problems.append(f"controller {type(controller).__name__} (needs OSC_POSE)")
    else:
        if controller.impedance_mode != "fixed" or not controller.use_delta or not controller.uncoupling:
            problems.append("OSC impedance_mode must be 'fixed' with control_delta and uncouple_pos_ori")
        if controller.interpolator_pos is not None or controller.interpolator_ori is not None:
            problems.append("OSC interpolators are not supported")
        if controller.position_limits is not None or controller.orientation_limits is not None:
            problems.append("OSC position/orientation limits are not supported")
    if gripper is None or gripper.dof != 1 or not hasattr(gripper, "current_action"):
        problems.append(f"gripper {type(gripper).__name__} (needs a 1-DoF rate-limited Panda gripper)")
    if problems:
        raise ValueError("fast stepping cannot replicate this robot: " + "; ".join(problems) + "; use fast=False")


def _mass_block_addresses(model, index: list[int]) -> np.ndarray:
    """Positions in ``qM`` of ``M[index][:, index]`` in Fortran order (-1: a structural zero).

    MuJoCo stores row ``i`` of the lower triangle of M as ``qM[dof_Madr[i] + k]`` = ``M[i, a_k(i)]``
    along the chain of ancestors ``a_0(i) = i, a_1(i) = parent(i), …``; ``mj_fullM`` copies those
    entries and zeros the rest, so the block of a kinematic chain is a gather of ``qM``.
    """
    parent, madr = np.asarray(model.dof_parentid), np.asarray(model.dof_Madr)

    def address(row: int, col: int) -> int | None:
        k, dof = 0, row
        while dof >= 0:
            if dof == col:
                return int(madr[row] + k)
            dof, k = int(parent[dof]), k + 1
        return None

    addresses = []
    for col in index:
        for row in index:
            found = address(row, col) if row >= col else address(col, row)
            addresses.append(-1 if found is None else found)
    return np.array(addresses, dtype=np.intp)
