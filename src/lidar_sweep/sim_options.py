"""The simulator's options, shared by sweep_sim (writes a bag) and its live node (publishes in real time).

One definition of every flag (add_arguments), of how each is resolved (resolve: flag, else the live node's
private parameter, else the default, which may differ between the two: a live run lasts until shut down and
starts now), and the one place that turns options into the simulator (build: scene, mount, configuration, servo,
LD19, robot base, odometry, RigSimulator). Bad options raise SimOptionError naming the flag; nothing here knows
about ROS.
"""
import math
from typing import NamedTuple

from lidar_sweep import config as sweep_config
from lidar_sweep.geometry import PRESETS, mount_from_config
from lidar_sweep.robot_motion import (
    DEFAULT_BASE_TO_SWEEP,
    DEFAULT_CLEARANCE,
    DEFAULT_DRIVE_SPEED,
    DEFAULT_ODOM_RATE,
    DEFAULT_STOP_AND_GO,
    DEFAULT_YAW_RATE,
    MOTIONS,
    STOP_AND_GO_PATHS,
    Odometry,
    RobotBase,
)
from lidar_sweep.scene import load_scene
from lidar_sweep.sim import DEFAULT_SEED, DEFAULT_T0, PROFILES, Ld19Model, RigSimulator, ServoModel

FORMATS = ("design", "student")
STUDENT_ANGLE_RATE = 20.0              # Hz, the student project's Arduino loop
DESIGN_ANGLE_RATE = 50.0
DEFAULT_LAG = 0.05
LIVE_CHECK_HORIZON = 3600.0            # s of a never-ending straight run checked for room to drive

# key: (offline default, live default). None where the default depends on other options (see build).
DEFAULTS = {
    "scene": ("room", "room"), "mount": (None, None), "config": (None, None),
    "duration": (40.0, 0.0), "seed": (DEFAULT_SEED, DEFAULT_SEED), "t0": (DEFAULT_T0, None),
    "speed": (30.0, 30.0), "limits": ([-90.0, 90.0], [-90.0, 90.0]), "profile": ("triangle", "triangle"),
    "dwell": (0.0, 0.0), "phase": (0.0, 0.0), "lag": (None, None), "shaft_jitter": (0.05, 0.05),
    "angle_rate": (None, None), "angle_stamp_jitter": (0.0, 0.0), "range_noise": (0.010, 0.010),
    "scan_stamp": ("end", "start"), "frame_id": ("laser", "laser"), "format": ("design", "design"),
    "motion": ("none", "none"), "drive_speed": (None, None), "yaw_rate": (None, None), "radius": (None, None),
    "stop_and_go": (None, None), "stop_and_go_path": (None, None), "start": ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
    "base_to_sweep": (list(DEFAULT_BASE_TO_SWEEP), list(DEFAULT_BASE_TO_SWEEP)),
    "clearance": (DEFAULT_CLEARANCE, DEFAULT_CLEARANCE), "odom_rate": (None, None), "odom_latency": (None, None),
    "odom_noise": (None, None), "odom_tf": (False, False),
}
# A model's or robot_motion's parameter name, as the start of its error message, and the flag to name instead.
_FLAGS = (("limits", "--limits"), ("speed", "--speed"), ("dwell", "--dwell"), ("phase", "--phase"),
          ("lag", "--lag"), ("shaft_jitter", "--shaft-jitter"), ("stamp_jitter", "--angle-stamp-jitter"),
          ("rate", "--angle-rate"), ("range_noise", "--range-noise"), ("drive_speed", "--drive-speed"),
          ("yaw_rate", "--yaw-rate"), ("radius", "--radius"), ("stop_and_go", "--stop-and-go"),
          ("start", "--start"), ("base_to_sweep", "--base-to-sweep"), ("odom_rate", "--odom-rate"),
          ("odom_latency", "--odom-latency"), ("odom_noise", "--odom-noise"))


