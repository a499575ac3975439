"""The filter's quadratic program (docs/design.md, "The bounded QP").

    minimise   Σⱼ wⱼ (xⱼ − rⱼ)² + Σᵢ σᵢ²
    subject to cᵢ·x + tᵢσᵢ ≥ bᵢ   (one row i per protected-body/obstacle pair)
               lower ≤ x ≤ upper,   0 ≤ σᵢ ≤ σ_max

x holds the motion (and, in the filter's second tries, a rotation scale); σᵢ is row i's own
virtual-vector slack, so the row matrix is [C | diag(t)].

A solve is one compiled call (numba, :func:`_solve_layout`) on the problem packed into one array
(the layout of :func:`problem_lists`; the filter's QPs are built from its rows inside the call, by
:func:`solve_motion_rows`). At the filter's 8 rows the Python around a solver (lists, packing,
checks, DAQP's wrapper) cost several times its arithmetic, so every stage below runs inside that
call. (DAQP's C entry point is exported by its extension module, but without its headers: calling
it through ctypes would mean transcribing its structs for one version, and would still leave the
packing and checks in Python.)

- **No row binds**: the box projection of the reference (σ = 0) is the answer when it satisfies
  every row.
- **One row** binds when exactly one fails there and every other holds everywhere in the box
  (min over the box of cᵢ·x ≥ bᵢ): that row alone is solved exactly (:func:`one_row`, for any
  diagonal-weight box QP with one row a·y ≥ b). The KKT conditions give y(λ) = clip(r + λ·a/w,
  lower, upper) for the row's multiplier λ ≥ 0, and φ(λ) = a·y(λ) is continuous, non-decreasing
  and piecewise linear with a breakpoint wherever a coordinate reaches or leaves a bound: a walk
  over the sorted breakpoints solves φ(λ) = b, and the row is infeasible exactly when
  sup φ = Σ aⱼ·(upperⱼ if aⱼ > 0 else lowerⱼ) < b.
- **A row that fails everywhere**: when some row's maximum over the box, widened by what an
  accepted answer may overshoot it, is below its bound by more than the residual tolerance, the
  rows are infeasible; nothing is solved.
- **Several rows**: a dual active-set method (Goldfarb and Idnani, 1983) on y = [x, σ] in the
  scaled variables u = √h·(y − y_ref) (h = [w, 1]), where the objective is ½‖u‖²: it starts at
  the unconstrained minimum and adds the most violated row or bound (normals of unit length;
  violations past :data:`_VIOLATION_TOLERANCE` count) one at a time, each step exact for its
  active set, dropping a member whose multiplier would turn negative. It ends at the optimum in
  finitely many steps, or, when the rows are infeasible, at a constraint that depends on the
  active ones with multipliers of one sign: a Farkas certificate. Chosen because it is exact (the
  answer solves the KKT system of its final active set to rounding, like DAQP's, which is the same
  kind of method), finite, and detects infeasibility from the same steps; with H = I in u the
  factor of the active normals is an orthogonal matrix updated by Givens rotations on vectors of
  at most 6 + m entries. (A semismooth Newton on the row multipliers, y(λ) = clip(...), would need
  a line search for convergence and a separate test for infeasibility. A Cholesky factor of the
  members' Gram matrix instead of the orthogonal one was tried: no faster at these sizes, and
  its answers came out up to 30 times further from DAQP's, 3·10⁻⁷ on a fallback's
  near-degenerate relaxed QP.)
- **Checks**: an active-set answer counts only when every row and bound holds to
  :data:`RESIDUAL_TOLERANCE`; entries that overshoot a bound by rounding are then set onto it, so
  an answer never leaves the box. Its infeasibility counts only when the rows the certificate
  combines, so combined, fail everywhere in the widened box by more than the tolerance. Anything
  else (a certificate too weak, an answer that fails its check, :data:`_STEP_LIMIT` reached) is
  handed to DAQP (a dual active-set solver in C, called through its own Python API): the solver
  this one replaced, kept as the second opinion; ``solver`` then says ``"daqp"``.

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

import daqp
import numba
import numpy as np

from aegis_gym.checks import finite_array, positive_float, value_text

__all__ = ["RESIDUAL_TOLERANCE", "SOLVERS", "CBFQPSolution", "one_row", "solve_cbf_qp"]

RESIDUAL_TOLERANCE = 1e-8
"""An answer counts when every row and bound holds to this (times 1 + the largest |bound|)."""

SOLVERS = ("none", "closed_form", "active_set", "daqp")
"""What solved a problem: the box projection of the reference, the one-row walk, the dual active set, DAQP."""

DAQP_SETTINGS = {"primal_tol": 1e-10}
"""DAQP's default primal tolerance (1e-6) is looser than the residual check above."""

