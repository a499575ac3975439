"""ObstacleGroundingWrapper and EllipsoidFitWrapper on an analytic fake scene."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from aegis_gym.geometry import Ellipsoid
from aegis_gym.perception import Identification, VLMClient
from aegis_gym.wrappers import perception as perception_wrappers
from aegis_gym.wrappers.perception import EllipsoidFitWrapper, ObstacleGroundingWrapper
from perception_fakes import FakeChatServer, FakeSceneEnv, chat_reply

MUG = "red_coffee_mug_obstacle_1"
MUG_CENTER = np.array([0.1, 0.0, 0.05])
MUG_RADIUS = 0.04
ACTION = np.array([0.5, -0.5, 0.0, 0.0, 0.0, 0.0, -1.0], dtype=np.float32)
GROUNDING_TYPES = {
    "status": str,
    "reason": str,
    "obstacle_name": str,
    "identify": str,
    "ground": str,
    "n_points": int,
    "stage_counts": dict,
    "time_ms": float,
    "updated_at_step": int,
    "obstacle_set": str,
    "members": tuple,
    "member_roles": tuple,
    "member_points": tuple,
    "carried": dict,
}
ELLIPSOID_SHAPES = {"ee_center": (3,), "ee_rotation": (3, 3), "ee_semi_axes": (3,)}


class StubVLM(VLMClient):
    """A VLM client that answers from a list and records what it was asked."""

    def __init__(self, *answers: Identification) -> None:
        super().__init__("http://127.0.0.1:9/v1", "stub")
        self.answers = list(answers)
        self.calls: list[tuple[str, tuple[int, ...], list[str]]] = []

    def identify(self, instruction, rgb, preferred_names=()):
        self.calls.append((instruction, rgb.shape, list(preferred_names)))
        return self.answers.pop(0)


def check_grounding(env: gym.Env, grounding: dict) -> None:
    assert set(grounding) == set(GROUNDING_TYPES)
    for key, kind in GROUNDING_TYPES.items():
        assert type(grounding[key]) is kind, key
    points = env.get_wrapper_attr("points")
    assert points.dtype == np.float64 and points.shape == (grounding["n_points"], 3) and not points.flags.writeable
    assert list(grounding["stage_counts"]) == ["raw", "workspace", "voxel", "nearest", "dbscan"]
    assert grounding["status"] in ("ok", "empty", "fallback")


def check_ellipsoids(ellipsoids: dict, slots: int = 1) -> None:
    k = ellipsoids["count"]
    assert type(k) is int and 0 <= k <= slots and type(ellipsoids["fit_ms"]) is float
    obstacle_shapes = {"center": (slots, 3), "rotation": (slots, 3, 3), "semi_axes": (slots, 3)}
    for key, shape in {**obstacle_shapes, **ELLIPSOID_SHAPES}.items():
        assert ellipsoids[key].dtype == np.float64 and ellipsoids[key].shape == shape, key
    for key in obstacle_shapes:
        assert np.all(np.isfinite(ellipsoids[key][:k])) and np.all(np.isnan(ellipsoids[key][k:])), key


def test_oracle_segmentation_grounds_the_mug_on_every_step():
    base = FakeSceneEnv()
    env = ObstacleGroundingWrapper(base)
    assert env.observation_space is base.observation_space and env.action_space is base.action_space
    _, info = env.reset(seed=0)
    grounding = info["grounding"]
    check_grounding(env, grounding)
    assert (grounding["status"], grounding["reason"], grounding["obstacle_name"]) == ("ok", "", MUG)
    assert (grounding["identify"], grounding["ground"], grounding["updated_at_step"]) == ("oracle", "segmentation", 0)
    counts = grounding["stage_counts"]
    assert counts["raw"] > 500 and counts["workspace"] == counts["voxel"] == counts["raw"]
    assert counts["nearest"] == int(np.ceil(0.8 * counts["raw"])) and counts["dbscan"] == grounding["n_points"]
    points = env.points
    np.testing.assert_allclose(np.linalg.norm(points - MUG_CENTER, axis=1), MUG_RADIUS, atol=1e-9)
    assert grounding["time_ms"] > 0.0
    rendered = base.scene.frames_rendered
    for step in range(1, 4):
        _, _, _, _, info = env.step(ACTION)
        check_grounding(env, info["grounding"])
        np.testing.assert_array_equal(info["received_action"], ACTION)  # actions pass through
        assert info["grounding"]["updated_at_step"] == 0
        assert env.points is points  # the same cloud until the next grounding
    assert base.scene.frames_rendered == rendered  # no re-rendering without update_every
    assert "points" not in info["grounding"]  # (n, 3) varies per scene: vector envs could not batch it


def test_points_are_replaced_when_regrounding_and_reachable_through_the_stack():
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv(), update_every=2, cameras=("agentview",)))
    assert env.get_wrapper_attr("points").shape == (0, 3)  # before the first reset
    env.reset()
    first = env.get_wrapper_attr("points")
    env.step(ACTION)
    assert env.get_wrapper_attr("points") is first
    env.step(ACTION)
    second = env.get_wrapper_attr("points")
    assert second is not first and not second.flags.writeable
    np.testing.assert_array_equal(second, first)  # the fake scene is static: the same cloud again


def test_update_every_regrounds_on_schedule():
    base = FakeSceneEnv()
    env = ObstacleGroundingWrapper(base, update_every=3, cameras=("agentview",))
    _, info = env.reset()
    updated = []
    for _ in range(7):
        _, _, _, _, info = env.step(ACTION)
        updated.append(info["grounding"]["updated_at_step"])
    assert updated == [0, 0, 3, 3, 3, 6, 6]
    assert base.scene.frames_rendered == 3  # reset + steps 3 and 6, one camera each
    env.reset()
    assert env.step(ACTION)[-1]["grounding"]["updated_at_step"] == 0  # the count restarts


def test_ellipsoid_fit_encloses_the_points_and_attaches_the_ee():
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv()))
    _, info = env.reset()
    ellipsoids = info["ellipsoids"]
    check_ellipsoids(ellipsoids)
    assert ellipsoids["count"] == 1
    points = env.get_wrapper_attr("points")
    local = ((points - ellipsoids["center"][0]) @ ellipsoids["rotation"][0]) / ellipsoids["semi_axes"][0]
    assert np.max(np.sum(local**2, axis=1)) <= 1.0 + 1e-9  # the MVEE contains every grounded point
    assert np.linalg.norm(ellipsoids["center"][0] - MUG_CENTER) < 0.02  # visible caps only: biased upward
    # EE at (-0.2, 0, 0.3) pointing down (quat xyzw (1, 0, 0, 0)): the -0.08 z offset goes up
    np.testing.assert_allclose(ellipsoids["ee_center"], [-0.2, 0.0, 0.38], atol=1e-12)
    np.testing.assert_allclose(ellipsoids["ee_rotation"], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(ellipsoids["ee_semi_axes"], [0.06, 0.12, 0.11])
    _, _, _, _, info = env.step(ACTION)
    check_ellipsoids(info["ellipsoids"])
    np.testing.assert_allclose(info["ellipsoids"]["ee_center"], [-0.195, -0.005, 0.38], atol=1e-12)
    np.testing.assert_array_equal(info["ellipsoids"]["center"], ellipsoids["center"])
    assert info["ellipsoids"]["center"] is not ellipsoids["center"]  # fresh arrays every step


def test_max_obstacles_fixes_the_slots_and_fills_the_unused_ones_with_nan():
    single = EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv()))
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv()), max_obstacles=3)
    _, info = env.reset()
    ellipsoids = info["ellipsoids"]
    check_ellipsoids(ellipsoids, slots=3)
    assert ellipsoids["count"] == 1
    _, one = single.reset()
    for key in ("center", "rotation", "semi_axes"):
        np.testing.assert_array_equal(ellipsoids[key][:1], one["ellipsoids"][key])
    _, _, _, _, info = env.step(ACTION)
    check_ellipsoids(info["ellipsoids"], slots=3)
    assert env._saved_kwargs["max_obstacles"] == 3


def test_obstacle_pieces_fill_one_slot_each_and_cover_the_grounded_cloud():
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv()), max_obstacles=3, obstacle_pieces=2)
    _, info = env.reset()
    ellipsoids = info["ellipsoids"]
    check_ellipsoids(ellipsoids, slots=3)
    assert ellipsoids["count"] == 2 and ellipsoids["names"] == (MUG, MUG, "")
    assert ellipsoids["roles"][:2] == ("obstacle", "obstacle")
    points = env.get_wrapper_attr("points")
    inside = np.zeros(len(points), dtype=bool)
    for row in range(2):
        piece = Ellipsoid(ellipsoids["center"][row], ellipsoids["rotation"][row], ellipsoids["semi_axes"][row])
        inside |= piece.contains(points)
    assert inside.all()
    assert env._saved_kwargs["obstacle_pieces"] == 2
    with pytest.raises(ValueError, match=r"1 obstacles \(red_coffee_mug_obstacle_1\) fitted as 2 ellipsoids "
                                         r"\(obstacle_pieces=2\).*max_obstacles=1"):
        EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv()), obstacle_pieces=2).reset()
    for name in ("obstacle_pieces", "link_pieces", "gripper_pieces"):
        with pytest.raises(ValueError, match=f"{name} must be an integer >= 1; got 0"):
            EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv()), **{name: 0})


def test_fit_runs_only_when_grounding_updates(monkeypatch):
    calls = []
    real_fit = perception_wrappers.fit_mvee_pieces
    monkeypatch.setattr(perception_wrappers, "fit_mvee_pieces",
                        lambda points, pieces, **kw: calls.append(len(points)) or real_fit(points, pieces, **kw))
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv(), update_every=4, cameras=("agentview",)))
    ids = [env.reset()[1]["ellipsoids"]["fit_id"]]
    for _ in range(9):
        ids.append(env.step(ACTION)[-1]["ellipsoids"]["fit_id"])
    assert len(calls) == 3  # reset, step 4, step 8
    # the fit_id names each refit (what CBFActionWrapper compares instead of the rows)
    assert [ids.index(fit_id) for fit_id in ids] == [0] * 4 + [4] * 4 + [8] * 2 and all(type(i) is int for i in ids)
    assert env.reset()[1]["ellipsoids"]["fit_id"] not in ids
    assert len(calls) == 4  # a new episode always refits


@pytest.mark.parametrize(
    ("instruction", "semi_axes"),
    [
        ("pick up the milk and place it in the basket", [0.06, 0.12, 0.2]),
        ("put both the alphabet soup and the cream cheese box in the basket", [0.06, 0.12, 0.2]),
        ("pick up the orange juice and place it in the basket", [0.06, 0.12, 0.2]),
        ("pick up the bbq sauce and place it in the basket", [0.06, 0.12, 0.11]),
    ],
)
def test_tall_object_ee_variant(instruction, semi_axes):
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv(instruction=instruction)))
    _, info = env.reset()
    np.testing.assert_allclose(info["ellipsoids"]["ee_semi_axes"], semi_axes)


def test_fit_wrapper_without_grounding_says_what_to_add():
    env = EllipsoidFitWrapper(FakeSceneEnv())
    with pytest.raises(RuntimeError, match=r"EllipsoidFitWrapper needs info\['grounding'\].*put ObstacleGroundingWrapper inside"):
        env.reset()


class GroundingInfoOnly(gym.Wrapper):
    """Writes an ``info["grounding"]`` but has no ``clouds``: not a grounding layer."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info["grounding"] = {"updated_at_step": 0}
        return obs, info


