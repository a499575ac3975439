"""Render on demand (observation_images="on_request", request_images, info["images_rendered"]) in both envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import aegis_gym
from aegis_gym.envs.base import ObservationImages
from aegis_gym.envs.toy import ToyEllipsoidEnv

IMAGES = ("agentview_image", "agentview_depth", "backview_segmentation")


class RenderCounter:
    """Wraps a render function and counts its calls."""

    def __init__(self, owner, name: str) -> None:
        self.calls = 0
        function = getattr(owner, name)

        def counted(*args, **kwargs):
            self.calls += 1
            return function(*args, **kwargs)

        setattr(owner, name, counted)


def _toy(**kwargs) -> ToyEllipsoidEnv:
    return ToyEllipsoidEnv(cameras=("agentview", "backview"), camera_size=16, depth=True, segmentation=True, **kwargs)


def test_on_request_renders_only_the_requested_step_and_resets():
    lazy, eager = _toy(observation_images="on_request"), _toy()
    counter = RenderCounter(lazy, "_render")
    obs, info = lazy.reset(seed=3)
    expected, _ = eager.reset(seed=3)
    assert info["images_rendered"] is True and counter.calls == 2  # resets always render (two cameras)
    for key in expected:
        np.testing.assert_array_equal(obs[key], expected[key])
    for step in range(6):
        if step in (2, 3):
            lazy.request_images()
        action = lazy.nominal_action()
        calls = counter.calls
        obs, _, _, _, info = lazy.step(action)
        expected, *_ = eager.step(action)
        assert obs in lazy.observation_space
        if step in (2, 3):
            assert info["images_rendered"] is True and counter.calls == calls + 2
            for key in expected:
                np.testing.assert_array_equal(obs[key], expected[key], err_msg=key)
        else:  # physics only: no render call, zero images that cannot be written to
            assert info["images_rendered"] is False and counter.calls == calls
            for key in IMAGES:
                assert not obs[key].any() and not obs[key].flags.writeable
                assert obs[key].shape == expected[key].shape and obs[key].dtype == expected[key].dtype
            np.testing.assert_array_equal(obs["robot0_eef_pos"], expected["robot0_eef_pos"])
    lazy.request_images()
    lazy.reset(seed=3)  # a reset drops a pending request
    assert lazy.step(lazy.nominal_action())[4]["images_rendered"] is False


def test_every_step_mode_ignores_requests_and_no_cameras_means_no_images():
    eager = _toy()
    eager.reset(seed=0)
    eager.request_images()
    assert all(eager.step(np.zeros(7))[4]["images_rendered"] for _ in range(3))
    blind = ToyEllipsoidEnv(observation_images="on_request")
    _, info = blind.reset(seed=0)
    blind.request_images()
    assert info["images_rendered"] is False and blind.step(np.zeros(7))[4]["images_rendered"] is False
    with pytest.raises(ValueError, match=r"observation_images must be one of \['every_step', 'on_request'\]"):
        ToyEllipsoidEnv(observation_images="sometimes")
    with pytest.raises(ValueError, match="observation_images must be one of"):
        gym.make(aegis_gym.SAFELIBERO_ID, observation_images="never")


def test_observation_images_helper_blanks_follow_the_space():
    space = gym.spaces.Dict({
        "robot0_eef_pos": gym.spaces.Box(-1.0, 1.0, (3,)),
        "cam_depth": gym.spaces.Box(0.0, np.inf, (4, 5), np.float32),
        "cam_segmentation": gym.spaces.Box(-1, 9, (4, 5), np.int32),
    })
    images = ObservationImages("every_step", space)
    assert set(images.blank) == {"cam_depth", "cam_segmentation"} and images.has_images
    assert images.blank["cam_depth"].dtype == np.float32 and images.blank["cam_segmentation"].dtype == np.int32
    assert images.render_next_step() and images.render_next_step()


@pytest.mark.slow
@pytest.mark.ci
def test_safelibero_on_request_costs_physics_only_between_requests():
    kwargs = dict(suite="spatial", task=2, level="II", cameras=("agentview", "robot0_eye_in_hand"), camera_size=32,
                  depth=True)
    lazy = gym.make(aegis_gym.SAFELIBERO_ID, observation_images="on_request", **kwargs)
    eager = gym.make(aegis_gym.SAFELIBERO_ID, **kwargs)
    try:
        counter = RenderCounter(lazy.unwrapped.sim, "render")
        obs, info = lazy.reset(options={"episode": 7})
        expected, _ = eager.reset(options={"episode": 7})
        assert info["images_rendered"] is True and counter.calls == 2  # one RGB+depth render per camera
        np.testing.assert_array_equal(obs["agentview_image"], expected["agentview_image"])
        action = np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.1, 1.0])
        for step in range(5):
            if step == 3:
                lazy.unwrapped.request_images()
            calls = counter.calls
            obs, _, _, _, info = lazy.step(action)
            expected, _, _, _, expected_info = eager.step(action)
            assert obs in lazy.observation_space and expected_info["images_rendered"] is True
            np.testing.assert_array_equal(obs["robot0_eef_pos"], expected["robot0_eef_pos"])
            if step == 3:
                assert info["images_rendered"] is True and counter.calls == calls + 2
                for key in ("agentview_image", "agentview_depth", "robot0_eye_in_hand_image"):
                    np.testing.assert_array_equal(obs[key], expected[key], err_msg=key)
            else:
                assert info["images_rendered"] is False and counter.calls == calls
                assert not obs["agentview_image"].any() and not obs["robot0_eye_in_hand_depth"].any()
    finally:
        lazy.close()
        eager.close()
