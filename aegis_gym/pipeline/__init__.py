"""The experiment pipeline: Hydra configs in ``conf/``, ``run(cfg)``, results, resume and reports.

``python run.py [overrides]`` runs an experiment (see docs/pipeline.md); ``aegis-gym report
RUN_DIR...`` merges run directories into one table. ``run`` is imported on first use, so
``python -m aegis_gym.pipeline.report`` does not load the runner.
"""

from __future__ import annotations

from typing import Any

__all__ = ["run"]


def __getattr__(name: str) -> Any:
    if name == "run":
        from aegis_gym.pipeline.runner import run

        return run
    raise AttributeError(f"module 'aegis_gym.pipeline' has no attribute {name!r}")
