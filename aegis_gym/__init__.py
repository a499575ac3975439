"""aegis_gym: SafeLIBERO as Gymnasium environments and the AEGIS safety constraint layer.

Importing the package registers the environments (no simulator is imported until one is made):

- ``aegis_gym/SafeLIBERO-v0``: the 32 SafeLIBERO scenarios on LIBERO/robosuite/MuJoCo.
- ``aegis_gym/ToyEllipsoid-v0``: a pure-numpy kinematic ellipsoid world implementing the same
  scene interface, for fast tests and as a template for users' own environments.
"""

from __future__ import annotations

import gymnasium as gym

__version__ = "0.1.0"

SAFELIBERO_ID = "aegis_gym/SafeLIBERO-v0"
TOY_ID = "aegis_gym/ToyEllipsoid-v0"


def _register() -> None:
    registry = gym.envs.registration.registry
    if SAFELIBERO_ID not in registry:
        gym.register(id=SAFELIBERO_ID, entry_point="aegis_gym.envs.safelibero:SafeLiberoEnv", disable_env_checker=True)
    if TOY_ID not in registry:
        gym.register(id=TOY_ID, entry_point="aegis_gym.envs.toy:ToyEllipsoidEnv", disable_env_checker=True)


_register()


def __getattr__(name: str):
    if name == "make_safe_env":
        from aegis_gym.wrappers.stack import make_safe_env

        return make_safe_env
    raise AttributeError(f"module 'aegis_gym' has no attribute {name!r}")
