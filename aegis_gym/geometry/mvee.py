"""Minimum-volume enclosing ellipsoid (MVEE) of a point cloud (docs/design.md, "Ellipsoids").

The MVEE problem ``max log det M s.t. ‖M xᵢ − g‖ ≤ 1`` is solved through its dual, the
D-optimal design problem, on the convex-hull vertices only (interior points never touch the
optimal ellipsoid), in whitened coordinates (the MVEE is affine-equivariant, and whitening keeps
every small linear system well conditioned).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack
from scipy.spatial import ConvexHull

from aegis_gym.checks import finite_array, positive_float
from aegis_gym.geometry.ellipsoid import Ellipsoid

__all__ = ["fit_mvee", "fit_mvee_pieces", "mvee_reference"]

CONTAINMENT_MARGIN = 1e-9
"""Relative growth applied after the exact rescale, so rounding never leaves a point outside."""

FLAT_RATIO = 1e-6
"""A principal direction whose RMS spread is below this fraction of the largest one is flat."""

_NEWTON_STEPS = 3
"""Most Newton steps on the support between two forward steps (quadratic convergence; the
final faces need the accuracy, intermediate ones only a good direction)."""

_NEWTON_TOL = 1e-10
"""Squared Newton decrement below which the support's weights count as converged."""

_RIDGE = 1e-12
"""Relative ridge on the Newton Hessian (singular once more than (d+1)(d+2)/2 points are supported)."""


def fit_mvee(points: np.ndarray, *, min_semi_axis: float = 0.005, tol: float = 1e-6, max_iter: int = 200) -> Ellipsoid:
    """Fit the minimum-volume ellipsoid that contains every point.

    Steps: principal axes → convex-hull vertices → dual weights (:func:`_mvee_weights`) until
    ``max ωᵢ ≤ (1 + tol)(d + 1)`` (duality bounds the volume by ``(1 + tol)^((d+1)/2)`` times
    the optimum) → exact rescale so that ``max (xᵢ − c)ᵀA(xᵢ − c) = 1`` over *all* input points →
    every semi-axis raised to at least ``min_semi_axis`` → growth by ``1 + 1e-9`` so that
    :meth:`Ellipsoid.contains` holds for every input point despite rounding.

    Degenerate clouds: a principal direction whose RMS spread is below ``FLAT_RATIO`` (1e-6)
    of the largest is flat. The MVEE is fitted in the remaining subspace — an ellipse for
    coplanar points, the segment's midpoint and half-length for collinear points, the point
    itself for a single (or repeated) point, so fewer than 4 points are handled by the same
    rule — and each flat direction gets the semi-axis ``min_semi_axis``. A thin but not flat
    cloud is fitted in 3-D and its short axes are then raised to ``min_semi_axis``. Raising an
    axis only enlarges the ellipsoid, so containment is kept; the final rescale also covers the
    (sub-1e-6) residue of flat directions.

    Args:
        points: (n, 3) finite points, n ≥ 1.
        min_semi_axis: smallest semi-axis of the result, metres (> 0).
        tol: relative optimality tolerance of the dual (> 0).
        max_iter: cap on forward steps (each adds or reweights one hull vertex); if it is hit the
            result still encloses every point, only its volume may exceed the optimum.

    Returns:
        The enclosing :class:`Ellipsoid`.

    Raises:
        ValueError: empty input, wrong shape, NaN/inf, or a non-positive option.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> cloud = rng.normal(size=(500, 3)) * [0.1, 0.05, 0.02]
        >>> e = fit_mvee(cloud)
        >>> bool(e.contains(cloud).all())
        True
        >>> fit_mvee(np.zeros((1, 3)), min_semi_axis=0.01).semi_axes.round(6)  # a single point
        array([0.01, 0.01, 0.01])
    """
    points = finite_array("points", points, (None, 3))
    if len(points) == 0:
        raise ValueError("points must hold at least one point; got shape (0, 3)")
    min_semi_axis = positive_float("min_semi_axis", min_semi_axis)
    tol = positive_float("tol", tol)
    if int(max_iter) < 1:
        raise ValueError(f"max_iter must be >= 1; got {max_iter!r}")

    mean = points.mean(axis=0)
    centered = points - mean
    spread, directions = np.linalg.eigh(centered.T @ centered)
    spread, directions = spread[::-1], directions[:, ::-1]
    rms = np.sqrt(np.maximum(spread, 0.0) / len(points))
    rank = int(np.count_nonzero(rms > FLAT_RATIO * rms[0]))
    basis, scale = directions[:, :rank], rms[:rank]
    whitened = (centered @ basis) / scale

    if rank == 1:
        low, high = whitened.min(), whitened.max()
        center_w, covariance_w = np.array([(low + high) / 2]), np.array([[((high - low) / 2) ** 2]])
    elif rank > 1:
        center_w, covariance_w = _mvee_covariance(whitened, tol, int(max_iter))
    else:
        center_w, covariance_w = np.zeros(0), np.zeros((0, 0))

    # E = {c + T·y : (y − c_w)ᵀΣ_w⁻¹(y − c_w) ≤ 1} with T = basis·diag(scale): covariance TΣ_wTᵀ.
    variances, axes = np.linalg.eigh(covariance_w * scale[:, None] * scale[None, :])
    rotation = np.concatenate([basis @ axes, directions[:, rank:]], axis=1)
    if np.linalg.det(rotation) < 0.0:
        rotation[:, -1] *= -1.0
    semi_axes = np.maximum(np.concatenate([np.sqrt(np.maximum(variances, 0.0)), np.zeros(3 - rank)]), min_semi_axis)
    center = mean + basis @ (scale * center_w)

    scaled = ((points - center) @ rotation) / semi_axes
    worst = float(np.einsum("ij,ij->i", scaled, scaled).max())
    semi_axes = semi_axes * (np.sqrt(max(worst, 1.0)) * (1.0 + CONTAINMENT_MARGIN))
    return Ellipsoid(center=center, rotation=rotation, semi_axes=semi_axes)


