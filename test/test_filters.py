"""Which ranges make points, bearing windows, voxel downsampling."""
import numpy as np

from lidar_sweep.filters import VoxelGrid, bearing_mask, valid_ranges, voxel_downsample


def test_invalid_ranges_never_make_points():
    ranges = np.array([np.nan, np.inf, -np.inf, 0.0, 0.01, 0.02, 5.0, 12.0, 12.5, -1.0], dtype=np.float32)
    np.testing.assert_array_equal(valid_ranges(ranges, 0.02, 12.0),
                                  [False, False, False, False, False, True, True, True, False, False])
    # range_min 0 still drops exact zeros: never a point at the origin.
    assert not valid_ranges(np.array([0.0]), 0.0, 12.0)[0]


def test_bearing_windows_wrap_around():
    degrees = np.array([-170.0, -90.0, 0.0, 45.0, 90.0, 170.0, 190.0, 350.0])
    bearings = np.radians(degrees)
    np.testing.assert_array_equal(bearing_mask(bearings, [[-100, 100]]),
                                  [False, True, True, True, True, False, False, True])
    # [160, 200] keeps what is behind: 170°, 190° and −170° (= 190°).
    np.testing.assert_array_equal(bearing_mask(bearings, [[160, 200]]),
                                  [True, False, False, False, False, True, True, False])
    np.testing.assert_array_equal(bearing_mask(bearings, [[0, 10], [80, 95]]),
                                  [False, False, True, False, True, False, False, False])
    assert bearing_mask(bearings, []).all()


def test_voxel_downsample_centroids_mean_intensity_earliest_time():
    points = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.51, 0.0, 0.0], [0.52, 0.0, 0.0],
                       [-0.01, 0.0, 0.0]])
    intensity = np.array([10, 20, 30, 50, 7], dtype=np.float32)
    times = np.array([5.0, 4.0, 3.0, 2.0, 1.0])
    out, out_intensity, out_times = voxel_downsample(points, 0.1, intensity, times)
    assert len(out) == 3
    order = np.lexsort(out.T[::-1])
    out, out_intensity, out_times = out[order], out_intensity[order], out_times[order]
    np.testing.assert_allclose(out, [[-0.01, 0, 0], [0.02, 0.02, 0.02], [0.515, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(out_intensity, [7, 15, 40])
    np.testing.assert_allclose(out_times, [1.0, 4.0, 2.0])


def test_voxel_size_zero_is_identity():
    points = np.random.default_rng(0).random((10, 3))
    out, _, _ = voxel_downsample(points, 0.0)
    assert out is points or np.array_equal(out, points)


def test_voxel_grid_fed_in_parts_equals_fed_at_once():
    rng = np.random.default_rng(4)
    points = rng.uniform(-3, 3, (5000, 3))
    intensity = rng.uniform(0, 255, 5000)
    times = rng.uniform(0, 10, 5000)
    whole = VoxelGrid(0.25)
    whole.add(points, intensity, times)
    parts = VoxelGrid(0.25)
    for chunk in np.array_split(np.arange(5000), 7):
        parts.add(points[chunk], intensity[chunk], times[chunk])
    assert parts.occupied == whole.occupied < 5000
    for a, b in zip(whole.result(), parts.result()):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_voxel_grid_refuses_points_beyond_its_keys():
    import pytest
    with pytest.raises(ValueError, match="do not fit"):
        VoxelGrid(0.001).add(np.array([[5000.0, 0, 0]]), [0.0], [0.0])
