"""The live simulator node with a moving robot (real roscore, real processes, rosbag record): odometry
odom -> base_link on /tf at 50 Hz, stamped late as asked, following the robot's true path; base_link -> sweep_base
on /tf_static, latched so that a subscriber that comes late still gets it."""
import math
import re
import subprocess

import numpy as np
import pytest

from lidar_sweep.robot_motion import RobotBase

from test_live_support import Processes, published, read_recording, record_argv, sim_argv, subscribed, wait_for

T0, DURATION, LATENCY = 1700000000.0, 6.0, 0.02


@pytest.fixture(scope="module")
def live_run(roscore, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live_sim_motion")
    procs = Processes(tmp)
    try:
        early = tmp / "early.bag"
        recorder = procs.start("record", record_argv(early, ["/tf", "/simm/scan"], "recorder_early"))
        wait_for(subscribed("/tf", "/recorder_early"), 30, "the recorder", procs=procs)
        # The latency as a private parameter, the rest as flags: both ways in.
        sim = procs.start("sim", sim_argv("sweep_sim", "/simm", "--motion", "circle", "--t0", str(T0),
                                          "--duration", str(DURATION), "--seed", "2", "_odom_latency:=%g" % LATENCY))
        wait_for(published("/tf_static", "/simm/sweep_sim"), 30, "the static transform", procs=procs)
        late = tmp / "late.bag"
        late_recorder = procs.start("record_late", record_argv(late, ["/tf_static"], "recorder_late"))
        try:
            sim.wait(DURATION + 60)
        except subprocess.TimeoutExpired:
            raise AssertionError("the simulator did not end\n" + procs.describe())
        assert sim.returncode == 0, procs.describe()
        wait_for(subscribed("/tf_static", "/recorder_late"), 30, "the late recorder", procs=procs)
        procs.stop(recorder)
        procs.stop(late_recorder)
        yield {"early": early, "late": late, "procs": procs, "log": procs.log(sim)}
    finally:
        procs.close()


def test_odometry_is_published_on_tf_along_the_true_path_stamped_late(live_run):
    transforms = [tf for _, msg in read_recording(live_run["early"], "/tf") for tf in msg.transforms]
    assert {(tf.header.frame_id, tf.child_frame_id) for tf in transforms} == {("odom", "base_link")}
    stamps = np.array([tf.header.stamp.to_sec() for tf in transforms])
    # Every 20 ms (none lost once connected), from a step before t0 to the first stamp at or after the last beam.
    steps = np.round(np.diff(stamps) / 0.02)
    assert len(stamps) > 0.9 * (DURATION * 50 + 2), live_run["procs"].describe()
    assert np.all(steps == 1)
    np.testing.assert_allclose(np.diff(stamps), 0.02, atol=1e-6)
    assert stamps[-1] == pytest.approx(T0 + DURATION, abs=1e-6)
    x = np.array([tf.transform.translation.x for tf in transforms])
    y = np.array([tf.transform.translation.y for tf in transforms])
    z = np.array([tf.transform.translation.z for tf in transforms])
    yaw = np.array([2 * math.atan2(tf.transform.rotation.z, tf.transform.rotation.w) for tf in transforms])
    true_x, true_y, true_yaw = RobotBase("circle", t_start=T0).pose(stamps - LATENCY)
    np.testing.assert_allclose(x, true_x, atol=1e-9)
    np.testing.assert_allclose(y, true_y, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - true_yaw))), 0.0, atol=1e-9)
    np.testing.assert_allclose(z, -0.4)
    # The robot really drives: a quarter of its 0.57 m circle and more in 6 s.
    assert math.hypot(x[-1] - x[0], y[-1] - y[0]) > 0.5
    scans = read_recording(live_run["early"], "/simm/scan")
    assert len(scans) > 0.8 * DURATION * 10
    assert "and %d odometry transforms" % (DURATION * 50 + 2) in live_run["log"], live_run["log"]


def test_the_rig_is_on_tf_static_latched_for_late_subscribers(live_run):
    static = [tf for _, msg in read_recording(live_run["late"], "/tf_static") for tf in msg.transforms]
    assert len(static) == 1, live_run["procs"].describe()
    rig = static[0]
    assert (rig.header.frame_id, rig.child_frame_id) == ("base_link", "sweep_base")
    t, q = rig.transform.translation, rig.transform.rotation
    assert (t.x, t.y, t.z) == (0.1, 0.0, 0.4) and (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)


def test_a_path_out_of_the_room_is_refused_live_with_one_line(roscore):
    # Live, --duration defaults to 0 (for ever): a straight run must leave the room sooner or later.
    result = subprocess.run([str(a) for a in sim_argv("sweep_sim_bad", "/simbad", "--motion", "straight")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True, timeout=60)
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("sweep_sim: error: ")]
    assert len(lines) == 1 and "leaves room 'walls'" in lines[0], result.stderr


def test_a_driving_simulated_robot_gives_clouds_in_odom_at_the_noise_floor(roscore, tmp_path):
    """The live simulator drives a circle and publishes its odometry on /tf; the assembler with
    ~fixed_frame:=odom places every beam by its tf2 buffer. With exact odometry odom is the world: each complete
    pass's cloud is compared with the scene itself (offline the same rig gives 7.6-8.3 mm RMS; without the
    fixed frame hundreds of mm)."""
    from lidar_sweep.rosmsg import msg_to_cloud
    from lidar_sweep.scene import load_scene, surface_error

    from test_live_support import assembler_argv, wait_for_scans
    procs = Processes(tmp_path)
    duration, speed, lag = 14.0, 60.0, 0.05
    try:
        node = "/drive/assembler"
        procs.start("assembler", assembler_argv("assembler", "/drive", servo_lag=lag, scan_stamp="start",
                                                fixed_frame="odom", publish_tf="false"))
        recording = tmp_path / "clouds.bag"
        recorder = procs.start("record", record_argv(recording, ["/drive/sweep/cloud", "/diagnostics"],
                                                     "recorder_drive"))
        wait_for(subscribed("/drive/scan", node), 30, "the assembler to subscribe", procs=procs)
        wait_for(subscribed("/drive/sweep/cloud", "/recorder_drive"), 30, "the recorder", procs=procs)
        sim = procs.start("sim", sim_argv("sweep_sim", "/drive", "--wait-for-subscribers", "--motion", "circle",
                                          "--duration", str(duration), "--speed", str(speed), "--lag", str(lag),
                                          "--seed", "4"))
        try:
            sim.wait(duration + 60)
        except subprocess.TimeoutExpired:
            raise AssertionError("the simulator did not end\n" + procs.describe())
        assert sim.returncode == 0, procs.describe()
        published_scans = int(re.search(r"published (\d+) scans", procs.log(sim)).group(1))
        wait_for_scans(procs, node, published_scans)
        procs.stop(recorder)
        messages = sorted((m for _, m in read_recording(recording, "/drive/sweep/cloud")),
                          key=lambda m: m.header.seq)
    finally:
        procs.close()
    assert len(messages) >= 4, "only %d clouds" % len(messages)
    assert {m.header.frame_id for m in messages} == {"odom"}
    clouds = [msg_to_cloud(m) for m in messages[1:]]          # the first pass began mid-leg
    points = np.concatenate([c.points for c in clouds])
    error = surface_error(load_scene("room"), points)
    assert 1000 * error["rms"] < 12.0 and 1000 * error["p95"] < 25.0, error
