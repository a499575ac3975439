"""Zero and random policies, and the policy registry."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

import aegis_gym.policies as policies
from aegis_gym.policies import Policy, make_policy, policy_class, policy_names, register_policy
from aegis_gym.policies.simple import RandomPolicy, ZeroPolicy


def test_zero_policy_holds_still_with_the_gripper_open():
    policy = ZeroPolicy()
    policy.reset({})
    for _ in range(3):
        action = policy.act({}, {})
        assert action.shape == (7,) and action.tolist() == [0.0] * 6 + [-1.0]
    policy.close()
    policy.close()


def test_random_policy_is_reproducible_bounded_and_reseedable():
    a, b = RandomPolicy(seed=11, scale=0.3), RandomPolicy(seed=11, scale=0.3)
    first = np.array([a.act({}, {}) for _ in range(200)])
    np.testing.assert_array_equal(first, np.array([b.act({}, {}) for _ in range(200)]))
    assert first.shape == (200, 7)
    assert np.abs(first[:, :6]).max() <= 0.3 and np.abs(first[:, :6]).max() > 0.25
    assert (first[:, 6] == -1.0).all()
    assert abs(first[:, :6].mean()) < 0.03
    assert not np.array_equal(first[:5], np.array([RandomPolicy(seed=12, scale=0.3).act({}, {}) for _ in range(5)]))
    a.reseed(11)
    np.testing.assert_array_equal(np.array([a.act({}, {}) for _ in range(200)]), first)


def test_random_policy_gripper_fixed_or_random_sign():
    closed = RandomPolicy(seed=0, gripper=1.0)
    assert {closed.act({}, {})[6] for _ in range(20)} == {1.0}
    policy = RandomPolicy(seed=0, gripper=None)
    grippers = np.array([policy.act({}, {})[6] for _ in range(400)])
    assert set(grippers.tolist()) == {-1.0, 1.0}
    assert 0.4 < (grippers > 0).mean() < 0.6


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"scale": 0.0}, r"scale must be a finite number in \(0.0, 1.0\]; got 0.0"),
        ({"scale": 1.5}, r"scale must be a finite number in \(0.0, 1.0\]; got 1.5"),
        ({"gripper": 2.0}, r"gripper must be a finite number in \[-1.0, 1.0\]; got 2.0"),
        ({"scale": True}, r"scale must be a finite number in \(0.0, 1.0\]; got True"),
        ({"seed": 1.5}, r"seed must be an integer >= 0; got 1.5"),
    ],
)
def test_random_policy_rejects_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RandomPolicy(**kwargs)


def test_registry_names_and_unknown_name_error():
    assert policy_names() == ["openvla_oft", "pi05", "random", "scripted", "zero"]
    message = r"^unknown policy 'pi0'; valid names: openvla_oft, pi05, random, scripted, zero$"
    with pytest.raises(ValueError, match=message):
        make_policy("pi0")


@pytest.mark.parametrize("name", policy_names())
def test_every_registered_name_resolves_to_a_policy_class(name):
    module = policies._REGISTRY[name].partition(":")[0]
    if name == "scripted" and importlib.util.find_spec(module) is None:
        pytest.skip("aegis_gym.policies.scripted is not written yet")
    cls = policy_class(name)
    assert isinstance(cls, type) and issubclass(cls, Policy)


@pytest.mark.parametrize("name", ["zero", "random", "pi05", "openvla_oft"])
def test_make_policy_builds_without_a_server(name):
    policy = make_policy(name)
    assert isinstance(policy, Policy)
    policy.close()


def test_make_policy_passes_constructor_arguments():
    pi05 = make_policy("pi05", host="gpu-box", port=9000, replan_steps=4)
    oft = make_policy("openvla_oft", host="gpu-box", port=8778)
    assert (pi05.url, pi05.replan_steps) == ("ws://gpu-box:9000", 4)
    assert (oft.url, oft.replan_steps) == ("http://gpu-box:8778/act", 8)
    assert make_policy("random", seed=5, gripper=None).gripper is None


def test_register_policy(monkeypatch):
    monkeypatch.setattr(policies, "_REGISTRY", dict(policies._REGISTRY))
    register_policy("still", "aegis_gym.policies.simple:ZeroPolicy")
    assert isinstance(make_policy("still"), ZeroPolicy)
    message = "policy 'zero' is already registered as 'aegis_gym.policies.simple:ZeroPolicy'"
    with pytest.raises(ValueError, match=message):
        register_policy("zero", "aegis_gym.policies.simple:ZeroPolicy")
    with pytest.raises(ValueError, match="target must look like 'package.module:ClassName', got 'ZeroPolicy'"):
        register_policy("bare", "ZeroPolicy")


class StateOnly(Policy):
    def act(self, obs, info):
        return np.zeros(7)


def test_optional_hooks_are_declared_on_policy_with_safe_defaults():
    policy = StateOnly()
    assert policy.check_connection() is None
    assert policy.bind(object()) is None and policy.reseed(3) is None and policy.reset({}) is None
    assert policy.needs_images() is True  # the safe answer for a policy that does not say
    policy.close()
    policy.close()


@pytest.mark.parametrize("name", ["zero", "random", "scripted"])
def test_policies_without_image_inputs_never_ask_for_images(name):
    policy = make_policy(name)
    assert policy.needs_images() is False
    assert policy.check_connection() is None
