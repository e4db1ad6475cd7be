"""ROS-free parts of the live pipeline: obstacle scan, rolling window, time-jump detection, the live assembler's
batching and earlier publication, the TF quaternion."""
import math

import numpy as np
import pytest

from lidar_sweep import config as configuration
from lidar_sweep.assembler import SweepAssembler
from lidar_sweep.cloud import Cloud
from lidar_sweep.geometry import LaserTransforms, Mount, quaternion_from_matrix, rotation_about_axis
from lidar_sweep.live import (
    ARRIVAL_GRACE,
    STAMP_FAR_FROM_CLOCK,
    STAMP_ZERO,
    JumpDetector,
    LiveAssembler,
    RollingWindow,
)
from lidar_sweep.obstacle import ObstacleScanGeometry, nearest_per_bearing
from lidar_sweep.poses import FixedFramePoses, TransformStore

from test_assembler import wall  # noqa: F401  (fixture)


def test_obstacle_scan_keeps_the_nearest_point_in_the_band_per_bearing():
    geometry = ObstacleScanGeometry.full_circle(360, 0.05, 10.0)
    points = np.array([
        [2.0, 0.0, 0.5],      # bearing 0: in the band
        [1.0, 0.0, 2.5],      # bearing 0, nearer but above the band
        [3.0, 0.0, 0.0],      # bearing 0, farther
        [0.0, 1.5, -0.05],    # bearing 90
        [-2.0, -1e-9, 0.2],   # bearing -180 (= 180): wraps to beam 0 of -180
        [0.01, 0.0, 0.3],     # nearer than range_min
        [0.0, -4.0, -0.3],    # bearing -90, below the band
    ])
    ranges = nearest_per_bearing(points, geometry, -0.1, 1.5)
    bearing = lambda deg: int(round((math.radians(deg) - geometry.angle_min) / geometry.angle_increment))  # noqa: E731
    assert ranges.dtype == np.float32 and ranges.size == 360
    assert ranges[bearing(0)] == pytest.approx(2.0)
    assert ranges[bearing(90)] == pytest.approx(1.5)
    assert ranges[bearing(-180)] == pytest.approx(2.0)
    assert np.isnan(ranges[bearing(-90)])                 # seen only outside the band: unknown, not free
    assert np.isfinite(ranges).sum() == 3
    free = nearest_per_bearing(points, geometry, -0.1, 1.5, empty=math.inf)
    assert np.isinf(free[bearing(-90)]) and np.isinf(free).sum() == 357
    assert np.isnan(nearest_per_bearing(np.zeros((0, 3)), geometry, -0.1, 1.5)).all()
    assert geometry.angle_max == pytest.approx(math.pi - math.radians(1.0))


def test_rolling_window_keeps_the_last_seconds():
    window = RollingWindow(2.0)
    for k in range(10):
        times = k + np.linspace(0.0, 0.9, 10)
        window.add(Cloud(np.full((10, 3), float(k)), np.zeros(10, np.float32), times))
    cloud = window.cloud()
    assert cloud.times.min() >= 9.9 - 2.0 and cloud.times.max() == pytest.approx(9.9)
    assert set(np.unique(cloud.points[:, 0])) == {7.0, 8.0, 9.0}
    window.clear()
    assert window.cloud().size == 0


def offer_all(jumps, messages):
    """[(jump, [items])] for (topic, stamp, clock, wall) messages; the item is (topic, stamp)."""
    out = []
    for topic, stamp, clock, now in messages:
        admission = jumps.offer(topic, stamp, (topic, stamp), clock, now)
        out.append((admission.jump, [item for _, item in admission.items]))
    return out


def steady(t0, wall0, seconds, clock_offset=0.0):
    """Scans at 10 Hz and angles at 50 Hz from t0, delivered at once, in arrival order; the clock reads
    the stamps + clock_offset."""
    messages = []
    for k in range(int(round(seconds * 50))):
        t = t0 + k / 50.0
        now = wall0 + k / 50.0
        messages.append(("servo/angle", t, t + clock_offset, now))
        if k % 5 == 4:
            messages.append(("scan", t, t + clock_offset, now))
    return messages


def admitted(results):
    return [item for _, items in results for item in items]