def fit_mvee_pieces(points: np.ndarray, pieces: int, *, min_semi_axis: float = 0.005) -> list[Ellipsoid]:
    """Cover the convex hull of ``points`` by ``pieces`` ellipsoids: one MVEE per slab along its longest axis.

    One ellipsoid round a box or a cylinder overshoots it by up to √3 along every axis (it touches
    the corners); cut into slabs, the overshoot along the cut axis shrinks with the slab. Steps:
    the MVEE of the whole cloud names the longest axis u → the hull's vertices are projected on u
    and the range is cut into ``pieces`` equal slabs → each slab's points are its hull vertices plus
    the points where the hull's edges cross its two cut planes (so each slab holds exactly the hull
    ∩ slab, a convex set, and the union of the pieces covers the whole hull, every input point
    included) → :func:`fit_mvee` of each.

    Args:
        points: (n, 3) finite points, n ≥ 1.
        pieces: number of slabs (int ≥ 1); 1 returns ``[fit_mvee(points)]``.
        min_semi_axis: smallest semi-axis of every piece, metres (> 0).

    Returns:
        ``pieces`` ellipsoids (fewer when the cloud is flat or too small to have a 3-D hull: then
        the single MVEE).

    Example:
        >>> box = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.1, 0.1)])
        >>> one, = fit_mvee_pieces(box, 1)
        >>> two = fit_mvee_pieces(box, 2)
        >>> round(float(one.semi_axes.max()), 3), [round(float(e.semi_axes.max()), 3) for e in two]
        (0.173, [0.087, 0.087])
        >>> bool(np.all([any(e.contains(p[None])[0] for e in two) for p in box]))
        True
    """
    if isinstance(pieces, bool) or int(pieces) != pieces or pieces < 1:
        raise ValueError(f"pieces must be an integer >= 1; got {pieces!r}")
    whole = fit_mvee(points, min_semi_axis=min_semi_axis)
    if pieces == 1 or len(points) < 4:
        return [whole]
    points = np.asarray(points, dtype=np.float64)
    try:
        hull = ConvexHull(points)
    except Exception:  # noqa: BLE001 - qhull refuses flat clouds: one ellipsoid covers them
        return [whole]
    axis = whole.rotation[:, int(np.argmax(whole.semi_axes))]
    vertices = points[hull.vertices]
    along = vertices @ axis
    edges = np.unique(np.sort(np.concatenate([hull.simplices[:, [0, 1]], hull.simplices[:, [1, 2]],
                                              hull.simplices[:, [0, 2]]]), axis=1), axis=0)
    start, end = points[edges[:, 0]], points[edges[:, 1]]
    start_s, end_s = start @ axis, end @ axis
    cuts = np.linspace(along.min(), along.max(), int(pieces) + 1)

    def crossings(level: float) -> np.ndarray:
        crossing = (start_s - level) * (end_s - level) < 0.0
        t = (level - start_s[crossing]) / (end_s[crossing] - start_s[crossing])
        return start[crossing] + t[:, None] * (end[crossing] - start[crossing])

    planes = [crossings(level) for level in cuts]
    result = []
    for index in range(int(pieces)):
        low, high = cuts[index], cuts[index + 1]
        inside = vertices[(along >= low) & (along <= high)]
        slab = np.concatenate([inside, planes[index], planes[index + 1]])
        result.append(fit_mvee(slab, min_semi_axis=min_semi_axis))
    return result


