"""Resets: the post-wait cache (keys, storage) and fast resets equal to robosuite's, bit for bit."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import aegis_gym
from aegis_gym.envs import reset_cache
from aegis_gym.envs.reset_cache import PostWaitCache, PostWaitState, post_wait_key

ACTION = np.array([0.4, 0.2, -0.3, 0.1, 0.0, 0.2, 0.5])


def _entry(seed: int) -> PostWaitState:
    rng = np.random.default_rng(seed)
    return PostWaitState(rng.normal(size=183), rng.normal(size=3), rng.normal(size=(3, 3)), rng.normal(size=2))


def _key(**change) -> str:
    parts = dict(scenario=("spatial", 2, "II"), episode=7, init_row=np.arange(183.0), wait_steps=20, model="m", code="c")
    parts.update(change)
    return post_wait_key(**parts)


def test_the_key_changes_with_everything_the_wait_depends_on():
    base = _key()
    assert _key() == base and len(base) == 64
    changed = [
        _key(scenario=("spatial", 2, "I")), _key(episode=8), _key(wait_steps=19), _key(model="m2"), _key(code="c2"),
        _key(init_row=np.arange(183.0) + 1e-12),
    ]
    assert len({base, *changed}) == len(changed) + 1


def test_disk_entries_round_trip_and_a_broken_file_is_a_miss(tmp_path):
    entry = _entry(0)
    PostWaitCache(tmp_path).put("k", entry)
    assert [p.name for p in tmp_path.iterdir()] == ["k.npz"]  # no temporary file left behind
    loaded = PostWaitCache(tmp_path).get("k")  # a new cache (another process) reads it from disk
    for field in ("integration_state", "goal_pos", "goal_ori", "gripper_action"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(entry, field))
    (tmp_path / "broken.npz").write_bytes(b"half a file")
    assert PostWaitCache(tmp_path).get("broken") is None
    assert PostWaitCache(tmp_path).get("absent") is None
    memory = PostWaitCache()
    memory.put("k", entry)
    assert memory.get("k") is entry and memory.directory is None


def test_cache_settings(tmp_path, monkeypatch):
    monkeypatch.setenv(reset_cache.CACHE_DIR_VAR, str(tmp_path / "shared"))
    assert reset_cache.make_cache(True).directory == tmp_path / "shared"
    monkeypatch.delenv(reset_cache.CACHE_DIR_VAR)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert reset_cache.make_cache(True).directory == tmp_path / "xdg" / "aegis_gym" / "post_wait"
    assert reset_cache.make_cache(tmp_path).directory == tmp_path
    assert reset_cache.make_cache("memory").directory is None and reset_cache.make_cache(False) is None
    with pytest.raises(ValueError, match="post_wait_cache must be True, False, 'memory' or a directory, got 3"):
        reset_cache.make_cache(3)


def test_model_digest_sees_physics_changes():
    import mujoco

    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='0.1'/></body></worldbody></mujoco>")
    digest = reset_cache.model_digest(model)
    assert reset_cache.model_digest(model) == digest
    model.geom_friction[0, 0] += 0.1
    assert reset_cache.model_digest(model) != digest
    model.geom_friction[0, 0] -= 0.1
    model.opt.timestep = 0.001
    assert reset_cache.model_digest(model) != digest


def _env(**kwargs):
    return gym.make(aegis_gym.SAFELIBERO_ID, suite="spatial", task=2, level="II", cameras=("agentview",),
                    camera_size=32, **kwargs)


def _rollout(env, episodes: list[int], steps: int = 5):
    """Reset to each episode in turn (one step in between); the observations after the last reset."""
    for episode in episodes[:-1]:
        env.reset(options={"episode": episode})
        env.step(ACTION)
    obs, info = env.reset(options={"episode": episodes[-1]})
    return [obs] + [env.step(ACTION)[0] for _ in range(steps)], info


def _assert_identical(first, second):
    assert len(first) == len(second)
    for step, (a, b) in enumerate(zip(first, second)):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"step {step} {key}")


@pytest.mark.slow
@pytest.mark.ci
def test_fast_resets_and_cached_waits_equal_robosuite_resets(tmp_path):
    reference = _env(fast=False)
    fast = _env(post_wait_cache=tmp_path)
    try:
        expected, _ = _rollout(reference, [7])
        waits = []
        run_wait = fast.unwrapped._run_wait_steps
        fast.unwrapped._run_wait_steps = lambda: (waits.append(1), run_wait())[1]
        # after other episodes: the simulator is reset without robosuite's reset, the wait is run
        _assert_identical(_rollout(fast, [3, 7])[0], expected)
        assert len(waits) == 2
        # the same episode again: its post-wait state comes from the cache, the wait is not run
        _assert_identical(_rollout(fast, [7])[0], expected)
        assert len(waits) == 2
        assert len(list(tmp_path.glob("*.npz"))) == 2
    finally:
        reference.close()
        fast.close()
    # another env (another process alike) finds the states on disk
    other = _env(post_wait_cache=tmp_path)
    try:
        other.unwrapped.scene  # build
        other.unwrapped._run_wait_steps = lambda: pytest.fail("the wait ran despite a cached post-wait state")
        _assert_identical(_rollout(other, [7])[0], expected)
    finally:
        other.close()
