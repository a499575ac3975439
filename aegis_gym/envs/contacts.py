"""The substep contact log: every contact of a watched body during the last control step.

A control step is 25 physics substeps; contacts that begin and end between two control steps are
invisible to a check made once per step (``scene.obstacle_contacts()``). Each scene therefore keeps
a :class:`SubstepContactLog`, fed after every physics substep of a step, and exposes it as
``scene.substep_contacts()``: an (n, 3) int64 array of rows ``(substep, geom1, geom2)``.

Which contacts are kept is decided by one precomputed per-geom code (no Python loop over contacts):

- ``WATCHED`` geoms belong to a body whose disturbance matters (every obstacle object and every
  pedestal, with their child bodies);
- ``IMMOBILE`` geoms cannot move (the world body and bodies welded to it: floor, table, fixed
  fixture parts), so a contact with one cannot disturb anything and is not kept;
- every other geom is ``OTHER``.

A contact is kept when at least one of its geoms is watched and none is immobile.

Example:
    >>> import numpy as np
    >>> log = SubstepContactLog(np.array([IMMOBILE, OTHER, WATCHED, WATCHED], dtype=np.int8))
    >>> log.record(3, np.array([[0, 2], [1, 2], [1, 0], [2, 3]]))
    >>> log.rows().tolist()
    [[3, 1, 2], [3, 2, 3]]
    >>> log.clear(); log.rows().shape
    (0, 3)
"""

from __future__ import annotations

import numba
import numpy as np

OWNER_KINDS = ("gripper", "arm", "object", "obstacle", "pedestal", "fixture", "world")
"""What ``scene.geom_owner(geom)[0]`` can be."""

OTHER, WATCHED, IMMOBILE = 0, 1, -4
"""Per-geom codes: a pair's sum is > 0 exactly when one or both geoms are watched and none is immobile."""


class SubstepContactLog:
    """Rows ``(substep, geom1, geom2)`` of the kept contacts since the last :meth:`clear`.

    Args:
        geom_codes: (ngeom,) int8, one of ``OTHER``, ``WATCHED``, ``IMMOBILE`` per geom id.
    """

    def __init__(self, geom_codes: np.ndarray) -> None:
        codes = np.asarray(geom_codes)
        if codes.ndim != 1 or not np.isin(codes, (OTHER, WATCHED, IMMOBILE)).all():
            raise ValueError(f"geom_codes must be a 1-D array of OTHER/WATCHED/IMMOBILE codes, got {codes!r}")
        self._codes = codes.astype(np.int8)
        self._rows = np.empty((256, 3), dtype=np.int64)
        self._count = 0

    def clear(self) -> None:
        """Forget every recorded contact (the start of a control step, a reset)."""
        self._count = 0

    def record(self, substep: int, geom_pairs: np.ndarray) -> None:
        """Keep the relevant rows of ``geom_pairs`` ((ncon, 2) geom ids) seen after ``substep``."""
        needed = self._count + len(geom_pairs)
        if needed > len(self._rows):
            grown = np.empty((max(needed, 2 * len(self._rows)), 3), dtype=np.int64)
            grown[: self._count] = self._rows[: self._count]
            self._rows = grown
        self._count = _append_kept(self._codes, geom_pairs, substep, self._rows, self._count)

    def rows(self) -> np.ndarray:
        """(n, 3) int64 rows in substep order (a copy); an empty (0, 3) array when nothing was kept."""
        return self._rows[: self._count].copy()


@numba.njit(cache=True)
def _append_kept(codes, geom_pairs, substep, rows, count):
    """Append ``(substep, g1, g2)`` for each pair whose code sum is > 0; the new row count."""
    for i in range(geom_pairs.shape[0]):
        first, second = geom_pairs[i, 0], geom_pairs[i, 1]
        if codes[first] + codes[second] > 0:
            rows[count, 0] = substep
            rows[count, 1] = first
            rows[count, 2] = second
            count += 1
    return count
