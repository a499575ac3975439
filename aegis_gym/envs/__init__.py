"""Environments: SafeLIBERO (LIBERO/robosuite) and a pure-numpy toy world, plus the data-pack loader."""

import logging

from aegis_gym.envs.datapack import list_scenarios, read_init_states, resolve_data_root

# ``import mujoco`` with MUJOCO_GL set imports PyOpenGL, which logs at INFO that it has no
# OpenGL_accelerate: not actionable, so it is kept out of INFO-level logs (see libero_compat.quiet_imports).
logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)

__all__ = ["list_scenarios", "read_init_states", "resolve_data_root"]
