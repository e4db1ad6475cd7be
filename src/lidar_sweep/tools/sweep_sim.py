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

from lidar_sweep import config as sweep_config
from lidar_sweep.cloud_io import AtomicPath, OutputError, check_distinct, interrupt_on_signals, stage_text
from lidar_sweep.geometry import PRESETS, mount_from_config
from lidar_sweep.scene import load_scene
from lidar_sweep.sim import (
    DEFAULT_SEED,
    DEFAULT_T0,
    PROFILES,
    LD19Model,
    RigSimulator,
    ServoModel,
)

SCAN_TOPIC = "/scan"
ANGLE_TOPIC = "/servo/angle"
LASER_FRAME = "laser"
SERVO_FRAME = "servo"
STUDENT_ANGLE_RATE = 20.0              # Hz, the student project's Arduino loop
# Receive time minus stamp in the bag (s): a fixed part plus an exponential tail. The real recording's scans
# arrive 0.12–0.9 ms after their stamps; rosserial angle messages take about a millisecond; the student's
# unstamped angles are only stamped on arrival, a few ms after the command was written.
SCAN_DELAY = (0.0001, 0.00015)
ANGLE_DELAY = (0.0008, 0.0004)
STUDENT_DELAY = (0.003, 0.001)
MAX_DELAY = 0.01


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        # One clear line on stderr and exit status 2, as every tool of the package does for bad input.
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _parser():
    parser = _Parser(prog="sweep_sim", description=__doc__.split("\n\n")[0],
                     epilog="Without -o, sweep_sim runs live instead: a ROS node publishing scan and servo/angle "
                            "in real time (options: python3 -m lidar_sweep.nodes.sweep_sim_node --help).")
    add = parser.add_argument
    add("-o", "--output", required=True, metavar="OUT.bag", help="bag to write")
    add("--scene", default="room", metavar="NAME|FILE",
        help="bundled scene name (config/scenes/NAME.yaml) or a scene YAML file (default %(default)s)")
    add("--mount", choices=PRESETS, default=None,
        help="mount preset (default: the config's mount, else perpendicular)")
    add("--config", metavar="FILE.yaml",
        help="configuration keys (DESIGN.md) describing the simulated rig: mount, servo_axis, mount_xyz, mount_rpy, "
             "servo_zero, servo_direction, servo_lag; the reconstruction's keys are checked and otherwise ignored")
    add("--duration", type=float, default=40.0, metavar="S", help="seconds to record (default %(default)s)")
    add("--seed", type=int, default=DEFAULT_SEED, help="random seed: same seed, same bag (default %(default)s)")
    add("--t0", type=float, default=DEFAULT_T0, metavar="EPOCH", help="time of the first beam (default %(default)s)")
    add("--speed", type=float, default=30.0, metavar="DEG_S", help="mean servo speed (default %(default)s)")
    add("--limits", type=float, nargs=2, default=[-90.0, 90.0], metavar=("MIN", "MAX"),
        help="servo limits in degrees, 0 = centre of the sweep (default -90 90)")
    add("--profile", choices=PROFILES, default="triangle", help="servo motion profile (default %(default)s)")
    add("--dwell", type=float, default=0.0, metavar="S", help="pause at each limit (default %(default)s)")
    add("--phase", type=float, default=0.0, metavar="FRACTION",
        help="fraction of the servo cycle done at t0 (default 0: starting up from MIN)")
    add("--lag", type=float, default=None, metavar="S",
        help="time by which the shaft trails its reported angle (default: the config's servo_lag if it sets one, "
             "else 0.05)")
    add("--shaft-jitter", type=float, default=0.05, metavar="DEG",
        help="σ of the shaft's random deviation from its lagged command (default %(default)s)")
    add("--angle-rate", type=float, default=None, metavar="HZ",
        help=f"servo angle messages per second (default 50, or {STUDENT_ANGLE_RATE:g} with --format student)")
    add("--angle-stamp-jitter", type=float, default=0.0, metavar="S",
        help="σ of the angle messages' stamp jitter (default %(default)s)")
    add("--range-noise", type=float, default=0.010, metavar="M", help="σ of the range noise (default %(default)s)")
    add("--format", choices=("design", "student"), default="design",
        help="design: stamped lidar_sweep/ServoAngle in radians; student: the original project's unstamped "
             "std_msgs/UInt16 whole degrees 0-180, 90 = centre (default design)")
    return parser


class _Fail(Exception):
    """Bad input: reported as one line on stderr, exit status 2."""


