"""The sweep_assembler node under hostile input (real roscore, real simulator, real rostopic/rosbag play): an
unstamped publisher, wild stamps, absurd scan headers and servo angles alongside the simulator stop no cloud
and put no non-finite point into one; hypothesis-made messages through the real node; a burst of scans is held
up to the cap, the oldest dropped and counted. (The node's memory over a burst and an accelerated long run is a
measurement: bench/bench_soak.py.)"""
import math
import re
import subprocess
import time

import numpy as np
import pytest
import rosbag
import rospy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import LaserScan

from lidar_sweep.msg import ServoAngle
from lidar_sweep.rosmsg import msg_to_cloud
from lidar_sweep.scene import load_scene, surface_error

from test_live_support import (
    Processes,
    assembler_argv,
    diagnostics_values,
    read_recording,
    record_argv,
    sim_argv,
    subscribed,
    wait_for,
    wait_for_scans,
)
from test_plausibility import ANGLE, SCAN, hostile_message

SPEED, LAG = 60.0, 0.05


@pytest.fixture
def procs(tmp_path):
    processes = Processes(tmp_path)
    yield processes
    processes.close()


def start_assembler(procs, tmp_path, ns, tag, **params):
    node = "%s/assembler" % ns
    recording = tmp_path / ("recorded_%s.bag" % tag)
    recorder = procs.start("record", record_argv(recording, ["%s/sweep/cloud" % ns, "/diagnostics"],
                                                 "recorder_" + tag))
    procs.start("assembler", assembler_argv("assembler", ns, servo_lag=LAG, scan_stamp="start", **params))
    wait_for(subscribed("%s/scan" % ns, node), 30, "the assembler to subscribe", procs=procs)
    wait_for(subscribed("%s/servo/angle" % ns, node), 30, "the assembler to subscribe", procs=procs)
    wait_for(subscribed("%s/sweep/cloud" % ns, "/recorder_" + tag), 30, "the recorder", procs=procs)
    return node, recorder, recording


def run_sim(procs, ns, duration, *options):
    sim = procs.start("sim", sim_argv("sweep_sim", ns, "--wait-for-subscribers", "--speed", str(SPEED), "--lag",
                                      str(LAG), "--duration", str(duration), *options))
    try:
        sim.wait(duration + 60)
    except subprocess.TimeoutExpired:
        raise AssertionError("the simulator did not end\n" + procs.describe())
    assert sim.returncode == 0, procs.describe()
    return int(re.search(r"published (\d+) scans", procs.log(sim)).group(1))


def clouds_of(recording, ns):
    messages = sorted((m for _, m in read_recording(recording, "%s/sweep/cloud" % ns)), key=lambda m: m.header.seq)
    return messages, [msg_to_cloud(m) for m in messages]


def write_bag(path, messages):
    """(topic, message, receive time) into a bag for rosbag play."""
    with rosbag.Bag(str(path), "w") as bag:
        for topic, msg, received in messages:
            bag.write(topic, msg, rospy.Time.from_sec(received))


def angle_msg(stamp, angle):
    msg = ServoAngle(angle=angle)
    msg.header.stamp = rospy.Time.from_sec(stamp)
    return msg


def absurd_scan(stamp, **fields):
    scan = LaserScan()
    scan.header.stamp = rospy.Time.from_sec(stamp)
    scan.header.frame_id = "laser"
    scan.angle_min, scan.angle_increment = 0.0, 2 * math.pi / 449
    scan.time_increment, scan.scan_time = 0.1 / 449, 0.1
    scan.range_min, scan.range_max = 0.02, 12.0
    scan.ranges = np.full(450, 2.0, dtype=np.float32)
    for name, value in fields.items():
        setattr(scan, name, value)
    return scan


def hostile_bag(path, start):
    """Angles of 100 rad, 1e30 and NaN, angles and scans with wild stamps, scans with NaN/inf header fields;
    all stamped around ``start`` (the wall clock, as the simulator's) unless wild on purpose."""
    messages = []
    for k in range(5):
        t = start + 0.1 * k
        messages += [("servo/angle", angle_msg(t, 100.0), t), ("servo/angle", angle_msg(t + 0.01, 1e30), t),
                     ("servo/angle", angle_msg(t + 0.02, float("nan")), t)]
    messages += [("servo/angle", angle_msg(start + 1e6, 0.3), start + 0.6),
                 ("scan", absurd_scan(start - 3e8), start + 0.6)]
    for k, fields in enumerate([{"angle_increment": float("nan")}, {"angle_increment": float("inf")},
                                {"time_increment": float("nan")}, {"time_increment": float("inf")},
                                {"scan_time": float("nan")}]):
        messages.append(("scan", absurd_scan(start + 0.7 + 0.01 * k, **fields), start + 0.7 + 0.01 * k))
    return messages


