"""The live simulator node into the sweep_assembler node (real roscore, real processes): clouds as close to the
scene as bag_to_cloud gets from the same simulator offline; the obstacle scan sees the table top that the
laser's level plane misses; TF carries the laser frame at the servo angle; the rolling cloud."""
import math
import re
import subprocess

import numpy as np
import pytest
import yaml

from lidar_sweep.rosmsg import msg_to_cloud
from lidar_sweep.scene import load_scene, surface_error
from lidar_sweep.sim import ServoModel

from test_live_support import (
    PY,
    REPO,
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

T0, SEED, SPEED, LAG, DURATION = 1700000000.0, 3, 60.0, 0.05, 13.0
SIM_OPTIONS = ["--seed", str(SEED), "--speed", str(SPEED), "--lag", str(LAG), "--t0", str(T0), "--duration",
               str(DURATION)]


@pytest.fixture(scope="module")
def live_run(roscore, tmp_path_factory):
    """Run simulator and assembler once for every test of this module; yields what was recorded."""
    tmp = tmp_path_factory.mktemp("live_sim")
    procs = Processes(tmp)
    try:
        node = "/sim/assembler"
        procs.start("assembler", assembler_argv("assembler", "/sim", servo_lag=LAG, scan_stamp="start",
                                                rolling_window=2.0, live_rate=4.0, obstacle_bins=360))
        recording = tmp / "recorded.bag"
        recorder = procs.start("record", record_argv(recording, [
            "/sim/sweep/cloud", "/sim/sweep/cloud_live", "/sim/sweep/obstacle_scan", "/tf", "/diagnostics"],
            "recorder_sim"))
        wait_for(subscribed("/sim/scan", node), 30, "the assembler to subscribe", procs=procs)
        wait_for(subscribed("/sim/sweep/cloud_live", "/recorder_sim"), 30, "the recorder", procs=procs)
        wait_for(subscribed("/tf", "/recorder_sim"), 30, "the recorder", procs=procs)
        sim = procs.start("sim", sim_argv("sweep_sim", "/sim", "--wait-for-subscribers", *SIM_OPTIONS))
        try:
            sim.wait(DURATION + 60)
        except subprocess.TimeoutExpired:
            raise AssertionError("the simulator did not end\n" + procs.describe())
        assert sim.returncode == 0, procs.describe()
        published = re.search(r"published (\d+) scans, (\d+) servo angles", procs.log(sim))
        assert published, procs.describe()
        wait_for_scans(procs, node, int(published.group(1)))
        procs.stop(recorder)
        yield {"recording": recording, "node": node, "procs": procs, "tmp": tmp, "angles": int(published.group(2))}
    finally:
        procs.close()


def complete_passes(recording):
    messages = sorted((m for _, m in read_recording(recording, "/sim/sweep/cloud")), key=lambda m: m.header.seq)
    clouds = [msg_to_cloud(m) for m in messages]
    # The first pass began with the simulator, mid-leg; the others run from reversal to reversal.
    return clouds[1:]


def offline_passes(tmp):
    """The same rig through the offline path: sweep_sim writes a bag, bag_to_cloud reads it with the truth's
    reconstruction settings."""
    bag = tmp / "offline.bag"
    result = subprocess.run([PY, str(REPO / "scripts" / "sweep_sim"), "-o", str(bag)] + SIM_OPTIONS,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True, timeout=180)
    assert result.returncode == 0, result.stdout
    truth = yaml.safe_load(bag.with_suffix(".truth.yaml").read_text())
    config = tmp / "offline_config.yaml"
    config.write_text(yaml.safe_dump(truth["config"]))
    clouds_bag = tmp / "offline_clouds.bag"
    result = subprocess.run([PY, str(REPO / "scripts" / "bag_to_cloud"), str(bag), "-o", str(tmp / "offline.ply"),
                             "--config", str(config), "--bag-out", str(clouds_bag), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True, timeout=180)
    assert result.returncode == 0, result.stdout
    clouds = [msg_to_cloud(m) for _, m in read_recording(clouds_bag, "/sweep/cloud")]
    return clouds[1:-1]     # complete passes only


def test_simulated_clouds_match_the_truth_as_well_as_offline(live_run):
    scene = load_scene("room")
    live = complete_passes(live_run["recording"])
    offline = offline_passes(live_run["tmp"])
    # 13 s at 60 deg/s over 180 deg: a pass every 3 s.
    assert len(live) >= 3, live_run["procs"].describe()
    assert len(offline) >= 3
    for cloud in live:
        assert cloud.frame_id == "sweep_base"
        assert 0.8 * 3.0 * 10 * 455 * 0.7 < cloud.size     # most of 30 scans' beams
    live_error = surface_error(scene, np.concatenate([c.points for c in live]))
    offline_error = surface_error(scene, np.concatenate([c.points for c in offline]))
    assert live_error["rms"] <= 1.2 * offline_error["rms"] + 0.001, (live_error, offline_error)
    assert live_error["p95"] <= 1.2 * offline_error["p95"] + 0.002, (live_error, offline_error)
    # The published figure (README, bench_offline: perpendicular, per beam, true lag) is 8.1 / 16.5 mm at every
    # speed; the bound is 1.5 times that.
    assert live_error["rms"] < 1.5 * 0.0081 and live_error["p95"] < 1.5 * 0.0165, (live_error, offline_error)
    assert offline_error["rms"] < 1.5 * 0.0081 and offline_error["p95"] < 1.5 * 0.0165, offline_error
    # Per pass too: no pass is bad (a timing slip shows as one smeared pass).
    for cloud in live:
        assert surface_error(scene, cloud.points)["p95"] <= 1.5 * offline_error["p95"] + 0.003
    diagnostics = diagnostics_values(live_run["recording"], live_run["node"])
    assert float(diagnostics["sweep period (s)"]) == pytest.approx(2 * 180.0 / SPEED, abs=0.1)
    # At most the scans that came before the first angle sample did (the two topics connect one by one).
    assert int(diagnostics["scans dropped"]) <= 3, diagnostics


def nearest_in_band(scene, bearing, low, high, heights=200):
    """Truth: the horizontal distance to the nearest surface at ``bearing`` over heights in [low, high]."""
    z = np.linspace(low, high, heights)
    origins = np.stack([np.zeros(heights), np.zeros(heights), z], axis=1)
    directions = np.tile([math.cos(bearing), math.sin(bearing), 0.0], (heights, 1))
    return float(np.min(scene.ray_cast(origins, directions)))


def test_the_obstacle_scan_sees_the_table_top_the_level_plane_misses(live_run):
    scene = load_scene("room")
    scans = [m for _, m in read_recording(live_run["recording"], "/sim/sweep/obstacle_scan")]
    assert scans, live_run["procs"].describe()
    scan = scans[-1]
    assert scan.header.frame_id == "sweep_base"
    ranges = np.asarray(scan.ranges)
    bearings = scan.angle_min + np.arange(len(ranges)) * scan.angle_increment
    assert len(ranges) == 360 and scan.angle_increment == pytest.approx(math.radians(1.0))
    # Between the scan planes of a sweep (6 deg apart at 60 deg/s) some bearings have no point in the band:
    # NaN (no measurement), never inf (free).
    seen = np.isfinite(ranges)
    assert not np.isinf(ranges).any()
    assert seen.mean() > 0.2, ranges
    # Toward the table top (bearings -48..-20 deg) and the chair seat (27..43 deg), between their legs, the
    # level plane sees the walls behind them.
    checked = 0
    for k in range(len(ranges)):
        degrees = math.degrees(bearings[k])
        if not ((-48 <= degrees <= -20 or 27 <= degrees <= 43) and seen[k]):
            continue
        plane = nearest_in_band(scene, bearings[k], 0.0, 0.0, heights=1)
        band = nearest_in_band(scene, bearings[k], -0.1, 1.5)
        if plane < band + 1.0:
            continue                         # a table leg stands in the level plane here
        # The level laser plane misses the table top by a metre and more; the obstacle scan has it ...
        assert ranges[k] == pytest.approx(band, abs=0.05), (degrees, ranges[k], band, plane)
        checked += 1
    assert checked >= 3, ranges
    # ... and everywhere else the nearest thing in the band is found too.
    truth = np.array([nearest_in_band(scene, b, -0.1, 1.5, heights=60) for b in bearings[seen]])
    assert np.median(np.abs(ranges[seen] - truth)) < 0.03


def test_tf_carries_the_laser_frame_at_the_interpolated_servo_angle(live_run):
    servo = ServoModel(limits=(-90.0, 90.0), speed=SPEED, lag=LAG, t_ref=T0)
    errors = []
    for _, msg in read_recording(live_run["recording"], "/tf"):
        for t in msg.transforms:
            if t.child_frame_id != "laser":
                continue
            assert t.header.frame_id == "sweep_base"
            q = t.transform.rotation
            # Perpendicular mount: the laser's x axis is (cos φ, sin φ, 0) and its y axis is +z.
            x_axis = (1 - 2 * (q.y * q.y + q.z * q.z), 2 * (q.x * q.y + q.w * q.z), 2 * (q.x * q.z - q.w * q.y))
            y_axis_z = 2 * (q.y * q.z + q.w * q.x)
            assert y_axis_z == pytest.approx(1.0, abs=1e-6)
            phi = math.atan2(x_axis[1], x_axis[0])
            # The shaft is at the reported angle lag seconds after it was reported.
            stamp = t.header.stamp.to_sec()
            errors.append(abs(phi - float(servo.command(stamp - LAG))))
    assert len(errors) > 0.8 * 50 * DURATION
    assert max(errors) < math.radians(0.01)


def test_the_laser_tf_goes_out_together_and_none_is_lost(live_run):
    """~tf_period (0.1 s): every angle sample's transform, about five to a TFMessage."""
    per_message = []
    for _, msg in read_recording(live_run["recording"], "/tf"):
        laser = [t for t in msg.transforms if t.child_frame_id == "laser"]
        if laser:
            per_message.append(len(laser))
    assert sum(per_message) == live_run["angles"]
    assert len(per_message) <= 11 * DURATION and np.mean(per_message) >= 4.0, per_message


def test_a_lone_angle_samples_transform_goes_out_without_a_newer_one(roscore, tmp_path):
    """One angle sample and nothing after it (the servo stopped sending): its transform still goes out, by the
    wall clock once it has waited ~tf_period."""
    procs = Processes(tmp_path)
    try:
        ns, recording = "/lone", tmp_path / "tf.bag"
        procs.start("assembler", assembler_argv("assembler", ns, servo_lag=LAG))
        recorder = procs.start("record", record_argv(recording, ["/tf"], "recorder_lone"))
        wait_for(subscribed("%s/servo/angle" % ns, "%s/assembler" % ns), 30, "the assembler", procs=procs)
        wait_for(subscribed("/tf", "/recorder_lone"), 30, "the recorder", procs=procs)
        publisher = procs.start("angle", ["rostopic", "pub", "-1", "-s", "%s/servo/angle" % ns,
                                          "lidar_sweep/ServoAngle", "{header: {stamp: now}, angle: 0.25}"])
        publisher.wait(30)
        procs.stop(recorder)
        laser = [t for _, msg in read_recording(recording, "/tf") for t in msg.transforms
                 if t.child_frame_id == "laser"]
        assert len(laser) == 1, procs.describe()
    finally:
        procs.close()


def test_the_rolling_cloud_holds_the_last_seconds(live_run):
    scene = load_scene("room")
    messages = [m for _, m in read_recording(live_run["recording"], "/sim/sweep/cloud_live")]
    assert len(messages) >= 0.5 * 4.0 * DURATION
    clouds = [msg_to_cloud(m) for m in messages]
    late = clouds[len(clouds) // 2:]
    for cloud in late:
        span = cloud.times.max() - cloud.times.min()
        assert 1.8 < span <= 2.0 + 1e-3
        assert 0.8 * 2.0 * 10 * 455 * 0.7 < cloud.size
    assert surface_error(scene, late[-1].points)["p95"] < 0.05


def test_waiting_for_subscribers_loses_none_of_the_first_messages(roscore, tmp_path):
    """--wait-for-subscribers: nothing goes out while nobody listens; the first scan and angle a late subscriber
    gets are the simulator's very first (seq 1: rospy numbers each topic's messages from 1)."""
    procs = Processes(tmp_path)
    try:
        sim = procs.start("sim", sim_argv("sweep_sim", "/waiting", "--wait-for-subscribers", "--duration", "2"),
                          env={"PYTHONUNBUFFERED": "1"})
        wait_for(lambda: "waiting for subscribers" in procs.log(sim), 30, "the simulator to wait", procs=procs)
        try:
            sim.wait(3)
            raise AssertionError("the simulator ran without subscribers\n" + procs.describe())
        except subprocess.TimeoutExpired:
            pass
        echoes = [procs.start("echo_" + topic.split("/")[-1], ["rostopic", "echo", "-n", "1", topic + "/header/seq"])
                  for topic in ("/waiting/scan", "/waiting/servo/angle")]
        for echo in echoes:
            echo.wait(60)
        sim.wait(60)
        assert sim.returncode == 0, procs.describe()
        for echo in echoes:
            assert procs.log(echo).split()[0] == "1", procs.describe()
    finally:
        procs.close()
