"""LD19 driver benchmark: parser throughput against the sensor's data rate, and the node's CPU share at 10 Hz.

Run with the ROS environment (make bench does): prints a table, exits 0. Figures, not pass/fail tests:
the goals are a parser at least 100x the sensor's 17.6 kB/s and a node under 3 % of one core."""
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from lidar_sweep import ld19  # noqa: E402
from lidar_sweep import ld19_stream as stream  # noqa: E402

SENSOR_RATE = 375 * ld19.PACKET_LEN  # bytes/s: 4500 points/s in 12-point packets

SUBSCRIBER = r'''
import sys, rospy
from sensor_msgs.msg import LaserScan
rospy.init_node("bench_ld19_sink", anonymous=True)
rospy.Subscriber(sys.argv[1], LaserScan, lambda m: None, queue_size=10)
rospy.spin()
'''


def throughput(data, chunk, make):
    """MB/s of feeding data in chunks of `chunk` bytes to make()'s feed, best of three.

    Timed in this process's CPU time, so other work on the machine does not count against it."""
    best = float("inf")
    for _ in range(3):
        target = make()
        t = time.process_time()
        now = 0.0
        for i in range(0, len(data), chunk):
            now += chunk / SENSOR_RATE
            target.feed(data[i:i + chunk], now)
        best = min(best, time.process_time() - t)
    return len(data) / best / 1e6


def cpu_seconds(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def killpg(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def node_cpu_share(tmp, env, params, warmup=3.0, measure=10.0):
    """Share of one core the node uses reading a live-rate stream from a pty and publishing to a subscriber."""
    port = stream.Ld19PtyPort(os.path.join(tmp, "ttyLD19"))
    port.plug()
    emitter = stream.Ld19Emitter(stream.synthetic_revolutions(time.time() + 1.0), port)
    procs = []
    try:
        emitter.start()
        procs.append(subprocess.Popen([sys.executable, "-c", SUBSCRIBER, "/bench/scan"], env=env,
                                      start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        node = subprocess.Popen([sys.executable, str(REPO / "scripts" / "ld19_driver"), "__ns:=/bench",
                                 "_port:=" + port.link_path] + params, env=env, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(node)
        time.sleep(1.0 + warmup)
        if node.poll() is not None:
            return float("nan")
        c0, t0 = cpu_seconds(node.pid), time.time()
        time.sleep(measure)
        return (cpu_seconds(node.pid) - c0) / (time.time() - t0)
    finally:
        emitter.stop()
        for p in reversed(procs):
            killpg(p)
        port.unplug()


def main():
    revs = list(stream.synthetic_revolutions(1000.0, duration=60.0))
    data = stream.encode_stream(revs)
    rows = []
    for chunk, what in ((4096, "4 KiB reads"), (352, "20 ms reads (live)")):
        parser = throughput(data, chunk, ld19.Ld19Parser)
        full = throughput(data, chunk, ld19.Ld19Driver)
        rows.append(("parser, " + what, f"{parser:.1f} MB/s", f"{parser * 1e6 / SENSOR_RATE:.0f}x"))
        rows.append(("parser+scans, " + what, f"{full:.1f} MB/s", f"{full * 1e6 / SENSOR_RATE:.0f}x"))
    bins = throughput(data, 352, lambda: ld19.Ld19Driver(bins=720))
    rows.append(("parser+scans, 720 bins, live reads", f"{bins:.1f} MB/s", f"{bins * 1e6 / SENSOR_RATE:.0f}x"))

    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        uri = f"http://127.0.0.1:{port}"
        env = dict(os.environ, ROS_MASTER_URI=uri, ROS_HOSTNAME="127.0.0.1", ROS_LOG_DIR=os.path.join(tmp, "log"))
        core = subprocess.Popen(["roscore", "-p", str(port)], env=env, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            import rosgraph
            deadline = time.time() + 30
            while not rosgraph.is_master_online(uri) and time.time() < deadline:
                time.sleep(0.2)
            for params, what in (([], "native beams"), (["_bins:=720"], "720 bins")):
                share = node_cpu_share(tmp, env, params)
                rows.append((f"node CPU at 10 Hz, {what}", f"{100 * share:.2f} % of a core", "goal < 3 %"))
        finally:
            killpg(core)

    print(f"LD19 stream: {len(data) / 1e6:.2f} MB = 60 s of sensor data at {SENSOR_RATE / 1000:.1f} kB/s "
          f"(goal: parser >= 100x)")
    width = max(len(r[0]) for r in rows)
    print(f"{'what':<{width}}  {'figure':>18}  {'vs sensor':>10}")
    for name, figure, ratio in rows:
        print(f"{name:<{width}}  {figure:>18}  {ratio:>10}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