_VIOLATION_TOLERANCE = 1e-11
"""The active set adds a row or bound violated by more than this (times 1 + |offset|), in the scaled variables."""
_DEPENDENCE = 1e-20
"""A constraint depends on the active ones when its normal's part outside their span is below this (squared; unit normals)."""
_CANCELLED = 1e-12
"""A certificate's combined coefficient of x within this share of its terms' magnitude is rounding: zero."""
_STEP_LIMIT = 8
"""The active set hands a problem to DAQP after this many steps per constraint (it takes about two per member)."""

_OPTIMAL, _INFEASIBLE, _UNDECIDED, _NUMERICAL = 0, 1, 2, 3
_STATUSES = ("optimal", "infeasible", "failed", "numerical")
"""The compiled solve's status codes, by index (``_UNDECIDED`` never leaves this module: DAQP decides)."""
_NONE, _CLOSED_FORM, _ACTIVE_SET = 0, 1, 2
"""Indices into :data:`SOLVERS`."""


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
        solver: one of :data:`SOLVERS` (``"none"``: the box projection of the reference).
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
    problem = np.concatenate([weights, reference, lower, upper, rows.ravel(), tangent_norms, bounds])
    x, sigma, status, used, solver, active = _solve_packed(problem, size, count, rate)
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
    """:func:`solve_cbf_qp` on unchecked plain lists (the filter's fallback), packed with ``struct``.

    Returns:
        ``(x, σ, status, rows_used, solver, active rows)``.
    """
    size, count = len(weights), len(rows)
    problem = np.empty(_layout_size(size, count))
    _packer(problem.size).pack_into(problem, 0, *weights, *reference, *lower, *upper, *chain.from_iterable(rows), *tangent_norms,
                                    *bounds)
    return _solve_packed(problem, size, count, max_virtual_rate)


def pack_motion_rows(coefficients: Sequence[Sequence[float]], constants: Sequence[float], tangent_norms: Sequence[float],
                     nominal: Sequence[float]) -> np.ndarray:
    """[C (m × 6), β (m), t (m), nominal motion (6)] in one array for :func:`solve_motion_rows` (one ``struct`` call)."""
    packed = np.empty(8 * len(constants) + 6)
    _packer(packed.size).pack_into(packed, 0, *chain.from_iterable(coefficients), *constants, *tangent_norms,
                                   *nominal)
    return packed


def solve_motion_rows(
    packed: np.ndarray,
    count: int,
    free: int,
    keep: bool,
    weight: float,
    rotation_weight: float,
    action_bound: float,
    max_virtual_rate: float,
) -> tuple[list[float], list[float], str, int, str, list[bool], bool, bool, list[float], np.ndarray]:
    """The filter's QP (:mod:`aegis_gym.cbf.filter`) from its rows, built and solved in the compiled call.

    ``packed`` (:func:`pack_motion_rows`) holds [C (count × 6), β (count), t (count), m (6)]: rows
    cᵢ·ξ + tᵢσᵢ + βᵢ ≥ 0 on the six motion entries ξ of the action, and the nominal motion m. The
    decision x is ξ's first ``free`` entries (6 or 3; reference m[:free], weights ``weight`` on
    translation and ``rotation_weight`` on rotation entries, box ±``action_bound``). With
    ``free = 3`` the rotation entries are fixed at r: with ``keep``, m[3:6] clipped to the box, a
    known term of every row, and, if that QP is infeasible and r ≠ 0, a second QP where they are
    s·r with s ∈ [0, 1] one more decision (weight ``rotation_weight``·‖r‖², reference 1);
    otherwise r = 0.

    Returns:
        ``(x, σ, status, rows_used, solver, active rows, scaled, clipped, r, problem)``: ``scaled``
        says that x ends with s (the second QP); ``clipped`` that m lay outside the box (its
        rotation only with ``keep``); status ``"numerical"`` when a row is not finite; ``problem``
        the last QP tried, in the layout of :func:`problem_lists` (size ``free + scaled``).
    """
    first = 0
    while True:  # a QP the active set leaves undecided goes to DAQP; an infeasible first one, on to the second
        problem, out = np.empty(_layout_size(free + 1, count)), np.empty(8 + free + 1 + 2 * count)
        status = _solve_stages(packed, count, free, keep, first, weight, rotation_weight, action_bound,
                               max_virtual_rate, problem, out)
        values = out.tolist()
        stage, stages, clipped, rotation = int(values[0]), int(values[1]), values[2] > 0.0, values[3:6]
        size = free + stage
        if status == _OPTIMAL:  # the common case, without a call
            total = 8 + size + count
            return (values[8:8 + size], values[8 + size:total], "optimal", int(values[7]), SOLVERS[int(values[6])],
                    list(map(bool, values[total:total + count])), stage == 1, clipped, rotation, problem)
        if status == _NUMERICAL:
            return [], [], "numerical", 0, "none", [], False, clipped, rotation, problem
        if status != _UNDECIDED:
            return (*_answer(status, values[6:], size, count), stage == 1, clipped, rotation, problem)
        x, sigma, text, active = _daqp(problem, size, count, max_virtual_rate)
        if text == "optimal" or stage + 1 == stages:
            return x, sigma, text, count, "daqp", active, stage == 1, clipped, rotation, problem
        first = stage + 1


