"""Benchmark of calibrate_sweep: simulated recordings with known truth, over servo lags and both
mounts; the calibration's errors, its runtime, and the scene-surface RMS of the cloud built with the
estimates next to the one built with the true values.

    python3 bench/bench_calibration.py [--lags 0 0.05 0.1 0.15] [--duration 60] [--mounts perpendicular parallel]

Each recording: `sweep_sim --scene room --duration D --speed 30 --lag L --config RIG.yaml` (the rig's true
mounting offset and tilt below), calibrated by `rosrun lidar_sweep calibrate_sweep` from a start configuration
that knows only the mount preset and the scan stamp convention (lag 0, no offset, no tilt). Offset error: the
part across the servo axis (along it is not observable); tilt error: the rotation between estimated and true
R_m less its part about the axis (not observable; the same as the servo zero). Goals: lag within 2 ms,
offsets within 3 mm, tilt within 0.2 deg, cloud RMS within 5 % of the true-value cloud's, under 30 s for a
60 s recording. Exit status 0.
"""
import argparse
import math
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np
import yaml

from lidar_sweep import bagread
from lidar_sweep import config as configuration
from lidar_sweep.assembler import SweepAssembler
from lidar_sweep.geometry import mount_from_config
from lidar_sweep.scene import load_scene, surface_error
from lidar_sweep.timing import ScanBatch

# The simulated rigs: offsets across the servo axis and tilts that are not a rotation about it.
RIGS = {
    "perpendicular": {"mount": "perpendicular", "mount_xyz": [0.02, -0.012, 0.0], "mount_rpy": [1.5, 0.6, 0.0]},
    "parallel": {"mount": "parallel", "mount_xyz": [0.0, 0.015, -0.01], "mount_rpy": [0.0, 1.2, -0.7]},
}


def simulate(folder, mount, lag, duration, seed, scene):
    rig_path = os.path.join(folder, "rig_%s.yaml" % mount)
    with open(rig_path, "w") as stream:
        yaml.safe_dump(RIGS[mount], stream)
    bag = os.path.join(folder, "%s_%03d.bag" % (mount, int(round(lag * 1000))))
    subprocess.run(["rosrun", "lidar_sweep", "sweep_sim", "--scene", scene, "--config", rig_path, "--duration",
                    str(duration), "--speed", "30", "--lag", str(lag), "--seed", str(seed), "-o", bag],
                   check=True, stdout=subprocess.DEVNULL)
    with open(bag[:-4] + ".truth.yaml") as stream:
        truth = yaml.safe_load(stream)
    return bag, truth


def read_all(bag):
    reader = bagread.BagReader(bag)
    scans, times, values = [], [], []
    scan_id = [c.id for c in reader.connections_on("/scan")]
    angle_id = [c.id for c in reader.connections_on("/servo/angle")]
    for messages, _ in reader.chunk_messages(scan_id + angle_id):
        for conn in angle_id:
            t, v, _ = bagread.decode_angles(messages[conn], "lidar_sweep/ServoAngle")
            times.append(t)
            values.append(v)
        for conn in scan_id:
            scans.append(bagread.decode_scans(messages[conn]).batch)
    reader.close()
    return ScanBatch.concatenate(scans), np.concatenate(times), np.concatenate(values)


def cloud_rms(data, config, scene, sample=60000):
    batch, times, values = data
    assembler = SweepAssembler(config)
    order = np.argsort(times)
    assembler.add_angles(times[order], values[order])
    assembler.add_scans(batch)
    points = np.concatenate([p.cloud.points for p in assembler.process(final=True)])
    rng = np.random.default_rng(0)
    pick = rng.choice(len(points), min(sample, len(points)), replace=False)
    return surface_error(scene, points[pick])["rms"]


def tilt_error(estimated, true, axis):
    """Angle (rad) of the rotation between two R_m, leaving out its part about the servo axis (gauge)."""
    relative = estimated @ true.T
    angle = math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(relative) - 1.0))))
    if angle < 1e-12:
        return 0.0
    w = np.array([relative[2, 1] - relative[1, 2], relative[0, 2] - relative[2, 0],
                  relative[1, 0] - relative[0, 1]]) / (2.0 * math.sin(angle)) * angle
    return float(np.linalg.norm(w - (w @ axis) * axis))


