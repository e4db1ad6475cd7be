"""The live node's pose hook (lidar_sweep.nodes.tf_poses.LivePoses) fed serialised TFMessages as its /tf and
/tf_static subscribers receive them, against tf2 itself (tf2_ros.Buffer filled with the same transforms): per
beam within 0.5 mm at 0.5 m/s and 0.5 rad/s; never extrapolated; no pose across an odometry reset or a hole in
TF, where tf2 would interpolate; a misspelt frame gives no pose and names itself; old TF is let go."""
import io
import math

import numpy as np
import pytest
import rospy
import tf2_ros
from tf2_msgs.msg import TFMessage

from lidar_sweep.nodes.tf_poses import LivePoses
from lidar_sweep.poses import TransformStore, quaternion_multiply, rotate

from test_poses import DURATION, RATE, STATIC, T0, odometry, tf2_pose, transform_msg


def serialised(*transforms):
    buffer = io.BytesIO()
    TFMessage(list(transforms)).serialize(buffer)
    return buffer.getvalue()


def fed(times, xyz, q, fixed="odom", keep=3600.0):
    """(the hook, a tf2 buffer) given the same odometry odom -> base_footprint and the static links."""
    hook = LivePoses(TransformStore(keep=keep), fixed)
    buffer = tf2_ros.Buffer(rospy.Duration(3600), debug=False)     # debug=False: no tf2_frames service, no master
    for (parent, child), (p, r) in STATIC.items():
        static = transform_msg(parent, child, 0.0, p, r)
        hook.add_message(serialised(static), static=True)
        buffer.set_transform_static(static, "test")
    for t, p, r in zip(times, xyz, q):
        odom = transform_msg("odom", "base_footprint", t, p, r)
        hook.add_message(serialised(odom), static=False)
        buffer.set_transform(odom, "test")
    return hook, buffer


@pytest.fixture(scope="module")
def moving():
    times = T0 + np.arange(int(DURATION * RATE) + 1) / RATE
    xyz, q = odometry(times)
    return fed(times, xyz, q)


def test_poses_match_per_beam_tf2_lookups_within_half_a_millimetre(moving):
    hook, buffer = moving
    # Two 10 Hz scans' beams, 1.5 s apart (a batch as the node projects it), and a point 5 m away.
    beam_times = np.concatenate([T0 + 2.0 + np.linspace(0.0, 0.1, 455), T0 + 3.5 + np.linspace(0.0, 0.1, 455)])
    poses = hook.poses("sweep_base", beam_times)
    assert poses.ok.all() and hook.lookups == 1
    point = np.array([3.0, 4.0, 0.0])
    worst = 0.0
    for i, t in enumerate(beam_times):
        translation, rotation = tf2_pose(buffer, "odom", "sweep_base", t)
        exact = rotate(rotation, point) + translation
        got = rotate(poses.rotations[i], point) + poses.translations[i]
        worst = max(worst, float(np.linalg.norm(got - exact)))
    assert worst < 0.0005, worst


def test_never_extrapolates_and_covers_up_to_the_newest_sample(moving):
    hook, _ = moving
    end = T0 + DURATION
    assert hook.covered_until("sweep_base") == pytest.approx(end, abs=1e-6)
    times = np.array([T0 - 0.001, T0 + 0.5, end - 0.03, end - 1e-4, end + 0.001, end + 0.05])
    poses = hook.poses("sweep_base", times)
    assert poses.ok.tolist() == [False, True, True, True, False, False]
    assert np.all(poses.translations[~poses.ok] == 0.0)
    # The last TF error is what this lookup lacked, in a live node's words, and gone once a lookup has all.
    assert hook.last_error.startswith("no pose of sweep_base in odom at 3 of 6 beams' times: the TF received")
    assert hook.poses("sweep_base", times[1:4]).ok.all() and hook.last_error is None
    empty = LivePoses(TransformStore(keep=1.0), "odom")
    assert not empty.poses("sweep_base", times).ok.any()
    assert empty.last_error == "no transform from odom to sweep_base: no TF received (/tf, /tf_static)"
    # A chain of static links covers all time.
    assert LivePoses(hook.store, "base_footprint").covered_until("sweep_base") == math.inf


def test_misspelt_frame_gives_no_pose_and_names_it(moving):
    hook = LivePoses(moving[0].store, "odm")
    assert hook.covered_until("sweep_base") == -math.inf
    assert "odm" in hook.last_error and "odom" in hook.last_error     # the frames there are
    poses = hook.poses("sweep_base", T0 + np.linspace(1.0, 1.1, 50))
    assert not poses.ok.any()


def test_no_pose_across_an_odometry_reset():
    """Odometry reset by 0.3 m and 0.4 rad between two samples: tf2 interpolates across it; the hook does not."""
    times = T0 + np.arange(200) / 50.0
    xyz, q = odometry(times)
    reset = 100
    xyz[reset:] -= (0.3, 0.0, 0.0)
    yaw = 0.4
    qz = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
    q[reset:] = quaternion_multiply(qz, q[reset:])
    hook, buffer = fed(times, xyz, q)
    beam_times = np.linspace(times[reset] - 0.3, times[reset] + 0.3, 601)
    poses = hook.poses("sweep_base", beam_times)
    start, end = times[reset - 1], times[reset]
    assert not poses.ok[(beam_times > start) & (beam_times < end)].any()
    assert poses.ok[(beam_times <= start) | (beam_times >= end)].all()
    # Every pose given is tf2's own, before or after the reset.
    for i in np.flatnonzero(poses.ok)[::25]:
        translation, _ = tf2_pose(buffer, "odom", "sweep_base", beam_times[i])
        assert np.abs(poses.translations[i] - translation).max() < 1e-4
    # tf2 itself gives a pose inside the reset (its interpolation across it): what the hook refuses.
    tf2_pose(buffer, "odom", "sweep_base", (start + end) / 2)


def test_no_pose_in_a_hole_of_the_tf_samples():
    """TF stopped for 3 s while the robot moved: tf2 would interpolate across the hole, the hook does not."""
    times = T0 + np.arange(300) / 50.0
    times = times[(times < T0 + 2.0) | (times > T0 + 5.0)]
    xyz, q = odometry(times)
    hook, buffer = fed(times, xyz, q)
    beam_times = T0 + np.linspace(1.5, 5.5, 400)
    poses = hook.poses("sweep_base", beam_times)
    hole = (beam_times > T0 + 2.0 - 0.02) & (beam_times < T0 + 5.0 + 0.02)
    assert not poses.ok[(beam_times > T0 + 2.0) & (beam_times < T0 + 5.0)].any()
    assert poses.ok[~hole].all()
    tf2_pose(buffer, "odom", "sweep_base", T0 + 3.5)      # tf2 interpolates across it


def test_old_tf_is_let_go_and_a_bad_message_is_counted():
    times = T0 + np.arange(500) / 50.0
    xyz, q = odometry(times)
    hook, _ = fed(times, xyz, q, keep=2.0)
    poses = hook.poses("sweep_base", np.array([times[-1] - 1.0, times[0] + 1.0]))
    assert poses.ok.tolist() == [True, False]      # 10 s of TF received, the last 2 s kept
    track = hook.store.track("odom", "sweep_base")
    assert track.size <= 2.0 * 50 + 1
    hook.add_message(b"\x05\x00\x00\x00garbage", static=False)
    assert hook.undecodable == 1 and "undecodable" in hook.last_error

