"""Recordings as other rigs and drivers make them, written with the rosbags writer from the rig
simulator: ROS 1 and ROS 2 (sqlite3, mcap), every angle source, device clocks, time_increment 0, driver beam
layouts. Each converts at the noise floor against the scene (the LD19's 10 mm range noise gives 8.0 mm RMS
point-to-surface here) or fails with the helpful error."""
import os

import pytest
import yaml
from rigbags import TRUTH_CONFIG, strip_definitions, write_rig_recording

from lidar_sweep import config as configuration
from lidar_sweep import reader_process
from lidar_sweep.bagread import BagReader
from lidar_sweep.cloud_io import read_cloud
from lidar_sweep.scene import load_scene, surface_error
from lidar_sweep.tools import bag_to_cloud

# The noise floor on these recordings is 8.0 mm RMS (forward layout, ServoAngle, one clock); the goal is
# within 8.6 mm. Whole-degree angles (Int32, UInt8) are allowed a little more.
FLOOR_RMS = 0.0086
WHOLE_DEGREE_RMS = 0.0095
REVERSE_TIMING = pytest.mark.skipif("beam_order" not in configuration.DEFAULTS,
                                    reason="needs the beam_order timing rule (lead's beam-pipeline rewrite)")


def recording_path(folder, storage):
    return str(folder / ("rec.bag" if storage == "ros1" else "rec"))


def convert(folder, path, flags, capsys, **keys):
    config = folder / "truth.yaml"
    config.write_text(yaml.safe_dump(dict(TRUTH_CONFIG, **keys)))
    out = folder / "cloud.ply"
    status = bag_to_cloud.main([path, "-o", str(out), "--config", str(config)] + flags)
    captured = capsys.readouterr()
    return status, captured.out, captured.err, out


def rms_of(out):
    error = surface_error(load_scene("room"), read_cloud(str(out)).points)
    assert error["count"] > 30000, error
    return error["rms"]


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
@pytest.mark.parametrize("angle", ["servo", "float64_deg", "joint_state", "dynamixel", "tilt_scan",
                                   "stepper_field"])
def test_angle_sources_convert_at_the_noise_floor(tmp_path, capsys, storage, angle):
    path = recording_path(tmp_path, storage)
    flags = write_rig_recording(path, storage, angle)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert rms_of(cloud) < FLOOR_RMS
    assert "stamps: header stamps as recorded" in out and "one clock" in out
    assert "angle rate: 50.0 Hz" in out or angle == "tilt_scan"


@pytest.mark.parametrize("storage,angle", [("ros1", "int32_deg"), ("sqlite3", "uint8_deg")])
def test_whole_degree_std_msgs_numbers(tmp_path, capsys, storage, angle):
    path = recording_path(tmp_path, storage)
    flags = write_rig_recording(path, storage, angle)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert "in deg" in out
    assert rms_of(cloud) < WHOLE_DEGREE_RMS


def test_ros1_servo_angle_written_by_rosbags_takes_the_fast_path(tmp_path):
    from lidar_sweep.bagread import SweepRecording, decode_scans
    path = recording_path(tmp_path, "ros1")
    write_rig_recording(path, "ros1", "servo", duration=1.0)
    with SweepRecording(path) as recording:
        assert recording._decode_scans is decode_scans       # md5 and layout as rosbag writes them
        assert recording.angle_label == "lidar_sweep/ServoAngle" and recording.units == "rad"


def test_tf_angle(tmp_path, capsys):
    pytest.importorskip("lidar_sweep.poses")
    for storage in ("ros1", "mcap"):
        folder = tmp_path / storage
        folder.mkdir()
        path = recording_path(folder, storage)
        flags = write_rig_recording(path, storage, "tf")
        status, out, err, cloud = convert(folder, path, flags, capsys)
        assert status == 0, err
        assert "TF rotation of laser_tilt in servo_base" in out
        assert rms_of(cloud) < FLOOR_RMS


