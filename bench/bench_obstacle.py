"""Obstacle scan while the robot turns (make bench): the live simulator node spinning in place at 30 °/s (and
driving a circle at 0.25 m/s, 25 °/s) into the real sweep_assembler node on a private roscore, with
~fixed_frame odom and without, side by side in one run.

Each sweep/obstacle_scan message says, per bearing, how far the nearest obstacle in the height band is, in
frame_id as it is at the message's stamp. Its points are put into the world by the robot's TRUE pose at that
stamp (the simulator's ground truth) and their distance from the true surfaces is measured (the smallest over
the height band, as the scan does not say at which height the obstacle was). Goal: p95 <= 30 mm with the
fixed frame. Prints a table; asserts nothing. Usage: bench/bench_obstacle.py [--seconds S]
"""
import argparse
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))

T0 = 1700000000.0
SPEED, LAG = 30.0, 0.05
MIN_HEIGHT, MAX_HEIGHT = -0.1, 1.5
DRIVES = (("spin", ["--motion", "spin"]), ("circle", ["--motion", "circle"]))


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(tmp, drive_args, seconds, fixed_frame, bins):
    """The obstacle scans the node published, as (stamp, frame, ranges, angle_min, angle_increment)."""
    import rosgraph

    from test_live_support import Processes, assembler_argv, read_recording, record_argv, sim_argv, subscribed, wait_for
    port = _free_port()
    uri = "http://127.0.0.1:%d" % port
    os.environ.update(ROS_MASTER_URI=uri, ROS_HOSTNAME="127.0.0.1", ROS_LOG_DIR=str(tmp / "log"))
    procs = Processes(tmp)
    try:
        procs.start("roscore", ["roscore", "-p", str(port)])
        wait_for(lambda: rosgraph.is_master_online(uri), 30, "roscore", procs=procs)
        params = dict(servo_lag=LAG, scan_stamp="start", rolling_window=2.0, live_rate=5.0,
                      min_height=MIN_HEIGHT, max_height=MAX_HEIGHT, obstacle_bins=bins)
        if fixed_frame:
            params["fixed_frame"] = fixed_frame
        procs.start("assembler", assembler_argv("sweep_assembler", "/", **params))
        recording = tmp / "obstacles.bag"
        recorder = procs.start("record", record_argv(recording, ["/sweep/obstacle_scan"], "bench_recorder"))
        wait_for(subscribed("/scan", "/sweep_assembler"), 30, "the assembler", procs=procs)
        wait_for(subscribed("/sweep/obstacle_scan", "/bench_recorder"), 30, "the recorder", procs=procs)
        sim = procs.start("sim", sim_argv("sweep_sim", "/", "--speed", str(SPEED), "--lag", str(LAG), "--t0",
                                          str(T0), "--duration", str(seconds), *drive_args))
        sim.wait(seconds + 60)
        time.sleep(2.0)
        procs.stop(recorder)
        return [(m.header.stamp.to_sec(), m.header.frame_id, np.array(m.ranges, dtype=float), m.angle_min,
                 m.angle_increment) for _, m in read_recording(recording, "/sweep/obstacle_scan")]
    finally:
        procs.close()


def errors(scans, base, scene, skip_until):
    """Distances (m) of the obstacle scans' points from the true surfaces, scans after ``skip_until`` only (the
    first pass is still being collected before it)."""
    heights = np.linspace(MIN_HEIGHT, MAX_HEIGHT, 33)
    out = []
    for stamp, _frame, ranges, angle_min, increment in scans:
        if stamp < skip_until:
            continue
        bearings = angle_min + increment * np.arange(ranges.size)
        ok = np.isfinite(ranges)
        if not ok.any():
            continue
        x, y = ranges[ok] * np.cos(bearings[ok]), ranges[ok] * np.sin(bearings[ok])
        rotation, translation = base.sweep_base_pose(np.array([stamp]))
        best = np.full(x.size, np.inf)
        for z in heights:
            local = np.stack([x, y, np.full(x.size, z)], axis=1)
            world = local @ rotation[0].T + translation[0]
            best = np.minimum(best, scene.distance(world))
        out.append(best)
    return np.concatenate(out) if out else np.zeros(0)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=24.0, help="seconds each live run lasts")
    parser.add_argument("--bins", type=int, default=720, help="~obstacle_bins (default %(default)s, the node's)")
    args = parser.parse_args()
    from lidar_sweep.robot_motion import RobotBase
    from lidar_sweep.scene import load_scene
    scene = load_scene("room")
    print("obstacle scan while the robot moves: live sweep_sim -> sweep_assembler, %.0f s each, servo %.0f deg/s, "
          "2 s rolling cloud at 5 Hz, %d bins; distance of the scan's points from the true surfaces (mm)" % (
              args.seconds, SPEED, args.bins))
    print("%-8s %-22s %8s %8s %8s %8s" % ("drive", "node", "scans", "median", "p95", "points"))
    with tempfile.TemporaryDirectory(prefix="bench_obstacle_") as folder:
        for drive, drive_args in DRIVES:
            base = RobotBase(drive, t_start=T0)
            for fixed in ("odom", ""):
                tmp = Path(folder) / ("%s_%s" % (drive, fixed or "none"))
                (tmp / "log").mkdir(parents=True)
                scans = run(tmp, drive_args, args.seconds, fixed, args.bins)
                distances = errors(scans, base, scene, T0 + 8.0)
                label = "~fixed_frame odom" if fixed else "no fixed frame"
                if distances.size:
                    print("%-8s %-22s %8d %8.1f %8.1f %8d" % (drive, label, len(scans), 1000 * np.median(distances),
                                                           1000 * np.percentile(distances, 95), distances.size))
                else:
                    print("%-8s %-22s %8d   (no obstacle points)" % (drive, label, len(scans)))
    print("goal: p95 <= 30 mm with the fixed frame while turning")
    return 0


if __name__ == "__main__":
    sys.exit(main())
