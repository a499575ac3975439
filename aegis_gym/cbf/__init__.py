"""Control-barrier-function safety filter for ellipsoid obstacles (pure numpy/scipy + qpsolvers)."""

from __future__ import annotations

from aegis_gym.cbf.barrier import BarrierValue, barrier, barrier_terms, separation_distance
from aegis_gym.cbf.filter import EllipsoidCBF, FilterReport

__all__ = ["BarrierValue", "EllipsoidCBF", "FilterReport", "barrier", "barrier_terms", "separation_distance"]
