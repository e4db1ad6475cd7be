"""calibrate_sweep: estimate servo lag, servo zero and the laser's mounting offset and tilt from an ordinary
recording, and write them as a configuration YAML (the keys of DESIGN.md, Configuration keys).

    rosrun lidar_sweep calibrate_sweep IN.bag --mount perpendicular|parallel [--config start.yaml] -o cal.yaml

The estimation is lidar_sweep.calibration; the bag is read once by lidar_sweep.bagread.
Exit status 0 on success, 2 on bad arguments or unreadable input, with one message on stderr.
"""
import argparse
import math
import os
import sys
import time

import numpy as np

from lidar_sweep import bagread, calibration
from lidar_sweep import config as configuration
from lidar_sweep.cloud_io import OutputError, check_distinct, check_output_path, interrupt_on_signals, stage_text
from lidar_sweep.timing import ScanBatch
from lidar_sweep.tools.recording_args import InputError, add_recording_arguments, configuration_from, open_recording

EXIT_OK, EXIT_BAD_INPUT = 0, 2

EPILOG = """\
What is estimated. The servo lag always (it is what makes the forward and the backward passes disagree). Then,
with --estimate auto (the default), the laser's offset across the servo axis (two components: in the scan
plane, and along its normal), the beam plane's tilt against the axis and the bearing offset (the scan turned
within its plane): each is kept at its starting value, with a warning, when its uncertainty shows the
recording does not constrain it (too few sweeps, too few planar surfaces): one sigma above 2 ms (lag), 3 mm
(offsets) or 0.2 deg (tilts).

How. The bag is read once; every estimate re-projects its beams through the package's one geometry and
timing. Residuals: each sampled forward-pass point against the local plane of the backward passes' points
around it and vice versa (SciPy cKDTree neighbourhoods, PCA normals), and every sampled point of the large
planes (walls, floor, ceiling: Open3D RANSAC) against the plane refitted to them; scipy least_squares over the
parameters, correspondences renewed between solves, outliers trimmed at three robust sigmas.

Not observable. A rotation of the whole cloud about the servo axis (the servo zero, or a mounting yaw about
the axis) and a shift along the axis leave every sweep consistent with every other, so no recording can
tell them. The servo zero is kept as given unless --servo-zero-from names an external reference:
sweep-centre (the middle of the reported sweep is the base frame's zero, DESIGN.md's "0 = centre of the
sweep") or level-floor (the floor is horizontal in the sweep base frame; this constrains the zero only when
the servo axis is horizontal, i.e. the parallel mount).

Uncertainties are one sigma: the formal covariance s^2 (J^T J)^-1 of the point-to-plane least squares at the
solution (J by finite differences, s^2 the residual variance), times 3 because neighbouring residuals share
points and are not independent (on simulated recordings the errors stay within these sigmas).

Exit status: 0 success (also when a parameter had to be kept: see the warnings), 2 bad arguments or
unreadable input."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(EXIT_BAD_INPUT, "%s: error: %s (see --help)\n" % (self.prog, message))


def build_parser():
    parser = _Parser(prog="calibrate_sweep", formatter_class=argparse.RawDescriptionHelpFormatter,
                     description="Estimate the servo lag, servo zero and the laser's mounting offset and tilt "
                                 "of a swept 2D LiDAR from an ordinary recording (any room with some flat "
                                 "surfaces, a few sweeps), and write them as configuration keys that "
                                 "bag_to_cloud --config and the sweep_assembler node load.",
                     epilog=EPILOG)
    add_recording_arguments(parser, "starting configuration (mount, servo_lag, mount_xyz, mount_rpy, "
                                    "scan_stamp, ...); flags override it. A wrong scan_stamp is absorbed by the "
                                    "lag (by one revolution's time)")
    parser.add_argument("-o", "--output", metavar="OUT.yaml", required=True, help="calibrated configuration "
                        "to write (the starting configuration with the estimates)")
    parser.add_argument("--estimate", default="auto", metavar="auto|lag|NAMES",
                        help="what to estimate besides the lag: auto (every mount parameter the recording "
                             "constrains), lag (the lag only), or a comma list of offset_radial, "
                             "offset_normal, plane_tilt, bearing_offset (or offset, tilt for both of a kind)")
    parser.add_argument("--servo-zero-from", choices=("keep", "sweep-centre", "level-floor"), default="keep",
                        help="external reference for the servo zero (default keep: not observable otherwise)")
    parser.add_argument("--lag-range", type=float, nargs=2, default=(-0.1, 0.4), metavar=("MIN", "MAX"),
                        help="seconds searched for the lag before refining (default -0.1 0.4)")
    parser.add_argument("--seed", type=_seed, default=0, help="random seed of the point sampling, 0 to 2147483647 "
                        "(default 0)")
    parser.add_argument("--quiet", action="store_true", help="print only warnings")
    parser.add_argument("--verbose", action="store_true", help="print each solver step")
    return parser


def parse_estimate(text):
    text = text.strip()
    if text in ("auto", "lag"):
        return text
    names = []
    aliases = {"offset": ["offset_radial", "offset_normal"], "tilt": ["plane_tilt", "bearing_offset"],
               "offsets": ["offset_radial", "offset_normal"]}
    for item in text.split(","):
        item = item.strip()
        if item in aliases:
            names += aliases[item]
        elif item in calibration.MOUNT_PARAMETERS:
            names.append(item)
        elif item == "auto":
            raise InputError("--estimate: auto stands alone (it chooses the parameters), not in a list: %r" % text)
        elif item != "lag":
            raise InputError("--estimate: unknown parameter %r (auto, lag, or a comma list of %s)"
                             % (item, ", ".join(calibration.MOUNT_PARAMETERS + ("offset", "tilt"))))
    return tuple(dict.fromkeys(names))


def read_recording(args, config):
    """The Recording the flags name (read once, chunk by chunk), whether its angles are stamped, and their
    units. Raises InputError or bagread.BagError."""
    path, scan_topic, angle_topic = args.bag, args.scan_topic, args.angle_topic
    batches, times, values = [], [], []
    with open_recording(args, config) as sweep:
        for chunk in sweep.chunks():
            times.append(chunk.angle_times)
            values.append(chunk.angles)
            batches.append(chunk.scans.batch)
        stamped, units = sweep.angle_stamped, sweep.units
    batch = ScanBatch.concatenate(batches)
    if batch.size == 0:
        raise InputError("%s: no usable LaserScan on %s" % (path, scan_topic))
    angle_times = np.concatenate(times) if times else np.zeros(0)
    if angle_times.size < 2:
        raise InputError("%s: fewer than two servo angle messages on %s" % (path, angle_topic))
    angle_values = np.concatenate(values)
    recording = calibration.Recording(batch, angle_times, angle_values, config)
    if recording.size == 0:
        raise InputError("%s: no valid range in any scan" % path)
    return recording, stamped, units, (batch, angle_times, angle_values)


# The better beam order's best forward/backward disagreement must beat the other's by this factor to count.
BEAM_ORDER_MARGIN = 1.1


# Where no pass runs opposite another over the same surfaces, there is nothing to measure the lag's effect by.
CONSISTENCY_NOT_MEASURED = "not measured (no points of opposite passes to compare)"


def _seed(text):
    """--seed: a whole number that both NumPy's and Open3D's generators take (Open3D's is a C int)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError("must be a whole number, not %r" % text)
    if not 0 <= value < 1 << 31:
        raise argparse.ArgumentTypeError("must be 0 to 2147483647, not %s" % text)
    return value


def detect_beam_order(data, config, lag_range, seed=0):
    """(order or None, one line saying what was found): runs the lag profile under both beam orders (a wrong
    order makes forward and backward passes disagree whatever the lag, as every beam's time is mirrored inside
    its revolution) and names the order that fits, or None where the recording cannot tell them apart (no
    scan with a positive time_increment, too little sweeping) or they fit alike."""
    batch, angle_times, angle_values = data
    if not np.any(batch.time_increment > 0):
        return None, "beam order: not checked (time_increment is negative or 0: the sign gives the order)"
    fits = {}
    for order in ("forward", "reverse"):
        trial = configuration.validate(dict(config, beam_order=order))
        try:
            calibrator = calibration.Calibrator(calibration.Recording(batch, angle_times, angle_values, trial),
                                                trial, work_beams=60000, seed=seed, lag_range=lag_range)
            rig = calibration.rig_of_config(trial)
            lag, _, _ = calibrator.coarse_lag(rig, lag_range, 0.02)
            if lag is None:
                return None, "beam order: cannot tell (the passes do not overlap)"
            metrics = calibrator.metrics(calibration.Rig(lag, rig.mount))
        except calibration.CalibrationError:
            return None, "beam order: cannot tell (too little to compare)"
        # At each order's best lag: how well the passes agree (median, robust) and the planes are flat.
        fits[order] = (metrics.consistency_median, metrics.planarity_rms, lag)
    figures = ", ".join("%s %.2f mm pass disagreement (median), %.2f mm planarity at lag %.0f ms" % (
        order, 1e3 * fit[0], 1e3 * fit[1], 1e3 * fit[2]) for order, fit in fits.items())
    score = {order: fit[0] for order, fit in fits.items()}
    if not all(math.isfinite(v) for v in score.values()):
        return None, "beam order: cannot tell (%s)" % figures
    fits = score
    better = min(fits, key=fits.get)
    other = "reverse" if better == "forward" else "forward"
    if fits[other] < BEAM_ORDER_MARGIN * fits[better]:
        return None, "beam order: cannot tell (%s)" % figures
    return better, "beam order: %s fits (%s)" % (better, figures)


# YAML keys written, in this order; the rest of the starting configuration follows unchanged.
CALIBRATED_KEYS = ("mount", "servo_axis", "servo_direction", "servo_lag", "servo_zero", "mount_xyz",
                   "mount_rpy", "scan_stamp", "beam_order")


def yaml_text(result, config, overrides, args, recording):
    """The output file: the configuration keys with comments saying what was estimated and how."""
    import yaml

    lines = ["# calibrate_sweep of %s (%s mount). Load with bag_to_cloud --config or rosparam load." % (
        os.path.basename(args.bag), config["mount"])]
    for estimate in result.estimates:
        if estimate.estimated:
            lines.append("#   %-15s %s +/- %s (one sigma)" % (
                estimate.name, calibration.format_value(estimate.name, estimate.value),
                calibration.format_sigma(estimate.name, estimate.sigma)))
        else:
            lines.append("#   %-15s not estimated (%s)" % (estimate.name, estimate.note or "kept"))
    zero = result.zero
    lines.append("#   servo_zero      %s" % (
        "%.4f deg (%s%s)" % (math.degrees(zero.value), zero.note,
                             ", +/- %.4f deg" % math.degrees(zero.sigma) if zero.sigma else "")
        if zero.estimated else "%s (see --servo-zero-from)" % zero.note))
    lines.append("# The offset along the servo axis and any rotation about it cannot be seen in a recording "
                 "(they move the whole cloud): kept from the start configuration.")
    for warning in result.warnings:
        lines.append("# warning: %s" % warning)
    lines.append("# forward/backward consistency %s; %s" % (
        "%.2f -> %.2f mm RMS" % (1e3 * result.before.consistency_rms, 1e3 * result.after.consistency_rms)
        if result.after.consistency_count else CONSISTENCY_NOT_MEASURED,
        "large-plane RMS %.2f -> %.2f mm" % (1e3 * result.before.planarity_rms, 1e3 * result.after.planarity_rms)
        if result.after.plane_count else "no large plane found"))
    calibrated = result.config
    data = {}
    for key in CALIBRATED_KEYS:
        if key == "servo_axis" and calibrated.get(key) is None:
            continue
        data[key] = calibrated[key]
    for key, value in overrides.items():
        if key not in data:
            data[key] = value
    text = "\n".join(lines) + "\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    return text


def report_lines(result, recording, elapsed):
    lines = ["calibrate_sweep: %d scans, %d valid beams, %d reversals, %.1f s" % (
        recording.scan_count, recording.size, recording.reversals.size,
        float(recording.times.max() - recording.times.min()))]
    for estimate in result.estimates:
        label = "%-15s" % estimate.name
        if estimate.estimated:
            lines.append("  %s %s +/- %s" % (label, calibration.format_value(estimate.name, estimate.value),
                                             calibration.format_sigma(estimate.name, estimate.sigma)))
        else:
            lines.append("  %s %s (not estimated: %s)" % (label, calibration.format_value(
                estimate.name, estimate.value), estimate.note))
    zero = result.zero
    lines.append("  %-15s %.4f deg (%s%s)" % ("servo_zero", math.degrees(zero.value), zero.note,
                                              ", +/- %.4f deg" % math.degrees(zero.sigma) if zero.sigma else ""))
    b, a = result.before, result.after
    if a.consistency_count:
        lines.append("  forward/backward consistency (RMS point-to-plane, %d points): %.2f mm before, %.2f mm "
                     "after (median %.2f -> %.2f mm)" % (a.consistency_count, 1e3 * b.consistency_rms,
                                                         1e3 * a.consistency_rms, 1e3 * b.consistency_median,
                                                         1e3 * a.consistency_median))
    else:
        lines.append("  forward/backward consistency: %s" % CONSISTENCY_NOT_MEASURED)
    if a.plane_count:
        lines.append("  planarity (RMS to the %d large planes, %d points): %.2f mm before, %.2f mm after" % (
            a.plane_count, a.planarity_count, 1e3 * b.planarity_rms, 1e3 * a.planarity_rms))
    else:
        lines.append("  planarity: no large plane found in the cloud")
    c = result.config
    lines.append("  written: servo_lag %.5f s, servo_zero %.4f deg, mount_xyz [%s] m, mount_rpy [%s] deg" % (
        c["servo_lag"], c["servo_zero"], ", ".join("%.4f" % v for v in c["mount_xyz"]),
        ", ".join("%.3f" % v for v in c["mount_rpy"])))
    for note in result.notes:
        lines.append("  note: %s" % note)
    lines.append("  took %.1f s" % elapsed)
    return lines


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with interrupt_on_signals():    # SIGTERM unwinds as Ctrl-C does; a pending temporary file is removed
        return run(args)


def run(args):
    started = time.perf_counter()
    try:
        estimate = parse_estimate(args.estimate)
        config, overrides = configuration_from(args, {})
        if not args.lag_range[0] < args.lag_range[1] or max(abs(v) for v in args.lag_range) > 1.0:
            raise InputError("--lag-range must be MIN < MAX within -1..1 s, not %g %g" % tuple(args.lag_range))
        if not os.path.exists(args.bag):
            raise InputError("%s: no such file" % args.bag)
        check_output_path(args.output, (".yaml", ".yml"))
        check_distinct([("recording", args.bag)] + ([("--config file", args.config)] if args.config else []),
                       [("-o", args.output)])
        recording, stamped, units, data = read_recording(args, config)
        order, order_note = detect_beam_order(data, config, tuple(args.lag_range), args.seed)
        if order is not None and "beam_order" not in overrides and order != config["beam_order"]:
            # Not set by the user: calibrate (and write) the order that fits.
            config = configuration.validate(dict(config, beam_order=order))
            overrides["beam_order"] = order
            recording = calibration.Recording(*data, config)
            order_note += "; used"
        elif order is not None and order != config["beam_order"]:
            order_note += "; but beam_order %s was given, so kept" % config["beam_order"]
        if not stamped:
            # Unstamped angles: write the units the angles were read in, so the YAML reads them alike.
            overrides["angle_units"] = units
        log = print if args.verbose else None
        result = calibration.calibrate(recording, config, estimate=estimate, zero_mode=args.servo_zero_from,
                                       lag_range=tuple(args.lag_range), seed=args.seed, log=log)
        configuration.validate({k: v for k, v in result.config.items()})   # what loaders will do
        text = yaml_text(result, config, overrides, args, recording)
        written = stage_text(args.output, text).commit()
    except (InputError, configuration.ConfigError, bagread.BagError, OutputError,
            calibration.CalibrationError) as error:
        print("calibrate_sweep: error: %s" % error, file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:
        print("calibrate_sweep: error: cannot write %s: %s" % (args.output, error.strerror or error),
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as error:
        print("calibrate_sweep: interrupted; nothing was written", file=sys.stderr)
        return getattr(error, "exit_status", 130)
    for warning in result.warnings:
        print("calibrate_sweep: warning: %s" % warning, file=sys.stderr)
    if not args.quiet:
        print("\n".join(report_lines(result, recording, time.perf_counter() - started)))
        print("  " + order_note)
        print("  wrote %s%s" % (args.output, " (replaced the existing file)" if written.replaced else ""))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
