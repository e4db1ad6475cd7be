"""The live node's pose hook (lidar_sweep.nodes.tf_poses) on a real tf2_ros.Buffer filled by set_transform, as a
TransformListener fills it: a few lookups per batch interpolated per beam match per-beam tf2 lookups within
0.5 mm at 0.5 m/s and 0.5 rad/s; never extrapolated; no pose across an odometry reset or a hole in TF; a
misspelt frame gives no pose and names itself."""
import math

import numpy as np
import pytest
import rospy
import tf2_ros
from tf2_msgs.msg import TFMessage

from lidar_sweep.nodes.tf_poses import TfPoses, TfStampLog
from lidar_sweep.poses import Poses, quaternion_multiply, rotate

from test_poses import DURATION, RATE, STATIC, T0, odometry, tf2_pose, transform_msg


def filled_buffer(times, xyz, q, parent="odom", child="base_footprint"):
    buffer = tf2_ros.Buffer(rospy.Duration(3600), debug=False)     # debug=False: no tf2_frames service, no master
    for t, p, r in zip(times, xyz, q):
        buffer.set_transform(transform_msg(parent, child, t, p, r), "test")
    for (link_parent, link_child), (p, r) in STATIC.items():
        buffer.set_transform_static(transform_msg(link_parent, link_child, 0.0, p, r), "test")
    return buffer


@pytest.fixture(scope="module")
def moving():
    times = T0 + np.arange(int(DURATION * RATE) + 1) / RATE
    xyz, q = odometry(times)
    return filled_buffer(times, xyz, q)


def test_sampled_poses_match_per_beam_tf2_lookups_within_half_a_millimetre(moving):
    hook = TfPoses(moving, "odom")
    # Two 10 Hz scans' beams, 1.5 s apart (a batch as the node projects it), and a point 5 m away.
    beam_times = np.concatenate([T0 + 2.0 + np.linspace(0.0, 0.1, 455), T0 + 3.5 + np.linspace(0.0, 0.1, 455)])
    poses = hook.poses("sweep_base", beam_times)
    assert poses.ok.all()
    # Few lookups: both ends and every 50 ms of each scan (and none in the 1.4 s between them).
    assert hook.lookups <= 2 * 4 + 1, hook.lookups
    point = np.array([3.0, 4.0, 0.0])
    worst = 0.0
    for i, t in enumerate(beam_times):
        translation, rotation = tf2_pose(moving, "odom", "sweep_base", t)
        exact = rotate(rotation, point) + translation
        got = rotate(poses.rotations[i], point) + poses.translations[i]
        worst = max(worst, float(np.linalg.norm(got - exact)))
    assert 0.0 < worst < 0.0005, worst


def test_never_extrapolates_and_covers_up_to_the_newest_sample(moving):
    hook = TfPoses(moving, "odom")
    end = T0 + DURATION
    assert hook.covered_until("sweep_base") == pytest.approx(end, abs=1e-6)
    times = np.array([T0 - 0.001, T0 + 0.5, end - 0.03, end - 1e-4, end + 0.001, end + 0.05])
    poses = hook.poses("sweep_base", times)
    assert poses.ok.tolist() == [False, True, True, True, False, False]
    assert np.all(poses.translations[~poses.ok] == 0.0)
    assert "extrapolation" in hook.last_error
    # A chain of static links covers all time.
    assert TfPoses(moving, "base_footprint").covered_until("sweep_base") == math.inf


def test_misspelt_frame_gives_no_pose_and_names_it(moving):
    hook = TfPoses(moving, "odm")
    assert hook.covered_until("sweep_base") == -math.inf
    assert "odm" in hook.last_error
    poses = hook.poses("sweep_base", T0 + np.linspace(1.0, 1.1, 50))
    assert not poses.ok.any()


def test_no_pose_across_an_odometry_reset():
    """Odometry reset by 0.3 m and 0.4 rad between two samples: tf2 interpolates across it; the hook does not
    (a coarse lookup straddling it is refined until the jump shows)."""
    times = T0 + np.arange(200) / 50.0
    xyz, q = odometry(times)
    reset = 100
    xyz[reset:] -= (0.3, 0.0, 0.0)
    yaw = 0.4
    qz = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
    q[reset:] = quaternion_multiply(qz, q[reset:])
    hook = TfPoses(filled_buffer(times, xyz, q), "odom")
    beam_times = np.linspace(times[reset] - 0.3, times[reset] + 0.3, 601)
    poses = hook.poses("sweep_base", beam_times)
    start, end = times[reset - 1], times[reset]
    # Beams inside the reset get no pose; right beside it (within one refined lookup, 5 ms) they may.
    assert not poses.ok[(beam_times > start + 0.005) & (beam_times < end - 0.005)].any()
    assert poses.ok[(beam_times < start - 0.005) | (beam_times > end + 0.005)].all()
    # Every pose given is the odometry's own, before or after the reset, to a few centimetres at most.
    truth = np.where((beam_times < (start + end) / 2)[:, None], odometry(beam_times)[0],
                     odometry(beam_times)[0] - (0.3, 0.0, 0.0))
    base = moving_base_link(poses, beam_times)
    assert np.abs(base[poses.ok] - truth[poses.ok]).max() < 0.05


def moving_base_link(poses, times):
    """Positions of base_footprint in odom from poses of sweep_base (the static links taken off again)."""
    (p1, r1), (p2, r2) = STATIC[("base_footprint", "base_link")], STATIC[("base_link", "sweep_base")]
    one = np.ones(1, dtype=bool)
    footprint_from_sweep = Poses(np.array([r1]), np.array([p1]), one).compose(
        Poses(np.array([r2]), np.array([p2]), one))
    sweep_from_footprint = footprint_from_sweep.inverse()
    return rotate(poses.rotations, np.tile(sweep_from_footprint.translations, (times.size, 1))) + poses.translations


def test_no_pose_in_a_hole_of_the_tf_samples():
    """TF stopped for 3 s while the robot moved: tf2 would interpolate across the hole, the hook does not."""
    times = T0 + np.arange(300) / 50.0
    keep = (times < T0 + 2.0) | (times > T0 + 5.0)
    times = times[keep]
    xyz, q = odometry(times)
    buffer = filled_buffer(times, xyz, q)
    log = TfStampLog()
    for t, p, r in zip(times, xyz, q):
        log.on_tf(TFMessage([transform_msg("odom", "base_footprint", t, p, r)]))
    beam_times = T0 + np.linspace(1.5, 5.5, 400)
    with_log = TfPoses(buffer, "odom", stamp_log=log).poses("sweep_base", beam_times)
    hole = (beam_times > T0 + 2.0 - 0.02) & (beam_times < T0 + 5.0 + 0.02)
    assert not with_log.ok[(beam_times > T0 + 2.0) & (beam_times < T0 + 5.0)].any()
    assert with_log.ok[~hole].all()
    # Without the log, tf2's interpolation across the hole would be used.
    assert TfPoses(buffer, "odom").poses("sweep_base", beam_times).ok.all()
