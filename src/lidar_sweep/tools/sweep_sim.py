"""sweep_sim: simulate a servo-swept LD19 in a scene and write the recording as a rosbag, with its truth.

    rosrun lidar_sweep sweep_sim --scene room --mount perpendicular --duration 40 -o rec.bag

writes rec.bag (/scan as the manufacturer's LD19 driver publishes it, /servo/angle as lidar_sweep/ServoAngle,
or with --format student as the original student project's unstamped std_msgs/UInt16 degrees) and
rec.truth.yaml (scene, mount, servo, LD19 settings, seed, command line, and a `config` section that
bag_to_cloud --config can read to reconstruct with the true settings). Both are written whole or not at all.
"""
import argparse
import heapq
import math
import os
import shlex
import sys
from pathlib import Path

import numpy as np

from lidar_sweep import sim_options
from lidar_sweep.cloud_io import (
    AtomicPath,
    OutputError,
    check_distinct,
    check_output_path,
    check_replaceable,
    interrupt_on_signals,
    stage_text,
)
from lidar_sweep.robot_motion import BASE_FRAME, ODOM_FRAME
from lidar_sweep.sim_options import FORMATS, SimOptionError

SCAN_TOPIC = "/scan"
ANGLE_TOPIC = "/servo/angle"
TF_TOPIC, TF_STATIC_TOPIC = "/tf", "/tf_static"
SERVO_FRAME = "servo"
# Receive time minus stamp in the bag (s): a fixed part plus an exponential tail. The real recording's scans
# arrive 0.12–0.9 ms after their stamps; rosserial angle messages take about a millisecond; the student's
# unstamped angles are only stamped on arrival, a few ms after the command was written; odometry from the
# robot's base a little under a millisecond.
SCAN_DELAY = (0.0001, 0.00015)
ANGLE_DELAY = (0.0008, 0.0004)
STUDENT_DELAY = (0.003, 0.001)
TF_DELAY = (0.0005, 0.0003)
MAX_DELAY = 0.01
# Generator streams of the receive delays (with the seed): scans and angles share one, as they always have.
_DELAY_STREAM, _TF_DELAY_STREAM = 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        # One clear line on stderr and exit status 2, as every tool of the package does for bad input.
        self.exit(2, "%s: error: %s (see --help)\n" % (self.prog, message))


def _parser():
    parser = _Parser(prog="sweep_sim", description=__doc__.split("\n\n")[0],
                     epilog="Without -o, sweep_sim runs live instead: a ROS node publishing scan and servo/angle "
                            "in real time (options: python3 -m lidar_sweep.nodes.sweep_sim_node --help).")
    parser.add_argument("-o", "--output", required=True, metavar="OUT.bag", help="bag to write")
    parser.add_argument("--format", choices=FORMATS, default="design",
                        help="design: stamped lidar_sweep/ServoAngle in radians; student: the original project's "
                             "unstamped std_msgs/UInt16 whole degrees 0-180, 90 = centre (default design)")
    sim_options.add_arguments(parser, live=False)
    return parser


class _Fail(Exception):
    """Bad input: reported as one line on stderr, exit status 2."""


def _delays(rng, count, delay):
    fixed, tail = delay
    return np.minimum(fixed + rng.exponential(tail, count), MAX_DELAY)


