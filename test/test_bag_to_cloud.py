"""bag_to_cloud as a user runs it: the real command on bags written here, good and bad."""
import os
import subprocess
import sys

import numpy as np
import pytest
import rosbag

from lidar_sweep.cloud_io import read_cloud
from lidar_sweep.rosmsg import msg_to_cloud

from bagtools import BOX, write_wall_bag

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(*args, timeout=120):
    """Run the installed executable as rosrun would; returns (exit status, stdout, stderr)."""
    result = subprocess.run(["rosrun", "lidar_sweep", "bag_to_cloud"] + [str(a) for a in args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True,
                            timeout=timeout, stdin=subprocess.DEVNULL)
    return result.returncode, result.stdout, result.stderr


@pytest.fixture(scope="module")
def wall_bag(tmp_path_factory):
    """16 s of the off-centre box room (walls at different distances on every side), perpendicular mount."""
    path = tmp_path_factory.mktemp("b2c") / "box.bag"
    write_wall_bag.scans = write_wall_bag(str(path), duration=16.0, lag=0.03, scene="box")
    return path


def wall_rms(points):
    """RMS distance of the points from the box's walls (all three coordinates count)."""
    return float(np.sqrt(np.mean(BOX.distance(points) ** 2)))


def assert_fills_the_box(points, tolerance=0.01):
    """The cloud reaches each of the six walls where it is, not where a mirror image would put it."""
    np.testing.assert_allclose(points.min(axis=0), BOX.low, atol=tolerance)
    np.testing.assert_allclose(points.max(axis=0), BOX.high, atol=tolerance)
    assert min(BOX.faces(points, tolerance)) > 0.003 * len(points)     # the far side -y is seen least


def beams_in(path):
    with rosbag.Bag(str(path)) as bag:
        return sum(int(np.sum(np.isfinite(m.ranges))) for _, m, _ in bag.read_messages(topics=["/scan"]))


def test_merged_ply_with_summary(wall_bag, tmp_path):
    out = tmp_path / "wall.ply"
    status, stdout, stderr = run(wall_bag, "-o", out, "--scan-stamp", "end", "--servo-lag", "0.03")
    assert status == 0, stderr
    cloud = read_cloud(str(out))
    # The box is closed and every scan has angles around it: every beam makes its point.
    assert cloud.size == beams_in(wall_bag)
    assert wall_rms(cloud.points) < 1e-3             # float32 angles and ranges: well under a millimetre
    assert_fills_the_box(cloud.points)
    assert "scans: %d read, %d used, 0 dropped" % (write_wall_bag.scans, write_wall_bag.scans) in stdout
    assert "passes" in stdout and "time span" in stdout and "points: %d" % cloud.size in stdout


def test_scans_in_two_frames_are_warned_of(wall_bag, tmp_path):
    """Scans that name two frame_ids (two lasers on one topic, or one renamed while recording) are all projected
    with the one mount, as the live node does: the summary says so with the counts, where it said nothing."""
    mixed = tmp_path / "mixed.bag"
    renamed = scans = 0
    with rosbag.Bag(str(wall_bag)) as source, rosbag.Bag(str(mixed), "w") as out:
        for topic, msg, t in source.read_messages():
            if topic == "/scan":
                scans += 1
                if scans % 10 == 3:
                    msg.header.frame_id = "laser_2"
                    renamed += 1
            out.write(topic, msg, t)
    status, stdout, stderr = run(mixed, "-o", tmp_path / "mixed.ply", "--scan-stamp", "end", "--servo-lag", "0.03")
    assert status == 0, stderr
    assert renamed and ("the scans on /scan name 2 frames (laser: %d, laser_2: %d): one laser is expected"
                        % (write_wall_bag.scans - renamed, renamed)) in stdout
    status, stdout, _ = run(wall_bag, "-o", tmp_path / "one.ply", "--scan-stamp", "end", "--servo-lag", "0.03")
    assert status == 0 and "warning" not in stdout


def test_stamp_convention_matters(wall_bag, tmp_path):
    out = tmp_path / "wrong.pcd"
    status, _, stderr = run(wall_bag, "-o", out, "--scan-stamp", "start", "--servo-lag", "0.03")
    assert status == 0, stderr
    assert wall_rms(read_cloud(str(out)).points) > 5e-3      # a whole revolution off: visibly wrong


@pytest.mark.parametrize("wrong", [
    "servo_direction: -1",          # the sweep mirrored: y changes sign
    "mount_rpy: [180, 0, 0]",       # the bearing sign flipped: z changes sign
    "servo_zero: 2",                # 2 degrees about the axis
])
def test_the_recording_shows_a_sign_or_zero_error(wall_bag, tmp_path, wrong):
    # The box is not centred on the sweep, so mirror images do not land on walls: the check is sign-sensitive.
    config = tmp_path / "wrong.yaml"
    config.write_text("mount: perpendicular\nservo_lag: 0.03\nscan_stamp: end\n%s\n" % wrong)
    out = tmp_path / "wrong.ply"
    status, _, stderr = run(wall_bag, "-o", out, "--config", config)
    assert status == 0, stderr
    assert wall_rms(read_cloud(str(out)).points) > 0.01      # ten times the right cloud's bound


def test_per_sweep_bag_out_and_preview(wall_bag, tmp_path):
    out = tmp_path / "sweep.ply"
    bag_out = tmp_path / "clouds.bag"
    preview = tmp_path / "preview.png"
    status, stdout, stderr = run(wall_bag, "-o", out, "--scan-stamp", "end", "--servo-lag", "0.03",
                                 "--per-sweep", "--bag-out", bag_out, "--preview", preview)
    assert status == 0, stderr
    files = sorted(f for f in os.listdir(str(tmp_path)) if f.startswith("sweep_"))
    # ±60° at 30°/s over 16 s: reversals at 2, 6, 10, 14 s, so five passes.
    assert files == ["sweep_%03d.ply" % i for i in range(5)]
    with rosbag.Bag(str(bag_out)) as bag:
        clouds = [m for m in bag.read_messages(topics=["/sweep/cloud"])]
    assert len(clouds) == 5
    for i, record in enumerate(clouds):
        from_bag = msg_to_cloud(record.message)
        from_file = read_cloud(str(tmp_path / files[i]), stamp=record.message.header.stamp.to_sec())
        assert from_bag.frame_id == "sweep_base"
        np.testing.assert_allclose(from_bag.points, from_file.points, atol=1e-5)
        assert wall_rms(from_bag.points) < 1e-3
    assert preview.stat().st_size > 10000
    assert not [f for f in os.listdir(str(tmp_path)) if ".part" in f]


def test_config_file_and_flags(wall_bag, tmp_path):
    config = tmp_path / "rig.yaml"
    config.write_text("mount: perpendicular\nservo_lag: 0.03\nscan_stamp: end\nrange_max: 2.3\n")
    out = tmp_path / "c.ply"
    status, _, stderr = run(wall_bag, "-o", out, "--config", config)
    assert status == 0, stderr
    cloud = read_cloud(str(out))
    distances = np.linalg.norm(cloud.points, axis=1)
    assert distances.max() <= 2.3 + 1e-5 and distances.max() > 2.25     # the cut is at range_max, not below
    assert wall_rms(cloud.points) < 1e-3


@pytest.mark.parametrize("angle_type", ["uint16", "float32"])
def test_student_project_format(tmp_path, angle_type):
    bag = tmp_path / "student.bag"
    write_wall_bag(str(bag), duration=12.0, angle_type=angle_type, scene="box")
    out = tmp_path / "student.ply"
    extra = ["--servo-zero", "-90"] if angle_type == "uint16" else []
    status, stdout, stderr = run(bag, "-o", out, "--angle-units", "deg", "--scan-stamp", "end", *extra)
    assert status == 0, stderr
    assert "std_msgs/" in stdout and "in deg" in stdout
    cloud = read_cloud(str(out))
    # Whole-degree angles (rounding: sigma 1/sqrt(12) deg, 2.4 mm RMS in this box) and float32 degrees
    # stamped at receive time (0.6 mm): bounds at about 1.5 times what a correct reader gets.
    assert wall_rms(cloud.points) < (0.004 if angle_type == "uint16" else 0.001)
    assert_fills_the_box(cloud.points, tolerance=0.02)


RIGS = {
    "parallel": {"mount": "parallel"},
    "nodding": {"mount": "parallel", "servo_axis": [0, 1, 0], "mount_xyz": [0.06, 0.0, 0.03],
                "mount_rpy": [1.5, -2.0, 3.0]},
    "perpendicular_offset": {"mount": "perpendicular", "servo_direction": -1, "servo_zero": 12.0,
                             "mount_xyz": [0.04, -0.02, 0.01], "mount_rpy": [2.0, 3.0, -4.0]},
}


@pytest.mark.parametrize("name", sorted(RIGS))
def test_other_rigs_against_the_box(tmp_path, name):
    # The recording is cast by the independent formula (truth_rays) for this rig; bag_to_cloud, told the
    # rig by --config, must put every beam back on the box's walls, in all three coordinates.
    import yaml
    bag = tmp_path / "rig.bag"
    write_wall_bag(str(bag), duration=8.0, lag=0.02, scene="box", rig=RIGS[name])
    config = tmp_path / "rig.yaml"
    config.write_text(yaml.safe_dump(dict(RIGS[name], servo_lag=0.02, scan_stamp="end")))
    out = tmp_path / "rig.ply"
    status, stdout, stderr = run(bag, "-o", out, "--config", config)
    assert status == 0, stderr
    cloud = read_cloud(str(out))
    assert cloud.size == beams_in(bag)
    assert wall_rms(cloud.points) < 1e-3
    np.testing.assert_allclose(cloud.points.min(axis=0), BOX.low, atol=0.01)
    np.testing.assert_allclose(cloud.points.max(axis=0), BOX.high, atol=0.01)
    assert "mount: %s" % RIGS[name]["mount"] in stdout


def test_nodding_rig_in_the_simulated_room(tmp_path):
    # The common nodding rig (parallel preset tilted about +y) through the whole offline path: sweep_sim (whose
    # rays test_truth_rays checks beam for beam against the independent formula) and bag_to_cloud with the
    # truth's settings; the cloud against the room's exact surfaces at the published parallel-mount figure
    # (7.8 / 16.0 mm) times 1.5.
    import yaml

    from lidar_sweep.scene import load_scene, surface_error
    rig = tmp_path / "nod.yaml"
    rig.write_text("mount: parallel\nservo_axis: [0, 1, 0]\nmount_xyz: [0.03, 0.0, 0.02]\n")
    bag = tmp_path / "nod.bag"
    result = subprocess.run(["rosrun", "lidar_sweep", "sweep_sim", "--scene", "room", "--config", str(rig),
                             "--duration", "10", "--limits", "-45", "45", "--lag", "0.05", "-o", str(bag)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True, timeout=120)
    assert result.returncode == 0, result.stderr
    truth = yaml.safe_load(bag.with_suffix(".truth.yaml").read_text())
    assert truth["config"]["servo_axis"] == [0, 1, 0]
    config = tmp_path / "truth.yaml"
    config.write_text(yaml.safe_dump(truth["config"]))
    out = tmp_path / "nod.ply"
    status, _, stderr = run(bag, "-o", out, "--config", config)
    assert status == 0, stderr
    points = read_cloud(str(out)).points
    error = surface_error(load_scene("room"), points)
    assert error["rms"] < 1.5 * 0.0078 and error["p95"] < 1.5 * 0.016, error
    # Nodding +-45 deg about y: the floor ahead and the ceiling are both seen, the side walls level only.
    assert points[:, 2].min() < -0.3 and points[:, 2].max() > 1.0


@pytest.mark.parametrize("angle_type, units", [("float64", "deg"), ("float64", "rad"), ("float32", "rad")])
def test_float_angles_in_degrees_and_radians(tmp_path, angle_type, units):
    bag = tmp_path / "float.bag"
    write_wall_bag(str(bag), duration=8.0, angle_type=angle_type, angle_units=units, scene="box")
    out = tmp_path / "float.ply"
    status, stdout, stderr = run(bag, "-o", out, "--angle-units", units, "--scan-stamp", "end")
    assert status == 0, stderr
    assert "std_msgs/%s" % angle_type.capitalize() in stdout and "in %s" % units in stdout
    cloud = read_cloud(str(out))
    # Unstamped angles take the receive time (2 ms late here): 0.6 mm RMS; the bound is 1.5 times that.
    assert wall_rms(cloud.points) < 1e-3
    assert_fills_the_box(cloud.points, tolerance=0.02)
    if angle_type != "float64" or units != "rad":
        return
    # The other unit is visibly wrong, so the units were really applied.
    other = "deg"
    status, _, stderr = run(bag, "-o", tmp_path / "other.ply", "--angle-units", other, "--scan-stamp", "end")
    assert status == 0, stderr
    assert wall_rms(read_cloud(str(tmp_path / "other.ply")).points) > 0.05


def test_voxels_merge_across_passes(wall_bag, tmp_path):
    size = 0.047        # no wall of the noise-free box on a voxel boundary (where float32 rounding decides)
    full_path, voxel_path = tmp_path / "full.ply", tmp_path / "voxels.ply"
    status, _, stderr = run(wall_bag, "-o", full_path, "--scan-stamp", "end", "--servo-lag", "0.03")
    assert status == 0, stderr
    status, stdout, stderr = run(wall_bag, "-o", voxel_path, "--scan-stamp", "end", "--servo-lag", "0.03",
                                 "--voxel", str(size))
    assert status == 0, stderr
    full, voxels = read_cloud(str(full_path)), read_cloud(str(voxel_path))
    assert "points: %d after %.3f m voxels" % (voxels.size, size) in stdout
    # One point per occupied voxel of the whole recording: the passes (which see the same walls) are merged,
    # not concatenated, so no two points share a voxel and the count is that of the full cloud's voxels.
    occupied = np.unique(np.floor(full.points / size).astype(np.int64), axis=0)
    cells = np.unique(np.floor(voxels.points / size).astype(np.int64), axis=0)
    assert len(cells) == voxels.size
    assert abs(voxels.size - len(occupied)) <= 0.005 * len(occupied)
    assert voxels.size < 0.2 * full.size
    # Centroids of points on a wall lie on that wall (voxels straddling an edge of the box excepted).
    assert np.median(BOX.distance(voxels.points)) < 1e-3
    assert np.percentile(BOX.distance(voxels.points), 90) < 0.5 * size
    # Each voxel's point is the centroid of the full cloud's points in it (the grid is fed every raw point).
    keys_full = [tuple(k) for k in np.floor(full.points / size).astype(np.int64)]
    sample = {tuple(k): i for i, k in enumerate(np.floor(voxels.points / size).astype(np.int64)[::97])}
    sums = {k: [np.zeros(3), 0] for k in sample}
    for point, key in zip(full.points, keys_full):
        if key in sums:
            sums[key][0] += point
            sums[key][1] += 1
    errors = np.array([np.linalg.norm(voxels.points[i * 97] - sums[key][0] / sums[key][1])
                       for key, i in sample.items()])
    assert errors.max() < 1e-5, np.sort(errors)[-10:]


def passes_written(bag, tmp_path, hysteresis):
    config = tmp_path / ("h%g.yaml" % hysteresis)
    config.write_text("mount: perpendicular\nscan_stamp: end\nreversal_hysteresis: %g\n" % hysteresis)
    out = tmp_path / ("h%g" % hysteresis) / "pass.ply"
    out.parent.mkdir()
    status, stdout, stderr = run(bag, "-o", out, "--config", config, "--per-sweep")
    assert status == 0, stderr
    return len(os.listdir(str(out.parent))), stdout


def test_reversal_hysteresis(tmp_path):
    # The sweep jerks back by up to 3.6 deg three times a second on its way (a wiggle of 4 deg at 3 Hz).
    bag = tmp_path / "wiggle.bag"
    write_wall_bag(str(bag), duration=16.0, scene="box", wiggle=(4.0, 3.0))
    # With the default 2 deg every jerk counts as a reversal; with 6 deg only the real ones at +-60 deg do.
    jerky, _ = passes_written(bag, tmp_path, 2.0)
    real, stdout = passes_written(bag, tmp_path, 6.0)
    assert real == 5, stdout
    assert jerky > 30


def test_summary_counts_beams_without_a_point_by_reason(wall_bag, tmp_path):
    config = tmp_path / "cut.yaml"
    config.write_text("mount: perpendicular\nscan_stamp: end\nservo_lag: 0.03\nrange_max: 2.3\n"
                      "keep_bearings: [[-80, 80]]\n")
    status, stdout, stderr = run(wall_bag, "-o", tmp_path / "cut.ply", "--config", config)
    assert status == 0, stderr
    total = too_far = outside = 0
    with rosbag.Bag(str(wall_bag)) as bag:
        for _, scan, _ in bag.read_messages(topics=["/scan"]):
            ranges = np.asarray(scan.ranges, dtype=np.float64)
            bearings = np.degrees(scan.angle_min + np.arange(ranges.size) * scan.angle_increment)
            valid = ranges <= 2.3
            inside = (bearings <= 80) | (bearings >= 280)
            total += ranges.size
            too_far += int(np.sum(~valid))
            outside += int(np.sum(valid & ~inside))
    used = total - too_far - outside
    assert "beams: %d, %d made points; without a point: invalid range: %d, outside bearing windows: %d" % (
        total, used, too_far, outside) in stdout, stdout
    assert read_cloud(str(tmp_path / "cut.ply")).size == used


def test_preview_is_drawn_from_above_without_the_ceiling(wall_bag, tmp_path):
    import open3d as o3d
    preview = tmp_path / "box.png"
    status, _, stderr = run(wall_bag, "-o", tmp_path / "box.ply", "--scan-stamp", "end", "--servo-lag", "0.03",
                            "--preview", preview)
    assert status == 0, stderr
    image = np.asarray(o3d.io.read_image(str(preview))).astype(np.float64)[:, :, :3] / 255.0
    assert image.shape == (960, 1280, 3)
    drawn = np.any(image < 0.97, axis=2)
    # The height ramp runs from blue (lowest) to red (highest points left). With the ceiling (z = 1.7) in the
    # picture, seen from above it would cover the room in red (14 % of the drawn pixels when the cut is off);
    # without it the floor shows blue (18 %) and red only at the tops of the walls (2 %).
    blue = np.linalg.norm(image - [0.15, 0.25, 0.85], axis=2) < 0.12
    red = np.linalg.norm(image - [0.9, 0.15, 0.1], axis=2) < 0.12
    assert drawn.mean() > 0.05
    assert blue.sum() > 0.14 * drawn.sum()
    assert red.sum() < 0.05 * drawn.sum()
    # Looking down at the room: the floor fills the lower part of the picture, the walls' tops the upper.
    rows = np.broadcast_to(np.arange(image.shape[0])[:, None], drawn.shape)
    assert rows[blue].mean() > rows[red].mean() + 100


def peak_rss_mib(*args):
    """Peak resident memory (MiB) of bag_to_cloud with ``args``, measured in a fresh parent process."""
    code = ("import resource, subprocess, sys\n"
            "status = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL).returncode\n"
            "print(status, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n")
    result = subprocess.run([sys.executable, "-c", code, "rosrun", "lidar_sweep", "bag_to_cloud"]
                            + [str(a) for a in args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            universal_newlines=True, timeout=300)
    status, kib = result.stdout.split()
    assert status == "0", result.stderr
    return int(kib) / 1024.0


def test_memory_follows_the_output_not_the_recording(tmp_path):
    # 20 s and 200 s of the box (82 k and 910 k points). Kept whole, the long one's points would cost at least
    # 31 MiB more (36 bytes a point as a Cloud; the old merge measured +70 MiB); the merged file is written as
    # the passes come, and with voxels both outputs have the same size: the peak memory must not follow.
    short, long = tmp_path / "short.bag", tmp_path / "long.bag"
    write_wall_bag(str(short), duration=20.0, scene="box")
    write_wall_bag(str(long), duration=200.0, scene="box")
    out = tmp_path / "out.ply"
    voxel_short = peak_rss_mib(short, "-o", out, "--scan-stamp", "end", "--voxel", "0.1")
    voxel_long = peak_rss_mib(long, "-o", out, "--scan-stamp", "end", "--voxel", "0.1")
    all_short = peak_rss_mib(short, "-o", out, "--scan-stamp", "end")
    all_long = peak_rss_mib(long, "-o", out, "--scan-stamp", "end")
    assert all_long < all_short + 20, (all_short, all_long)          # the merged file is streamed
    assert voxel_long < voxel_short + 15, (voxel_short, voxel_long)  # and voxels do not keep the points


def test_angles_that_stop_mid_recording_are_counted(tmp_path):
    bag = tmp_path / "stops.bag"
    write_wall_bag(str(bag), duration=12.0, angles_until=6.0)
    out = tmp_path / "stops.ply"
    status, stdout, stderr = run(bag, "-o", out, "--scan-stamp", "end")
    assert status == 0, stderr
    assert "no servo angle around it: " in stdout
    line = [text for text in stdout.splitlines() if "scans:" in text][0]
    dropped = int(line.split("no servo angle around it: ")[1].split(")")[0].split(",")[0])
    assert 50 <= dropped <= 62


def expect_error(args, message, tmp_path):
    status, stdout, stderr = run(*args)
    assert status == 2, (stdout, stderr)
    assert "Traceback" not in stderr
    assert message in stderr, stderr
    assert len(stderr.strip().splitlines()) == 1, stderr
    assert not [f for f in os.listdir(str(tmp_path)) if f.endswith((".ply", ".pcd", ".png", ".part"))]


def test_missing_file(tmp_path):
    expect_error([tmp_path / "absent.bag", "-o", tmp_path / "x.ply"], "no such file", tmp_path)


def test_not_a_bag(tmp_path):
    path = tmp_path / "text.bag"
    path.write_text("not a bag at all")
    expect_error([path, "-o", tmp_path / "x.ply"], "not a rosbag file", tmp_path)


def test_truncated_bag(wall_bag, tmp_path):
    data = wall_bag.read_bytes()
    path = tmp_path / "cut.bag"
    path.write_bytes(data[: len(data) // 2])
    expect_error([path, "-o", tmp_path / "x.ply"], "truncated", tmp_path)


def test_bag_without_the_topics(wall_bag, tmp_path):
    expect_error([wall_bag, "-o", tmp_path / "x.ply", "--angle-topic", "/servo/nothing"],
                 "no topic /servo/nothing in the bag", tmp_path)
    expect_error([wall_bag, "-o", tmp_path / "x.ply", "--scan-topic", "/lidar"], "no topic /lidar", tmp_path)


def test_angle_topic_of_unexpected_type(tmp_path):
    from std_msgs.msg import String

    def extra(bag):
        bag.write("/servo/name", String("hello"))
    path = tmp_path / "typed.bag"
    write_wall_bag(str(path), duration=3.0, extra=extra)
    expect_error([path, "-o", tmp_path / "x.ply", "--angle-topic", "/servo/name"],
                 "has type std_msgs/String; expected one of", tmp_path)
    expect_error([path, "-o", tmp_path / "x.ply", "--scan-topic", "/servo/angle"],
                 "not sensor_msgs/LaserScan", tmp_path)


def test_bad_scans_are_dropped_and_counted(tmp_path):
    import rospy
    from sensor_msgs.msg import LaserScan

    def extra(bag):
        t = rospy.Time.from_sec(1700000005.0)
        bag.write("/scan", LaserScan(), t)
        bad = LaserScan(ranges=[1.0, 2.0, 3.0], intensities=[1.0], angle_increment=0.1, time_increment=1e-4)
        bad.header.stamp = t
        bag.write("/scan", bad, t)
    path = tmp_path / "badscans.bag"
    count = write_wall_bag(str(path), duration=8.0, extra=extra)
    status, stdout, stderr = run(path, "-o", tmp_path / "x.ply", "--scan-stamp", "end")
    assert status == 0, stderr
    assert "scans: %d read, %d used, 2 dropped" % (count + 2, count) in stdout
    assert "no beams: 1" in stdout and "ranges and intensities of different lengths: 1" in stdout


def test_no_usable_point_is_an_error(tmp_path):
    path = tmp_path / "late.bag"
    write_wall_bag(str(path), duration=6.0, angles_until=0.01)
    expect_error([path, "-o", tmp_path / "x.ply"], "no point could be made", tmp_path)


@pytest.mark.parametrize("args, message", [
    (["--mount", "sideways"], "invalid choice"),
    (["--servo-lag", "abc"], "invalid float value"),
    (["--config", "/nonexistent.yaml"], "cannot read config"),
    (["--preview", ""], "file name is empty"),
    (["--bag-out", ""], "file name is empty"),
])
def test_bad_arguments(wall_bag, tmp_path, args, message):
    status, _, stderr = run(wall_bag, "-o", tmp_path / "x.ply", *args)
    assert status == 2 and message in stderr and "Traceback" not in stderr


def test_bad_config_values(wall_bag, tmp_path):
    config = tmp_path / "bad.yaml"
    config.write_text("mount: perpendicular\nservo_lagg: 0.03\n")
    expect_error([wall_bag, "-o", tmp_path / "x.ply", "--config", config], "unknown configuration key", tmp_path)
    config.write_text("range_min: 5\nrange_max: 1\n")
    expect_error([wall_bag, "-o", tmp_path / "x.ply", "--config", config], "range_max", tmp_path)
    config.write_text("1: 2\nfoo: 3\n")          # a key YAML reads as a number
    expect_error([wall_bag, "-o", tmp_path / "x.ply", "--config", config], "unknown configuration keys: 1, foo",
                 tmp_path)
    config.write_text("servo_lag: 3e-2\n")        # YAML 1.1 reads this as text
    expect_error([wall_bag, "-o", tmp_path / "x.ply", "--config", config],
                 "servo_lag must be a finite number, not '3e-2' (YAML reads that as text: write 0.03)", tmp_path)
    config.write_bytes(b"\xff\xfe\x00garbage")
    expect_error([wall_bag, "-o", tmp_path / "x.ply", "--config", config], "bad.yaml is not UTF-8 text", tmp_path)


def test_voxels_too_small_for_the_cloud_are_refused_by_name(wall_bag, tmp_path, monkeypatch, capsys):
    """A voxel size whose keys cannot hold a pass (2 × range_max) is refused with the configuration; a merged
    cloud that grows wider than the keys reach (a long drive in the fixed frame; here the reach is lowered to
    100 voxels, 1 m, so that the box room is that cloud) ends the run with exit 2 and one line, no file."""
    from lidar_sweep import config, filters  # config holds the keys' true reach from here on
    from lidar_sweep.tools import bag_to_cloud

    assert config.VOXEL_KEY_SPAN == 1 << 21
    expect_error([wall_bag, "-o", tmp_path / "x.ply", "--voxel", "0.000001"],
                 "voxel_size 1e-06 m is too small for range_max 12 m", tmp_path)
    monkeypatch.setattr(filters, "VOXEL_KEY_SPAN", 100)
    status = bag_to_cloud.main([str(wall_bag), "-o", str(tmp_path / "x.ply"), "--voxel", "0.01", "--quiet"])
    stderr = capsys.readouterr().err
    assert status == 2 and len(stderr.strip().splitlines()) == 1, stderr
    assert "--voxel 0.01: the cloud spans more than 100 voxels of 0.01 m (1 m) along" in stderr, stderr
    assert not [f for f in os.listdir(str(tmp_path)) if f.endswith((".ply", ".pcd", ".png", ".part"))]
    config = tmp_path / "voxels.yaml"           # the size from the configuration file, not from --voxel
    config.write_text("voxel_size: 0.01\n")
    status = bag_to_cloud.main([str(wall_bag), "-o", str(tmp_path / "x.ply"), "--config", str(config), "--quiet"])
    stderr = capsys.readouterr().err
    assert status == 2 and "error: voxel_size 0.01: the cloud spans more than 100 voxels" in stderr, stderr
    assert not [f for f in os.listdir(str(tmp_path)) if f.endswith((".ply", ".pcd", ".png", ".part"))]


def test_an_output_name_that_is_a_pipe_or_a_device_is_not_replaced(wall_bag, tmp_path):
    """Outputs are renamed into place, which would put a file where a pipe or /dev/null was: refused."""
    import stat
    folder = tmp_path / "special"
    folder.mkdir()
    pipes = [folder / "pipe.ply", folder / "pipe.png"]
    for pipe in pipes:
        os.mkfifo(str(pipe))
    for args in (["-o", pipes[0]], ["-o", tmp_path / "x.ply", "--preview", pipes[1]]):
        expect_error([wall_bag] + args, "is not a regular file (a device, a pipe or a socket)", tmp_path)
    assert all(stat.S_ISFIFO(os.stat(str(pipe)).st_mode) for pipe in pipes)
    assert sorted(os.listdir(str(folder))) == ["pipe.ply", "pipe.png"]


def test_a_clock_that_stands_still_is_named_not_used(wall_bag, tmp_path):
    """Scans whose header stamps are all one (a clock stuck at some time) cannot be timed: refused by name (a stamp
    of zero, never set, takes its message's receive time instead). Messages whose receive times are all one (a
    bag written by a script) keep their header stamps, not mapped onto that clock (which put every scan at one
    time): the same cloud as the recording as it came."""
    import rospy
    still_stamps, still_receive = tmp_path / "stamps.bag", tmp_path / "receive.bag"
    with rosbag.Bag(str(wall_bag)) as bag, rosbag.Bag(str(still_stamps), "w") as stamps, \
            rosbag.Bag(str(still_receive), "w") as receive:
        first = None
        for topic, msg, t in bag.read_messages():
            first = first or t
            receive.write(topic, msg, first)
            if topic == "/scan":
                msg.header.stamp = rospy.Time(1234, 5)
            stamps.write(topic, msg, t)
    expect_error([still_stamps, "-o", tmp_path / "x.ply"], "the header stamps of /scan do not advance", tmp_path)
    expect_error([still_receive, "-o", tmp_path / "x.ply", "--stamps", "receive"],
                 "--stamps receive: the receive times do not advance", tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    status, stdout, stderr = run(still_receive, "-o", out / "still.ply")
    assert status == 0 and "header stamps as recorded: the receive times do not advance" in stdout, stderr
    status, _, stderr = run(wall_bag, "-o", out / "as_it_came.ply")
    assert status == 0, stderr
    np.testing.assert_array_equal(read_cloud(str(out / "still.ply")).points,
                                  read_cloud(str(out / "as_it_came.ply")).points)


def test_bad_output_suffix(wall_bag, tmp_path):
    expect_error([wall_bag, "-o", tmp_path / "x.xyz"], "must end in .ply or .pcd", tmp_path)


def test_real_recording_has_no_angles(real_bag, tmp_path):
    # The real LD19 recording is 2D only: the tool must say so clearly, naming the topics it has.
    expect_error([real_bag, "-o", tmp_path / "x.ply"], "no topic /servo/angle in the bag", tmp_path)


def test_real_recording_scans_with_synthetic_angles(real_bag, tmp_path):
    # Add a servo sweep to the real scans (same time span): every real scan is then used, its NaN and
    # zero ranges make no point, and its changing beam counts are read per scan.
    import math

    import rospy

    from lidar_sweep.msg import ServoAngle
    path = tmp_path / "real_swept.bag"
    with rosbag.Bag(str(real_bag)) as source, rosbag.Bag(str(path), "w") as bag:
        start, end = source.get_start_time(), source.get_end_time()
        scans = nan_or_zero = total = 0
        for topic, msg, t in source.read_messages(topics=["/scan"]):
            bag.write(topic, msg, t)
            ranges = np.asarray(msg.ranges)
            scans += 1
            total += ranges.size
            nan_or_zero += int(np.sum(~np.isfinite(ranges) | (ranges == 0) | (ranges > msg.range_max)
                                      | (ranges < msg.range_min)))
        for k in range(int((end - start + 1) * 50)):
            stamp = start - 0.5 + k / 50.0
            angle = ServoAngle(angle=math.radians(80) * math.sin(2 * math.pi * stamp / 12.0))
            angle.header.stamp = rospy.Time.from_sec(stamp)
            bag.write("/servo/angle", angle, angle.header.stamp)
    out = tmp_path / "real.ply"
    status, stdout, stderr = run(path, "-o", out, "--scan-stamp", "end")
    assert status == 0, stderr
    assert "scans: %d read, %d used, 0 dropped" % (scans, scans) in stdout
    cloud = read_cloud(str(out))
    assert cloud.size == total - nan_or_zero
    assert np.linalg.norm(cloud.points, axis=1).min() >= 0.02 - 1e-6


def test_help():
    status, stdout, _ = run("--help")
    assert status == 0
    for option in ("--mount", "--config", "--scan-topic", "--angle-topic", "--angle-units", "--servo-lag",
                   "--scan-stamp", "--per-sweep", "--bag-out", "--preview"):
        assert option in stdout


def test_python_module_entry_point_matches(wall_bag, tmp_path):
    # The script run by the interpreter directly writes the same cloud as rosrun does, and prints nothing.
    out = tmp_path / "m.ply"
    result = subprocess.run([sys.executable, os.path.join(REPO, "scripts", "bag_to_cloud"), str(wall_bag), "-o",
                             str(out), "--quiet", "--scan-stamp", "end", "--servo-lag", "0.03"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True, timeout=120)
    assert result.returncode == 0 and result.stdout == "", result.stderr
    reference = tmp_path / "r.ply"
    status, _, stderr = run(wall_bag, "-o", reference, "--scan-stamp", "end", "--servo-lag", "0.03")
    assert status == 0, stderr
    mine, theirs = read_cloud(str(out)), read_cloud(str(reference))
    assert mine.size == theirs.size == beams_in(wall_bag)
    np.testing.assert_array_equal(mine.points, theirs.points)
    np.testing.assert_array_equal(mine.intensity, theirs.intensity)
    assert wall_rms(mine.points) < 1e-3


def test_progress_bar_on_request(wall_bag, tmp_path):
    status, stdout, stderr = run(wall_bag, "-o", tmp_path / "p.ply", "--scan-stamp", "end", "--progress", "always")
    assert status == 0, stderr
    assert "reading [" in stderr and "%" in stderr
    status, _, stderr = run(wall_bag, "-o", tmp_path / "q.ply", "--scan-stamp", "end")
    assert status == 0 and "reading [" not in stderr        # not a terminal: no bar by default