def test_fit_wrapper_over_a_producer_without_clouds_says_what_to_add():
    env = EllipsoidFitWrapper(GroundingInfoOnly(FakeSceneEnv()))
    message = r"reads the grounding's 'clouds' from a wrapper inside it, and no wrapper inside it has one"
    with pytest.raises(RuntimeError, match=message):
        env.reset()


def test_vlm_identification_through_a_real_http_round_trip():
    with FakeChatServer([(200, chat_reply("<|begin_of_box|>red mug<|end_of_box|>"), 0.0)]) as server:
        vlm = {"base_url": server.base_url, "model": "glm-4.5v", "max_retries": 0, "api_key_env": ""}
        env = ObstacleGroundingWrapper(FakeSceneEnv(), identify="vlm", vlm=vlm, preferred_names={"default": ["red mug"]})
        _, info = env.reset()
    grounding = info["grounding"]
    assert (grounding["status"], grounding["obstacle_name"], grounding["identify"]) == ("ok", "red mug", "vlm")
    assert grounding["n_points"] > 400
    (request,) = server.requests
    assert "put the bowl on the plate" in request["json"]["messages"][0]["content"][0]["text"]


def test_vlm_gets_the_suite_preferred_names_and_the_agentview_image():
    vlm = StubVLM(Identification("red mug", "ok"))
    preferred = {"default": ["red mug", "blue moka pot"], "spatial_extra": ["black bowl"], "long_extra": ["binder"]}
    ObstacleGroundingWrapper(FakeSceneEnv(), identify="vlm", vlm=vlm, preferred_names=preferred).reset()
    assert vlm.calls == [("put the bowl on the plate", (96, 96, 3), ["red mug", "blue moka pot", "black bowl"])]


