"""Run an aegis_gym experiment: ``python run.py [group=option ...] [key=value ...]``.

``python run.py --help`` lists the config groups and presets; docs/pipeline.md explains them.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from aegis_gym.pipeline import run

    run(cfg)


if __name__ == "__main__":
    main()