def test_fixed_frame_from_a_rosbag2_recordings_tf(tmp_path, capsys):
    path = recording_path(tmp_path, "mcap")
    flags = write_rig_recording(path, "mcap", "tf")
    # The rig's frame is servo_base, base_link -> servo_base the identity: the same cloud in base_link.
    status, out, err, cloud = convert(tmp_path, path, flags + ["--fixed-frame", "base_link"], capsys,
                                      frame_id="servo_base")
    assert status == 0, err
    assert rms_of(cloud) < FLOOR_RMS
    status, out, err, cloud = convert(tmp_path, path, flags + ["--fixed-frame", "odom"], capsys,
                                      frame_id="servo_base")
    assert status == 2 and "odom" in err and "base_link" in err


def test_tf_angle_errors(tmp_path, capsys):
    pytest.importorskip("lidar_sweep.poses")
    path = recording_path(tmp_path, "ros1")
    write_rig_recording(path, "ros1", "tf", duration=2.0)
    status, _, err, _ = convert(tmp_path, path, ["--angle-from-tf", "servo_base", "camera"], capsys)
    assert status == 2 and "camera not in the recording's TF" in err and "laser_tilt" in err
    status, _, err, _ = convert(tmp_path, path, ["--angle-from-tf", "base_link", "servo_base"], capsys)
    assert status == 2 and "nothing moves between base_link and servo_base" in err


@pytest.mark.parametrize("storage", ["ros1", "sqlite3"])
def test_device_clock_with_offset_and_drift_is_mapped_onto_the_receive_clock(tmp_path, capsys, storage):
    """Scans stamped by the device's clock since boot (100 s, running 50 ppm fast); angles unstamped Int32
    degrees as in a real RPLIDAR recording: auto maps the scans onto the receive clock."""
    path = recording_path(tmp_path, storage)
    flags = write_rig_recording(path, storage, "float64_deg", device_clock=(100.0, 5e-5), duration=12.0)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert "mapped onto the receive clock: stamps from another clock" in out
    assert rms_of(cloud) < FLOOR_RMS
    # Told to keep the header stamps, nothing meets the angles: the error says why.
    status, out, err, _ = convert(tmp_path, path, flags + ["--stamps", "header"], capsys)
    assert status == 2 and "no servo angle" in err


def test_stamps_receive_on_one_clock_changes_nothing_visible(tmp_path, capsys):
    path = recording_path(tmp_path, "mcap")
    flags = write_rig_recording(path, "mcap", "servo")
    status, out, err, cloud = convert(tmp_path, path, flags + ["--stamps", "receive"], capsys)
    assert status == 0, err
    assert "--stamps receive" in out
    assert rms_of(cloud) < FLOOR_RMS


@pytest.mark.parametrize("storage", ["ros1", "mcap"])
def test_time_increment_zero(tmp_path, capsys, storage):
    path = recording_path(tmp_path, storage)
    flags = write_rig_recording(path, storage, "servo", zero_time_increment=True)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert "time_increment 0 in 79 scans: beams timed from scan_time" in out
    assert rms_of(cloud) < FLOOR_RMS


def test_joint_state_with_zero_stamps_takes_the_receive_time(tmp_path, capsys):
    path = recording_path(tmp_path, "sqlite3")
    flags = write_rig_recording(path, "sqlite3", "joint_state", zero_joint_stamps=True)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert "/joint_states" not in out.split("stamps:")[1].split("\n")[0]     # not a stamped topic
    assert rms_of(cloud) < FLOOR_RMS


def test_joint_state_by_field_path(tmp_path, capsys):
    path = recording_path(tmp_path, "ros1")
    write_rig_recording(path, "ros1", "joint_state")
    status, out, err, cloud = convert(tmp_path, path, ["--angle-topic", "/joint_states", "--angle-field",
                                                       "position[1]", "--scan-stamp", "end"], capsys)
    assert status == 0, err
    assert "sensor_msgs/JointState field position[1]" in out
    assert rms_of(cloud) < FLOOR_RMS


def test_ld19_driver_layout(tmp_path, capsys):
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "servo", layout="ld19_driver")
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert rms_of(cloud) < FLOOR_RMS


