"""Bench of the live pipeline, printed side by side in one run:

1. In process, on the same simulated scans: the sweep_assembler node's per-scan work (LaserScan -> ScanBatch,
   hold until covered, per-beam interpolated projection) and per-pass publishing work (PointCloud2 built and
   serialised, obstacle scan), beside laser_geometry's LaserProjection.projectLaser (no sweep, no per-beam
   angle) on the very same LaserScan messages.
2. Live: the simulator node at 10 Hz into the real sweep_assembler node on a private roscore: the node's CPU
   share (from /proc) and the latency from each pass's last beam to its cloud being published (the node's own
   measure) and received by a subscriber (rosbag record's receive time).

Run: make bench (or, in the ROS environment, python3 bench/bench_live.py). Exits 0; prints a table.
"""
import io
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))

LIVE_SECONDS = 30.0
SPEED, LAG = 30.0, 0.05


def simulated_messages(seconds=24.0):
    """(scans, angles): LaserScan messages and (stamp, angle) samples of the room, as the live simulator sends."""
    from lidar_sweep.geometry import Mount
    from lidar_sweep.nodes.sweep_sim_node import scan_message
    from lidar_sweep.scene import load_scene
    from lidar_sweep.sim import RigSimulator, ServoModel
    t0 = 1700000000.0
    sim = RigSimulator(load_scene("room"), Mount.preset("perpendicular"),
                       servo=ServoModel(speed=SPEED, lag=LAG, t_ref=t0), seed=5)
    scans = [scan_message(r, k, "laser", "start") for k, r in enumerate(sim.revolutions(seconds, t0=t0))]
    stamps, angles = sim.angle_samples(seconds, t0=t0)
    return scans, list(zip(stamps.tolist(), angles.tolist()))


def bench_in_process(scans, angles):
    """Both front ends from the same serialised LaserScan bytes: the node's path (numpy_msg deserialisation,
    ScanBatch, held until covered, projected in batches when due) and projectLaser's (rospy deserialisation,
    projection). Angle messages are fed between the scans as they would arrive."""
    from laser_geometry import LaserProjection
    from rospy.numpy_msg import numpy_msg
    from sensor_msgs.msg import LaserScan

    from lidar_sweep import config as configuration
    from lidar_sweep.live import DEFAULT_PROCESS_PERIOD, LiveAssembler
    from lidar_sweep.obstacle import ObstacleScanGeometry, nearest_per_bearing
    from lidar_sweep.rosmsg import batch_from_scan, cloud_to_msg

    wire = []
    for msg in scans:
        buffer = io.BytesIO()
        msg.serialize(buffer)
        wire.append(buffer.getvalue())
    config = configuration.validate({"servo_lag": LAG, "scan_stamp": "start"})
    assembler = LiveAssembler(config)
    geometry = ObstacleScanGeometry.full_circle(360, config["range_min"], config["range_max"])
    numpy_scan = numpy_msg(LaserScan)
    per_scan, per_angle, per_pass, pass_sizes = [], [], [], []
    k = 0
    for msg, data in zip(scans, wire):
        arrival = msg.header.stamp.to_sec() + msg.scan_time
        while k < len(angles) and angles[k][0] + 0.001 <= arrival:
            started = time.perf_counter()
            assembler.add_angles(np.array([angles[k][0]]), np.array([angles[k][1]]))
            passes = assembler.process() if assembler.pending_scans and assembler.pass_end_known else []
            per_angle.append(time.perf_counter() - started)
            k += 1
        started = time.perf_counter()
        scan = numpy_scan()
        scan.deserialize(data)
        assembler.add_scans(batch_from_scan(scan))
        passes += assembler.process() if assembler.should_process(DEFAULT_PROCESS_PERIOD) else []
        per_scan.append(time.perf_counter() - started)
        for sweep_pass in passes:
            started = time.perf_counter()
            cloud_msg = cloud_to_msg(sweep_pass.cloud)
            buffer = io.BytesIO()
            cloud_msg.serialize(buffer)
            nearest_per_bearing(sweep_pass.cloud.points, geometry, config["min_height"], config["max_height"])
            per_pass.append(time.perf_counter() - started)
            pass_sizes.append(sweep_pass.cloud.size)
    projector = LaserProjection()
    per_projection = []
    for data in wire:
        started = time.perf_counter()
        scan = LaserScan()
        scan.deserialize(data)
        projector.projectLaser(scan)
        per_projection.append(time.perf_counter() - started)
    return {"scan": per_scan, "angle": per_angle, "pass": per_pass, "pass_points": pass_sizes,
            "projectLaser": per_projection, "beams": float(np.mean([len(m.ranges) for m in scans]))}


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_seconds(pid):
    with open("/proc/%d/stat" % pid) as stream:
        fields = stream.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_live(tmp, seconds=LIVE_SECONDS, **node_params):
    """The simulator node and the assembler node on a private roscore for ``seconds``."""
    from lidar_sweep.rosmsg import msg_to_cloud

    from test_live_support import Processes, assembler_argv, read_recording, record_argv, sim_argv, subscribed, wait_for
    port = _free_port()
    uri = "http://127.0.0.1:%d" % port
    os.environ.update(ROS_MASTER_URI=uri, ROS_HOSTNAME="127.0.0.1", ROS_LOG_DIR=str(tmp / "log"))
    procs = Processes(tmp)
    try:
        core = procs.start("roscore", ["roscore", "-p", str(port)])
        import rosgraph
        wait_for(lambda: rosgraph.is_master_online(uri), 30, "roscore", procs=procs)
        node = procs.start("assembler", assembler_argv("sweep_assembler", "/", servo_lag=LAG, scan_stamp="start",
                                                              **node_params))
        recording = tmp / "bench.bag"
        recorder = procs.start("record", record_argv(recording, ["/sweep/cloud", "/diagnostics"], "bench_recorder"))
        wait_for(subscribed("/scan", "/sweep_assembler"), 30, "the assembler", procs=procs)
        wait_for(subscribed("/sweep/cloud", "/bench_recorder"), 30, "the recorder", procs=procs)
        sim = procs.start("sim", sim_argv("sweep_sim", "/", "--speed", str(SPEED), "--lag", str(LAG),
                                          "--duration", str(seconds + 2)))
        time.sleep(2.0)                         # start-up (imports, connections) is not the steady state
        cpu0, sim0, wall0 = _cpu_seconds(node.pid), _cpu_seconds(sim.pid), time.monotonic()
        time.sleep(seconds - 2.0)
        cpu1, sim1, wall1 = _cpu_seconds(node.pid), _cpu_seconds(sim.pid), time.monotonic()
        running_until = time.time()           # rosbag record stamps with the wall clock here
        sim.wait(60)
        time.sleep(2.0)
        procs.stop(recorder)
        received = []
        for t, msg in read_recording(recording, "/sweep/cloud"):
            cloud = msg_to_cloud(msg)
            received.append(t - float(cloud.times.max()))
        diagnostics = {}
        for t, msg in read_recording(recording, "/diagnostics"):
            for status in msg.status:
                if status.name.startswith("sweep_assembler:") and t <= running_until:
                    diagnostics = {v.key: v.value for v in status.values}   # the last one while running
        del core
        return {"cpu": (cpu1 - cpu0) / (wall1 - wall0), "sim_cpu": (sim1 - sim0) / (wall1 - wall0),
                "received_latency": received, "diagnostics": diagnostics}
    finally:
        procs.close()


