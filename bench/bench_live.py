"""Bench of the live pipeline, printed side by side in one run:

1. In process, on the same simulated scans: the sweep_assembler node's per-scan work (LaserScan -> ScanBatch,
   hold until covered, per-beam interpolated projection) and per-pass publishing work (PointCloud2 built and
   serialised, obstacle scan), beside laser_geometry's LaserProjection.projectLaser (no sweep, no per-beam
   angle) on the very same LaserScan messages.
2. Live: the simulator node at 10 Hz into the real sweep_assembler node on a private roscore, with a TF
   publisher (odom -> base_link at 50 Hz, 20 ms late, from a TransformBroadcaster) and a recorder of /tf (so
   the node's own sweep base -> laser transforms have a subscriber, as on a robot): the node's CPU share (from
   /proc) and the latency from each pass's last beam to its cloud being published (the node's own measure)
   and received by a subscriber (rosbag record's receive time).
3. The same with ~fixed_frame odom (the robot driving a circle): the per-scan time in process beside the one
   without (the node's pose hook fed serialised TF messages between the scans and angles as they arrive, 20 ms
   late, and processing when TF covers held scans, as the node's TF callback does), both for the scan
   callbacks alone and for all the callbacks a scan brings (scan, angles, TF), the node's CPU share at 10 Hz,
   and the latency from TF covering a pass's last beam (the first /tf message stamped at or after it, as
   received) to the pass's cloud received. Plain and fixed-frame runs alternate, three rounds each, and the
   medians are printed with every round's figure: this machine's CPU shares drift by more than the difference.

Run: make bench (or, in the ROS environment, python3 bench/bench_live.py). Exits 0; prints a table.
"""
import io
import math
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))

LIVE_SECONDS = 20.0
LIVE_ROUNDS = 3
SPEED, LAG = 30.0, 0.05


def simulated_messages(seconds=24.0):
    """(scans, angles): LaserScan messages and (stamp, angle) samples of the room, as the live simulator sends."""
    from lidar_sweep.geometry import Mount
    from lidar_sweep.rosmsg import revolution_to_msg
    from lidar_sweep.scene import load_scene
    from lidar_sweep.sim import RigSimulator, ServoModel
    t0 = 1700000000.0
    sim = RigSimulator(load_scene("room"), Mount.preset("perpendicular"),
                       servo=ServoModel(speed=SPEED, lag=LAG, t_ref=t0), seed=5)
    scans = [revolution_to_msg(r, k, "laser", "start") for k, r in enumerate(sim.revolutions(seconds, t0=t0))]
    stamps, angles = sim.angle_samples(seconds, t0=t0)
    return scans, list(zip(stamps.tolist(), angles.tolist()))


TF_LATE = 0.02     # s: odometry received this long after its stamp, in process as live


def tf_feed(scans, wobble=True):
    """(hook, messages): the node's pose hook (a LivePoses) holding base_link -> sweep_base (static), and
    odom -> base_link (test/test_motion_support: a 0.5 m circle at 0.25 m/s, with a pitch wobble or, ``wobble``
    False, on a level floor) at 50 Hz over the scans' time as (receive time, serialised TFMessage), received
    TF_LATE after their stamps, to be fed as they arrive."""
    from tf2_msgs.msg import TFMessage

    from lidar_sweep.nodes.tf_poses import LivePoses
    from lidar_sweep.poses import TransformStore

    import test_motion_support as motion

    def serialised(transform):
        buffer = io.BytesIO()
        TFMessage([transform]).serialize(buffer)
        return buffer.getvalue()

    first = scans[0].header.stamp.to_sec() - 1.0
    last = scans[-1].header.stamp.to_sec() + 1.0
    hook = LivePoses(TransformStore(keep=60.0), "odom")
    hook.add_message(serialised(motion.transform_msg("base_link", "sweep_base", first, *motion.SWEEP_ON_BASE)),
                     static=True)
    stamps = first + np.arange(int((last - first) * motion.TF_RATE) + 1) / motion.TF_RATE
    xyz, q = motion.base_in_odom(stamps, wobble=wobble)
    messages = [(t + TF_LATE, serialised(motion.transform_msg("odom", "base_link", t, p, r)))
                for t, p, r in zip(stamps, xyz, q)]
    return hook, messages


