"""Soak bench of the sweep_assembler node on a private roscore, printed as a table:

1. Burst: 5000 LaserScans (stamped on the clock, no angles: every one waits, then is given up) sent as fast as
   rosbag play goes; the node's RSS before, at the end of the burst and after 10 s idle.
2. Accelerated run: a simulated recording (sweep_sim -o) played with `rosbag play --clock -r RATE --loop`, the
   node on that clock, until MINUTES of simulated time have passed; RSS at the start and the end, the node's
   CPU share (of one core, from /proc), clouds per sweep pass (passes published / reversals the node saw) and
   the time jumps (one per loop).
3. Real time: the simulator node at 10 Hz (as bench_live) for 30 s: pass latency and CPU share.

Run (in the ROS environment): python3 bench/bench_soak.py [--minutes 60] [--rate 10] [--skip-realtime]
The machine's load average is printed beside the figures: on a shared machine CPU and latency rise with it.
"""
import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))
sys.path.insert(0, str(REPO / "bench"))

LAG = 0.05
NODE_SRC = None     # --node-src


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid):
    with open("/proc/%d/status" % pid) as stream:
        for line in stream:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def cpu_seconds(pid):
    with open("/proc/%d/stat" % pid) as stream:
        fields = stream.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def load():
    return "load %.2f %.2f %.2f on %d cores" % (os.getloadavg() + (os.cpu_count(),))


class Master:
    """A private roscore with the assembler node (and whatever else is started)."""

    def __init__(self, tmp, **node_params):
        import rosgraph

        from test_live_support import Processes, assembler_argv, subscribed, wait_for
        port = _free_port()
        self.uri = "http://127.0.0.1:%d" % port
        os.environ.update(ROS_MASTER_URI=self.uri, ROS_HOSTNAME="127.0.0.1", ROS_LOG_DIR=str(tmp / "log"))
        self.procs = Processes(tmp)
        self.procs.start("roscore", ["roscore", "-p", str(port)])
        wait_for(lambda: rosgraph.is_master_online(self.uri), 30, "roscore", procs=self.procs)
        self.master = rosgraph.Master("/bench_soak")
        if node_params.pop("sim_time", False):
            self.master.setParam("/use_sim_time", True)
        argv = assembler_argv("sweep_assembler", "/", servo_lag=LAG, scan_stamp="start", **node_params)
        env = None
        if NODE_SRC:     # another checkout's node, for a before/after comparison (its src/ first on the path)
            argv[1] = Path(NODE_SRC) / "scripts" / "sweep_assembler"
            env = {"PYTHONPATH": "%s:%s" % (Path(NODE_SRC) / "src", os.environ.get("PYTHONPATH", ""))}
        self.node = self.procs.start("assembler", argv, env=env)
        wait_for(subscribed("/scan", "/sweep_assembler"), 30, "the assembler", procs=self.procs)

    def diagnostics(self):
        """The node's newest diagnostics as a dict (rostopic echo of one message)."""
        import yaml
        expression = "any(s.name.startswith('sweep_assembler:') for s in m.status)"
        out = subprocess.run(["rostopic", "echo", "-n", "1", "--filter", expression, "/diagnostics"],
                             stdout=subprocess.PIPE, universal_newlines=True, timeout=30).stdout
        doc = yaml.safe_load(out.split("---")[0])
        for status in doc["status"]:
            if status["name"].startswith("sweep_assembler:"):
                return {v["key"]: v["value"] for v in status["values"]}
        return {}

    def close(self):
        self.procs.close()