def test_vlm_down_falls_back_to_the_oracle_and_says_why():
    vlm = StubVLM(Identification("", "fallback", "cannot reach http://127.0.0.1:9/v1/chat/completions: ConnectionError"))
    env = ObstacleGroundingWrapper(FakeSceneEnv(), identify="vlm", vlm=vlm, preferred_names=[])
    _, info = env.reset()
    grounding = info["grounding"]
    check_grounding(env, grounding)
    assert (grounding["status"], grounding["obstacle_name"]) == ("fallback", MUG)
    assert grounding["reason"] == (
        "vlm: cannot reach http://127.0.0.1:9/v1/chat/completions: ConnectionError; fell back to the oracle obstacle"
    )
    assert grounding["n_points"] > 400


def test_vlm_down_with_no_fallback_gives_an_empty_cloud_and_no_ellipsoid():
    vlm = StubVLM(Identification("", "fallback", "timeout after 30 s"))
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv(), identify="vlm", vlm=vlm, preferred_names=[], fallback="none"))
    _, info = env.reset()
    grounding = info["grounding"]
    check_grounding(env, grounding)
    assert (grounding["status"], grounding["n_points"], grounding["obstacle_name"]) == ("empty", 0, "")
    assert grounding["reason"] == "vlm: timeout after 30 s; no obstacle (fallback='none')"
    assert grounding["stage_counts"] == dict.fromkeys(["raw", "workspace", "voxel", "nearest", "dbscan"], 0)
    check_ellipsoids(info["ellipsoids"])
    assert info["ellipsoids"]["count"] == 0
    _, _, _, _, info = env.step(ACTION)
    check_grounding(env, info["grounding"])
    check_ellipsoids(info["ellipsoids"])


