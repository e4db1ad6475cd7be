"""A robot that drives while it sweeps, live (real roscore, real tf2, `rosbag play --clock`): the sweep_assembler
node with ~fixed_frame gives the same points as bag_to_cloud --fixed-frame on the same moving recording, every
point at the robot's pose at its own beam time; a standing robot (no fixed frame) the same cloud as before; the
obstacle scan in frame_id as it is at its stamp; and TF trouble (none at all, a misspelt frame, late, stopping
and coming back, an odometry reset): no crash, no extrapolated point, drops counted and warned, recovery."""
import subprocess

import numpy as np
import pytest
import rosgraph

from lidar_sweep import config as configuration
from lidar_sweep.obstacle import ObstacleScanGeometry, nearest_per_bearing
from lidar_sweep.poses import Poses
from lidar_sweep.rosmsg import msg_to_cloud

import bagtools
import test_motion_support as motion
from test_live_support import (
    PY,
    REPO,
    Processes,
    assembler_argv,
    diagnostics_values,
    read_recording,
    record_argv,
    subscribed,
    wait_for,
    wait_for_scans,
)

LAG = 0.03
# The scans' and angles' topics as the bag has them, for nodes in namespaces (several nodes on one playing).
INPUTS = ["scan:=/scan", "servo/angle:=/servo/angle"]
NO_POSE_SCANS = "scans dropped: no transform to the fixed frame at its time"


@pytest.fixture
def sim_time(roscore):
    master = rosgraph.Master("/lidar_sweep_live_test")
    yield master
    if master.hasParam("/use_sim_time"):
        master.deleteParam("/use_sim_time")


@pytest.fixture
def procs(tmp_path):
    processes = Processes(tmp_path)
    yield processes
    processes.close()


