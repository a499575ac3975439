"""The filter's quadratic program (docs/design.md, "The bounded QP").

    minimise   Σⱼ wⱼ (xⱼ − rⱼ)² + Σᵢ σᵢ²
    subject to cᵢ·x + tᵢσᵢ ≥ bᵢ   (one row i per protected-body/obstacle pair)
               lower ≤ x ≤ upper,   0 ≤ σᵢ ≤ σ_max

x holds the motion (and, in the filter's second tries, a rotation scale or a common slack); σᵢ
is row i's own virtual-vector slack, so the row matrix is [C | diag(t)].

- **One row** (:func:`one_row`, for any diagonal-weight box QP with one row a·y ≥ b): exact.
  The KKT conditions give y(λ) = clip(r + λ·a/w, lower, upper) for the row's multiplier λ ≥ 0,
  and φ(λ) = a·y(λ) is continuous, non-decreasing and piecewise linear with a breakpoint
  wherever a coordinate reaches or leaves a bound. λ = 0 when the clipped reference satisfies
  the row; otherwise a walk over the sorted breakpoints solves φ(λ) = b; the row is infeasible
  exactly when sup φ = Σ aⱼ·(upperⱼ if aⱼ > 0 else lowerⱼ) < b.
- **Several rows**: the box projection of the reference (σ = 0) is the answer when it satisfies
  every row. When exactly one row fails there and every other row holds everywhere in the box
  (min over the box of cᵢ·x ≥ bᵢ: it cannot bind), that row alone is solved exactly. Otherwise all
  rows go to DAQP (a dual active-set solver, called through its own Python API, which costs a
  few microseconds where a generic front end costs tens); an inactive row costs DAQP about as
  much as testing whether it could be dropped, so no other rows are dropped. DAQP's answer is accepted only when
  every row and bound holds to :data:`RESIDUAL_TOLERANCE`; entries that overshoot a bound by
  rounding are then set onto it, so an answer never leaves the box.

Infeasible or failed problems are reported (``found = False``), never raised; malformed input to
:func:`solve_cbf_qp` raises ``ValueError``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from itertools import chain
from operator import ge, mul, sub
from typing import NamedTuple

import daqp
import numpy as np

from aegis_gym.checks import finite_array, positive_float, value_text

__all__ = ["RESIDUAL_TOLERANCE", "CBFQPSolution", "one_row", "solve_cbf_qp"]

RESIDUAL_TOLERANCE = 1e-8
"""DAQP's answer counts when every row and bound holds to this (times 1 + the largest |bound|)."""

DAQP_SETTINGS = {"primal_tol": 1e-10}
"""DAQP's default primal tolerance (1e-6) is looser than the residual check above."""

_PACKED_ROWS = 4
"""From this many rows on, :func:`solve_rows` packs them into an array before testing them (below, floats cost less)."""


@dataclass(slots=True)
class CBFQPSolution:
    """The answer of :func:`solve_cbf_qp`.

    Attributes:
        x: (n,) minimiser's x part (meaningful only when ``found``).
        sigma: (m,) minimiser's σ part.
        found: an answer satisfying every row and bound was computed.
        status: ``"optimal"``, ``"infeasible"`` (no point of the box satisfies the rows) or
            ``"failed"`` (the solver stopped without an acceptable answer).
        rows_used: rows handed to a solver (1 when the others cannot bind, see above).
        solver: ``"none"`` (the box projection of the reference), ``"closed_form"`` or ``"daqp"``.
        active: (m,) bool, the rows with a non-zero multiplier at the answer (they bind it).
    """

    x: np.ndarray
    sigma: np.ndarray
    found: bool
    status: str
    rows_used: int
    solver: str
    active: np.ndarray


