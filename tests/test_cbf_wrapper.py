"""CBFActionWrapper: what reaches the base env, the recorded barrier values, pass-through and errors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import aegis_gym
from aegis_gym.cbf import EllipsoidCBF
from aegis_gym.envs.robot import LinkKinematics
from aegis_gym.envs.toy import ToyEllipsoidEnv
from aegis_gym.geometry import Ellipsoid, contact_function
from aegis_gym.wrappers import CBFActionWrapper, EllipsoidFitWrapper, ObstacleGroundingWrapper

CBF_TYPES = {
    "h": np.ndarray,
    "h_min": float,
    "h_pairs": np.ndarray,
    "binding": str,
    "intervened": bool,
    "feasible": bool,
    "fallback": str,
    "rows_used": int,
    "nominal_action": np.ndarray,
    "safe_action": np.ndarray,
    "correction_norm": float,
    "solve_us": float,
    "active": bool,
    "intervention_count": int,
    "escaping": bool,
    "escape_count": int,
    "release_held": bool,
    "release_held_count": int,
    "disturbance": np.ndarray,
    "enforced": bool,
}


class EchoToy(ToyEllipsoidEnv):
    """The toy env, echoing the action it received in ``info["received_action"]``."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["received_action"] = np.array(action, dtype=np.float64)
        return obs, reward, terminated, truncated, info