def _build(args):
    """(scene, mount, config, simulator) from the parsed arguments; raises _Fail naming the problem."""
    if not math.isfinite(args.duration) or not 0.2 <= args.duration <= 24 * 3600:
        raise _Fail(f"--duration must be from 0.2 s (two LD19 revolutions) to a day, not {args.duration:g}")
    if not math.isfinite(args.t0) or not 0 <= args.t0 < 4e9:
        raise _Fail(f"--t0 must be a time in seconds since 1970 (0 to 4e9), not {args.t0:g}")
    if args.seed < 0:
        raise _Fail(f"--seed must be a non-negative integer, not {args.seed}")
    if args.format == "student" and (args.limits[0] < -90 or args.limits[1] > 90):
        raise _Fail("--format student reports whole degrees 0-180 (90 = centre): --limits must lie within "
                    f"-90 90, not {args.limits[0]:g} {args.limits[1]:g}")
    try:
        scene = load_scene(args.scene)
    except ValueError as error:
        raise _Fail(str(error))
    try:
        overrides = sweep_config.load_yaml(args.config) if args.config else {}
        overrides = dict(overrides)
        if args.mount is not None:
            overrides["mount"] = args.mount
        config = sweep_config.validate(overrides)
        mount = mount_from_config(config)
    except ValueError as error:       # ConfigError is a ValueError
        raise _Fail(str(error))
    if args.lag is not None:
        lag = args.lag
    elif "servo_lag" in overrides:
        lag = config["servo_lag"]
    else:
        lag = 0.05
    rate = args.angle_rate if args.angle_rate is not None else (
        STUDENT_ANGLE_RATE if args.format == "student" else 50.0)
    try:
        servo = ServoModel(limits=tuple(args.limits), speed=args.speed, profile=args.profile, dwell=args.dwell,
                           phase=args.phase, lag=lag, shaft_jitter=args.shaft_jitter, rate=rate,
                           stamp_jitter=args.angle_stamp_jitter, t_ref=args.t0)
        ld19 = LD19Model(range_noise=args.range_noise)
        simulator = RigSimulator(scene, mount, ld19, servo, seed=args.seed)
    except ValueError as error:
        # Name the flag, not the model's parameter.
        message = str(error)
        for setting, flag in (("limits", "--limits"), ("speed", "--speed"), ("dwell", "--dwell"),
                              ("phase", "--phase"), ("lag", "--lag"), ("shaft_jitter", "--shaft-jitter"),
                              ("stamp_jitter", "--angle-stamp-jitter"), ("rate", "--angle-rate"),
                              ("range_noise", "--range-noise")):
            if message.startswith(setting + " "):
                message = flag + message[len(setting):]
                break
        raise _Fail(message)
    return scene, mount, config, simulator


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


def _write_bag(path, simulator, args, delay_rng):
    """Write the recording to ``path``; returns (scan count, angle message count, beam statistics)."""
    import rosbag
    import rospy

    from lidar_sweep.rosmsg import revolution_to_scan

    student = args.format == "student"
    duration, t0 = args.duration, args.t0

    def scans():
        for seq, revolution in enumerate(simulator.revolutions(duration, t0=t0)):
            count = len(revolution.ranges)
            # The manufacturer's driver stamps a revolution when it publishes it: at its last beam.
            msg = revolution_to_scan(revolution, seq, LASER_FRAME, "end")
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

    stats = {"beams": [], "no_return": 0}
    counts = {SCAN_TOPIC: 0, ANGLE_TOPIC: 0}
    # Angle delays are drawn before scan delays start so the two streams never interleave their draws.
    angle_stream = list(angles())
    with rosbag.Bag(path, "w") as bag:
        for received, topic, msg in heapq.merge(scans(), angle_stream, key=lambda item: item[0]):
            bag.write(topic, msg, rospy.Time.from_sec(received))
            counts[topic] += 1
    return counts[SCAN_TOPIC], counts[ANGLE_TOPIC], stats


