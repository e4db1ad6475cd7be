"""bag_to_cloud: a sweep recording (rosbag) in, a 3D point cloud out (DESIGN.md, bag_to_cloud).

    rosrun lidar_sweep bag_to_cloud IN.bag -o OUT.ply [--per-sweep] [--bag-out OUT.bag] [--preview OUT.png]

A thin front end: the bag is read by lidar_sweep.bagread, everything else is lidar_sweep.assembler.
Exit status 0 on success, 2 on bad arguments, unreadable input or an output that cannot be written, with one
message on stderr; 130/143 when interrupted (SIGINT/SIGTERM), leaving no file behind.
"""
import argparse
import contextlib
import os
import sys
import time
from typing import NamedTuple

from lidar_sweep.tools.recording_args import InputError, add_recording_arguments, configuration_from, open_recording

# What needs NumPy or rospy (the reader, the assembler, the writers) is imported in the functions that use it,
# after the arguments are parsed: --help and argument errors answer at Python's start-up speed. Open3D is
# imported only for --preview (the cloud files are written by NumPy).

EXIT_OK, EXIT_BAD_INPUT = 0, 2
# Offline stream settings: how far (s) scans may come out of order in a recording, and how long (s of newer
# scans) a scan waits for angles that may never come (a recording whose angles stop).
REORDER_WINDOW = 1.0
HOLD_TIME = 5.0
# Without --jobs, a rosbag v2 file of this many chunks (of rosbag record's 768 KB) or more is read in a child
# process: below it (bench_scale, bench_offline: a few minutes of recording) the child's start costs about
# what it saves.
CHILD_READER_CHUNKS = 16


