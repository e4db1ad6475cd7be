"""Which ranges make points, bearing windows, voxel downsampling."""
import numpy as np

from lidar_sweep.filters import VoxelGrid, bearing_mask, in_bearing_windows, valid_ranges, voxel_downsample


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


def test_bearing_windows_full_circle_and_wrap_are_one_rule():
    """The windows of keep_bearings and of the LD19 driver's crop_windows: 360° or wider is the whole circle
    (whatever the remainder), from > to wraps counter-clockwise through 0°, [a, a] is one bearing."""
    degrees = np.array([-170.0, 0.0, 5.0, 40.0, 90.0, 180.0, 355.0, 400.0])
    for whole in ([0, 360], [0, 400], [-180, 540], [90, 450]):
        assert in_bearing_windows(degrees, [whole]).all(), whole
        assert bearing_mask(np.radians(degrees), [whole]).all(), whole
    # [350, 10]: the 20° around 0° (355°, 0°, 5°; 400° = 40° is outside), as the driver's crop expects.
    np.testing.assert_array_equal(in_bearing_windows(degrees, [[350, 10]]),
                                  [False, True, True, False, False, False, True, False])
    np.testing.assert_array_equal(in_bearing_windows(degrees, [[40, 40]]),
                                  [False, False, False, True, False, False, False, True])
    assert not in_bearing_windows(degrees, []).any()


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


def test_voxels_reach_a_span_from_the_first_point_not_a_distance_from_the_origin():
    """Keys count cells from the first point's: a cloud far from the origin (a robot 5 km out in odom) is
    voxelled as one near it; one wider than 2^21 voxels along an axis is refused, naming why, as are points
    that are not finite."""
    import pytest

    from lidar_sweep.filters import VoxelRangeError
    rng = np.random.default_rng(14)
    points = rng.uniform(-2, 2, (3000, 3))
    intensity, times = rng.uniform(0, 255, 3000), rng.uniform(0, 9, 3000)
    far = points + [5000.0, -3000.0, 20.0]
    near_grid, far_grid = VoxelGrid(0.001), VoxelGrid(0.001)
    near_grid.add(points, intensity, times)
    far_grid.add(far, intensity, times)
    assert far_grid.occupied == near_grid.occupied > 2000
    np.testing.assert_allclose(far_grid.result()[0], near_grid.result()[0] + [5000.0, -3000.0, 20.0], atol=1e-9)
    np.testing.assert_array_equal(voxel_downsample(far, 0.001, intensity, times)[2], far_grid.result()[2])
    with pytest.raises(VoxelRangeError, match=r"spans more than 2097152 voxels of 0\.001 m \(2097 m\) along x"):
        far_grid.add(far[:10] + [2100.0, 0, 0], intensity[:10], times[:10])     # 2^21 mm is 2097 m
        far_grid.result()
    with pytest.raises(VoxelRangeError, match="not finite"):
        voxel_downsample(np.array([[0.0, 0, 0], [np.nan, 0, 0]]), 0.05)


class _ReferenceVoxelGrid:
    """VoxelGrid as it was before its runs (one sorted array re-reduced with everything on every part):
    the semantics the faster one keeps."""

    def __init__(self, size):
        self.size = float(size)
        self._keys = np.zeros(0, dtype=np.int64)
        self._sums = np.zeros((0, 3))
        self._intensity = np.zeros(0)
        self._count = np.zeros(0)
        self._earliest = np.zeros(0)

    def add(self, points, intensity, times):
        points = np.asarray(points, dtype=np.float64)
        if not len(points):
            return
        cells = np.floor(points / self.size).astype(np.int64) + (1 << 20)
        keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
        keys = np.concatenate([self._keys, keys])
        unique, inverse = np.unique(keys, return_inverse=True)
        inverse = inverse.reshape(-1)
        count = unique.size

        def reduce(previous, new):
            return np.bincount(inverse, np.concatenate([previous, new]), count)

        self._sums = np.stack([reduce(self._sums[:, k], points[:, k]) for k in range(3)], axis=1)
        self._intensity = reduce(self._intensity, np.asarray(intensity, dtype=np.float64))
        self._count = reduce(self._count, np.ones(len(points)))
        earliest = np.full(count, np.inf)
        np.minimum.at(earliest, inverse, np.concatenate([self._earliest, np.asarray(times, dtype=np.float64)]))
        self._earliest = earliest
        self._keys = unique

    def result(self):
        return (self._sums / self._count[:, None], (self._intensity / self._count).astype(np.float32),
                self._earliest.copy())


