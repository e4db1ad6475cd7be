"""The command-line options every tool that reads a sweep recording shares (bag_to_cloud, calibrate_sweep):
one definition, so their names, defaults and help agree."""
# geometry.PRESETS, named here so that building a parser (and --help) does not import NumPy
# (test_outputs checks that the two agree); lidar_sweep.config is imported where it is used, for the same reason.
MOUNTS = ("perpendicular", "parallel")


def add_recording_arguments(parser, config_help):
    """IN.bag, --mount, --config, --scan-topic, --angle-topic, --angle-units, --scan-stamp."""
    parser.add_argument("bag", metavar="IN.bag", help="rosbag v2 recording (LaserScan and servo angle topics)")
    parser.add_argument("--mount", choices=MOUNTS, help="mount preset (default: from --config, else "
                        "perpendicular)")
    parser.add_argument("--config", metavar="FILE.yaml", help=config_help)
    parser.add_argument("--scan-topic", default="/scan", help="LaserScan topic (default %(default)s)")
    parser.add_argument("--angle-topic", default="/servo/angle", help="servo angle topic (default "
                        "%(default)s): lidar_sweep/ServoAngle, or std_msgs/UInt16|Float32|Float64")
    parser.add_argument("--angle-units", choices=("deg", "rad"), help="units of the angle values (default: "
                        "rad for ServoAngle, deg for the unstamped std_msgs types)")
    parser.add_argument("--scan-stamp", choices=("start", "end"), help="what a scan's header.stamp marks: its "
                        "first beam (start, as ld19_driver stamps) or the end of the revolution (end, as the "
                        "manufacturer's driver stamps); default from --config, else start")
    parser.add_argument("--beam-order", choices=("forward", "reverse"), help="forward: time_increment's sign "
                        "gives the order of measurement; reverse: the beams are listed against it although "
                        "time_increment is positive (ldlidar_stl_ros, rplidar_ros); default from --config, "
                        "else forward")


def configuration_from(args, flags):
    """(validated configuration, the overrides it came from): the --config file, then the flags named in
    ``flags`` ({config key: value or None}) and the shared ones, where given."""
    from lidar_sweep import config as configuration
    overrides = {}
    if args.config:
        overrides.update(configuration.load_yaml(args.config))
    shared = {"mount": args.mount, "scan_stamp": args.scan_stamp, "angle_units": args.angle_units,
              "beam_order": args.beam_order}
    for key, value in list(shared.items()) + list(flags.items()):
        if value is not None:
            overrides[key] = value
    return configuration.validate(overrides), overrides
