"""The rig simulator: determinism, LD19 statistics and timing, servo profile and lag, rays at the true shaft."""
import math
import time

import numpy as np
import pytest

from lidar_sweep.geometry import Mount
from lidar_sweep.scene import load_scene
from lidar_sweep.sim import DEFAULT_T0, Ld19Model, RigSimulator, ServoModel


@pytest.fixture(scope="module")
def room():
    return load_scene("room")


@pytest.fixture(scope="module")
def recording(room):
    """20 s of the default rig in the room."""
    simulator = RigSimulator(room, Mount.preset("perpendicular"), seed=5)
    return simulator, list(simulator.revolutions(20.0))


def test_same_seed_same_output_other_seed_other_output(room):
    def run(seed):
        simulator = RigSimulator(room, Mount.preset("perpendicular"), seed=seed)
        return list(simulator.revolutions(2.0)), simulator.angle_samples(2.0)

    (first, angles_a), (second, angles_b), (other, _) = run(7), run(7), run(8)
    assert len(first) == len(second) > 0
    for a, b in zip(first, second):
        for field in ("times", "bearings", "ranges", "intensities", "shaft_angles"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    np.testing.assert_array_equal(angles_a[0], angles_b[0])
    differ = [len(a.ranges) != len(b.ranges) or not np.array_equal(np.nan_to_num(a.ranges), np.nan_to_num(b.ranges))
              for a, b in zip(first, other)]
    assert all(differ)
    # Asking again from the same simulator repeats itself too (no hidden state).
    simulator = RigSimulator(room, Mount.preset("perpendicular"), seed=7)
    np.testing.assert_array_equal(next(iter(simulator.revolutions(1.0))).ranges, first[0].ranges)


def test_beam_counts_vary_within_the_real_range(recording):
    _, revolutions = recording
    counts = np.array([len(r.ranges) for r in revolutions])
    assert counts.min() >= 447 and counts.max() <= 461
    assert len(np.unique(counts)) >= 5
    assert abs(counts.mean() - 455) < 2


def test_revolution_timing_and_beam_layout(recording):
    _, revolutions = recording
    assert len(revolutions) in (199, 200)                       # 10 Hz; the last must end within the 20 s
    assert revolutions[0].t_start == DEFAULT_T0
    spacing = np.diff([r.t_end for r in revolutions])
    assert spacing.min() >= 0.098 - 1e-9 and spacing.max() <= 0.102 + 1e-9
    assert spacing.std() > 1e-4                                 # jittered, not a perfect clock
    for previous, revolution in zip(revolutions, revolutions[1:]):
        assert revolution.t_start == previous.t_end            # revolutions are back to back
    for revolution in revolutions[:10]:
        n = len(revolution.ranges)
        assert revolution.times[0] == revolution.t_start
        assert revolution.times[-1] == pytest.approx(revolution.t_start + revolution.scan_time, abs=1e-9)
        np.testing.assert_allclose(np.diff(revolution.times), revolution.scan_time / (n - 1), atol=1e-6)
        np.testing.assert_allclose(revolution.bearings, np.arange(n) * 2 * math.pi / (n - 1), atol=1e-12)
        assert revolution.time_increment == pytest.approx(revolution.scan_time / (n - 1))
        assert revolution.angle_increment == pytest.approx(2 * math.pi / (n - 1))


def test_dropouts_zeros_and_intensities_match_the_real_sensor(recording):
    _, revolutions = recording
    ranges = np.concatenate([r.ranges for r in revolutions])
    intensities = np.concatenate([r.intensities for r in revolutions])
    assert 0.03 < np.mean(np.isnan(ranges)) < 0.055
    assert 0.005 < np.mean(ranges == 0.0) < 0.014
    # Real dropouts come in runs: more NaN neighbours than independent dropouts would give.
    nan = np.isnan(ranges)
    assert np.mean(nan[1:][nan[:-1]]) > 0.3
    returned = np.isfinite(ranges)
    assert intensities.min() >= 0 and intensities.max() <= 255
    np.testing.assert_array_equal(intensities, np.round(intensities))
    assert np.all(intensities[~returned] == 0)
    assert 200 < np.median(intensities[returned]) < 250


def test_range_noise_is_10mm_against_the_exact_ray_cast(recording, room):
    simulator, revolutions = recording
    measured, exact = [], []
    for revolution in revolutions[:60]:
        # Recast independently from the reported truth (bearing, true shaft angle) of every beam.
        origins, directions = simulator.mount.rays(revolution.bearings, revolution.shaft_angles)
        measured.append(revolution.ranges)
        exact.append(room.ray_cast(origins, directions))
    measured, exact = np.concatenate(measured), np.concatenate(exact)
    ok = np.isfinite(measured) & (measured > 0)
    errors = measured[ok] - exact[ok]
    assert 0.0093 < errors.std() < 0.0107
    assert abs(errors.mean()) < 0.0005
    assert np.max(np.abs(errors)) < 0.07


def test_beams_use_the_lagged_shaft_at_their_own_time(recording):
    simulator, revolutions = recording
    servo = simulator.servo
    times = np.concatenate([r.times for r in revolutions])
    shaft = np.concatenate([r.shaft_angles for r in revolutions])
    residual = np.degrees(shaft - servo.command(times - servo.lag))
    assert abs(residual.std() - servo.shaft_jitter) < 0.005          # only the shaft jitter is left
    # Against the unlagged command the shaft is behind by speed·lag = 1.5° while it moves.
    moving = np.abs(np.degrees(servo.command(times))) < 80
    behind = np.degrees(servo.command(times[moving]) - shaft[moving])
    assert np.median(np.abs(behind)) == pytest.approx(30.0 * 0.05, abs=0.05)
    # The shaft angle changes within a revolution (a 0.1 s revolution covers 3° of the sweep).
    assert np.ptp(np.degrees(revolutions[20].shaft_angles)) > 2.5


def test_triangle_profile_limits_speed_and_dwell():
    servo = ServoModel(limits=(-60, 30), speed=45, dwell=0.5, t_ref=0.0)
    assert servo.leg_time == pytest.approx(2.0) and servo.period == pytest.approx(5.0)
    t = np.array([0.0, 1.0, 2.0, 2.25, 2.5, 3.5, 4.5, 4.75, 5.0])
    expected = [-60, -15, 30, 30, 30, -15, -60, -60, -60]
    np.testing.assert_allclose(np.degrees(servo.command(t)), expected, atol=1e-9)
    ramp = np.degrees(np.diff(servo.command(np.linspace(0.2, 1.8, 50))) / np.diff(np.linspace(0.2, 1.8, 50)))
    np.testing.assert_allclose(ramp, 45.0, rtol=1e-9)
    # Phase shifts the cycle: phase 0.5 at t_ref starts halfway through (2.5 s in: at the top, starting down).
    shifted = ServoModel(limits=(-60, 30), speed=45, dwell=0.5, phase=0.5, t_ref=0.0)
    np.testing.assert_allclose(shifted.command(t), servo.command(t + 2.5), atol=1e-12)
    legs = servo.legs(0.0, 10.0)
    assert legs == [(0.0, 2.0), (2.5, 4.5), (5.0, 7.0), (7.5, 9.5)]


def test_smooth_profile_is_gentle_at_the_turnarounds():
    servo = ServoModel(profile="smooth", limits=(-90, 90), speed=30, t_ref=0.0)
    t = np.linspace(0.0, 24.0, 24001)
    angle = np.degrees(servo.command(t))
    assert angle.min() == pytest.approx(-90) and angle.max() == pytest.approx(90)
    speed = np.diff(angle) / np.diff(t)
    assert np.max(np.abs(speed)) == pytest.approx(30 * math.pi / 2, rel=1e-3)
    assert abs(speed[0]) < 0.1 and abs(speed[5999]) < 0.1           # at rest at the lower and upper limits
    assert np.max(np.abs(np.diff(speed))) < 0.1                      # no jumps in speed


def test_angle_samples_report_the_command(room):
    servo = ServoModel(rate=50.0)
    simulator = RigSimulator(room, Mount.preset("parallel"), servo=servo)
    times, angles = simulator.angle_samples(4.0)
    assert times.size == 201
    np.testing.assert_allclose(np.diff(times), 0.02, atol=1e-6)   # float64 at 1.7e9 s: 0.24 µs steps
    np.testing.assert_allclose(angles, servo.command(times))
    jittery = RigSimulator(room, Mount.preset("parallel"), servo=ServoModel(rate=50.0, stamp_jitter=0.002))
    stamps, values = jittery.angle_samples(4.0)
    np.testing.assert_allclose(values, angles)                      # the command is exact, only stamps move
    assert 0.001 < np.std(stamps - times) < 0.003 and np.all(np.diff(stamps) > 0)


def test_beyond_12_m_there_is_no_return():
    corridor = load_scene("corridor")
    # A level scan (parallel mount at 0) along a 30 m corridor: the ends are beyond the LD19's reach.
    servo = ServoModel(limits=(-1, 1), speed=1, shaft_jitter=0.0)
    simulator = RigSimulator(corridor, Mount.preset("parallel"), servo=servo, seed=2)
    revolutions = list(simulator.revolutions(1.0))
    exact = np.concatenate([r.exact_ranges for r in revolutions])
    ranges = np.concatenate([r.ranges for r in revolutions])
    far = exact > 12.0
    assert far.sum() > 20
    assert np.all(np.isnan(ranges[far]))
    assert np.nanmax(ranges) <= 12.0 + 0.05


def test_models_refuse_bad_settings(room):
    with pytest.raises(ValueError, match="limits"):
        ServoModel(limits=(10, -10))
    with pytest.raises(ValueError, match="profile"):
        ServoModel(profile="sine")
    with pytest.raises(ValueError, match="speed"):
        ServoModel(speed=0)
    with pytest.raises(ValueError, match="range_noise"):
        Ld19Model(range_noise=-0.01)
    with pytest.raises(ValueError, match="seed"):
        RigSimulator(room, Mount.preset("parallel"), seed=-1)


def test_a_minute_simulates_in_a_few_seconds(room):
    simulator = RigSimulator(room, Mount.preset("perpendicular"))
    start = time.perf_counter()
    beams = sum(len(r.ranges) for r in simulator.revolutions(60.0))
    elapsed = time.perf_counter() - start
    assert beams > 590 * 447
    assert elapsed < 10.0, f"60 s of recording took {elapsed:.1f} s to simulate"


def test_model_statistics_are_close_to_the_real_recording(real_bag, recording):
    import rosbag
    counts, nan, zero, spacing = [], 0, 0, []
    with rosbag.Bag(str(real_bag)) as bag:
        previous = None
        for _, msg, _ in bag.read_messages(topics=["/scan"]):
            ranges = np.asarray(msg.ranges)
            counts.append(ranges.size)
            nan += int(np.isnan(ranges).sum())
            zero += int((ranges == 0).sum())
            stamp = msg.header.stamp.to_sec()
            if previous is not None:
                spacing.append(stamp - previous)
            previous = stamp
    total = float(sum(counts))
    _, revolutions = recording
    simulated = np.concatenate([r.ranges for r in revolutions])
    assert abs(np.mean(counts) - np.mean([len(r.ranges) for r in revolutions])) < 2.0
    assert abs(nan / total - np.mean(np.isnan(simulated))) < 0.01
    assert abs(zero / total - np.mean(simulated == 0)) < 0.004
    assert abs(np.mean(spacing) - 0.1) < 0.001


def test_sensor_layout_is_the_same_rig_measured_clockwise(room):
    simulator = RigSimulator(room, Mount.preset("perpendicular"), seed=4)
    driver = list(simulator.revolutions(1.0))
    sensor = list(simulator.revolutions(1.0, layout="sensor"))
    assert [len(r.ranges) for r in sensor] == [len(r.ranges) for r in driver]
    for a, b in zip(driver, sensor):
        n = len(b.ranges)
        assert (b.t_start, b.scan_time) == (a.t_start, a.scan_time)
        np.testing.assert_allclose(b.times - b.t_start, (np.arange(n) + 0.5) * b.scan_time / n, atol=1e-6)
        np.testing.assert_allclose(b.bearings, -(np.arange(n) + 0.5) * 2 * math.pi / n)
        origins, directions = simulator.mount.rays(b.bearings, b.shaft_angles)
        np.testing.assert_array_equal(b.exact_ranges, room.ray_cast(origins, directions))
    with pytest.raises(ValueError, match="layout"):
        next(simulator.revolutions(1.0, layout="sideways"))


def test_a_longer_recording_begins_like_a_shorter_one(room):
    simulator = RigSimulator(room, Mount.preset("perpendicular"), seed=9)
    short, long = list(simulator.revolutions(3.05)), list(simulator.revolutions(7.0))
    for a, b in zip(short, long):
        np.testing.assert_array_equal(a.ranges, b.ranges)
        np.testing.assert_array_equal(a.times, b.times)