def run_one(folder, mount, lag, duration, seed, scene_name):
    bag, truth = simulate(folder, mount, lag, duration, seed, scene_name)
    true_config = configuration.validate(truth["config"])
    start_path = os.path.join(folder, "start_%s.yaml" % mount)
    with open(start_path, "w") as stream:
        stream.write("mount: %s\nscan_stamp: end\n" % mount)
    start = configuration.validate({"mount": mount, "scan_stamp": "end"})
    out = bag[:-4] + ".calibrated.yaml"
    # The real tool, timed as a user would see it (start-up, reading the bag, estimation, writing).
    started = time.perf_counter()
    process = subprocess.run(["rosrun", "lidar_sweep", "calibrate_sweep", bag, "--config", start_path, "-o", out],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True)
    elapsed = time.perf_counter() - started
    if process.returncode != 0:
        raise SystemExit("calibrate_sweep failed on %s: %s" % (bag, process.stderr.strip()))
    with open(out) as stream:
        text = stream.read()
    estimated = configuration.validate(yaml.safe_load(text))
    lag_sigma = re.search(r"^#\s+lag\s+\S+ ms \+/- (\S+) ms", text, re.M)
    kept = re.findall(r"^#\s+(\w+)\s+not estimated", text, re.M)
    true_mount, est_mount = mount_from_config(true_config), mount_from_config(estimated)
    u = true_mount.axis
    d_offset = est_mount.offset - true_mount.offset
    offset_error = float(np.linalg.norm(d_offset - (d_offset @ u) * u))
    scene = load_scene(scene_name)
    data = read_all(bag)
    return {"mount": mount, "lag": lag, "lag_error": estimated["servo_lag"] - true_config["servo_lag"],
            "lag_sigma": float(lag_sigma.group(1)) * 1e-3 if lag_sigma else math.nan,
            "offset_error": offset_error, "tilt_error": tilt_error(est_mount.rotation, true_mount.rotation, u),
            "runtime": elapsed, "rms_start": cloud_rms(data, start, scene),
            "rms_true": cloud_rms(data, true_config, scene), "rms_est": cloud_rms(data, estimated, scene),
            "kept": kept, "warnings": process.stderr.count("warning:")}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lags", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.15])
    parser.add_argument("--mounts", nargs="+", default=["perpendicular", "parallel"])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--scene", default="room", help="sweep_sim scene (default %(default)s)")
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_calibration_") as folder:
        for mount in args.mounts:
            for lag in args.lags:
                rows.append(run_one(folder, mount, lag, args.duration, args.seed, args.scene))
                row = rows[-1]
                print("  done %s lag %.0f ms in %.1f s" % (mount, 1e3 * lag, row["runtime"]), flush=True)
    print()
    rigs = "; ".join("%s xyz %s m rpy %s deg" % (m, RIGS[m]["mount_xyz"], RIGS[m]["mount_rpy"]) for m in args.mounts)
    print("calibrate_sweep (the CLI, wall-clock runtime) on %g s sweep_sim recordings of scene %s at 30 deg/s "
          "(seed %d); true rigs: %s" % (args.duration, args.scene, args.seed, rigs))
    header = ("mount", "lag ms", "lag err ms", "lag 1σ ms", "offset err mm", "tilt err deg", "runtime s",
              "RMS start mm", "RMS true mm", "RMS est mm", "est/true", "kept")
    print(" | ".join(header))
    print(" | ".join("---" for _ in header))
    failures = []
    for row in rows:
        ratio = row["rms_est"] / row["rms_true"]
        print(" | ".join([row["mount"], "%.0f" % (1e3 * row["lag"]), "%+.2f" % (1e3 * row["lag_error"]),
                          "%.2f" % (1e3 * row["lag_sigma"]), "%.2f" % (1e3 * row["offset_error"]),
                          "%.3f" % math.degrees(row["tilt_error"]), "%.1f" % row["runtime"],
                          "%.2f" % (1e3 * row["rms_start"]), "%.2f" % (1e3 * row["rms_true"]),
                          "%.2f" % (1e3 * row["rms_est"]), "%.3f" % ratio, ",".join(row["kept"]) or "-"]))
        for ok, what in ((abs(row["lag_error"]) <= 2e-3, "lag"), (row["offset_error"] <= 3e-3, "offset"),
                         (math.degrees(row["tilt_error"]) <= 0.2, "tilt"), (ratio <= 1.05, "RMS"),
                         (row["runtime"] <= 30.0, "runtime")):
            if not ok:
                failures.append("%s lag %.0f ms: %s" % (row["mount"], 1e3 * row["lag"], what))
    print()
    print("goals (lag 2 ms, offset 3 mm, tilt 0.2 deg, RMS +5 %%, 30 s): %s" % (
        "all met" if not failures else "missed: " + "; ".join(failures)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
