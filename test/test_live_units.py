"""ROS-free parts of the live pipeline: obstacle scan, rolling window, time-jump detection, the live assembler's
batching and earlier publication, the TF quaternion."""
import math

import numpy as np
import pytest

from lidar_sweep import config as configuration
from lidar_sweep.assembler import SweepAssembler
from lidar_sweep.cloud import Cloud
from lidar_sweep.geometry import Mount, rotation_about_axis
from lidar_sweep.live import JumpDetector, LiveAssembler, RollingWindow
from lidar_sweep.nodes.sweep_assembler import quaternion_from_matrix
from lidar_sweep.obstacle import ObstacleScanGeometry, nearest_per_bearing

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


def test_jump_detector_says_jump_once_and_drops_the_old_timeline_in_flight():
    jumps = JumpDetector(threshold=1.0, grace=2.0)
    assert [jumps.check(t, now=0.0) for t in (100.0, 100.5, 100.2, 101.0)] == [None] * 4   # reordering is fine
    assert jumps.check(50.0, now=1.0) == JumpDetector.JUMP
    assert jumps.check(101.1, now=1.1) == JumpDetector.STALE    # an old message still arriving
    assert jumps.check(50.1, now=1.2) is None
    assert jumps.check(200.0, now=4.0) is None                  # after the grace a leap forward is accepted
    assert jumps.check(200.1, now=4.1) is None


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


@pytest.mark.parametrize("mount", ["perpendicular", "parallel"])
def test_tf_quaternion_matches_the_laser_pose(mount):
    m = Mount.preset(mount, rpy=(0.1, -0.2, 0.3))
    for phi in np.linspace(-3.0, 3.0, 13):
        rotation, _ = m.laser_pose(phi)
        x, y, z, w = quaternion_from_matrix(rotation)
        angle = 2 * math.acos(max(-1.0, min(1.0, w)))
        axis = np.array([x, y, z]) / (math.sin(angle / 2) or 1.0)
        np.testing.assert_allclose(rotation_about_axis(axis, angle), rotation, atol=1e-9)


@pytest.mark.parametrize("name", ["perpendicular", "parallel"])
def test_shipped_mount_configs_are_valid_configuration_keys(name):
    from test_live_support import REPO
    config = configuration.validate(configuration.load_yaml(str(REPO / "config" / (name + ".yaml"))))
    assert config["mount"] == name and config["frame_id"] == "sweep_base" and config["scan_stamp"] == "start"
