"""Helpers of the moving-robot tests (no tests here): a robot driving while the rig sweeps: TF odom -> base_link
(moving, 50 Hz) and base_link -> sweep_base (static), with an analytic truth.

The scans stay those of the standing wall recording (bagtools: the wall x = WALL_X in sweep_base), so a point
moved into odom by the pose at its beam time and moved back by the true pose at that time lies on the wall
again: any pose from the wrong time, an extrapolated one or one interpolated across a reset or a hole in TF
shows as points off the wall. (Accuracy against a scene for a moving rig is the simulator's job.)

Run as a script it is a TF publisher on the ROS clock (a TransformBroadcaster and a StaticTransformBroadcaster):
``python3 test/test_motion_support.py --late 0.1 --start 3 --hole 9 12 --reset 16`` (s after bagtools.T0).
"""
import argparse
import math
import sys

import numpy as np

from lidar_sweep.poses import Poses, quaternion_multiply

import bagtools

SPEED, YAW_RATE = 0.25, 0.5          # m/s, rad/s: a circle of 0.5 m radius
RESET_SHIFT, RESET_YAW = (-1.0, 0.4, 0.0), 1.0   # the odometry reset: the pose jumps by this much
SWEEP_ON_BASE = ((0.12, -0.03, 0.30), (0.0, 0.0, math.sin(0.15), math.cos(0.15)))   # xyz, quaternion (yaw 0.3)
TF_RATE = 50.0


def yaw_quaternion(yaw):
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def base_in_odom(times, reset=None, wobble=True):
    """(translations N×3, quaternions N×4) of base_link in odom: a circle from bagtools.T0, with a little pitch
    wobble (``wobble`` False: none, odometry that turns about z alone); from ``reset`` (s after T0) on,
    odometry reset: the pose jumps by RESET_SHIFT and RESET_YAW."""
    tau = np.asarray(times, dtype=np.float64).reshape(-1) - bagtools.T0
    yaw = YAW_RATE * tau
    radius = SPEED / YAW_RATE
    xyz = np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), 0.005 * np.sin(2 * tau)], axis=1)
    pitch = 0.03 * np.sin(1.3 * tau) * wobble
    q_pitch = np.stack([np.zeros_like(pitch), np.sin(pitch / 2), np.zeros_like(pitch), np.cos(pitch / 2)], axis=1)
    q = quaternion_multiply(yaw_quaternion(yaw), q_pitch)
    if reset is not None:
        after = tau >= reset
        xyz[after] += RESET_SHIFT
        q[after] = quaternion_multiply(yaw_quaternion(RESET_YAW), q[after])
    return xyz, q


def sweep_in_odom(times, reset=None):
    """The true poses of sweep_base in odom (poses.Poses) at ``times``."""
    xyz, q = base_in_odom(times, reset)
    n = len(xyz)
    base = Poses(q, xyz, np.ones(n, dtype=bool))
    static = Poses(np.tile(SWEEP_ON_BASE[1], (n, 1)), np.tile(SWEEP_ON_BASE[0], (n, 1)), np.ones(n, dtype=bool))
    return base.compose(static)


def to_sweep_base(cloud, reset=None):
    """A cloud in odom moved back into sweep_base by the true pose at each point's time."""
    return sweep_in_odom(cloud.times, reset).inverse().apply(cloud.points)


def transform_msg(parent, child, stamp, xyz, q):
    import rospy
    from geometry_msgs.msg import TransformStamped
    msg = TransformStamped()
    msg.header.frame_id, msg.child_frame_id = parent, child
    msg.header.stamp = rospy.Time.from_sec(stamp)
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (float(v) for v in xyz)
    (msg.transform.rotation.x, msg.transform.rotation.y, msg.transform.rotation.z,
     msg.transform.rotation.w) = (float(v) for v in q)
    return msg


def motion_writer(duration, late=0.2, start=0.0, hole=None, reset=None):
    """An ``extra`` for bagtools.write_wall_bag: /tf_static at the start and /tf at 50 Hz from ``start`` s,
    each received ``late`` s after its stamp (odometry comes after the scans), none inside ``hole``."""
    import rospy
    from tf2_msgs.msg import TFMessage

    def write(bag):
        t0 = bagtools.T0
        bag.write("/tf_static", TFMessage([transform_msg("base_link", "sweep_base", t0, *SWEEP_ON_BASE)]),
                  rospy.Time.from_sec(t0))
        stamps = t0 + start + np.arange(int((duration - start) * TF_RATE) + 1) / TF_RATE
        if hole is not None:
            stamps = stamps[(stamps < t0 + hole[0]) | (stamps > t0 + hole[1])]
        xyz, q = base_in_odom(stamps, reset)
        for t, p, r in zip(stamps, xyz, q):
            bag.write("/tf", TFMessage([transform_msg("odom", "base_link", t, p, r)]), rospy.Time.from_sec(t + late))
    return write


def publish(argv=None):
    """TF on the ROS clock (sim time from rosbag play --clock): the static link once, latched, and odom ->
    base_link at 50 Hz stamped ``late`` s before now, from ``start`` s after T0, none inside ``hole``."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--late", type=float, default=0.0)
    parser.add_argument("--start", type=float, default=0.0)
    parser.add_argument("--hole", type=float, nargs=2)
    parser.add_argument("--reset", type=float)
    import rospy
    import tf2_ros
    args = parser.parse_args(rospy.myargv(sys.argv if argv is None else ["test_motion_support"] + list(argv))[1:])
    rospy.init_node("odometry")
    static = tf2_ros.StaticTransformBroadcaster()
    static.sendTransform(transform_msg("base_link", "sweep_base", bagtools.T0, *SWEEP_ON_BASE))
    broadcaster = tf2_ros.TransformBroadcaster()
    rate = rospy.Rate(TF_RATE)
    while not rospy.is_shutdown():
        stamp = rospy.get_time() - args.late
        phase = stamp - bagtools.T0
        quiet = phase < args.start or (args.hole is not None and args.hole[0] < phase < args.hole[1])
        if stamp > bagtools.T0 and not quiet:
            xyz, q = base_in_odom([stamp], args.reset)
            broadcaster.sendTransform(transform_msg("odom", "base_link", stamp, xyz[0], q[0]))
        try:
            rate.sleep()
        except rospy.ROSInterruptException:
            break
        except rospy.ROSTimeMovedBackwardsException:
            continue
    return 0


if __name__ == "__main__":
    sys.exit(publish())
