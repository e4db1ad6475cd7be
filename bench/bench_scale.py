"""Scale bench (make bench): bag_to_cloud's marginal cost per scan beside rosbag's raw iteration of the same
bags, --voxel on a map that keeps growing, the reader in a child process (--jobs 2, the default) against one
process and against a second thread, where the cost per scan goes (by stage), and peak memory against
recording length up to one hour for the merged cloud, --per-sweep and --voxel.

The recordings are simulated once into bench_out/ (about 30 MB per 10 min) and reused. Every figure is printed
from this run; nothing is asserted. Usage: bench/bench_scale.py [--quick] [--marginal-only] [--out DIR]
"""
import argparse
import math
import os
import queue
import shutil
import sys
import threading
import time

import numpy as np
import rosbag
import yaml
from bench_offline import peak_memory_of  # the same measure as the offline bench's memory table

from lidar_sweep import bagread, filters, heap
from lidar_sweep import config as configuration
from lidar_sweep.filters import VoxelGrid
from lidar_sweep.tools import bag_to_cloud, sweep_sim

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VOXEL = "0.05"
# A robot mapping a building never comes back to what it saw: each pass's points are moved to ground of their
# own, 25 m apart (the room is smaller), in rows of 40, so no voxel is seen by two passes.
SPACING, ROW = 25.0, 40


