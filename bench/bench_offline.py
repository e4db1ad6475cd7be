"""Offline pipeline bench (make bench): accuracy of three ways of pairing scans with servo angles on simulated
recordings with known truth, and bag_to_cloud's throughput and memory beside a plain rosbag read.

Every figure is printed from this run; nothing is asserted. Usage: bench/bench_offline.py [--quick] [--out DIR]
"""
import argparse
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import rosbag
import yaml

from lidar_sweep import config as configuration
from lidar_sweep import heap
from lidar_sweep.cloud_io import read_cloud, write_cloud
from lidar_sweep.filters import valid_ranges
from lidar_sweep.geometry import mount_from_config
from lidar_sweep.scene import Scene, surface_error
from lidar_sweep.tools import bag_to_cloud, sweep_sim

SPEEDS = (10.0, 30.0, 60.0)
MOUNTS = ("perpendicular", "parallel")


def simulate(folder, name, *args):
    path = os.path.join(folder, name + ".bag")
    with open(os.devnull, "w") as null:
        stdout, sys.stdout = sys.stdout, null
        try:
            status = sweep_sim.main(list(args) + ["-o", path])
        finally:
            sys.stdout = stdout
    if status:
        raise SystemExit("sweep_sim failed: %s" % (args,))
    with open(path[:-4] + ".truth.yaml") as stream:
        truth = yaml.safe_load(stream)
    return path, truth


def rig_config(truth, **overrides):
    rig = {k: v for k, v in truth["config"].items() if k in configuration.DEFAULTS}
    rig.update(overrides)
    return configuration.validate(rig)


def errors(scene, points):
    result = surface_error(scene, points)
    return 1000 * result["rms"], 1000 * result["p95"]


def student_pairing(path, config):
    """(a) The student project: scan k with angle message k, 455 beams assumed, NaN turned into 0."""
    mount = mount_from_config(config)
    with rosbag.Bag(path) as bag:
        scans = [m.message for m in bag.read_messages(topics=["/scan"])]
        angles = [m.message.data for m in bag.read_messages(topics=["/servo/angle"])]
    pieces = []
    for scan, angle in zip(scans, angles):
        ranges = np.nan_to_num(np.asarray(scan.ranges, dtype=np.float64), nan=0.0)
        bearings = np.arange(ranges.size) * (2 * math.pi / 455)
        phi = np.full(ranges.size, math.radians(angle))       # servo_zero −90 in the config centres it
        pieces.append(mount.project(ranges, bearings, phi))
    return np.concatenate(pieces)


def nearest_angle_per_scan(path, config, lag):
    """(b) One angle per scan: the message whose stamp is nearest the scan's stamp − lag."""
    mount = mount_from_config(config)
    with rosbag.Bag(path) as bag:
        scans = [m.message for m in bag.read_messages(topics=["/scan"])]
        samples = [(m.message.header.stamp.to_sec(), m.message.angle)
                   for m in bag.read_messages(topics=["/servo/angle"])]
    times = np.array([s[0] for s in samples])
    values = np.array([s[1] for s in samples])
    pieces = []
    for scan in scans:
        ranges = np.asarray(scan.ranges, dtype=np.float64)
        keep = valid_ranges(ranges, config["range_min"], config["range_max"])
        bearings = scan.angle_min + scan.angle_increment * np.arange(ranges.size)
        phi = values[np.argmin(np.abs(times - (scan.header.stamp.to_sec() - lag)))]
        pieces.append(mount.project(ranges[keep], bearings[keep], np.full(int(keep.sum()), phi)))
    return np.concatenate(pieces)


def per_beam(path, config_path, lag, folder):
    """(c) This package: bag_to_cloud, per-beam interpolation."""
    out = os.path.join(folder, "c.ply")
    status = bag_to_cloud.main([path, "-o", out, "--config", config_path, "--servo-lag", repr(lag), "--quiet"])
    if status:
        raise SystemExit("bag_to_cloud failed on %s" % path)
    return read_cloud(out).points


def accuracy_table(folder, duration):
    rows = []
    for mount in MOUNTS:
        for speed in SPEEDS:
            common = ["--mount", mount, "--speed", str(speed), "--duration", str(duration), "--seed", "7"]
            design, truth = simulate(folder, "design", *common)
            scene = Scene.from_dict(truth["scene"])
            lag = truth["lag"]
            config = rig_config(truth)
            config_path = os.path.join(folder, "rig.yaml")
            with open(config_path, "w") as stream:
                yaml.safe_dump({k: v for k, v in truth["config"].items() if k in configuration.DEFAULTS}, stream)
            # The student's Arduino reported about once per scan: pairing by index needs that.
            student, student_truth = simulate(folder, "student", *(common + ["--format", "student",
                                                                             "--angle-rate", "10"]))
            student_config = rig_config(student_truth)
            a = errors(scene, student_pairing(student, student_config))
            row = {"mount": mount, "speed": speed, "a": a}
            for key, value in (("true", lag), ("zero", 0.0)):
                row["b_" + key] = errors(scene, nearest_angle_per_scan(design, config, value))
                row["c_" + key] = errors(scene, per_beam(design, config_path, value, folder))
            row["lag"] = lag
            rows.append(row)
    return rows