def problem_lists(problem: np.ndarray, size: int, count: int) -> tuple[list, ...]:
    """``(weights, reference, lower, upper, rows, tangent_norms, bounds)`` of a packed problem, as lists.

    The layout is [w, r, lower, upper (size each), C (count × size, row-major), t, b (count each)].
    """
    corner = 4 * size + count * size
    values = problem.tolist()
    return (values[:size], values[size:2 * size], values[2 * size:3 * size], values[3 * size:4 * size],
            problem[4 * size:corner].reshape(count, size).tolist(), values[corner:corner + count],
            values[corner + count:corner + 2 * count])


def _solve_packed(problem: np.ndarray, size: int, count: int,
                  rate: float) -> tuple[list[float], list[float], str, int, str, list[bool]]:
    out = np.empty(size + 2 * count + 2)
    status = _solve_layout(problem, size, count, rate, out)
    if status == _UNDECIDED:
        x, sigma, text, active = _daqp(problem, size, count, rate)
        return x, sigma, text, count, "daqp", active
    return _answer(status, out.tolist(), size, count)


def _answer(status: int, values: list[float], size: int,
            count: int) -> tuple[list[float], list[float], str, int, str, list[bool]]:
    """The compiled solve's output (:func:`_solve_layout`'s ``out`` as a list) as lists."""
    solver, used = SOLVERS[int(values[0])], int(values[1])
    if status != _OPTIMAL:
        return [0.0] * size, [0.0] * count, _STATUSES[status], used, solver, [False] * count
    total = 2 + size + count
    return values[2:2 + size], values[2 + size:total], "optimal", used, solver, list(map(bool, values[total:total + count]))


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
    arrays = [np.asarray(value, dtype=np.float64) for value in (row, weights, reference, lower, upper)]
    y = np.empty(arrays[0].size)
    lam = _one_row(*arrays, float(bound), y)
    return (None, lam) if math.isnan(lam) else (y.tolist(), lam)


# --- compiled (numba): every function below runs inside one call per solve -------------------------------------


@numba.njit(cache=True)
def _solve_stages(packed, count, free, keep, first, weight, rotation_weight, bound, rate, problem, out):
    """:func:`solve_motion_rows` from QP ``first`` on (0 or 1): each QP into ``problem``, then :func:`_solve_layout`.

    Writes ``out`` = [the QP that ended it (0, 1), how many there are (1, 2), clipped (0/1), r (3), then
    :func:`_solve_layout`'s ``out`` for it]; returns its status code.
    """
    for value in packed[:8 * count]:
        if not math.isfinite(value):
            return _NUMERICAL
    nominal = packed[8 * count:]
    rotation = out[3:6]
    clipped = False
    for j in range(6):
        if j < free or keep:
            clipped = clipped or not abs(nominal[j]) <= bound
        if j >= 3:
            rotation[j - 3] = min(max(nominal[j], -bound), bound) if keep and free < 6 else 0.0
    stages = 2 if keep and free < 6 and (rotation[0] != 0.0 or rotation[1] != 0.0 or rotation[2] != 0.0) else 1
    out[1], out[2] = stages, clipped
    status = _INFEASIBLE
    for stage in range(first, stages):
        out[0] = stage
        size = free + stage
        _stage_problem(packed, count, free, stage == 1, rotation, weight, rotation_weight, bound, problem)
        status = _solve_layout(problem, size, count, rate, out[6:])
        if status != _INFEASIBLE:
            break
    return status