@pytest.mark.parametrize("clock_offset", [0.0, 1e8], ids=["data on the clock", "data off the clock"])
def test_jump_detector_ignores_zero_and_wild_stamps_and_a_late_burst(clock_offset):
    """Off the clock: a simulator's own t0 on the wall clock, a bag played without --clock."""
    jumps = JumpDetector(threshold=1.0)
    messages = steady(1000.0, 0.0, 2.0, clock_offset=clock_offset)
    # An unstamped publisher (stamp 0) every 0.1 s, one wild stamp each way, a NaN.
    noise = [("servo/angle", 0.0, 0.05 + 0.1 * k) for k in range(20)]
    noise += [("servo/angle", 5e8, 0.51), ("scan", 1.0, 0.71), ("scan", float("nan"), 0.91)]
    for topic, stamp, at in noise:
        messages.append((topic, stamp, 1000.0 + at + clock_offset, at))
    messages.sort(key=lambda m: m[3])
    results = offer_all(jumps, messages)
    assert not any(jump for jump, _ in results)
    good = [(m[0], m[1]) for m in messages if 100.0 < m[1] < 1e4]
    assert admitted(results) == good      # every good message, in order (off the clock, after a short hold)
    assert jumps.dropped[STAMP_ZERO] == 21
    # The two wild ones are held as candidates of a new timeline and given up after agree_time.
    results = offer_all(jumps, steady(1002.0, 2.0, 4.0, clock_offset=clock_offset))
    assert len(admitted(results)) == 240 and jumps.held == 0 and jumps.jumps == 0
    assert sum(jumps.dropped.values()) == 23
    # The angles delivered late, in one burst, 1.5 s behind the scans: not a jump, nothing lost.
    burst = [("scan", 1006.0 + 0.1 * k, 1006.0 + 0.1 * k + clock_offset, 6.0 + 0.1 * k) for k in range(15)]
    burst += [("servo/angle", 1006.0 + 0.02 * k, 1007.5 + clock_offset, 7.5 + 0.001 * k) for k in range(75)]
    results = offer_all(jumps, burst)
    assert not any(jump for jump, _ in results) and len(admitted(results)) == 90


def test_jump_detector_believes_the_clock_going_back_and_drops_the_old_timeline_in_flight():
    jumps = JumpDetector(threshold=1.0)
    first = offer_all(jumps, steady(1000.0, 0.0, 3.0))
    assert len(admitted(first)) == 180 and not any(j for j, _ in first)
    # The bag loops: the clock goes back 16 s; two old scans still in flight, then the new timeline.
    loop = [("scan", 1003.0, 987.0, 3.0), ("scan", 1003.1, 987.0, 3.1)] + steady(987.0, 3.2, 4.0)
    results = offer_all(jumps, loop)
    assert [j for j, _ in results].count(True) == 1 and results[0][0]
    assert admitted(results) == [(m[0], m[1]) for m in loop[2:]]
    assert jumps.dropped == {STAMP_FAR_FROM_CLOCK: 2} and jumps.jumps == 1


def test_jump_detector_believes_both_topics_moving_to_a_new_timeline_only():
    # Off the clock (a simulator restarted with its own t0, on the wall clock).
    jumps = JumpDetector(threshold=1.0)
    offer_all(jumps, steady(5000.0, 0.0, 2.0, clock_offset=1e8))
    # A stranger publishes angles on another timeline at 10 Hz while the simulator runs: no jump.
    stranger = [("servo/angle", 1e5 + 0.1 * k, 1e8 + 5002.0 + 0.1 * k, 2.0 + 0.1 * k) for k in range(30)]
    mixed = sorted(steady(5002.0, 2.0, 3.0, clock_offset=1e8) + stranger, key=lambda m: m[3])
    results = offer_all(jumps, mixed)
    assert not any(j for j, _ in results) and len(admitted(results)) == 180
    # The simulator restarts at its t0 after 1 s of silence: both topics agree, the state is cleared once,
    # and the messages held while they agreed are handed over, none lost.
    restart = steady(5000.0, 6.0, 2.0, clock_offset=1e8 + 6.0)     # the wall clock goes on
    results = offer_all(jumps, restart)
    assert [j for j, _ in results].count(True) == 1
    assert admitted(results) == [(m[0], m[1]) for m in restart]
    assert jumps.jumps == 1


