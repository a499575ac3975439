"""Shared test setup: headless rendering and the SafeLIBERO data pack location."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
_SIBLING_PACK = Path(__file__).resolve().parents[1].parent / "shared" / "safelibero"
if "AEGIS_SAFELIBERO_ROOT" not in os.environ and _SIBLING_PACK.is_dir():
    # Developer convenience: the workspace keeps the pack beside the checkout. CI sets the variable.
    os.environ["AEGIS_SAFELIBERO_ROOT"] = str(_SIBLING_PACK)


@pytest.fixture(scope="session")
def safelibero_root() -> Path:
    from aegis_gym.envs.datapack import resolve_data_root

    return resolve_data_root()
