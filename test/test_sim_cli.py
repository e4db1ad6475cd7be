"""sweep_sim: the bag and truth it writes, read back with rosbag; bad arguments exit 2 with one clear line."""
import math
import os
import shutil
import subprocess

import numpy as np
import pytest
import yaml

from lidar_sweep import config as sweep_config
from lidar_sweep.tools.sweep_sim import main

rosbag = pytest.importorskip("rosbag")


def read_bag(path):
    messages = {}
    with rosbag.Bag(str(path)) as bag:
        types = {topic: info.msg_type for topic, info in bag.get_type_and_topic_info().topics.items()}
        for topic, msg, received in bag.read_messages():
            messages.setdefault(topic, []).append((msg, received.to_sec()))
    return types, messages


@pytest.fixture(scope="module")
def design_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("design")
    argv = ["--scene", "room", "--mount", "perpendicular", "--duration", "4", "--speed", "45",
            "-o", str(folder / "rec.bag")]
    assert main(argv) == 0
    return folder, argv


def test_design_bag_topics_types_and_counts(design_run):
    folder, _ = design_run
    types, messages = read_bag(folder / "rec.bag")
    assert types == {"/scan": "sensor_msgs/LaserScan", "/servo/angle": "lidar_sweep/ServoAngle"}
    assert 38 <= len(messages["/scan"]) <= 40
    assert len(messages["/servo/angle"]) == 201              # 50 Hz over 4 s, both ends included
    assert sorted(os.listdir(str(folder))) == ["rec.bag", "rec.truth.yaml"]   # no temporary files left


def test_scans_are_stamped_at_the_end_of_the_revolution(design_run):
    folder, _ = design_run
    _, messages = read_bag(folder / "rec.bag")
    scans = messages["/scan"]
    counts = set()
    for msg, received in scans:
        n = len(msg.ranges)
        counts.add(n)
        assert 447 <= n <= 461 and len(msg.intensities) == n
        assert msg.header.frame_id == "laser"
        assert (msg.angle_min, msg.range_min, msg.range_max) == (0.0, pytest.approx(0.02), 12.0)
        assert msg.angle_max == pytest.approx(2 * math.pi)
        assert msg.angle_increment == pytest.approx(2 * math.pi / (n - 1))
        assert msg.time_increment == pytest.approx(msg.scan_time / (n - 1))
        assert 0.0 < received - msg.header.stamp.to_sec() < 0.002        # received just after the stamp
        ranges, intensities = np.array(msg.ranges), np.array(msg.intensities)
        # As the manufacturer's driver does: a beam without a return has NaN range and NaN intensity.
        np.testing.assert_array_equal(np.isnan(ranges), np.isnan(intensities))
        assert np.nanmax(intensities) <= 255
    assert len(counts) > 3
    stamps = np.array([msg.header.stamp.to_sec() for msg, _ in scans])
    scan_times = np.array([msg.scan_time for msg, _ in scans])
    # End stamps: each scan's stamp minus its scan_time is the previous scan's stamp (back-to-back revolutions),
    # and the first scan's first beam is at the recording's epoch.
    np.testing.assert_allclose(stamps[1:] - scan_times[1:], stamps[:-1], atol=2e-6)
    assert stamps[0] - scan_times[0] == pytest.approx(1700000000.0, abs=2e-6)


def test_angle_messages_and_truth(design_run):
    folder, argv = design_run
    _, messages = read_bag(folder / "rec.bag")
    angles = messages["/servo/angle"]
    stamps = np.array([msg.header.stamp.to_sec() for msg, _ in angles])
    values = np.array([msg.angle for msg, _ in angles])
    received = np.array([t for _, t in angles])
    assert all(msg.header.frame_id == "servo" for msg, _ in angles)
    np.testing.assert_allclose(np.diff(stamps), 0.02, atol=1e-6)
    assert np.all((received - stamps > 0) & (received - stamps < 0.011))
    # Triangle from −90° at 45°/s: after 2 s the command is at the centre... and at 4 s at the upper limit.
    assert values[0] == pytest.approx(-math.pi / 2, abs=1e-6)
    assert values[100] == pytest.approx(0.0, abs=1e-6)
    assert values[200] == pytest.approx(math.pi / 2, abs=1e-6)

    truth = yaml.safe_load((folder / "rec.truth.yaml").read_text())
    assert truth["command"] == "sweep_sim " + " ".join(argv)
    assert truth["seed"] == 1 and truth["format"] == "design" and truth["lag"] == 0.05
    assert truth["mount"]["name"] == "perpendicular" and truth["mount"]["servo_axis"] == [0.0, 0.0, 1.0]
    assert truth["servo"]["speed"] == 45.0 and truth["servo"]["limits"] == [-90.0, 90.0]
    assert truth["ld19"]["range_noise"] == 0.01
    assert truth["scene"]["name"] == "room" and len(truth["scene"]["solids"]) > 5
    assert truth["counts"]["scans"] == len(messages["/scan"])
    # 45°/s over ±90°: one complete pass, the rise from t0 to t0 + 4 s.
    assert truth["sweep_passes"] == [{"start": pytest.approx(1700000000.0), "end": pytest.approx(1700000004.0)}]
    # The truth's config section is a valid reconstruction configuration with the true settings.
    config = sweep_config.validate(truth["config"])
    assert config["servo_lag"] == 0.05 and config["scan_stamp"] == "end"