def feed(assembler, batch, times, values, scans_per_call=1, period=None):
    """Feed like the node: each scan after the angles before its end; returns (passes, scan index at which
    each pass came out)."""
    out, when = [], []
    last = batch.stamp
    k = 0
    for i in range(batch.size):
        while k < times.size and times[k] <= last[i]:
            assembler.add_angles(times[k:k + 1], values[k:k + 1])
            k += 1
        mask = np.zeros(batch.size, dtype=bool)
        mask[i] = True
        assembler.add_scans(batch.select(mask))
        due = assembler.should_process(period) if period is not None else (i % scans_per_call == 0)
        if due:
            for sweep_pass in assembler.process():
                out.append(sweep_pass)
                when.append(i)
    return out, when


def test_live_assembler_batches_and_publishes_no_later_with_the_same_points(wall):  # noqa: F811
    batch, times, values = wall
    config = configuration.validate({"scan_stamp": "end"})
    core, core_when = feed(SweepAssembler(config), batch, times, values)
    live, live_when = feed(LiveAssembler(config), batch, times, values, period=2.0)
    assert len(core) >= 3 and [p.index for p in live] == [p.index for p in core]
    for a, b in zip(core, live):
        order_a, order_b = np.argsort(a.cloud.times, kind="stable"), np.argsort(b.cloud.times, kind="stable")
        np.testing.assert_allclose(a.cloud.points[order_a], b.cloud.points[order_b], atol=1e-9)
    # Batched (a call every 2 s of scans, and whenever a pass end is known), yet no pass comes out later.
    assert all(lw <= cw for lw, cw in zip(live_when, core_when)), (live_when, core_when)


def test_live_assembler_reports_each_projected_piece(wall):  # noqa: F811
    batch, times, values = wall
    pieces = []
    assembler = LiveAssembler(configuration.validate({"scan_stamp": "end"}), on_piece=pieces.append)
    passes, _ = feed(assembler, batch, times, values, period=1.0)
    assert sum(p.size for p in pieces) >= sum(p.cloud.size for p in passes) > 0


def test_live_assembler_gives_scans_up_only_by_scans_here_a_while(wall):  # noqa: F811
    # After a stall of the node its scans may come in a burst before the angles queued beside them: newer
    # scans that came less than ARRIVAL_GRACE s ago give no scan up; once they have been here that long
    # (the angles did not come), a scan hold_time behind them is given up, its beams counted.
    batch, times, values = wall
    config = configuration.validate({"scan_stamp": "end"})
    early = times <= batch.stamp.min() + 8.0

    def stalled(wait):
        now = [100.0]
        assembler = LiveAssembler(config, clock=lambda: now[0])
        assembler.add_angles(times[early], values[early])
        assembler.add_scans(batch)           # 20 s of scans at once, 12 s of them newer than every angle
        now[0] += wait
        passes = assembler.process()
        return assembler, passes

    waiting, passes = stalled(ARRIVAL_GRACE * 0.5)
    assert waiting.beams.get("no servo angle", 0) == 0 and waiting.pending_scans > 100
    waiting.add_angles(times[~early], values[~early])    # the angles' burst
    passes += waiting.process()
    reference = LiveAssembler(config)
    reference.add_angles(times, values)
    reference.add_scans(batch)
    expected = reference.process()
    assert len(passes) == len(expected) >= 3
    assert [p.cloud.size for p in passes] == [p.cloud.size for p in expected]
    assert waiting.beams.get("no servo angle", 0) == reference.beams.get("no servo angle", 0) == 0

    given_up, _ = stalled(ARRIVAL_GRACE * 1.01)
    # Every scan more than hold_time (1 s) behind the newest is given up; the last second's scans wait.
    assert given_up.scans.get("no servo angle around it", 0) > 100
    assert 5 <= given_up.pending_scans <= 11