def _plain(value):
    """``value`` with NumPy scalars and arrays turned into plain Python for YAML."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def static_transform(setup, stamp):
    """base_link -> sweep base frame (the rig on the robot) as a TransformStamped."""
    from lidar_sweep.rosmsg import planar_transform_to_msg
    bx, by, bz, byaw = setup.base.base_to_sweep
    return planar_transform_to_msg(stamp, BASE_FRAME, setup.config["frame_id"], bx, by, bz, math.radians(byaw))


def odometry_transforms(setup, stamps, x, y, z, yaw, first_seq=0):
    """odom -> base_link TransformStamped messages of odometry samples (arrays of Odometry.blocks)."""
    from lidar_sweep.rosmsg import planar_transform_to_msg
    return [planar_transform_to_msg(t, ODOM_FRAME, BASE_FRAME, a, b, c, d, first_seq + k)
            for k, (t, a, b, c, d) in enumerate(zip(stamps.tolist(), x.tolist(), y.tolist(), z.tolist(),
                                                    yaw.tolist()))]


def _write_bag(path, setup, delay_rng, tf_delay_rng):
    """Write the recording to ``path``; returns (message count by topic, beam statistics)."""
    import genpy
    import rosbag
    import rospy

    from lidar_sweep.rosmsg import revolution_to_msg

    simulator, options = setup.simulator, setup.options
    student = options["format"] == "student"
    duration, t0 = options["duration"], options["t0"]
    frame_id, scan_stamp = options["frame_id"], options["scan_stamp"]

    def scans():
        for seq, revolution in enumerate(simulator.revolutions(duration, t0=t0)):
            count = len(revolution.ranges)
            # The manufacturer's driver stamps a revolution when it publishes it: at its last beam.
            msg = revolution_to_msg(revolution, seq, frame_id, scan_stamp)
            stats["beams"].append(count)
            stats["no_return"] += int(np.isnan(revolution.ranges).sum())
            received = revolution.t_end + float(_delays(delay_rng, 1, SCAN_DELAY)[0])
            yield received, SCAN_TOPIC, msg

    def angles():
        stamps, values = simulator.angle_samples(duration, t0=t0)
        # Deterministic by construction: the delays are drawn once, in order.
        delays = _delays(delay_rng, stamps.size, STUDENT_DELAY if student else ANGLE_DELAY)
        if student:
            from std_msgs.msg import UInt16
            degrees = np.clip(np.round(np.degrees(values) + 90.0), 0, 180).astype(int)
            for stamp, delay, value in zip(stamps, delays, degrees):
                yield float(stamp + delay), ANGLE_TOPIC, UInt16(data=int(value))
        else:
            from lidar_sweep.msg import ServoAngle
            for seq, (stamp, delay, value) in enumerate(zip(stamps, delays, values)):
                msg = ServoAngle(angle=float(value))
                msg.header.seq = seq
                msg.header.stamp = rospy.Time.from_sec(float(stamp))
                msg.header.frame_id = SERVO_FRAME
                yield float(stamp + delay), ANGLE_TOPIC, msg

    def odometry():
        from tf2_msgs.msg import TFMessage
        # Up to the first sample at or after the last beam's time, so TF covers every beam.
        samples = setup.odometry.samples(t0 + duration)
        delays = _delays(tf_delay_rng, samples[0].size, TF_DELAY)
        for transform, delay in zip(odometry_transforms(setup, *samples), delays):
            yield transform.header.stamp.to_sec() + float(delay), TF_TOPIC, TFMessage(transforms=[transform])

    stats = {"beams": [], "no_return": 0}
    counts = {SCAN_TOPIC: 0, ANGLE_TOPIC: 0}
    # Angle delays are drawn before scan delays start so the two streams never interleave their draws.
    streams = [scans(), list(angles())]
    static = None
    if setup.writes_tf:
        from tf2_msgs.msg import TFMessage
        counts.update({TF_TOPIC: 0, TF_STATIC_TOPIC: 1})
        # Stamped with the first odometry sample (one step before t0) and received before it (its delay is at
        # least TF_DELAY's fixed part), so a reader has the rig before the first pose.
        first_stamp = t0 - 1.0 / setup.odometry.rate
        static = TFMessage(transforms=[static_transform(setup, first_stamp)])
        static_received = first_stamp + 0.5 * TF_DELAY[0]
        streams.append(list(odometry()))
    with rosbag.Bag(path, "w") as bag:
        if static is not None:
            # Latched, as tf2_ros's StaticTransformBroadcaster publishes it: rosbag play latches it again.
            header = {"topic": TF_STATIC_TOPIC, "type": static._type, "md5sum": static._md5sum,
                      "message_definition": static._full_text, "callerid": "/sweep_sim", "latching": "1"}
            bag.write(TF_STATIC_TOPIC, static, genpy.Time.from_sec(static_received), connection_header=header)
        for received, topic, msg in heapq.merge(*streams, key=lambda item: item[0]):
            bag.write(topic, msg, rospy.Time.from_sec(received))
            counts[topic] += 1
    return counts, stats


def _truth(setup, argv, output, counts, legs):
    servo, simulator, options, config, mount = (setup.servo, setup.simulator, setup.options, setup.config,
                                                setup.mount)
    from lidar_sweep.rosmsg import LD19_RANGE_MAX, LD19_RANGE_MIN

    student = options["format"] == "student"
    lag = servo.lag
    # A reconstruction config (bag_to_cloud --config) with the true rig. Student angles arrive, unstamped, a
    # few ms after their command: the receive stamp makes them look later, so the lag to undo is smaller.
    reconstruction = {
        "mount": config["mount"],
        "servo_axis": mount.axis.tolist(),
        "servo_direction": config["servo_direction"],
        "servo_zero": config["servo_zero"] - (90.0 if student else 0.0),
        "mount_xyz": config["mount_xyz"],
        "mount_rpy": config["mount_rpy"],
        "servo_lag": lag - (STUDENT_DELAY[0] + STUDENT_DELAY[1] if student else 0.0),
        "scan_stamp": options["scan_stamp"],
        "range_min": LD19_RANGE_MIN,
        "range_max": LD19_RANGE_MAX,
    }
    if config["frame_id"] != "sweep_base":
        reconstruction["frame_id"] = config["frame_id"]
    if student:
        reconstruction["angle_units"] = "deg"
    topics = {"scan": SCAN_TOPIC, "angle": ANGLE_TOPIC,
              "angle_type": "std_msgs/UInt16" if student else "lidar_sweep/ServoAngle",
              "scan_frame": options["frame_id"],
              "scan_stamp": "end of revolution (last beam)" if options["scan_stamp"] == "end"
              else "start of revolution (first beam)"}
    delays = {"scan": list(SCAN_DELAY), "angle": list(STUDENT_DELAY if student else ANGLE_DELAY)}
    motion = dict(setup.base.settings(), sweep_base_frame=config["frame_id"], tf=setup.writes_tf,
                  clearance=float(options["clearance"]))
    if setup.writes_tf:
        topics.update(tf=TF_TOPIC, tf_static=TF_STATIC_TOPIC)
        delays["tf"] = list(TF_DELAY)
        motion["odometry"] = setup.odometry.settings()
    return _plain({
        "generator": "sweep_sim",
        "command": " ".join(shlex.quote(a) for a in ["sweep_sim"] + list(argv)),
        "bag": os.path.basename(output),
        "format": options["format"],
        "seed": simulator.seed,
        "t0": options["t0"],
        "duration": options["duration"],
        "topics": topics,
        "counts": {"scans": counts[SCAN_TOPIC], "angle_messages": counts[ANGLE_TOPIC],
                   "sweep_passes": len(legs), "tf_messages": counts.get(TF_TOPIC, 0)},
        # Complete sweep passes of the command; the shaft makes each one `lag` s later.
        "sweep_passes": [{"start": start, "end": end} for start, end in legs],
        "mount": {"name": config["mount"], "servo_axis": mount.axis.tolist(), "servo_direction": mount.direction,
                  "servo_zero_deg": config["servo_zero"], "mount_xyz": config["mount_xyz"],
                  "mount_rpy_deg": config["mount_rpy"], "rotation": mount.rotation.tolist()},
        "lag": lag,
        "servo": servo.settings(),
        "ld19": simulator.ld19.settings(),
        # The robot under the rig: lidar_sweep.robot_motion.true_sweep_base_pose(truth, times) rebuilds the pose
        # of the sweep base frame in the scene (= odom with exact odometry) at any times from this section.
        "motion": motion,
        "bag_receive_delay": dict(delays, form="fixed + exponential(mean tail) seconds after the stamp or command"),
        "config": reconstruction,
        "scene": setup.scene.to_dict(),
    })


def _summary(setup, counts, passes, stats, output, truth_path):
    """The one-paragraph report printed after a successful run."""
    servo, beams, options, scene, base = setup.servo, stats["beams"], setup.options, setup.scene, setup.base
    no_return = 100.0 * stats["no_return"] / max(sum(beams), 1)
    angle_type = "std_msgs/UInt16" if options["format"] == "student" else "ServoAngle"
    low, high = servo.limits
    motion = ""
    if base.moves:
        speeds = {"circle": " at %g m/s and %g deg/s (radius %.3g m)"
                            % (base.drive_speed, base.yaw_rate, base.radius or 0),
                  "straight": " at %g m/s" % base.drive_speed, "spin": " at %g deg/s" % base.yaw_rate}
        pauses = " (%g s moving, %g s stopped)" % (base.go, base.stop) if base.kind == "stop-and-go" else ""
        motion = ", the robot driving %s%s%s" % (base.kind, pauses, speeds.get(base.path, ""))
    if setup.writes_tf:
        odometry = setup.odometry
        motion += ("; %s odometry transforms on %s at %g Hz (%g ms late), base_link -> %s on %s"
                   % (counts[TF_TOPIC], TF_TOPIC, odometry.rate, odometry.latency * 1000, setup.config["frame_id"],
                      TF_STATIC_TOPIC))
    return ("sweep_sim: simulated %g s of scene %r (%d solids) with the %s mount, seed %s%s: %s scans on %s "
            "(%s-%s beams, %.1f %% without return), %s %s messages on %s at %g Hz, %s complete sweep passes "
            "(%s %g..%g deg at %g deg/s, lag %g s). Wrote %s and %s."
            % (options["duration"], scene.name, len(scene.solids), setup.config["mount"], setup.simulator.seed,
               motion, counts[SCAN_TOPIC], SCAN_TOPIC, min(beams, default=0), max(beams, default=0), no_return,
               counts[ANGLE_TOPIC], angle_type, ANGLE_TOPIC, servo.rate, passes, servo.profile, low, high,
               servo.speed, servo.lag, output, truth_path))


def _writes_a_bag(argv):
    """True when the command line names an output bag (-o/--output): otherwise sweep_sim runs live."""
    return any(a in ("-o", "--output") or a.startswith(("--output=", "-o")) for a in argv) or any(
        a in ("-h", "--help") for a in argv)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if not _writes_a_bag(argv):
        from lidar_sweep.nodes import sweep_sim_node
        return sweep_sim_node.main(argv)
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        try:
            setup = sim_options.build(sim_options.resolve(args, live=False))
        except SimOptionError as error:
            raise _Fail(str(error))
        output = args.output
        check_output_path(output, (".bag",))
        truth_path = str(Path(output).with_suffix(".truth.yaml"))
        check_replaceable(truth_path)
        scene_file = [("--scene file", args.scene)] if args.scene and os.path.isfile(args.scene) else []
        check_distinct(scene_file + ([("--config file", args.config)] if args.config else []),
                       [("-o", output), ("truth", truth_path)])
    except (_Fail, OutputError) as error:
        sys.stderr.write("sweep_sim: error: %s\n" % error)
        return 2
    options = setup.options

    import yaml
    staged = []
    try:
        with interrupt_on_signals():    # SIGTERM unwinds as Ctrl-C does: no temporary file is left behind
            bag_out = AtomicPath(output)
            staged.append(bag_out)
            delay_rng = np.random.default_rng([setup.simulator.seed, _DELAY_STREAM])
            tf_delay_rng = np.random.default_rng([setup.simulator.seed, _TF_DELAY_STREAM])
            try:
                counts, stats = _write_bag(bag_out.temp, setup, delay_rng, tf_delay_rng)
            except OSError as error:      # rosbag's own writes: name the output, not the temporary file
                raise OutputError("%s: cannot write: %s" % (output, error.strerror or error)) from error
            bag_out.check_size()
            legs = setup.servo.legs(options["t0"], options["t0"] + options["duration"])
            truth = _truth(setup, argv, output, counts, legs)
            text = ("# Truth of %s, written by sweep_sim. Angles in degrees, times in seconds, lengths in metres.\n"
                    % os.path.basename(output) + yaml.safe_dump(truth, sort_keys=False, default_flow_style=None,
                                                                width=110))
            staged.append(stage_text(truth_path, text))
            for out in staged:
                out.commit()
    except OutputError as error:
        sys.stderr.write("sweep_sim: error: %s\n" % error)
        return 2
    except KeyboardInterrupt as error:
        sys.stderr.write("sweep_sim: interrupted; nothing was written\n")
        return getattr(error, "exit_status", 130)
    finally:
        for out in staged:
            out.discard()

    print(_summary(setup, counts, len(legs), stats, output, truth_path))
    return 0


if __name__ == "__main__":
    sys.exit(main())
