"""Plausibility of the inputs (lidar_sweep.plausibility): scans with non-finite or absurd header fields and servo
angles a servo cannot report are dropped and counted, live and offline; nothing non-finite reaches a cloud;
pending scans are capped. Then hypothesis throws random LaserScan and ServoAngle fields at the node's own
chain (stamp check, LaserScan conversion, live assembler, PointCloud2) in process."""
import math
import subprocess

import numpy as np
import pytest
import rospy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import LaserScan

from lidar_sweep import config as configuration
from lidar_sweep import plausibility
from lidar_sweep.assembler import PENDING_CAP, SweepAssembler
from lidar_sweep.bagread import decode_scans
from lidar_sweep.live import JumpDetector, LiveAssembler
from lidar_sweep.rosmsg import batch_from_scan, cloud_to_msg, msg_to_cloud
from lidar_sweep.timing import ScanBatch

import bagtools
from test_assembler import wall  # noqa: F401  (fixture)
from test_live_support import PY, REPO


def scan_msg(stamp, count=450, angle_increment=None, time_increment=None, scan_time=0.1, angle_min=0.0,
             ranges=None):
    scan = LaserScan()
    scan.header.stamp = rospy.Time.from_sec(stamp)
    scan.header.frame_id = "laser"
    scan.angle_min = angle_min
    scan.angle_increment = 2 * math.pi / (count - 1) if angle_increment is None else angle_increment
    scan.time_increment = 0.1 / (count - 1) if time_increment is None else time_increment
    scan.scan_time = scan_time
    scan.range_min, scan.range_max = 0.02, 12.0
    scan.ranges = np.full(count, 2.0, dtype=np.float32) if ranges is None else ranges
    return scan


HOSTILE = [
    ("angle_increment", float("nan"), plausibility.BAD_ANGLE_INCREMENT),
    ("angle_increment", float("inf"), plausibility.BAD_ANGLE_INCREMENT),
    ("angle_increment", 1e30, plausibility.BAD_ANGLE_INCREMENT),
    ("angle_increment", 0.0, plausibility.BAD_ANGLE_INCREMENT),     # every beam at one bearing
    ("time_increment", float("nan"), plausibility.BAD_TIME_INCREMENT),
    ("time_increment", float("inf"), plausibility.BAD_TIME_INCREMENT),
    ("time_increment", 1.0, plausibility.BAD_TIME_INCREMENT),       # a 450 s revolution
    ("scan_time", float("nan"), plausibility.BAD_SCAN_TIME),
    ("scan_time", -0.1, plausibility.BAD_SCAN_TIME),
    ("angle_min", float("-inf"), plausibility.BAD_ANGLE_MIN),
]


@pytest.mark.parametrize("field,value,reason", HOSTILE, ids=["%s=%s" % (f, v) for f, v, _ in HOSTILE])
def test_a_scan_with_an_absurd_header_field_is_refused_by_reason(field, value, reason):
    assert isinstance(batch_from_scan(scan_msg(100.0)), ScanBatch)
    assert batch_from_scan(scan_msg(100.0, **{field: value})) == reason


def test_more_beams_than_any_lidar_makes_are_refused_before_conversion():
    assert batch_from_scan(scan_msg(100.0, count=plausibility.MAX_BEAMS + 1)) == plausibility.TOO_MANY_BEAMS


