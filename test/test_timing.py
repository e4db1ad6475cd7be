"""Per-beam timing from each scan's own fields, both stamp conventions, and angle interpolation."""
import numpy as np

from lidar_sweep.timing import (
    ScanBatch,
    beam_time_span,
    beam_times,
    first_beam_times,
    interpolate_angles,
    last_beam_times,
    strictly_inside,
)


def batch_of(counts, stamps, scan_time=0.1):
    counts = np.array(counts)
    k = counts.size
    return ScanBatch(np.array(stamps, dtype=float), counts, np.zeros(k), 2 * np.pi / (counts - 1),
                     np.full(k, scan_time) / (counts - 1), np.full(k, scan_time),
                     np.ones(counts.sum(), np.float32), np.zeros(counts.sum(), np.float32))


def test_beam_times_follow_each_scans_own_count():
    batch = batch_of([447, 461], [10.0, 10.1])
    t = beam_times(batch, "start")
    assert t.size == 447 + 461
    # Each scan's last beam is exactly scan_time after its first, whatever its count.
    assert t[446] - t[0] == np.float64(0.1) or abs(t[446] - t[0] - 0.1) < 1e-12
    assert abs(t[-1] - 10.2) < 1e-12
    assert abs(t[447] - 10.1) < 1e-12
    # The bearing of the last beam is 2π for both (not 446·2π/454 as a 455-beam assumption would give).
    bearings = batch.bearings()
    assert abs(bearings[446] - 2 * np.pi) < 1e-9 and abs(bearings[-1] - 2 * np.pi) < 1e-9


def test_end_stamp_means_last_beam_at_stamp():
    batch = batch_of([440, 473], [20.1, 20.2])
    np.testing.assert_allclose(first_beam_times(batch, "end"), [20.0, 20.1])
    np.testing.assert_allclose(last_beam_times(batch, "end"), [20.1, 20.2])
    np.testing.assert_allclose(first_beam_times(batch, "start"), [20.1, 20.2])


def test_zero_scan_time_falls_back_to_increments():
    batch = batch_of([101], [5.0])._replace(scan_time=np.zeros(1))
    np.testing.assert_allclose(first_beam_times(batch, "end"), [5.0 - 100 * 0.1 / 100])


def test_interpolation_exact_linear_and_never_extrapolated():
    ts = np.array([0.0, 1.0, 2.0, 5.0, 6.0])
    angles = np.array([0.0, 10.0, 20.0, 50.0, 60.0])
    queries = np.array([-0.1, 0.0, 0.5, 1.0, 2.0, 2.5, 5.0, 5.5, 6.0, 6.1])
    values, ok = interpolate_angles(ts, angles, queries, max_gap=1.5)
    np.testing.assert_array_equal(ok, [False, True, True, True, True, False, True, True, True, False])
    np.testing.assert_allclose(values[ok], [0.0, 5.0, 10.0, 20.0, 50.0, 55.0, 60.0])
    assert np.isnan(values[~ok]).all()


def test_a_sample_between_two_wide_gaps_is_an_angle_and_the_gaps_are_not():
    ts = np.array([0.0, 3.0, 6.0, 6.5])
    values, ok = interpolate_angles(ts, ts * 10.0, np.array([1.0, 3.0, 4.0, 6.0, 6.25]), max_gap=1.5)
    np.testing.assert_array_equal(ok, [False, True, False, True, True])
    np.testing.assert_allclose(values[ok], [30.0, 60.0, 62.5])


def test_strictly_inside_intervals_that_touch():
    starts, ends = np.array([1.0, 2.0, 5.0]), np.array([2.0, 3.0, 6.0])
    times = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 5.5, 6.0, 7.0, np.nan])
    np.testing.assert_array_equal(strictly_inside(times, starts, ends),
                                  [False, False, True, False, True, False, False, False, True, False, False, False])
    assert not strictly_inside(times, np.zeros(0), np.zeros(0)).any()


def test_interpolation_with_no_samples():
    values, ok = interpolate_angles(np.zeros(0), np.zeros(0), np.array([1.0, 2.0]), 0.1)
    assert not ok.any() and np.isnan(values).all()


def test_negative_time_increment_beams_listed_against_the_turn():
    # ld19_driver lists beams counter-clockwise while the LD19 turns clockwise: beam 0 is the latest, and
    # time_increment is negative; t_i = t_first + i·time_increment still holds.
    forward = batch_of([451], [30.0])
    reverse = forward._replace(time_increment=-forward.time_increment)
    t = beam_times(reverse, "start")
    assert abs(t[0] - 30.0) < 1e-12 and abs(t[-1] - 29.9) < 1e-12
    earliest, latest = beam_time_span(reverse, "start")
    np.testing.assert_allclose([earliest[0], latest[0]], [29.9, 30.0])
    # Stamped at the end of the revolution: the latest beam, which is beam 0 here.
    np.testing.assert_allclose(first_beam_times(reverse, "end"), [30.0])
    np.testing.assert_allclose(beam_time_span(forward, "end"), [[29.9], [30.0]])
