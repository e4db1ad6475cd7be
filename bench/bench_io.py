"""Output bench (make bench): cloud files written by lidar_sweep's NumPy writers against Open3D's writer and
against the raw disk write of the same bytes; and the whole-process time of short bag_to_cloud jobs against
Python's own start-up and its import of NumPy and rospy.

Every figure is printed from this run (best of --repeat); nothing is asserted.
Usage: bench/bench_io.py [--points N] [--repeat K] [--out DIR]
"""
import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from lidar_sweep.cloud import Cloud
from lidar_sweep.cloud_io import cloud_header, write_cloud
from lidar_sweep.tools import sweep_sim

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOOL = os.path.join(REPO, "scripts", "bag_to_cloud")


def best_of(function, repeat):
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return min(times)


def fsync_file(path):
    with open(path, "rb+") as stream:
        os.fsync(stream.fileno())


def sample_cloud(count, seed=0):
    rng = np.random.default_rng(seed)
    return Cloud(rng.uniform(-10, 10, (count, 3)), rng.uniform(0, 255, count).astype(np.float32),
                 1700000000.0 + np.sort(rng.uniform(0, 600, count)))


def writer_table(folder, count, repeat):
    import open3d as o3d
    cloud = sample_cloud(count)
    tensor = o3d.t.geometry.PointCloud()
    tensor.point.positions = o3d.core.Tensor(cloud.points.astype(np.float32))
    tensor.point.intensity = o3d.core.Tensor(cloud.intensity.reshape(-1, 1))
    tensor.point.t = o3d.core.Tensor((cloud.times - cloud.stamp).astype(np.float32).reshape(-1, 1))
    records = cloud.structured()
    rows = [("both: convert the Cloud to the file layout (Cloud.structured: float64 -> float32 records)",
             best_of(cloud.structured, repeat), records.nbytes)]
    for suffix in (".ply", ".pcd"):
        header = cloud_header(suffix, count, cloud)
        size = len(header) + records.nbytes
        raw = os.path.join(folder, "raw" + suffix)
        ours = os.path.join(folder, "ours" + suffix)
        theirs = os.path.join(folder, "open3d" + suffix)

        def raw_write(sync, raw=raw, header=header):
            with open(raw, "wb") as stream:
                stream.write(header)
                stream.write(records.view(np.uint8))
                if sync:
                    stream.flush()
                    os.fsync(stream.fileno())

        def open3d_write(sync, theirs=theirs):
            o3d.t.io.write_point_cloud(theirs, tensor, write_ascii=False)
            if sync:
                fsync_file(theirs)
        kind = suffix[1:].upper()
        rows += [
            ("%s: raw write of the same bytes (one write, page cache)" % kind, best_of(lambda: raw_write(False),
                                                                                   repeat), size),
            ("%s: raw write of the same bytes + fsync" % kind, best_of(lambda: raw_write(True), repeat), size),
            ("%s: lidar_sweep write_cloud (convert, write, fsync, read back, rename)" % kind,
             best_of(lambda ours=ours: write_cloud(ours, cloud), repeat), os.path.getsize(ours)),
            ("%s: Open3D t.io.write_point_cloud (page cache)" % kind, best_of(lambda: open3d_write(False), repeat),
             os.path.getsize(theirs)),
            ("%s: Open3D t.io.write_point_cloud + fsync" % kind, best_of(lambda: open3d_write(True), repeat),
             os.path.getsize(theirs)),
        ]
    print("Cloud file writers, %d points (%.1f MB a file), best of %d:" % (count, records.nbytes / 1e6, repeat))
    print()
    print("| writer | s | MB/s |")
    print("| --- | ---: | ---: |")
    for name, seconds, size in rows:
        print("| %s | %.3f | %.0f |" % (name, seconds, size / 1e6 / seconds))
    print()


def process_table(folder, repeat):
    bag = os.path.join(folder, "rec5s.bag")
    with open(os.devnull, "w") as null:
        stdout, sys.stdout = sys.stdout, null
        try:
            status = sweep_sim.main(["--duration", "5", "-o", bag])
        finally:
            sys.stdout = stdout
    if status:
        raise SystemExit("sweep_sim failed")
    python = sys.executable
    out = os.path.join(folder, "rec5s.ply")
    commands = [
        ("python3 -c pass (interpreter start-up)", [python, "-c", "pass"]),
        ("python3 -c 'import numpy, rospy'", [python, "-c", "import numpy, rospy"]),
        ("bag_to_cloud --help", [python, TOOL, "--help"]),
        ("bag_to_cloud rec5s.bag -o rec5s.ply (5 s recording)", [python, TOOL, bag, "-o", out, "--quiet"]),
        ("bag_to_cloud rec5s.bag -o rec5s.pcd", [python, TOOL, bag, "-o", out[:-4] + ".pcd", "--quiet"]),
    ]
    if shutil.which("rosrun"):
        commands.append(("rosrun lidar_sweep bag_to_cloud rec5s.bag -o rec5s.ply (rospack's lookup included)",
                         ["rosrun", "lidar_sweep", "bag_to_cloud", bag, "-o", out, "--quiet"]))
    # Round robin, best of each: a busy machine slows every command alike instead of one of them.
    best = [float("inf")] * len(commands)
    for _ in range(repeat):
        for index, (_name, command) in enumerate(commands):
            started = time.perf_counter()
            subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
            best[index] = min(best[index], time.perf_counter() - started)
    rows = [(name, seconds) for (name, _), seconds in zip(commands, best)]
    reference = rows[1][1]
    print("Whole-process time, best of %d (5 s recording: %.1f MB, made by sweep_sim):" % (
        repeat, os.path.getsize(bag) / 1e6))
    print()
    print("| command | s | × import numpy, rospy |")
    print("| --- | ---: | ---: |")
    for name, seconds in rows:
        print("| %s | %.3f | %.2f |" % (name, seconds, seconds / reference))
    print()
    print("Goals: the 5 s recording to PLY in <= 2.5x the NumPy + rospy import; --help at Python's "
          "start-up speed.")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=3000000, help="points in the written cloud")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    parser.add_argument("--out", help="folder for the files (default: a temporary one, removed)")
    args = parser.parse_args()
    folder = args.out or tempfile.mkdtemp(prefix="bench_io.")
    os.makedirs(folder, exist_ok=True)
    try:
        writer_table(folder, args.points, args.repeat)
        process_table(folder, max(args.repeat, 5))
    finally:
        if not args.out:
            shutil.rmtree(folder)


if __name__ == "__main__":
    main()