def solve_cbf_qp(
    weights: Sequence[float],
    reference: Sequence[float],
    lower: Sequence[float],
    upper: Sequence[float],
    rows: np.ndarray,
    tangent_norms: Sequence[float],
    bounds: Sequence[float],
    max_virtual_rate: float,
) -> CBFQPSolution:
    """Solve the QP in the module docstring.

    Args:
        weights: (n,) w > 0.
        reference: (n,) r.
        lower: (n,) lower bounds of x (``-inf`` allowed).
        upper: (n,) upper bounds of x (``+inf`` allowed), ≥ ``lower``.
        rows: (m, n) C.
        tangent_norms: (m,) t ≥ 0, row i's coefficient of σᵢ.
        bounds: (m,) b.
        max_virtual_rate: σ_max > 0.

    Returns:
        :class:`CBFQPSolution`.

    Raises:
        ValueError: a wrong shape, a non-finite weight, reference, row, norm or bound, a weight
            ≤ 0, a negative norm, ``lower > upper`` somewhere, or a bad ``max_virtual_rate``.

    Example:
        >>> solution = solve_cbf_qp([1.0, 1.0], [0.0, 0.0], [-1.0, -1.0], [1.0, 0.2], [[1.0, 1.0]], [0.0], [1.0], 10.0)
        >>> solution.x.round(6).tolist(), solution.status, solution.solver  # x₂ stops at its bound
        ([0.8, 0.2], 'optimal', 'closed_form')
    """
    weights = finite_array("weights", weights, (None,))
    size = weights.size
    reference = finite_array("reference", reference, (size,))
    lower, upper = _bound_array("lower", lower, size), _bound_array("upper", upper, size)
    rows = finite_array("rows", rows, (None, size))
    count = rows.shape[0]
    tangent_norms = finite_array("tangent_norms", tangent_norms, (count,))
    bounds = finite_array("bounds", bounds, (count,))
    rate = positive_float("max_virtual_rate", max_virtual_rate)
    if np.any(weights <= 0.0):
        raise ValueError(f"weights must be > 0; got {value_text(weights)}")
    if np.any(tangent_norms < 0.0):
        raise ValueError(f"tangent_norms must be >= 0; got {value_text(tangent_norms)}")
    if np.any(lower > upper):
        raise ValueError(f"lower must be <= upper; got lower {value_text(lower)}, upper {value_text(upper)}")
    x, sigma, status, used, solver, active = solve_rows(weights.tolist(), reference.tolist(), lower.tolist(),
                                                        upper.tolist(), rows.tolist(), tangent_norms.tolist(),
                                                        bounds.tolist(), rate)
    return CBFQPSolution(np.array(x), np.array(sigma), status == "optimal", status, used, solver,
                         np.array(active, dtype=bool))


def solve_rows(
    weights: list[float],
    reference: list[float],
    lower: list[float],
    upper: list[float],
    rows: Sequence[Sequence[float]],
    tangent_norms: list[float],
    bounds: list[float],
    max_virtual_rate: float,
) -> tuple[list[float], list[float], str, int, str, list[bool]]:
    """:func:`solve_cbf_qp` on unchecked plain lists (the filter's hot path).

    From :data:`_PACKED_ROWS` rows on, the rows and the box projection of the reference are packed
    into one array (``struct`` costs a fraction of numpy's list conversion): testing every row is
    one product, and DAQP's row matrix is copied from it. Fewer rows stay in plain floats.

    Returns:
        ``(x, σ, status, rows_used, solver, active rows)``.
    """
    count = len(rows)
    start = [lo if r < lo else (hi if r > hi else r) for r, lo, hi in zip(reference, lower, upper)]
    if count == 1:
        if sum(map(mul, rows[0], start)) >= bounds[0]:
            return start, [0.0], "optimal", 0, "none", [False]
        return _closed_form(0, weights, reference, lower, upper, rows, tangent_norms, bounds, max_virtual_rate, start)
    if count < _PACKED_ROWS:
        coefficients = rows
        holds = [sum(map(mul, row, start)) >= bound for row, bound in zip(rows, bounds)]
    else:
        packed = np.empty((count + 1, len(start)))  # C, then the start: one conversion
        _packer(packed.size).pack_into(packed, 0, *chain.from_iterable(rows), *start)
        coefficients = packed[:count]
        holds = list(map(ge, coefficients.dot(packed[count]).tolist(), bounds))
    failing = holds.count(False)
    if not failing:
        return start, [0.0] * count, "optimal", 0, "none", [False] * count
    if failing == 1:  # the others may all hold in the whole box: then they cannot bind
        i = holds.index(False)
        if all(_box_minimum(rows[j], lower, upper) >= bounds[j] for j in range(count) if j != i):
            return _closed_form(i, weights, reference, lower, upper, rows, tangent_norms, bounds, max_virtual_rate,
                                start)
    x, sigma, status, active = _daqp(weights, reference, lower, upper, coefficients, tangent_norms, bounds,
                                     max_virtual_rate)
    return x, sigma, status, count, "daqp", active


