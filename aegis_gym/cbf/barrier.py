"""The ellipsoid-separation barrier h and its gradients (docs/design.md, "The barrier").

EE ellipsoid i (centre pᵢ, Q̄ᵢ = Rᵢ diag(qᵢ) Rᵢᵀ), obstacle ellipsoid j (pⱼ, Q̄ⱼ), virtual vector z.
With a = Q̄ᵢ⁻¹z, e = pⱼ − pᵢ, d = ‖a‖, t = ‖Q̄ⱼa‖:

    h = (eᵀa − t − 1) / d

For a unit z, ``aᵀ(x − pᵢ) = 1`` is the supporting plane of Eᵢ with normal a, and h is the
signed distance from that plane to Eⱼ; maximising over z gives the separating-axis distance
(the Euclidean distance when the ellipsoids are disjoint), so h ≥ 0 ⇒ Eᵢ ∩ Eⱼ = ∅.

Gradients (row vectors, all in world coordinates), with ρ = 1 − eᵀa + t, σ = t·d and
g = ∂h/∂a = e/d − Q̄ⱼ²a/σ + (ρ/d³)·a:

- η = ∂h/∂pᵢ = −a/d = −(1/d) zᵀQ̄ᵢ⁻¹.
- μ = ∂h/∂z = Q̄ᵢ⁻¹g = (ρ/d³) zᵀQ̄ᵢ⁻² + (1/d) eᵀQ̄ᵢ⁻¹ − (1/σ) zᵀQ̄ᵢ⁻¹Q̄ⱼ²Q̄ᵢ⁻¹ (the paper's μ).
- ζ = ∂h/∂θ for a world-frame rotation Rᵢ ← exp([δθ]×)Rᵢ about the ellipsoid's own centre:
  ∂a/∂θ = Q̄ᵢ⁻¹[z]× − [a]×, so ζ = μ × z − g × a. Expanding gives the paper's ζ term by term.
- A rotation about another point (the end-effector site, which the controller keeps fixed
  while rotating) also moves pᵢ by δθ × ℓ, ℓ = pᵢ − pivot, adding ℓ × η. The paper's model omits
  this (it treats pᵢ as the translated point); with ℓ = R·(0, 0, −0.08) it is not negligible.
  The same term gives the rotation row of any ellipsoid rigidly attached to a moving frame
  (an arm link, a carried object): ℓ is then the lever from the frame's origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np
from scipy.optimize import minimize

from aegis_gym.geometry import Ellipsoid
from aegis_gym.checks import finite_array

__all__ = ["BarrierTerms", "BarrierValue", "barrier", "barrier_terms", "pair_h", "pair_terms", "separation_distance"]

Vector3 = tuple[float, float, float]


class BarrierTerms(NamedTuple):
    """h and its gradients as plain floats (what :func:`barrier_terms` returns; see the module docstring).

    Attributes:
        h: barrier value, metres.
        eta: η = ∂h/∂pᵢ, world frame.
        zeta: ζ + ℓ × η, the gradient for a world-frame rotation about the pivot ``pᵢ − ℓ``.
        mu: μ = ∂h/∂z (not projected onto the tangent plane of z).
    """

    h: float
    eta: Vector3
    zeta: Vector3
    mu: Vector3


@dataclass(frozen=True)
class BarrierValue:
    """h and its gradients at one state (see the module docstring for the formulas).

    Attributes:
        h: barrier value, metres.
        dh_dp: η (3,), gradient with respect to the EE ellipsoid's centre (world frame).
        dh_dtheta: ζ (3,), gradient with respect to a world-frame rotation about ``pivot``.
        dh_dz: μ (3,), gradient with respect to the virtual vector z in ℝ³ (not projected).
    """

    h: float
    dh_dp: np.ndarray
    dh_dtheta: np.ndarray
    dh_dz: np.ndarray


def barrier_terms(
    rotation: tuple[float, ...],
    inv_semi_axes: tuple[float, float, float],
    center: tuple[float, float, float],
    obstacle_center: tuple[float, float, float],
    obstacle_shape: tuple[float, ...],
    z: tuple[float, float, float],
    lever: tuple[float, float, float],
) -> BarrierTerms:
    """h, η, ζ (about ``pᵢ − lever``), μ in plain floats, from :func:`pair_terms`.

    Args:
        rotation: Rᵢ row-major (9 floats).
        inv_semi_axes: 1/qᵢ.
        center: pᵢ.
        obstacle_center: pⱼ.
        obstacle_shape: Q̄ⱼ² upper triangle (s00, s01, s02, s11, s12, s22).
        z: the virtual vector (any non-zero vector; the filter keeps it unit).
        lever: ℓ = pᵢ − pivot (zeros: rotation about the ellipsoid centre).

    Returns:
        :class:`BarrierTerms` ``(h, eta, zeta, mu)``; every entry NaN where d or t is 0 (degenerate
        floats, e.g. an obstacle far below float resolution).
    """
    h, n0, n1, n2, k0, k1, k2, m0, m1, m2 = pair_terms(tuple(rotation), tuple(inv_semi_axes), tuple(center),
                                                       tuple(obstacle_center), tuple(obstacle_shape), tuple(z),
                                                       tuple(lever))
    return BarrierTerms(h, (n0, n1, n2), (k0, k1, k2), (m0, m1, m2))


@numba.njit(cache=True, error_model="numpy")
def pair_terms(rotation, inv_semi_axes, center, obstacle_center, obstacle_shape, z, lever):
    """(h, η, ζ + ℓ × η, μ) as ten floats: the one implementation of the formulas (module docstring).

    Compiled, because the filter builds every row of a step in one compiled call
    (:mod:`aegis_gym.cbf.filter`); the arguments are the flat entries :func:`barrier_terms` lists,
    as tuples or 1-D arrays. NaN throughout where d or t is 0.
    """
    z0, z1, z2 = z[0], z[1], z[2]
    h, e0, e1, e2, a0, a1, a2, sa0, sa1, sa2, t, ea, inv_d = _h_terms(rotation, inv_semi_axes, center, obstacle_center,
                                                                      obstacle_shape, z0, z1, z2)
    if inv_d != inv_d:  # d or t is 0 (or NaN): every term NaN
        nan = math.nan
        return nan, nan, nan, nan, nan, nan, nan, nan, nan, nan
    inv_sigma = inv_d / t
    rho_d3 = (1.0 - ea + t) * inv_d * inv_d * inv_d
    g0 = e0 * inv_d - sa0 * inv_sigma + rho_d3 * a0
    g1 = e1 * inv_d - sa1 * inv_sigma + rho_d3 * a1
    g2 = e2 * inv_d - sa2 * inv_sigma + rho_d3 * a2
    m0, m1, m2 = _inverse_radius_times(rotation, inv_semi_axes, g0, g1, g2)  # μ = Q̄ᵢ⁻¹g
    n0, n1, n2 = -a0 * inv_d, -a1 * inv_d, -a2 * inv_d
    l0, l1, l2 = lever[0], lever[1], lever[2]
    # ζ = μ × z − g × a + ℓ × η
    k0 = (m1 * z2 - m2 * z1) - (g1 * a2 - g2 * a1) + (l1 * n2 - l2 * n1)
    k1 = (m2 * z0 - m0 * z2) - (g2 * a0 - g0 * a2) + (l2 * n0 - l0 * n2)
    k2 = (m0 * z1 - m1 * z0) - (g0 * a1 - g1 * a0) + (l0 * n1 - l1 * n0)
    return h, n0, n1, n2, k0, k1, k2, m0, m1, m2


@numba.njit(cache=True, inline="always")
def pair_h(rotation, inv_semi_axes, center, obstacle_center, obstacle_shape, z0, z1, z2):
    """h alone, exactly as :func:`pair_terms` computes it (NaN where d or t is 0): the filter's trial virtual vectors
    (``z_refine``) need only h."""
    return _h_terms(rotation, inv_semi_axes, center, obstacle_center, obstacle_shape, z0, z1, z2)[0]


@numba.njit(cache=True, inline="always")
def _h_terms(rotation, inv_semi_axes, center, obstacle_center, obstacle_shape, z0, z1, z2):
    """h and the intermediate terms :func:`pair_terms` goes on from: (h, e (3), a = Q̄ᵢ⁻¹z (3), Q̄ⱼ²a (3), t, e·a,
    1/d), with h and 1/d NaN where d or t is 0."""
    s00, s01, s02, s11, s12, s22 = (obstacle_shape[0], obstacle_shape[1], obstacle_shape[2], obstacle_shape[3],
                                    obstacle_shape[4], obstacle_shape[5])
    e0, e1, e2 = obstacle_center[0] - center[0], obstacle_center[1] - center[1], obstacle_center[2] - center[2]
    a0, a1, a2 = _inverse_radius_times(rotation, inv_semi_axes, z0, z1, z2)
    d = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    sa0 = s00 * a0 + s01 * a1 + s02 * a2
    sa1 = s01 * a0 + s11 * a1 + s12 * a2
    sa2 = s02 * a0 + s12 * a1 + s22 * a2
    t = math.sqrt(a0 * sa0 + a1 * sa1 + a2 * sa2)
    ea = e0 * a0 + e1 * a1 + e2 * a2
    if d == 0.0 or t == 0.0:
        return math.nan, e0, e1, e2, a0, a1, a2, sa0, sa1, sa2, t, ea, math.nan
    inv_d = 1.0 / d
    return (ea - t - 1.0) * inv_d, e0, e1, e2, a0, a1, a2, sa0, sa1, sa2, t, ea, inv_d


@numba.njit(cache=True, inline="always")
def _inverse_radius_times(rotation, inv_semi_axes, v0, v1, v2):
    """Q̄ᵢ⁻¹v = R diag(1/q) Rᵀ v, through the ellipsoid's body frame."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (rotation[0], rotation[1], rotation[2], rotation[3], rotation[4],
                                                   rotation[5], rotation[6], rotation[7], rotation[8])
    w0, w1, w2 = inv_semi_axes[0], inv_semi_axes[1], inv_semi_axes[2]
    b0 = (r00 * v0 + r10 * v1 + r20 * v2) * w0
    b1 = (r01 * v0 + r11 * v1 + r21 * v2) * w1
    b2 = (r02 * v0 + r12 * v1 + r22 * v2) * w2
    return r00 * b0 + r01 * b1 + r02 * b2, r10 * b0 + r11 * b1 + r12 * b2, r20 * b0 + r21 * b1 + r22 * b2


