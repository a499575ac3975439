"""Experiment loggers (``logger=none`` | ``logger=wandb``): per-episode metrics and the final table."""

from __future__ import annotations

from typing import Any

from aegis_gym.errors import ConfigError
from aegis_gym.pipeline.summary import RunningRates, table_rows

EPISODE_METRICS = (
    "success", "steps", "collided_displacement", "collided_contact", "h_min", "intervention_count",
    "wall_s", "policy_ms", "filter_us",
)


class NullLogger:
    """Logs nothing (``logger=none``)."""

    def start(self, config: dict[str, Any], run_dir: str) -> None:
        """Open the logging run with the resolved config."""

    def log_episode(self, record: dict[str, Any]) -> None:
        """Log one finished episode."""

    def log_summary(self, summary: dict[str, Any]) -> None:
        """Log the final table."""

    def close(self) -> None:
        """Finish the logging run."""


class WandbLogger(NullLogger):
    """Weights & Biases: one W&B run per pipeline job (``logger=wandb``).

    Per episode, the scalar outcome (``success``, ``steps``, collisions, ``h_min``, timings) and
    running ``CAR``/``TSR``; at the end, the paper-layout table as a ``wandb.Table`` and the
    averages in the run summary. ``WANDB_MODE=offline`` logs without network.

    Args:
        project: W&B project.
        entity: W&B entity (team/user); ``None`` = the default.
        mode: ``"online"``, ``"offline"``, ``"disabled"`` or ``None`` (= ``$WANDB_MODE`` or online).
        tags: run tags.
        group: run group (e.g. the experiment name, so a multirun's jobs group together).
    """

    def __init__(
        self, project: str = "aegis_gym", entity: str | None = None, mode: str | None = None,
        tags: list[str] | tuple[str, ...] = (), group: str | None = None,
    ) -> None:
        if mode not in (None, "online", "offline", "disabled"):
            raise ConfigError(f"logger.mode must be online, offline, disabled or null, got {mode!r}")
        self.project, self.entity, self.mode, self.tags, self.group = project, entity, mode, list(tags), group
        self._run: Any = None
        self._rates = RunningRates()

    def start(self, config: dict[str, Any], run_dir: str) -> None:
        try:
            import wandb
        except ImportError as error:
            raise ImportError("logger=wandb needs wandb: pip install 'aegis_gym[wandb]'") from error
        self._run = wandb.init(
            project=self.project, entity=self.entity, mode=self.mode, tags=self.tags, group=self.group,
            config=config, dir=run_dir, reinit=True,
        )

    def log_episode(self, record: dict[str, Any]) -> None:
        metrics = {k: record[k] for k in EPISODE_METRICS if record.get(k) is not None}
        metrics["ok"] = record["status"] == "ok"
        self._rates.add(record)
        if self._rates.ok:
            metrics |= {"CAR": self._rates.car, "TSR": self._rates.tsr}
        self._run.log(metrics)

    def log_summary(self, summary: dict[str, Any]) -> None:
        import wandb

        header, rows = table_rows(summary)
        self._run.log({"table": wandb.Table(columns=header, data=rows)})
        for method in summary["methods"]:
            average = method["cells"]["I+II"]["avg"]
            for metric in ("CAR", "TSR", "ETS"):
                self._run.summary[f"{method['policy']}/{method['filter']}/{metric}"] = average[metric]

    def close(self) -> None:
        if self._run is not None:
            self._run.finish()
            self._run = None