@REVERSE_TIMING
@pytest.mark.parametrize("layout", ["ldlidar_stl_ros", "rplidar_ros"])
def test_reverse_beam_order_drivers(tmp_path, capsys, layout):
    path = recording_path(tmp_path, "mcap")
    flags = write_rig_recording(path, "mcap", "servo", layout=layout, speed=30.0)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert rms_of(cloud) < FLOOR_RMS
    forward = [f for f in flags if f not in ("--beam-order", "reverse")]
    status, out, err, cloud = convert(tmp_path, path, forward, capsys)
    assert status == 0, err
    assert rms_of(cloud) > 0.012        # forward assumed: every beam's time mirrored in its revolution


@pytest.mark.parametrize("storage", ["ros1", "sqlite3"])
def test_bad_scans_are_dropped_and_counted(tmp_path, capsys, storage):
    path = recording_path(tmp_path, storage)
    flags = write_rig_recording(path, storage, "tilt_scan" if storage == "ros1" else "servo", bad_scans=True)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    scans_line = next(line for line in out.splitlines() if line.startswith("  scans:"))
    assert "no beams: 1" in scans_line and "ranges and intensities of different lengths: 1" in scans_line
    assert "no valid range: 2" in scans_line            # all inf, all zero: no point, never one at the origin
    assert rms_of(cloud) < FLOOR_RMS


def test_the_issue_rplidar_recording(tmp_path, capsys):
    """As a real RPLIDAR rig recorded it: ROS 2 (sqlite3), an RPLIDAR layout stamped by the device's clock since
    boot, the angle as std_msgs/Int32 degrees (unstamped)."""
    path = recording_path(tmp_path, "sqlite3")
    flags = write_rig_recording(path, "sqlite3", "int32_deg", layout="rplidar_ros", device_clock=(176.0, -3e-5),
                                duration=12.0)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert "mapped onto the receive clock" in out
    assert rms_of(cloud) < WHOLE_DEGREE_RMS


def test_sparse_angles_and_max_angle_gap(tmp_path, capsys):
    """One angle per scan (10 Hz, riding in the scan messages): the summary gives the rate and the gaps; a
    --max-angle-gap below the spacing drops every beam between samples rather than guessing."""
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "tilt_scan")
    status, out, err, _ = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert "angle rate: 10.0 Hz (median spacing 100.0 ms); largest gaps 0.10" in out
    status, out, err, _ = convert(tmp_path, path, flags + ["--max-angle-gap", "0.05"], capsys)
    assert status == 2 and "no point could be made" in err and "no servo angle around it" in err


# --- helpful errors ---------------------------------------------------------------------------------------

def test_joint_state_without_a_joint_lists_its_joints(tmp_path, capsys):
    path = recording_path(tmp_path, "mcap")
    write_rig_recording(path, "mcap", "joint_state", duration=1.0)
    status, _, err, _ = convert(tmp_path, path, ["--angle-topic", "/joint_states"], capsys)
    assert status == 2
    assert "--angle-joint NAME (its joints: tilt_joint, wheel_left, wheel_right)" in err
    status, _, err, _ = convert(tmp_path, path, ["--angle-topic", "/joint_states", "--angle-joint", "pan"],
                                capsys)
    assert status == 2 and "no servo angle on /joint_states: none of its 51 messages has a usable joint pan" in err


def test_missing_topic_lists_the_topics_with_types(tmp_path, capsys):
    path = recording_path(tmp_path, "sqlite3")
    write_rig_recording(path, "sqlite3", "int32_deg", duration=1.0)
    status, _, err, _ = convert(tmp_path, path, ["--angle-topic", "/tilt"], capsys)
    assert status == 2
    assert "no topic /tilt in the bag (its topics: /scan (sensor_msgs/LaserScan), /servo/angle (std_msgs/Int32))" \
        in err


