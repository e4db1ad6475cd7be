"""sweep_sim (live): the rig simulator publishing `scan` and `servo/angle` in real time from a scene, so the whole
system runs without hardware. The same simulator as the offline bag writer (lidar_sweep.sim, lidar_sweep.scene).

    rosrun lidar_sweep sweep_sim [--scene room] [--mount perpendicular] [--speed 30] ...   (no -o: live)
    python3 -m lidar_sweep.nodes.sweep_sim_node [options] [ROS remappings]

Every option (lidar_sweep.sim_options, the same as sweep_sim's) may also be given as a private parameter of the
same name with underscores (``~scene``, ``~angle_rate``, ``~motion``, ...); a command-line flag wins. Scans are
published like ld19_driver's (counter-clockwise, stamped at the first beam) or, with ``--scan-stamp end``, like the
manufacturer's driver; angles as lidar_sweep/ServoAngle in radians, stamped when the servo is commanded there (the
shaft trails by ``--lag``). With ``--motion`` (or ``--odom-tf``) the robot's odometry odom -> base_link goes out on
/tf (tf2_ros TransformBroadcaster) and base_link -> sweep base on /tf_static (StaticTransformBroadcaster).
"""
import argparse
import heapq
import math
import queue
import sys
import threading
import time

import rospy
import tf2_ros
from sensor_msgs.msg import LaserScan

from lidar_sweep import config as configuration
from lidar_sweep import sim_options
from lidar_sweep.msg import ServoAngle
from lidar_sweep.nodes.params import AskedParams
from lidar_sweep.robot_motion import BASE_FRAME, ODOM_FRAME
from lidar_sweep.rosmsg import planar_transform_to_msg, revolution_to_msg, to_ros_time
from lidar_sweep.sim import RigSimulator
from lidar_sweep.sim_options import SimOptionError

SEGMENT = 60.0                 # s of data simulated at a time (a new seed each, so noise never repeats)
SCAN_DELAY = 0.0003            # s from a revolution's last beam to its LaserScan being published
ANGLE_DELAY = 0.001            # s from an angle's stamp to its message (rosserial's transit)
TF_DELAY = 0.0005              # s from an odometry sample's stamp to its transform


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, "%s: error: %s (see --help)\n" % (self.prog, message))


def build_parser():
    parser = _Parser(prog="sweep_sim", description="Live rig simulator: publishes scan and servo/angle in real "
                     "time from a scene (without -o; with -o OUT.bag sweep_sim writes a bag instead).")
    sim_options.add_arguments(parser, live=True)
    parser.add_argument("--wait-for-subscribers", action="store_true",
                        help="start (and take the default --t0) only once scan and servo/angle each have a "
                             "subscriber connected, as rosbag play's flag: none of the first messages is lost")
    return parser


def settings(args, get_param=None):
    """The simulator's options: flag, else private parameter, else the live default."""
    return sim_options.resolve(args, live=True, get_param=get_param, overrides={"format": "design"})


def read_params(args, asked):
    """(options, wait for subscribers) from the flags and the private parameters, read through ``asked`` (an
    AskedParams); a private parameter that is none of the simulator's (a typo) is warned of by name."""
    options = settings(args, asked.get)
    wait = args.wait_for_subscribers or configuration.flag("~wait_for_subscribers",
                                                           asked.get("~wait_for_subscribers", False))
    asked.warn_unread("sweep_sim")
    return options, wait


def build(options):
    """The SimSetup of the options (lidar_sweep.sim_options.build); SimOptionError names the problem."""
    return sim_options.build(options, live=True)


class LiveStream:
    """The simulator's messages in publishing order, computed ahead in a thread: (publish time, kind, data)
    with kind "scan" (a sim.SimulatedRevolution), "angle" ((stamp, radians)) or "odom" ((stamp, x, y, z, yaw), only
    when the setup writes TF)."""

    def __init__(self, setup, t0, duration):
        setup.start_at(t0)              # the sweep starts rising from its lower limit at t0, the robot its path
        self.setup = setup
        self.scene, self.mount, self.ld19, self.servo = setup.scene, setup.mount, setup.ld19, setup.servo
        self.seed, self.t0, self.duration = setup.simulator.seed, t0, duration
        self.queue = queue.Queue(maxsize=2000)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._produce, name="sweep_sim producer", daemon=True)
        self.thread.start()

    def _segments(self):
        """Revolutions, segment after segment, each starting where the previous ended."""
        start, segment = self.t0, 0
        while not self.stop.is_set():
            length = SEGMENT if not self.duration else min(SEGMENT, self.t0 + self.duration - start)
            if length <= 1.0 / self.ld19.rate:
                return
            simulator = RigSimulator(self.scene, self.mount, self.ld19, self.servo, seed=self.seed * 100003 + segment,
                                     base=self.setup.base)
            last = None
            for revolution in simulator.revolutions(length, t0=start):
                last = revolution
                yield revolution.t_end + SCAN_DELAY, "scan", revolution
            if last is None:
                return
            start, segment = last.t_end, segment + 1

    def _angles(self):
        rate = self.servo.rate
        per_segment = int(round(SEGMENT * rate))
        simulator = RigSimulator(self.scene, self.mount, self.ld19, self.servo, seed=self.seed)
        k = 0
        while not self.stop.is_set():
            stamps, values = simulator.angle_samples((per_segment - 1) / rate, t0=self.t0 + k / rate)
            for stamp, value in zip(stamps.tolist(), values.tolist()):
                if self.duration and stamp > self.t0 + self.duration:
                    return
                yield stamp + ANGLE_DELAY, "angle", (stamp, value)
            k += per_segment

    def _odometry(self):
        """Odometry samples until one at or after the end (so TF covers the last beam), or for ever."""
        if not self.setup.writes_tf:
            return
        end = self.t0 + self.duration if self.duration else math.inf
        for stamps, x, y, z, yaw in self.setup.odometry.blocks():
            for sample in zip(stamps.tolist(), x.tolist(), y.tolist(), z.tolist(), yaw.tolist()):
                yield sample[0] + TF_DELAY, "odom", sample
                if sample[0] >= end - 1e-9 or self.stop.is_set():
                    return

    def _produce(self):
        try:
            for item in heapq.merge(self._segments(), self._angles(), self._odometry(), key=lambda item: item[0]):
                while not self.stop.is_set():
                    try:
                        self.queue.put(item, timeout=0.2)
                        break
                    except queue.Full:
                        continue
                if self.stop.is_set():
                    return
        finally:
            self.queue.put(None)

    def close(self):
        self.stop.set()


