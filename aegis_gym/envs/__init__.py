"""Environments: SafeLIBERO (LIBERO/robosuite) and a pure-numpy toy world, plus the data-pack loader."""

from aegis_gym.envs.datapack import list_scenarios, read_init_states, resolve_data_root

__all__ = ["list_scenarios", "read_init_states", "resolve_data_root"]