def test_unsupported_angle_type_lists_what_works(tmp_path, capsys):
    path = recording_path(tmp_path, "ros1")
    write_rig_recording(path, "ros1", "stepper_field", duration=1.0)
    status, _, err, _ = convert(tmp_path, path, ["--angle-topic", "/stepper"], capsys)
    assert status == 2
    assert "has type stepper_msgs/Step; expected one of: lidar_sweep/ServoAngle" in err
    assert "--angle-joint NAME" in err and "--angle-from-tf" in err
    assert "numeric fields of stepper_msgs/Step for --angle-field: count, stepAngle" in err
    status, _, err, _ = convert(tmp_path, path, ["--angle-topic", "/stepper", "--angle-field", "angle"], capsys)
    assert status == 2 and "has no field 'angle' (its fields: count, stepAngle)" in err
    status, _, err, _ = convert(tmp_path, path, ["--angle-topic", "/stepper", "--angle-field", "step[[0"],
                                capsys)
    assert status == 2 and "bad field path" in err


def test_scan_inside_another_message_names_its_field(tmp_path, capsys):
    path = recording_path(tmp_path, "mcap")
    write_rig_recording(path, "mcap", "tilt_scan", duration=1.0)
    status, _, err, _ = convert(tmp_path, path, ["--scan-topic", "/tilt_scan", "--angle-topic", "/tilt_scan",
                                                 "--angle-field", "stepAngle"], capsys)
    assert status == 2
    assert "has type tilt_msgs/TiltScan, not sensor_msgs/LaserScan; it carries a LaserScan: name it with " \
           "--scan-field laserScan" in err
    status, _, err, _ = convert(tmp_path, path, ["--scan-topic", "/tilt_scan", "--scan-field", "stepAngle",
                                                 "--angle-topic", "/tilt_scan", "--angle-field", "stepAngle"],
                                capsys)
    assert status == 2 and "field stepAngle of tilt_msgs/TiltScan is not a sensor_msgs/LaserScan" in err


def test_folder_that_is_not_a_rosbag2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    status, _, err, _ = convert(tmp_path, str(tmp_path / "empty"), [], capsys)
    assert status == 2 and "not a rosbag2 recording" in err
    assert sorted(os.listdir(str(tmp_path))) == ["empty", "truth.yaml"]


