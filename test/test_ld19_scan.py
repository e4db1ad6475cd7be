"""LD19 driver core, ROS-free: revolutions, stamps, beam layout, conventions, bins, holes, crop windows.

Byte streams come from lidar_sweep.ld19_stream (the emitter the pty tests use) and are delivered in reads of
random size and delay, as a host would see them; every scan is checked against the beams that made it."""
import numpy as np
import pytest

from lidar_sweep import ld19
from lidar_sweep import ld19_stream as stream

RANGE_TOL = 0.0005 + 1e-6   # the sensor reports whole millimetres; float32 adds a little
ANGLE_TOL = 0.05            # deg: 0.01-degree packet angles spread over 12 points


def deliver(packets, driver, seed=0, read_period=(0.005, 0.03), latency=0.001, stalls=0.0):
    """Feed (completion time, bytes) packets to driver as reads at random times, each late by a random delay
    (exponential, mean `latency`) and, with probability `stalls`, by a further 20-80 ms."""
    rng = np.random.RandomState(seed)
    done = np.array([t for t, _ in packets])
    data = [p for _, p in packets]
    scans, t, j = [], done[0], 0
    while j < len(data):
        t += rng.uniform(*read_period)
        k = int(np.searchsorted(done, t, side="right"))
        if k > j:
            delay = rng.exponential(latency) + (rng.uniform(0.02, 0.08) if rng.random_sample() < stalls else 0.0)
            scans += driver.feed(b"".join(data[j:k]), t + delay)
            j = k
    return scans


class Truth:
    """All simulated beams in time order: time, sensor angle (deg), range."""

    def __init__(self, revolutions):
        self.times = np.concatenate([r.times for r in revolutions])
        self.theta = np.mod(-np.degrees(np.concatenate([r.bearings for r in revolutions])), 360.0)
        self.ranges = np.concatenate([r.ranges for r in revolutions])

    def match(self, scan, window=0.02):
        """For each beam of scan: (index of its truth beam, angle error deg, time error s)."""
        theta = np.mod(360.0 - np.degrees(scan.beam_angles()), 360.0)
        times = scan.beam_times()
        per_s = 1.0 / np.median(np.diff(self.times))
        half = int(window * per_s) + 1
        centre = np.searchsorted(self.times, times)
        cand = np.clip(centre[:, None] + np.arange(-half, half + 1), 0, self.times.size - 1)
        near = np.abs(self.times[cand] - times[:, None]) < window
        dtheta = np.abs(np.mod(self.theta[cand] - theta[:, None] + 180.0, 360.0) - 180.0)
        dtheta[~near] = np.inf
        best = cand[np.arange(len(theta)), np.argmin(dtheta, axis=1)]
        angle_err = np.abs(np.mod(self.theta[best] - theta + 180.0, 360.0) - 180.0)
        return best, angle_err, np.abs(self.times[best] - times)


def check_native_scans(scans, truth, time_tol, holes=False):
    """Every beam of every native scan is one truth beam: right bearing, range and time; none lost.

    holes: packets were lost, so beams may read NaN where the truth has a range (but never the reverse)."""
    assert scans
    used = []
    for scan in scans:
        best, angle_err, time_err = truth.match(scan)
        assert angle_err.max() < ANGLE_TOL
        assert time_err.max() < time_tol
        r, expected = scan.ranges, truth.ranges[best]
        if holes:
            assert np.all(np.isnan(r)[np.isnan(expected)])
        else:
            assert np.array_equal(np.isnan(r), np.isnan(expected))
        finite = ~np.isnan(r)
        assert np.max(np.abs(r[finite] - expected[finite])) <= RANGE_TOL
        used.append(best)
    used = np.concatenate(used)
    assert np.unique(used).size == used.size          # no truth beam twice
    first, last = used.min(), used.max()
    assert used.size == last - first + 1              # and none skipped between the first and the last


def revolutions(seconds=2.0, t0=1000.0, **kw):
    return list(stream.synthetic_revolutions(t0, duration=seconds, **kw))


