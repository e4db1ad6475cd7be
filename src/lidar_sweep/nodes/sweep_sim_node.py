"""sweep_sim (live): the rig simulator publishing `scan` and `servo/angle` in real time from a scene, so the whole
system runs without hardware. The same simulator as the offline bag writer (lidar_sweep.sim, lidar_sweep.scene).

    rosrun lidar_sweep sweep_sim [--scene room] [--mount perpendicular] [--speed 30] ...   (no -o: live)
    python3 -m lidar_sweep.nodes.sweep_sim_node [options] [ROS remappings]

Every option may also be given as a private parameter of the same name with underscores (``~scene``,
``~angle_rate``, ...); a command-line flag wins. Scans are published like ld19_driver's (counter-clockwise,
stamped at the first beam) or, with ``--scan-stamp end``, like the manufacturer's driver; angles as
lidar_sweep/ServoAngle in radians, stamped when the servo is commanded there (the shaft trails by ``--lag``).
"""
import argparse
import heapq
import math
import queue
import sys
import threading
import time

from lidar_sweep import config as sweep_config
from lidar_sweep.geometry import PRESETS, mount_from_config
from lidar_sweep.scene import load_scene
from lidar_sweep.sim import DEFAULT_SEED, PROFILES, LD19Model, RigSimulator, ServoModel

SEGMENT = 60.0                 # s of data simulated at a time (a new seed each, so noise never repeats)
SCAN_DELAY = 0.0003            # s from a revolution's last beam to its LaserScan being published
ANGLE_DELAY = 0.001            # s from an angle's stamp to its message (rosserial's transit)
RIG_KEYS = ("mount", "servo_axis", "servo_direction", "servo_zero", "mount_xyz", "mount_rpy")


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, "%s: error: %s (see --help)\n" % (self.prog, message))


def build_parser():
    parser = _Parser(prog="sweep_sim", description="Live rig simulator: publishes scan and servo/angle in real "
                     "time from a scene (without -o; with -o OUT.bag sweep_sim writes a bag instead).")
    parser.add_argument("--scene", help="bundled scene name or scene YAML file (default room)")
    parser.add_argument("--mount", choices=PRESETS, help="mount preset (default: the config's, else perpendicular)")
    parser.add_argument("--config", metavar="FILE.yaml", help="configuration keys describing the simulated rig "
                        "(mount, servo_axis, servo_direction, servo_zero, mount_xyz, mount_rpy, servo_lag)")
    parser.add_argument("--duration", type=float, metavar="S", help="seconds to run (default 0: until shut down)")
    parser.add_argument("--seed", type=int, help="random seed (default %d)" % DEFAULT_SEED)
    parser.add_argument("--t0", type=float, metavar="EPOCH", help="stamp of the first beam (default: now; an "
                        "earlier one makes a restarted simulator jump back in time)")
    parser.add_argument("--speed", type=float, metavar="DEG_S", help="mean servo speed (default 30)")
    parser.add_argument("--limits", type=float, nargs=2, metavar=("MIN", "MAX"), help="servo limits in degrees, "
                        "0 = centre (default -90 90)")
    parser.add_argument("--profile", choices=PROFILES, help="servo motion profile (default triangle)")
    parser.add_argument("--dwell", type=float, metavar="S", help="pause at each limit (default 0)")
    parser.add_argument("--lag", type=float, metavar="S", help="time by which the shaft trails its reported "
                        "angle (default: the config's servo_lag, else 0.05)")
    parser.add_argument("--shaft-jitter", type=float, metavar="DEG", help="σ of the shaft's deviation (default 0.05)")
    parser.add_argument("--angle-rate", type=float, metavar="HZ", help="servo angle messages per second (default 50)")
    parser.add_argument("--range-noise", type=float, metavar="M", help="σ of the range noise (default 0.01)")
    parser.add_argument("--scan-stamp", choices=("start", "end"), help="stamp scans at their first beam (start, "
                        "as ld19_driver; default) or at the end of the revolution (end, as the manufacturer's driver)")
    parser.add_argument("--frame-id", help="frame of the scans (default laser)")
    return parser


DEFAULTS = {"scene": "room", "mount": None, "config": None, "duration": 0.0, "seed": DEFAULT_SEED, "t0": None,
            "speed": 30.0, "limits": [-90.0, 90.0], "profile": "triangle", "dwell": 0.0, "lag": None,
            "shaft_jitter": 0.05, "angle_rate": 50.0, "range_noise": 0.010, "scan_stamp": "start",
            "frame_id": "laser"}


class SimError(Exception):
    pass


def settings(args, get_param=None):
    """The simulator's settings: flag, else private parameter, else default."""
    out = {}
    for key, default in DEFAULTS.items():
        value = getattr(args, key)
        if value is None and get_param is not None:
            value = get_param("~" + key, None)
        out[key] = default if value is None else value
    return out


