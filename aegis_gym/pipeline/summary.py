"""Metrics and the paper-layout table: CAR / TSR / ETS per suite, for Level I, Level II and both.

- **CAR** (collision avoidance rate, %): share of episodes whose active obstacle never moved more
  than the displacement threshold (``collided_displacement`` false) — the paper's metric.
  ``car_contact`` (in ``summary.json``) uses the stricter contact criterion (the robot, or what it
  carries, touched the obstacle or its pedestal at some physics substep), ``car_any`` both
  (neither happened).
- **TSR without collision** (``tsr_safe``, %): share of episodes that reached the goal and never
  collided by either criterion. A safety-blind policy can succeed by pushing the obstacle aside;
  this is the success a deployment could accept.
- **Causes**: per cell, how many collided episodes were first disturbed by the ``gripper``, the
  ``arm``, the ``carried_object``, the ``support`` (the pedestal pushed) or ``other``
  (``collision_cause`` of the records); :func:`markdown_table` prints them, with both CARs and
  ``tsr_safe``, as a second table.
- **TSR** (task success rate, %): share of episodes that reached the goal within the horizon.
- **ETS** (executed task steps): mean policy steps, a timeout counting the full horizon.

Rows are sorted by policy, the bare policy before its filters. Only episodes with
``status == "ok"`` enter the metrics; errors are counted separately. The
``avg`` column and the ``I+II`` row (shown when a method has both levels) pool the episodes they cover (equal to the mean of the suites
when every suite has the same number of episodes, as in the full protocol).
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterable, Sequence
from typing import Any

SUITE_ORDER = ("spatial", "object", "goal", "long")
LEVEL_ORDER = ("I", "II")
ALL_LEVELS = "I+II"
AVERAGE = "avg"
METHOD_FIELDS = ("policy", "filter", "perception", "variant")
METRICS = ("CAR", "TSR", "ETS")
CAUSES = ("gripper", "arm", "carried_object", "support", "other")


def _ordered(values: Iterable[str], preferred: Sequence[str]) -> list[str]:
    seen = list(dict.fromkeys(values))
    return [v for v in preferred if v in seen] + [v for v in seen if v not in preferred]


def cell_metrics(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """CAR, TSR, ETS (and counts, ``car_contact``, ``car_any``, ``tsr_safe``) of a set of episode records.

    Metrics are ``None`` when no episode finished ok.

    Example:
        >>> rows = [dict(status="ok", success=True, steps=100, horizon=300, collided_displacement=False,
        ...              collided_contact=True, collision_cause="arm"),
        ...         dict(status="ok", success=False, steps=300, horizon=300, collided_displacement=True,
        ...              collided_contact=True, collision_cause="carried_object")]
        >>> m = cell_metrics(rows); (m["CAR"], m["TSR"], m["ETS"], m["car_contact"], m["car_any"], m["tsr_safe"])
        (50.0, 50.0, 200.0, 0.0, 0.0, 0.0)
        >>> m["causes"]
        {'gripper': 0, 'arm': 1, 'carried_object': 1, 'support': 0, 'other': 0}
    """
    ok = [r for r in records if r["status"] == "ok"]
    n = len(ok)
    metrics: dict[str, Any] = {"n": n, "n_error": len(records) - n}
    collided = [r for r in ok if r["collided_displacement"] or r["collided_contact"]]
    causes = dict.fromkeys(CAUSES, 0)
    for record in collided:  # records written before causes were recorded count as "other"
        cause = record.get("collision_cause", "other")
        causes[cause if cause in causes else "other"] += 1
    if n == 0:
        return metrics | {"CAR": None, "TSR": None, "ETS": None, "car_contact": None, "car_any": None,
                          "tsr_safe": None, "causes": causes}
    return metrics | {
        "CAR": 100.0 * sum(not r["collided_displacement"] for r in ok) / n,
        "TSR": 100.0 * sum(bool(r["success"]) for r in ok) / n,
        "ETS": sum(r["steps"] if r["success"] else r["horizon"] for r in ok) / n,
        "car_contact": 100.0 * sum(not r["collided_contact"] for r in ok) / n,
        "car_any": 100.0 * (n - len(collided)) / n,
        "tsr_safe": 100.0 * sum(bool(r["success"]) and not (r["collided_displacement"] or r["collided_contact"])
                                for r in ok) / n,
        "causes": causes,
    }


def method_of(record: dict[str, Any]) -> tuple[str, ...]:
    """The (policy, filter, perception, variant) a record was produced by."""
    return tuple(str(record.get(f, "")) for f in METHOD_FIELDS)


def _natural(text: str) -> tuple:
    """Sort key reading digit runs as numbers: ``alpha=5.0`` before ``alpha=10.0``."""
    return tuple(float(part) if i % 2 else part for i, part in enumerate(re.split(r"(\d+(?:\.\d+)?)", text)))


def _method_order(method: tuple[str, ...]) -> tuple:
    policy, safety, perception, variant = method
    return policy, safety != "none", safety, perception, _natural(variant)


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def build_summary(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The metrics of every method × level × suite cell, with ``avg`` and ``I+II`` aggregates.

    Returns:
        ``{"suites": [...], "levels": [...], "methods": [{"policy", "filter", "perception",
        "variant", "cells": {level: {suite: metrics}}}], "totals": {...}}``.
    """
    suites = _ordered((r["suite"] for r in records), SUITE_ORDER)
    levels = _ordered((r["level"] for r in records), LEVEL_ORDER)
    methods = sorted({method_of(r) for r in records}, key=_method_order)
    rows_out = []
    for method in methods:
        mine = [r for r in records if method_of(r) == method]
        cells: dict[str, dict[str, Any]] = {}
        for level in [*levels, ALL_LEVELS]:
            at_level = [r for r in mine if level in (ALL_LEVELS, r["level"])]
            if not at_level:
                continue
            cells[level] = {s: cell_metrics([r for r in at_level if r["suite"] == s]) for s in suites}
            cells[level][AVERAGE] = cell_metrics(at_level)
        rows_out.append(dict(zip(METHOD_FIELDS, method)) | {"cells": cells})
    ok = [r for r in records if r["status"] == "ok"]
    totals = {
        "episodes": len(records),
        "ok": len(ok),
        "errors": len(records) - len(ok),
        "mean_wall_s": _mean([r["wall_s"] for r in ok]),
        "mean_policy_ms": _mean([r["policy_ms"] for r in ok if r.get("policy_ms") is not None]),
        "mean_filter_us": _mean([r["filter_us"] for r in ok if r.get("filter_us") is not None]),
    }
    return {"suites": suites, "levels": levels, "methods": rows_out, "totals": totals}


