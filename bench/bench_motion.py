"""Moving-robot bench (make bench): a rig that drives while it sweeps, side by side in one run.

For both mounts and three drives (a circle at 0.25 m/s turning 25 °/s, spinning in place at 30 °/s,
stop-and-go on the circle), with exact odometry and odometry stamped 20 ms and 50 ms late, the accuracy of
the cloud against the simulator's ground truth (the scene; with exact odometry values, odom is the world):
  (a) no compensation: each pass's cloud stays in sweep_base and is placed by the pose at its stamp,
  (b) one pose per scan, at the scan's header stamp (laser_assembler's fixed_frame),
  (c) per beam: bag_to_cloud --fixed-frame odom (the pose at every beam's own time).
Then the cost: the assembler's time per scan with and without the fixed frame on the same recording.
Every figure is printed from this run; nothing is asserted. Usage: bench/bench_motion.py [--quick] [--out DIR]
"""
import argparse
import os
import tempfile
import time

import numpy as np
from bench_offline import errors, rig_config, simulate  # the same recordings and measures as the offline bench

from lidar_sweep import bagread, beams, heap
from lidar_sweep.assembler import SweepAssembler
from lidar_sweep.geometry import mount_from_config
from lidar_sweep.poses import FixedFramePoses
from lidar_sweep.scene import Scene

MOUNTS = ("perpendicular", "parallel")
DRIVES = (("circle", ["--motion", "circle"]), ("spin", ["--motion", "spin"]),
          ("stop-and-go", ["--motion", "stop-and-go"]))
LATENCIES = (0.0, 0.02, 0.05)
COST_ROUNDS = 15


def read(path):
    recording = bagread.SweepRecording(path)
    try:
        chunks = list(recording.chunks())
    finally:
        recording.close()
    return chunks


def transforms(path):
    recording = bagread.SweepRecording(path)
    try:
        return recording.transforms()
    finally:
        recording.close()


def assemble(chunks, config, poses=None):
    assembler = SweepAssembler(config, streaming=False, poses=poses)
    for chunk in chunks:
        assembler.add_angles(chunk.angle_times, chunk.angles)
        assembler.add_scans(chunk.scans.batch)
    started = time.perf_counter()
    passes = assembler.process(final=True)
    return passes, time.perf_counter() - started, assembler.scans.get("read", 0)


def per_pass_at_stamp(passes, store):
    """(a): each pass's sweep_base cloud placed by the pose at the pass's stamp."""
    pieces = []
    for sweep_pass in passes:
        cloud = sweep_pass.cloud
        pose = store.lookup("odom", cloud.frame_id, np.full(cloud.size, cloud.stamp))
        pieces.append(pose.apply(cloud.points)[pose.ok])
    return np.concatenate(pieces)


def per_scan_pose(chunks, config, store):
    """(b): every beam of a scan moved by the one pose at the scan's header stamp, through the same beam
    pipeline as the assembler (angles per beam)."""
    mount = mount_from_config(config)
    angle_times = np.concatenate([c.angle_times for c in chunks])
    angle_values = np.concatenate([c.angles for c in chunks])
    order = np.argsort(angle_times, kind="stable")
    angle_times, angle_values = angle_times[order], angle_values[order]
    pieces = []
    for chunk in chunks:
        batch = chunk.scans.batch
        candidates, _ = beams.candidate_beams(batch, config)
        angles, ok = beams.servo_angles(angle_times, angle_values, candidates.times, config["servo_lag"],
                                        config["max_angle_gap"])
        pose = store.lookup("odom", config["frame_id"], batch.stamp[candidates.scan])
        keep = ok & pose.ok
        points = beams.project(mount, candidates.select(keep), angles[keep], pose.select(keep))
        pieces.append(points)
    return np.concatenate(pieces)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="short recordings, exact odometry only")
    parser.add_argument("--out", help="folder for the recordings (default: a temporary one)")
    args = parser.parse_args()
    heap.keep_freed_memory()     # as bag_to_cloud, whose assembler is measured here, runs (lidar_sweep.heap)
    duration = "12" if args.quick else "30"
    latencies = LATENCIES[:1] if args.quick else LATENCIES
    folder = args.out or tempfile.mkdtemp(prefix="bench_motion_")
    os.makedirs(folder, exist_ok=True)
    print("moving rig: %s s recordings (room scene, servo ±90° at 30 °/s, lag 50 ms known); error against the "
          "true surfaces, RMS / p95 in mm" % duration)
    print("%-13s %-12s %-9s %18s %18s %18s" % ("mount", "drive", "odom late", "(a) none", "(b) pose per scan",
                                             "(c) per beam"))
    cost = None
    for mount in MOUNTS:
        for drive, drive_args in DRIVES:
            for latency in latencies:
                name = "%s_%s_%d" % (mount, drive, int(latency * 1000))
                path, truth = simulate(folder, name, "--mount", mount, "--duration", duration,
                                       "--odom-latency", str(latency), *drive_args)
                scene = Scene.from_dict(truth["scene"])
                config = rig_config(truth)
                moving = rig_config(truth, fixed_frame="odom")
                chunks = read(path)
                store = transforms(path)
                plain, plain_seconds, scans = assemble(chunks, config)
                compensated, fixed_seconds, _ = assemble(chunks, moving, FixedFramePoses(store, "odom"))
                row = [errors(scene, per_pass_at_stamp(plain, store)),
                       errors(scene, per_scan_pose(chunks, config, store)),
                       errors(scene, np.concatenate([p.cloud.points for p in compensated]))]
                print("%-13s %-12s %6.0f ms %s" % (mount, drive, 1000 * latency, " ".join(
                    "%8.1f / %7.1f" % pair for pair in row)))
                if cost is None and latency == 0.0:
                    cost = (scans, plain_seconds, fixed_seconds, path, chunks, config, moving, store)
    scans, _, _, path, chunks, config, moving, store = cost
    # Without and with the fixed frame in rounds of one each, their order alternating: this machine's speed
    # drifts within minutes by more than the fixed frame adds, so each round's ratio compares like with like.
    plain_seconds, fixed_seconds = [], []
    for round_number in range(COST_ROUNDS):
        ways = [(plain_seconds, config, None), (fixed_seconds, moving, store)]
        for seconds, rig, poses_from in (ways if round_number % 2 else ways[::-1]):
            seconds.append(assemble(chunks, rig, None if poses_from is None else
                                    FixedFramePoses(poses_from, "odom"))[1])
    ratios = np.array(fixed_seconds) / np.array(plain_seconds)
    print("cost (assembler, %d scans of %s, %d rounds, interleaved): %.3f ms per scan without the fixed frame, "
          "%.3f ms with (best rounds); with / without %.2fx (median of the rounds' ratios; quartiles %.2f-%.2f; "
          "best against best %.2fx)" % (scans, os.path.basename(path), COST_ROUNDS, 1000 * min(plain_seconds) / scans,
                                       1000 * min(fixed_seconds) / scans, np.median(ratios),
                                       np.percentile(ratios, 25), np.percentile(ratios, 75),
                                       min(fixed_seconds) / min(plain_seconds)))


if __name__ == "__main__":
    main()
