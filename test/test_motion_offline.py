"""bag_to_cloud --fixed-frame on recordings of a rig that turns and drives while it sweeps, with an analytic
truth, and every bad TF input.

The robot stands at x = 0 in odom, drives along y (parallel to the wall x = WALL_X, so the wall stays at the
same distance) and yaws back and forth by ψ(t). For the perpendicular mount a yaw about the servo axis adds
to the servo angle, so the wall's ranges are WALL_X / (cos a · cos(φ + ψ)). In odom every point must lie on
x = WALL_X; in sweep_base (no compensation) the wall smears by the yaw.
"""
import math
import subprocess

import numpy as np
import pytest
import rosbag
import rospy
import yaml
from geometry_msgs.msg import TransformStamped
from tf2_msgs.msg import TFMessage

from lidar_sweep.cloud import Cloud
from lidar_sweep.cloud_io import read_cloud
from lidar_sweep.rosmsg import msg_to_cloud
from lidar_sweep.scene import Scene, surface_error

import bagtools
from bagtools import T0, WALL_X

DRIVE_SPEED = 0.25          # m/s along y
YAW_AMPLITUDE, YAW_RATE = 0.35, 1.0   # ψ = A sin(ω τ): up to 0.35 rad/s (20 °/s)
SWEEP_BASE_Z = 0.3          # base_link -> sweep_base (static)


def yaw(t):
    return YAW_AMPLITUDE * np.sin(YAW_RATE * (np.asarray(t) - T0))


def transform(parent, child, stamp, xyz, yaw_angle):
    msg = TransformStamped()
    msg.header.stamp = rospy.Time.from_sec(stamp)
    msg.header.frame_id, msg.child_frame_id = parent, child
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = xyz
    msg.transform.rotation.z, msg.transform.rotation.w = math.sin(yaw_angle / 2), math.cos(yaw_angle / 2)
    return msg


def tf_writer(duration, rate=50.0, links=("odom", "base_link", "sweep_base"), until=None, reset_at=None,
              late=0.002):
    """An ``extra`` for write_wall_bag: /tf parent -> base_link moving, /tf_static base_link -> sweep_base."""
    world, base, rig = links

    def extra(bag):
        bag.write("/tf_static", TFMessage([transform(base, rig, T0, (0.0, 0.0, SWEEP_BASE_Z), 0.0)]),
                  rospy.Time.from_sec(T0))
        for k in range(int(duration * rate) + 1):
            t = T0 + k / rate
            if until is not None and t - T0 > until:
                break
            y = DRIVE_SPEED * (t - T0)
            if reset_at is not None and t - T0 >= reset_at:
                y -= 5.0        # odometry reset: the pose jumps by 5 m
            bag.write("/tf", TFMessage([transform(world, base, t, (0.0, y, 0.0), float(yaw(t)))]),
                      rospy.Time.from_sec(t + late))
    return extra


def write_turning_wall_bag(path, duration=12.0, **tf_options):
    """The wall seen by the rig while it yaws by ψ(t) and drives along the wall, each beam at its own time."""
    def ranges_at(bearings, phi, times):
        return bagtools.wall_ranges(bearings, phi + yaw(times))
    return bagtools.write_wall_bag(str(path), duration=duration, scan_stamp="end",
                                   extra=tf_writer(duration, **tf_options), ranges_of=ranges_at)


def bag_clouds(path):
    with rosbag.Bag(str(path)) as bag:
        return [msg_to_cloud(msg) for _, msg, _ in bag.read_messages(topics=["/sweep/cloud"])]