class SimOptionError(ValueError):
    """Options that cannot be simulated; the message names the flag and the problem."""


def _flag(key):
    return "--" + key.replace("_", "-")


def add_arguments(parser, live=False):
    """Add every shared simulator flag to ``parser``. Each defaults to None (resolve fills in the default), so
    the live node can tell a flag given from one left to its private parameter."""
    which = 1 if live else 0

    def default(key):
        return DEFAULTS[key][which]

    add = parser.add_argument
    add("--scene", metavar="NAME|FILE",
        help="bundled scene name (config/scenes/NAME.yaml) or a scene YAML file (default room)")
    add("--mount", choices=PRESETS, help="mount preset (default: the config's mount, else perpendicular)")
    add("--config", metavar="FILE.yaml",
        help="configuration keys (DESIGN.md) describing the simulated rig: mount, servo_axis, mount_xyz, mount_rpy, "
             "servo_zero, servo_direction, servo_lag, frame_id (the sweep base frame's name); the reconstruction's "
             "keys are checked and otherwise ignored")
    add("--duration", type=float, metavar="S",
        help="seconds to run (default 0: until shut down)" if live else "seconds to record (default 40)")
    add("--seed", type=int, help="random seed: same seed, same data (default %d)" % DEFAULT_SEED)
    add("--t0", type=float, metavar="EPOCH",
        help="stamp of the first beam (default: now; an earlier one makes a restarted simulator jump back in time)"
        if live else "time of the first beam (default %r)" % DEFAULT_T0)
    add("--speed", type=float, metavar="DEG_S", help="mean servo speed (default 30)")
    add("--limits", type=float, nargs=2, metavar=("MIN", "MAX"),
        help="servo limits in degrees, 0 = centre of the sweep (default -90 90)")
    add("--profile", choices=PROFILES, help="servo motion profile (default triangle)")
    add("--dwell", type=float, metavar="S", help="pause at each limit (default 0)")
    add("--phase", type=float, metavar="FRACTION",
        help="fraction of the servo cycle done at t0 (default 0: starting up from MIN)")
    add("--lag", type=float, metavar="S", help="time by which the shaft trails its reported angle (default: the "
        "config's servo_lag if it sets one, else %g)" % DEFAULT_LAG)
    add("--shaft-jitter", type=float, metavar="DEG",
        help="σ of the shaft's random deviation from its lagged command (default 0.05)")
    add("--angle-rate", type=float, metavar="HZ", help="servo angle messages per second (default %g%s)" % (
        DESIGN_ANGLE_RATE, "" if live else ", or %g with --format student" % STUDENT_ANGLE_RATE))
    add("--angle-stamp-jitter", type=float, metavar="S", help="σ of the angle messages' stamp jitter (default 0)")
    add("--range-noise", type=float, metavar="M", help="σ of the range noise (default 0.01)")
    add("--scan-stamp", choices=("start", "end"),
        help="stamp scans at their first beam (start, as ld19_driver) or at the end of the revolution (end, as "
             "the manufacturer's driver) (default %s)" % default("scan_stamp"))
    add("--frame-id", metavar="FRAME", help="frame of the scans (default laser)")
    motion = parser.add_argument_group(
        "robot motion", "The rig rides a robot base: odom -> base_link on /tf (the odometry), base_link -> sweep "
        "base on /tf_static, every beam cast from the robot's true pose at its own time. The scene's frame is the "
        "world, which is odom with exact odometry.")
    add = motion.add_argument
    add("--motion", choices=MOTIONS,
        help="none (standing: no TF, the rig's frame is the scene's), circle, straight (along x), spin (in "
             "place), stop-and-go (the circle, or with --stop-and-go-path straight a line, with pauses) "
             "(default none)")
    add("--drive-speed", type=float, metavar="M_S",
        help="speed of circle, straight and stop-and-go (default %g)" % DEFAULT_DRIVE_SPEED)
    add("--yaw-rate", type=float, metavar="DEG_S", help="turn rate of circle and stop-and-go (default %g; "
        "positive turns left) and spin (default %g)" % (DEFAULT_YAW_RATE["circle"], DEFAULT_YAW_RATE["spin"]))
    add("--radius", type=float, metavar="M", help="circle radius instead of --yaw-rate (positive turns left)")
    add("--stop-and-go", type=float, nargs=2, metavar=("GO", "STOP"),
        help="stop-and-go: seconds moving (including speeding up and slowing down, 0.25 s each), then seconds "
             "standing (default %g %g)" % DEFAULT_STOP_AND_GO)
    add("--stop-and-go-path", choices=STOP_AND_GO_PATHS, help="the path stop-and-go follows (default circle)")
    add("--start", type=float, nargs=3, metavar=("X", "Y", "YAW"),
        help="pose of the sweep base frame in the scene at t0, m and degrees (default 0 0 0: the scene's origin, "
             "where the standing rig is)")
    add("--base-to-sweep", type=float, nargs=4, metavar=("X", "Y", "Z", "YAW"),
        help="pose of the sweep base frame in base_link, m and degrees (default %g %g %g %g: a little forward "
             "of the base's centre, at the laser's height above the floor)" % DEFAULT_BASE_TO_SWEEP)
    add("--clearance", type=float, metavar="M", help="distance the robot (the column from base_link up to the "
        "rig) keeps from every solid and inside the room's walls; a path closer is refused (default %g)"
        % DEFAULT_CLEARANCE)
    add("--odom-rate", type=float, metavar="HZ", help="odom -> base_link samples per second (default %g)"
        % DEFAULT_ODOM_RATE)
    add("--odom-latency", type=float, metavar="S", help="odometry stamped late: the sample stamped t holds the "
        "true pose at t - S (default 0)")
    add("--odom-noise", type=float, nargs=2, metavar=("XY_M", "YAW_DEG"), help="odometry drift: a random walk "
        "in x, y and yaw with these σ per √s (default 0 0: exact)")
    add("--odom-tf", action="store_true", default=None,
        help="write (publish) the TF frames even with --motion none")