def test_stamps_reject_heavy_scheduling_jitter():
    """Reads late by 4 ms on average and stalled by 20-80 ms one time in ten: the sensor clock keeps every beam
    time within 2 ms once the envelope has seen a prompt read (it starts with the first packets)."""
    revs = revolutions(4.0)
    scans = deliver(list(stream.packets_from_revolutions(revs)), ld19.Ld19Driver(), seed=5, latency=0.004,
                    stalls=0.1)
    assert len(scans) == 37  # the first (seen from its middle) and those while the clock settles are dropped
    check_native_scans(scans, Truth(revs), time_tol=0.002)
    # Prompt reads: the envelope settles on the truth within the timestamps' averaged-out quantisation.
    scans = deliver(list(stream.packets_from_revolutions(revs)), ld19.Ld19Driver(), seed=5, latency=0.0)
    check_native_scans(scans[5:], Truth(revs), time_tol=0.0003)


@pytest.mark.parametrize("direction", ["ccw", "sensor"])
def test_native_scans_match_truth_under_read_jitter(direction):
    revs = revolutions(3.05)
    driver = ld19.Ld19Driver(direction=direction)
    scans = deliver(list(stream.packets_from_revolutions(revs)), driver, seed=1)
    # A partial revolution (from 123.4 deg), then whole ones: each is published once, except two while the
    # clock's envelope settles (SensorClock.SETTLE) and the last, whose end (the next wrap) never comes.
    assert [len(r.times) for r in revs[1:]] == [450] * 30
    assert len(scans) == 27
    check_native_scans(scans, Truth(revs), time_tol=0.002)
    for scan in scans:
        assert len(scan.ranges) == 450
        assert scan.scan_time == pytest.approx(0.1, abs=2e-4)
        assert abs(scan.time_increment) == pytest.approx(0.1 / 450, rel=1e-3)
        if direction == "ccw":
            assert scan.angle_increment > 0 > scan.time_increment
        else:
            assert scan.angle_increment < 0 < scan.time_increment
        assert 0.0 <= scan.angle_min <= 2 * np.pi and 0.0 <= scan.angle_max <= 2 * np.pi
        assert scan.range_min == 0.02 and scan.range_max == 12.0


def test_direction_convention_obstacle_on_the_right():
    """A near object 85..95 deg clockwise of the sensor's zero is on the right: REP-103 bearing -90 deg."""
    revs = revolutions(0.5)
    for rev in revs:
        theta = np.mod(-np.degrees(rev.bearings), 360.0)
        rev.ranges[:] = 5.0
        rev.ranges[(theta > 85.0) & (theta < 95.0)] = 1.0
    for direction in ("ccw", "sensor"):
        scans = deliver(list(stream.packets_from_revolutions(revs)), ld19.Ld19Driver(direction=direction))
        assert scans
        for scan in scans:
            near = scan.ranges < 2.0
            # The object spans 10 deg: about 12 of the ~450 beams (the check below must not pass on none).
            assert 10 <= np.count_nonzero(near) <= 14, np.count_nonzero(near)
            bearings = np.degrees(scan.beam_angles()[near])
            assert np.all((bearings > 264.9) & (bearings < 275.1))
            y = scan.ranges[near] * np.sin(scan.beam_angles()[near])
            assert np.all(y < -0.99)  # to the right of the laser's x axis


def test_stamp_is_beam_zero_time():
    revs = revolutions(1.0)
    truth = Truth(revs)
    for direction in ("ccw", "sensor"):
        for scan in deliver(list(stream.packets_from_revolutions(revs)), ld19.Ld19Driver(direction=direction)):
            best, _, _ = truth.match(scan)
            assert abs(scan.stamp - truth.times[best[0]]) < 0.002
            # sensor order: beam 0 is the revolution's first measured beam; ccw: its last.
            first_or_last = best.min() if direction == "sensor" else best.max()
            assert best[0] == first_or_last