def test_same_seed_gives_the_same_bag_content(tmp_path, design_run):
    folder, argv = design_run
    again = list(argv)
    again[again.index("-o") + 1] = str(tmp_path / "again.bag")
    assert main(again) == 0
    _, first = read_bag(folder / "rec.bag")
    _, second = read_bag(tmp_path / "again.bag")
    for topic in first:
        assert len(first[topic]) == len(second[topic])
        for (a, ta), (b, tb) in zip(first[topic], second[topic]):
            assert ta == tb
            if topic == "/scan":
                np.testing.assert_array_equal(a.ranges, b.ranges)
            else:
                assert a.angle == b.angle


def test_student_format_writes_unstamped_whole_degrees(tmp_path):
    out = tmp_path / "student.bag"
    assert main(["--format", "student", "--duration", "3", "--speed", "60", "-o", str(out)]) == 0
    types, messages = read_bag(out)
    assert types == {"/scan": "sensor_msgs/LaserScan", "/servo/angle": "std_msgs/UInt16"}
    angles = messages["/servo/angle"]
    assert len(angles) == 61                                 # the student's 20 Hz over 3 s
    values = np.array([msg.data for msg, _ in angles])
    received = np.array([t for _, t in angles])
    assert values.min() == 0 and values.max() == 180
    # −90° at 60°/s: 0 at the start, 90 (the centre) after 1.5 s, 180 after 3 s; received a few ms later.
    assert (values[0], values[30], values[60]) == (0, 90, 180)
    offsets = received - (1700000000.0 + np.arange(61) / 20.0)
    assert np.all((offsets > 0.002) & (offsets < 0.011))
    truth = yaml.safe_load(out.with_suffix(".truth.yaml").read_text())
    assert truth["format"] == "student" and truth["config"]["angle_units"] == "deg"
    assert truth["config"]["servo_zero"] == -90.0
    sweep_config.validate(truth["config"])


def test_config_file_describes_the_simulated_rig(tmp_path):
    rig = tmp_path / "rig.yaml"
    rig.write_text("mount: parallel\nservo_axis: [0, 1, 0]\nmount_xyz: [0.03, 0, 0.05]\nservo_lag: 0.08\n"
                   "servo_direction: -1\n")
    out = tmp_path / "nod.bag"
    assert main(["--config", str(rig), "--duration", "1", "--limits", "-45", "45", "-o", str(out)]) == 0
    truth = yaml.safe_load(out.with_suffix(".truth.yaml").read_text())
    assert truth["mount"]["name"] == "parallel" and truth["mount"]["servo_axis"] == [0.0, 1.0, 0.0]
    assert truth["mount"]["mount_xyz"] == [0.03, 0.0, 0.05] and truth["mount"]["servo_direction"] == -1
    assert truth["lag"] == 0.08                              # from the config, as --lag was not given
    assert main(["--config", str(rig), "--lag", "0.02", "--duration", "1", "-o", str(out)]) == 0
    assert yaml.safe_load(out.with_suffix(".truth.yaml").read_text())["lag"] == 0.02


def exit_status(argv):
    """main's status, whether it returns it or argparse exits with it."""
    try:
        return main(argv)
    except SystemExit as stop:
        return stop.code