def resolve(args, live=False, get_param=None, overrides=None):
    """Every option's value: ``overrides`` (tool-only options such as ``format``), else the flag, else the
    private parameter ``~key`` (live node: ``get_param``), else the default. Also returns which were given."""
    which = 1 if live else 0
    options, given = {}, set()
    for key, defaults in DEFAULTS.items():
        value = (overrides or {}).get(key, getattr(args, key, None))
        if get_param is not None and key not in (overrides or {}):
            # Asked even when a flag wins: the node then knows it as one of its parameters (nodes.params).
            param = get_param("~" + key, None)
            value = param if value is None else value
        if value is not None:
            given.add(key)
        options[key] = defaults[which] if value is None else value
    options["_given"] = given
    return options


class SimSetup(NamedTuple):
    """Everything a simulator run needs, built from its options."""
    options: dict
    scene: object
    mount: object
    config: dict          # the rig's configuration (keys of lidar_sweep.config), validated
    servo: ServoModel
    ld19: Ld19Model
    base: RobotBase
    odometry: Odometry
    simulator: RigSimulator

    @property
    def writes_tf(self):
        """True when odom -> base_link and base_link -> sweep base are written (published)."""
        return self.base.moves or bool(self.options["odom_tf"])

    def start_at(self, t0):
        """Make ``t0`` the time at which the servo starts its sweep and the robot its path (the live node only
        knows it once the ROS clock runs)."""
        self.options["t0"] = t0
        self.servo.t_ref = t0
        self.base.t_start = t0


def _number(options, key, low=-math.inf, high=math.inf):
    value = options[key]
    if isinstance(value, str):        # a private parameter given as a string
        try:
            value = float(value)
        except ValueError:
            pass
    try:
        return sweep_config.finite_number(_flag(key), value, low, high)
    except sweep_config.ConfigError as error:
        raise SimOptionError(str(error))