def test_fixed_bins_resample_to_exactly_n():
    revs = revolutions(2.0, rate_hz=9.3)   # 484 points a revolution: several per bin sometimes
    truth = Truth(revs)
    for bins in (360, 1000):
        scans = deliver(list(stream.packets_from_revolutions(revs)), ld19.Ld19Driver(bins=bins), seed=2)
        assert scans
        for scan in scans:
            assert len(scan.ranges) == bins and len(scan.intensities) == bins
            assert scan.angle_increment == pytest.approx(2 * np.pi / bins)
            assert scan.angle_min == pytest.approx(np.pi / bins)
            # Each bin holds the nearest valid return of the beams that fell in it, NaN when none did.
            step = 360.0 / bins
            times = scan.beam_times()
            bin_theta = 360.0 - np.degrees(scan.beam_angles())   # sensor angle of each bin's centre
            rev = next(r for r in revs if r.times[0] < times.mean() < r.times[-1])
            rev_beams = (truth.times >= rev.times[0]) & (truth.times <= rev.times[-1])
            theta, rng = truth.theta[rev_beams], truth.ranges[rev_beams]
            # Packet angles are 0.01 deg: a beam within 0.02 deg of a bin edge may land in either bin.
            sensor_bin = bins - 1 - np.arange(bins)
            # The truth's ranges hold NaN (no return), compared on purpose: NumPy 1.17 warns of it.
            with np.errstate(invalid="ignore"):
                for j, b in enumerate(sensor_bin):
                    lo, hi = b * step, (b + 1) * step
                    core = rng[(theta >= lo + 0.02) & (theta < hi - 0.02)]
                    near = rng[(theta >= lo - 0.02) & (theta < hi + 0.02)]
                    got = scan.ranges[j]
                    if np.isnan(got):
                        assert not np.any(core >= 0)
                    elif got == 0:
                        assert not np.any(core > 0) and np.any(near == 0)
                    else:
                        assert np.nanmin(np.abs(near - got)) <= RANGE_TOL         # one of its beams' ranges
                        assert not np.any(core[core > 0] < got - RANGE_TOL)     # and the nearest of them
            # A bin's time is when the sensor pointed at its centre.
            sweep_time = np.interp(bin_theta, theta, truth.times[rev_beams])
            inside = (bin_theta > theta.min()) & (bin_theta < theta.max())
            assert np.max(np.abs(sweep_time[inside] - times[inside])) < 0.002


def test_lost_packet_leaves_a_hole_and_a_long_gap_drops_the_revolution():
    revs = revolutions(1.5)
    packets = list(stream.packets_from_revolutions(revs))
    truth = Truth(revs)
    whole = deliver(packets, ld19.Ld19Driver())
    one_lost = packets[:200] + packets[201:]
    scans = deliver(one_lost, ld19.Ld19Driver())
    assert len(scans) == len(whole)
    holed = [s for s in scans if np.count_nonzero(np.isnan(s.ranges)) >= 12 + 0]
    assert all(len(s.ranges) == 450 for s in scans)
    lost_time = packets[200][0]
    hit = [s for s in holed if min(s.stamp, s.beam_times()[-1]) < lost_time < max(s.stamp, s.beam_times()[-1])]
    assert len(hit) == 1
    _best, angle_err, _ = truth.match(hit[0])
    assert angle_err.max() < ANGLE_TOL   # beams after the hole are still where they were measured
    # Five packets in a row (48 deg) is more than max_hole: that revolution is not published at all.
    driver = ld19.Ld19Driver()
    scans = deliver(packets[:200] + packets[205:], driver)
    assert len(scans) == len(whole) - 1
    assert driver.assembler.dropped == len(revs) - 1 - len(scans)  # all but the last, never ended, are counted


def test_silence_breaks_the_revolution_in_progress():
    revs = revolutions(2.0)
    packets = list(stream.packets_from_revolutions(revs))
    late = [(t + 0.5, p) for t, p in packets[300:]]   # 0.5 s of silence mid-revolution, then the rest, later
    driver = ld19.Ld19Driver()
    scans = deliver(packets[:300] + late, driver)
    whole = deliver(packets, ld19.Ld19Driver())
    # The revolution the silence broke, and two while the clock settles again after it.
    assert len(scans) == len(whole) - 3
    truth_late = Truth(revs)
    truth_late.times[truth_late.times > packets[300][0] - 0.01] += 0.5
    for scan in scans:
        _best, angle_err, time_err = truth_late.match(scan)
        assert angle_err.max() < ANGLE_TOL and time_err.max() < 0.002