def least_violation(
    lower: list[float],
    upper: list[float],
    rows: Sequence[Sequence[float]],
    tangent_norms: list[float],
    bounds: list[float],
    max_virtual_rate: float,
) -> float | None:
    """The smallest s ≥ 0 with every row satisfiable up to s in the box: min s s.t. rᵢ·x + ‖tᵢ‖σᵢ + s ≥ boundᵢ.

    An LP (scipy's HiGHS), solved only when the rows are infeasible: the fallback's first stage.
    Returns ``None`` when the LP solver fails.

    Example:
        >>> least_violation([-1.0], [1.0], [[1.0], [-1.0]], [0.0, 0.0], [1.5, 1.5], 10.0)  # x ≥ 1.5 and x ≤ −1.5
        1.5
    """
    from scipy.optimize import linprog

    size, count = len(lower), len(rows)
    objective = np.zeros(size + count + 1)
    objective[-1] = 1.0
    inequality = np.zeros((count, size + count + 1))  # −(r·x + ‖t‖σ + s) ≤ −bound
    for index, (row, norm) in enumerate(zip(rows, tangent_norms)):
        inequality[index, :size] = -np.asarray(row, dtype=np.float64)[:size]
        inequality[index, size + index] = -norm
        inequality[index, -1] = -1.0
    limits = [*zip(lower, upper), *[(0.0, max_virtual_rate)] * count, (0.0, None)]
    result = linprog(objective, A_ub=inequality, b_ub=-np.asarray(bounds, dtype=np.float64), bounds=limits,
                     method="highs")
    return float(result.x[-1]) if result.status == 0 else None


def one_row(
    row: Sequence[float],
    weights: Sequence[float],
    reference: Sequence[float],
    lower: Sequence[float],
    upper: Sequence[float],
    bound: float,
) -> tuple[list[float] | None, float]:
    """Exact minimiser of Σ wⱼ(yⱼ − rⱼ)² s.t. ``row·y >= bound``, ``lower <= y <= upper`` (module docstring).

    Returns:
        ``(y, λ)``, or ``(None, nan)`` when no point of the box satisfies the row.

    Example:
        >>> y, lam = one_row([1.0, 1.0], [1.0, 1.0], [0.0, 0.0], [-1.0, -1.0], [1.0, 0.2], 1.0)
        >>> [round(v, 6) for v in y], round(lam, 6)  # y₂ stops at 0.2; y₁ takes the rest
        ([0.8, 0.2], 0.8)
    """
    y = [lo if r < lo else (hi if r > hi else r) for r, lo, hi in zip(reference, lower, upper)]
    value = sum(map(mul, row, y))
    if value >= bound:
        return y, 0.0
    if -_box_minimum([-a for a in row], lower, upper) < bound:
        return None, math.nan
    # Coordinate j moves (slope aⱼ²/wⱼ) for λ between the two values at which it meets a bound.
    events = []
    slope = 0.0
    for a, w, r, lo, hi in zip(row, weights, reference, lower, upper):
        if a == 0.0:
            continue
        at_lower, at_upper = (lo - r) * w / a, (hi - r) * w / a
        enter, leave = (at_lower, at_upper) if at_lower < at_upper else (at_upper, at_lower)
        if leave <= 0.0:
            continue
        if enter > 0.0:
            events.append((enter, a * a / w))
        else:
            slope += a * a / w
        if leave < math.inf:
            events.append((leave, -a * a / w))
    events.sort()
    lam = 0.0
    for at, change in events:
        reach = value + slope * (at - lam)
        if reach >= bound:
            break
        value, lam = reach, at
        slope += change
    if slope > 0.0:  # else the row holds with equality only at the box corner reached at λ
        lam += (bound - value) / slope
    y = [lo if v < lo else (hi if v > hi else v)
         for v, lo, hi in ((r + lam * a / w, lo, hi) for a, w, r, lo, hi in zip(row, weights, reference, lower, upper))]
    return y, lam


def _closed_form(
    index: int,
    weights: list[float],
    reference: list[float],
    lower: list[float],
    upper: list[float],
    rows: Sequence[Sequence[float]],
    tangent_norms: list[float],
    bounds: list[float],
    max_virtual_rate: float,
    start: list[float],
) -> tuple[list[float], list[float], str, int, str, list[bool]]:
    """Row ``index`` alone, exactly (:func:`one_row` on [x, σᵢ]); every other σ stays 0."""
    count = len(rows)
    sigma, active = [0.0] * count, [False] * count
    y, lam = one_row([*rows[index], tangent_norms[index]], [*weights, 1.0], [*reference, 0.0], [*lower, 0.0],
                     [*upper, max_virtual_rate], bounds[index])
    if y is None:
        return start, sigma, "infeasible", 1, "closed_form", active
    sigma[index], active[index] = y.pop(), lam > 0.0
    return y, sigma, "optimal", 1, "closed_form", active