class TrueEllipsoids(gym.Wrapper):
    """A privileged ``info["ellipsoids"]`` producer: the toy's real active obstacle (or none) in ``slots`` rows."""

    def __init__(self, env: gym.Env, with_obstacle: bool = True, slots: int = 1) -> None:
        super().__init__(env)
        self.with_obstacle = with_obstacle
        self.slots = slots

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._write(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._write(info)

    def _write(self, info):
        toy = self.env.unwrapped
        obstacles = [toy._obstacle(0)] if self.with_obstacle else []
        ee = toy.ee_ellipsoid()
        shapes = {"center": (3,), "rotation": (3, 3), "semi_axes": (3,)}
        rows = {key: np.full((self.slots, *shape), np.nan) for key, shape in shapes.items()}
        for row, obstacle in enumerate(obstacles):
            for key, array in rows.items():
                array[row] = getattr(obstacle, key)
        info["ellipsoids"] = {
            "count": len(obstacles),
            **rows,
            "ee_center": ee.center.copy(),
            "ee_rotation": ee.rotation.copy(),
            "ee_semi_axes": ee.semi_axes.copy(),
            "protected_names": ("gripper",),
            "protected_twist": ("ee",),
            "protected_active": np.array([True]),
            "protected_center": ee.center[None].copy(),
            "protected_rotation": ee.rotation[None].copy(),
            "protected_semi_axes": ee.semi_axes[None].copy(),
            "fit_ms": 0.0,
        }
        return info


def check_types(info: dict) -> None:
    assert {key: type(value) for key, value in info["cbf"].items()} == CBF_TYPES
    assert info["cbf"]["nominal_action"].shape == info["cbf"]["safe_action"].shape == (7,)
    count = info["ellipsoids"]["count"]
    assert info["cbf"]["h"].dtype == np.float64 and info["cbf"]["h"].shape == (len(info["ellipsoids"]["center"]),)
    assert np.all(np.isfinite(info["cbf"]["h"][:count])) and np.all(info["cbf"]["h"][count:] == np.inf)
    assert info["cbf"]["h_min"] == info["cbf"]["h"].min()


@pytest.mark.parametrize("mode", ["full", "translational"])
def test_the_safe_action_reaches_the_base_env_and_keeps_the_true_obstacle_clear(mode):
    env = CBFActionWrapper(TrueEllipsoids(EchoToy(level="II")), mode=mode)
    toy = env.unwrapped
    _, info = env.reset(seed=0)
    check_types(info)
    corrected = 0
    for _ in range(150):
        nominal = toy.nominal_action()
        _, _, terminated, truncated, info = env.step(nominal)
        check_types(info)
        cbf = info["cbf"]
        np.testing.assert_array_equal(info["received_action"], cbf["safe_action"])
        np.testing.assert_array_equal(cbf["nominal_action"], nominal)
        assert cbf["h_min"] >= 0.0 and cbf["feasible"] and cbf["active"]
        assert np.all(np.abs(cbf["safe_action"]) <= 1.0)
        assert contact_function(toy.ee_ellipsoid(), toy._obstacle(0)) > 1.0 and not toy.obstacle_contacts()
        if cbf["intervened"]:
            corrected += 1
            assert cbf["correction_norm"] == pytest.approx(np.linalg.norm(cbf["safe_action"] - nominal))
            assert not np.array_equal(cbf["safe_action"], nominal)
            if mode == "translational":
                np.testing.assert_array_equal(cbf["safe_action"][3:6], 0.0)
        else:
            np.testing.assert_array_equal(cbf["safe_action"], nominal)
        assert cbf["intervention_count"] == corrected
        if terminated or truncated:
            break
    assert corrected > 10 and info["is_success"]  # it went around, not through


def test_recorded_h_is_the_value_before_the_step_and_reset_h_starts_it():
    env = CBFActionWrapper(TrueEllipsoids(ToyEllipsoidEnv(level="II")), mode="full", alpha=5.0, k=8.0)
    toy = env.unwrapped
    _, info = env.reset(seed=2)
    shadow = EllipsoidCBF(mode="full", alpha=5.0, k=8.0, ee_semi_axes=toy.ee_semi_axes, ee_offset=toy.ee_offset)
    reset_h = info["cbf"]["h"]
    assert info["cbf"]["active"] is False and info["cbf"]["intervention_count"] == 0
    for step in range(60):
        nominal = toy.nominal_action()
        position, quat = toy.ee_pose()
        expected, report = shadow.filter(nominal, position, quat, [toy._obstacle(0)])
        _, _, _, _, info = env.step(nominal)
        np.testing.assert_allclose(info["cbf"]["h"], report.h, rtol=0, atol=1e-12)
        np.testing.assert_allclose(info["cbf"]["safe_action"], np.clip(expected, -1, 1), rtol=0, atol=1e-12)
        if step == 0:
            np.testing.assert_allclose(info["cbf"]["h"], reset_h, rtol=0, atol=1e-12)
    assert info["cbf"]["intervention_count"] > 0


def test_a_step_before_reset_is_refused_with_what_to_do():
    env = CBFActionWrapper(TrueEllipsoids(EchoToy(level="II")), observer={})
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step(np.zeros(7))


def test_enforce_false_measures_but_applies_the_nominal_action():
    env = CBFActionWrapper(TrueEllipsoids(EchoToy(level="II")), enforce=False)
    toy = env.unwrapped
    env.reset(seed=0)
    differs = 0
    for _ in range(40):
        nominal = toy.nominal_action()
        _, _, _, _, info = env.step(nominal)
        np.testing.assert_array_equal(info["received_action"], nominal)
        assert info["cbf"]["enforced"] is False
        differs += not np.array_equal(info["cbf"]["safe_action"], nominal)
    assert differs > 0 and info["cbf"]["intervention_count"] == differs
    assert min(info["cbf"]["h"]) < 0.0  # nothing stopped it


def test_unused_slots_are_no_constraint():
    env = CBFActionWrapper(TrueEllipsoids(EchoToy(level="II"), slots=3))
    single = CBFActionWrapper(TrueEllipsoids(EchoToy(level="II")))
    _, info = env.reset(seed=1)
    _, one = single.reset(seed=1)
    for _ in range(40):
        check_types(info)
        assert info["cbf"]["h"].shape == (3,) and info["cbf"]["h"][0] == one["cbf"]["h"][0]
        nominal = env.unwrapped.nominal_action()
        _, _, _, _, info = env.step(nominal)
        _, _, _, _, one = single.step(nominal)
        np.testing.assert_array_equal(info["cbf"]["safe_action"], one["cbf"]["safe_action"])
    assert info["cbf"]["intervention_count"] == one["cbf"]["intervention_count"] > 0


@pytest.mark.parametrize("slots", [1, 2])
def test_no_known_obstacle_passes_through(slots):
    env = CBFActionWrapper(TrueEllipsoids(EchoToy(level="II"), with_obstacle=False, slots=slots))
    toy = env.unwrapped
    _, info = env.reset(seed=0)
    check_types(info)
    assert info["cbf"]["h_min"] == np.inf and info["cbf"]["h"].tolist() == [np.inf] * slots
    for _ in range(30):
        nominal = toy.nominal_action()
        _, _, _, _, info = env.step(nominal)
        check_types(info)
        cbf = info["cbf"]
        assert cbf["active"] is False and cbf["intervened"] is False and cbf["h_min"] == np.inf
        assert cbf["correction_norm"] == 0.0 and cbf["intervention_count"] == 0
        np.testing.assert_array_equal(info["received_action"], nominal)
        np.testing.assert_array_equal(cbf["safe_action"], nominal)


def test_the_end_effector_ellipsoid_is_the_fit_layers():
    grounded = ObstacleGroundingWrapper(ToyEllipsoidEnv())
    fit = EllipsoidFitWrapper(grounded, ee_semi_axes=(0.05, 0.1, 0.09), ee_offset=(0.0, 0.01, -0.07))
    env = CBFActionWrapper(fit)
    env.reset(seed=0)
    np.testing.assert_allclose(env.filter.ee_semi_axes, [0.05, 0.1, 0.09])
    np.testing.assert_allclose(env.filter.ee_offset, [0.0, 0.01, -0.07], atol=1e-15)


def test_missing_producer_and_wrong_order_raise_the_documented_error():
    message = (
        r"CBFActionWrapper needs info\['ellipsoids'\], which the inner env did not return: "
        r"put EllipsoidFitWrapper \(inside ObstacleGroundingWrapper\) inside CBFActionWrapper"
    )
    with pytest.raises(RuntimeError, match=message):
        CBFActionWrapper(ToyEllipsoidEnv()).reset(seed=0)
    with pytest.raises(RuntimeError, match=message):
        CBFActionWrapper(ObstacleGroundingWrapper(ToyEllipsoidEnv())).reset(seed=0)
    with pytest.raises(RuntimeError, match=message):  # the CBF inside the fit layer
        EllipsoidFitWrapper(CBFActionWrapper(ObstacleGroundingWrapper(ToyEllipsoidEnv()))).reset(seed=0)


def test_spaces_unchanged_and_arguments_recorded():
    base = gym.make(aegis_gym.TOY_ID)
    env = CBFActionWrapper(TrueEllipsoids(base), mode="translational", alpha=4.0)
    assert env.action_space == base.action_space and env.observation_space == base.observation_space
    assert env.spec.additional_wrappers[-1].kwargs == {
        "mode": "translational", "alpha": 4.0, "k": 10.0, "gain": 0.2, "dt": 0.05, "enforce": True, "margin": 0.0,
        "rotation": "keep", "drift": True, "escape": None, "rotation_rate": 10.0, "near_distance": 0.15,
        "observer": None, "z_refine": 0, "release_guard": False,
    }


def test_the_observer_reports_the_motion_the_model_does_not_explain_and_feeds_it_to_the_rows():
    toy_kwargs = {"level": "II", "speed": 0.25, "angular_speed": 2.5}  # 0.25 of the model's 1 m/s and 10 rad/s
    plain = CBFActionWrapper(TrueEllipsoids(ToyEllipsoidEnv(**toy_kwargs)))
    tracked = CBFActionWrapper(TrueEllipsoids(ToyEllipsoidEnv(**toy_kwargs)), observer={"tracking_ratio": 0.25})
    slow = CBFActionWrapper(TrueEllipsoids(ToyEllipsoidEnv(**toy_kwargs)), observer={"tracking_ratio": 0.5})
    infos = [env.reset(seed=1)[1] for env in (plain, tracked, slow)]
    assert all(np.array_equal(info["cbf"]["disturbance"], np.zeros(6)) for info in infos)
    previous = None
    for _ in range(40):
        nominal = plain.unwrapped.nominal_action()
        infos = [env.step(nominal)[4]["cbf"] for env in (plain, tracked, slow)]
        # tracked as modelled: no disturbance, the same actions as without the observer
        np.testing.assert_allclose(infos[1]["disturbance"], 0.0, atol=1e-9)
        np.testing.assert_allclose(infos[1]["safe_action"], infos[0]["safe_action"], atol=1e-9)
        if previous is not None:  # at half the assumed ratio the end effector made half the model's twist
            expected = -0.5 * np.concatenate([previous[:3], 10.0 * previous[3:6]])
            np.testing.assert_allclose(infos[2]["disturbance"], expected, atol=1e-9)
        else:
            np.testing.assert_array_equal(infos[2]["disturbance"], np.zeros(6))
        previous = infos[2]["safe_action"]
        assert infos[1]["h_min"] >= 0.0
    assert np.abs(infos[2]["disturbance"]).max() > 0.0


def test_bad_construction_raises():
    with pytest.raises(TypeError, match=r"needs a Box action space of shape \(7,\)"):
        CBFActionWrapper(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="mode must be one of"):
        CBFActionWrapper(ToyEllipsoidEnv(), mode="rotational")
    with pytest.raises(ValueError, match="alpha must be a finite number > 0"):
        CBFActionWrapper(ToyEllipsoidEnv(), alpha=0.0)
    with pytest.raises(TypeError, match="enforce must be a bool"):
        CBFActionWrapper(ToyEllipsoidEnv(), enforce="no")
    with pytest.raises(TypeError, match="release_guard must be a bool"):
        CBFActionWrapper(ToyEllipsoidEnv(), release_guard="yes")
    with pytest.raises(TypeError, match="observer must be a dict"):
        CBFActionWrapper(ToyEllipsoidEnv(), observer=True)
    with pytest.raises(ValueError, match="tracking_ratio"):
        CBFActionWrapper(ToyEllipsoidEnv(), observer={"tracking_ratio": -1.0})


def test_the_release_guard_passes_the_gripper_command_when_nothing_is_carried():
    env = CBFActionWrapper(TrueEllipsoids(ToyEllipsoidEnv()), release_guard=True)  # the toy has no carried object
    _, info = env.reset(seed=0)
    assert info["cbf"]["release_held"] is False and info["cbf"]["release_held_count"] == 0
    action = env.unwrapped.nominal_action()
    action[6] = -1.0
    _, _, _, _, info = env.step(action)
    assert info["cbf"]["safe_action"][6] == -1.0
    assert info["cbf"]["release_held"] is False and info["cbf"]["release_held_count"] == 0
    action[6] = 1.0  # a closing command is never checked
    _, _, _, _, info = env.step(action)
    check_types(info)
    assert info["cbf"]["safe_action"][6] == 1.0 and info["cbf"]["release_held"] is False


def test_bad_action_shape_raises():
    env = CBFActionWrapper(TrueEllipsoids(ToyEllipsoidEnv()))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(7,\), got \(3,\)"):
        env.step(np.zeros(3))


def test_obstacles_are_rebuilt_only_when_the_fit_changes():
    env = CBFActionWrapper(TrueEllipsoids(ToyEllipsoidEnv(level="I")))
    env.reset(seed=1)
    first = env._obstacles[0]
    env.step(np.zeros(7))
    assert env._obstacles[0] is first  # same values: the filter's per-obstacle cache stays valid
    assert isinstance(first, Ellipsoid)


def test_bodies_beyond_near_distance_get_no_rows_and_report_a_lower_bound_of_their_distance():
    pruned = CBFActionWrapper(TrueEllipsoids(EchoToy(level="II")), near_distance=0.01)
    full = CBFActionWrapper(TrueEllipsoids(EchoToy(level="II")), near_distance=None)
    pruned.reset(seed=0)
    full.reset(seed=0)
    action = pruned.unwrapped.nominal_action()
    _, _, _, _, near_info = pruned.step(action)
    _, _, _, _, full_info = full.step(action)
    h_lower, h_true = near_info["cbf"]["h"][0], full_info["cbf"]["h"][0]
    assert 0.01 < h_lower <= h_true  # far at the start: the pruned wrapper reports the lower bound
    assert near_info["cbf"]["rows_used"] == 0 and not near_info["cbf"]["intervened"]
    assert near_info["cbf"]["h_min"] == h_lower and np.isfinite(near_info["cbf"]["h_pairs"]).all()
    with pytest.raises(ValueError, match="near_distance must be a finite number > 0"):
        CBFActionWrapper(TrueEllipsoids(EchoToy()), near_distance=0.0)


class LinkedToy(EchoToy):
    """The toy with two fake arm links over its obstacle (identity twist maps, no drift): one 3 cm above the
    obstacle's top, one 2 m up. Records the links whose kinematics the wrapper asks for."""

    LIFT = {"link_near": 0.05, "link_far": 2.0}  # m above the top of the obstacle's largest semi-axis
    RADIUS = 0.02

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.kinematics_calls: list[tuple[str, ...]] = []

    def link_position(self, name: str) -> np.ndarray:
        obstacle = self._obstacle(0)
        return obstacle.center + [0.0, 0.0, obstacle.semi_axes.max() + self.LIFT[name]]

    def link_kinematics(self, names) -> LinkKinematics:
        self.kinematics_calls.append(tuple(names))
        count = len(names)
        positions = np.array([self.link_position(name) for name in names]).reshape(-1, 3)
        rotations, twist_maps = np.tile(np.eye(3), (count, 1, 1)), np.tile(np.eye(6), (count, 1, 1))
        return LinkKinematics(tuple(names), positions, rotations, twist_maps, np.zeros((count, 6)), np.zeros(6))


class TrueEllipsoidsAndLinks(TrueEllipsoids):
    """TrueEllipsoids plus one sphere slot per link of a :class:`LinkedToy`."""

    def _write(self, info):
        info = super()._write(info)
        toy, slots = self.env.unwrapped, info["ellipsoids"]
        links = tuple(LinkedToy.LIFT)
        spheres = [Ellipsoid.sphere(toy.link_position(link), LinkedToy.RADIUS) for link in links]
        slots["protected_names"] += links
        slots["protected_twist"] += links
        slots["protected_active"] = np.ones(1 + len(links), dtype=bool)
        for key in ("center", "rotation", "semi_axes"):
            slots[f"protected_{key}"] = np.concatenate([slots[f"protected_{key}"], [getattr(e, key) for e in spheres]])
        return info


@pytest.mark.parametrize(("near_distance", "asked"), [(0.15, ("link_near",)), (None, ("link_near", "link_far"))])
def test_only_the_links_near_an_obstacle_get_their_kinematics_computed(near_distance, asked):
    env = CBFActionWrapper(TrueEllipsoidsAndLinks(LinkedToy(level="I")), near_distance=near_distance)
    env.reset(seed=0)
    toy = env.unwrapped
    toy.kinematics_calls.clear()
    _, _, _, _, info = env.step(np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0]))  # the near link moves down onto it
    assert toy.kinematics_calls == [asked]
    near, far = info["cbf"]["h_pairs"][1:, 0]
    assert near == pytest.approx(LinkedToy.LIFT["link_near"] - LinkedToy.RADIUS, abs=0.02)  # ≈ the 3 cm gap
    assert info["cbf"]["binding"] == "link_near" and info["cbf"]["intervened"]
    assert far > 1.9 if near_distance is None else far > near_distance  # a row, or its lower bound
