"""Cleaning an obstacle's fused point cloud (docs/perception.md), one pure function per stage.

The chain :func:`clean_cloud` applies: workspace bounds → optional voxel downsample → keep the
``keep_fraction`` (80 %) of points nearest the centroid → DBSCAN, keep the most populous cluster.

DBSCAN's radius ``eps`` is sized to the cloud itself: ``eps = eps_scale × (median distance from a
point to its min_points-th nearest neighbour)``. Any ``eps`` below the point spacing labels every
point noise; and a multiple of the *nearest*-neighbour distance is not enough either, because a
depth cloud's spacing varies with range and surface slope (on a randomly sampled surface 3× the
median NN distance holds about 6 neighbours, fewer than ``min_points = 10``, and DBSCAN shatters
the object into a hundred clusters). With the k-distance and ``eps_scale ≥ 1`` at least half the
points are core points by construction. If DBSCAN still labels every point noise (too few points,
or an explicit ``eps`` that is too small) the stage keeps its input and says so.

open3d (slow to import, ~1.5 s) is imported inside the functions that use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from aegis_gym.checks import count, float_in, positive_float

DEFAULT_KEEP_FRACTION = 0.8
DEFAULT_EPS_SCALE = 3.0  # × the 10-NN spacing: keeps a fused two-camera cloud whole (1.5 split off the sparser view)
DEFAULT_MIN_POINTS = 10
STAGES = ("raw", "workspace", "voxel", "nearest", "dbscan")


def _check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {points.shape}")
    return points


def _point_cloud(points: np.ndarray):
    import open3d

    return open3d.geometry.PointCloud(open3d.utility.Vector3dVector(points))


def crop_to_bounds(points: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Keep the points inside the axis-aligned box ``bounds`` ((3, 2) [min, max] per axis, inclusive).

    Example:
        >>> bounds = np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
        >>> crop_to_bounds(np.array([[0.5, 0.5, 0.5], [2.0, 0.5, 0.5]]), bounds).tolist()
        [[0.5, 0.5, 0.5]]
    """
    points = _check_points(points)
    bounds = np.asarray(bounds, dtype=np.float64)
    if bounds.shape != (3, 2) or np.any(bounds[:, 0] > bounds[:, 1]):
        raise ValueError(f"bounds must be a (3, 2) array of [min, max] rows with min <= max, got {bounds.tolist()}")
    inside = np.all((points >= bounds[:, 0]) & (points <= bounds[:, 1]), axis=1)
    return points[inside]


def keep_nearest_fraction(points: np.ndarray, fraction: float = DEFAULT_KEEP_FRACTION) -> np.ndarray:
    """Keep the ``ceil(fraction·n)`` points nearest the centroid (drops the farthest outliers).

    Example:
        >>> cloud = np.array([[0.0, 0, 0], [0.1, 0, 0], [-0.1, 0, 0], [0.0, 0.1, 0], [5.0, 0, 0]])
        >>> keep_nearest_fraction(cloud, 0.8).max(axis=0).tolist()
        [0.1, 0.1, 0.0]
    """
    points = _check_points(points)
    fraction = float_in("fraction", fraction, 0.0, 1.0, low_open=True)
    keep = math.ceil(fraction * len(points))
    if keep >= len(points):
        return points
    distance = np.linalg.norm(points - points.mean(axis=0), axis=1)
    return points[np.sort(np.argpartition(distance, keep - 1)[:keep])]


def neighbour_spacing(points: np.ndarray, k: int = 1) -> float:
    """Median distance from a point to its ``k``-th nearest neighbour (0.0 for fewer than k+1 points).

    Example:
        >>> neighbour_spacing(np.array([[0.0, 0, 0], [0.01, 0, 0], [0.03, 0, 0]]))
        0.01
    """
    from scipy.spatial import cKDTree

    points = _check_points(points)
    k = count("k", k)
    if len(points) <= int(k):
        return 0.0
    distances, _ = cKDTree(points).query(points, k=int(k) + 1)
    return float(np.median(distances[:, int(k)]))


@dataclass(frozen=True)
class ClusterResult:
    """Outcome of :func:`dbscan_largest_cluster`.

    Attributes:
        points: (m, 3) the most populous cluster, or the input when ``kept_input``.
        eps: the DBSCAN radius used (0.0 when DBSCAN did not run).
        n_clusters: clusters found (noise excluded).
        kept_input: True when DBSCAN labelled every point noise (or could not run) and the input
            was returned unchanged.
        reason: why the input was kept ("" otherwise).
    """

    points: np.ndarray
    eps: float
    n_clusters: int
    kept_input: bool
    reason: str = ""