def _numbers(options, key, count):
    value = options[key]
    if not isinstance(value, (list, tuple)) or len(value) != count:
        raise SimOptionError("%s must be %d numbers, not %r" % (_flag(key), count, value))
    return [_number({key: v}, key) for v in value]


def _choice(options, key, choices):
    if options[key] not in choices:
        raise SimOptionError("%s must be one of %s, not %r" % (_flag(key), "|".join(choices), options[key]))
    return options[key]


def _named(error):
    """A model's ValueError with the flag named instead of the model's parameter."""
    message = str(error)
    for setting, flag in _FLAGS:
        if message.startswith(setting + " "):
            return flag + message[len(setting):]
    return message


def _check_motion_flags(options, kind):
    """Refuse motion flags that the chosen motion would ignore (a silently unused flag misleads)."""
    given = options["_given"]
    path = options["stop_and_go_path"] or "circle"
    path = path if kind == "stop-and-go" else kind
    uses = {"drive_speed": path in ("circle", "straight"), "yaw_rate": path in ("circle", "spin"),
            "radius": path == "circle", "stop_and_go": kind == "stop-and-go",
            "stop_and_go_path": kind == "stop-and-go"}
    for key, used in uses.items():
        if key in given and not used:
            raise SimOptionError("%s is not used by --motion %s%s" % (
                _flag(key), kind, " along a straight path" if kind == "stop-and-go" else ""))
    if "radius" in given and "yaw_rate" in given:
        raise SimOptionError("--radius and --yaw-rate both given: a circle's yaw rate is its speed / radius, "
                             "give one of them")


