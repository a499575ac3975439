"""Tables and figures from episode records, and the ``report`` command that merges run directories.

``aegis-gym report RUN_DIR... [--out DIR]`` (or ``python -m aegis_gym.pipeline.report``) walks
every given directory for ``episodes.jsonl`` files (a whole multirun included), merges them (the
last record of a repeated episode wins; different seeds are repeats, all kept) and writes one table comparing every
policy/filter/perception/variant side by side: ``table.md``, ``table.csv``, ``summary.json``,
``rates.png`` and ``h_traces.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from aegis_gym.pipeline.plots import plot_h_traces, plot_rates
from aegis_gym.pipeline.results import (
    MERGE_FIELDS,
    TRACES_FILE,
    find_episode_files,
    latest_by_key,
    read_jsonl,
    record_key,
)
from aegis_gym.pipeline.summary import build_summary, csv_table, markdown_table

MAX_PLOTTED_TRACES = 12


def write_report(
    records: Sequence[dict[str, Any]],
    out_dir: str | os.PathLike,
    traces: Sequence[dict[str, Any]] = (),
    *,
    plots: bool = True,
) -> tuple[dict[str, Any], dict[str, Path]]:
    """Write ``summary.json``, ``table.md``, ``table.csv`` and (with ``plots``) the figures.

    Returns:
        ``(summary, paths)`` with ``paths`` naming every file written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = build_summary(records)
    paths = {"summary": out / "summary.json", "table_md": out / "table.md", "table_csv": out / "table.csv"}
    paths["summary"].write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    paths["table_md"].write_text(markdown_table(summary), encoding="utf-8")
    paths["table_csv"].write_text(csv_table(summary), encoding="utf-8")
    if plots and records:
        figures = {
            "rates": plot_rates(summary, out / "rates.png"),
            "h_traces": plot_h_traces(list(traces)[:MAX_PLOTTED_TRACES], out / "h_traces.png"),
        }
        paths |= {name: path for name, path in figures.items() if path is not None}
    return summary, paths


def load_runs(run_dirs: Sequence[str | os.PathLike]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Records and traces of every ``episodes.jsonl`` in or below ``run_dirs``, merged by episode key.

    Repeats of an episode with different seeds (a multirun over ``seed``) are all kept; the same
    episode with the same seed in two directories counts once, the last one read winning, and a
    line on stderr names both directories: jobs of a multirun over a setting that is not part of
    the method (policy, filter, perception, variant) would otherwise be merged silently.
    """
    records: list[dict[str, Any]] = []
    traces: list[dict[str, Any]] = []
    source: dict[tuple, Path] = {}
    overridden: Counter[tuple[Path, Path]] = Counter()
    for path in find_episode_files(run_dirs):
        found = read_jsonl(path)
        for record in found:
            key = record_key(record, MERGE_FIELDS)
            if key in source and source[key] != path.parent:
                overridden[(source[key], path.parent)] += 1
            source[key] = path.parent
        records += found
        traces += read_jsonl(path.parent / TRACES_FILE)
    for (earlier, later), count in overridden.items():
        print(f"aegis_gym: {count} episode(s) in {earlier} are also in {later} with the same method and seed; "
              f"the table counts {later}'s. Jobs that differ in another setting need distinct variant=... values",
              file=sys.stderr)
    return latest_by_key(records, MERGE_FIELDS), latest_by_key(traces, MERGE_FIELDS)


def main(argv: Sequence[str] | None = None) -> int:
    """The ``report`` command; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="aegis-gym report",
        description="Merge run directories (episodes.jsonl found recursively) into one CAR/TSR/ETS table.",
    )
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run or multirun directories")
    parser.add_argument("--out", default="report", help="output directory (default: ./report)")
    parser.add_argument("--no-plots", action="store_true", help="write the tables only")
    args = parser.parse_args(argv)
    try:
        records, traces = load_runs(args.run_dirs)
    except FileNotFoundError as error:
        parser.error(str(error))
    summary, paths = write_report(records, args.out, traces, plots=not args.no_plots)
    print(markdown_table(summary), end="")
    totals = summary["totals"]
    print(f"\n{totals['episodes']} episodes ({totals['errors']} errors) from {len(args.run_dirs)} run dir(s)")
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

