"""--angle-from-tf on the receive clock (DESIGN.md Timing, `stamps`): a rig whose servo angle comes only as TF
stamped by a device's own clock. Under --stamps receive|auto the TF link's stamps take part in the clock decision
as the angle and are mapped by their own lower envelope, as every other stamped angle source; under
--stamps header nothing meets the scans and the error says so. Real recordings (rosbags writer, rigbags) from
the rig simulator, compared with the scene."""
import re

import numpy as np
import pytest
from rigbags import write_rig_recording

from test_rig_recordings import FLOOR_RMS, convert, recording_path, rms_of

pytest.importorskip("lidar_sweep.poses")

TF_LINK = "/tf servo_base -> laser_tilt (TF angle)"
# The TF publisher's clock: 1000 s since boot, running 30 ppm slow; the scans' device clock another one.
TF_CLOCK = (1000.0, -3e-5)
SCAN_CLOCK = (100.0, 5e-5)


def clock_line(out):
    return next(line for line in out.splitlines() if line.startswith("  stamps:"))


def drift_of(line, name):
    match = re.search(re.escape(name) + r" drift ([-+][0-9.]+) ppm", line)
    assert match, line
    return float(match.group(1))


@pytest.mark.parametrize("storage", ["ros1", "mcap"])
def test_tf_angles_on_a_device_clock_are_mapped_onto_the_receive_clock(tmp_path, capsys, storage):
    path = recording_path(tmp_path, storage)
    flags = write_rig_recording(path, storage, "tf", device_clock=SCAN_CLOCK, angle_clock=TF_CLOCK, duration=12.0)
    figures = {}
    for mode in ("receive", "auto"):
        status, out, err, cloud = convert(tmp_path, path, flags + ["--stamps", mode], capsys)
        assert status == 0, err
        line = clock_line(out)
        assert "mapped onto the receive clock" in line
        assert "/scan +" in line and TF_LINK + " +" in line      # both clocks' offsets named
        assert drift_of(line, TF_LINK) == pytest.approx(-30.0, abs=3.0)
        assert drift_of(line, "/scan") == pytest.approx(50.0, abs=3.0)
        figures[mode] = rms_of(cloud)
        assert figures[mode] < FLOOR_RMS, figures
    assert "stamps from another clock" in clock_line(out)          # auto says why it mapped
    # Told to keep the header stamps: the scans (100 s) and the TF angles (1000 s) never meet.
    status, out, err, _ = convert(tmp_path, path, flags + ["--stamps", "header"], capsys)
    assert status == 2 and "no servo angle" in err, err
    print("TF angle on a device clock (%s): RMS receive %.2f mm, auto %.2f mm" % (
        storage, 1e3 * figures["receive"], 1e3 * figures["auto"]))


def test_only_the_tf_angles_on_another_clock(tmp_path, capsys):
    """The scans on the receive clock, only the TF angle off by 1000 s: auto must see it from the TF link alone,
    and the cloud only comes out if the TF angle samples themselves are mapped (the scans barely move)."""
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "tf", angle_clock=TF_CLOCK, duration=12.0)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    line = clock_line(out)
    from lidar_sweep.clocks import format_offset
    from lidar_sweep.sim import DEFAULT_T0
    # The receive clock minus the TF clock: the recording's start time less the 1000 s since boot.
    assert "stamps from another clock" in line and "%s %s" % (TF_LINK, format_offset(DEFAULT_T0 - 1000.0)) in line
    rms = rms_of(cloud)
    assert rms < FLOOR_RMS
    status, out, err, cloud = convert(tmp_path, path, flags + ["--stamps", "receive"], capsys)
    assert status == 0, err
    assert rms_of(cloud) < FLOOR_RMS
    status, _, err, _ = convert(tmp_path, path, flags + ["--stamps", "header"], capsys)
    assert status == 2 and "no servo angle" in err, err
    print("TF angle alone on a device clock: RMS auto %.2f mm" % (1e3 * rms))


def test_mapped_tf_angle_times_lie_on_the_receive_clock(tmp_path):
    """The angle times bag_to_cloud gets are the TF stamps mapped by the link's lower envelope: just before
    each message's receive time (never after it), with the device's steady spacing, not the receive jitter."""
    from lidar_sweep.bagread import SweepRecording
    path = recording_path(tmp_path, "mcap")
    write_rig_recording(path, "mcap", "tf", angle_clock=TF_CLOCK, duration=12.0)
    frames = ("servo_base", "laser_tilt")
    with SweepRecording(path, angle_from_tf=frames, stamps="receive") as recording:
        times = np.concatenate([chunk.angle_times for chunk in recording.chunks()])
        link = recording._tf_link_samples()[frames + (False,)]
    order = np.argsort(link.times)
    receive = link.receive[order]
    assert times.size == receive.size == 601
    delays = receive - times
    assert delays.min() >= -1e-6 and np.median(delays) < 2e-3        # on the receive clock
    assert np.std(np.diff(times)) < 0.2 * np.std(np.diff(receive))    # the device's fine timing kept
    with SweepRecording(path, angle_from_tf=frames, stamps="header") as recording:
        header_times = np.concatenate([chunk.angle_times for chunk in recording.chunks()])
    np.testing.assert_array_equal(header_times, link.times[order])   # --stamps header: as recorded