def shape_entries(obstacle: Ellipsoid) -> tuple[float, ...]:
    """Upper triangle of Q̄ⱼ² = R diag(q²) Rᵀ, the obstacle constant :func:`barrier_terms` needs."""
    s = ((obstacle.rotation * obstacle.semi_axes**2) @ obstacle.rotation.T).tolist()
    return (s[0][0], s[0][1], s[0][2], s[1][1], s[1][2], s[2][2])


def barrier(ee: Ellipsoid, obstacle: Ellipsoid, z: np.ndarray, *, pivot: np.ndarray | None = None) -> BarrierValue:
    """Evaluate h and its gradients for the EE ellipsoid ``ee`` against ``obstacle``.

    Args:
        ee: the end-effector ellipsoid Eᵢ.
        obstacle: the obstacle ellipsoid Eⱼ.
        z: (3,) non-zero virtual vector (unit in the filter; any length here).
        pivot: (3,) point the rotation gradient turns about; default ``ee.center``. Pass the
            end-effector site to get the gradient the controller's rotation actually has.

    Returns:
        :class:`BarrierValue`.

    Example:
        >>> a, b = Ellipsoid.sphere([0.0, 0.0, 0.0], 0.1), Ellipsoid.sphere([1.0, 0.0, 0.0], 0.2)
        >>> value = barrier(a, b, np.array([1.0, 0.0, 0.0]))
        >>> round(value.h, 12), value.dh_dp
        (0.7, array([-1., -0., -0.]))
    """
    z = finite_array("z", z, (3,))
    if not np.any(z):
        raise ValueError("z must be non-zero; got [0, 0, 0]")
    lever = np.zeros(3) if pivot is None else ee.center - finite_array("pivot", pivot, (3,))
    terms = barrier_terms(
        tuple(ee.rotation.ravel().tolist()),
        tuple((1.0 / ee.semi_axes).tolist()),
        tuple(ee.center.tolist()),
        tuple(obstacle.center.tolist()),
        shape_entries(obstacle),
        tuple(z.tolist()),
        tuple(lever.tolist()),
    )
    return BarrierValue(h=terms.h, dh_dp=np.array(terms.eta), dh_dtheta=np.array(terms.zeta), dh_dz=np.array(terms.mu))