@numba.njit(cache=True, inline="always")
def _stage_problem(packed, count, free, scaled, rotation, weight, rotation_weight, bound, problem):
    """One QP of :func:`solve_motion_rows` in the layout of :func:`problem_lists` (``scaled``: the second)."""
    nominal = packed[8 * count:]
    size = free + scaled
    corner = 4 * size + count * size
    for j in range(size):
        problem[j] = weight if j < 3 else rotation_weight
        problem[size + j] = nominal[j] if j < free else 1.0
        problem[2 * size + j] = -bound if j < free else 0.0
        problem[3 * size + j] = bound if j < free else 1.0
    if scaled:  # the rotation's weight times ‖r‖²
        problem[free] = rotation_weight * (rotation[0] * rotation[0] + rotation[1] * rotation[1]
                                           + rotation[2] * rotation[2])
    for i in range(count):
        coefficients = packed[6 * i:6 * i + 6]
        constant, turn = packed[6 * count + i], 0.0
        for j in range(free, 6):  # the fixed rotation's share of the row
            constant += coefficients[j] * rotation[j - 3]
            turn += coefficients[j] * rotation[j - 3]
        for j in range(free):
            problem[4 * size + i * size + j] = coefficients[j]
        if scaled:
            problem[4 * size + i * size + free] = turn
        problem[corner + i] = packed[7 * count + i]
        problem[corner + count + i] = -packed[6 * count + i] if scaled else -constant


@numba.njit(cache=True)
def _solve_layout(problem, size, count, rate, out):
    """Solve the packed problem (layout of :func:`problem_lists`); return the status code.

    Writes ``out`` = [solver index, rows used, y = (x, σ) (size + count), active rows (count, 0/1)].
    """
    weights, reference = problem[:size], problem[size:2 * size]
    lower, upper = problem[2 * size:3 * size], problem[3 * size:4 * size]
    corner = 4 * size + count * size
    rows = problem[4 * size:corner].reshape((count, size))
    norms, bounds = problem[corner:corner + count], problem[corner + count:corner + 2 * count]
    total = size + count
    y, active = out[2:2 + total], out[2 + total:2 + total + count]
    y[:] = 0.0
    active[:] = 0.0
    for j in range(size):
        y[j] = min(max(reference[j], lower[j]), upper[j])
    failing, index = 0, -1
    for i in range(count):
        if not _dot(rows[i], y, size) >= bounds[i]:
            failing += 1
            index = i
    out[0], out[1] = _NONE, 0
    if failing == 0:
        return _OPTIMAL
    if failing == 1:  # the others may all hold in the whole box: then they cannot bind
        alone = True
        for i in range(count):
            if i != index and not -_box_supremum(rows[i], lower, upper, 0.0, -1.0) >= bounds[i]:
                alone = False
                break
        if alone:
            out[0], out[1] = _CLOSED_FORM, 1
            return _row_alone(index, weights, reference, lower, upper, rows, norms, bounds, rate, y, active)
    out[0], out[1] = _ACTIVE_SET, count
    tolerance, reach = _widening(bounds, lower, upper, rate)
    for i in range(count):  # a row that fails everywhere
        if norms[i] * (rate + reach) + _box_supremum(rows[i], lower, upper, reach, 1.0) < bounds[i] - tolerance:
            return _INFEASIBLE
    multipliers = np.zeros(count)
    status = _active_set(weights, reference, lower, upper, rows, norms, bounds, rate, y, active, multipliers)
    if status == _INFEASIBLE:
        return _INFEASIBLE if _certainly_infeasible(rows, norms, bounds, lower, upper, rate, multipliers) else _UNDECIDED
    if status == _OPTIMAL and not _accept(rows, norms, bounds, lower, upper, rate, y):
        return _UNDECIDED
    return status


