"""Clean output: importing, building, stepping and dropping a SafeLIBERO env prints nothing of its own."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

SCRIPT = '''
import logging, sys
sys.modules["robosuite.macros_private"] = None  # as on a fresh install: no private macro file
logging.basicConfig(level=logging.INFO)  # as Hydra's job logging does: INFO records reach stderr
import gymnasium as gym
import numpy as np
import aegis_gym

def episode():
    env = gym.make(aegis_gym.SAFELIBERO_ID, suite="spatial", task=0, level="I", cameras=("agentview",),
                   camera_size=16)
    env.reset(options={"episode": 0})
    env.step(np.zeros(7))
    env.unwrapped.scene.camera_frame("agentview")  # imports robosuite.utils.camera_utils (robosuite.wrappers)
    print("stepped")
    raise RuntimeError("left open")  # the env stays alive in this frame until the interpreter exits

episode()
'''
NOISE = ("No private macro file", "private macro file", "make sure gym is installed", "OpenGL.acceleratesupport",
         "OpenGL_accelerate", "EGLError", "Exception ignored", "Warning", "WARNING")


@pytest.mark.slow
@pytest.mark.ci
def test_import_build_step_and_exit_print_only_what_the_script_prints():
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MUJOCO_GL": "egl"})
    assert done.returncode == 1, done.stderr
    assert done.stdout == "stepped\n"
    assert done.stderr.count("Traceback") == 1 and done.stderr.rstrip().endswith("RuntimeError: left open")
    for noise in NOISE:
        assert noise not in done.stdout + done.stderr, f"{noise!r} in\n{done.stderr}"
