"""Each cleaning stage on constructed clouds, and the chain."""

from __future__ import annotations

import numpy as np
import pytest

from aegis_gym.perception import (
    clean_cloud,
    crop_to_bounds,
    dbscan_largest_cluster,
    keep_nearest_fraction,
    neighbour_spacing,
    voxel_downsample,
)
from aegis_gym.perception.clean import DEFAULT_EPS_SCALE, STAGES

BOUNDS = np.array([[-0.3, 0.3], [-0.3, 0.3], [0.92, 1.5]])


def grid_plate(n_x: int, n_y: int, spacing: float, origin=(0.0, 0.0, 1.0)) -> np.ndarray:
    x, y = np.meshgrid(np.arange(n_x) * spacing, np.arange(n_y) * spacing)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1) + origin


def sphere_surface(n: int, radius: float, center, seed: int = 0) -> np.ndarray:
    directions = np.random.default_rng(seed).normal(size=(n, 3))
    return center + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)


def test_crop_to_bounds_is_inclusive_and_exact():
    points = np.array([[0.0, 0.0, 1.0], [0.3, -0.3, 0.92], [0.31, 0.0, 1.0], [0.0, 0.0, 0.9], [0.0, 0.0, 1.6]])
    np.testing.assert_array_equal(crop_to_bounds(points, BOUNDS), points[:2])
    assert crop_to_bounds(np.zeros((0, 3)), BOUNDS).shape == (0, 3)
    with pytest.raises(ValueError, match=r"bounds must be a \(3, 2\) array"):
        crop_to_bounds(points, BOUNDS[:, ::-1])
    with pytest.raises(ValueError, match=r"points must have shape \(n, 3\), got \(5, 2\)"):
        crop_to_bounds(points[:, :2], BOUNDS)


def test_keep_nearest_fraction_drops_the_farthest_fifth():
    rng = np.random.default_rng(1)
    core = rng.normal(scale=0.01, size=(80, 3))
    outliers = rng.normal(size=(20, 3)) * 0.05 + np.sign(rng.normal(size=(20, 3))) * 0.5
    kept = keep_nearest_fraction(np.vstack([core, outliers]), 0.8)
    assert len(kept) == 80
    np.testing.assert_array_equal(kept, core)  # order preserved, every outlier gone
    assert len(keep_nearest_fraction(core[:3], 0.8)) == 3  # ceil(2.4)
    assert len(keep_nearest_fraction(np.zeros((0, 3)))) == 0
    with pytest.raises(ValueError, match=r"fraction must be a finite number in \(0.0, 1.0\]; got 0.0"):
        keep_nearest_fraction(core, 0.0)


def test_neighbour_spacing_of_a_grid():
    plate = grid_plate(10, 10, 0.004)
    assert neighbour_spacing(plate) == pytest.approx(0.004)
    assert neighbour_spacing(plate, k=4) == pytest.approx(0.004)  # 4 edge neighbours at one step
    assert neighbour_spacing(plate, k=5) == pytest.approx(0.004 * np.sqrt(2))
    assert neighbour_spacing(plate[:1]) == 0.0


def test_dbscan_keeps_the_largest_cluster_and_drops_noise():
    plate = grid_plate(30, 20, 0.005)  # the obstacle: 600 points
    fragment = grid_plate(8, 5, 0.005, origin=(0.5, 0.0, 1.0))  # another object, 40 points
    rng = np.random.default_rng(2)
    noise = rng.uniform([-0.2, -0.2, 1.05], [0.3, 0.3, 1.3], size=(25, 3))  # flying pixels
    result = dbscan_largest_cluster(np.vstack([fragment, plate, noise]))
    assert not result.kept_input and result.reason == ""
    assert result.n_clusters == 2
    np.testing.assert_array_equal(result.points, plate)
    assert result.eps == pytest.approx(DEFAULT_EPS_SCALE * neighbour_spacing(np.vstack([fragment, plate, noise]), k=10))


def test_sized_eps_keeps_a_randomly_sampled_surface_whole():
    """3 x the median nearest-neighbour distance would shatter this cloud; the k-distance does not."""
    shell = sphere_surface(3000, 0.05, [0.0, 0.0, 1.1])
    nn = neighbour_spacing(shell, k=1)
    shattered = dbscan_largest_cluster(shell, 3.0 * nn)
    assert shattered.n_clusters > 10 and len(shattered.points) < 0.8 * len(shell)
    whole = dbscan_largest_cluster(shell)
    assert whole.n_clusters == 1
    assert len(whole.points) >= 0.99 * len(shell)