def test_live_assembler_waits_for_poses_by_scans_here_a_while(wall):  # noqa: F811
    # The same for a fixed frame's poses (pose_wait), which come on /tf beside the scans: TF covering the
    # first 8 s only, a burst of 20 s of scans gives up no beam for want of a pose; TF's burst then places
    # them all. Once the scans have been here ARRIVAL_GRACE s, the scans TF does not cover are given up.
    batch, times, values = wall
    config = configuration.validate({"scan_stamp": "end", "fixed_frame": "odom"})
    start, end = float(batch.stamp.min()) - 1.0, float(batch.stamp.max()) + 1.0
    tf_times = np.arange(start, end, 0.02)
    early = tf_times <= start + 9.0

    def stalled(wait):
        now = [100.0]
        store = TransformStore(keep=60.0)
        identity = np.tile([0.0, 0.0, 0.0, 1.0], (early.sum(), 1))
        store.add("odom", "sweep_base", tf_times[early], np.zeros((early.sum(), 3)), identity)
        assembler = LiveAssembler(config, clock=lambda: now[0], poses=FixedFramePoses(store, "odom"),
                                  pose_wait=0.5)
        assembler.add_angles(times, values)
        assembler.add_scans(batch)
        now[0] += wait
        return assembler, store, assembler.process()

    waiting, store, passes = stalled(ARRIVAL_GRACE * 0.5)
    assert waiting.beams.get("no transform", 0) == 0 and waiting.pending_scans > 100
    late = ~early
    store.add("odom", "sweep_base", tf_times[late], np.zeros((late.sum(), 3)),
              np.tile([0.0, 0.0, 0.0, 1.0], (late.sum(), 1)))
    passes += waiting.process()
    assert waiting.beams.get("no transform", 0) == 0 and len(passes) >= 3

    given_up, _, _ = stalled(ARRIVAL_GRACE * 1.01)
    assert given_up.beams.get("no transform", 0) > 100 * 400


@pytest.mark.parametrize("mount", ["perpendicular", "parallel"])
def test_tf_quaternion_matches_the_laser_pose(mount):
    m = Mount.preset(mount, rpy=(0.1, -0.2, 0.3))
    for phi in np.linspace(-3.0, 3.0, 13):
        rotation = m.shaft_rotation(phi) @ m.rotation     # DESIGN.md: R(u, d·φ + φ0)·R_m
        x, y, z, w = quaternion_from_matrix(rotation)
        angle = 2 * math.acos(max(-1.0, min(1.0, w)))
        axis = np.array([x, y, z]) / (math.sin(angle / 2) or 1.0)
        np.testing.assert_allclose(rotation_about_axis(axis, angle), rotation, atol=1e-9)


@pytest.mark.parametrize("mount", ["perpendicular", "parallel"])
@pytest.mark.parametrize("direction, zero", [(1, 0.0), (-1, 0.4)])
def test_laser_transforms_give_the_laser_pose_in_closed_form(mount, direction, zero):
    """The live node's per-sample TF (LaserTransforms.at) is the laser frame of DESIGN.md's geometry: the
    quaternion's own matrix (x, y, z, w written out) and the origin, on a mount with every parameter away from
    its default."""
    m = Mount.preset(mount, axis=(0.1, -0.2, 1.0) if mount == "perpendicular" else None, direction=direction,
                     zero=zero, rpy=(0.1, -0.2, 0.3), offset=(0.03, -0.02, 0.05))
    transforms = LaserTransforms(m)
    for phi in np.linspace(-3.0, 3.0, 13):
        shaft = m.shaft_rotation(phi)                    # DESIGN.md: R(u, d·φ + φ0)·(R_m·p + t_m)
        rotation, origin = shaft @ m.rotation, shaft @ m.offset
        t, (x, y, z, w) = transforms.at(phi)
        assert x * x + y * y + z * z + w * w == pytest.approx(1.0, abs=1e-12)
        from_quaternion = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(from_quaternion, rotation, atol=1e-12)
        np.testing.assert_allclose(t, origin, atol=1e-12)


@pytest.mark.parametrize("name", ["perpendicular", "parallel"])
def test_shipped_mount_configs_are_valid_configuration_keys(name):
    from test_live_support import REPO
    config = configuration.validate(configuration.load_yaml(str(REPO / "config" / (name + ".yaml"))))
    assert config["mount"] == name and config["frame_id"] == "sweep_base" and config["scan_stamp"] == "start"