def separation_distance(ee: Ellipsoid, obstacle: Ellipsoid) -> float:
    """max over unit z of h: the distance between disjoint ellipsoids, negative when they overlap.

    Numerical: BFGS on z = v/‖v‖ with the analytic gradient (I − zzᵀ)μ/‖v‖, started from the
    centre-to-centre direction and the six world axis directions; the best value is returned.
    For overlapping ellipsoids the value is minus the smallest separating-axis penetration.

    Example:
        >>> a, b = Ellipsoid.sphere([0.0, 0.0, 0.0], 0.1), Ellipsoid.sphere([0.0, 1.0, 0.0], 0.2)
        >>> round(separation_distance(a, b), 9)
        0.7
    """
    def negative_h(v: np.ndarray) -> tuple[float, np.ndarray]:
        norm = float(np.linalg.norm(v))
        z = v / norm
        value = barrier(ee, obstacle, z)
        tangent = value.dh_dz - z * float(value.dh_dz @ z)
        return -value.h, -tangent / norm

    between = obstacle.center - ee.center
    starts = [between] if np.any(between) else []
    starts += list(np.vstack([np.eye(3), -np.eye(3)]))
    return max(-float(minimize(negative_h, start, jac=True, method="BFGS", options={"gtol": 1e-10}).fun) for start in starts)