def test_crop_windows_blank_bearings():
    revs = revolutions(1.0, no_return_fraction=0.0, zero_fraction=0.0)
    packets = list(stream.packets_from_revolutions(revs))
    plain = deliver(packets, ld19.Ld19Driver())
    cropped = deliver(packets, ld19.Ld19Driver(crop_windows=[(80.0, 100.0), (350.0, 10.0)]))
    assert len(plain) == len(cropped)
    for a, b in zip(plain, cropped):
        bearing = np.mod(np.degrees(a.beam_angles()), 360.0)
        inside = ((bearing >= 80) & (bearing <= 100)) | (bearing >= 350) | (bearing <= 10)
        assert np.all(np.isnan(b.ranges[inside])) and not np.any(np.isnan(a.ranges))
        np.testing.assert_array_equal(a.ranges[~inside], b.ranges[~inside])
        assert np.count_nonzero(inside) == pytest.approx(40 / 360 * len(a.ranges), abs=3)


def test_no_return_and_zero_readings():
    revs = revolutions(1.0, no_return_fraction=0.2, zero_fraction=0.1)
    scans = deliver(list(stream.packets_from_revolutions(revs)), ld19.Ld19Driver())
    check_native_scans(scans, Truth(revs), time_tol=0.002)
    ranges = np.concatenate([s.ranges for s in scans])
    assert 0.15 < np.mean(np.isnan(ranges)) < 0.25 and 0.05 < np.mean(ranges == 0.0) < 0.15
    intens = np.concatenate([s.intensities for s in scans])
    assert np.all(intens[np.isnan(ranges)] == 0)


def test_without_sensor_timestamps_host_times_are_used():
    revs = revolutions(1.5)
    packets = list(stream.packets_from_revolutions(revs))
    parser = ld19.Ld19Parser()
    batch = parser.feed(b"".join(p for _, p in packets))
    blank = ld19.encode_packets(batch.speed, batch.start_angle * 100, batch.distance, batch.intensity,
                                batch.end_angle * 100, 0)   # firmware that sends no timestamps
    packets = [(t, blank[47 * k:47 * (k + 1)]) for k, (t, _) in enumerate(packets)]
    driver = ld19.Ld19Driver()
    scans = deliver(packets, driver, read_period=(0.001, 0.002), latency=1e-5)
    assert not driver.clock.usable
    check_native_scans(scans, Truth(revs), time_tol=0.002)


def test_rig_simulator_stream_matches_its_truth():
    from lidar_sweep import geometry, scene, sim
    rig = sim.RigSimulator(scene.load_scene("room"), geometry.Mount.preset("perpendicular"))
    revs = list(stream.clockwise_revolutions(rig, 2.0, t0=1000.0))
    scans = deliver(list(stream.packets_from_revolutions(revs)), ld19.Ld19Driver(), seed=3)
    assert len(scans) >= len(revs) - 6  # the first and those while the clock settles are not published
    check_native_scans(scans, Truth(revs), time_tol=0.002)
    counts = {len(s.ranges) for s in scans}
    assert len(counts) > 1   # the native beam count follows the sensor, revolution by revolution


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="direction"):
        ld19.Ld19Driver(direction="up")
    with pytest.raises(ValueError, match="bins"):
        ld19.Ld19Driver(bins=-1)


def test_valid_packets_with_absurd_fields_never_raise():
    """Packets that pass the CRC but carry nonsense (any angles, speeds, timestamps), mixed with a good stream:
    the driver neither raises nor publishes a scan that is not a whole, plausible revolution."""
    rng = np.random.RandomState(11)
    k = 3000
    nonsense = ld19.encode_packets(rng.randint(0, 65536, k), rng.randint(0, 36000, k),
                                   rng.randint(0, 65536, (k, 12)), rng.randint(0, 256, (k, 12)),
                                   rng.randint(0, 36000, k), rng.randint(0, 30000, k))
    good = [p for _, p in stream.packets_from_revolutions(revolutions(1.0))]
    pieces = [nonsense[47 * i:47 * (i + 1)] for i in range(k)]
    mixed = b"".join(pieces[:1000]) + b"".join(good) + b"".join(pieces[1000:])
    for seed, data in enumerate((nonsense, mixed)):
        driver = ld19.Ld19Driver(bins=seed * 360)
        t = 0.0
        scans = []
        for i in range(0, len(data), 300):
            t += 300 / 17600.0
            scans += driver.feed(data[i:i + 300], t)
        assert driver.parser.packets == len(data) // 47
        for scan in scans:
            assert 0.025 < scan.scan_time < 1.0 and len(scan.ranges) > 0