def ms(values):
    values = np.asarray(values, dtype=float) * 1000.0
    return "%8.3f %8.3f %8.3f" % (values.mean(), np.percentile(values, 95), values.max())


def best_of(scans, angles, rounds=5):
    """Each front end's round with the least total time (the machine is shared: the least disturbed one)."""
    runs = [bench_in_process(scans, angles) for _ in range(rounds)]
    best = dict(min(runs, key=lambda r: sum(r["scan"]) + sum(r["angle"])))
    best["projectLaser"] = min((r["projectLaser"] for r in runs), key=sum)
    return best


def main():
    scans, angles = simulated_messages()
    results = best_of(scans, angles)
    with tempfile.TemporaryDirectory(prefix="bench_live_") as folder:
        tmp = Path(folder)
        for name in ("plain", "rolling"):
            (tmp / name / "log").mkdir(parents=True)
        live = bench_live(tmp / "plain")
        rolling = bench_live(tmp / "rolling", seconds=20.0, rolling_window=2.0, live_rate=5.0)
    speedup = np.mean(results["projectLaser"]) / np.mean(results["scan"])
    scan_period = 0.1
    print("bench_live: room scene, perpendicular mount, %.0f deg/s, %d scans of %.0f beams on average, "
          "%d passes of %.0f points on average" % (SPEED, len(scans), results["beams"], len(results["pass"]),
                                                   np.mean(results["pass_points"]) if results["pass"] else 0))
    print("%-62s %8s %8s %8s" % ("in process, same LaserScan messages, best of 5 rounds (ms)", "mean", "p95", "max"))
    print("%-62s %s" % ("sweep_assembler per scan (bytes -> held -> per-beam projected)", ms(results["scan"])))
    print("%-62s %s" % ("sweep_assembler per servo angle message", ms(results["angle"])))
    print("%-62s %s" % ("sweep_assembler per pass (PointCloud2 + serialise + obstacles)", ms(results["pass"])))
    print("%-62s %s" % ("laser_geometry projectLaser per scan (bytes -> deserialised -> cloud)",
                        ms(results["projectLaser"])))
    print("%-62s %8.1f x   (goal >= 4 x)" % ("per-scan speed-up over projectLaser", speedup))
    d = live["diagnostics"]
    print("live: sweep_sim node at 10 Hz -> sweep_assembler node, %.0f s" % LIVE_SECONDS)
    print("%-62s %7.2f %%   (goal < 5 %% of one core)" % ("sweep_assembler CPU share", 100 * live["cpu"]))
    print("%-62s %7.2f %%" % ("(sweep_sim node CPU share, for reference)", 100 * live["sim_cpu"]))
    print("%-62s %7.2f %%" % ("sweep_assembler CPU share with a 2 s rolling cloud at 5 Hz", 100 * rolling["cpu"]))
    if live["received_latency"]:
        print("%-62s %s   (goal < %.0f ms)" % ("latency last beam -> cloud received (ms) mean p95 max",
                                              ms(live["received_latency"]), scan_period * 1000))
    for key in ("pass latency (ms) mean", "pass latency (ms) max", "scan processing (ms) mean",
                "scan processing (ms) max", "pass publishing (ms) mean", "pass publishing (ms) max",
                "passes published", "scans dropped", "scan rate (Hz)", "angle rate (Hz)", "sweep period (s)"):
        if key in d:
            print("%-62s %8s" % ("node diagnostics: " + key, d[key]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