def test_one_clock_keeps_the_tf_stamps_and_names_the_link(tmp_path, capsys):
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "tf")
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    line = clock_line(out)
    assert "header stamps as recorded" in line and "one clock" in line and TF_LINK in line
    assert rms_of(cloud) < FLOOR_RMS


def test_transform_receive_times_match_the_rosbag2_reader(tmp_path):
    """The ROS 1 fast TF decoder keeps the same receive times as the rosbags path of a ROS 2 recording of the
    same rig (both written from the same events)."""
    from lidar_sweep import tf_angles
    from lidar_sweep.bagread import open_reader
    samples = {}
    for storage in ("ros1", "sqlite3"):
        folder = tmp_path / storage
        folder.mkdir()
        path = recording_path(folder, storage)
        write_rig_recording(path, storage, "tf", angle_clock=TF_CLOCK, duration=2.0)
        reader = open_reader(path)
        try:
            samples[storage] = tf_angles.read_samples(reader, reader.decoder)
        finally:
            reader.close()
    assert sorted(samples["ros1"]) == sorted(samples["sqlite3"]) == [
        ("base_link", "servo_base", True), ("servo_base", "laser_tilt", False)]
    for key, ros1 in samples["ros1"].items():
        ros2 = samples["sqlite3"][key]
        for field in ros1._fields:
            np.testing.assert_allclose(getattr(ros1, field), getattr(ros2, field), rtol=0, atol=1e-6)


def add_moving_link(source, target, clock, parent="laser_tilt", child="laser_head", seed=5):
    """Copy the ROS 1 recording ``source`` to ``target`` with one more moving TF link (parent → child, the
    identity, 50 Hz) published by another device, stamped by its own ``clock`` (offset s, drift)."""
    from rigbags import _write, header, typestore
    from rosbags.rosbag1 import Reader

    from lidar_sweep.sim import DEFAULT_T0
    store = typestore("ros1")
    events = []
    with Reader(source) as reader:
        for connection, received, raw in reader.messages():
            events.append((received * 1e-9, connection.topic, connection.msgtype,
                           store.deserialize_ros1(raw, connection.msgtype)))
    rng = np.random.default_rng(seed)
    types = store.types
    for true in DEFAULT_T0 - 0.1 + np.arange(0.0, 12.3, 0.02):
        stamp = true - DEFAULT_T0 + clock[0] + (true - DEFAULT_T0) * clock[1]
        transform = types["geometry_msgs/msg/TransformStamped"](
            header=header(store, stamp, parent), child_frame_id=child,
            transform=types["geometry_msgs/msg/Transform"](
                translation=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                rotation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
        events.append((true + 0.0005 + rng.exponential(0.0003), "/tf", "tf2_msgs/msg/TFMessage",
                       types["tf2_msgs/msg/TFMessage"](transforms=[transform])))
    events.sort(key=lambda e: e[0])
    _write(target, "ros1", store, events)


def test_each_moving_link_on_the_chain_is_mapped_by_its_own_envelope(tmp_path, capsys):
    """Two moving links between the TF angle's frames, each from a device with its own clock (1000 s and
    5000 s since boot): each is mapped onto the receive clock by its own envelope before the chain is composed.
    One envelope for both would leave one of them thousands of seconds off."""
    single = str(tmp_path / "single.bag")
    write_rig_recording(single, "ros1", "tf", angle_clock=TF_CLOCK, duration=12.0)
    path = str(tmp_path / "rec.bag")
    add_moving_link(single, path, clock=(5000.0, 2e-5))
    flags = ["--angle-from-tf", "servo_base", "laser_head", "--scan-stamp", "end"]
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    line = clock_line(out)
    head = "/tf laser_tilt -> laser_head (TF angle)"
    assert "stamps from another clock" in line and TF_LINK in line and head in line
    assert drift_of(line, TF_LINK) == pytest.approx(-30.0, abs=3.0)
    assert drift_of(line, head) == pytest.approx(20.0, abs=3.0)
    rms = rms_of(cloud)
    assert rms < FLOOR_RMS
    # As recorded, the two links' stamps (1000 s and 5000 s) never meet: no composed angle at all.
    status, _, err, _ = convert(tmp_path, path, flags + ["--stamps", "header"], capsys)
    assert status == 2 and "never overlap in time" in err, err
    print("two moving TF links on two device clocks: RMS auto %.2f mm" % (1e3 * rms))
