"""The sweep_assembler node fed by the real `rosbag play --clock`: the same points as bag_to_cloud; angles out of
order, angles missing for a while and time jumping backwards (the bag played again)."""
import math
import subprocess
import threading
import time

import numpy as np
import pytest
import rosbag
import rosgraph
import rospy
from sensor_msgs.msg import LaserScan

from lidar_sweep.msg import ServoAngle
from lidar_sweep.rosmsg import msg_to_cloud

import bagtools
from test_live_support import (
    PY,
    REPO,
    Processes,
    assembler_argv,
    diagnostics_values,
    read_recording,
    record_argv,
    stall,
    subscribed,
    wait_for,
    wait_for_scans,
)

LAG = 0.03


@pytest.fixture
def sim_time(roscore):
    """Clears /use_sim_time after the test; start_pipeline sets it once the recorder runs, so that the
    recorder keeps the wall clock (roscpp reads the parameter at start-up): on the bag's clock, which stops
    when the bag ends, rosbag record could not close its bag."""
    master = rosgraph.Master("/lidar_sweep_live_test")
    yield master
    if master.hasParam("/use_sim_time"):
        master.deleteParam("/use_sim_time")


@pytest.fixture
def procs(tmp_path):
    processes = Processes(tmp_path)
    yield processes
    processes.close()


def play(procs, bag, namespace, name, *extra):
    """rosbag play --clock of ``bag`` into ``namespace``, to the end; returns its exit status."""
    proc = procs.start(name, ["rosbag", "play", "--clock", "-q", "--wait-for-subscribers", "-d", "2", "-r", "2",
                              str(bag), "__name:=%s" % name,
                              "/scan:=%s/scan" % namespace, "/servo/angle:=%s/servo/angle" % namespace] + list(extra))
    try:
        return proc.wait(120)
    except subprocess.TimeoutExpired:
        raise AssertionError("rosbag play did not finish\n" + procs.describe())


def start_pipeline(procs, tmp_path, namespace, tag, **params):
    """A recorder of the outputs (on the wall clock), then the assembler in ``namespace`` on the bag's
    clock, both connected."""
    node = "/%s/assembler" % namespace.strip("/")
    recording = tmp_path / ("recorded_%s.bag" % tag)
    topics = ["%s/sweep/cloud" % namespace, "%s/sweep/obstacle_scan" % namespace, "/diagnostics"]
    recorder = procs.start("record", record_argv(recording, topics, "recorder_" + tag))
    wait_for(subscribed("%s/sweep/cloud" % namespace, "/recorder_" + tag), 30, "the recorder", procs=procs)
    rosgraph.Master("/lidar_sweep_live_test").setParam("/use_sim_time", True)
    procs.start("assembler", assembler_argv("assembler", namespace, scan_stamp="end", servo_lag=LAG, **params))
    wait_for(subscribed("%s/scan" % namespace, node), 30, "the assembler to subscribe", procs=procs)
    wait_for(subscribed("%s/servo/angle" % namespace, node), 30, "the assembler to subscribe", procs=procs)
    return node, recorder, recording


def finish(procs, recorder, node, scans):
    """Let the node work off what it has been sent (its diagnostics say when every scan has come), then close
    the recording."""
    wait_for_scans(procs, node, scans)
    assembler = [p for p in procs.procs if p.name == "assembler"][0]
    assert assembler.poll() is None, "the assembler died\n" + procs.describe()
    procs.stop(recorder)
    assert recorder.returncode is not None


def clouds_of(recording, namespace):
    """The clouds in publishing order (the recorder's stamps are the sim clock, which jumps)."""
    messages = [msg for _, msg in read_recording(recording, "%s/sweep/cloud" % namespace)]
    return [msg_to_cloud(msg) for msg in sorted(messages, key=lambda m: m.header.seq)]


def sorted_points(cloud):
    order = np.lexsort((cloud.points[:, 2], cloud.points[:, 1], cloud.points[:, 0], cloud.times))
    return cloud.times[order], cloud.points[order]