def test_vlm_name_matching_no_obstacle_falls_back():
    env = ObstacleGroundingWrapper(FakeSceneEnv(), identify="vlm", vlm=StubVLM(Identification("wooden plate", "ok")), preferred_names=[])
    _, info = env.reset()
    assert info["grounding"]["status"] == "fallback"
    assert info["grounding"]["reason"] == "'wooden plate' matches no obstacle in the scene; fell back to the oracle obstacle"
    assert info["grounding"]["obstacle_name"] == "wooden plate" and info["grounding"]["n_points"] > 400


def test_custom_identifier_of_an_unseen_obstacle_is_empty():
    env = ObstacleGroundingWrapper(FakeSceneEnv(), identify=lambda scene, info: "moka_pot_obstacle_1")
    _, info = env.reset()
    grounding = info["grounding"]
    assert (grounding["status"], grounding["identify"], grounding["n_points"]) == ("empty", "<lambda>", 0)
    assert grounding["reason"] == "no pixels of 'moka_pot_obstacle_1' in agentview, backview"


def test_failing_grounder_is_recorded_not_raised():
    def broken(scene, frame, name):
        raise RuntimeError("detector exploded")

    env = ObstacleGroundingWrapper(FakeSceneEnv(), ground=broken, cameras=("agentview",))
    _, info = env.reset()
    assert (info["grounding"]["status"], info["grounding"]["ground"]) == ("empty", "broken")
    assert info["grounding"]["reason"].startswith("ground failed on agentview: RuntimeError: detector exploded")


