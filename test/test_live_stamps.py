"""~stamps live (real roscore, rosbag play --clock): scans stamped by a device's own clock (time since boot,
drifting), angles on the receive clock. With the default ~stamps auto the node maps the scans onto its receive
clock and places them as bag_to_cloud does offline, also when the machine stops it for a second; with ~stamps
header nothing meets and no cloud comes."""
import threading

import numpy as np
import pytest
import rosgraph
from rigbags import TRUTH_CONFIG, write_rig_recording

from lidar_sweep.rosmsg import msg_to_cloud
from lidar_sweep.scene import load_scene, surface_error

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


@pytest.fixture(scope="module")
def device_clock_run(roscore, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live_stamps")
    bag = tmp / "device.bag"
    write_rig_recording(bag, "ros1", "servo", layout="forward_end", duration=14.0, device_clock=(37.0, 2e-4))
    import rosbag
    with rosbag.Bag(str(bag)) as recording:
        scans = recording.get_message_count("/scan")
    procs = Processes(tmp)
    master = rosgraph.Master("/lidar_sweep_live_test")
    try:
        nodes = {"auto": {}, "header": {"stamps": "header"}}
        recording = tmp / "recorded.bag"
        topics = ["/diagnostics"] + ["/%s/sweep/cloud" % name for name in nodes]
        recorder = procs.start("record", record_argv(recording, topics, "recorder_stamps"))
        wait_for(subscribed("/auto/sweep/cloud", "/recorder_stamps"), 30, "the recorder", procs=procs)
        master.setParam("/use_sim_time", True)
        for name, params in nodes.items():
            procs.start(name, assembler_argv("assembler", "/" + name, scan_stamp="end",
                                             servo_lag=TRUTH_CONFIG["servo_lag"], **params)
                        + ["scan:=/scan", "servo/angle:=/servo/angle"])
        for name in nodes:
            wait_for(subscribed("/scan", "/%s/assembler" % name), 30, name, procs=procs)
            wait_for(subscribed("/servo/angle", "/%s/assembler" % name), 30, name, procs=procs)
        # At -r 1: the receive clock is the node's; a faster replay doubles every transport delay in bag time
        # (at -r 2 a busy machine put the live cloud 3 mm RMS off the offline one).
        # --hz 1000: the nodes' receive clock is rosbag play's /clock; at its default 100 Hz it moves in 10 ms
        # steps, an error the envelope takes for the device clock's (a robot's wall clock has none).
        player = procs.start("player", ["rosbag", "play", "--clock", "--hz", "1000", "-q", "--wait-for-subscribers",
                                        "-d", "2", str(bag), "__name:=player"])
        # A busy machine stops the auto node for 1 s in mid-recording (SIGSTOP): what it then catches up on has
        # receive times that tell nothing (the sim clock's thread lags the data's: too early), and the envelope
        # took them for the truth (17-34 mm RMS where 8 is the floor; the CI saw 14 mm without a stall of ours).
        auto = [p for p in procs.procs if p.name == "auto"][0]
        staller = threading.Timer(9.0, stall, (auto.pid, 1.0))
        staller.daemon = True
        staller.start()
        assert player.wait(120) == 0, procs.describe()
        staller.join()
        for name in nodes:
            wait_for_scans(procs, "/%s/assembler" % name, scans)
        procs.stop(recorder)
        yield {"bag": bag, "recording": recording, "tmp": tmp, "procs": procs}
    finally:
        procs.close()
        if master.hasParam("/use_sim_time"):
            master.deleteParam("/use_sim_time")


def test_auto_maps_a_device_clock_onto_the_receive_clock_live(device_clock_run):
    recording = device_clock_run["recording"]
    clouds = [msg_to_cloud(m) for _, m in read_recording(recording, "/auto/sweep/cloud")]
    assert len(clouds) >= 2, device_clock_run["procs"].describe()
    points = np.concatenate([c.points for c in clouds[1:]])     # the first pass began mid-leg
    error = surface_error(load_scene("room"), points)
    # The same rig offline converts at the sensor's floor (8.0 mm RMS); 1.5x that live.
    assert 1000 * error["rms"] < 12.0, error
    diagnostics = diagnostics_values(recording, "/auto/assembler")
    assert "mapped onto the receive clock (~stamps auto; different clocks" in diagnostics["stamps"], diagnostics
    # The decision to map is no time jump (the stamp check took the mapped stamps for one, and cleared the state).
    assert int(diagnostics["time jumps"]) == 0, diagnostics


def test_header_stamps_from_another_clock_meet_no_angle(device_clock_run):
    recording = device_clock_run["recording"]
    assert not read_recording(recording, "/header/sweep/cloud")
    diagnostics = diagnostics_values(recording, "/header/assembler")
    assert diagnostics["stamps"].startswith("header stamps"), diagnostics
    assert int(diagnostics["scans used"]) == 0 and int(diagnostics["scans received"]) > 100, diagnostics


def test_as_close_to_the_scene_as_offline(device_clock_run, tmp_path):
    """bag_to_cloud (--stamps auto by default) on the same recording: the live clouds are as close to the scene as
    the offline ones (the live receive clock is rosbag play's /clock, in 10 ms steps: the two envelopes differ
    by milliseconds, so the clouds are compared with the scene rather than point for point)."""
    import subprocess

    import yaml
    config = tmp_path / "rig.yaml"
    config.write_text(yaml.safe_dump(dict(TRUTH_CONFIG, scan_stamp="end")))
    clouds_bag = tmp_path / "offline.bag"
    result = subprocess.run([PY, str(REPO / "scripts" / "bag_to_cloud"), str(device_clock_run["bag"]), "-o",
                             str(tmp_path / "offline.ply"), "--config", str(config), "--bag-out", str(clouds_bag)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True, timeout=180)
    assert result.returncode == 0, result.stdout
    assert "mapped onto the receive clock" in result.stdout
    scene = load_scene("room")
    offline = [msg_to_cloud(m) for _, m in read_recording(clouds_bag, "/sweep/cloud")]
    live = [msg_to_cloud(m) for _, m in read_recording(device_clock_run["recording"], "/auto/sweep/cloud")]
    offline_rms = surface_error(scene, np.concatenate([c.points for c in offline[1:-1]]))["rms"]
    live_rms = surface_error(scene, np.concatenate([c.points for c in live[1:]]))["rms"]
    assert abs(live_rms - offline_rms) < 0.0015, (live_rms, offline_rms)


def test_angles_on_another_clock_are_no_time_jump(roscore, tmp_path):
    """ServoAngles stamped two hours behind, scans on the receive clock: the node maps the angles once ~stamps
    auto has seen both clocks. The stamp check took the mapped angles for a new timeline, believed a time jump
    and cleared the state (the first pass lost, 39 scans without an angle); now it starts its timeline afresh."""
    import rigbags
    bag = tmp_path / "angles.bag"
    write_rig_recording(bag, "ros1", "servo", duration=10.0, angle_clock=(rigbags.DEFAULT_T0 - 7200.0, 0.0))
    procs = Processes(tmp_path)
    master = rosgraph.Master("/lidar_sweep_live_test")
    try:
        recording = tmp_path / "recorded.bag"
        recorder = procs.start("record", record_argv(recording, ["/diagnostics", "/sweep/cloud"], "recorder_angles"))
        wait_for(subscribed("/sweep/cloud", "/recorder_angles"), 30, "the recorder", procs=procs)
        master.setParam("/use_sim_time", True)
        procs.start("assembler", assembler_argv("assembler", "/", scan_stamp="end",
                                                servo_lag=TRUTH_CONFIG["servo_lag"]))
        wait_for(subscribed("/servo/angle", "/assembler"), 30, "the assembler", procs=procs)
        player = procs.start("player", ["rosbag", "play", "--clock", "--hz", "1000", "-q", "--wait-for-subscribers",
                                        "-d", "2", str(bag), "__name:=player"])
        assert player.wait(120) == 0, procs.describe()
        import rosbag
        with rosbag.Bag(str(bag)) as played:
            scans = played.get_message_count("/scan")
        wait_for_scans(procs, "/assembler", scans)
        procs.stop(recorder)
        diagnostics = diagnostics_values(recording, "/assembler")
        assert "mapped onto the receive clock" in diagnostics["stamps"], diagnostics
        assert int(diagnostics["time jumps"]) == 0, diagnostics
        assert int(diagnostics["scans dropped"]) <= 5 and read_recording(recording, "/sweep/cloud"), diagnostics
    finally:
        procs.close()
        if master.hasParam("/use_sim_time"):
            master.deleteParam("/use_sim_time")