def run(*args):
    result = subprocess.run(["rosrun", "lidar_sweep", "bag_to_cloud"] + [str(a) for a in args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True, timeout=180,
                            stdin=subprocess.DEVNULL)
    return result.returncode, result.stdout, result.stderr


@pytest.fixture(scope="module")
def turning_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("motion") / "turning.bag"
    write_turning_wall_bag(path)
    return path


def test_fixed_frame_puts_every_point_on_the_wall(turning_bag, tmp_path):
    status, stdout, stderr = run(turning_bag, "-o", tmp_path / "odom.ply", "--scan-stamp", "end",
                                 "--fixed-frame", "odom")
    assert status == 0, stderr
    cloud = read_cloud(str(tmp_path / "odom.ply"))
    assert cloud.size > 15000 and cloud.frame_id in ("odom", "sweep_base")
    error = cloud.points[:, 0] - WALL_X
    assert np.sqrt(np.mean(error ** 2)) < 0.5e-3 and np.abs(error).max() < 3e-3
    # The wall points carry the robot's drive along y and its height above odom.
    assert abs(np.median(cloud.points[:, 2]) - SWEEP_BASE_Z) < 0.3
    assert "motion: points moved into odom by the pose of sweep_base" in stdout
    assert "odom -> base_link (moving" in stdout and "base_link -> sweep_base (static)" in stdout
    # Without compensation the same recording smears by the yaw: centimetres, not millimetres.
    status, _, stderr = run(turning_bag, "-o", tmp_path / "rig.ply", "--scan-stamp", "end")
    assert status == 0, stderr
    smeared = read_cloud(str(tmp_path / "rig.ply")).points[:, 0] - WALL_X
    assert np.sqrt(np.mean(smeared ** 2)) > 0.05


def test_each_point_moves_by_the_pose_at_its_own_beam_time(turning_bag, tmp_path):
    """The drive along y: a point's odom y minus its sweep_base y (rotated back) is v·(t − T0) at its own
    time; one pose per scan would be up to 25 mm off."""
    status, _, stderr = run(turning_bag, "-o", tmp_path / "odom.pcd", "--scan-stamp", "end",
                            "--fixed-frame", "odom", "--target-frame", "odom", "--bag-out", tmp_path / "odom.bag")
    assert status == 0, stderr
    cloud = Cloud.concatenate(bag_clouds(tmp_path / "odom.bag"))
    assert cloud.frame_id == "odom"
    with_motion = cloud.points[:, 1]
    status, _, stderr = run(turning_bag, "-o", tmp_path / "rig.pcd", "--scan-stamp", "end",
                            "--bag-out", tmp_path / "rig.bag")
    assert status == 0, stderr
    rig = Cloud.concatenate(bag_clouds(tmp_path / "rig.bag"))
    assert rig.size == cloud.size and rig.frame_id == "sweep_base"
    # The same beams in the same order: rotate each rig point by its own yaw and add its own drive.
    psi = yaw(rig.times)
    expected_y = np.sin(psi) * rig.points[:, 0] + np.cos(psi) * rig.points[:, 1] + DRIVE_SPEED * (rig.times - T0)
    np.testing.assert_allclose(rig.times, cloud.times, atol=1e-5)
    assert np.abs(with_motion - expected_y).max() < 1e-3
    # One pose per scan (the time of its last beam) would leave the drive of up to a revolution's 0.1 s.
    per_scan_error = DRIVE_SPEED * 0.1
    assert np.abs(with_motion - expected_y).max() < per_scan_error / 10


def test_target_frame_is_the_rig_as_it_was_at_each_clouds_stamp(turning_bag, tmp_path):
    status, stdout, stderr = run(turning_bag, "-o", tmp_path / "pass.ply", "--scan-stamp", "end",
                                 "--fixed-frame", "odom", "--target-frame", "sweep_base", "--bag-out",
                                 tmp_path / "passes.bag")
    assert status == 0, stderr
    assert "clouds in sweep_base at their stamps" in stdout
    clouds = bag_clouds(tmp_path / "passes.bag")
    assert len(clouds) >= 3
    for cloud in clouds:
        assert cloud.frame_id == "sweep_base"
        # Back to odom by the rig's pose at the cloud's stamp (the drive along y leaves x alone): the wall.
        psi = float(yaw(cloud.stamp))
        x = np.cos(psi) * cloud.points[:, 0] - np.sin(psi) * cloud.points[:, 1]
        assert np.sqrt(np.mean((x - WALL_X) ** 2)) < 0.5e-3, cloud.stamp


def test_no_tf_misspelt_frame_and_broken_chain_are_named(tmp_path):
    plain = tmp_path / "plain.bag"
    bagtools.write_wall_bag(str(plain), duration=3.0)
    status, _, stderr = run(plain, "-o", tmp_path / "x.ply", "--fixed-frame", "odom")
    assert status == 2 and "has no TF" in stderr and len(stderr.strip().splitlines()) == 1, stderr

    with_tf = tmp_path / "tf.bag"
    bagtools.write_wall_bag(str(with_tf), duration=3.0, extra=tf_writer(3.0))
    status, _, stderr = run(with_tf, "-o", tmp_path / "x.ply", "--fixed-frame", "odm")
    assert status == 2 and "odm" in stderr and "frames: base_link, odom, sweep_base" in stderr, stderr
    assert not (tmp_path / "x.ply").exists()

    status, _, stderr = run(with_tf, "-o", tmp_path / "x.ply", "--fixed-frame", "odom", "--target-frame", "map")
    assert status == 2 and "map" in stderr and "not in the recording's TF" in stderr, stderr


def test_chain_broken_in_the_middle(tmp_path):
    path = tmp_path / "middle.bag"

    def extra(bag):
        tf_writer(3.0, links=("odom", "base_link", "base_lnk"))(bag)    # the static link names a wrong parent
        bag.write("/tf_static", TFMessage([transform("base_lnk_typo", "sweep_base", T0, (0, 0, 0), 0.0)]),
                  rospy.Time.from_sec(T0))
    bagtools.write_wall_bag(str(path), duration=3.0, extra=extra)
    status, _, stderr = run(path, "-o", tmp_path / "x.ply", "--fixed-frame", "odom")
    assert status == 2 and "not connected" in stderr and "base_lnk_typo -> sweep_base" in stderr, stderr


def test_tf_that_stops_or_jumps_drops_those_beams_counted(tmp_path):
    path = tmp_path / "partial.bag"
    bagtools.write_wall_bag(str(path), duration=8.0, extra=tf_writer(8.0, until=4.0))
    status, stdout, stderr = run(path, "-o", tmp_path / "x.ply", "--scan-stamp", "end", "--fixed-frame", "odom")
    assert status == 0, stderr
    beams_line = next(line for line in stdout.splitlines() if line.strip().startswith("beams:"))
    dropped = int(beams_line.split("no transform: ")[1].split(",")[0])
    used = int(beams_line.split(", ")[1].split(" made points")[0])
    assert abs(dropped - used) < 0.15 * used, beams_line     # TF for the first half only: half the beams
    assert "no transform to the fixed frame at its time" in stdout

    jumping = tmp_path / "jump.bag"
    bagtools.write_wall_bag(str(jumping), duration=6.0, extra=tf_writer(6.0, rate=10.0, reset_at=3.0))
    status, stdout, stderr = run(jumping, "-o", tmp_path / "j.ply", "--scan-stamp", "end", "--fixed-frame", "odom")
    assert status == 0, stderr
    beams_line = next(line for line in stdout.splitlines() if line.strip().startswith("beams:"))
    dropped = int(beams_line.split("no transform: ")[1].split(",")[0])
    assert 0 < dropped < 1000, beams_line         # only the beams inside the one 100 ms step of the jump
    cloud = read_cloud(str(tmp_path / "j.ply"))
    assert np.isfinite(cloud.points).all()


def test_target_frame_needs_a_fixed_frame(tmp_path):
    plain = tmp_path / "plain.bag"
    bagtools.write_wall_bag(str(plain), duration=2.0)
    status, _, stderr = run(plain, "-o", tmp_path / "x.ply", "--target-frame", "odom")
    assert status == 2 and "needs fixed_frame" in stderr


def simulate(tmp_path, name, *args):
    path = tmp_path / (name + ".bag")
    result = subprocess.run(["rosrun", "lidar_sweep", "sweep_sim", "-o", str(path)] + list(args),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True, timeout=180)
    assert result.returncode == 0, result.stderr
    with open(str(path)[:-4] + ".truth.yaml") as stream:
        return path, yaml.safe_load(stream)


def scene_error_mm(truth, cloud_path):
    result = surface_error(Scene.from_dict(truth["scene"]), read_cloud(str(cloud_path)).points)
    return 1000 * result["rms"], 1000 * result["p95"]


def test_simulated_robot_driving_a_circle_is_placed_at_the_noise_floor(tmp_path):
    """The simulator's rig on a base driving a circle at 0.25 m/s and 25 °/s; with exact odometry odom is
    the world, so the cloud is compared with the scene itself. The bench measures 7.6–8.3 mm RMS (the sensor's
    floor is 8.0); without compensation it is hundreds of millimetres."""
    bag, truth = simulate(tmp_path, "circle", "--motion", "circle", "--duration", "12")
    config = tmp_path / "rig.yaml"
    config.write_text(yaml.safe_dump({k: v for k, v in truth["config"].items()}))
    status, stdout, stderr = run(bag, "-o", tmp_path / "odom.ply", "--config", config, "--fixed-frame", "odom")
    assert status == 0, stderr
    rms, p95 = scene_error_mm(truth, tmp_path / "odom.ply")
    assert rms < 9.5 and p95 < 20.0, (rms, p95)
    status, _, stderr = run(bag, "-o", tmp_path / "rig.ply", "--config", config)
    assert status == 0, stderr
    rms_rig, _ = scene_error_mm(truth, tmp_path / "rig.ply")
    assert rms_rig > 100.0, rms_rig


def test_a_standing_robot_gives_the_same_cloud_with_or_without_the_fixed_frame(tmp_path):
    """--odom-tf writes odom -> base_link and base_link -> sweep_base for a rig that does not move: the fixed
    frame must then change nothing but the frame name (sweep_base sits at the odom origin)."""
    bag, truth = simulate(tmp_path, "standing", "--duration", "6", "--odom-tf")
    plain_cloud, fixed_cloud = tmp_path / "plain.pcd", tmp_path / "fixed.pcd"
    assert run(bag, "-o", plain_cloud)[0] == 0
    status, _, stderr = run(bag, "-o", fixed_cloud, "--fixed-frame", "odom")
    assert status == 0, stderr
    plain, fixed = read_cloud(str(plain_cloud)), read_cloud(str(fixed_cloud))
    assert plain.size == fixed.size > 10000
    np.testing.assert_allclose(fixed.points, plain.points, atol=1e-6)
    np.testing.assert_array_equal(fixed.times, plain.times)