def test_offline_reader_drops_and_counts_the_same_scans(tmp_path):
    path = tmp_path / "hostile.bag"

    def hostile(bag):
        for k, (field, value, _) in enumerate(HOSTILE):
            t = bagtools.T0 + 1.0 + 0.01 * k
            bag.write("/scan", scan_msg(t, **{field: value}), rospy.Time.from_sec(t))

    scans = bagtools.write_wall_bag(str(path), duration=3.0, extra=hostile)
    result = subprocess.run([PY, str(REPO / "scripts" / "bag_to_cloud"), str(path), "-o", str(tmp_path / "x.ply")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True, timeout=120)
    assert result.returncode == 0, result.stdout
    assert "%d read" % (scans + len(HOSTILE)) in result.stdout
    for reason in {r for _, _, r in HOSTILE}:
        count = sum(1 for _, _, r in HOSTILE if r == reason)
        assert "%s: %d" % (reason, count) in result.stdout, result.stdout
    # The same function, directly on the serialised messages.
    import io
    messages = []
    for field, value, _ in HOSTILE:
        buffer = io.BytesIO()
        scan_msg(5.0, **{field: value}).serialize(buffer)
        messages.append((5.0, buffer.getvalue()))
    chunk = decode_scans(messages)
    assert chunk.batch.size == 0
    assert sum(chunk.dropped.values()) == len(HOSTILE)


def test_offline_summary_counts_implausible_angles(tmp_path):
    """bag_to_cloud says how many angle samples it refused and why (degrees read as radians show here)."""
    from lidar_sweep.msg import ServoAngle
    path = tmp_path / "wild.bag"

    def wild(bag):
        for k, value in enumerate((100.0, 1e30, -50.0)):
            msg = ServoAngle()
            msg.header.stamp = rospy.Time.from_sec(bagtools.T0 + 1.0 + 0.5 * k + 0.01)
            msg.angle = value
            bag.write("/servo/angle", msg, msg.header.stamp)

    bagtools.write_wall_bag(str(path), duration=4.0, extra=wild)
    result = subprocess.run([PY, str(REPO / "scripts" / "bag_to_cloud"), str(path), "-o", str(tmp_path / "x.ply")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True, timeout=120)
    assert result.returncode == 0, result.stdout
    line = next(line for line in result.stdout.splitlines() if "angle samples" in line)
    assert "3 dropped as implausible" in line, line
    # Every sample refused (a recording in degrees read as radians): the error says so, where it named only the
    # scans without an angle around them.
    result = subprocess.run([PY, str(REPO / "scripts" / "bag_to_cloud"), str(path), "-o", str(tmp_path / "x.ply"),
                             "--config", str(_config(tmp_path, angle_limit=1e-9))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True, timeout=120)
    assert result.returncode == 2 and "no point could be made" in result.stderr, result.stderr
    assert "angle samples dropped as implausible (angle outside the plausible range (angle_limit)" in result.stderr


def _config(folder, **keys):
    import yaml
    path = folder / "config.yaml"
    path.write_text(yaml.safe_dump(keys))
    return path


def test_angle_filter_drops_out_of_range_and_too_fast_samples_and_follows_a_real_jump():
    kept = plausibility.AngleFilter(limit=math.pi, max_speed=20.0)
    t = np.arange(0, 2.0, 0.02)
    a = 0.5 * np.sin(t)
    assert kept.keep(t, a).all() and not kept.dropped
    # Five samples of 100 rad and of 1e30, a NaN, and single samples at 0.1 rad amid samples at ~1.2 rad.
    t2 = np.arange(2.0, 4.0, 0.02)
    a2 = np.full(t2.size, 1.2)
    a2[10:15], a2[20:25], a2[30] = 100.0, 1e30, np.nan
    a2[40::20] = 0.1
    ok = kept.keep(t2, a2)
    assert kept.dropped == {plausibility.ANGLE_OUT_OF_RANGE: 10, plausibility.ANGLE_NOT_FINITE: 1,
                            plausibility.ANGLE_TOO_FAST: 1 + 3}   # the step to 1.2 rad at 2 s, then 3 spikes
    assert not ok[[10, 20, 30, 40, 60, 80]].any()
    assert ok[5:10].all()              # 1.2 rad held for 5 samples: the servo really is there, followed
    # Angles exactly at the limit are fine (a 0-180 deg servo read with servo_zero -90).
    assert plausibility.AngleFilter().keep([10.0], [math.pi]).all()


def test_wild_angles_do_not_fragment_the_passes(wall):  # noqa: F811
    batch, times, values = wall
    config = configuration.validate({"scan_stamp": "end"})
    clean = SweepAssembler(config)
    clean.add_angles(times, values)
    clean.add_scans(batch)
    clean_passes = clean.process(final=True)
    hostile = values.copy()
    hostile[[100, 300, 500, 700, 900]] = [100.0, 1e30, -100.0, 50.0, 3.0]
    assembler = SweepAssembler(config)
    assembler.add_angles(times, hostile)
    assembler.add_scans(batch)
    passes = assembler.process(final=True)
    assert len(passes) == len(clean_passes)
    assert [p.cloud.size for p in passes] == pytest.approx([p.cloud.size for p in clean_passes], rel=0.02)
    assert sum(assembler.angle_filter.dropped.values()) == 5


def test_pending_scans_are_capped_oldest_first(wall):  # noqa: F811
    batch, _, _ = wall
    # No angle ever and a hold time that never gives up: every scan would wait forever.
    assembler = LiveAssembler(configuration.validate({"scan_stamp": "end"}), hold_time=1e9)
    assembler.max_pending = 50
    for k in range(batch.size):
        mask = np.zeros(batch.size, dtype=bool)
        mask[k] = True
        assembler.add_scans(batch.select(mask))
        if k % 20 == 0:
            assembler.process()
    assembler.process()
    assert assembler.pending_scans <= 50
    assert assembler.scans[PENDING_CAP] + assembler.pending_scans == batch.size
    assert assembler.scans["read"] == batch.size


# --- fuzzing: the node's chain in process ---------------------------------------------------------------
FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                   st.sampled_from([0.0, -0.0, 1e-30, 1e30, float("nan"), float("inf"), -float("inf")]))
SCAN = st.fixed_dictionaries({
    "kind": st.just("scan"), "stamp": st.one_of(st.just(0.0), st.floats(0, 4e9), st.just(None)),
    "count": st.one_of(st.integers(0, 3), st.integers(400, 500)), "angle_min": FLOATS,
    "angle_increment": FLOATS, "time_increment": FLOATS, "scan_time": FLOATS, "range": FLOATS,
    "intensities": st.sampled_from(["none", "same", "other"])})
ANGLE = st.fixed_dictionaries({"kind": st.just("angle"), "stamp": st.one_of(st.just(0.0), st.floats(0, 4e9),
                                                                             st.just(None)),
                               "angle": FLOATS})


class NodeChain:
    """What the sweep_assembler node does with a message, without ROS transport: the stamp check, the
    conversion, the live assembler, and cloud_to_msg of every pass (None stamps: on the data's own clock)."""

    def __init__(self):
        self.config = configuration.validate({"scan_stamp": "start"})
        self.assembler = LiveAssembler(self.config)
        self.jumps = JumpDetector()
        self.clouds = []
        self.wall = 0.0

    def offer(self, topic, stamp, item, clock):
        self.wall += 0.01
        admission = self.jumps.offer(topic, stamp, item, clock, self.wall)
        if admission.jump:
            self.assembler.reset()
        for admitted_topic, admitted in admission.items:
            if admitted_topic == "scan":
                batch = batch_from_scan(admitted)
                if isinstance(batch, str):
                    self.assembler.count_dropped(batch)
                    continue
                self.assembler.add_scans(batch)
                if self.assembler.should_process(0.5):
                    self._publish(self.assembler.process())
            else:
                self.assembler.add_angles(np.array([admitted[0]]), np.array([admitted[1]]))
                if self.assembler.pending_scans and self.assembler.pass_end_known:
                    self._publish(self.assembler.process())

    def _publish(self, passes):
        for sweep_pass in passes:
            msg = cloud_to_msg(sweep_pass.cloud)
            cloud = msg_to_cloud(msg)
            assert np.isfinite(cloud.points).all() and msg.is_dense
            self.clouds.append(cloud)


def good_stream(chain, t0, seconds, clock_offset=0.0):
    """The wall rig, one scan and five angles at a time, on a clock reading the stamps + clock_offset."""
    for k in range(int(seconds * 10)):
        start = t0 + 0.1 * k
        for j in range(5):
            t = start + 0.02 * j
            chain.offer("servo/angle", t, (t, float(bagtools.servo_angle(t))), t + clock_offset)
        count = 450
        times = start + np.arange(count) * 0.1 / (count - 1)
        bearings = np.arange(count) * 2 * math.pi / (count - 1)
        ranges = bagtools.wall_ranges(bearings, bagtools.servo_angle(times)).astype(np.float32)
        chain.offer("scan", start, scan_msg(start, count, ranges=ranges), start + 0.1 + clock_offset)


def hostile_message(spec, now):
    stamp = now if spec["stamp"] is None else spec["stamp"]
    if spec["kind"] == "angle":
        return "servo/angle", stamp, (stamp, spec["angle"])
    count = spec["count"]
    scan = LaserScan()
    scan.header.stamp = rospy.Time.from_sec(stamp)
    scan.angle_min, scan.angle_increment = spec["angle_min"], spec["angle_increment"]
    scan.time_increment, scan.scan_time = spec["time_increment"], spec["scan_time"]
    scan.ranges = np.full(count, spec["range"], dtype=np.float32)
    if spec["intensities"] == "same":
        scan.intensities = np.full(count, 7.0, dtype=np.float32)
    elif spec["intensities"] == "other":
        scan.intensities = np.zeros(count + 1, dtype=np.float32)
    return "scan", stamp, scan


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(SCAN, ANGLE), min_size=1, max_size=40), st.sampled_from([0.0, 1e8]))
def test_fuzzed_messages_raise_nothing_publish_nothing_non_finite_and_good_data_flows_after(messages, offset):
    chain = NodeChain()
    t0 = bagtools.T0
    good_stream(chain, t0, 3.0, offset)
    now = t0 + 3.0
    for spec in messages:
        topic, stamp, item = hostile_message(spec, now)
        chain.offer(topic, stamp, item, now + offset)
    before = len(chain.clouds)
    good_stream(chain, now + 0.5, 14.0, offset)    # past two reversals (every 4 s)
    assert len(chain.clouds) >= before + 2
    x = np.concatenate([c.points[:, 0] for c in chain.clouds[before:]])
    assert np.abs(x - bagtools.WALL_X).max() < 0.05