def _mvee_covariance(points: np.ndarray, tol: float, max_iter: int) -> tuple[np.ndarray, np.ndarray]:
    """MVEE of a full-dimensional (n, d) cloud as centre c and covariance form Σ.

    E = {y : (y − c)ᵀΣ⁻¹(y − c) ≤ 1}, with Σ scaled so that the farthest point is on the surface.
    """
    hull_points = points[ConvexHull(points).vertices]
    weights = _mvee_weights(hull_points, tol, max_iter)
    center = weights @ hull_points
    deviations = hull_points - center
    covariance = (deviations * weights[:, None]).T @ deviations
    worst = float(((deviations @ _solve_spd(covariance, np.eye(len(center)))) * deviations).sum(axis=1).max())
    return center, covariance * worst


def _kumar_yildirim_core(points: np.ndarray) -> np.ndarray:
    """Indices of ≤ 2d affinely independent points: the extremes along d orthogonal directions.

    Each direction is orthogonal to the differences of the extreme pairs found so far, so every
    new pair adds a dimension (Kumar & Yildirim 2005); uniform weights on them give M ≻ 0.
    """
    dim = points.shape[1]
    spanned = np.zeros((dim, 0))
    chosen = []
    for _ in range(dim):
        direction = np.linalg.svd(spanned.T, full_matrices=True)[2][-1] if spanned.size else np.eye(dim)[0]
        projection = points @ direction
        high, low = int(projection.argmax()), int(projection.argmin())
        chosen += [high, low]
        difference = points[high] - points[low]
        difference -= spanned @ (spanned.T @ difference)
        spanned = np.hstack([spanned, (difference / np.linalg.norm(difference))[:, None]])
    return np.unique(chosen)