def test_too_small_eps_labels_everything_noise_and_keeps_the_input():
    plate = grid_plate(20, 20, 0.005)
    result = dbscan_largest_cluster(plate, eps=0.001)
    assert result.kept_input and result.n_clusters == 0
    np.testing.assert_array_equal(result.points, plate)
    assert result.reason == "dbscan labelled all 400 points noise at eps=0.001 m, input kept"


def test_dbscan_with_too_few_points_keeps_the_input():
    result = dbscan_largest_cluster(grid_plate(3, 2, 0.01))
    assert result.kept_input and len(result.points) == 6
    assert result.reason == "dbscan skipped: 6 points (min_points=10), input kept"
    with pytest.raises(ValueError, match=r"eps \(or None to size it to the cloud\) must be a finite number > 0"):
        dbscan_largest_cluster(grid_plate(3, 2, 0.01), eps=-1.0)
    with pytest.raises(ValueError, match="min_points must be an integer >= 1; got 0"):
        dbscan_largest_cluster(grid_plate(3, 2, 0.01), min_points=0)


def test_voxel_downsample_bounds_the_count_and_keeps_the_extent():
    plate = grid_plate(40, 40, 0.001)  # 1600 points over 3.9 cm
    down = voxel_downsample(plate, 0.01)
    assert 16 <= len(down) <= 25  # 4 x 4 cells of 1 cm, or 5 x 5 when the grid is offset by half a cell
    assert np.all((down >= plate.min(axis=0)) & (down <= plate.max(axis=0)))  # centroids of real points
    gap = np.linalg.norm(plate[:, None, :] - down[None, :, :], axis=2).min(axis=1)
    assert gap.max() < 0.01 * np.sqrt(2)  # every input point is represented within its cell
    assert voxel_downsample(np.zeros((0, 3)), 0.01).shape == (0, 3)
    with pytest.raises(ValueError, match="voxel_size must be a finite number > 0; got 0"):
        voxel_downsample(plate, 0)


def test_clean_cloud_chain_counts_every_stage():
    obstacle = sphere_surface(1500, 0.04, [0.1, 0.0, 1.0], seed=3)
    table = grid_plate(60, 60, 0.01, origin=(-0.3, -0.3, 0.9))  # below the workspace
    far = sphere_surface(200, 0.03, [0.25, 0.25, 1.2], seed=4)  # a second object, smaller
    outside = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 2.0]])
    cleaned = clean_cloud(np.vstack([obstacle, table, far, outside]), BOUNDS)
    counts = cleaned.stage_counts
    assert tuple(counts) == STAGES
    assert counts["raw"] == 1500 + 3600 + 200 + 2
    assert counts["workspace"] == counts["voxel"] == 1700
    assert counts["nearest"] == 1360
    assert cleaned.notes == ()
    assert counts["dbscan"] == len(cleaned.points) > 1200
    assert np.all(np.linalg.norm(cleaned.points - [0.1, 0.0, 1.0], axis=1) < 0.0400001)


def test_clean_cloud_records_the_dbscan_fallback_and_handles_empty_clouds():
    plate = grid_plate(20, 20, 0.005)
    cleaned = clean_cloud(plate, BOUNDS, eps=1e-4)
    assert cleaned.stage_counts["dbscan"] == cleaned.stage_counts["nearest"] == 320
    assert cleaned.notes == ("dbscan labelled all 320 points noise at eps=0.0001 m, input kept",)
    empty = clean_cloud(np.zeros((0, 3)), BOUNDS)
    assert empty.stage_counts == dict.fromkeys(STAGES, 0) and empty.points.shape == (0, 3)


def test_clean_cloud_voxel_stage():
    plate = grid_plate(100, 100, 0.001)
    cleaned = clean_cloud(plate, BOUNDS, voxel_size=0.005)
    assert cleaned.stage_counts["workspace"] == 10000
    assert 400 <= cleaned.stage_counts["voxel"] <= 441  # 20 x 20 (or 21 x 21 offset) cells of 5 mm
    assert cleaned.stage_counts["nearest"] == int(np.ceil(0.8 * cleaned.stage_counts["voxel"]))