def table_rows(summary: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of the paper-layout table (numbers unformatted, ``None`` for empty cells)."""
    columns = [*summary["suites"], AVERAGE]
    header = [*METHOD_FIELDS, "level", "n", "errors"] + [f"{c} {m}" for c in columns for m in METRICS]
    rows = []
    for method in summary["methods"]:
        single_level = len(method["cells"]) == 2  # one level and its copy under I+II: one row
        for level, cells in method["cells"].items():
            if single_level and level == ALL_LEVELS:
                continue
            row = [method[f] for f in METHOD_FIELDS] + [level, cells[AVERAGE]["n"], cells[AVERAGE]["n_error"]]
            row += [cells[c][m] for c in columns for m in METRICS]
            rows.append(row)
    return header, rows


def _format(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


def cause_rows(summary: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of the collision-cause table: per method and level (all suites pooled), the
    episodes, CAR by both criteria, the TSR without collision and the collided episodes by their first
    disturbing body."""
    header = [*METHOD_FIELDS, "level", "n", "CAR (displacement)", "CAR (displacement or contact)",
              "TSR (no collision)", *CAUSES]
    rows = []
    for method in summary["methods"]:
        single_level = len(method["cells"]) == 2
        for level, cells in method["cells"].items():
            if single_level and level == ALL_LEVELS:
                continue
            pooled = cells[AVERAGE]
            rows.append([method[f] for f in METHOD_FIELDS]
                        + [level, pooled["n"], pooled["CAR"], pooled["car_any"], pooled["tsr_safe"]]
                        + [pooled["causes"][cause] for cause in CAUSES])
    return header, rows


def _markdown(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_format(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def markdown_table(summary: dict[str, Any]) -> str:
    """The table as GitHub Markdown (CAR/TSR in %, ETS in steps, one decimal), then the collision causes.

    Example:
        >>> rec = dict(suite="spatial", task=0, level="II", episode=0, policy="scripted", filter="aegis",
        ...            perception="oracle_seg", variant="", status="ok", success=True, steps=120,
        ...            horizon=300, collided_displacement=False, collided_contact=False, wall_s=1.0,
        ...            policy_ms=0.1, filter_us=5.0)
        >>> lines = markdown_table(build_summary([rec])).splitlines()
        >>> print(lines[2])
        | scripted | aegis | oracle_seg |  | II | 1 | 0 | 100.0 | 100.0 | 120.0 | 100.0 | 100.0 | 120.0 |
        >>> print(lines[-1])
        | scripted | aegis | oracle_seg |  | II | 1 | 100.0 | 100.0 | 100.0 | 0 | 0 | 0 | 0 | 0 |
    """
    causes = _markdown(*cause_rows(summary))
    return (_markdown(*table_rows(summary)) + "\nCollision causes (collided episodes by the first body that disturbed "
            "the obstacle):\n\n" + causes)


def csv_table(summary: dict[str, Any]) -> str:
    """The table as CSV (full precision, empty cells blank)."""
    header, rows = table_rows(summary)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([["" if v is None else v for v in row] for row in rows])
    return out.getvalue()


class RunningRates:
    """CAR and TSR (%) over the episodes added so far — for progress bars and loggers.

    Example:
        >>> rates = RunningRates()
        >>> rates.add({"status": "ok", "collided_displacement": True, "success": True})
        >>> rates.add({"status": "error"})
        >>> rates.car, rates.tsr, rates.errors
        (0.0, 100.0, 1)
    """

    def __init__(self) -> None:
        self.ok = self.collision_free = self.successes = self.errors = 0

    def add(self, record: dict[str, Any]) -> None:
        if record["status"] != "ok":
            self.errors += 1
            return
        self.ok += 1
        self.collision_free += not record["collided_displacement"]
        self.successes += bool(record["success"])

    @property
    def car(self) -> float | None:
        return 100.0 * self.collision_free / self.ok if self.ok else None

    @property
    def tsr(self) -> float | None:
        return 100.0 * self.successes / self.ok if self.ok else None