def build(options, live=False):
    """A SimSetup from resolved options; SimOptionError names the problem."""
    duration = _number(options, "duration")
    if live:
        if duration != 0 and not 0.2 <= duration <= 1e6:
            raise SimOptionError("--duration must be 0 (run until shut down) or from 0.2 s (two LD19 "
                                 "revolutions) on, not %g" % duration)
    elif not 0.2 <= duration <= 24 * 3600:
        raise SimOptionError("--duration must be from 0.2 s (two LD19 revolutions) to a day, not %g" % duration)
    t0 = options["t0"]
    if t0 is not None:
        t0 = _number(options, "t0")
        if not 0 <= t0 < 4e9:
            raise SimOptionError("--t0 must be a time in seconds since 1970 (0 to 4e9), not %g" % t0)
    seed = options["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SimOptionError("--seed must be a non-negative integer, not %r" % (seed,))
    fmt = _choice(options, "format", FORMATS)
    limits = _numbers(options, "limits", 2)
    if fmt == "student" and (limits[0] < -90 or limits[1] > 90):
        raise SimOptionError("--format student reports whole degrees 0-180 (90 = centre): --limits must lie "
                             "within -90 90, not %g %g" % (limits[0], limits[1]))
    _choice(options, "scan_stamp", ("start", "end"))
    _choice(options, "profile", PROFILES)
    try:
        options["frame_id"] = sweep_config.frame_name("--frame-id", options["frame_id"])
    except sweep_config.ConfigError as error:
        raise SimOptionError(str(error))
    try:
        scene = load_scene(options["scene"])
    except ValueError as error:
        raise SimOptionError(str(error))
    try:
        overrides = dict(sweep_config.load_yaml(options["config"])) if options["config"] else {}
        if options["mount"] is not None:
            overrides["mount"] = options["mount"]
        config = sweep_config.validate(overrides)
        mount = mount_from_config(config)
    except ValueError as error:       # ConfigError is a ValueError
        raise SimOptionError(str(error))
    if options["lag"] is not None:
        lag = _number(options, "lag")
    else:
        lag = config["servo_lag"] if "servo_lag" in overrides else DEFAULT_LAG
    rate = options["angle_rate"]
    if rate is None:
        rate = STUDENT_ANGLE_RATE if fmt == "student" else DESIGN_ANGLE_RATE
    kind = _choice(options, "motion", MOTIONS)
    _check_motion_flags(options, kind)
    odom_keys = sorted(k for k in ("odom_rate", "odom_latency", "odom_noise") if k in options["_given"])
    if odom_keys and kind == "none" and not options["odom_tf"]:
        raise SimOptionError("%s is for the odometry, written only with --motion or --odom-tf" % _flag(odom_keys[0]))
    t_ref = DEFAULT_T0 if t0 is None else t0
    try:
        servo = ServoModel(limits=tuple(limits), speed=_number(options, "speed"), profile=options["profile"],
                           dwell=_number(options, "dwell"), phase=_number(options, "phase"),
                           lag=lag,
                           shaft_jitter=_number(options, "shaft_jitter"), rate=float(rate),
                           stamp_jitter=_number(options, "angle_stamp_jitter"), t_ref=t_ref)
        ld19 = Ld19Model(range_noise=_number(options, "range_noise"))
        base = RobotBase(
            kind=kind,
            drive_speed=DEFAULT_DRIVE_SPEED if options["drive_speed"] is None else _number(options, "drive_speed"),
            yaw_rate=None if options["yaw_rate"] is None else _number(options, "yaw_rate"),
            radius=None if options["radius"] is None else _number(options, "radius"),
            stop_and_go=DEFAULT_STOP_AND_GO if options["stop_and_go"] is None else _numbers(options, "stop_and_go", 2),
            stop_and_go_path=options["stop_and_go_path"] or "circle",
            start=_numbers(options, "start", 3), base_to_sweep=_numbers(options, "base_to_sweep", 4), t_start=t_ref)
        noise = [0.0, 0.0] if options["odom_noise"] is None else _numbers(options, "odom_noise", 2)
        odometry = Odometry(base, rate=DEFAULT_ODOM_RATE if options["odom_rate"] is None else _number(
                                options, "odom_rate"),
                            latency=0.0 if options["odom_latency"] is None else _number(options, "odom_latency"),
                            noise_xy=noise[0], noise_yaw=noise[1], seed=seed)
        simulator = RigSimulator(scene, mount, ld19, servo, seed=seed, base=base)
    except (TypeError, ValueError) as error:
        raise SimOptionError(_named(error))
    clearance = _number(options, "clearance", 0.0, 10.0)
    rooms = [solid for solid in scene.solids if solid["type"] == "room"]
    if base.places_sweep_base_at_origin and rooms and not any(
            all(low <= 0.0 <= high for low, high in zip(room["min"], room["max"])) for room in rooms):
        # The standing rig is at the origin: outside every room it would see nothing (a recording of no point).
        raise SimOptionError("scene %r: the rig stands at the origin, outside its room%s %s; a scene for a standing "
                             "rig has the origin inside a room (or give --start and --motion)"
                             % (scene.name, "s" if len(rooms) > 1 else "",
                                ", ".join(repr(room.get("name", "room")) for room in rooms)))
    if not base.places_sweep_base_at_origin:
        # The whole time the pose is needed: TF starts a step early and ends at or after the last beam, late
        # odometry looks back by its latency.
        horizon = duration if duration > 0 else (base.period() or LIVE_CHECK_HORIZON)
        step = 1.0 / odometry.rate
        problem = base.clearance_problem(scene, t_ref - odometry.latency - step, t_ref + horizon + step, clearance)
        if problem:
            raise SimOptionError("--motion %s in scene %r: %s; choose another --start, path, --duration or "
                                 "--scene" % (kind, scene.name, problem))
    return SimSetup(options=options, scene=scene, mount=mount, config=config, servo=servo, ld19=ld19, base=base,
                    odometry=odometry, simulator=simulator)


__all__ = ("DEFAULTS", "FORMATS", "STUDENT_ANGLE_RATE", "SimOptionError", "SimSetup", "add_arguments", "build",
           "resolve")