class GrowingMapVoxelGrid(VoxelGrid):
    """A VoxelGrid fed each part somewhere new: bag_to_cloud's --voxel on a scene that keeps growing."""

    def __init__(self, size):
        super().__init__(size)
        self.parts = 0

    def add(self, points, intensity, times):
        offset = np.array([SPACING * (self.parts % ROW), SPACING * (self.parts // ROW), 0.0])
        self.parts += 1
        super().add(np.asarray(points) + offset, intensity, times)


def recording(folder, seconds):
    """(bag path, rig config path, scans) of a simulated recording of ``seconds``, made once and kept."""
    path = os.path.join(folder, "scale_%d.bag" % seconds)
    truth_path = path[:-4] + ".truth.yaml"
    if not (os.path.isfile(path) and os.path.isfile(truth_path)):
        started = time.perf_counter()
        with open(os.devnull, "w") as null:
            stdout, sys.stdout = sys.stdout, null
            try:
                status = sweep_sim.main(["--duration", str(seconds), "--seed", "5", "-o", path])
            finally:
                sys.stdout = stdout
        if status:
            raise SystemExit("sweep_sim failed for %d s" % seconds)
        print("  (simulated %s: %.0f s)" % (path, time.perf_counter() - started), flush=True)
    with open(truth_path) as stream:
        truth = yaml.safe_load(stream)
    config_path = os.path.join(folder, "scale_rig.yaml")
    with open(config_path, "w") as stream:
        yaml.safe_dump({k: v for k, v in truth["config"].items() if k in configuration.DEFAULTS}, stream)
    return path, config_path, truth["counts"]["scans"]


def raw_read(path):
    with rosbag.Bag(path) as bag:
        for _ in bag.read_messages(raw=True):
            pass


def cpu_time():
    """CPU seconds of this process and of its children that have ended (bag_to_cloud's reader process, joined
    before it returns): process_time alone would leave the child's reading out."""
    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


def convert(path, config_path, out, *extra):
    status = bag_to_cloud.main([path, "-o", out, "--config", config_path, "--quiet"] + list(extra))
    if status:
        raise SystemExit("bag_to_cloud failed on %s" % path)


def growing_map_convert(*args):
    """bag_to_cloud --voxel with GrowingMapVoxelGrid in place of VoxelGrid (in this process)."""
    original = filters.VoxelGrid          # bag_to_cloud's Outputs takes it from lidar_sweep.filters when it runs
    filters.VoxelGrid = GrowingMapVoxelGrid
    try:
        convert(*args)
    finally:
        filters.VoxelGrid = original


def prefetched_chunks(chunks, depth=2):
    """The reader's chunks decoded in a second thread, ``depth`` ahead of their use."""
    ready = queue.Queue(depth)
    done = object()

    def read():
        try:
            for chunk in chunks:
                ready.put(chunk)
            ready.put(done)
        except BaseException as error:         # handed to the consumer
            ready.put(error)

    threading.Thread(target=read, daemon=True).start()
    while True:
        item = ready.get()
        if item is done:
            return
        if isinstance(item, BaseException):
            raise item
        yield item


def prefetching_convert(*args):
    """bag_to_cloud with its reader in a second thread (in this process)."""
    original = bagread.SweepRecording.chunks
    bagread.SweepRecording.chunks = lambda self, *a, **k: prefetched_chunks(original(self, *a, **k))
    try:
        convert(*args)
    finally:
        bagread.SweepRecording.chunks = original


def marginal(folder, short, long):
    """Marginal cost per scan (long − short recording) of each way, best of 3, side by side."""
    (short_path, config_path, short_scans), (long_path, _, long_scans) = (recording(folder, short),
                                                                           recording(folder, long))
    out = os.path.join(folder, "scale_out")
    os.makedirs(out, exist_ok=True)
    import open3d  # noqa: F401  (loaded once, as a warm process would have it)
    ways = [
        ("rosbag Python API, read_messages(raw=True), iterating only", lambda p: raw_read(p)),
        ("bag_to_cloud: merged PLY (--jobs 2: reader in a child process)",
         lambda p: convert(p, config_path, os.path.join(out, "m.ply"), "--jobs", "2")),
        ("bag_to_cloud: merged PLY, --jobs 1 (one process)",
         lambda p: convert(p, config_path, os.path.join(out, "m.ply"), "--jobs", "1")),
        ("bag_to_cloud: merged PLY, --jobs 1, reader in a second thread",
         lambda p: prefetching_convert(p, config_path, os.path.join(out, "m.ply"), "--jobs", "1")),
        ("bag_to_cloud: --voxel %s --jobs 2 (room: the map stops growing)" % VOXEL,
         lambda p: convert(p, config_path, os.path.join(out, "v.ply"), "--voxel", VOXEL, "--jobs", "2")),
        ("bag_to_cloud: --voxel %s --jobs 2, map growing (a pass 25 m on)" % VOXEL,
         lambda p: growing_map_convert(p, config_path, os.path.join(out, "g.ply"), "--voxel", VOXEL, "--jobs", "2")),
    ]
    print("\nMarginal cost per scan: recordings of %d and %d scans (%.0f and %.0f s), in this process, best of 3 "
          "rounds, this run; wall time, and CPU time (all threads and the reader's child process: the machine "
          "is shared)" % (
              short_scans, long_scans, short, long))
    print("  %-64s %7s %7s %15s %7s | %14s %7s" % ("", "short s", "long s", "wall marginal", "vs raw",
                                                 "CPU marginal", "vs raw"))
    # Rounds of every way in turn, the best of each kept: the machine's other load falls on all alike.
    best = {}
    for _ in range(3):
        for name, function in ways:
            for path in (short_path, long_path):
                started, cpu = time.perf_counter(), cpu_time()
                function(path)
                for clock, elapsed in (("wall", time.perf_counter() - started), ("cpu", cpu_time() - cpu)):
                    best[name, path, clock] = min(elapsed, best.get((name, path, clock), elapsed))
    rates = {}
    for name, _ in ways:
        for clock in ("wall", "cpu"):
            rates[name, clock] = (long_scans - short_scans) / max(
                best[name, long_path, clock] - best[name, short_path, clock], 1e-9)
        raw = ways[0][0]
        print("  %-64s %7.2f %7.2f %7.0f scans/s %6.2fx | %6.0f scans/s %6.2fx" % (
            name, best[name, short_path, "wall"], best[name, long_path, "wall"], rates[name, "wall"],
            rates[name, "wall"] / rates[raw, "wall"], rates[name, "cpu"], rates[name, "cpu"] / rates[raw, "cpu"]))
    merged = ways[1][0]
    for name, _ in ways[4:]:
        print("  %-64s %.2fx (wall) %.2fx (CPU) the merged PLY's (--jobs 2) cost per scan" % (
            name[14:], rates[merged, "wall"] / rates[name, "wall"], rates[merged, "cpu"] / rates[name, "cpu"]))
    shutil.rmtree(out)


class StageClock:
    """CPU time (process_time) spent inside some functions of bag_to_cloud's pipeline, patched in this process:
    where the marginal cost per scan goes. The stages timed do not nest (bag_to_cloud.convert calls them one
    after the other), so their times add up; the rest is the whole run's less theirs."""

    def __init__(self):
        self.spent = {}
        self.patched = []

    def _add(self, stage, seconds):
        self.spent[stage] = self.spent.get(stage, 0.0) + seconds

    def wrap(self, owner, name, stage):
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            started = time.process_time()
            try:
                return original(*args, **kwargs)
            finally:
                self._add(stage, time.process_time() - started)
        setattr(owner, name, timed)
        self.patched.append((owner, name, original))

    def wrap_generator(self, owner, name, stage):
        """A generator method, timed over each of its steps (its items' making), not while the caller works."""
        original = getattr(owner, name)
        clock = self

        def timed(*args, **kwargs):
            items = original(*args, **kwargs)
            while True:
                started = time.process_time()
                try:
                    item = next(items)
                except StopIteration:
                    clock._add(stage, time.process_time() - started)
                    return
                clock._add(stage, time.process_time() - started)
                yield item
        setattr(owner, name, timed)
        self.patched.append((owner, name, original))

    def restore(self):
        for owner, name, original in reversed(self.patched):
            setattr(owner, name, original)
        self.patched = []


def stages(folder, short, long):
    """Marginal CPU µs per scan (long − short recording, best of 3) of each stage of bag_to_cloud, merged PLY
    and --voxel (room)."""
    from lidar_sweep import assembler, cloud_io
    (short_path, config_path, short_scans), (long_path, _, long_scans) = (recording(folder, short),
                                                                           recording(folder, long))
    out = os.path.join(folder, "scale_out")
    os.makedirs(out, exist_ok=True)
    print("\nWhere the marginal cost per scan goes (CPU µs per scan, %d vs %d scans, best of 3; --jobs 1: every "
          "stage in this process)"
          % (short_scans, long_scans))
    names = ("read + decode (SweepRecording.chunks)", "angles in (add_angles)", "projection (process)",
             "write: merged stream (CloudStream.add)", "voxels: VoxelGrid.add", "finish (result, file, fsync, rename)",
             "rest (whole run less the above)")
    for label, extra, output in (("merged PLY", [], "m.ply"), ("--voxel %s (room)" % VOXEL, ["--voxel", VOXEL],
                                                                 "v.ply")):
        best = {}
        for _ in range(3):
            for path in (short_path, long_path):
                clock = StageClock()
                clock.wrap_generator(bagread.SweepRecording, "chunks", names[0])
                clock.wrap(assembler.SweepAssembler, "add_angles", names[1])
                clock.wrap(assembler.SweepAssembler, "process", names[2])
                clock.wrap(cloud_io.CloudStream, "add", names[3])
                clock.wrap(filters.VoxelGrid, "add", names[4])
                clock.wrap(bag_to_cloud.Outputs, "finish", names[5])
                started = time.process_time()
                try:
                    convert(path, config_path, os.path.join(out, output), "--jobs", "1", *extra)
                finally:
                    clock.restore()
                total = time.process_time() - started
                clock.spent[names[6]] = total - sum(clock.spent.values())
                for stage in names:
                    key = (stage, path)
                    best[key] = min(best.get(key, math.inf), clock.spent.get(stage, 0.0))
        print("  %s:" % label)
        for stage in names:
            marginal_us = (best[stage, long_path] - best[stage, short_path]) / (long_scans - short_scans) * 1e6
            print("    %-42s %6.1f" % (stage, marginal_us))
        print("    %-42s %6.1f" % ("sum", sum((best[stage, long_path] - best[stage, short_path])
                                              for stage in names) / (long_scans - short_scans) * 1e6))
    shutil.rmtree(out)


def file_points(path):
    """Points in a PLY file, from its header (no need to load the cloud)."""
    with open(path, "rb") as stream:
        for line in stream:
            if line.startswith(b"element vertex"):
                return int(line.split()[2])
            if line.startswith(b"end_header"):
                break
    return -1


def memory(folder, durations):
    print("\nPeak memory (MiB: PSS of the bag_to_cloud command and its reader process, summed, sampled every 20 "
          "ms) and wall time against recording length; points in the output")
    print("  %7s %7s %8s | %-22s | %-22s | %-25s | %-25s" % (
        "seconds", "scans", "bag MB", "merged PLY", "--per-sweep PLY", "--voxel %s (room)" % VOXEL,
        "--voxel %s (growing map)" % VOXEL))
    out = os.path.join(folder, "scale_out")
    for seconds in durations:
        path, config_path, scans = recording(folder, seconds)
        os.makedirs(out, exist_ok=True)
        cells = []
        base = [sys.executable, "-m", "lidar_sweep.tools.bag_to_cloud", path, "--config", config_path, "--quiet"]
        grow = [sys.executable, os.path.abspath(__file__), "--growing-map-child", path, "--config", config_path,
                "--quiet"]
        for command, output in ((base, "m.ply"), (base + ["--per-sweep"], "s.ply"),
                                (base + ["--voxel", VOXEL], "v.ply"), (grow + ["--voxel", VOXEL], "g.ply")):
            memory_mib, wall = peak_memory_of(command + ["-o", os.path.join(out, output)])
            if output == "s.ply":
                files = [f for f in os.listdir(out) if f.startswith("s_")]
                points = "%d files" % len(files)
            else:
                points = "%d pts" % file_points(os.path.join(out, output))
            cells.append("%5.0f %5.1fs %10s" % (memory_mib, wall, points))
        shutil.rmtree(out)
        print("  %7d %7d %8.1f | %s" % (seconds, scans, os.path.getsize(path) / 1e6, " | ".join(cells)),
              flush=True)


def main():
    if sys.argv[1:2] == ["--growing-map-child"]:
        filters.VoxelGrid = GrowingMapVoxelGrid     # bag_to_cloud's Outputs takes it from lidar_sweep.filters
        return bag_to_cloud.main(sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="recordings up to 10 min only")
    parser.add_argument("--marginal-only", action="store_true",
                        help="only the marginal cost per scan and its stages (no memory against length)")
    parser.add_argument("--out", default=os.path.join(ROOT, "bench_out"),
                        help="folder for the recordings, kept for the next run (default bench_out/)")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    # bag_to_cloud sets glibc's heap for its chunks (lidar_sweep.heap) when it runs; set here from the start, so
    # every way measured in this process, rosbag's too, runs with the same allocator settings.
    heap.keep_freed_memory()
    marginal(args.out, 200, 1000)
    stages(args.out, 200, 1000)
    if args.marginal_only:
        return 0
    memory(args.out, (60, 600) if args.quick else (60, 600, 1800, 3600))
    return 0


if __name__ == "__main__":
    sys.exit(main())