def dbscan_largest_cluster(
    points: np.ndarray,
    eps: float | None = None,
    *,
    eps_scale: float = DEFAULT_EPS_SCALE,
    min_points: int = DEFAULT_MIN_POINTS,
) -> ClusterResult:
    """DBSCAN (open3d) and keep the most populous cluster.

    Args:
        points: (n, 3) cloud.
        eps: neighbourhood radius in metres; ``None`` sizes it to the cloud:
            ``eps_scale × neighbour_spacing(points, k=min_points)``.
        eps_scale: multiple of the k-distance used when ``eps`` is ``None``.
        min_points: neighbours (the point included) that make a core point.

    Returns:
        A :class:`ClusterResult`; when every point is noise the input comes back with
        ``kept_input=True`` and the reason.

    Example:
        >>> plate = np.stack(np.meshgrid(np.arange(20), np.arange(10), [0]), -1).reshape(-1, 3) * 0.01
        >>> cluster = dbscan_largest_cluster(np.vstack([plate, plate[:30] + 1.0]))
        >>> len(cluster.points), cluster.n_clusters
        (200, 2)
    """
    points = _check_points(points)
    min_points = count("min_points", min_points)
    if eps is None:
        eps = positive_float("eps_scale", eps_scale) * neighbour_spacing(points, k=min_points)
    else:
        eps = positive_float("eps (or None to size it to the cloud)", eps)
    if len(points) < min_points or eps <= 0.0:
        return ClusterResult(
            points, 0.0, 0, True, f"dbscan skipped: {len(points)} points (min_points={min_points}), input kept"
        )
    labels = np.asarray(_point_cloud(points).cluster_dbscan(eps=eps, min_points=min_points))
    clustered = labels >= 0
    if not clustered.any():
        return ClusterResult(
            points, eps, 0, True, f"dbscan labelled all {len(points)} points noise at eps={eps:.4g} m, input kept"
        )
    sizes = np.bincount(labels[clustered])
    return ClusterResult(points[labels == int(np.argmax(sizes))], eps, len(sizes), False)


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point (the centroid) per occupied cube of side ``voxel_size`` (open3d).

    Example:
        >>> cloud = np.array([[0.001, 0, 0], [0.002, 0, 0], [0.5, 0, 0]])
        >>> len(voxel_downsample(cloud, 0.01))
        2
    """
    points = _check_points(points)
    positive_float("voxel_size", voxel_size)
    if len(points) == 0:
        return points
    return np.asarray(_point_cloud(points).voxel_down_sample(float(voxel_size)).points, dtype=np.float64)


@dataclass(frozen=True)
class CleanedCloud:
    """Outcome of :func:`clean_cloud`.

    Attributes:
        points: (n, 3) cleaned cloud.
        stage_counts: points after each stage, keys :data:`STAGES` (``voxel`` equals
            ``workspace`` when downsampling is off).
        notes: fallbacks that happened (e.g. DBSCAN kept its input), in order.
    """

    points: np.ndarray
    stage_counts: dict[str, int]
    notes: tuple[str, ...] = field(default_factory=tuple)


def clean_cloud(
    points: np.ndarray,
    bounds: np.ndarray,
    *,
    keep_fraction: float = DEFAULT_KEEP_FRACTION,
    voxel_size: float | None = None,
    eps: float | None = None,
    eps_scale: float = DEFAULT_EPS_SCALE,
    min_points: int = DEFAULT_MIN_POINTS,
) -> CleanedCloud:
    """Workspace crop → optional voxel downsample → nearest ``keep_fraction`` → largest DBSCAN cluster.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> obstacle = rng.normal(loc=0.1, scale=0.01, size=(300, 3))
        >>> clutter = rng.uniform(-1.0, 1.0, size=(40, 3))
        >>> bounds = np.array([[-0.3, 0.3]] * 3)
        >>> cleaned = clean_cloud(np.vstack([obstacle, clutter]), bounds)
        >>> cleaned.stage_counts["raw"], bool(np.abs(cleaned.points - 0.1).max() < 0.05)
        (340, True)
    """
    points = _check_points(points)
    counts = {"raw": len(points)}
    points = crop_to_bounds(points, bounds)
    counts["workspace"] = len(points)
    if voxel_size is not None:
        points = voxel_downsample(points, voxel_size)
    counts["voxel"] = len(points)
    points = keep_nearest_fraction(points, keep_fraction)
    counts["nearest"] = len(points)
    notes: list[str] = []
    if len(points):
        cluster = dbscan_largest_cluster(points, eps, eps_scale=eps_scale, min_points=min_points)
        points = cluster.points
        if cluster.kept_input:
            notes.append(cluster.reason)
    counts["dbscan"] = len(points)
    return CleanedCloud(points, counts, tuple(notes))