@pytest.mark.parametrize("angle", ["servo", "int32_deg"])
def test_rosbag2_fast_decoders_match_rosbags(tmp_path, angle):
    """The CDR LaserScan and angle decoders give what rosbags' own deserialization gives."""
    import numpy as np

    from lidar_sweep import bagread, msgpath
    path = recording_path(tmp_path, "mcap")
    write_rig_recording(path, "mcap", angle, duration=2.0, bad_scans=True)
    with bagread.SweepRecording(path) as recording:
        decoder = recording.decoder()
        ids = recording.scan_ids + recording.angle_ids
        for messages, _ in recording.reader.chunk_messages(ids):
            fast_angles, fast_scans = recording._decoded(messages)
            scans = messages[recording.scan_ids[0]]
            slow_scans = bagread.decode_scan_messages(
                scans, lambda raw: decoder.decode(raw, "sensor_msgs/LaserScan"), ())
            source = msgpath.angle_source(decoder.fields, recording.angle_type)
            slow_angles = recording._decode_generic_angles(
                messages[recording.angle_ids[0]], lambda raw: decoder.decode(raw, recording.angle_type), source)
    assert fast_scans.batch.size == slow_scans.batch.size > 15
    assert fast_scans.dropped == slow_scans.dropped == {"no beams": 1, "ranges and intensities of different lengths": 1}
    assert fast_scans.frames == slow_scans.frames == {"laser": fast_scans.batch.size}
    for field in fast_scans.batch._fields:
        np.testing.assert_array_equal(getattr(fast_scans.batch, field), getattr(slow_scans.batch, field))
    for field in ("times", "values", "receive", "stamped"):
        np.testing.assert_array_equal(getattr(fast_angles, field), getattr(slow_angles, field))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_damaged_rosbag2_is_reported(tmp_path, capsys, storage):
    path = recording_path(tmp_path, storage)
    write_rig_recording(path, storage, "servo", duration=2.0)
    data = [name for name in os.listdir(path) if name.endswith((".db3", ".mcap"))][0]
    full = os.path.join(path, data)
    with open(full, "r+b") as stream:
        size = os.path.getsize(full)
        stream.seek(size // 3)
        stream.write(b"\x5a" * (size // 3))
    status, _, err, _ = convert(tmp_path, path, [], capsys)
    assert status == 2 and "Traceback" not in err
    assert path in err and ("damaged" in err or "cannot read" in err), err
    os.remove(os.path.join(path, "metadata.yaml"))
    status, _, err, _ = convert(tmp_path, path, [], capsys)
    assert status == 2 and "not a rosbag2 recording" in err


def test_rosbag2_without_stored_definitions(tmp_path, capsys):
    """A sqlite3 recording of ROS 2 Humble or older stores no message definitions: the standard types are known
    anyway; a custom one gets an error that says why."""
    path = recording_path(tmp_path, "sqlite3")
    flags = write_rig_recording(path, "sqlite3", "int32_deg", rosbag2_version=8)
    strip_definitions(path)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert rms_of(cloud) < WHOLE_DEGREE_RMS
    custom = tmp_path / "custom"
    custom.mkdir()
    path = recording_path(custom, "sqlite3")
    flags = write_rig_recording(path, "sqlite3", "stepper_field", duration=1.0, rosbag2_version=8)
    strip_definitions(path)
    status, _, err, _ = convert(custom, path, flags, capsys)
    assert status == 2
    assert "no definition of stepper_msgs/Step (topic /stepper); rosbag2 recordings made before ROS 2 Iron" in err


def test_implausible_scans_in_rosbag2_are_dropped_by_reason(tmp_path, capsys):
    from lidar_sweep import bagread, plausibility
    path = recording_path(tmp_path, "mcap")
    write_rig_recording(path, "mcap", "servo", duration=1.0)
    with bagread.SweepRecording(path) as recording:
        messages = next(recording.reader.chunk_messages(recording.scan_ids))[0][recording.scan_ids[0]]
        decoder = recording.decoder()
        store_scan = decoder.decode(messages[0][1], "sensor_msgs/LaserScan")
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    store_scan.angle_increment = float("nan")
    bad = store.serialize_cdr(store_scan, "sensor_msgs/msg/LaserScan")
    chunk = bagread.decode_scans_cdr([(1.0, bad)] + messages[1:], None)
    assert chunk.batch.size == len(messages) - 1
    assert chunk.dropped == {plausibility.BAD_ANGLE_INCREMENT: 1}


def test_two_jobs_make_the_same_cloud_and_summary(tmp_path, capsys, monkeypatch):
    # --jobs 2 (the default for long recordings on two cores) reads and decodes a rosbag v2 file of several
    # chunks in a child process: the cloud and every line of the summary, the counts made while reading among
    # them, must be those of one process.
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "servo", duration=30.0, zero_time_increment=True)
    with BagReader(path) as reader:
        assert len(reader.chunks) >= 2
    children = []
    iterate = reader_process.iterate

    def counted(*args, **kwargs):
        children.append(args)
        return iterate(*args, **kwargs)
    monkeypatch.setattr(reader_process, "iterate", counted)
    results = {}
    for jobs in ("1", "2"):
        status, out, err, cloud = convert(tmp_path, path, flags + ["--jobs", jobs], capsys)
        assert status == 0, err
        assert len(children) == int(jobs) - 1
        results[jobs] = ([line for line in out.splitlines() if not line.startswith("  took")],
                         cloud.read_bytes())
        if jobs == "1":
            cloud.unlink()   # else the second run's summary says that it replaced the first one's file
    assert results["2"] == results["1"]
    assert "time_increment 0 in 299 scans: beams timed from scan_time" in out
    assert rms_of(cloud) < FLOOR_RMS


@pytest.mark.parametrize("cores, chunks, jobs, in_child", [
    (2, bag_to_cloud.CHILD_READER_CHUNKS, None, True), (2, bag_to_cloud.CHILD_READER_CHUNKS - 1, None, False),
    (1, 100, None, False), (1, 2, 2, True), (8, 100, 1, False)])
def test_without_jobs_a_long_recording_is_read_in_a_child(monkeypatch, cores, chunks, jobs, in_child):
    class Recording:
        size = chunks
    monkeypatch.setattr(os, "cpu_count", lambda: cores)
    assert bag_to_cloud.reader_in_child(jobs, Recording()) is in_child


def test_corrupt_chunk_read_in_the_child_process(tmp_path, capsys):
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "servo", duration=30.0)
    data = bytearray(open(path, "rb").read())
    with BagReader(path) as reader:
        position = sorted(reader.chunks)[1][0]
    data[position + 4000:position + 4400] = b"\xff" * 400        # record lengths that overrun the chunk
    with open(path, "wb") as stream:
        stream.write(bytes(data))
    status, out, err, cloud = convert(tmp_path, path, flags + ["--jobs", "2"], capsys)
    assert status == 2
    assert err.startswith("bag_to_cloud: error: %s: corrupt chunk at byte %d" % (path, position)), err
    assert not cloud.exists() and os.listdir(str(tmp_path)) == ["rec.bag", "truth.yaml"]


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("definition", ["Header header\nfloat64 angle\n",
                                        "Header header\nuint32 count\nfloat32 angle\n"])
def test_a_servo_angle_defined_otherwise_is_read_by_its_definition(tmp_path, capsys, monkeypatch, storage,
                                                                   definition):
    """A rosbag2 recording whose lidar_sweep/msg/ServoAngle is another version of the message (a float64 angle,
    another field before it) is read by the definition it carries, not by the straight CDR decoder's layout,
    which read other bytes as the angle (225 mm RMS, no warning)."""
    import rigbags
    monkeypatch.setattr(rigbags, "SERVO_ANGLE", ("lidar_sweep/msg/ServoAngle", definition))
    path = recording_path(tmp_path, storage)
    flags = write_rig_recording(path, storage, "servo")
    status, _, err, out = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert rms_of(out) < FLOOR_RMS


def _edit_metadata(path, edit):
    metadata = os.path.join(path, "metadata.yaml")
    with open(metadata) as stream:
        document = yaml.safe_load(stream)
    edit(document["rosbag2_bagfile_information"])
    with open(metadata, "w") as stream:
        yaml.safe_dump(document, stream)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_rosbag2_metadata_of_the_wrong_shape_is_named_in_one_line(tmp_path, capsys, storage):
    """metadata.yaml that is not YAML, a message count that is no number, file names given as one text: one
    line naming the problem (exit 2), where rosbags' reader raised a TypeError, printed YAML's error over several
    lines, or listed each letter of the file name as a missing file."""
    path = recording_path(tmp_path, storage)
    write_rig_recording(path, storage, "servo", duration=2.0)
    original = open(os.path.join(path, "metadata.yaml")).read()
    cases = [
        (lambda info: info["topics_with_message_count"][0].update(message_count="many"),
         "message_count must be a whole number, not 'many'"),
        (lambda info: info.update(relative_file_paths=info["relative_file_paths"][0]),
         "relative_file_paths must be a list of file names"),
        (None, "cannot read the rosbag2 recording's metadata.yaml"),
    ]
    for edit, expected in cases:
        if edit is None:
            with open(os.path.join(path, "metadata.yaml"), "w") as stream:
                stream.write("rosbag2_bagfile_information: {version: [1\n")
        else:
            _edit_metadata(path, edit)
        status, _, err, _ = convert(tmp_path, path, [], capsys)
        assert status == 2 and expected in err and len(err.strip().splitlines()) == 1, err
        with open(os.path.join(path, "metadata.yaml"), "w") as stream:
            stream.write(original)
    # The storage file alone (an interrupted `ros2 bag record`) is named as what it is, not as a bad ROS 1 bag.
    data = [name for name in os.listdir(path) if name.endswith((".db3", ".mcap"))][0]
    alone = tmp_path / "alone"
    alone.mkdir()
    os.rename(os.path.join(path, data), str(alone / data))
    status, _, err, _ = convert(tmp_path, str(alone / data), [], capsys)
    assert status == 2 and "a rosbag2 storage file (%s) without the metadata.yaml" % storage in err, err


def test_a_message_stored_as_text_in_a_rosbag2_database_is_counted_as_malformed(tmp_path, capsys):
    """A sqlite3 database whose message data is text (a damaged or hand-made file) crashed the CDR decoder with a
    TypeError; such a message is undecodable and counted with the others."""
    import sqlite3
    path = recording_path(tmp_path, "sqlite3")
    flags = write_rig_recording(path, "sqlite3", "servo")
    database = [name for name in os.listdir(path) if name.endswith(".db3")][0]
    with sqlite3.connect(os.path.join(path, database)) as connection:
        connection.execute("UPDATE messages SET data='hello' WHERE id % 7 = 0 AND topic_id = "
                           "(SELECT id FROM topics WHERE name = '/scan')")
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert "malformed message: 9" in out      # of the 79 scans
    error = surface_error(load_scene("room"), read_cloud(str(cloud)).points)
    assert error["count"] > 25000 and error["rms"] < FLOOR_RMS, error


def _restamp_scans(path, restamp):
    """Rewrite a ROS 1 recording with each /scan's header stamp replaced by restamp(index, stamp seconds)."""
    import rosbag
    import rospy
    moved = path + ".moved.bag"
    with rosbag.Bag(path) as source, rosbag.Bag(moved, "w") as out:
        index = 0
        for topic, msg, t in source.read_messages():
            if topic == "/scan":
                msg.header.stamp = rospy.Time.from_sec(restamp(index, msg.header.stamp.to_sec()))
                index += 1
            out.write(topic, msg, t)
    os.replace(moved, path)


def test_a_device_clock_that_jumps_is_refused_not_mapped_into_a_wrong_cloud(tmp_path, capsys):
    """Scans stamped by a boot clock that steps back 5 s halfway: one offset and drift cannot map it onto the
    receive clock (it did, as a drift of percents, and the cloud was 145 mm off the room). Exit 2 naming it."""
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "servo", device_clock=(100.0, 0.0))
    _restamp_scans(path, lambda index, stamp: stamp - 5.0 if index >= 40 else stamp)
    status, _, err, _ = convert(tmp_path, path, flags, capsys)
    assert status == 2 and "the header stamps of /scan cannot be mapped onto the receive clock" in err, err
    assert "its clock jumps, or two clocks stamp the topic" in err