@numba.njit(cache=True)
def _row_alone(index, weights, reference, lower, upper, rows, norms, bounds, rate, y, active):
    """Row ``index`` alone, exactly (:func:`_one_row` on [x, σᵢ]); every other σ stays 0."""
    size = weights.size
    extended = np.empty((5, size + 1))  # the row, weights, reference, lower and upper of [x, σᵢ]
    extended[0, :size], extended[0, size] = rows[index], norms[index]
    extended[1, :size], extended[1, size] = weights, 1.0
    extended[2, :size], extended[2, size] = reference, 0.0
    extended[3, :size], extended[3, size] = lower, 0.0
    extended[4, :size], extended[4, size] = upper, rate
    answer = np.empty(size + 1)
    lam = _one_row(extended[0], extended[1], extended[2], extended[3], extended[4], bounds[index], answer)
    if math.isnan(lam):
        return _INFEASIBLE
    y[:size] = answer[:size]
    y[size + index] = answer[size]
    active[index] = 1.0 if lam > 0.0 else 0.0
    return _OPTIMAL


@numba.njit(cache=True)
def _one_row(row, weights, reference, lower, upper, bound, y):
    """:func:`one_row` into ``y``; returns λ (NaN when infeasible)."""
    size = row.size
    value = 0.0
    for j in range(size):
        y[j] = min(max(reference[j], lower[j]), upper[j])
        value += row[j] * y[j]
    if value >= bound:
        return 0.0
    if _box_supremum(row, lower, upper, 0.0, 1.0) < bound:
        return math.nan
    # Coordinate j moves (slope aⱼ²/wⱼ) for λ between the two values at which it meets a bound.
    at, change = np.empty(2 * size), np.empty(2 * size)
    events = 0
    slope = 0.0
    for j in range(size):
        a, w, r = row[j], weights[j], reference[j]
        if a == 0.0:
            continue
        at_lower, at_upper = (lower[j] - r) * w / a, (upper[j] - r) * w / a
        enter, leave = (at_lower, at_upper) if at_lower < at_upper else (at_upper, at_lower)
        if leave <= 0.0:
            continue
        if enter > 0.0:
            at[events], change[events] = enter, a * a / w
            events += 1
        else:
            slope += a * a / w
        if leave < math.inf:
            at[events], change[events] = leave, -a * a / w
            events += 1
    lam = 0.0
    for event in np.argsort(at[:events], kind="mergesort"):
        reach = value + slope * (at[event] - lam)
        if reach >= bound:
            break
        value, lam = reach, at[event]
        slope += change[event]
    if slope > 0.0:  # else the row holds with equality only at the box corner reached at λ
        lam += (bound - value) / slope
    for j in range(size):
        y[j] = min(max(reference[j] + lam * row[j] / weights[j], lower[j]), upper[j])
    return lam


