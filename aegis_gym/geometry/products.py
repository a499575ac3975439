"""Small fixed-size products for compiled hot paths, summed in the order numpy sums them.

A compiled loop (numba) replaces a handful of numpy calls on a per-step path, but a float sum
depends on its order: these kernels add the terms as numpy did where the recorded results come
from (numpy 1.26, OpenBLAS on x86-64), so the compiled path gives those values bit for bit. A
3 × 3 matrix product is OpenBLAS's: one fused multiply-add per term, k ascending; its 3 × 3
matrix-vector product starts from the middle term and fuses the first, then the last; the stacked
matrix-vector ``np.einsum("nij,nj->ni")`` pairs its first and last terms, then adds the middle one.
Elsewhere (another BLAS, a CPU without FMA) numpy's own sums differ from these in the last bits,
as they differ between machines already.

Example:
    >>> turned = np.array([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])  # a frame at x = 1, 90° about z
    >>> one = np.zeros(1, dtype=np.int64)
    >>> centers, rotations = pose_in_frames(np.array([[1.0, 0.0, 0.0]]), turned, one, np.array([[0.1, 0.0, 0.0]]),
    ...                                     np.eye(3)[None], one + 1, 2)
    >>> centers.tolist()[1], bool((rotations[1] == turned[0]).all()), bool(np.isnan(centers[0]).all())
    ([1.0, 0.1, 0.0], True, True)
"""

from __future__ import annotations

import numba
import numpy as np
from numba.core import types
from numba.extending import intrinsic

from aegis_gym.geometry.rotations import quat_into_matrix

__all__ = ["fma", "matmul3", "matvec3", "pose_in_frames", "pose_in_quat_frame"]


@intrinsic
def fma(typingctx, a, b, c):
    """a·b + c rounded once (LLVM's ``fma``), callable from compiled code only."""
    signature = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, sig, args):
        return builder.fma(*args)

    return signature, codegen


@numba.njit(cache=True, inline="always")
def matmul3(a, b, out):
    """``out = a @ b`` for 3 × 3 matrices (``b`` may be a transposed view), OpenBLAS's sums."""
    for i in range(3):
        for j in range(3):
            out[i, j] = fma(a[i, 2], b[2, j], fma(a[i, 1], b[1, j], a[i, 0] * b[0, j]))


@numba.njit(cache=True, inline="always")
def matvec3(a, x, out):
    """``out = a @ x`` for a 3 × 3 matrix and a 3-vector, OpenBLAS's sums."""
    for i in range(3):
        out[i] = fma(a[i, 2], x[2], fma(a[i, 0], x[0], a[i, 1] * x[1]))


@numba.njit(cache=True)
def pose_in_quat_frame(position, quat, center, rotation):
    """An ellipsoid given in a frame, placed at the frame's pose ``position``, ``quat`` (x, y, z, w): p + R·c, R·S.

    Returns:
        The world centre (3,), rotation (3, 3), and False instead of True (and NaN) for a quaternion that
        ``quat_to_matrix`` refuses (a non-finite entry, a squared norm below 1e-12).
    """
    world_center, world_rotation = np.full(3, np.nan), np.full((3, 3), np.nan)
    frame = np.empty((3, 3))
    if not quat_into_matrix(quat, frame):
        return world_center, world_rotation, False
    matvec3(frame, center, world_center)
    for i in range(3):
        world_center[i] += position[i]
    matmul3(frame, rotation, world_rotation)
    return world_center, world_rotation, True


@numba.njit(cache=True)
def pose_in_frames(frame_positions, frame_rotations, frame_of, centers, rotations, rows, count):
    """Ellipsoids given in frames, placed in the world: centres p + R·c and rotations R·S of frame ``frame_of[n]``.

    Args:
        frame_positions, frame_rotations: (F, 3) and (F, 3, 3) world poses of the frames.
        frame_of: (N,) int64, the frame each ellipsoid rides in.
        centers, rotations: (N, 3) and (N, 3, 3), the ellipsoids in their frames (the semi-axes do not change).
        rows, count: each ellipsoid's row (int64) among ``count`` rows.

    Returns:
        (count, 3) world centres and (count, 3, 3) world rotations, NaN in the rows no ellipsoid has.
    """
    world_centers, world_rotations = np.full((count, 3), np.nan), np.full((count, 3, 3), np.nan)
    for n in range(frame_of.size):
        frame, row = frame_of[n], rows[n]
        r, c = frame_rotations[frame], centers[n]
        for i in range(3):
            world_centers[row, i] = frame_positions[frame, i] + ((r[i, 0] * c[0] + r[i, 2] * c[2]) + r[i, 1] * c[1])
        matmul3(r, rotations[n], world_rotations[row])
    return world_centers, world_rotations
