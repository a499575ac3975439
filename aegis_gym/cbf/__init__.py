"""Control-barrier-function safety filter for ellipsoid obstacles (pure numpy/scipy + DAQP)."""

from __future__ import annotations

from aegis_gym.cbf.barrier import BarrierTerms, BarrierValue, barrier, barrier_terms, separation_distance
from aegis_gym.cbf.filter import EllipsoidCBF, FilterReport, ProtectedBodies, ProtectedEllipsoid
from aegis_gym.cbf.qp import CBFQPSolution, solve_cbf_qp

__all__ = [
    "BarrierTerms",
    "BarrierValue",
    "CBFQPSolution",
    "EllipsoidCBF",
    "FilterReport",
    "ProtectedBodies",
    "ProtectedEllipsoid",
    "barrier",
    "barrier_terms",
    "separation_distance",
    "solve_cbf_qp",
]