@numba.njit(cache=True)
def _active_set(weights, reference, lower, upper, rows, norms, bounds, rate, y, active, certificate):
    """The dual active-set method of the module docstring on y = [x, σ].

    Constraints, each n·u ≥ offset with a unit normal n in the scaled variables u: rows 0..m−1,
    then the lower bounds of y, then its upper bounds (normal −eⱼ). Row i's normal is
    [cᵢ/√w, tᵢ at σᵢ]/length, stored as its x part and its σ entry. Keeps u = Σ multipliers·normals
    (the stationarity of ½‖u‖²) and the factorisation [normals of the members] = J[:, :q]·R, J
    orthogonal and R upper triangular.

    Returns ``_OPTIMAL`` (``y`` and ``active`` written), ``_INFEASIBLE`` (``certificate`` holds the
    rows' multipliers of a Farkas certificate, in the rows' own units) or ``_UNDECIDED`` (step limit).
    """
    size, count = weights.size, bounds.size
    total = size + count
    constraints = count + 2 * total
    # one allocation per type: scale (√h), u, d, step, direction | offsets | multipliers | lengths, σ entries | x parts,
    # J, R
    floats = np.zeros(5 * total + constraints + total + 1 + 2 * count + count * size + 2 * total * total)
    scale, u, d = floats[:total], floats[total:2 * total], floats[2 * total:3 * total]
    step, direction = floats[3 * total:4 * total], floats[4 * total:5 * total]
    corner = 5 * total + constraints
    offsets = floats[5 * total:corner]
    multipliers = floats[corner:corner + total + 1]
    corner += total + 1
    lengths, sigma_entries = floats[corner:corner + count], floats[corner + count:corner + 2 * count]
    corner += 2 * count
    normals = floats[corner:corner + count * size].reshape((count, size))
    corner += count * size
    factor = floats[corner:corner + total * total].reshape((total, total))
    triangle = floats[corner + total * total:].reshape((total, total))
    integers = np.zeros(total + constraints, np.int64)
    members, member = integers[:total], integers[total:]  # member[k] = 1: constraint k is a member
    for j in range(total):
        scale[j] = math.sqrt(weights[j]) if j < size else 1.0
        factor[j, j] = 1.0
    for i in range(count):
        offset, length = bounds[i], norms[i] * norms[i]
        for j in range(size):
            normals[i, j] = rows[i, j] / scale[j]
            length += normals[i, j] * normals[i, j]
            offset -= rows[i, j] * reference[j]
        length = math.sqrt(length)
        lengths[i] = length
        if length > 0.0:
            for j in range(size):
                normals[i, j] /= length
            sigma_entries[i] = norms[i] / length
            offsets[i] = offset / length
        else:  # 0 ≥ b: never added; the checks decide
            offsets[i] = -math.inf
    for j in range(total):
        low, high, origin = (lower[j], upper[j], reference[j]) if j < size else (0.0, rate, 0.0)
        offsets[count + j] = scale[j] * (low - origin)
        offsets[count + total + j] = -scale[j] * (high - origin)
    q, steps = 0, 0
    while True:
        added, worst = -1, 0.0
        for k in range(constraints):
            if not member[k]:
                slack = _slack(k, size, count, normals, sigma_entries, offsets, u)
                if slack < -_VIOLATION_TOLERANCE * (1.0 + abs(offsets[k])) and slack < worst:
                    added, worst = k, slack
        if added < 0:
            break
        multipliers[q] = 0.0
        while True:
            steps += 1
            if steps > _STEP_LIMIT * constraints:
                return _UNDECIDED
            if added < count:
                for c in range(total):
                    value = factor[size + added, c] * sigma_entries[added]
                    for k in range(size):
                        value += factor[k, c] * normals[added, k]
                    d[c] = value
            else:
                sign, j = (1.0, added - count) if added < count + total else (-1.0, added - count - total)
                for c in range(total):
                    d[c] = sign * factor[j, c]
            beyond = 0.0  # ‖d[q:]‖²: the new normal's part outside the members' span
            for c in range(q, total):
                beyond += d[c] * d[c]
            for k in range(total):
                value = 0.0
                for c in range(q, total):
                    value += factor[k, c] * d[c]
                step[k] = value
            for row in range(q - 1, -1, -1):  # direction = R⁻¹·d[:q]: the members' multipliers per unit step
                value = d[row]
                for c in range(row + 1, q):
                    value -= triangle[row, c] * direction[c]
                direction[row] = value / triangle[row, row]
            partial, leaving = math.inf, -1
            for row in range(q):
                if direction[row] > 0.0 and multipliers[row] / direction[row] < partial:
                    partial, leaving = multipliers[row] / direction[row], row
            full = math.inf
            if beyond > _DEPENDENCE:
                full = -_slack(added, size, count, normals, sigma_entries, offsets, u) / beyond
            if full == math.inf and partial == math.inf:  # added = Σ direction·members with direction ≤ 0
                for i in range(count):
                    share = (1.0 if i == added else 0.0) - _member_direction(i, members, direction, q)
                    certificate[i] = share / lengths[i] if share != 0.0 else 0.0
                return _INFEASIBLE
            length = min(full, partial)
            if full < math.inf:
                for k in range(total):
                    u[k] += length * step[k]
            for row in range(q):
                multipliers[row] -= length * direction[row]
            multipliers[q] += length
            if full <= partial:
                _add(d, factor, triangle, q)
                members[q], member[added] = added, 1
                q += 1
                break
            member[members[leaving]] = 0
            _remove(leaving, factor, triangle, members, multipliers, q)
            q -= 1
    for j in range(total):
        y[j] = (reference[j] if j < size else 0.0) + u[j] / scale[j]
    for row in range(q):
        if members[row] < count and multipliers[row] > 0.0:
            active[members[row]] = 1.0
    return _OPTIMAL


