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

import numpy as np

OWNER_KINDS = ("gripper", "arm", "object", "obstacle", "pedestal", "fixture", "world")
"""What ``scene.geom_owner(geom)[0]`` can be."""

OTHER, WATCHED, IMMOBILE = 0, 1, -4
"""Per-geom codes: a pair's sum is > 0 exactly when one or both geoms are watched and none is immobile."""

_EMPTY = np.zeros((0, 3), dtype=np.int64)
_EMPTY.flags.writeable = False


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
        self._chunks: list[np.ndarray] = []

    def clear(self) -> None:
        """Forget every recorded contact (the start of a control step, a reset)."""
        self._chunks.clear()

    def record(self, substep: int, geom_pairs: np.ndarray) -> None:
        """Keep the relevant rows of ``geom_pairs`` ((ncon, 2) geom ids) seen after ``substep``."""
        if len(geom_pairs) == 0:
            return
        keep = self._codes[geom_pairs].sum(axis=1) > 0
        if keep.any():
            pairs = geom_pairs[keep]
            chunk = np.empty((len(pairs), 3), dtype=np.int64)
            chunk[:, 0] = substep
            chunk[:, 1:] = pairs
            self._chunks.append(chunk)

    def rows(self) -> np.ndarray:
        """(n, 3) int64 rows in substep order; an empty (0, 3) array when nothing was kept."""
        if not self._chunks:
            return _EMPTY
        if len(self._chunks) > 1:
            self._chunks[:] = [np.concatenate(self._chunks)]
        return self._chunks[0]