def offline(bag, tmp_path, tag, *options):
    """bag_to_cloud's clouds (--bag-out) of the recording."""
    out = tmp_path / ("offline_%s.bag" % tag)
    result = subprocess.run([PY, str(REPO / "scripts" / "bag_to_cloud"), str(bag), "-o", str(tmp_path / (tag + ".ply")),
                             "--bag-out", str(out), "--scan-stamp", "end", "--servo-lag", str(LAG), "--quiet"]
                            + list(options), stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    return [msg_to_cloud(msg) for _, msg in read_recording(out, "/sweep/cloud")]


def start_nodes(procs, tmp_path, nodes, extra_topics=()):
    """A recorder (wall clock) of every node's outputs and /diagnostics, then the nodes (name -> params) in
    namespaces of their names, on the bag's clock, all subscribed."""
    recording = tmp_path / "recorded.bag"
    topics = ["/diagnostics"] + list(extra_topics)
    for name in nodes:
        topics += ["/%s/sweep/cloud" % name, "/%s/sweep/obstacle_scan" % name]
    recorder = procs.start("record", record_argv(recording, topics, "recorder"))
    wait_for(subscribed("/%s/sweep/cloud" % next(iter(nodes)), "/recorder"), 30, "the recorder", procs=procs)
    rosgraph.Master("/lidar_sweep_live_test").setParam("/use_sim_time", True)
    for name, params in nodes.items():
        procs.start(name, assembler_argv("assembler", "/" + name, scan_stamp="end", servo_lag=LAG, **params) + INPUTS)
    for name in nodes:
        wait_for(subscribed("/scan", "/%s/assembler" % name), 30, "%s to subscribe" % name, procs=procs)
        wait_for(subscribed("/servo/angle", "/%s/assembler" % name), 30, "%s to subscribe" % name, procs=procs)
    return recorder, recording


def play(procs, bag, rate=2):
    # -d 2: every node's connection is up before the first message (--wait-for-subscribers waits for one
    # subscriber a topic, and a node that connects a moment later would miss the first scans).
    proc = procs.start("player", ["rosbag", "play", "--clock", "-q", "--wait-for-subscribers", "-d", "2", "-r",
                                  str(rate), str(bag), "__name:=player"])
    try:
        assert proc.wait(180) == 0, procs.describe()
    except subprocess.TimeoutExpired:
        raise AssertionError("rosbag play did not finish\n" + procs.describe())


def finish(procs, recorder, nodes, scans):
    for name in nodes:
        wait_for_scans(procs, "/%s/assembler" % name, scans)
    for proc in procs.procs:
        if proc.name in nodes:
            assert proc.poll() is None, "%s died\n%s" % (proc.name, procs.describe())
    procs.stop(recorder)


def clouds_of(recording, name):
    messages = [msg for _, msg in read_recording(recording, "/%s/sweep/cloud" % name)]
    return [msg_to_cloud(msg) for msg in sorted(messages, key=lambda m: m.header.seq)]


def sorted_points(cloud):
    order = np.lexsort((cloud.points[:, 2], cloud.points[:, 1], cloud.points[:, 0], cloud.times))
    return cloud.times[order], cloud.points[order]


def assert_same_passes(live, expected, position_tolerance):
    assert len(expected) >= 4
    # Every pass but the last, which only the end of the input closes.
    assert [c.stamp for c in live] == pytest.approx([c.stamp for c in expected[:-1]], abs=1e-6)
    for got, want in zip(live, expected):
        assert got.size == want.size and got.frame_id == want.frame_id
        got_t, got_p = sorted_points(got)
        want_t, want_p = sorted_points(want)
        np.testing.assert_allclose(got_t, want_t, atol=2e-6)
        np.testing.assert_allclose(got_p, want_p, atol=position_tolerance)


def obstacle_scans_of(recording, name):
    return [(t, msg) for t, msg in read_recording(recording, "/%s/sweep/obstacle_scan" % name)]


def test_moving_robot_live_gives_the_offline_points_and_a_standing_robot_the_same_cloud_as_before(
        roscore, sim_time, procs, tmp_path):
    """One playing of a moving recording (TF received 0.2 s after its stamps: late, within ~tf_timeout)
    through three nodes: fixed frame odom; fixed frame odom with clouds in base_link; no fixed frame."""
    bag = tmp_path / "moving.bag"
    duration = 18.0
    scans = bagtools.write_wall_bag(str(bag), duration=duration, lag=LAG, scan_stamp="end",
                                    extra=motion.motion_writer(duration, late=0.2))
    expected_fixed = offline(bag, tmp_path, "fixed", "--fixed-frame", "odom")
    expected_base = offline(bag, tmp_path, "base", "--fixed-frame", "odom", "--target-frame", "base_link")
    expected_standing = offline(bag, tmp_path, "standing")

    nodes = {"fixed": {"fixed_frame": "odom"},
             "base": {"fixed_frame": "odom", "target_frame": "base_link", "rolling_window": 2.0, "live_rate": 2.0},
             "standing": {}}
    recorder, recording = start_nodes(procs, tmp_path, nodes, extra_topics=["/base/sweep/cloud_live"])
    play(procs, bag)
    finish(procs, recorder, nodes, scans)

    # Live and offline give the same points (the node samples TF every 50 ms and interpolates: well within
    # 0.5 mm of the recording's own samples at this speed).
    fixed = clouds_of(recording, "fixed")
    assert_same_passes(fixed, expected_fixed, 5e-4)
    assert {c.frame_id for c in fixed} == {"odom"}
    assert_same_passes(clouds_of(recording, "base"), expected_base, 5e-4)
    # The rolling cloud too is in the target frame as it was at its stamp, made of points each placed at the
    # robot's pose at its own beam time.
    rolling = [msg_to_cloud(msg) for _, msg in read_recording(recording, "/base/sweep/cloud_live")]
    assert len(rolling) >= 5 and {c.frame_id for c in rolling} == {"base_link"}
    for cloud in rolling:
        xyz, q = motion.base_in_odom([cloud.stamp])
        base = Poses(np.tile(q, (cloud.size, 1)), np.tile(xyz, (cloud.size, 1)), np.ones(cloud.size, bool))
        in_odom = cloud._replace(points=base.apply(cloud.points))
        assert np.abs(motion.to_sweep_base(in_odom)[:, 0] - bagtools.WALL_X).max() < 0.01
    # A standing robot: exactly today's cloud, in sweep_base, although TF is there.
    standing = clouds_of(recording, "standing")
    assert_same_passes(standing, expected_standing, 1e-5)
    assert {c.frame_id for c in standing} == {"sweep_base"}

    # Every point at the robot's pose at its own beam time: moved back by the true pose, it is on the wall.
    points = np.concatenate([motion.to_sweep_base(c) for c in fixed])
    assert np.abs(points[:, 0] - bagtools.WALL_X).max() < 0.01
    # ... which the robot's motion would smear by far more if nothing moved them.
    assert np.abs(np.concatenate([c.points[:, 0] for c in fixed]) - bagtools.WALL_X).max() > 0.5

    for name in nodes:
        diagnostics = diagnostics_values(recording, "/%s/assembler" % name)
        assert int(diagnostics["scans dropped"]) == 0, (name, diagnostics)
        assert int(diagnostics.get("beams without transform", 0)) == 0, (name, diagnostics)
    diagnostics = diagnostics_values(recording, "/fixed/assembler")
    assert diagnostics["fixed frame"] == "odom" and diagnostics["cloud frame"] == "odom"
    # One pose query per batch of beams, never one per beam; every odometry transform received and kept.
    assert int(diagnostics["TF lookups (pose queries)"]) < scans
    assert int(diagnostics["TF transforms received"]) > 0

    # The obstacle scan: in sweep_base as it is at the scan's stamp, from the newest pass kept in odom.
    config = configuration.validate({})
    geometry = ObstacleScanGeometry.full_circle(720, config["range_min"], config["range_max"])   # the default bins
    obstacle = [msg for _, msg in obstacle_scans_of(recording, "fixed")]
    assert len(obstacle) == len(fixed) and {m.header.frame_id for m in obstacle} == {"sweep_base"}
    same_bins, differences = [], []
    # Its stamp is the newest TF at publishing: the pass's last beam or later, by as much as TF runs ahead (more
    # where a busy machine held the node up and it took in TF's burst first), never past the next pass's end.
    ends = [c.times.max() for c in fixed] + [bagtools.T0 + duration + 1.0]
    for k, (cloud, scan) in enumerate(zip(fixed, sorted(obstacle, key=lambda m: m.header.stamp.to_sec()))):
        stamp = scan.header.stamp.to_sec()
        assert ends[k] - 1e-6 <= stamp <= ends[k + 1], (k, stamp, ends)
        here = motion.sweep_in_odom([stamp]).inverse()
        in_base = Poses(np.tile(here.rotations, (cloud.size, 1)), np.tile(here.translations, (cloud.size, 1)),
                        np.ones(cloud.size, bool)).apply(cloud.points)
        want = nearest_per_bearing(in_base, geometry, config["min_height"], config["max_height"])
        got = np.asarray(scan.ranges, dtype=np.float64)
        both = np.isfinite(want) & np.isfinite(got)
        same_bins.append(np.isfinite(want) == np.isfinite(got))
        differences.append(np.abs(got[both] - want[both]))
    # The same bins hold a point, at the same range (a point on a bin's edge may fall either side).
    same_bins, differences = np.concatenate(same_bins), np.concatenate(differences)
    assert differences.size > 100 and np.mean(same_bins) > 0.98
    assert np.mean(differences < 0.001) > 0.98, np.percentile(differences, [50, 95, 100])


def status_sequence(recording, node):
    """(level, message, values) of every diagnostic status of the node, in order."""
    from test_live_support import read_recording as read
    prefix = node.strip("/") + ":"
    out = []
    for _, msg in read(recording, "/diagnostics"):
        for status in msg.status:
            if status.name.startswith(prefix):
                out.append((ord(status.level) if isinstance(status.level, bytes) else int(status.level),
                            status.message, {v.key: v.value for v in status.values}))
    return out


def test_tf_none_misspelt_late_stopping_and_reset_live(roscore, sim_time, procs, tmp_path):
    """TF from a TransformBroadcaster on the bag's clock, 0.1 s late (within ~tf_timeout): none for the first
    3 s, none from 9 to 12 s (stopped, then back), an odometry reset at 16 s. One node with fixed frame odom,
    one with a misspelt fixed frame."""
    bag = tmp_path / "wall.bag"
    duration = 30.0      # OK again for several diagnostics after the reset
    scans = bagtools.write_wall_bag(str(bag), duration=duration, lag=LAG, scan_stamp="end")
    start, hole, reset = 3.0, (9.0, 12.0), 16.0
    nodes = {"fixed": {"fixed_frame": "odom"}, "misspelt": {"fixed_frame": "odm"}}
    recorder, recording = start_nodes(procs, tmp_path, nodes)
    procs.start("odometry", [PY, REPO / "test" / "test_motion_support.py", "--late", "0.1", "--start", str(start),
                             "--hole", str(hole[0]), str(hole[1]), "--reset", str(reset)],
                env={"PYTHONPATH": "%s:%s" % (REPO / "test", __import__("os").environ.get("PYTHONPATH", ""))})
    wait_for(subscribed("/clock", "/odometry"), 30, "the odometry publisher", procs=procs)
    play(procs, bag, rate=1)     # the TF publisher's own timing, at its 50 Hz on the bag's clock
    finish(procs, recorder, nodes, scans)

    clouds = clouds_of(recording, "fixed")
    assert clouds, procs.describe()
    times = np.concatenate([c.times for c in clouds]) - bagtools.T0
    # Moved back by the true pose, every point is on the wall: nothing extrapolated, nothing interpolated
    # across the hole or the reset.
    points = np.concatenate([motion.to_sweep_base(c, reset) for c in clouds])
    assert np.abs(points[:, 0] - bagtools.WALL_X).max() < 0.01
    assert times.min() >= start - 0.001
    assert not np.any((times > hole[0] + 0.001) & (times < hole[1] - 0.001))
    # Recovery: points again after TF came back and after the reset.
    assert np.any((times > hole[1]) & (times < hole[1] + 1.0))
    assert np.any((times > reset) & (times < reset + 1.0))

    statuses = status_sequence(recording, "/fixed/assembler")
    warned = [i for i, (level, message, _) in enumerate(statuses)
              if level == 1 and message.startswith("no transform from odom to sweep_base")]
    assert warned, [s[:2] for s in statuses]
    # ... and OK again while the scans still came.
    assert any(level == 0 for level, _, _ in statuses[warned[-1]:]), [s[:2] for s in statuses]
    last = diagnostics_values(recording, "/fixed/assembler")
    assert int(last["beams without transform"]) > 0
    # At least the scans wholly without TF: before it started and in the hole (less ~tf_timeout's worth that
    # may wait for it to come back).
    assert int(last[NO_POSE_SCANS]) >= 20, last
    log = procs.log([p for p in procs.procs if p.name == "fixed"][0])
    assert "no transform from odom to sweep_base" in log

    # A misspelt fixed frame: no cloud, every scan dropped and counted, the diagnostics say which frame.
    assert not [c for c in clouds_of(recording, "misspelt") if c.size]
    misspelt = status_sequence(recording, "/misspelt/assembler")
    assert any(level == 1 and "odm" in message for level, message, _ in misspelt), [s[:2] for s in misspelt]
    last = diagnostics_values(recording, "/misspelt/assembler")
    assert "odm" in last["last TF error"]
    # Every scan is dropped for want of a transform but those still held when the recording ended.
    held = int(last["scans waiting for angles"])
    assert int(last["scans used"]) == 0 and held < 30 and int(last[NO_POSE_SCANS]) + held == scans, last


def test_a_time_jump_keeps_the_static_links_and_the_clouds_come_again(roscore, sim_time, procs, tmp_path):
    """A moving recording played twice (time jumps back, as with rosbag play -l or a restarted simulator): the
    node lets go of the old timeline's odometry but keeps /tf_static, which is latched and sent once (rosbag
    play sends it just before the first angle shows the jump). It cleared the static link too, and published
    no cloud after the jump; now the second loop gives the first one's clouds again."""
    bag = tmp_path / "moving.bag"
    duration = 12.0
    scans = bagtools.write_wall_bag(str(bag), duration=duration, lag=LAG, scan_stamp="end",
                                    extra=motion.motion_writer(duration, late=0.05))
    nodes = {"fixed": {"fixed_frame": "odom"}}
    recorder, recording = start_nodes(procs, tmp_path, nodes)
    # Looping (-l), /tf_static is sent at the start of each loop, just before the angle that shows the jump: a
    # second `rosbag play` would jump the clock (and clear the node) before it.
    player = procs.start("player", ["rosbag", "play", "--clock", "-q", "-l", "--wait-for-subscribers", "-d", "2",
                                    "-r", "2", str(bag), "__name:=player"])
    wait_for_scans(procs, "/fixed/assembler", 2 * scans - 10, timeout=120)
    procs.stop(player)
    finish(procs, recorder, nodes, 2 * scans - 10)
    clouds = clouds_of(recording, "fixed")
    stamps = [c.stamp for c in clouds]
    jumps = [i for i in range(1, len(stamps)) if stamps[i] < stamps[i - 1]]
    assert jumps, (stamps, procs.describe())
    first, second = clouds[:jumps[0]], clouds[jumps[0]:(jumps + [len(clouds)])[1]]
    assert len(first) >= 2 and len(second) >= len(first) - 1, (stamps, procs.describe())
    for a, b in zip(first, second):
        assert a.stamp == pytest.approx(b.stamp, abs=1e-6) and a.size == b.size
    assert int(diagnostics_values(recording, "/fixed/assembler")["time jumps"]) >= 1