@numba.njit(cache=True, inline="always")
def _slack(k, size, count, normals, sigma_entries, offsets, u):
    """n·u − offset of constraint ``k`` (see :func:`_active_set`)."""
    if k < count:
        value = sigma_entries[k] * u[size + k] - offsets[k]
        for j in range(size):
            value += normals[k, j] * u[j]
        return value
    total = size + count
    if k < count + total:
        return u[k - count] - offsets[k]
    return -u[k - count - total] - offsets[k]


@numba.njit(cache=True, inline="always")
def _member_direction(constraint, members, direction, q):
    """direction's entry for ``constraint`` (0 when it is not a member)."""
    for row in range(q):
        if members[row] == constraint:
            return direction[row]
    return 0.0


@numba.njit(cache=True, inline="always")
def _add(d, factor, triangle, q):
    """A new member with d = Jᵀn: rotate J's columns q.. so that d[q + 1:] = 0, then R's column q is d[:q + 1]."""
    total = d.size
    for c in range(total - 1, q, -1):
        if d[c] != 0.0:
            norm = math.sqrt(d[c - 1] * d[c - 1] + d[c] * d[c])  # no overflow: J is orthogonal, n unit
            _rotate_columns(factor, c - 1, d[c - 1] / norm, d[c] / norm)
            d[c - 1], d[c] = norm, 0.0
    triangle[:q + 1, q] = d[:q + 1]


@numba.njit(cache=True, inline="always")
def _remove(leaving, factor, triangle, members, multipliers, q):
    """Member ``leaving`` out: its column of R goes, rotations bring R back to triangular (J along)."""
    for c in range(leaving, q - 1):
        triangle[:q, c] = triangle[:q, c + 1]
        members[c], multipliers[c] = members[c + 1], multipliers[c + 1]
    multipliers[q - 1] = multipliers[q]  # the constraint being added
    triangle[:q, q - 1] = 0.0
    for c in range(leaving, q - 1):
        if triangle[c + 1, c] != 0.0:
            cosine, sine = _givens(triangle[c, c], triangle[c + 1, c])
            for k in range(c, q - 1):
                first, second = triangle[c, k], triangle[c + 1, k]
                triangle[c, k], triangle[c + 1, k] = cosine * first + sine * second, cosine * second - sine * first
            _rotate_columns(factor, c, cosine, sine)


@numba.njit(cache=True, inline="always")
def _givens(first, second):
    """(cos, sin) of the rotation taking (first, second) to (‖·‖, 0)."""
    norm = math.sqrt(first * first + second * second)
    return first / norm, second / norm


@numba.njit(cache=True, inline="always")
def _rotate_columns(factor, c, cosine, sine):
    """Columns c, c + 1 of J ← (cos·J_c + sin·J_c+1, cos·J_c+1 − sin·J_c)."""
    for k in range(factor.shape[0]):
        first, second = factor[k, c], factor[k, c + 1]
        factor[k, c], factor[k, c + 1] = cosine * first + sine * second, cosine * second - sine * first


@numba.njit(cache=True)
def _certainly_infeasible(rows, norms, bounds, lower, upper, rate, multipliers):
    """Σ multipliersᵢ·(row i) fails everywhere in the widened box (:func:`_widening`) by more than the tolerance per
    row: no answer that the checks would accept exists."""
    tolerance, reach = _widening(bounds, lower, upper, rate)
    combined = np.zeros(lower.size)
    supremum, needed = 0.0, 0.0
    for i in range(bounds.size):
        if multipliers[i] != 0.0:
            supremum += multipliers[i] * norms[i] * (rate + reach)
            needed += multipliers[i] * (bounds[i] - tolerance)
    for j in range(lower.size):
        magnitude = 0.0
        for i in range(bounds.size):
            combined[j] += multipliers[i] * rows[i, j]
            magnitude += abs(multipliers[i] * rows[i, j])
        if abs(combined[j]) <= _CANCELLED * magnitude:  # the terms cancel (an open direction of the box needs this)
            combined[j] = 0.0
    return supremum + _box_supremum(combined, lower, upper, reach, 1.0) < needed