def test_dbscan_fallback_is_reported_as_fallback():
    env = ObstacleGroundingWrapper(FakeSceneEnv(), min_points=5000)
    _, info = env.reset()
    assert info["grounding"]["status"] == "fallback"
    assert info["grounding"]["reason"].startswith("dbscan skipped:")
    assert info["grounding"]["stage_counts"]["dbscan"] == info["grounding"]["stage_counts"]["nearest"]


def test_workspace_excludes_everything():
    base = FakeSceneEnv()
    base.scene.workspace_bounds = lambda: np.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])
    _, info = ObstacleGroundingWrapper(base).reset()
    assert info["grounding"]["status"] == "empty"
    assert info["grounding"]["reason"].startswith("all ") and info["grounding"]["reason"].endswith("outside the workspace bounds")


def test_constructor_errors():
    env = FakeSceneEnv()
    with pytest.raises(TypeError, match="ObstacleGroundingWrapper needs env.unwrapped.scene implementing"):
        ObstacleGroundingWrapper(gym.make("CartPole-v1"))
    with pytest.raises(TypeError, match="EllipsoidFitWrapper needs env.unwrapped.scene implementing"):
        EllipsoidFitWrapper(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match=r"identify must be one of \['oracle', 'vlm'\] or a callable, got 'gpt'"):
        ObstacleGroundingWrapper(env, identify="gpt")
    with pytest.raises(ValueError, match=r"ground must be one of \['segmentation', 'groundingdino'\]"):
        ObstacleGroundingWrapper(env, ground="sam")
    with pytest.raises(ValueError, match="cameras must be a non-empty sequence of distinct camera names"):
        ObstacleGroundingWrapper(env, cameras=("agentview", "agentview"))
    with pytest.raises(ValueError, match="update_every must be an int >= 0, got -1"):
        ObstacleGroundingWrapper(env, update_every=-1)
    with pytest.raises(ValueError, match=r"fallback must be one of \['oracle', 'none'\], got 'random'"):
        ObstacleGroundingWrapper(env, fallback="random")
    with pytest.raises(ValueError, match="identify='vlm' needs vlm=VLMClient"):
        ObstacleGroundingWrapper(env, identify="vlm")
    with pytest.raises(ValueError, match=r"keep_fraction must lie in \(0, 1\], got 1.5"):
        ObstacleGroundingWrapper(env, keep_fraction=1.5)
    with pytest.raises(ValueError, match=r"voxel_size \(or None\) must be a finite number > 0; got 0"):
        ObstacleGroundingWrapper(env, voxel_size=0)
    with pytest.raises(ValueError, match=r"ee_semi_axes must be 3 positive lengths, got \(0.1, -0.1, 0.1\)"):
        EllipsoidFitWrapper(env, ee_semi_axes=(0.1, -0.1, 0.1))
    with pytest.raises(ValueError, match="ee_offset must be 3 finite numbers"):
        EllipsoidFitWrapper(env, ee_offset=(0.0, 0.0))
    with pytest.raises(ValueError, match="min_points must be an integer >= 1; got 0"):
        EllipsoidFitWrapper(env, min_points=0)
    with pytest.raises(ValueError, match="max_obstacles must be an integer >= 1; got 0"):
        EllipsoidFitWrapper(env, max_obstacles=0)


def test_constructor_arguments_are_recorded():
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(FakeSceneEnv(), update_every=5), min_points=20)
    assert env._saved_kwargs["min_points"] == 20
    assert env.env._saved_kwargs["update_every"] == 5