@pytest.mark.parametrize("args, expected", [
    (["--duration", "-1"], "--duration"),
    (["--duration", "0.1"], "two LD19 revolutions"),
    (["--duration", "abc"], "invalid float value"),
    (["--scene", "nowhere"], "unknown scene 'nowhere'"),
    (["--mount", "sideways"], "invalid choice"),
    (["--limits", "10", "-10"], "--limits"),
    (["--speed", "0"], "--speed"),
    (["--format", "student", "--limits", "-120", "90"], "--format student"),
    (["--profile", "sine"], "invalid choice"),
    (["--range-noise", "-0.1"], "--range-noise"),
    (["--config", "/nonexistent/rig.yaml"], "cannot read config"),
    (["-o", "/nonexistent/folder/out.bag"], "does not exist"),
    (["-o", ""], "file name is empty"),
    (["--frame-id", "a b"], "--frame-id must be a frame name"),
    (["--motion", "circle", "--start", "100", "100", "0"], "leaves room 'walls' (or comes within 0.2 m of its "
                                                           "walls) at the start"),
    (["--motion", "stop-and-go", "--stop-and-go", "4000", "1"], "GO in [0.1, 3600] and STOP in [0, 3600]"),
    (["-o", "out.txt"], "must end in .bag"),
])
def test_bad_arguments_exit_2_with_one_clear_line(tmp_path, capsys, args, expected):
    assert exit_status(["-o", str(tmp_path / "out.bag"), "--duration", "1"] + args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sweep_sim: error: ") and expected in err, err
    assert not list(tmp_path.iterdir())                      # nothing written


def test_outputs_that_are_not_files_or_would_overwrite_an_input_are_refused(tmp_path, capsys):
    """The bag and its truth file are renamed into place: a pipe (or a device: /dev/null) of that name is
    refused, not replaced by a file; a truth file that is the --scene file, or a folder, is refused before
    anything is written (no bag left without its truth)."""
    import stat

    pipe = tmp_path / "pipe.bag"
    os.mkfifo(str(pipe))
    scene = tmp_path / "q.truth.yaml"
    shutil.copy(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "config", "scenes",
                             "room.yaml"), str(scene))
    room = scene.read_text()
    (tmp_path / "t.truth.yaml").mkdir()
    for argv, expected in (([str(pipe)], "is not a regular file"),
                           ([str(tmp_path / "q.bag"), "--scene", str(scene)], "truth would overwrite the input"),
                           ([str(tmp_path / "t.bag")], "is a folder")):
        assert exit_status(["--duration", "1", "-o"] + argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and expected in err, err
    assert stat.S_ISFIFO(os.stat(str(pipe)).st_mode) and scene.read_text() == room
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe.bag", "q.truth.yaml", "t.truth.yaml"]


def test_bad_config_key_is_refused(tmp_path, capsys):
    rig = tmp_path / "rig.yaml"
    rig.write_text("servo_axes: [0, 1, 0]\n")
    assert main(["--config", str(rig), "--duration", "1", "-o", str(tmp_path / "out.bag")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown configuration key: servo_axes" in err


def test_scene_files_with_a_number_for_a_key_or_not_utf8_are_refused_by_name(tmp_path, capsys):
    scene = tmp_path / "odd.yaml"
    for content, expected in ((b"name: a\n1: x\nsolids: []\n", "unknown top-level key 1"),
                              (b"solids:\n  - {type: box, min: [0, 0, 0], max: [1, 1, 1], 7: 1}\n", "unknown key 7"),
                              (b"\xff\xfe\x00garbage", "odd.yaml is not UTF-8 text"),
                              (b"solids: [{type: room, name: w, min: [1, 1, 1], max: [3, 3, 3]}]\n",
                               "the rig stands at the origin, outside its room 'w'")):
        scene.write_bytes(content)
        assert main(["--scene", str(scene), "--duration", "1", "-o", str(tmp_path / "out.bag")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and expected in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["odd.yaml"]


@pytest.mark.skipif(shutil.which("rosrun") is None, reason="rosrun not on PATH (source .ws/devel/setup.bash)")
def test_rosrun_entry_point(tmp_path):
    out = tmp_path / "r.bag"
    done = subprocess.run(["rosrun", "lidar_sweep", "sweep_sim", "--duration", "0.5", "-o", str(out)],
                          capture_output=True, text=True, check=False, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "scans on /scan" in done.stdout and out.is_file() and out.with_suffix(".truth.yaml").is_file()


@pytest.mark.skipif(shutil.which("rosrun") is None, reason="rosrun not on PATH (source .ws/devel/setup.bash)")
def test_bag_to_cloud_rebuilds_the_scene_from_a_simulated_recording(tmp_path):
    """End to end: with the truth's config, bag_to_cloud's points lie on the scene's surfaces (LD19 noise only)."""
    from sensor_msgs import point_cloud2

    from lidar_sweep.scene import load_scene, surface_error
    rec = tmp_path / "rec.bag"
    assert main(["--duration", "8", "--speed", "45", "-o", str(rec)]) == 0
    truth = yaml.safe_load(rec.with_suffix(".truth.yaml").read_text())
    config = tmp_path / "truth_config.yaml"
    config.write_text(yaml.safe_dump(truth["config"]))
    done = subprocess.run(["rosrun", "lidar_sweep", "bag_to_cloud", str(rec), "-o", str(tmp_path / "cloud.pcd"),
                           "--config", str(config), "--bag-out", str(tmp_path / "clouds.bag")],
                          capture_output=True, text=True, check=False, timeout=120)
    assert done.returncode == 0, done.stderr
    with rosbag.Bag(str(tmp_path / "clouds.bag")) as bag:
        points = np.array([p for _, msg, _ in bag.read_messages(topics=["/sweep/cloud"])
                           for p in point_cloud2.read_points(msg, field_names=("x", "y", "z"))])
    assert len(points) > 20000
    error = surface_error(load_scene(truth["scene"]["name"]), points)
    assert error["rms"] < 0.012 and error["p95"] < 0.025, error
