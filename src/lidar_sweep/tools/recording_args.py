"""The command-line options every tool that reads a sweep recording shares (bag_to_cloud, calibrate_sweep):
one definition, so their names, defaults and help agree."""
# geometry.PRESETS and clocks.STAMPS_MODES, named here so that building a parser (and --help) does not import
# NumPy (test_outputs checks that they agree); the package modules are imported where they are used.
MOUNTS = ("perpendicular", "parallel")
STAMPS_MODES = ("auto", "header", "receive")


class InputError(Exception):
    """Bad arguments or unusable input: printed as one line, exit status 2 (every tool that reads a recording)."""


def add_recording_arguments(parser, config_help):
    """IN.bag, --mount, --config, the topics and angle sources, --angle-units, --scan-stamp, --beam-order,
    --stamps, --max-angle-gap."""
    parser.add_argument("bag", metavar="IN", help="the recording: a rosbag v2 file (.bag) or a ROS 2 rosbag2 "
                        "folder (metadata.yaml with .db3 or .mcap files)")
    parser.add_argument("--mount", choices=MOUNTS, help="mount preset (default: from --config, else "
                        "perpendicular)")
    parser.add_argument("--config", metavar="FILE.yaml", help=config_help)
    parser.add_argument("--scan-topic", default="/scan", help="LaserScan topic (default %(default)s)")
    parser.add_argument("--scan-field", metavar="PATH", help="the LaserScan inside the scan topic's messages "
                        "when it is another type (e.g. laserScan)")
    parser.add_argument("--angle-topic", default="/servo/angle", help="servo angle topic (default "
                        "%(default)s): lidar_sweep/ServoAngle, a std_msgs number (Int8 ... UInt64, Float32, "
                        "Float64), sensor_msgs/JointState (--angle-joint), dynamixel_msgs/JointState, or any "
                        "message with --angle-field")
    parser.add_argument("--angle-field", metavar="PATH", help="the angle as a field of the angle topic's "
                        "messages, by path (e.g. stepAngle, position[0], current_pos); its time is the "
                        "nearest header stamp above it, else the receive time")
    parser.add_argument("--angle-joint", metavar="NAME", help="the servo's joint in a sensor_msgs/JointState "
                        "angle topic")
    parser.add_argument("--angle-from-tf", nargs=2, metavar=("PARENT", "CHILD"), help="the angle from TF "
                        "(/tf, /tf_static): the rotation of CHILD about the servo axis in PARENT")
    parser.add_argument("--angle-units", choices=("deg", "rad"), help="units of the angle values (default: "
                        "deg for the std_msgs numbers, rad for everything else)")
    parser.add_argument("--scan-stamp", choices=("start", "end"), help="what a scan's header.stamp marks: its "
                        "first beam (start, as ld19_driver stamps) or the end of the revolution (end, as the "
                        "manufacturer's driver stamps); default from --config, else start")
    parser.add_argument("--beam-order", choices=("forward", "reverse"), help="forward: time_increment's sign "
                        "gives the order of measurement; reverse: the beams are listed against it although "
                        "time_increment is positive (ldlidar_stl_ros, rplidar_ros); default from --config, "
                        "else forward")
    parser.add_argument("--stamps", choices=STAMPS_MODES, help="header: the header stamps; receive: "
                        "each topic's stamps mapped onto the recording's receive clock; auto: receive when the "
                        "topics' stamps plainly come from different clocks (default from --config, else auto)")
    parser.add_argument("--max-angle-gap", type=float, metavar="SECONDS", help="widest gap between angle "
                        "samples a beam may be placed across (default from --config, else 0.2)")


def configuration_from(args, flags):
    """(validated configuration, the overrides it came from): the --config file, then the flags named in
    ``flags`` ({config key: value or None}) and the shared ones, where given."""
    from lidar_sweep import config as configuration
    overrides = {}
    if args.config:
        overrides.update(configuration.load_yaml(args.config))
    shared = {"mount": args.mount, "scan_stamp": args.scan_stamp, "angle_units": args.angle_units,
              "max_angle_gap": args.max_angle_gap, "beam_order": args.beam_order, "stamps": args.stamps}
    for key, value in list(shared.items()) + list(flags.items()):
        if value is not None:
            overrides[key] = value
    return configuration.validate(overrides), overrides


def open_recording(args, config):
    """The bagread.SweepRecording the flags describe. Raises bagread.BagError."""
    from lidar_sweep import bagread
    from lidar_sweep.geometry import mount_from_config
    if args.angle_from_tf and (args.angle_field or args.angle_joint):
        raise bagread.BagError("--angle-from-tf takes the angle from TF: it cannot be combined with "
                               "--angle-field or --angle-joint")
    return bagread.SweepRecording(
        args.bag, args.scan_topic, args.angle_topic, config["angle_units"], scan_field=args.scan_field,
        angle_field=args.angle_field, angle_joint=args.angle_joint, angle_from_tf=args.angle_from_tf,
        servo_axis=mount_from_config(config).axis, stamps=config["stamps"], scan_stamp=config["scan_stamp"],
        beam_order=config["beam_order"])