def burst_bag(path, count, start, beams=455, with_angles=None):
    """``count`` LaserScans stamped on the wall clock from ``start`` (spread over a second, so that all are on
    the timeline), received 1 ms apart; ``with_angles`` "before" or "after" the scans: the servo's samples
    over that second (after: everything held is projected at once)."""
    def angles(received):
        for k in range(75):     # the servo's samples over the whole burst and past its last beam
            bag.write("servo/angle", angle_msg(start - 0.1 + k * 0.02, 0.3 * math.sin(k * 0.02)),
                      rospy.Time.from_sec(received + k * 1e-3))

    with rosbag.Bag(str(path), "w") as bag:
        if with_angles == "before":
            angles(0.5)
        for k in range(count):
            t = start + k * (1.0 / count)
            scan = absurd_scan(t)
            scan.ranges = np.full(beams, 2.0, dtype=np.float32)
            scan.intensities = np.full(beams, 100.0, dtype=np.float32)
            bag.write("scan", scan, rospy.Time.from_sec(1.0 + k * 1e-3))
        if with_angles == "after":      # then every scan held so far can be projected at once
            angles(1.0 + count * 1e-3 + 0.01)


def test_unstamped_publisher_wild_stamps_and_absurd_fields_stop_no_cloud(roscore, procs, tmp_path):
    ns = "/hostile"
    node, recorder, recording = start_assembler(procs, tmp_path, ns, "hostile", voxel_size=0.02)
    # Anyone on the network: angles stamped 0 at 10 Hz, for the whole run.
    procs.start("stranger", ["rostopic", "pub", "-r", "10", "%s/servo/angle" % ns, "lidar_sweep/ServoAngle",
                             "{angle: 0.1}"])
    bag = tmp_path / "hostile.bag"
    start = time.time() + 4.0
    write_bag(bag, hostile_bag(bag, start))
    # --wait-for-subscribers: on a busy machine the node's connection may take longer than the delay, and a
    # hostile scan sent before it would be missing from the count waited for below.
    player = procs.start("player", ["rosbag", "play", "-q", "--wait-for-subscribers", "--delay", "3", str(bag),
                                    "__name:=hostile_player", "/scan:=%s/scan" % ns,
                                    "/servo/angle:=%s/servo/angle" % ns])
    scans = run_sim(procs, ns, 13.0)
    assert player.wait(30) == 0, procs.describe()
    wait_for_scans(procs, node, scans + 6)
    procs.stop(recorder)

    messages, clouds = clouds_of(recording, ns)
    complete = clouds[1:]           # the first pass began with the simulator, mid-leg
    # 13 s at 60 deg/s over 180 deg: a pass every 3 s, none lost, none split into fragments.
    assert len(complete) >= 3, procs.describe()
    assert min(c.size for c in complete) > 0.5 * max(c.size for c in complete), [c.size for c in clouds]
    for msg, cloud in zip(messages, clouds):
        assert msg.is_dense and np.isfinite(cloud.points).all()
    error = surface_error(load_scene("room"), np.concatenate([c.points for c in complete]))
    assert error["rms"] < 0.03, error

    diagnostics = diagnostics_values(recording, node)
    assert int(diagnostics["time jumps"]) == 0, diagnostics
    assert int(diagnostics["messages dropped: stamp zero or not finite"]) >= 100, diagnostics
    assert int(diagnostics["angles dropped: angle outside the plausible range (angle_limit)"]) == 10
    assert int(diagnostics["angles dropped: angle or stamp not finite"]) == 5
    assert int(diagnostics["messages dropped for their stamps"]) >= 100 + 2
    assert int(diagnostics["scans dropped: angle_increment not finite or absurd"]) == 2
    assert int(diagnostics["scans dropped: time_increment not finite or absurd"]) == 2
    assert int(diagnostics["scans dropped: scan_time not finite or absurd"]) == 1
    assert int(diagnostics["scans waiting for angles"]) < 30
    # While the stranger publishes, the summary says so (WARN), clouds coming all the same.
    summaries = [status.message for _, msg in read_recording(recording, "/diagnostics") for status in msg.status
                 if status.name.startswith(node.strip("/") + ":")]
    assert any("assembling; dropping implausible input (stamp: stamp zero or not finite)" in m
               for m in summaries), summaries
    log = procs.log([p for p in procs.procs if p.name == "assembler"][0])
    assert "Traceback" not in log and "bad callback" not in log and "servo stopped" not in log, log[-3000:]
    # ... and the log warns of it, throttled (it was in the diagnostics alone).
    warned = [line for line in log.splitlines() if "dropped since the last warning" in line]
    assert warned and "stamp: stamp zero or not finite" in log and len(warned) <= 4, warned