def _mvee_weights(points: np.ndarray, tol: float, max_iter: int) -> np.ndarray:
    """Dual weights u of the MVEE of an (m, d) full-dimensional cloud.

    Dual (D-optimal design): maximise log det M(u), M(u) = Σ uᵢqᵢqᵢᵀ, over the simplex, with
    lifted points qᵢ = (xᵢ, 1). The leverages ωᵢ = qᵢᵀM⁻¹qᵢ are the gradient and satisfy
    Σ uᵢωᵢ = d + 1; u is optimal up to ``tol`` when max ωᵢ ≤ (1 + tol)(d + 1), and then
    c = Σ uᵢxᵢ, A ∝ (Σ uᵢ(xᵢ − c)(xᵢ − c)ᵀ)⁻¹.

    Method (Wolfe–Atwood with a fully corrective away phase): start from the Kumar–Yildirim
    core set, then repeat (1) Newton's method on the supported points — Hessian −(K∘K) with
    K = Q_S M⁻¹ Q_Sᵀ, damped by the Newton decrement, ratio test dropping any point whose weight
    reaches zero: this does the work of Todd–Yildirim's away steps in a few quadratic steps —
    and (2) a Wolfe–Atwood forward step toward the point of largest leverage, until the
    criterion holds. The optimal support has at most d(d + 3)/2 points, so the systems are tiny.
    """
    count, dim = points.shape
    lifted = np.hstack([points, np.ones((count, 1))])
    size = dim + 1.0
    identity = np.eye(dim + 1)
    bound = (1.0 + tol) * size
    support = _kumar_yildirim_core(points)
    weights = np.full(len(support), 1.0 / len(support))
    for _ in range(max_iter):
        for _newton in range(_NEWTON_STEPS):
            basis = lifted[support]
            basis_t = basis.T
            coupling = basis @ _solve_spd(basis_t @ (basis * weights[:, None]), basis_t)
            hessian = coupling * coupling
            hessian.flat[:: len(support) + 1] += _RIDGE * hessian.max()
            gradient = coupling.diagonal()
            rhs = np.ones((len(support), 2))
            rhs[:, 0] = gradient
            solved = _solve_spd(hessian, rhs)
            direction = solved[:, 0] - (solved[:, 0].sum() / solved[:, 1].sum()) * solved[:, 1]
            decrement_sq = float(direction @ gradient)
            step = 1.0 if decrement_sq < 0.25 else 1.0 / (1.0 + np.sqrt(decrement_sq))
            shrinking = np.flatnonzero(direction < 0.0)
            limits = -weights[shrinking] / direction[shrinking]
            if limits.size and limits.min() <= step:
                weights += limits.min() * direction
                drop = shrinking[limits.argmin()]
                support, weights = np.delete(support, drop), np.delete(weights, drop)
                weights /= weights.sum()
                continue
            weights += step * direction
            if decrement_sq < _NEWTON_TOL:
                break
        basis = lifted[support]
        inverse = _solve_spd(basis.T @ (basis * weights[:, None]), identity)
        leverage = ((lifted @ inverse) * lifted).sum(axis=1)
        forward = int(leverage.argmax())
        kappa = leverage[forward]
        if kappa <= bound:
            break
        step = (kappa - size) / (size * (kappa - 1.0))
        weights *= 1.0 - step
        position = np.flatnonzero(support == forward)
        if position.size:
            weights[position[0]] += step
        else:
            support, weights = np.append(support, forward), np.append(weights, step)
    full = np.zeros(count)
    full[support] = weights
    return full


def _solve_spd(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve ``matrix @ x = rhs`` for a symmetric positive-definite matrix (LAPACK dposv)."""
    _, solution, info = lapack.dposv(matrix, rhs)
    if info != 0:
        return np.linalg.lstsq(matrix, rhs, rcond=None)[0]
    return solution


def mvee_reference(points: np.ndarray) -> Ellipsoid:
    """The MVEE by a generic conic solver (cvxpy + SCS): the ground truth for tests and benchmarks.

    Solves Khachiyan's lifted form of ``max log det M s.t. ‖M xᵢ − g‖ ≤ 1``: with qᵢ = (xᵢ, 1),
    ``max log det H s.t. qᵢᵀHqᵢ ≤ 1`` (H ≻ 0, 4×4); the slice of {q : qᵀHq ≤ 1} at q₄ = 1 is the
    MVEE. Its constraints are linear in H, which interior-point and splitting solvers handle far
    better than n second-order cones. The points are centred and scaled to unit spread first
    (the MVEE is affine-equivariant). Slow (0.1 s to seconds). Needs ``cvxpy`` (the ``test``
    extra). Full-dimensional clouds only.
    """
    import cvxpy as cp

    points = finite_array("points", points, (None, 3))
    mean, scale = points.mean(axis=0), float(points.std(axis=0).max())
    lifted = np.hstack([(points - mean) / scale, np.ones((len(points), 1))])
    form = cp.Variable((4, 4), PSD=True)
    constraints = [cp.sum(cp.multiply(lifted @ form, lifted), axis=1) <= 1.0]
    cp.Problem(cp.Maximize(cp.log_det(form)), constraints).solve(solver=cp.SCS, eps=1e-9, max_iters=100_000)
    block, column, corner = form.value[:3, :3], form.value[:3, 3], form.value[3, 3]
    local_center = -np.linalg.solve(block, column)
    # xᵀBx + 2cᵀx + corner ≤ 1  ⇔  (x − x₀)ᵀB(x − x₀) ≤ 1 − corner + cᵀB⁻¹c
    inverse_radii_sq, rotation = np.linalg.eigh(block / (1.0 - corner - column @ local_center))
    if np.linalg.det(rotation) < 0.0:
        rotation[:, -1] *= -1.0
    return Ellipsoid(center=mean + scale * local_center, rotation=rotation,
                     semi_axes=scale / np.sqrt(inverse_radii_sq))