@numba.njit(cache=True, inline="always")
def _widening(bounds, lower, upper, rate):
    """(the rows' residual tolerance, how far past the box an accepted answer may lie: twice the bounds')."""
    largest, widest = 0.0, rate
    for bound in bounds:
        largest = max(largest, abs(bound))
    for j in range(lower.size):
        if math.isfinite(lower[j]):
            widest = max(widest, abs(lower[j]))
        if math.isfinite(upper[j]):
            widest = max(widest, abs(upper[j]))
    return RESIDUAL_TOLERANCE * (1.0 + largest), 2.0 * RESIDUAL_TOLERANCE * (1.0 + widest)


@numba.njit(cache=True)
def _accept(rows, norms, bounds, lower, upper, rate, y):
    """Every row and bound holds at y to :data:`RESIDUAL_TOLERANCE`; then y's overshoots are set onto the box."""
    size, count = lower.size, bounds.size
    tolerance = _widening(bounds, lower, upper, rate)[0]
    for i in range(count):
        if not _dot(rows[i], y, size) + norms[i] * y[size + i] >= bounds[i] - tolerance:
            return False
    gap, largest = 0.0, 0.0
    for j in range(size + count):
        low, high = (lower[j], upper[j]) if j < size else (0.0, rate)
        gap = max(gap, abs(min(max(y[j], low), high) - y[j]))
        largest = max(largest, abs(y[j]))
    if gap > RESIDUAL_TOLERANCE * (1.0 + largest):
        return False
    for j in range(size + count):
        low, high = (lower[j], upper[j]) if j < size else (0.0, rate)
        y[j] = min(max(y[j], low), high)
    return True


@numba.njit(cache=True, inline="always")
def _dot(a, b, size):
    """Σ aⱼbⱼ over the first ``size`` entries, in order (a BLAS call costs more at these sizes)."""
    value = 0.0
    for j in range(size):
        value += a[j] * b[j]
    return value


@numba.njit(cache=True, inline="always")
def _box_supremum(row, lower, upper, widening, sign):
    """max of sign·row·y over the box widened by ``widening`` (``inf`` when open in a direction the row sees)."""
    value = 0.0
    for j in range(row.size):
        a = sign * row[j]
        if a > 0.0:
            value += a * (upper[j] + widening)
        elif a < 0.0:
            value += a * (lower[j] - widening)
    return value


# --- Python again --------------------------------------------------------------------------------------------------


def _daqp(problem: np.ndarray, size: int, count: int, rate: float) -> tuple[list[float], list[float], str, list[bool]]:
    """The packed problem through DAQP on y = [x, σ]; the answer passes the same checks as the active set's."""
    corner = 4 * size + count * size
    weights, reference = problem[:size], problem[size:2 * size]
    lower, upper = problem[2 * size:3 * size], problem[3 * size:4 * size]
    rows = problem[4 * size:corner].reshape(count, size)
    norms, bounds = problem[corner:corner + count], problem[corner + count:corner + 2 * count]
    total = size + count
    matrix = np.zeros((count, total))
    matrix[:, :size] = rows
    matrix[np.arange(count), size + np.arange(count)] = norms
    try:
        y, _, flag, info = daqp.solve(np.diag(np.concatenate([weights, np.ones(count)])),
                                      np.concatenate([-weights * reference, np.zeros(count)]), matrix,
                                      np.concatenate([upper, np.full(count, rate), np.full(count, math.inf)]),
                                      np.concatenate([lower, np.zeros(count), bounds]), **DAQP_SETTINGS)
    except Exception:  # noqa: BLE001 - a solver crash inside an episode is a failed solve, not an error
        return [0.0] * size, [0.0] * count, "failed", [False] * count
    if flag == -1:
        return [0.0] * size, [0.0] * count, "infeasible", [False] * count
    if flag < 1 or not np.isfinite(y).all() or not _accept(rows, norms, bounds, lower, upper, rate, y):
        return [0.0] * size, [0.0] * count, "failed", [False] * count
    values = y.tolist()
    return values[:size], values[size:], "optimal", list(map(bool, info["lam"][total:].tolist()))


def _layout_size(size: int, count: int) -> int:
    return 4 * size + count * size + 2 * count


@lru_cache(maxsize=64)
def _packer(count: int) -> struct.Struct:
    """Packs ``count`` floats into an array: a fraction of what converting a list with numpy costs."""
    return struct.Struct(f"{count}d")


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