def print_accuracy(rows, noise_mm):
    print("\nAccuracy: point-to-surface error, RMS / p95 in mm (room scene, range noise sigma %.0f mm, "
          "true lag %.0f ms)" % (noise_mm, 1000 * rows[0]["lag"]))
    header = "%-14s %6s | %-15s | %-15s %-15s | %-15s %-15s" % (
        "mount", "deg/s", "(a) student", "(b) 1/scan lag", "(b) 1/scan 0", "(c) beam lag", "(c) beam 0")
    print(header)
    print("-" * len(header))
    for r in rows:
        cells = [r["a"], r["b_true"], r["b_zero"], r["c_true"], r["c_zero"]]
        print("%-14s %6.0f | %s | %s %s | %s %s" % ((r["mount"], r["speed"]) + tuple(
            "%6.1f / %6.1f " % cell for cell in cells)))
    print("(a) scan k paired with angle message k, 455 beams assumed, NaN as 0 (student format, angles at 10 Hz);"
          "\n(b) one angle per scan, the message nearest its stamp − lag; (c) bag_to_cloud, per-beam "
          "interpolation at t − lag.")


def proportional_kib(pid):
    """The process's PSS (kiB): its private pages and its share of those it shares, so that the PSS of a
    forked reader and of its parent add up to what the two take (their RSS would count shared pages twice)."""
    try:
        with open("/proc/%d/smaps_rollup" % pid) as stream:
            return next(int(line.split()[1]) for line in stream if line.startswith("Pss:"))
    except (OSError, StopIteration):      # ended in between
        return 0


def process_tree(pid):
    try:
        with open("/proc/%d/task/%d/children" % (pid, pid)) as stream:
            children = [int(child) for child in stream.read().split()]
    except OSError:
        return [pid]
    return [pid] + [p for child in children for p in process_tree(child)]


def peak_memory_of(command):
    """Run a command; (its peak memory in MiB, wall time). The memory is the sum of the PSS of the command and
    its children (bag_to_cloud's reader process with --jobs 2), sampled every 20 ms: their RSS would count the
    pages they share twice, and ru_maxrss gives only the larger of the two."""
    started = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    peak = 0
    while True:
        peak = max(peak, sum(proportional_kib(pid) for pid in process_tree(process.pid)))
        try:
            process.wait(timeout=0.02)    # returns as soon as it ends: the wall time is not rounded up
            break
        except subprocess.TimeoutExpired:
            pass
    if process.returncode:
        raise SystemExit("%s failed (exit status %d)" % (" ".join(command), process.returncode))
    return peak / 1024.0, time.perf_counter() - started


def student_style_loop(path, limit):
    """The student project's way: deserialize every message and loop over beams in Python."""
    started = time.perf_counter()
    count = 0
    latest = 0.0
    points = []
    with rosbag.Bag(path) as bag:
        for topic, msg, _ in bag.read_messages(topics=["/scan", "/servo/angle"]):
            if topic == "/servo/angle":
                latest = msg.angle
                continue
            for i, r in enumerate(msg.ranges):
                a = msg.angle_min + i * msg.angle_increment
                points.append((r * math.cos(a) * math.cos(latest), r * math.cos(a) * math.sin(latest),
                               r * math.sin(a)))
            count += 1
            if count >= limit:
                break
    return count / (time.perf_counter() - started)


