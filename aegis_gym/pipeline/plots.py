"""Figures of a run or a report (matplotlib, Agg backend: no display needed).

- ``h_traces.png``: the barrier value h over policy steps for the sampled episodes, with the zero
  line (h ≥ 0 ⇔ the ellipsoids are apart), and the obstacle displacement with the 1 mm collision
  threshold below it.
- ``rates.png``: CAR and TSR bars per suite (and the average), one bar per method.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from aegis_gym.pipeline.summary import ALL_LEVELS, AVERAGE

DISPLACEMENT_THRESHOLD_M = 1e-3


def _pyplot():
    # matplotlib logs "generated new fontManager" at INFO the first time it runs on a machine, and the
    # main job's logging (Hydra's) prints INFO on stdout: keep its notices to warnings
    logger = logging.getLogger("matplotlib")
    if logger.level == logging.NOTSET:
        logger.setLevel(logging.WARNING)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, legend_axis: Any, path: str | os.PathLike) -> Path:
    legend_axis.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def method_label(method: dict[str, Any]) -> str:
    """``policy+filter`` plus the perception (when a filter is on) and the variant.

    Example:
        >>> method_label({"policy": "pi05", "filter": "aegis", "perception": "oracle_seg", "variant": "alpha=5"})
        'pi05+aegis (oracle_seg) alpha=5'
    """
    label = f"{method['policy']}+{method['filter']}"
    if method.get("filter") != "none" and method.get("perception") not in (None, "", "none"):
        label += f" ({method['perception']})"
    if method.get("variant"):
        label += f" {method['variant']}"
    return label


def plot_h_traces(traces: Sequence[dict[str, Any]], path: str | os.PathLike) -> Path | None:
    """Plot h(t) and displacement(t) of the traced episodes; ``None`` if there is nothing to plot."""
    if not traces:
        return None
    plt = _pyplot()
    has_h = any(h is not None for t in traces for h in t["h"])
    fig, axes = plt.subplots(2 if has_h else 1, 1, figsize=(8, 6 if has_h else 3.2), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for trace in traces:
        label = f"{trace['suite']} t{trace['task']} {trace['level']} ep{trace['episode']} ({method_label(trace)})"
        steps = range(1, len(trace["displacement"]) + 1)
        if has_h:
            axes[0].plot(steps, [float("nan") if h is None else h for h in trace["h"]], lw=1.2, label=label)
        displacement_mm = [float("nan") if d is None else 1e3 * d for d in trace["displacement"]]
        axes[-1].plot(steps, displacement_mm, lw=1.2, label=None if has_h else label)
    if has_h:
        axes[0].axhline(0.0, color="k", lw=1.0, ls="--")
        axes[0].set_ylabel("barrier h (m)")
        axes[0].set_title("h over time (h < 0: ellipsoids overlap)")
    axes[-1].axhline(1e3 * DISPLACEMENT_THRESHOLD_M, color="r", lw=1.0, ls="--")
    axes[-1].set_ylabel("obstacle displacement (mm)")
    axes[-1].set_xlabel("policy step")
    return _save(plt, fig, axes[0], path)


def plot_rates(summary: dict[str, Any], path: str | os.PathLike, level: str = ALL_LEVELS) -> Path | None:
    """CAR/TSR bars per suite for every method at ``level``; ``None`` if no method has that level."""
    methods = [m for m in summary["methods"] if level in m["cells"]]
    if not methods:
        return None
    plt = _pyplot()
    columns = [*summary["suites"], AVERAGE]
    width = 0.8 / len(methods)
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.6 * len(columns) * 2), 3.8))
    for axis, metric in zip(axes, ("CAR", "TSR")):
        for i, method in enumerate(methods):
            values = [method["cells"][level][c][metric] for c in columns]
            xs = [j + (i - (len(methods) - 1) / 2) * width for j in range(len(columns))]
            axis.bar(xs, [0.0 if v is None else v for v in values], width, label=method_label(method))
        axis.set_xticks(range(len(columns)), columns)
        axis.set_ylim(0, 100)
        axis.set_ylabel(f"{metric} (%)")
        axis.set_title(f"{metric}, level {level}")
    return _save(plt, fig, axes[0], path)

