"""Hydra callbacks of the pipeline (registered in ``conf/config.yaml`` under ``hydra.callbacks``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from aegis_gym.pipeline.report import load_runs, write_report


class MultirunReport(Callback):
    """After a multirun, merge its jobs into ``<sweep dir>/report/`` and print the table.

    ``python run.py -m +filter=aegis,aegis_t`` thus ends with one table comparing the jobs side
    by side (the same files ``aegis-gym report <sweep dir>`` writes). Hydra calls
    :meth:`on_multirun_end` on the submitting machine once every job has returned, so with the
    Slurm launcher it runs after the whole job array.
    """

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        try:
            records, traces = load_runs([sweep_dir])
        except FileNotFoundError:
            print(f"multirun report: no episodes.jsonl under {sweep_dir}", flush=True)
            return
        plots = bool(OmegaConf.select(config, "output.plots", default=True))
        _, paths = write_report(records, sweep_dir / "report", traces, plots=plots)
        print(f"multirun report ({len(records)} episodes): {paths['table_md']}", flush=True)
        print(paths["table_md"].read_text(encoding="utf-8"), end="", flush=True)