def main(argv=None):
    argv = rospy.myargv(["sweep_sim"] + list(sys.argv[1:] if argv is None else argv))[1:]
    args = build_parser().parse_args(argv)
    rospy.init_node("sweep_sim")
    options, wait_for_subscribers = read_params(args, AskedParams(rospy))
    try:
        setup = build(options)
    except SimOptionError as error:
        sys.stderr.write("sweep_sim: error: %s\n" % error)
        rospy.logfatal("sweep_sim: %s" % error)
        return 2

    scan_pub = rospy.Publisher("scan", LaserScan, queue_size=20)
    angle_pub = rospy.Publisher("servo/angle", ServoAngle, queue_size=100)

    if wait_for_subscribers:
        rospy.loginfo("sweep_sim: waiting for subscribers to %s and %s", scan_pub.resolved_name,
                      angle_pub.resolved_name)
        while not rospy.is_shutdown() and min(scan_pub.get_num_connections(), angle_pub.get_num_connections()) < 1:
            time.sleep(0.05)
    # Data time runs with the ROS clock (wall time unless use_sim_time); wait for a clock under sim time.
    while not rospy.is_shutdown() and rospy.get_time() == 0.0:
        time.sleep(0.05)
    clock_origin = rospy.get_time()
    t0 = float(options["t0"]) if options["t0"] is not None else clock_origin
    sweep_frame = setup.config["frame_id"]
    odom_broadcaster = None
    if setup.writes_tf:
        odom_broadcaster = tf2_ros.TransformBroadcaster()
        static_broadcaster = tf2_ros.StaticTransformBroadcaster()     # latched: late subscribers get it too
        bx, by, bz, byaw = setup.base.base_to_sweep
        static_broadcaster.sendTransform(planar_transform_to_msg(t0, BASE_FRAME, sweep_frame, bx, by, bz,
                                                                 math.radians(byaw)))
    wall_origin = time.monotonic()
    duration = float(options["duration"])
    stream = LiveStream(setup, t0, duration)
    servo, base, config, scene = setup.servo, setup.base, setup.config, setup.scene
    rospy.loginfo("sweep_sim: scene %r (%d solids), %s mount, servo %g..%g deg at %g deg/s (lag %g s), angles at "
                  "%g Hz, scans stamped at their %s, from t = %.3f", scene.name, len(scene.solids),
                  config["mount"], servo.limits[0], servo.limits[1], servo.speed, servo.lag, servo.rate,
                  options["scan_stamp"], t0)
    if setup.writes_tf:
        rospy.loginfo("sweep_sim: robot motion %s, odometry %s -> %s at %g Hz (%g ms late), %s -> %s static",
                      base.kind, ODOM_FRAME, BASE_FRAME, setup.odometry.rate, 1000 * setup.odometry.latency,
                      BASE_FRAME, sweep_frame)
    scans = angles = transforms = 0
    frame_id, scan_stamp = str(options["frame_id"]), options["scan_stamp"]
    try:
        while not rospy.is_shutdown():
            try:
                item = stream.queue.get(timeout=0.5)
            except queue.Empty:
                continue
            if item is None:
                break
            when, kind, data = item
            delay = (when - t0) - (time.monotonic() - wall_origin)
            while delay > 0 and not rospy.is_shutdown():
                time.sleep(min(delay, 0.1))
                delay = (when - t0) - (time.monotonic() - wall_origin)
            if rospy.is_shutdown():
                break
            if kind == "scan":
                scan_pub.publish(revolution_to_msg(data, scans, frame_id, scan_stamp))
                scans += 1
            elif kind == "odom":
                odom_broadcaster.sendTransform(planar_transform_to_msg(data[0], ODOM_FRAME, BASE_FRAME, *data[1:]))
                transforms += 1
            else:
                msg = ServoAngle(angle=float(data[1]))
                msg.header.seq = angles
                msg.header.stamp = to_ros_time(data[0])
                msg.header.frame_id = "servo"
                angle_pub.publish(msg)
                angles += 1
    except rospy.ROSException:
        pass      # publishers closed at shutdown
    finally:
        stream.close()
    rospy.loginfo("sweep_sim: published %d scans, %d servo angles and %d odometry transforms", scans, angles,
                  transforms)
    return 0


if __name__ == "__main__":
    sys.exit(main())
