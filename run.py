"""Run an aegis_gym experiment: ``python run.py [group=option ...] [key=value ...]``.

``python run.py --help`` lists the config groups and presets; docs/pipeline.md explains them.
"""

from __future__ import annotations

import os
import sys

import hydra
from omegaconf import DictConfig


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from aegis_gym.pipeline import run

    try:
        run(cfg)
    except BrokenPipeError:  # the reader of stdout left (`python run.py | head`): the run's files are complete
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the exit's flush must not fail again


if __name__ == "__main__":
    main()