def test_clearance_grows_every_obstacle_semi_axis_and_bad_values_are_refused():
    import aegis_gym

    plain = EllipsoidFitWrapper(ObstacleGroundingWrapper(gym.make(aegis_gym.TOY_ID)))
    grown = EllipsoidFitWrapper(ObstacleGroundingWrapper(gym.make(aegis_gym.TOY_ID)), clearance=0.01)
    before, after = plain.reset(seed=3)[1]["ellipsoids"], grown.reset(seed=3)[1]["ellipsoids"]
    np.testing.assert_allclose(after["semi_axes"][0], before["semi_axes"][0] + 0.01)
    np.testing.assert_allclose(after["center"][0], before["center"][0])
    for bad in (-0.01, np.inf, True, "1cm"):
        with pytest.raises(ValueError, match="clearance must be a finite number >= 0"):
            EllipsoidFitWrapper(ObstacleGroundingWrapper(gym.make(aegis_gym.TOY_ID)), clearance=bad)


def test_the_collision_mesh_gripper_encloses_the_grippers_points_and_follows_the_pose():
    import aegis_gym

    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(gym.make(aegis_gym.TOY_ID)), gripper_geometry="collision_mesh")
    _, info = env.reset(seed=1)
    scene = env.unwrapped.scene
    for _ in range(3):
        gripper = Ellipsoid(info["ellipsoids"]["ee_center"], info["ellipsoids"]["ee_rotation"],
                            info["ellipsoids"]["ee_semi_axes"])
        assert gripper.contains(scene.gripper_points() + 1e-9 * (gripper.center - scene.gripper_points())).all()
        np.testing.assert_allclose(info["ellipsoids"]["protected_center"][0], gripper.center)
        _, _, _, _, info = env.step(np.array([0.3, -0.2, 0.1, 0.2, 0.0, 0.1, -1.0]))
    with pytest.raises(ValueError, match="gripper_geometry must be one of"):
        EllipsoidFitWrapper(ObstacleGroundingWrapper(gym.make(aegis_gym.TOY_ID)), gripper_geometry="mesh")


def test_gripper_parts_are_pieces_posed_by_their_body_and_cover_it(monkeypatch):
    import aegis_gym

    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(gym.make(aegis_gym.TOY_ID)), gripper_geometry="parts",
                              gripper_pieces=2)
    _, info = env.reset(seed=1)
    scene = env.unwrapped.scene
    assert info["ellipsoids"]["protected_names"] == ("gripper#0", "gripper#1")  # the toy's one part, 2 pieces
    assert info["ellipsoids"]["protected_twist"] == ("ee", "ee")
    for _ in range(3):
        slots = info["ellipsoids"]
        points = scene.gripper_points()
        inside = np.zeros(len(points), dtype=bool)
        for row in range(2):
            piece = Ellipsoid(slots["protected_center"][row], slots["protected_rotation"][row],
                              slots["protected_semi_axes"][row])
            inside |= piece.contains(points + 1e-9 * (piece.center - points))
        assert inside.all()
        np.testing.assert_allclose(slots["ee_center"], slots["protected_center"][0])  # the gripper fields: part 0
        _, _, _, _, info = env.step(np.array([0.3, -0.2, 0.1, 0.2, 0.0, 0.1, -1.0]))
    toy = gym.make(aegis_gym.TOY_ID)
    monkeypatch.setattr(toy.unwrapped.scene, "gripper_part_points", None)  # a scene without parts: refused by name
    with pytest.raises(TypeError, match=r"gripper_geometry='parts' needs scene.gripper_part_points\(\)"):
        EllipsoidFitWrapper(ObstacleGroundingWrapper(toy), gripper_geometry="parts")


class GraspingToy:
    """Builds toy envs whose gripper closes on "obstacle_0" (fingers stop 8 mm apart) and whose
    held-object geometry is ``points``: the carried-object path without a simulator. With
    ``touch_after`` both fingers touch the object only from that many close steps on (one
    finger presses a rim first)."""

    @staticmethod
    def make(points: np.ndarray, touch_after: int = 0) -> gym.Env:
        from aegis_gym.envs.toy import ToyEllipsoidEnv

        class Toy(ToyEllipsoidEnv):
            closed_steps = 0

            def step(self, action):
                obs, reward, terminated, truncated, info = super().step(action)
                if action[6] > 0:
                    self.closed_steps += 1
                    self._gripper = np.array([0.004, -0.004])
                    obs["robot0_gripper_qpos"] = self._gripper.copy()
                return obs, reward, terminated, truncated, info

            def held_object(self):
                return "obstacle_0" if self._gripper[0] < 0.01 and self.closed_steps >= touch_after else ""

            def object_points(self, name):
                return points

        return Toy(level="II")