def bench_burst(tmp, scans=5000, with_angles=None):
    from test_live_hostile import burst_bag
    master = Master(tmp)
    try:
        time.sleep(3.0)
        before = rss_mb(master.node.pid)
        bag = tmp / "burst.bag"
        burst_bag(bag, scans, time.time() + 2.0, with_angles=with_angles)
        started = time.monotonic()
        subprocess.run(["rosbag", "play", "-q", str(bag)], timeout=300, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        sent = time.monotonic() - started
        peak = rss_mb(master.node.pid)
        time.sleep(10.0)
        after = rss_mb(master.node.pid)
        diagnostics = master.diagnostics()
        return {"before": before, "peak": peak, "after": after, "sent_s": sent, "diagnostics": diagnostics}
    finally:
        master.close()


def bench_accelerated(tmp, minutes, rate, bag_seconds=600.0):
    bag = tmp / "sim.bag"
    started = time.monotonic()
    subprocess.run([sys.executable, str(REPO / "scripts" / "sweep_sim"), "-o", str(bag), "--duration",
                    str(bag_seconds), "--lag", str(LAG)], check=True, stdout=subprocess.DEVNULL, timeout=3600)
    made = time.monotonic() - started
    master = Master(tmp, sim_time=True)
    try:
        loops = max(1, int(round(minutes * 60.0 / bag_seconds)))
        wall_seconds = minutes * 60.0 / rate
        player = master.procs.start("player", ["rosbag", "play", "--clock", "-q", "-r", str(rate), "--loop",
                                               str(bag), "__name:=soak_player"])
        time.sleep(min(20.0, 0.1 * wall_seconds))
        rss0, cpu0, wall0 = rss_mb(master.node.pid), cpu_seconds(master.node.pid), time.monotonic()
        samples = [rss0]
        while time.monotonic() - wall0 < wall_seconds and player.poll() is None:
            time.sleep(min(30.0, wall_seconds / 10.0))
            samples.append(rss_mb(master.node.pid))
        rss1, cpu1, wall1 = rss_mb(master.node.pid), cpu_seconds(master.node.pid), time.monotonic()
        diagnostics = master.diagnostics()
        return {"made_s": made, "loops": loops, "rss": (rss0, rss1, max(samples)),
                "cpu": (cpu1 - cpu0) / (wall1 - wall0), "wall": wall1 - wall0, "diagnostics": diagnostics,
                "load": load()}
    finally:
        master.close()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="simulated minutes of the accelerated run")
    parser.add_argument("--rate", type=float, default=10.0, help="rosbag play rate of the accelerated run")
    parser.add_argument("--skip-realtime", action="store_true")
    parser.add_argument("--skip-burst", action="store_true")
    parser.add_argument("--skip-soak", action="store_true")
    parser.add_argument("--with-angles", choices=("before", "after"), help="the servo's samples for the burst, "
                        "before it or after it (after: all that is held is projected at once)")
    parser.add_argument("--node-src", metavar="DIR", help="run the node of another checkout (DIR/scripts, DIR/src; "
                        "its src/lidar_sweep/msg linked to this build's), e.g. to measure before a change")
    args = parser.parse_args(argv)
    global NODE_SRC
    NODE_SRC = args.node_src
    print("bench_soak: %s at the start" % load())
    with tempfile.TemporaryDirectory(prefix="bench_soak_") as folder:
        tmp = Path(folder)
        if not args.skip_burst:
            (tmp / "burst").mkdir()
            burst = bench_burst(tmp / "burst", with_angles=args.with_angles)
            d = burst["diagnostics"]
            print("burst of 5000 scans in %.1f s: RSS %.1f MB before, %.1f MB at its end, %.1f MB 10 s later "
                  "(%s received, %s used, %s dropped, %s waiting); %s" % (
                      burst["sent_s"], burst["before"], burst["peak"], burst["after"], d.get("scans received"),
                      d.get("scans used"), d.get("scans dropped"), d.get("scans waiting for angles"), load()))
        if args.skip_soak:
            return 0
        (tmp / "soak").mkdir()
        soak = bench_accelerated(tmp / "soak", args.minutes, args.rate)
        d = soak["diagnostics"]
        passes, reversals = int(d.get("passes published", 0)), d.get("sweep period (s)")
        print("accelerated run: %.0f simulated min at -r %g (%.0f s wall, %d loops of a %s s recording made "
              "in %.0f s)" % (args.minutes, args.rate, soak["wall"], soak["loops"], 600, soak["made_s"]))
        print("  RSS %.1f MB at the start, %.1f MB at the end, %.1f MB at most" % soak["rss"])
        print("  CPU share %.1f %% of one core (%.2f %% per real-time x1); %s" % (
            100 * soak["cpu"], 100 * soak["cpu"] / args.rate, soak["load"]))
        # sweep_sim's default rig: 180 deg at 30 deg/s, a pass every 6 s = 60 scans (the warm-up included:
        # the counters run from the node's start); a loop's seam may cost one pass.
        received = int(d.get("scans received", 0))
        expected = received / 60.0
        print("  passes published %d for %.0f passes' scans (%.3f clouds per pass), time jumps %s, scans received "
              "%d, read %s, used %s, dropped %s, sweep period %s s" % (
                  passes, expected, passes / max(expected, 1.0), d.get("time jumps"), received, d.get("scans read"),
                  d.get("scans used"), d.get("scans dropped"), reversals))
        print("  pass latency mean %s ms max %s ms (on the bag's clock: scaled by the rate)" % (
            d.get("pass latency (ms) mean"), d.get("pass latency (ms) max")))
        if not args.skip_realtime:
            import bench_live
            (tmp / "live").mkdir()
            live = bench_live.bench_live(tmp / "live")
            d = live["diagnostics"]
            print("real time, simulator node at 10 Hz, 30 s: CPU %.2f %%, pass latency mean %s ms max %s ms "
                  "(node's own measure); received %s; %s" % (
                      100 * live["cpu"], d.get("pass latency (ms) mean"), d.get("pass latency (ms) max"),
                      bench_live.ms(live["received_latency"]) if live["received_latency"] else "none", load()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