def throughput(folder, duration):
    path, truth = simulate(folder, "long", "--duration", str(duration), "--seed", "3")
    config_path = os.path.join(folder, "long.yaml")
    with open(config_path, "w") as stream:
        yaml.safe_dump({k: v for k, v in truth["config"].items() if k in configuration.DEFAULTS}, stream)
    scans = truth["counts"]["scans"]
    messages = scans + truth["counts"]["angle_messages"]
    size_mb = os.path.getsize(path) / 1e6

    def best_of(function, repeat=3):
        times = []
        for _ in range(repeat):
            started = time.perf_counter()
            function()
            times.append(time.perf_counter() - started)
        return min(times)

    def raw_read():
        with rosbag.Bag(path) as bag:
            for _ in bag.read_messages(raw=True):
                pass

    out = os.path.join(folder, "long.ply")
    raw = best_of(raw_read)
    convert = best_of(lambda: bag_to_cloud.main([path, "-o", out, "--config", config_path, "--quiet",
                                                 "--jobs", "2"]))
    convert_one = best_of(lambda: bag_to_cloud.main([path, "-o", out, "--config", config_path, "--quiet",
                                                     "--jobs", "1"]))
    convert_pcd = best_of(lambda: bag_to_cloud.main([path, "-o", out[:-4] + ".pcd", "--config", config_path,
                                                     "--quiet"]))
    cloud = read_cloud(out)
    write_only = best_of(lambda: write_cloud(os.path.join(folder, "w.ply"), cloud))
    student = student_style_loop(path, limit=min(scans, 400))
    command = ["rosrun", "lidar_sweep", "bag_to_cloud", path, "-o", out, "--config", config_path, "--quiet"]
    rss, cold = peak_memory_of(command)
    print("\nThroughput on one simulated recording: %.0f s, %d scans, %d messages, %.1f MB, %d points "
          "(best of 3, this machine, same run)" % (duration, scans, messages, size_mb, cloud.size))
    print("  %-62s %9.0f scans/s  (%.3f s)" % ("rosbag Python API, read_messages(raw=True), iterating only",
                                               scans / raw, raw))
    print("  %-62s %9.0f scans/s  (%.3f s)" % ("bag_to_cloud in-process: read, project, write PLY (--jobs 2)",
                                               scans / convert, convert))
    print("  %-62s %9.0f scans/s  (%.3f s)" % ("  the same in one process (--jobs 1)", scans / convert_one,
                                               convert_one))
    print("  %-62s %9.0f scans/s  (%.3f s)" % ("  of which the PLY writer alone (cloud_io.write_cloud)",
                                               scans / write_only, write_only))
    print("  %-62s %9.0f scans/s  (%.3f s)" % ("bag_to_cloud in-process: read, project, write PCD",
                                               scans / convert_pcd, convert_pcd))
    print("  %-62s %9.0f scans/s  (%.3f s)" % ("bag_to_cloud without the PLY writer (difference)",
                                               scans / max(convert - write_only, 1e-9), convert - write_only))
    print("  %-62s %9.0f scans/s" % ("student-style loop: deserialize + per-beam Python", student))
    print("  %-62s %9.0f scans/s  (%.3f s, peak %.0f MiB)" % (
        "bag_to_cloud as a command (cold start, imports included)", scans / cold, cold, rss))
    return path, config_path


def memory(folder, durations):
    print("\nPeak memory of the bag_to_cloud command against recording length (perpendicular, 30 deg/s; PSS of the "
          "command and its reader process, summed)")
    print("  %8s %8s %10s | %18s %18s" % ("seconds", "scans", "bag MB", "all points: MiB", "0.05 m voxels: MiB"))
    for duration in durations:
        path, truth = simulate(folder, "mem%d" % duration, "--duration", str(duration), "--seed", "5")
        config_path = os.path.join(folder, "mem.yaml")
        with open(config_path, "w") as stream:
            yaml.safe_dump({k: v for k, v in truth["config"].items() if k in configuration.DEFAULTS}, stream)
        base = ["rosrun", "lidar_sweep", "bag_to_cloud", path, "--config", config_path, "--quiet"]
        full, _ = peak_memory_of(base + ["-o", os.path.join(folder, "m.ply")])
        points = read_cloud(os.path.join(folder, "m.ply")).size
        voxel, _ = peak_memory_of(base + ["-o", os.path.join(folder, "v.ply"), "--voxel", "0.05"])
        voxels = read_cloud(os.path.join(folder, "v.ply")).size
        print("  %8.0f %8d %10.1f | %8.0f (%7d pts) %8.0f (%6d pts)" % (
            duration, truth["counts"]["scans"], os.path.getsize(path) / 1e6, full, points, voxel, voxels))
        os.remove(path)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="shorter recordings")
    parser.add_argument("--out", help="keep the recordings in this folder")
    args = parser.parse_args()
    folder = args.out or tempfile.mkdtemp(prefix="bench_offline_")
    # bag_to_cloud sets glibc's heap for its chunks (lidar_sweep.heap) when it runs; set here from the start, so
    # every way measured in this process, rosbag's too, runs with the same allocator settings.
    heap.keep_freed_memory()
    os.makedirs(folder, exist_ok=True)
    rows = accuracy_table(folder, 20.0 if args.quick else 40.0)
    print_accuracy(rows, 10.0)
    throughput(folder, 60.0 if args.quick else 300.0)
    memory(folder, (60, 240) if args.quick else (60, 240, 600))
    return 0


if __name__ == "__main__":
    sys.exit(main())
