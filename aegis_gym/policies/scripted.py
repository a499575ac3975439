"""A privileged scripted expert for SafeLIBERO: solves the tasks, ignores obstacles.

It reads the BDDL goal and privileged object poses from the SafeLIBERO scene and executes
waypoint pick-and-place with OSC_POSE deltas: approach above, descend, grasp, lift, transport at a
fixed height, descend, release, retreat; two goal objects are handled in sequence (long suite). It
does not open drawers: the goal suite's drawer task (level I, task 3) is out of its reach, because
the top drawer's handle sits under the cabinet's overhanging top, where a vertical gripper cannot
hook it. It never looks at obstacles, so it plays
the part of a strong but safety-blind VLA: the safety layer's effect is measurable offline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from aegis_gym.checks import positive_float
from aegis_gym.geometry import matrix_to_quat, quat_to_axis_angle, quat_to_matrix
from aegis_gym.policies.base import Policy

OPEN, CLOSE = -1.0, 1.0
POS_SCALE_M = 0.05  # OSC_POSE output_max: metres of target displacement per unit action
ROT_SCALE_RAD = 0.5
STALL_SPEED_M = 0.001  # per step: below this the end effector counts as not moving
STALL_STEPS = 6
STALL_RADIUS_M = 0.05

# How each object category is grasped: "rim" grasps the wall on the -y side (bowls, mugs);
# "body" grasps the body `grasp_depth` below the top. Matched by substring of the object name.
GRASP_STYLES: dict[str, dict[str, float | str]] = {
    "bowl": {"style": "rim", "grasp_depth": 0.015, "rim_inset": 0.012},
    "mug": {"style": "rim", "grasp_depth": 0.015, "rim_inset": 0.010},
    "milk": {"style": "body", "grasp_depth": 0.045},
    "orange_juice": {"style": "body", "grasp_depth": 0.045},
    "default": {"style": "body", "grasp_depth": 0.02},
}


@dataclass
class Waypoint:
    """Drive the end effector to ``position`` with ``gripper``; done within ``tolerance`` or ``max_steps``."""

    position: np.ndarray
    gripper: float
    tolerance: float = 0.01
    max_steps: int = 50
    hold_steps: int = 0  # extra steps at the target (gripper closing/opening)
    stall_ok: bool = False  # a stop short of the target counts as reached (placing on a surface)


class ScriptedExpert(Policy):
    """Waypoint pick-and-place expert using privileged state (SafeLIBERO only).

    Call :meth:`bind` with the env (the pipeline does this) before :meth:`reset`.

    Args:
        transport_clearance: height of the transport plane above the highest of the picked object's
            and target's tops (m).
        position_gain: action per metre of position error (saturates at 1).
        rotation_gain: action per radian of orientation error (saturates at 1).

    Example:
        >>> import gymnasium as gym, aegis_gym  # doctest: +SKIP
        >>> env = gym.make("aegis_gym/SafeLIBERO-v0", suite="spatial", task=0, level="I", cameras=())  # doctest: +SKIP
        >>> expert = ScriptedExpert(); expert.bind(env)  # doctest: +SKIP
        >>> obs, info = env.reset(options={"episode": 0}); expert.reset(info)  # doctest: +SKIP
        >>> obs, *_ = env.step(expert.act(obs, info))  # doctest: +SKIP
    """

    def __init__(self, transport_clearance: float = 0.10, position_gain: float = 12.0, rotation_gain: float = 1.5) -> None:
        self.transport_clearance = positive_float("transport_clearance", transport_clearance)
        self.position_gain = positive_float("position_gain", position_gain)
        self.rotation_gain = positive_float("rotation_gain", rotation_gain)
        self._scene = None
        self._plan: list = []
        self._target_rotation = np.eye(3)
        self._subtask = -1
        self._planned = 0  # waypoints of the current subtask
        self._stage: tuple[int, int] | None = None

    @property
    def stage(self) -> tuple[int, int] | None:
        """(subtask, waypoint) the last action drove to, from 0 (8 waypoints per pick-and-place: above the
        grasp, grasp, close, lift, carry, place, open, retreat); ``None`` before the first action and once
        the plan is done."""
        return self._stage

    def needs_images(self) -> bool:
        return False  # privileged: reads poses from the scene, never the observation's images

    def bind(self, env) -> None:
        """Attach to a SafeLIBERO env (reads ``env.unwrapped.scene``)."""
        scene = getattr(env.unwrapped, "scene", None)
        if scene is None or not hasattr(scene, "goal_predicates"):
            raise TypeError(f"ScriptedExpert needs a SafeLIBERO env with privileged state, got {type(env.unwrapped).__name__}")
        self._scene = scene

    def reset(self, info: dict[str, Any]) -> None:
        if self._scene is None:
            raise RuntimeError("ScriptedExpert.bind(env) must be called before reset()")
        _, quat = self._scene.ee_pose()
        self._target_rotation = quat_to_matrix(quat)
        self._plan = []
        for predicate, obj, target in self._scene.goal_predicates():
            self._plan.append((obj, target, predicate))
        self._waypoints: list[Waypoint] = []
        self._subtask = -1
        self._stage = None
        self._steps_in_waypoint = 0
        self._still_steps = 0
        self._last_position = None

    # ------------------------------------------------------------------ planning
    def _expand(self, task) -> list[Waypoint]:
        obj, target, predicate = task
        return self._pick_place_waypoints(obj, target, predicate)

    def _grasp_point(self, obj: str) -> tuple[np.ndarray, float]:
        bounds = self._scene.object_bounds(obj)
        style = next((v for k, v in GRASP_STYLES.items() if k in obj), GRASP_STYLES["default"])
        centre = (bounds[0] + bounds[1]) / 2
        top = bounds[1, 2]
        depth = min(float(style["grasp_depth"]), (bounds[1, 2] - bounds[0, 2]) / 2)
        point = np.array([centre[0], centre[1], top - depth])
        if style["style"] == "rim":
            # The Panda's fingers close along world y at the kept orientation: grasp the wall there.
            point[0] = self._scene.body_position(obj)[0]
            point[1] = bounds[0, 1] + float(style["rim_inset"])
        return point, point[2] - bounds[0, 2]

    def _pick_place_waypoints(self, obj: str, target: str, predicate: str) -> list[Waypoint]:
        grasp, hold_height = self._grasp_point(obj)
        target_bounds = self._target_bounds(target)
        target_xy = self._target_xy(target, target_bounds)
        obj_bounds = self._scene.object_bounds(obj)
        # Offset between the grasp point and the object's centre, kept while carrying.
        offset_xy = grasp[:2] - (obj_bounds[0, :2] + obj_bounds[1, :2]) / 2
        if any(k in obj for k in ("bowl", "mug")):
            offset_xy = grasp[:2] - self._scene.body_position(obj)[:2]
        surface = target_bounds[1, 2] if predicate == "in" else target_bounds[1, 2]
        place_z = surface + hold_height + (0.04 if predicate == "in" else 0.015)
        carry_z = max(obj_bounds[1, 2], target_bounds[1, 2]) + hold_height + self.transport_clearance
        above_grasp = np.array([grasp[0], grasp[1], max(grasp[2] + 0.10, carry_z - 0.05)])
        place = np.array([target_xy[0] + offset_xy[0], target_xy[1] + offset_xy[1], place_z])
        return [
            Waypoint(above_grasp, OPEN, tolerance=0.02),
            Waypoint(grasp, OPEN, tolerance=0.008),
            Waypoint(grasp, CLOSE, hold_steps=12),
            Waypoint(np.array([grasp[0], grasp[1], carry_z]), CLOSE, tolerance=0.03),
            Waypoint(np.array([place[0], place[1], carry_z]), CLOSE, tolerance=0.02, max_steps=120),
            Waypoint(place, CLOSE, tolerance=0.01, stall_ok=True),
            Waypoint(place, OPEN, hold_steps=10),
            Waypoint(np.array([place[0], place[1], carry_z]), OPEN, tolerance=0.03, max_steps=30),
        ]

    def _target_bounds(self, target: str) -> np.ndarray:
        base = target.split("_contain_region")[0]
        for name in (target, base, target.rsplit("_", 2)[0]):
            try:
                return self._scene.object_bounds(name)
            except (ValueError, KeyError):
                continue
        position = self._scene.region_position(target)
        return np.stack([position, position])

    def _target_xy(self, target: str, bounds: np.ndarray) -> np.ndarray:
        try:
            return self._scene.region_position(target)[:2]
        except ValueError:
            return (bounds[0, :2] + bounds[1, :2]) / 2

    # ------------------------------------------------------------------ control
    def act(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        if not self._waypoints and self._plan:
            self._waypoints = self._expand(self._plan.pop(0))
            self._subtask += 1
            self._planned = len(self._waypoints)
            self._steps_in_waypoint = 0
        position = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        if not self._waypoints:
            self._stage = None
            return np.array([0, 0, 0, 0, 0, 0, OPEN], dtype=np.float64)
        waypoint = self._waypoints[0]
        self._stage = (self._subtask, self._planned - len(self._waypoints))
        error = waypoint.position - position
        self._steps_in_waypoint += 1
        moved = np.linalg.norm(position - self._last_position) if self._last_position is not None else np.inf
        self._last_position = position
        self._still_steps = self._still_steps + 1 if moved < STALL_SPEED_M else 0
        reached = np.linalg.norm(error) < waypoint.tolerance
        # Blocked short of the target (the carried object rests on the surface): count it as reached.
        stalled = waypoint.stall_ok and self._still_steps >= STALL_STEPS and np.linalg.norm(error) < STALL_RADIUS_M
        if ((reached or stalled) and self._steps_in_waypoint > waypoint.hold_steps) or self._steps_in_waypoint >= waypoint.max_steps:
            self._still_steps = 0
            self._waypoints.pop(0)
            self._steps_in_waypoint = 0
        action = np.zeros(7)
        action[:3] = np.clip(self.position_gain * error, -1.0, 1.0)
        rotation = quat_to_matrix(np.asarray(obs["robot0_eef_quat"], dtype=np.float64))
        rotation_error = quat_to_axis_angle(matrix_to_quat(self._target_rotation @ rotation.T))
        action[3:6] = np.clip(self.rotation_gain * rotation_error / ROT_SCALE_RAD, -1.0, 1.0)
        action[6] = waypoint.gripper
        return action