def bench_in_process(scans, angles, fixed_frame="", wobble=True):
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
    config = configuration.validate({"servo_lag": LAG, "scan_stamp": "start", "fixed_frame": fixed_frame})
    hook, tf_messages = None, []
    if fixed_frame:
        hook, tf_messages = tf_feed(scans, wobble)      # as the node gets them
        assembler = LiveAssembler(config, poses=hook, pose_wait=0.5)
    else:
        assembler = LiveAssembler(config)
    geometry = ObstacleScanGeometry.full_circle(360, config["range_min"], config["range_max"])
    numpy_scan = numpy_msg(LaserScan)
    per_scan, per_angle, per_tf, per_pass, pass_sizes = [], [], [], [], []
    cpu = {"scan": 0.0, "all": 0.0}   # CPU seconds: steadier than wall time on a shared machine
    k = j = 0
    for msg, data in zip(scans, wire):
        arrival = msg.header.stamp.to_sec() + msg.scan_time
        passes = []
        while True:
            # The angle and TF messages received before this scan, in the order they come.
            angle_at = angles[k][0] + 0.001 if k < len(angles) else math.inf
            tf_at = tf_messages[j][0] if j < len(tf_messages) else math.inf
            if min(angle_at, tf_at) > arrival:
                break
            started, cpu_started = time.perf_counter(), time.process_time()
            if angle_at <= tf_at:
                assembler.add_angles(np.array([angles[k][0]]), np.array([angles[k][1]]))
                passes += assembler.process() if assembler.pending_scans and assembler.pass_end_known else []
                per_angle.append(time.perf_counter() - started)
                k += 1
            else:
                # The node's TF callback: store it, and process if it now covers held scans of a pass that
                # can complete (sweep_assembler._on_tf).
                hook.add_message(tf_messages[j][1], static=False)
                if assembler.pass_end_known:
                    ends = assembler.held_scan_ends()
                    if ends.size and np.any(ends <= hook.covered_until("sweep_base")):
                        passes += assembler.process()
                per_tf.append(time.perf_counter() - started)
                j += 1
            cpu["all"] += time.process_time() - cpu_started
        started, cpu_started = time.perf_counter(), time.process_time()
        scan = numpy_scan()
        scan.deserialize(data)
        assembler.add_scans(batch_from_scan(scan))
        passes += assembler.process() if assembler.should_process(DEFAULT_PROCESS_PERIOD) else []
        per_scan.append(time.perf_counter() - started)
        cpu["scan"] += time.process_time() - cpu_started
        cpu["all"] += time.process_time() - cpu_started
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
    return {"scan": per_scan, "angle": per_angle, "tf": per_tf, "pass": per_pass, "pass_points": pass_sizes,
            "projectLaser": per_projection, "beams": float(np.mean([len(m.ranges) for m in scans])),
            "lookups": hook.lookups if hook is not None else 0, "scan_cpu": cpu["scan"], "all_cpu": cpu["all"]}


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_seconds(pid):
    with open("/proc/%d/stat" % pid) as stream:
        fields = stream.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_live(tmp, seconds=LIVE_SECONDS, odometry_late=None, **node_params):
    """The simulator node and the assembler node on a private roscore for ``seconds``; with ``odometry_late``
    also a TF publisher (odom -> base_link, stamped that late) and the latency from TF to the clouds."""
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
        topics = ["/sweep/cloud", "/diagnostics"] + (["/tf"] if odometry_late is not None else [])
        recorder = procs.start("record", record_argv(recording, topics, "bench_recorder"))
        if odometry_late is not None:
            procs.start("odometry", [sys.executable, REPO / "test" / "test_motion_support.py", "--late",
                                     str(odometry_late)],
                        env={"PYTHONPATH": "%s:%s" % (REPO / "test", os.environ.get("PYTHONPATH", ""))})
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
        received, after_tf = [], []
        tf_stamps, tf_received = np.zeros(0), np.zeros(0)
        if odometry_late is not None:
            tf = [(msg.transforms[0].header.stamp.to_sec(), t) for t, msg in read_recording(recording, "/tf")
                  if msg.transforms and msg.transforms[0].child_frame_id == "base_link"]
            tf_stamps, tf_received = np.array([s for s, _ in tf]), np.array([r for _, r in tf])
        for t, msg in read_recording(recording, "/sweep/cloud"):
            cloud = msg_to_cloud(msg)
            received.append(t - float(cloud.times.max()))
            covering = np.flatnonzero(tf_stamps >= float(cloud.times.max()))
            if covering.size:
                after_tf.append(t - tf_received[covering].min())
        diagnostics = {}
        for t, msg in read_recording(recording, "/diagnostics"):
            for status in msg.status:
                if status.name.startswith("sweep_assembler:") and t <= running_until:
                    diagnostics = {v.key: v.value for v in status.values}   # the last one while running
        del core
        return {"cpu": (cpu1 - cpu0) / (wall1 - wall0), "sim_cpu": (sim1 - sim0) / (wall1 - wall0),
                "received_latency": received, "after_tf_latency": after_tf, "diagnostics": diagnostics}
    finally:
        procs.close()