def bag_to_cloud_passes(bag, tmp_path):
    """The passes bag_to_cloud makes of ``bag`` (with the node's settings), as clouds."""
    offline = tmp_path / "offline.bag"
    result = subprocess.run([PY, str(REPO / "scripts" / "bag_to_cloud"), str(bag), "-o", str(tmp_path / "all.ply"),
                             "--bag-out", str(offline), "--scan-stamp", "end", "--servo-lag", str(LAG), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return [msg_to_cloud(msg) for _, msg in read_recording(offline, "/sweep/cloud")]


def assert_same_as_offline(procs, recording, node, expected):
    """The node's passes are bag_to_cloud's, point for point, and on the off-centre box's walls; its
    diagnostics count nothing dropped."""
    live = clouds_of(recording, "/replay")
    diagnostics = diagnostics_values(recording, node)
    # Every pass but the last, which only the end of the input closes (offline that is the end of the bag).
    assert len(expected) >= 4
    assert [c.stamp for c in live] == pytest.approx([c.stamp for c in expected[:-1]], abs=1e-6), (
        "live passes differ from bag_to_cloud's\n" + procs.describe())
    for got, want in zip(live, expected):
        assert got.size == want.size, (diagnostics, procs.describe())
        got_t, got_p = sorted_points(got)
        want_t, want_p = sorted_points(want)
        np.testing.assert_allclose(got_t, want_t, atol=2e-6)     # float32 t after the stamp
        np.testing.assert_allclose(got_p, want_p, atol=1e-5)
        assert got.frame_id == "sweep_base"
    # The points are right, not just equal: they lie on the off-centre box's walls, in x, y and z.
    points = np.concatenate([c.points for c in live])
    assert bagtools.BOX.distance(points).max() < 2e-3
    np.testing.assert_allclose(points.min(axis=0), bagtools.BOX.low, atol=0.01)
    np.testing.assert_allclose(points.max(axis=0), bagtools.BOX.high, atol=0.01)
    assert int(diagnostics["passes published"]) == len(live)
    assert int(diagnostics["scans dropped"]) == 0, diagnostics
    assert int(diagnostics["beams without servo angle"]) == 0, diagnostics
    assert int(diagnostics["time jumps"]) == 0
    return diagnostics


def test_replayed_bag_gives_the_same_points_as_bag_to_cloud(roscore, sim_time, procs, tmp_path):
    bag = tmp_path / "box.bag"
    scans = bagtools.write_wall_bag(str(bag), duration=18.0, lag=LAG, scan_stamp="end", scene="box")
    expected = bag_to_cloud_passes(bag, tmp_path)
    node, recorder, recording = start_pipeline(procs, tmp_path, "/replay", "replay")
    assert play(procs, bag, "/replay", "player") == 0, procs.describe()
    finish(procs, recorder, node, scans)
    assert_same_as_offline(procs, recording, node, expected)


def test_a_node_that_stalls_loses_nothing(roscore, sim_time, procs, tmp_path):
    # A busy machine stops the node for a while (SIGSTOP here, twice for 1.5 s, 3 s of the replayed data):
    # its scans and angles wait on their own connections, and the scans' thread often works off its burst
    # first. The scans that came in it must not give up those whose angles come a moment later (1 s of
    # newer scans, ~hold_time, is how long a scan waits): the CI saw 1651 points of a pass lost so.
    bag = tmp_path / "box.bag"
    scans = bagtools.write_wall_bag(str(bag), duration=18.0, lag=LAG, scan_stamp="end", scene="box")
    expected = bag_to_cloud_passes(bag, tmp_path)
    node, recorder, recording = start_pipeline(procs, tmp_path, "/replay", "replay")
    assembler = [p for p in procs.procs if p.name == "assembler"][0]

    def stalls():
        for start in (3.5, 6.5):
            time.sleep(max(0.0, start - (time.monotonic() - began)))
            stall(assembler.pid, 1.5)

    began = time.monotonic()
    staller = threading.Thread(target=stalls, daemon=True)
    staller.start()
    assert play(procs, bag, "/replay", "player") == 0, procs.describe()
    staller.join()
    finish(procs, recorder, node, scans)
    assert_same_as_offline(procs, recording, node, expected)


def write_perturbed_bag(path, duration=16.0, gap=(6.0, 7.6), seed=4):
    """The box recording with angles late and out of order (each received 0-150 ms after its stamp) and
    missing from gap[0] to gap[1] s. Returns (scans whose every beam lies between the samples around the gap,
    those samples' times after the start, the number of scans)."""
    rng = np.random.default_rng(seed)
    rig = bagtools.truth_rig({"mount": "perpendicular"})
    events = []
    t0 = bagtools.T0
    for k in range(int(duration * 50)):
        t = t0 + k / 50.0
        if not gap[0] <= t - t0 <= gap[1]:
            events.append((t + rng.uniform(0.0, 0.15), "angle", t))
    kept = np.array(sorted(e[2] - t0 for e in events))
    around = (kept[kept < gap[0]].max(), kept[kept > gap[1]].min())
    t_start, in_gap = t0 + 0.03, 0
    while t_start + 0.1 < t0 + duration:
        events.append((t_start + 0.1 + 0.001, "scan", t_start))
        # The beams' angles are looked up at their time - lag.
        if around[0] < t_start - LAG - t0 and t_start + 0.1 - LAG - t0 < around[1]:
            in_gap += 1
        t_start += 0.1
    events.sort(key=lambda e: e[0])
    count = 455
    with rosbag.Bag(str(path), "w") as bag:
        for received, kind, t in events:
            if kind == "angle":
                msg = ServoAngle(angle=float(bagtools.servo_angle(t)))
                msg.header.stamp = rospy.Time.from_sec(t)
                bag.write("/servo/angle", msg, rospy.Time.from_sec(received))
            else:
                times = t + np.arange(count) * 0.1 / (count - 1)
                bearings = np.arange(count) * 2 * math.pi / (count - 1)
                scan = LaserScan()
                scan.header.stamp = rospy.Time.from_sec(t + 0.1)
                scan.header.frame_id = "laser"
                scan.angle_min, scan.angle_max = 0.0, 2 * math.pi
                scan.angle_increment = 2 * math.pi / (count - 1)
                scan.time_increment = 0.1 / (count - 1)
                scan.scan_time = 0.1
                scan.range_min, scan.range_max = 0.02, 12.0
                phi = bagtools.servo_angle(times - LAG)
                scan.ranges = bagtools.BOX.ranges(*rig.rays(bearings, phi)).astype(np.float32)
                bag.write("/scan", scan, rospy.Time.from_sec(received))
    return in_gap, around, sum(1 for e in events if e[1] == "scan")


def test_late_out_of_order_and_missing_angles_then_a_time_jump(roscore, sim_time, procs, tmp_path):
    bag = tmp_path / "perturbed.bag"
    in_gap, around, scans = write_perturbed_bag(bag)
    node, recorder, recording = start_pipeline(procs, tmp_path, "/perturbed", "perturbed")
    assert play(procs, bag, "/perturbed", "player1") == 0, procs.describe()
    # The same recording again: time jumps back 16 s; the node must clear its state and go on.
    assert play(procs, bag, "/perturbed", "player2") == 0, procs.describe()
    finish(procs, recorder, node, 2 * scans)
    clouds = clouds_of(recording, "/perturbed")
    assembler_log = procs.log([p for p in procs.procs if p.name == "assembler"][0])
    assert "time jumped backwards" in assembler_log

    # The second playing starts from a clean state, so it gives the first one's passes again, exactly.
    stamps = [c.stamp for c in clouds]
    jumps = [i for i in range(1, len(stamps)) if stamps[i] < stamps[i - 1]]
    assert len(jumps) == 1, "cloud stamps %s\n%s" % (stamps, procs.describe())
    jump = jumps[0]
    first, second = clouds[:jump], clouds[jump:]
    assert len(first) >= 3 and [c.stamp for c in second] == pytest.approx([c.stamp for c in first], abs=1e-6), (
        stamps, procs.describe())
    for a, b in zip(first, second):
        np.testing.assert_allclose(sorted_points(a)[1], sorted_points(b)[1], atol=1e-6)
    # Late, shuffled angles still place every point on the box's walls (in x, y and z).
    points = np.concatenate([c.points for c in clouds])
    assert bagtools.BOX.distance(points).max() < 2e-3
    # No point from the 1.6 s without angles (wider than max_angle_gap, so never interpolated across), and
    # points right up to its edges.
    times = np.concatenate([c.times for c in first]) - bagtools.T0 - LAG
    assert not np.any((times > around[0]) & (times < around[1]))
    assert np.any((times > around[0] - 0.1) & (times <= around[0]))
    assert np.any((times >= around[1]) & (times < around[1] + 0.1))

    diagnostics = diagnostics_values(recording, node)
    assert int(diagnostics["time jumps"]) == 1
    dropped = int(diagnostics["scans dropped: no servo angle around it"])
    assert in_gap >= 14 and dropped == 2 * in_gap, diagnostics    # both playings
    assert int(diagnostics["scans dropped"]) == dropped
    assert float(diagnostics["sweep period (s)"]) == pytest.approx(8.0, abs=0.1)   # 2 x 120 deg at 30 deg/s