def _daqp(
    weights: list[float],
    reference: list[float],
    lower: list[float],
    upper: list[float],
    coefficients: np.ndarray | Sequence[Sequence[float]],
    tangent_norms: list[float],
    bounds: list[float],
    max_virtual_rate: float,
) -> tuple[list[float], list[float], str, list[bool]]:
    """Several rows (C = ``coefficients``, an array or the rows) through DAQP on y = [x, σ]; the answer is checked
    against every row and bound."""
    size, count = len(weights), len(coefficients)
    total = size + count
    box = _box(tuple(lower), tuple(upper), max_virtual_rate, count)
    vectors = np.empty(2 * (total + count))  # [linear term | lower bounds: y's, then the rows' | t], one conversion
    box.packer.pack_into(vectors, 0, *[-w * r for w, r in zip(weights, reference)], *box.between, *bounds,
                         *tangent_norms)
    matrix = np.zeros((count, total))
    matrix[:, :size] = coefficients
    matrix.ravel()[size::total + 1] = vectors[-count:]  # the σ block is diagonal
    try:
        y, _, flag, info = daqp.solve(_hessian(tuple(weights), count), vectors[:total], matrix, box.daqp_upper,
                                      vectors[total:-count], **DAQP_SETTINGS)
    except Exception:  # noqa: BLE001 - a solver crash inside an episode is a failed solve, not an error
        return _no_answer(size, count, "failed")
    if flag == -1:
        return _no_answer(size, count, "infeasible")
    values = y.tolist()
    if flag < 1 or not math.isfinite(sum(values)):
        return _no_answer(size, count, "failed")
    snapped = [lo if v < lo else (hi if v > hi else v) for v, lo, hi in zip(values, box.lower, box.upper)]
    if snapped != values and (max(map(abs, map(sub, snapped, values)))
                              > RESIDUAL_TOLERANCE * (1.0 + max(map(abs, values)))):
        return _no_answer(size, count, "failed")
    tolerance = RESIDUAL_TOLERANCE * (1.0 + max(map(abs, bounds)))
    if not all(map(ge, matrix.dot(y).tolist(), [bound - tolerance for bound in bounds])):
        return _no_answer(size, count, "failed")
    return snapped[:size], snapped[size:], "optimal", list(map(bool, info["lam"][total:].tolist()))


def _no_answer(size: int, count: int, status: str) -> tuple[list[float], list[float], str, list[bool]]:
    return [0.0] * size, [0.0] * count, status, [False] * count


class _Box(NamedTuple):
    """The bounds of y = [x, σ] for one layout, in the forms the DAQP stage reads."""

    lower: list[float]  # [lower, 0 ×m]
    upper: list[float]  # [upper, σ_max ×m]
    daqp_upper: np.ndarray  # [upper, σ_max ×m, +inf ×m]: the rows have no upper bound
    between: list[float]  # [0 ×m, lower, 0 ×m]: in the per-call vector of :func:`_daqp`, between −w·r and b
    packer: struct.Struct  # fills that vector


@lru_cache(maxsize=64)
def _box(lower: tuple[float, ...], upper: tuple[float, ...], max_virtual_rate: float, count: int) -> _Box:
    """The filter's layouts repeat every step; ``daqp_upper`` is shared, never written (DAQP only reads its input)."""
    zeros = [0.0] * count
    return _Box([*lower, *zeros], [*upper, *[max_virtual_rate] * count],
                np.array([*upper, *[max_virtual_rate] * count, *[math.inf] * count]), [*zeros, *lower, *zeros],
                _packer(2 * (len(lower) + 2 * count)))


@lru_cache(maxsize=64)
def _packer(count: int) -> struct.Struct:
    """Packs ``count`` floats into an array: a fraction of what converting a list with numpy costs."""
    return struct.Struct(f"{count}d")


@lru_cache(maxsize=64)
def _hessian(weights: tuple[float, ...], count: int) -> np.ndarray:
    """diag(weights, 1 ×count), shared like :func:`_box`'s ``daqp_upper`` (DAQP takes only writable arrays)."""
    return np.diag(np.concatenate([weights, np.ones(count)]))


def _box_minimum(row: Sequence[float], lower: Sequence[float], upper: Sequence[float]) -> float:
    """min over the box of row·y (``-inf`` when the box is open in a direction the row sees)."""
    value = sum(map(min, map(mul, row, lower), map(mul, row, upper)))
    if value == value:
        return value
    return sum(a * (lo if a > 0.0 else hi) for a, lo, hi in zip(row, lower, upper) if a != 0.0)  # 0·inf gave NaN


def _bound_array(name: str, value: object, size: int) -> np.ndarray:
    """A (size,) float array that may hold ±inf but no NaN."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array of shape ({size},); got {value!r}") from error
    if array.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},); got shape {array.shape}")
    if np.isnan(array).any():
        raise ValueError(f"{name} must not contain NaN; got {value_text(array)}")
    return array
