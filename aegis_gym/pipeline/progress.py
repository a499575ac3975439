"""A tqdm progress bar over a run's episodes, showing the running CAR and TSR."""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any

from aegis_gym.pipeline.summary import RunningRates


class EpisodeProgress:
    """Episodes done / total with ETA, and CAR/TSR over every finished episode of the run directory.

    Args:
        total: episodes the run selects.
        finished: records already in the run directory (resumed episodes count as done).
        enabled: ``False`` prints nothing (``progress=false``; also when tqdm is missing).
    """

    def __init__(self, total: int, finished: Iterable[dict[str, Any]] = (), *, enabled: bool = True) -> None:
        self.rates = RunningRates()
        finished = list(finished)
        for record in finished:
            self.rates.add(record)
        self._bar = None
        if enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=len(finished), unit="ep", file=sys.stderr, dynamic_ncols=True)
            self._bar.set_postfix_str(self.postfix())

    def postfix(self) -> str:
        """``CAR=..% TSR=..% err=n`` over the episodes counted so far.

        Example:
            >>> p = EpisodeProgress(2, [{"status": "ok", "collided_displacement": False, "success": True}],
            ...                     enabled=False)
            >>> p.postfix()
            'CAR=100.0% TSR=100.0% err=0'
        """
        rates = self.rates
        if not rates.ok:
            return f"CAR=– TSR=– err={rates.errors}"
        return f"CAR={rates.car:.1f}% TSR={rates.tsr:.1f}% err={rates.errors}"

    def update(self, record: dict[str, Any]) -> None:
        self.rates.add(record)
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix_str(self.postfix())

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