def _truth(args, argv, scene, mount, config, simulator, output, scans, angle_messages, legs):
    servo = simulator.servo
    from lidar_sweep.rosmsg import LD19_RANGE_MAX, LD19_RANGE_MIN

    student = args.format == "student"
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
        "scan_stamp": "end",
        "range_min": LD19_RANGE_MIN,
        "range_max": LD19_RANGE_MAX,
    }
    if student:
        reconstruction["angle_units"] = "deg"
    return _plain({
        "generator": "sweep_sim",
        "command": " ".join(shlex.quote(a) for a in ["sweep_sim"] + list(argv)),
        "bag": os.path.basename(output),
        "format": args.format,
        "seed": simulator.seed,
        "t0": args.t0,
        "duration": args.duration,
        "topics": {"scan": SCAN_TOPIC, "angle": ANGLE_TOPIC,
                   "angle_type": "std_msgs/UInt16" if student else "lidar_sweep/ServoAngle",
                   "scan_frame": LASER_FRAME, "scan_stamp": "end of revolution (last beam)"},
        "counts": {"scans": scans, "angle_messages": angle_messages, "sweep_passes": len(legs)},
        # Complete sweep passes of the command; the shaft makes each one `lag` s later.
        "sweep_passes": [{"start": start, "end": end} for start, end in legs],
        "mount": {"name": config["mount"], "servo_axis": mount.axis.tolist(), "servo_direction": mount.direction,
                  "servo_zero_deg": config["servo_zero"], "mount_xyz": config["mount_xyz"],
                  "mount_rpy_deg": config["mount_rpy"], "rotation": mount.rotation.tolist()},
        "lag": lag,
        "servo": servo.settings(),
        "ld19": simulator.ld19.settings(),
        "bag_receive_delay": {"scan": list(SCAN_DELAY), "angle": list(STUDENT_DELAY if student else ANGLE_DELAY),
                              "form": "fixed + exponential(mean tail) seconds after the stamp or command"},
        "config": reconstruction,
        "scene": scene.to_dict(),
    })


def _summary(args, scene, config, simulator, scans, angle_messages, passes, stats, output, truth_path):
    """The one-paragraph report printed after a successful run."""
    servo, beams = simulator.servo, stats["beams"]
    no_return = 100.0 * stats["no_return"] / max(sum(beams), 1)
    angle_type = "std_msgs/UInt16" if args.format == "student" else "ServoAngle"
    low, high = servo.limits
    return (f"sweep_sim: simulated {args.duration:g} s of scene {scene.name!r} ({len(scene.solids)} solids) with "
            f"the {config['mount']} mount, seed {simulator.seed}: {scans} scans on {SCAN_TOPIC} "
            f"({min(beams, default=0)}-{max(beams, default=0)} beams, {no_return:.1f} % without return), "
            f"{angle_messages} {angle_type} messages on {ANGLE_TOPIC} at {servo.rate:g} Hz, {passes} complete "
            f"sweep passes ({servo.profile} {low:g}..{high:g} deg at {servo.speed:g} deg/s, lag {servo.lag:g} s). "
            f"Wrote {output} and {truth_path}.")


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
        scene, mount, config, simulator = _build(args)
        output = args.output
        folder = os.path.dirname(os.path.abspath(output))
        if not os.path.isdir(folder):
            raise _Fail(f"output folder {folder} does not exist")
        if not os.access(folder, os.W_OK):
            raise _Fail(f"output folder {folder} is not writable")
        if os.path.isdir(output):
            raise _Fail(f"output {output} is a folder, not a bag file")
        scene_file = [("--scene file", args.scene)] if os.path.isfile(args.scene) else []
        check_distinct(scene_file + ([("--config file", args.config)] if args.config else []), [("-o", output)])
    except (_Fail, OutputError) as error:
        sys.stderr.write(f"sweep_sim: error: {error}\n")
        return 2
    truth_path = str(Path(output).with_suffix(".truth.yaml"))

    import yaml
    staged = []
    try:
        with interrupt_on_signals():    # SIGTERM unwinds as Ctrl-C does: no temporary file is left behind
            bag_out = AtomicPath(output)
            staged.append(bag_out)
            delay_rng = np.random.default_rng([args.seed, 1])
            try:
                scans, angle_messages, stats = _write_bag(bag_out.temp, simulator, args, delay_rng)
            except OSError as error:      # rosbag's own writes: name the output, not the temporary file
                raise OutputError(f"{output}: cannot write: {error.strerror or error}") from error
            bag_out.check_size()
            legs = simulator.servo.legs(args.t0, args.t0 + args.duration)
            truth = _truth(args, argv, scene, mount, config, simulator, output, scans, angle_messages, legs)
            text = (f"# Truth of {os.path.basename(output)}, written by sweep_sim. Angles in degrees, times in "
                    "seconds, lengths in metres.\n" + yaml.safe_dump(truth, sort_keys=False,
                                                                    default_flow_style=None, width=110))
            staged.append(stage_text(truth_path, text))
            for out in staged:
                out.commit()
    except OutputError as error:
        sys.stderr.write(f"sweep_sim: error: {error}\n")
        return 2
    except KeyboardInterrupt as error:
        sys.stderr.write("sweep_sim: interrupted; nothing was written\n")
        return getattr(error, "exit_status", 130)
    finally:
        for out in staged:
            out.discard()

    print(_summary(args, scene, config, simulator, scans, angle_messages, len(legs), stats, output, truth_path))
    return 0


if __name__ == "__main__":
    sys.exit(main())