def test_a_time_increment_that_contradicts_scan_time_is_dropped():
    """Beams timed over more than 1.5 scan_time (a time_increment ten times too large put them a second apart):
    dropped and counted; less than scan_time (a 270° scanner, cropped beams) and scan_time 0 are fine."""
    problem = plausibility.scan_problem
    assert problem(455, 0.0, 0.0138, 0.1 / 454 * 10, 0.1) == plausibility.BEAMS_OUTLAST_SCAN
    assert problem(455, 0.0, 0.0138, -0.1 / 454 * 10, 0.1) == plausibility.BEAMS_OUTLAST_SCAN
    assert problem(455, 0.0, 0.0138, 0.1 / 454, 0.1) is None
    assert problem(1081, -2.35, 0.0044, 0.025 / 1440, 0.025) is None       # urg_node: 270° of a turn
    assert problem(455, 0.0, 0.0138, 0.1 / 454, 0.0) is None


def test_a_bad_first_angle_is_not_the_one_the_others_are_judged_by():
    """The first sample of a recording has nothing before it: a spike there (+170°) made the good samples after
    it wait to be believed (4 dropped as too fast, a false reversal). Where the two after it agree with each
    other and not with it, it is the one dropped."""
    times = 100.0 + np.arange(10) * 0.02
    angles = np.radians(np.r_[170.0, np.linspace(0.0, 5.4, 9)])
    angle_filter = plausibility.AngleFilter(limit=math.pi, max_speed=20.0)
    assert angle_filter.keep(times, angles).tolist() == [False] + [True] * 9
    assert angle_filter.dropped == {plausibility.ANGLE_TOO_FAST: 1}
    # A good first sample is kept, and a spike after it dropped as before.
    angles = np.radians(np.r_[0.0, 170.0, np.linspace(1.2, 5.4, 8)])
    assert plausibility.AngleFilter().keep(times, angles).tolist() == [True, False] + [True] * 8