def build(options):
    """(scene, mount, simulator) from the settings; SimError names the problem."""
    try:
        scene = load_scene(options["scene"])
    except ValueError as error:
        raise SimError(str(error))
    try:
        overrides = dict(sweep_config.load_yaml(options["config"])) if options["config"] else {}
        overrides = {k: v for k, v in overrides.items() if k in RIG_KEYS or k == "servo_lag"}
        if options["mount"] is not None:
            overrides["mount"] = options["mount"]
        config = sweep_config.validate(overrides)
        mount = mount_from_config(config)
    except ValueError as error:
        raise SimError(str(error))
    lag = options["lag"]
    if lag is None:
        lag = config["servo_lag"] if "servo_lag" in overrides else 0.05
    if options["scan_stamp"] not in ("start", "end"):
        raise SimError("scan_stamp must be start or end, not %r" % (options["scan_stamp"],))
    duration = float(options["duration"])
    if not math.isfinite(duration) or duration < 0:
        raise SimError("duration must be 0 (run until shut down) or a positive number of seconds")
    try:
        limits = [float(v) for v in options["limits"]]
        servo = ServoModel(limits=tuple(limits), speed=float(options["speed"]), profile=options["profile"],
                           dwell=float(options["dwell"]), lag=float(lag),
                           shaft_jitter=float(options["shaft_jitter"]), rate=float(options["angle_rate"]))
        ld19 = LD19Model(range_noise=float(options["range_noise"]))
        RigSimulator(scene, mount, ld19, servo, seed=int(options["seed"]))
    except (TypeError, ValueError) as error:
        raise SimError(str(error))
    return scene, mount, config, servo, ld19


class LiveStream:
    """The simulator's messages in publishing order, computed ahead in a thread: (publish time, kind, data)
    with kind "scan" (a sim.Revolution) or "angle" ((stamp, radians))."""

    def __init__(self, scene, mount, ld19, servo, seed, t0, duration):
        servo.t_ref = t0               # the sweep starts rising from its lower limit at t0
        self.scene, self.mount, self.ld19, self.servo = scene, mount, ld19, servo
        self.seed, self.t0, self.duration = seed, t0, duration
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
            simulator = RigSimulator(self.scene, self.mount, self.ld19, self.servo, seed=self.seed * 100003 + segment)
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

    def _produce(self):
        try:
            for item in heapq.merge(self._segments(), self._angles(), key=lambda item: item[0]):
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


def scan_message(revolution, seq, frame_id, scan_stamp):
    from lidar_sweep.rosmsg import revolution_to_scan
    return revolution_to_scan(revolution, seq, frame_id, scan_stamp)


def main(argv=None):
    import rospy
    argv = rospy.myargv(["sweep_sim"] + list(sys.argv[1:] if argv is None else argv))[1:]
    args = build_parser().parse_args(argv)
    rospy.init_node("sweep_sim")
    options = settings(args, rospy.get_param)
    try:
        scene, mount, config, servo, ld19 = build(options)
    except SimError as error:
        sys.stderr.write("sweep_sim: error: %s\n" % error)
        rospy.logfatal("sweep_sim: %s" % error)
        return 2

    from sensor_msgs.msg import LaserScan

    from lidar_sweep.msg import ServoAngle
    from lidar_sweep.rosmsg import to_ros_time
    scan_pub = rospy.Publisher("scan", LaserScan, queue_size=20)
    angle_pub = rospy.Publisher("servo/angle", ServoAngle, queue_size=100)

    # Data time runs with the ROS clock (wall time unless use_sim_time); wait for a clock under sim time.
    while not rospy.is_shutdown() and rospy.get_time() == 0.0:
        time.sleep(0.05)
    clock_origin = rospy.get_time()
    t0 = float(options["t0"]) if options["t0"] is not None else clock_origin
    wall_origin = time.monotonic()
    stream = LiveStream(scene, mount, ld19, servo, int(options["seed"]), t0, float(options["duration"]))
    rospy.loginfo("sweep_sim: scene %r (%d solids), %s mount, servo %g..%g deg at %g deg/s (lag %g s), angles at "
                  "%g Hz, scans stamped at their %s, from t = %.3f", scene.name, len(scene.solids),
                  config["mount"], servo.limits[0], servo.limits[1], servo.speed, servo.lag, servo.rate,
                  options["scan_stamp"], t0)
    scans = angles = 0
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
                scan_pub.publish(scan_message(data, scans, frame_id, scan_stamp))
                scans += 1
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
    rospy.loginfo("sweep_sim: published %d scans and %d servo angles", scans, angles)
    return 0


if __name__ == "__main__":
    sys.exit(main())