@pytest.mark.parametrize(("count", "status"), [(3, "too_few_points"), (40, "held")])
def test_a_grasp_captures_the_held_objects_geometry_or_reports_too_few_points(count, status):
    rng = np.random.default_rng(0)
    points = rng.normal(scale=0.02, size=(count, 3)) + [0.1, 0.0, 0.1]
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(GraspingToy.make(points), carried_object=True),
                              protect=("gripper", "carried_object"))
    _, info = env.reset(seed=0)
    assert info["grounding"]["carried"] == {"status": "none", "name": "", "n_points": 0, "since_step": -1, "reason": ""}
    close = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    for _ in range(4):  # closing, then the fingers stand still: the grasp is detected
        _, _, _, _, info = env.step(close)
    carried = info["grounding"]["carried"]
    assert (carried["status"], carried["name"], carried["n_points"]) == (status, "obstacle_0", count)
    assert info["ellipsoids"]["protected_active"].tolist() == [True, status == "held"]
    if status == "held":
        from aegis_gym.geometry import Ellipsoid

        slot = info["ellipsoids"]
        held = Ellipsoid(slot["protected_center"][1], slot["protected_rotation"][1], slot["protected_semi_axes"][1])
        assert held.contains(points + 1e-9 * (held.center - points)).all()  # the geometry is enclosed
    _, _, _, _, info = env.step(-close)  # opening releases it
    assert info["grounding"]["carried"]["status"] == "none" and not info["ellipsoids"]["protected_active"][1]


def test_a_grasp_is_captured_once_both_fingers_touch_the_object_and_not_before_the_fingers_move():
    points = np.random.default_rng(1).normal(scale=0.02, size=(40, 3)) + [0.1, 0.0, 0.1]
    env = EllipsoidFitWrapper(ObstacleGroundingWrapper(GraspingToy.make(points, touch_after=6), carried_object=True),
                              protect=("gripper", "carried_object"))
    env.reset(seed=0)
    close = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    statuses = []
    for _ in range(7):
        _, _, _, _, info = env.step(close)
        statuses.append((info["grounding"]["carried"]["status"], info["grounding"]["carried"]["since_step"]))
    # the fingers stop at the first close step, and a grasp needs two more still steps of the close: step 3; until the
    # 6th close step only one finger touches the object, then the next try finds the held body
    assert statuses == [("none", -1), ("none", -1), ("no_object", 3), ("no_object", 3), ("no_object", 3),
                        ("held", 6), ("held", 6)]
    assert info["ellipsoids"]["protected_active"].tolist() == [True, True]



def test_carried_clearance_grows_the_carried_objects_semi_axes_and_bad_values_are_refused():
    import aegis_gym

    points = np.random.default_rng(2).normal(scale=0.02, size=(40, 3)) + [0.1, 0.0, 0.1]
    close = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    slots = []
    for carried_clearance in (0.0, 0.01):
        env = EllipsoidFitWrapper(ObstacleGroundingWrapper(GraspingToy.make(points), carried_object=True),
                                  protect=("gripper", "carried_object"), carried_clearance=carried_clearance)
        env.reset(seed=0)
        for _ in range(4):
            _, _, _, _, info = env.step(close)
        assert info["grounding"]["carried"]["status"] == "held"
        slots.append(info["ellipsoids"])
    np.testing.assert_allclose(slots[1]["protected_semi_axes"][1], slots[0]["protected_semi_axes"][1] + 0.01, atol=1e-15)
    np.testing.assert_array_equal(slots[1]["protected_center"][1], slots[0]["protected_center"][1])
    np.testing.assert_array_equal(slots[1]["protected_semi_axes"][0], slots[0]["protected_semi_axes"][0])  # gripper
    with pytest.raises(ValueError, match="carried_clearance must be a finite number >= 0"):
        EllipsoidFitWrapper(ObstacleGroundingWrapper(gym.make(aegis_gym.TOY_ID)), carried_clearance=-0.01)