def test_an_angle_topic_of_another_type_is_named(roscore, procs, tmp_path):
    """Scans come and no angle ever does because servo/angle is a JointState (remapped): rospy drops the
    connection and the node said nothing; it now names the type it found."""
    ns = "/othertype"
    node, recorder, recording = start_assembler(procs, tmp_path, ns, "othertype")
    procs.start("joints", ["rostopic", "pub", "-r", "10", "%s/servo/angle" % ns, "sensor_msgs/JointState",
                           "{name: [tilt], position: [0.1]}"])
    # The simulator's scans, its angles sent elsewhere.
    sim = procs.start("sim", sim_argv("sweep_sim", ns, "--speed", str(SPEED), "--duration", "14",
                                      "servo/angle:=/elsewhere"))
    assert sim.wait(80) == 0, procs.describe()
    procs.stop(recorder)
    log = procs.log([p for p in procs.procs if p.name == "assembler"][0])
    assert "%s/servo/angle is published as sensor_msgs/JointState, not lidar_sweep/ServoAngle" % ns in log, log[-3000:]


FUZZ = st.lists(st.one_of(SCAN, ANGLE), min_size=5, max_size=60)


def test_fuzzed_messages_through_the_real_node(roscore, procs, tmp_path):
    ns = "/fuzz"
    node, recorder, recording = start_assembler(procs, tmp_path, ns, "fuzz", voxel_size=0.02)
    sent = []

    @settings(max_examples=6, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
    @given(FUZZ)
    def fuzz(specs):
        now = time.time()
        messages = []
        for k, spec in enumerate(specs):
            topic, stamp, item = hostile_message(spec, now + 0.01 * k)
            if topic == "servo/angle":
                item = angle_msg(max(0.0, min(item[0], 4e9)), item[1])
            else:
                item.header.stamp = rospy.Time.from_sec(max(0.0, min(stamp, 4e9)))
            messages.append((topic, item, now + 0.01 * k))
        path = tmp_path / ("fuzz_%d.bag" % len(sent))
        write_bag(path, messages)
        player = procs.start("fuzz_player", ["rosbag", "play", "-q", str(path), "__name:=fuzz_player_%d" % len(sent),
                                             "/scan:=%s/scan" % ns, "/servo/angle:=%s/servo/angle" % ns])
        assert player.wait(60) == 0, procs.describe()
        sent.append(len(messages))

    fuzz()
    assembler = [p for p in procs.procs if p.name == "assembler"][0]
    assert assembler.poll() is None, procs.describe()
    # Good data flows afterwards.
    run_sim(procs, ns, 10.0)
    time.sleep(2.0)
    procs.stop(recorder)
    messages, clouds = clouds_of(recording, ns)
    assert len(clouds) >= 3, procs.describe()
    for msg, cloud in zip(messages, clouds):
        assert msg.is_dense and np.isfinite(cloud.points).all()
    assert surface_error(load_scene("room"), np.concatenate([c.points for c in clouds[1:]]))["rms"] < 0.03
    log = procs.log(assembler)
    assert "Traceback" not in log and "bad callback" not in log, log[-3000:]


def test_a_burst_of_scans_is_held_up_to_the_cap_and_the_oldest_dropped(roscore, procs, tmp_path):
    ns = "/burst"
    node, recorder, recording = start_assembler(procs, tmp_path, ns, "burst")
    bag = tmp_path / "burst.bag"
    burst_bag(bag, 2000, time.time() + 2.0)
    player = procs.start("player", ["rosbag", "play", "-q", "--wait-for-subscribers", str(bag),
                                    "__name:=burst_player", "/scan:=%s/scan" % ns])
    assert player.wait(120) == 0, procs.describe()
    time.sleep(3.0)               # the node's diagnostics (every second) after the last scan
    procs.stop(recorder)
    diagnostics = diagnostics_values(recording, node)
    # Scans without angles wait, but no more than the cap: the oldest are dropped and counted.
    assert int(diagnostics["scans waiting for angles"]) <= 600, diagnostics
    assert int(diagnostics["scans dropped: too many scans waiting (oldest dropped)"]) >= 1000, diagnostics