def test_voxel_grid_matches_the_reference_on_a_growing_and_revisited_map():
    """Random parts of different sizes, each partly over new ground and partly over voxels seen before
    (some in the oldest runs, some in the newest), some empty: the same voxels, in the same (key) order,
    with the same centroids, mean intensities and earliest times as the reference."""
    rng = np.random.default_rng(12)
    grid, reference = VoxelGrid(0.05), _ReferenceVoxelGrid(0.05)
    for part in range(60):
        size = int(rng.choice([0, 1, 7, 300, 2000, 6000]))
        ahead = rng.uniform(-1, 1, (size, 3)) + [0.5 * part, 0, 0]            # new ground
        back = rng.uniform(-1, 1, (size // 2, 3)) * [0.5 * part + 1, 1, 1]    # anywhere seen so far
        points = np.concatenate([ahead, back])
        intensity = rng.uniform(0, 255, len(points)).astype(np.float32)
        times = rng.uniform(0, 100, len(points))
        grid.add(points, intensity, times)
        reference.add(points, intensity, times)
        if part % 20 == 19:           # reading the result midway changes nothing
            assert grid.occupied == len(reference.result()[0])
            for got, expected in zip(grid.result(), reference.result()):
                np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    assert len(grid._runs) == 1
    points, intensity, times = grid.result()
    expected_points, expected_intensity, expected_times = reference.result()
    assert grid.occupied == len(expected_points) > 100000
    np.testing.assert_allclose(points, expected_points, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(intensity, expected_intensity)
    np.testing.assert_array_equal(times, expected_times)


def test_voxel_grid_keeps_several_runs_while_fed():
    """A growing map is held as runs (else each part would cost the whole map): after many parts over new
    ground there is more than one run, each sorted, no key in two."""
    rng = np.random.default_rng(3)
    grid = VoxelGrid(0.1)
    grid.GATHER_POINTS = 1000        # each part reduced as it comes
    for part in range(50):
        grid.add(rng.uniform(0, 1, (1000, 3)) + [part, 0, 0], np.zeros(1000), np.zeros(1000))
    assert len(grid._runs) > 1
    keys = np.concatenate([run[0] for run in grid._runs])
    assert np.unique(keys).size == keys.size == grid.occupied
    assert all((np.diff(run[0]) > 0).all() for run in grid._runs)


def test_voxel_grid_gathers_parts_over_ground_seen_before_and_not_over_new_ground():
    """Parts over the same room are reduced several at a time (at most GATHER_POINTS waiting), parts over new
    ground one by one; either way the cloud is that of the grid that reduces every part as it comes."""
    rng = np.random.default_rng(21)
    for room in (True, False):
        gathering, one_by_one = VoxelGrid(0.05), VoxelGrid(0.05)
        one_by_one.GATHER_POINTS = 1
        reduced, most_waiting = [], 0
        original = gathering._add_part

        def counted(points, intensity, times, reduced=reduced, original=original):
            reduced.append(len(points))
            original(points, intensity, times)

        gathering._add_part = counted
        for part in range(40):
            # A room: 1000 voxels, seen again by every part; new ground: each part 3 m on from the last.
            points = rng.uniform(0, 0.5, (5000, 3)) + ([0, 0, 0] if room else [3.0 * part, 0, 0])
            intensity, times = rng.uniform(0, 255, 5000), part + rng.uniform(0, 1, 5000)
            gathering.add(points, intensity, times)
            one_by_one.add(points, intensity, times)
            most_waiting = max(most_waiting, gathering._waiting_points)
        assert gathering.occupied == one_by_one.occupied
        for got, expected in zip(gathering.result(), one_by_one.result()):
            np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
        if room:       # the first two alone (new ground, then seen before), then gathered
            assert reduced[:2] == [5000, 5000] and min(reduced[2:]) > 5000 and sum(reduced) == 40 * 5000
            assert most_waiting < VoxelGrid.GATHER_POINTS
        else:
            assert reduced == [5000] * 40 and most_waiting == 0


def test_empty_voxel_grid_gives_an_empty_cloud():
    points, intensity, times = VoxelGrid(0.1).result()
    assert points.shape == (0, 3) and intensity.size == 0 and times.size == 0


def test_voxel_grid_store_spans_blocks():
    """More voxels than one block of the store holds, revisited across blocks: the same as the reference."""
    rng = np.random.default_rng(8)
    grid, reference = VoxelGrid(0.01), _ReferenceVoxelGrid(0.01)
    for part in range(4):
        points = rng.uniform(0, 1, (60000, 3))         # 10^6 cells: nearly every point a voxel of its own
        points[:20000] = points[:20000] * 0.05         # ... but these crowd into few voxels, seen again
        times = rng.uniform(0, 10, len(points))
        grid.add(points, np.full(len(points), part), times)
        reference.add(points, np.full(len(points), part), times)
    assert grid.occupied > 2 << 16
    for got, expected in zip(grid.result(), reference.result()):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_voxel_downsample_equals_the_grid_fed_once():
    rng = np.random.default_rng(5)
    points = rng.uniform(-2, 2, (20000, 3))
    intensity, times = rng.uniform(0, 255, 20000).astype(np.float32), rng.uniform(0, 9, 20000)
    grid = VoxelGrid(0.1)
    grid.add(points, intensity, times)
    for got, expected in zip(voxel_downsample(points, 0.1, intensity, times), grid.result()):
        np.testing.assert_array_equal(got, expected)
    reference = _ReferenceVoxelGrid(0.1)
    reference.add(points, intensity, times)
    for got, expected in zip(voxel_downsample(points, 0.1, intensity, times), reference.result()):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_voxel_grid_fed_voxelled_passes_matches_the_reference():
    """Parts of one point a voxel in key order (passes the assembler has voxelled) take the grid's short way:
    the same result as the reference."""
    rng = np.random.default_rng(21)
    grid, reference = VoxelGrid(0.1), _ReferenceVoxelGrid(0.1)
    for part in range(12):
        points, intensity, times = voxel_downsample(rng.uniform(-1, 1, (4000, 3)) + [0.3 * part, 0, 0], 0.1,
                                                    rng.uniform(0, 255, 4000), rng.uniform(0, 5, 4000))
        grid.add(points, intensity, times)
        reference.add(points, intensity, times)
    for got, expected in zip(grid.result(), reference.result()):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def _crowded_points(rng, count, half_width, size):
    """``count`` points in a cube of ``half_width``, most voxels of ``size`` holding several (in any order)."""
    centres = rng.uniform(-half_width, half_width, (count // 4, 3))
    points = np.repeat(centres, 4, axis=0) + rng.uniform(-0.3 * size, 0.3 * size, (len(centres) * 4, 3))
    return points[rng.permutation(len(points))]


def test_a_map_that_drifts_away_from_its_first_part_is_keyed_again_and_stays_the_same():
    """Parts moving 2 km one way at 1 mm voxels, seen again on the way: past 2^20 voxels from where the keys
    counted from, the map's keys are counted from the centre again (each run shifted), and the cloud is the
    reference's, in the same order."""
    rng = np.random.default_rng(15)
    grid, reference = VoxelGrid(0.001), _ReferenceVoxelGrid(0.001)
    grid.GATHER_POINTS = 1
    origins = []
    for part, x in enumerate(np.linspace(-1040.0, 1040.0, 25)):
        points = rng.uniform(0, 0.05, (400, 3)) + [x, 0, 0]
        if part % 3 == 2:     # and somewhere seen before
            points = np.concatenate([points, rng.uniform(0, 0.05, (400, 3)) + [-1040.0, 0, 0]])
        intensity, times = rng.uniform(0, 255, len(points)), rng.uniform(0, 9, len(points))
        grid.add(points, intensity, times)
        reference.add(points, intensity, times)
        origins.append(tuple(grid._origin))
    assert len(set(origins)) > 2 and len(grid._runs) > 1
    for got, expected in zip(grid.result(), reference.result()):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-9)


def test_voxel_grid_one_part_is_the_reference_bit_for_bit_however_wide():
    """A part is ordered by its voxels' numbers in its own bounding box, by one, two or three 16-bit radix
    passes, or by the keys themselves where the box holds more than 2^48 voxels: each way gives the reference's
    voxels in key order with the same sums in the same order, so the same bits."""
    from lidar_sweep import filters
    rng = np.random.default_rng(31)
    widths = {}
    for size, half_width in ((0.1, 0.02), (0.1, 1.0), (0.05, 8.0), (0.01, 300.0), (0.01, 9000.0)):
        points = _crowded_points(rng, 4000, half_width, size)
        if half_width < size:
            points = np.abs(points) % (0.9 * size) + 0.001       # all in one voxel
        intensity = rng.uniform(0, 255, len(points)).astype(np.float32)
        times = rng.uniform(0, 10, len(points))
        local, bits = filters._local_keys(*filters._cells(points, size, filters._centre))
        widths[None if local is None else bits if bits <= 16 else 32 if bits <= 32 else 48] = True
        grid, reference = VoxelGrid(size), _ReferenceVoxelGrid(size)
        grid.add(points, intensity, times)
        reference.add(points, intensity, times)
        assert grid.occupied < len(points)
        for got, expected in zip(grid.result(), reference.result()):
            np.testing.assert_array_equal(got, expected)
    assert widths.keys() >= {0, 32, 48, None} and any(0 < key <= 16 for key in widths if key is not None)


def test_voxel_grid_earliest_time_whatever_the_order_of_the_times():
    """A voxel's earliest time is its first point's where times rise in the order fed, its least where they
    fall inside a few voxels (taken one by one) or many (reduceat): each the reference's, exactly."""
    rng = np.random.default_rng(32)
    points = _crowded_points(rng, 8000, 1.0, 0.05)
    rising = np.sort(rng.uniform(0, 10, len(points)))
    few_falls = rising.copy()
    few_falls[rng.choice(len(points), 5, replace=False)] -= 5.0
    ties = np.round(rising, 1)                          # equal times side by side: not a fall
    for times in (rising, few_falls, ties, rng.uniform(0, 10, len(points))):
        grid, reference = VoxelGrid(0.05), _ReferenceVoxelGrid(0.05)
        for part in np.array_split(np.arange(len(points)), 3):
            grid.add(points[part], np.zeros(part.size), times[part])
            reference.add(points[part], np.zeros(part.size), times[part])
        np.testing.assert_array_equal(grid.result()[2], reference.result()[2])
        once = _ReferenceVoxelGrid(0.05)
        once.add(points, np.zeros(len(points)), times)
        np.testing.assert_array_equal(voxel_downsample(points, 0.05, None, times)[2], once.result()[2])