def _median_round(rounds):
    """The round whose CPU share is the median (its latencies and diagnostics with it)."""
    return sorted(rounds, key=lambda r: r["cpu"])[len(rounds) // 2]


def ms(values):
    values = np.asarray(values, dtype=float) * 1000.0
    return "%8.3f %8.3f %8.3f" % (values.mean(), np.percentile(values, 95), values.max())


def best_of(scans, angles, rounds=5):
    """Each front end's round with the least total time (the machine is shared: the least disturbed one), for
    the node without and with a fixed frame, their rounds interleaved so that both see the same load."""
    runs = [(bench_in_process(scans, angles), bench_in_process(scans, angles, "odom"),
             bench_in_process(scans, angles, "odom", wobble=False)) for _ in range(rounds)]
    results = []
    for which in (0, 1, 2):
        best = dict(min((r[which] for r in runs), key=lambda r: sum(r["scan"]) + sum(r["angle"]) + sum(r["tf"])))
        best["projectLaser"] = min((r[which]["projectLaser"] for r in runs), key=sum)
        results.append(best)
    for which in (1, 2):
        results[which]["cpu_ratio"] = float(np.median([r[which]["scan_cpu"] / r[0]["scan_cpu"] for r in runs]))
        results[which]["all_cpu_ratio"] = float(np.median([r[which]["all_cpu"] / r[0]["all_cpu"] for r in runs]))
    return results


def main():
    scans, angles = simulated_messages()
    results, moving, level = best_of(scans, angles)
    with tempfile.TemporaryDirectory(prefix="bench_live_") as folder:
        tmp = Path(folder)
        for name in ("plain", "rolling", "fixed"):
            (tmp / name / "log").mkdir(parents=True)
        # The CPU shares of this shared machine drift by more than the fixed frame adds (3.5 to 6 % for the
        # same plain node within an hour): plain and fixed frame alternate, and their medians are compared.
        plains, fixeds = [], []
        for _ in range(LIVE_ROUNDS):
            plains.append(bench_live(tmp / "plain", seconds=LIVE_SECONDS, odometry_late=0.02))
            fixeds.append(bench_live(tmp / "fixed", seconds=LIVE_SECONDS, odometry_late=0.02, fixed_frame="odom"))
        rolling = bench_live(tmp / "rolling", seconds=LIVE_SECONDS, rolling_window=2.0, live_rate=5.0)
        live, fixed = _median_round(plains), _median_round(fixeds)
        cpu_added = float(np.median([f["cpu"] - p["cpu"] for p, f in zip(plains, fixeds)]))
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
    print("live: sweep_sim node at 10 Hz -> sweep_assembler node, TF at 50 Hz, /tf recorded, %.0f s a round"
          % LIVE_SECONDS)
    print("%-62s %7.2f %%   (goal < 5 %% of one core)" % ("sweep_assembler CPU share (median of %d rounds)"
                                                         % LIVE_ROUNDS, 100 * live["cpu"]))
    print("%-62s %s" % ("  each round (%)", " ".join("%.2f" % (100 * r["cpu"]) for r in plains)))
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
    print("with ~fixed_frame odom: a robot driving a 0.5 m circle at 0.25 m/s, TF at 50 Hz, 20 ms late; in process")
    for label, run in (("pitching 0.03 rad (poses by quaternions)", moving),
                       ("on a level floor (odometry turning about z alone: poses by yaw)", level)):
        print("  " + label)
        print("%-62s %s" % ("sweep_assembler per scan, fixed frame (ms)", ms(run["scan"])))
        print("%-62s %8.2f x   (goal <= 1.5 x)" % ("per-scan time with a fixed frame / without (wall, best rounds)",
                                                   np.mean(run["scan"]) / np.mean(results["scan"])))
        print("%-62s %8.2f x" % ("the same in CPU time, median of the interleaved rounds", run["cpu_ratio"]))
        print("%-62s %s" % ("sweep_assembler per TF message, fixed frame (ms)", ms(run["tf"])))
        print("%-62s %8.2f x   (goal <= 1.5 x)" % ("all callbacks (scans, angles, TF) per scan, fixed / without "
                                                   "(CPU)", run["all_cpu_ratio"]))
        print("%-62s %8.2f" % ("pose queries per scan (one per batch of beams)", run["lookups"] / len(scans)))
    print("live, the real nodes (TF from test_motion_support.py, pitching):")
    print("%-62s %7.2f %%   (goal <= 5 %% of one core)" % ("sweep_assembler CPU share at 10 Hz, fixed frame (median)",
                                                          100 * fixed["cpu"]))
    print("%-62s %s" % ("  each round (%), alternating with the plain ones", " ".join("%.2f" % (100 * r["cpu"])
                                                                                      for r in fixeds)))
    print("%-62s %7.2f %%" % ("CPU share the fixed frame adds (median of the rounds' differences)",
                              100 * cpu_added))
    if fixed["after_tf_latency"]:
        print("%-62s %s   (goal <= 100 ms)" % ("TF covers a pass's last beam -> cloud received (ms) mean p95 max",
                                              ms(fixed["after_tf_latency"])))
        print("%-62s %s" % ("last beam -> cloud received, fixed frame (ms) mean p95 max",
                            ms(fixed["received_latency"])))
    fd = fixed["diagnostics"]
    for key in ("passes published", "scans dropped", "beams without transform", "TF lookups (pose queries)"):
        if key in fd:
            print("%-62s %8s" % ("node diagnostics (fixed frame): " + key, fd[key]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