def build_parser():
    parser = argparse.ArgumentParser(
        prog="bag_to_cloud",
        description="Turn a recording of a servo-swept 2D LiDAR (LaserScan + servo angle) into a 3D point "
                    "cloud: one merged PLY/PCD file, or one file per sweep pass.",
        epilog="Student-project recordings (servo angle as std_msgs/UInt16 degrees 0-180 with 90 at the "
               "centre, scans from the manufacturer's driver: listed against the turn, stamped at its end): "
               "--beam-order reverse --scan-stamp end --angle-units deg --servo-zero -90 (sweep_sim --format "
               "student lists beams in time order: leave --beam-order out for those). Other drivers' layouts: "
               "see the README's table. Outputs are written under temporary names, "
               "checked and renamed into place at the end: a failure or an interrupt leaves none behind; an "
               "output may not be an input or another output; existing files are replaced (the summary says "
               "so). Exit status: 0 success, 2 bad arguments, unreadable input or an output that cannot be "
               "written, 130/143 interrupted (SIGINT/SIGTERM).")
    add_recording_arguments(parser, "configuration keys as the sweep_assembler node's private parameters "
                                    "(mount, servo_lag, mount_xyz, ...); flags override it")
    parser.add_argument("-o", "--output", metavar="OUT.ply|OUT.pcd", required=True,
                        help="cloud file to write (format by suffix); with --per-sweep the files are numbered "
                             "OUT_000.ply, OUT_001.ply, ..., and numbered files of that pattern beyond this "
                             "run's (left by a longer earlier run) are removed when the new ones are committed")
    parser.add_argument("--servo-lag", type=float, metavar="SECONDS", help="time by which the shaft trails "
                        "its reported angle")
    parser.add_argument("--servo-zero", type=float, metavar="DEG", help="servo zero offset φ0 in degrees")
    parser.add_argument("--fixed-frame", metavar="FRAME", help="move every point into FRAME (e.g. odom) by the "
                        "pose of frame_id at its own beam time, from the recording's /tf and /tf_static "
                        "(a robot that drives while it sweeps); default: off, clouds in frame_id")
    parser.add_argument("--target-frame", metavar="FRAME", help="with --fixed-frame: express each cloud in "
                        "FRAME as it was at the cloud's stamp (default: the fixed frame)")
    parser.add_argument("--voxel", type=float, metavar="METRES", help="voxel downsampling edge (0 = off)")
    parser.add_argument("--per-sweep", action="store_true", help="one file per sweep pass, numbered")
    parser.add_argument("--bag-out", metavar="OUT.bag", help="also write the clouds as PointCloud2 on "
                        "/sweep/cloud to this bag")
    parser.add_argument("--preview", metavar="OUT.png", help="also render a picture of the merged cloud")
    parser.add_argument("--jobs", type=int, choices=(1, 2),
                        help="processes: 2 reads and decodes a rosbag v2 file in a process of its own while "
                             "this one projects and writes (default: 2 for a recording of %d chunks or more, "
                             "about %d MB, where there are two cores; else 1)" % (
                                 CHILD_READER_CHUNKS, CHILD_READER_CHUNKS * 768 // 1024))
    parser.add_argument("--progress", choices=("auto", "always", "never"), default="auto",
                        help="progress bar on stderr (auto: when stderr is a terminal)")
    parser.add_argument("--quiet", action="store_true", help="print no summary")
    return parser


def reader_in_child(jobs, recording):
    """Whether the recording is read in a child process: as --jobs says, else for a long recording on a machine
    of two cores or more (on a short one, starting the process costs about what it saves)."""
    if jobs is not None:
        return jobs > 1
    return (os.cpu_count() or 1) >= 2 and recording.size >= CHILD_READER_CHUNKS


def load_configuration(args):
    return configuration_from(args, {"servo_lag": args.servo_lag, "servo_zero": args.servo_zero,
                                     "voxel_size": args.voxel, "fixed_frame": args.fixed_frame,
                                     "target_frame": args.target_frame})[0]


def per_sweep_path(output, index):
    stem, suffix = os.path.splitext(output)
    return "%s_%03d%s" % (stem, index, suffix)


class PassRecord(NamedTuple):
    """What the summary needs of a pass, without its points (kept for every pass of a long recording)."""
    index: int
    complete: bool
    first: float
    last: float
    points: int


def pass_record(sweep_pass, cloud):
    """The record of a pass whose points were written as ``cloud``."""
    return PassRecord(sweep_pass.index, sweep_pass.complete, float(cloud.times.min()), float(cloud.times.max()),
                      cloud.size)


class Outputs:
    """Everything bag_to_cloud writes, staged under temporary names (each checked as it is written) and
    committed together at the end, so a failure or an interrupt leaves no file half-written and no partial set
    of per-sweep files. Per-sweep files are written as their passes come: memory stays that of one pass."""

    def __init__(self, args, voxel_size):
        from lidar_sweep.filters import VoxelGrid
        self.args = args
        self.voxel_size = voxel_size
        self.staged = []       # AtomicPath objects to commit
        self.merged = []       # clouds for the preview (kept only when one is asked for)
        self.stream = None     # the merged file, written as passes come (no voxels)
        # With voxels the merged cloud is reduced as passes come, so memory follows the output's size. The
        # grid is fed each pass's raw points, so a voxel's point is the centroid of all its points (averaging
        # the passes' own centroids would weigh a voxel's few points in one pass as much as its many in another).
        self.voxels = VoxelGrid(voxel_size) if voxel_size > 0 else None
        self.bag = None
        self.bag_path = None
        self.files = []
        self.written_indices = set()
        self.replaced = []     # existing files this run replaced
        self.removed = []      # stale per-sweep files of an earlier, longer run
        self.messages = 0
        self.merged_points = 0

    @contextlib.contextmanager
    def _bag_errors(self):
        """A failed write of --bag-out (a full disk, ...) -> OutputError naming it."""
        import rosbag

        from lidar_sweep.cloud_io import OutputError
        try:
            yield
        except (OSError, rosbag.ROSBagException) as error:
            raise OutputError("%s: cannot write: %s" % (self.args.bag_out, getattr(error, "strerror", None)
                                                         or error)) from error

    def open(self):
        if self.args.bag_out:
            import rosbag

            from lidar_sweep.cloud_io import AtomicPath
            self.bag_path = AtomicPath(self.args.bag_out)
            self.staged.append(self.bag_path)
            with self._bag_errors():
                self.bag = rosbag.Bag(self.bag_path.temp, "w")
        if not self.args.per_sweep and self.voxels is None:
            from lidar_sweep.cloud_io import CloudStream
            self.stream = CloudStream(self.args.output)

    def add(self, sweep_pass):
        """Write one pass (its raw points; voxelled here where voxels are asked for); returns the cloud of the
        pass as written (as fed to the merged voxel grid when that is the only output)."""
        from lidar_sweep.cloud import Cloud
        from lidar_sweep.cloud_io import stage_cloud
        from lidar_sweep.filters import voxel_downsample
        raw = sweep_pass.cloud
        cloud = raw
        if self.voxels is not None and (self.args.per_sweep or self.bag is not None):
            # Only the per-pass outputs are the pass voxelled; the merged grid takes the raw points.
            cloud = Cloud(*voxel_downsample(raw.points, self.voxel_size, raw.intensity, raw.times), raw.frame_id)
        if self.args.per_sweep:
            path = per_sweep_path(self.args.output, sweep_pass.index)
            self.staged.append(stage_cloud(path, cloud))
            self.files.append(path)
            self.written_indices.add(sweep_pass.index)
        if self.bag is not None:
            from lidar_sweep.rosmsg import cloud_to_msg, to_ros_time
            end = float(cloud.times.max())
            with self._bag_errors():
                self.bag.write("/sweep/cloud", cloud_to_msg(cloud, seq=self.messages), to_ros_time(end))
            self.messages += 1
        if self.stream is not None:
            self.stream.add(cloud)
        if self.voxels is not None and (self.args.preview or not self.args.per_sweep):
            self.voxels.add(raw.points, raw.intensity, raw.times)
            self.frame_id = raw.frame_id
        elif self.args.preview:
            self.merged.append(cloud)
        return cloud

    def finish(self):
        from lidar_sweep.cloud import Cloud
        from lidar_sweep.cloud_io import OutputError, numbered_files, stage_cloud, stage_preview
        merged = None
        if self.voxels is not None and self.voxels.occupied:
            merged = Cloud(*self.voxels.result(), self.frame_id)
            self.voxels = None      # the grid's sums are not needed while the file is written
        elif self.args.preview:
            merged = Cloud.concatenate(self.merged)
            self.merged = []
        if self.stream is not None:
            self.staged.append(self.stream.stage())
            self.merged_points = self.stream.count
            self.stream = None
            self.files.append(self.args.output)
        elif not self.args.per_sweep:
            self.staged.append(stage_cloud(self.args.output, merged))
            self.merged_points = merged.size
            self.files.append(self.args.output)
        if self.args.preview:
            self.staged.append(stage_preview(self.args.preview, merged))
            self.files.append(self.args.preview)
        if self.bag is not None:
            self._close_bag()
            self.files.append(self.args.bag_out)
        stale = {}
        if self.args.per_sweep:
            stem, suffix = os.path.splitext(self.args.output)
            stale = {index: path for index, path in numbered_files(stem, suffix).items()
                     if index not in self.written_indices}
        for staged in self.staged:
            staged.commit()
            if staged.replaced:
                self.replaced.append(staged.path)
        self.staged = []
        for path in (stale[index] for index in sorted(stale)):
            try:
                os.unlink(path)
                self.removed.append(path)
            except FileNotFoundError:
                pass
            except OSError as error:
                raise OutputError("%s: cannot remove this stale per-sweep file: %s" % (path, error.strerror))
        return self.merged_points

    def _close_bag(self):
        """Close --bag-out and read its index back: every cloud written must be in it."""
        import rosbag

        from lidar_sweep.cloud_io import OutputError
        with self._bag_errors():
            self.bag.close()
            self.bag = None
            with rosbag.Bag(self.bag_path.temp) as check:
                count = check.get_message_count()
        if count != self.messages:
            raise OutputError("%s: cannot write: the bag read back holds %d clouds, not %d"
                              % (self.args.bag_out, count, self.messages))

    def notes(self):
        """Summary lines: what existing files were replaced or removed."""
        lines = []
        if self.replaced:
            lines.append("  replaced existing %s" % listing(self.replaced))
        if self.removed:
            lines.append("  removed %d stale per-sweep file%s of an earlier, longer run: %s" % (
                len(self.removed), "s" if len(self.removed) > 1 else "", listing(self.removed)))
        return lines

    def abandon(self):
        if self.stream is not None:
            self.stream.discard()
            self.stream = None
        if self.bag is not None:
            try:
                self.bag.close()
            except Exception:   # it is being abandoned because writing it failed
                pass
            self.bag = None
        for staged in self.staged:
            staged.discard()
        self.staged = []


def listing(paths):
    return ", ".join(paths) if len(paths) < 6 else "%s ... %s (%d files)" % (paths[0], paths[-1], len(paths))


def convert(args, config, progress):
    """Read, assemble and write. Returns the summary lines."""
    from lidar_sweep.assembler import SweepAssembler
    started = time.perf_counter()
    recording = open_recording(args, config)
    try:
        units = recording.units
        # A recording made by one recorder is processed as it is read, like the live node does, so memory
        # follows the output. One whose chunks are not in time order (topics written one after the other)
        # is read whole first.
        streaming = recording.time_ordered(REORDER_WINDOW)
        poses = fixed_frame_poses(args.bag, config, recording)
        # Voxels are made by Outputs (per pass for the per-sweep files, over all raw points for the merged one).
        assembler = SweepAssembler(dict(config, voxel_size=0.0), streaming=streaming, hold_time=HOLD_TIME,
                                   reorder_window=REORDER_WINDOW, poses=poses)
        outputs = Outputs(args, config["voxel_size"])
        angle_count = skipped_angles = 0
        angle_times = []
        scan_frames = {}     # header.frame_id -> scans
        passes = []
        try:
            outputs.open()
            progress.start(recording.size)
            # Closed on every way out, so that a reader process ends with the work, not when collected.
            with contextlib.closing(recording.chunks(reader_in_child(args.jobs, recording))) as chunks:
                for chunk in chunks:
                    assembler.add_angles(chunk.angle_times, chunk.angles)
                    angle_count += chunk.angle_times.size
                    angle_times.append(chunk.angle_times)
                    skipped_angles += chunk.skipped_angles
                    for reason, count in chunk.scans.dropped.items():
                        assembler.count_dropped(reason, count)
                    for frame, count in chunk.scans.frames.items():
                        scan_frames[frame] = scan_frames.get(frame, 0) + count
                    assembler.add_scans(chunk.scans.batch)
                    for sweep_pass in assembler.process():
                        passes.append(pass_record(sweep_pass, outputs.add(sweep_pass)))
                    progress.update(chunk.chunks_done)
            for sweep_pass in assembler.process(final=True):
                passes.append(pass_record(sweep_pass, outputs.add(sweep_pass)))
            progress.done()
            if not passes:
                raise InputError(no_points_reason(args, assembler, angle_count, recording))
            merged_points = outputs.finish()
        except BaseException:
            progress.done()
            outputs.abandon()
            raise
    finally:
        recording.close()
    elapsed = time.perf_counter() - started
    source = recording.angle_label + ("" if recording.angle_from_tf else " on " + args.angle_topic)
    lines = summary(args, config, assembler, passes, merged_points, outputs.files, source, units,
                    angle_count, skipped_angles, elapsed, streaming)
    after = next((i + 1 for i, line in enumerate(lines) if line.startswith("  angle samples")), len(lines))
    lines[after:after] = recording_lines(recording, angle_times, config["max_angle_gap"])
    return lines + scan_frame_lines(scan_frames, args.scan_topic) + outputs.notes()


def scan_frame_lines(frames, topic):
    """A warning where the scans name more than one frame_id ({frame: scans}): two lasers on one topic (or one
    renamed while recording) are projected with the one mount, as the live node does and warns of."""
    if len(frames) < 2:
        return []
    named = sorted(frames.items(), key=lambda item: (-item[1], item[0]))
    return ["  warning: the scans on %s name %d frames (%s): one laser is expected on the scan topic, and every "
            "scan was projected with the one mount" % (topic, len(frames), ", ".join(
                "%s: %d" % (frame or "''", count) for frame, count in named))]


def implausible_angles(assembler, of=None):
    """'; N dropped as implausible (reason: n, ...)' for the angle samples the plausibility filter refused (a
    recording in degrees read as radians shows here), else ''; ``of``: the samples there were, named too (for the
    error where no scan found an angle: all of them refused is the reason)."""
    dropped = assembler.angle_filter.dropped
    total = sum(dropped.values())
    if not total:
        return ""
    return "; %s dropped as implausible (%s; see angle_limit, max_servo_speed, --angle-units)" % (
        "%d of the %d angle samples" % (total, of) if of else "%d" % total, format_reasons(dropped, exclude=()))


def recording_lines(recording, angle_times, max_gap):
    """Summary lines about the recording's clocks, angle samples (``angle_times``: the chunks' arrays) and beam
    timing."""
    import numpy as np
    lines = ["  stamps: %s" % recording.clock_note]
    times = np.sort(np.concatenate(angle_times)) if angle_times else np.zeros(0)
    if times.size >= 2:
        gaps = np.diff(times)
        span = times[-1] - times[0]
        widest = np.argsort(gaps)[::-1][:3]
        over = int(np.count_nonzero(gaps > max_gap))
        lines.append("  angle rate: %.1f Hz (median spacing %.1f ms); largest gaps %s%s" % (
            (times.size - 1) / span if span > 0 else 0.0, 1e3 * np.median(gaps),
            ", ".join("%.3f s at %.1f s" % (gaps[i], times[i] - times[0]) for i in widest),
            "; %d wider than max_angle_gap %.3g s (beams there are dropped)" % (over, max_gap) if over else ""))
    if recording.unjointed:
        lines.append("  %d angle messages without a usable position of the servo's joint (skipped: the joint "
                     "missing, too few positions, or one not finite)" % recording.unjointed)
    if recording.tf_angle_left_out:
        lines.append("  %d TF samples of the angle's transforms left out (not finite, or no rotation)"
                     % recording.tf_angle_left_out)
    if recording.increments_filled:
        lines.append("  time_increment 0 in %d scans: beams timed from %s" % (
            recording.increments_filled, " and ".join(sorted(recording.increments_from))))
    return lines


def fixed_frame_poses(path, config, recording):
    """The pose hook for --fixed-frame from the recording's TF (None without a fixed frame); InputError when
    the TF cannot give the frames asked for."""
    if not config["fixed_frame"]:
        return None
    from lidar_sweep.poses import FixedFramePoses, PoseError
    store = recording.transforms()
    poses = FixedFramePoses(store, config["fixed_frame"])
    try:
        poses.check(config["frame_id"])
        if config["target_frame"]:
            poses.check(config["target_frame"])
    except PoseError as error:
        raise InputError("%s: --fixed-frame: %s" % (path, error))
    return poses


def no_points_reason(args, assembler, angle_count, recording=None):
    scans = assembler.scans
    if not scans.get("read"):
        return "%s: no LaserScan on %s" % (args.bag, args.scan_topic)
    if not angle_count:
        if recording is not None and recording.unjointed:
            return "%s: no servo angle on %s: none of its %d messages has a usable %s" % (
                args.bag, args.angle_topic, recording.unjointed, "joint %s" % args.angle_joint if args.angle_joint
                else "value")
        return "%s: no servo angle message on %s, so no scan can be placed" % (args.bag, args.angle_topic)
    return "%s: no point could be made: all %d scans were dropped (%s)%s" % (
        args.bag, scans["read"], format_reasons(scans, exclude=("read", "used")),
        implausible_angles(assembler, of=angle_count))


def format_reasons(counts, exclude):
    items = [(k, v) for k, v in sorted(counts.items()) if k not in exclude and v]
    return ", ".join("%s: %d" % item for item in items) or "none"


def summary(args, config, assembler, passes, merged_points, files, angle_type, units, angle_count, skipped_angles,
            elapsed, streaming):
    scans, beams = assembler.scans, assembler.beams
    read = scans.get("read", 0)
    used = scans.get("used", 0)
    complete = sum(1 for p in passes if p.complete)
    voxels = " after %g m voxels" % config["voxel_size"] if config["voxel_size"] > 0 else ""
    first = min(p.first for p in passes)
    last = max(p.last for p in passes)
    lines = [
        "bag_to_cloud: %s -> %s" % (args.bag, ", ".join(files) if len(files) < 6 else
                                    "%s ... (%d files)" % (files[0], len(files))),
        "  mount: %s, servo lag %.4f s, scan stamp %s, beams listed %s, angles %s in %s" % (
            config["mount"], config["servo_lag"], config["scan_stamp"], config["beam_order"], angle_type, units),
        "  scans: %d read, %d used, %d dropped (%s)" % (read, used, read - used,
                                                          format_reasons(scans, ("read", "used"))),
        "  beams: %d, %d made points; without a point: %s" % (
            beams.get("total", 0), beams.get("used", 0), format_reasons(beams, ("total", "used"))),
        ("  motion: points moved into %s by the pose of %s at each beam's time (TF: %s)%s" % (
            config["fixed_frame"], config["frame_id"], assembler.poses.store.describe(),
            "; clouds in %s at their stamps" % config["target_frame"]
            if config["target_frame"] and config["target_frame"] != config["fixed_frame"] else "")
         if config["fixed_frame"] else "  motion: none (clouds in %s; --fixed-frame moves them by TF)"
         % config["frame_id"]),
        "  angle samples: %d%s%s" % (angle_count, " (%d undecodable, skipped)" % skipped_angles
                                     if skipped_angles else "", implausible_angles(assembler)),
        "  sweeps: %d passes (%d complete between two reversals), %d reversals" % (
            len(passes), complete, len(assembler.reversals)),
        ("  points: %d in %d per-sweep files%s" % (sum(p.points for p in passes), len(passes), voxels)
         if args.per_sweep else "  points: %d%s" % (merged_points, voxels)),
        "  time span: %.3f s (%.3f to %.3f)" % (last - first, first, last),
        "  took %.2f s, %s" % (elapsed, "read as a stream" if streaming else
                               "read whole first (its chunks are not in time order)"),
    ]
    return lines


def check_outputs(args):
    """Refuse, before any work, outputs that cannot be written or that would overwrite an input or another
    output (after links): OutputError."""
    from lidar_sweep.cloud_io import (
        CLOUD_SUFFIXES,
        OutputError,
        check_distinct,
        check_output_path,
        numbered_files,
        same_file,
    )
    check_output_path(args.output, CLOUD_SUFFIXES)
    if args.bag_out is not None:        # "" too: an empty name is refused, not taken for "no --bag-out"
        check_output_path(args.bag_out, (".bag",))
    if args.preview is not None:
        check_output_path(args.preview, (".png",))
    inputs = [("recording", args.bag)] + ([("--config file", args.config)] if args.config else [])
    outputs = ([] if args.per_sweep else [("-o", args.output)]) + (
        [("--bag-out", args.bag_out)] if args.bag_out else []) + ([("--preview", args.preview)] if args.preview
                                                                 else [])
    check_distinct(inputs, outputs)
    if args.per_sweep:
        # The numbered files (and the stale ones this run would remove) must not be an input either.
        stem, suffix = os.path.splitext(args.output)
        pattern = numbered_files(stem, suffix)
        for what, path in inputs + outputs:
            for numbered in pattern.values():
                if same_file(path, numbered):
                    raise OutputError("%s: the per-sweep files of -o %s would overwrite the %s" % (
                        numbered, args.output, what))


def run(args):
    """Everything after the arguments: returns the exit status."""
    from lidar_sweep import bagread
    from lidar_sweep import config as configuration
    from lidar_sweep.cloud_io import OutputError
    from lidar_sweep.filters import VoxelRangeError
    from lidar_sweep.heap import keep_freed_memory
    from lidar_sweep.progress import Progress
    from lidar_sweep.reader_process import ReaderProcessError
    keep_freed_memory()     # the chunks' temporaries from the heap, not from fresh pages each (lidar_sweep.heap)
    try:
        config = load_configuration(args)
        if not os.path.exists(args.bag):
            raise InputError("%s: no such file" % args.bag)
        check_outputs(args)
        progress = Progress(enabled={"always": True, "never": False}.get(args.progress, sys.stderr.isatty()))
        lines = convert(args, config, progress)
    except (InputError, configuration.ConfigError, bagread.BagError, OutputError, ReaderProcessError) as error:
        print("bag_to_cloud: error: %s" % error, file=sys.stderr)
        return EXIT_BAD_INPUT
    except VoxelRangeError as error:      # the merged cloud's span, known only as it comes
        # The size came from --voxel or from the configuration file's voxel_size.
        given = "--voxel %g" % args.voxel if args.voxel is not None else "voxel_size %g" % config["voxel_size"]
        print("bag_to_cloud: error: %s: %s" % (given, error), file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:    # a safety net: every expected one is turned into one of the errors above
        print("bag_to_cloud: error: %s: %s" % (error.filename or "", error.strerror or error), file=sys.stderr)
        return EXIT_BAD_INPUT
    if not args.quiet:
        print("\n".join(lines))
    return EXIT_OK


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        try:
            from lidar_sweep.cloud_io import interrupt_on_signals
            with interrupt_on_signals():    # SIGTERM unwinds as Ctrl-C does; pending temporary files are removed
                return run(args)
        except ImportError as error:
            interrupt = interrupt_behind(error)
            if interrupt is None:
                raise
            raise interrupt from None
    except KeyboardInterrupt as error:
        print("bag_to_cloud: interrupted; nothing was written", file=sys.stderr)
        return getattr(error, "exit_status", 130)


def interrupt_behind(error):
    """The KeyboardInterrupt that made an import fail (Ctrl-C while a native module initialises, NumPy's or
    Open3D's, comes out as an ImportError raised from it), or None when the import failed for another reason."""
    cause = error
    while cause is not None:
        if isinstance(cause, KeyboardInterrupt):
            return cause
        cause = cause.__cause__ or cause.__context__
    return None


if __name__ == "__main__":
    sys.exit(main())