def test_emitter_refuses_counter_clockwise_revolutions():
    """The rig simulator's own SimulatedRevolution lays beams out counter-clockwise in time (as the manufacturer's
    driver publishes them); an LD19 cannot send that, so the emitter says so instead of sending nonsense."""
    from lidar_sweep import geometry, scene, sim
    rig = sim.RigSimulator(scene.load_scene("room"), geometry.Mount.preset("perpendicular"))
    with pytest.raises(ValueError, match="clockwise_revolutions"):
        list(stream.packets_from_revolutions(rig.revolutions(0.5, t0=1000.0)))
    assert list(stream.packets_from_revolutions(stream.clockwise_revolutions(rig, 0.5, t0=1000.0)))


def test_packets_lost_at_a_revolutions_edges_keep_the_beam_count():
    revs = revolutions(1.5)
    packets = list(stream.packets_from_revolutions(revs))
    truth = Truth(revs)
    starts = ld19.Ld19Parser().feed(b"".join(p for _, p in packets)).start_angle
    wrap = int(np.flatnonzero(np.diff(starts) < 0)[5]) + 1   # a packet starting just after a wrap, mid-stream
    for lost in (wrap - 2, wrap - 1, wrap, wrap + 1):      # before, straddling (its start before 360), after
        scans = deliver(packets[:lost] + packets[lost + 1:], ld19.Ld19Driver(), seed=lost)
        assert all(len(s.ranges) == 450 for s in scans), (lost, [len(s.ranges) for s in scans])
        check_native_scans(scans, truth, time_tol=0.002, holes=True)
        lost_beams = sum(np.count_nonzero(np.isnan(s.ranges) & ~np.isnan(truth.ranges[truth.match(s)[0]]))
                         for s in scans)
        assert 6 <= lost_beams <= 12  # 12 points a packet, some of which may have been no-returns anyway


def stalled_packets(kind, t0, seconds, packets_per_second=380):
    """(completion time, bytes) of valid packets that never form a revolution: ``stopped`` (speed 0, the
    angle standing still), ``fast`` (speed 65535 deg/s, angles turning), ``stuck`` (a normal speed, angles
    swinging between 10 and 100 deg without ever wrapping)."""
    count = int(seconds * packets_per_second)
    times = t0 + np.arange(count) / packets_per_second
    k = np.arange(count)
    if kind == "stopped":
        speed, start = 0, np.full(count, 4321.0)
    elif kind == "fast":
        speed, start = 65535, np.mod(k * 950.0, 36000.0)
    else:
        speed, start = 3600, 1000.0 + 9000.0 * np.abs(np.sin(k / 40.0))
    data = ld19.encode_packets(speed, start, np.full((count, 12), 2000), np.full((count, 12), 200),
                               start + (0 if kind == "stopped" else 80), np.mod(times * 1000.0, 30000.0))
    size = ld19.PACKET_LEN
    return [(t, data[i * size:(i + 1) * size]) for i, t in enumerate(times)]


@pytest.mark.parametrize("kind,reason", [("stopped", "motor stopped (speed 0"), ("fast", "65535 deg/s out of range"),
                                         ("stuck", "packet angles never wrap (they stay within 10.0-")])
def test_valid_packets_without_revolutions_are_named_and_not_kept(kind, reason):
    driver = ld19.Ld19Driver()
    packets = stalled_packets(kind, 1000.0, 0.8)
    assert deliver(packets, driver) == [] and driver.stall_reason(packets[-1][0]) is None   # not yet 1 s
    packets = stalled_packets(kind, 1000.8, 4.0)
    assert deliver(packets, driver) == []
    assert reason in driver.stall_reason(packets[-1][0] + 0.05)
    assert driver.stalls == 1
    # What was collected is let go once a second: no pile of points that can never make a revolution.
    assert sum(p.size for p in driver.assembler._points["theta"]) <= 1.1 * 380 * 12
    # A sensor that spins up again publishes again, and the reason is gone.
    revs = list(stream.synthetic_revolutions(1005.0, duration=1.5, seed=3))
    scans = deliver(list(stream.packets_from_revolutions(revs)), driver)
    assert len(scans) >= 5 and driver.stall_reason(1006.5) is None