def test_scans_stamped_zero_take_their_receive_times_in_every_format(tmp_path, capsys):
    """A scan whose stamp was never set (zero) takes its receive time in ROS 1 recordings as in rosbag2 ones (ROS 1
    put it in 1970: its beams found no angle), and a few of them do not make the summary claim that the receive
    times stand still."""
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "servo")
    _restamp_scans(path, lambda index, stamp: 0.0 if index % 5 == 0 else stamp)
    status, out, err, cloud = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert "do not advance" not in out and "one clock" in out
    assert "0 dropped" in out and rms_of(cloud) < FLOOR_RMS


def test_a_tf_angle_about_another_axis_than_the_servo_axis_is_refused(tmp_path, capsys):
    """The servo's TF turns about z; read about x (a servo_axis that is not the joint's), its turn about x never
    moves: the angle stood still and the cloud was 225 mm off the room, without a word. Now refused by name."""
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "tf")
    status, _, err, _ = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    status, _, err, _ = convert(tmp_path, path, flags, capsys, servo_axis=[1.0, 0.0, 0.0])
    assert status == 2 and "about other axes than the servo axis [1.0, 0.0, 0.0]" in err, err


def test_tf_angle_samples_left_out_are_counted_in_the_summary(tmp_path, capsys):
    """TF samples of the angle's chain that are not finite are left out and the summary says how many (the angle
    samples were fewer without a word)."""
    import math

    import rosbag
    path = recording_path(tmp_path, "ros1")
    flags = write_rig_recording(path, "ros1", "tf")
    moved, seen, spoilt = path + ".spoilt.bag", 0, 0
    with rosbag.Bag(path) as source, rosbag.Bag(moved, "w") as out:
        for topic, msg, t in source.read_messages():
            if topic == "/tf" and msg.transforms:
                seen += 1
                if seen % 10 == 3:
                    msg.transforms[0].transform.rotation.x = math.nan
                    spoilt += 1
            out.write(topic, msg, t)
    os.replace(moved, path)
    status, out, err, _ = convert(tmp_path, path, flags, capsys)
    assert status == 0, err
    assert "  %d TF samples of the angle's transforms left out (not finite, or no rotation)" % spoilt in out, out
