"""Recording readers bench: which reader bag_to_cloud keeps for ROS 1, and what the driver-layout
flags are worth.

1. Throughput on the same simulated ROS 1 bag (scans/s, best of --repeat runs), side by side:
   raw iteration of the scan and angle messages (rosbag's Python API with raw=True, rosbags' rosbag1 reader,
   lidar_sweep.bagread's chunk reader); read and decode into NumPy scan batches; and the whole bag_to_cloud job
   with bagread and with rosbags as its ROS 1 reader (a rosbags-backed reader swapped in for the run). The same
   recording converted to rosbag2 (sqlite3, mcap) gives bag_to_cloud's throughput on ROS 2. Then the real LD19
   recording of ../shared/data (made by rosbag record, whose records lay their header fields out otherwise):
   rosbag's raw iteration of its scans beside bagread's, through the chunks' index and record by record.
2. Accuracy per driver layout (RMS point-to-surface against the scene) with the flags the README's table gives
   and with forward beam order assumed.

Every figure is printed from this run; nothing is asserted. Usage: bench/bench_readers.py [--quick]
"""
import argparse
import contextlib
import io
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import yaml

from lidar_sweep import bagread, heap
from lidar_sweep.cloud_io import read_cloud
from lidar_sweep.scene import load_scene, surface_error
from lidar_sweep.tools import bag_to_cloud, sweep_sim

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "test"))
import rigbags  # noqa: E402  (the tests' recording writer: the same layouts the tests check)

TOPICS = ("/scan", "/servo/angle")


class RosbagsReader1:
    """rosbags' rosbag1 reader with bagread.BagReader's interface, so SweepRecording (and so bag_to_cloud) can
    run on it unchanged: what "use rosbags for ROS 1 too" would be."""

    format = "ros1"
    BLOCK = 2000

    def __init__(self, path):
        from rosbags.rosbag1 import Reader
        self.path = path
        self._reader = Reader(Path(path))
        self._reader.open()
        self.connections = {c.id: bagread.Connection(c.id, c.topic, c.msgtype.replace("/msg/", "/"),
                                                     c.digest, c.msgdef.data)
                            for c in self._reader.connections}
        self._native = {c.id: c for c in self._reader.connections}
        self.chunks = [None] * max(1, -(-self._reader.message_count // self.BLOCK))

    def topics(self):
        return {c.topic: c.type for c in self.connections.values()}

    def connections_on(self, topic):
        return [c for c in self.connections.values() if c.topic == topic]

    def time_ordered(self, slack):
        return True

    def decoder(self):
        from lidar_sweep.rosbags_io import Decoder
        return Decoder(False, [(c.type, c.definition, "msg") for c in self.connections.values()])

    def chunk_messages(self, ids):
        wanted = [self._native[i] for i in set(ids)]
        messages, held, done = {c.id: [] for c in wanted}, 0, 0
        for conn, stamp, raw in self._reader.messages(connections=wanted):
            messages[conn.id].append((stamp * 1e-9, raw))
            held += 1
            if held >= self.BLOCK:
                done += 1
                yield messages, done
                messages, held = {c.id: [] for c in wanted}, 0
        yield messages, done + 1

    def close(self):
        self._reader.close()


def best(function, repeat):
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        count = function()
        times.append(time.perf_counter() - started)
    return count, min(times)


def raw_rosbag(path, decode):
    import rosbag
    scans, pending = 0, []
    with rosbag.Bag(path) as bag:
        for topic, raw, stamp in bag.read_messages(topics=list(TOPICS), raw=True):
            if topic == "/scan":
                pending.append((stamp.to_sec(), raw[1]))
                if decode and len(pending) >= 256:
                    scans += bagread.decode_scans(pending).batch.size
                    pending = []
    return scans + (bagread.decode_scans(pending).batch.size if decode else len(pending))


def raw_rosbags(path, decode):
    from rosbags.rosbag1 import Reader
    scans, pending = 0, []
    with Reader(Path(path)) as reader:
        connections = [c for c in reader.connections if c.topic in TOPICS]
        for conn, stamp, raw in reader.messages(connections=connections):
            if conn.topic == "/scan":
                pending.append((stamp * 1e-9, raw))
                if decode and len(pending) >= 256:
                    scans += bagread.decode_scans(pending).batch.size
                    pending = []
    return scans + (bagread.decode_scans(pending).batch.size if decode else len(pending))


def raw_bagread(path, decode):
    scans = 0
    with bagread.BagReader(path) as reader:
        scan_ids = [c.id for c in reader.connections_on("/scan")]
        ids = scan_ids + [c.id for c in reader.connections_on("/servo/angle")]
        for messages, _ in reader.chunk_messages(ids):
            for conn in scan_ids:
                scans += bagread.decode_scans(messages[conn]).batch.size if decode else len(messages[conn])
    return scans


def run_bag_to_cloud(path, folder, flags=()):
    out = os.path.join(folder, "bench_cloud.ply")
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        status = bag_to_cloud.main([path, "-o", out, "--quiet"] + list(flags))
    if status:
        raise SystemExit("bag_to_cloud failed on %s: %s" % (path, sink.getvalue()))
    return out


@contextlib.contextmanager
def ros1_reader(kind):
    original = bagread.open_reader
    if kind == "rosbags":
        bagread.open_reader = lambda p: RosbagsReader1(p) if p.endswith(".bag") else original(p)
    try:
        yield
    finally:
        bagread.open_reader = original


def convert_to_rosbag2(path, target, storage):
    """The ROS 1 bag's scan and angle messages re-encoded as CDR into a rosbag2 folder."""
    from rosbags.rosbag1 import Reader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(*reversed(rigbags.SERVO_ANGLE)))
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Reader(Path(path)) as reader, Writer(target, version=9, storage_plugin=plugin) as writer:
        out = {}
        for conn in reader.connections:
            out[conn.id] = writer.add_connection(conn.topic, conn.msgtype, typestore=store)
        for conn, stamp, raw in reader.messages():
            writer.write(out[conn.id], stamp, store.ros1_to_cdr(raw, conn.msgtype))


def throughput(folder, duration, repeat):
    path = os.path.join(folder, "long.bag")
    with contextlib.redirect_stdout(io.StringIO()):
        if sweep_sim.main(["--duration", str(duration), "-o", path]):
            raise SystemExit("sweep_sim failed")
    with open(path[:-4] + ".truth.yaml") as stream:
        config = {k: v for k, v in yaml.safe_load(stream)["config"].items() if k in ("mount", "servo_lag")}
    config_path = os.path.join(folder, "truth.yaml")
    with open(config_path, "w") as stream:
        yaml.safe_dump(config, stream)
    # In one process (--jobs 1): the readers are compared doing the same work (rosbag2 recordings are always
    # read in the tool's own process; a rosbag v2 file by default in a child process of its own).
    flags = ["--config", config_path, "--scan-stamp", "end", "--jobs", "1"]
    run_bag_to_cloud(path, folder, flags)      # warm-up: imports (Open3D for the writer) out of the timings
    size = os.path.getsize(path) / 1e6
    print("Throughput on one simulated ROS 1 bag: %g s, %.1f MB (scans/s, best of %d)" % (duration, size, repeat))
    print("  %-44s %12s %12s %12s" % ("", "rosbag API", "rosbags", "bagread"))
    for label, decode in (("raw iteration (scan + angle messages)", False), ("read + decode into NumPy", True)):
        row = []
        for reader in (raw_rosbag, raw_rosbags, raw_bagread):
            count, elapsed = best(lambda reader=reader, decode=decode: reader(path, decode), repeat)
            row.append(count / elapsed)
        print("  %-44s %12.0f %12.0f %12.0f" % ((label,) + tuple(row)))
    scans = raw_bagread(path, False)
    job = {}
    for kind in ("rosbags", "bagread"):
        with ros1_reader(kind):
            _, job[kind] = best(lambda: run_bag_to_cloud(path, folder, flags), repeat)
    print("  %-44s %12s %12.0f %12.0f" % ("bag_to_cloud --jobs 1 (whole job, ROS 1)", "-", scans / job["rosbags"],
                                            scans / job["bagread"]))
    for storage in ("sqlite3", "mcap"):
        target = os.path.join(folder, "long_" + storage)
        convert_to_rosbag2(path, target, storage)
        _, elapsed = best(lambda target=target: run_bag_to_cloud(target, folder, flags), repeat)
        print("  %-44s %12s %12.0f %12s" % ("bag_to_cloud on the rosbag2 copy (%s)" % storage, "-",
                                              scans / elapsed, "-"))
    ratio = job["rosbags"] / job["bagread"]
    print("  kept: %s for ROS 1 (bag_to_cloud with rosbags as its ROS 1 reader takes %.2f x bagread's time); "
          "rosbags for ROS 2" % ("bagread" if ratio > 1.0 else "rosbags", ratio))


REAL_BAG = Path(__file__).resolve().parents[2] / "shared" / "data" / "ld19_room_static.bag"


def real_recording(repeat):
    """The real LD19 recording (rosbag record, C++: its message records put conn before op): its /scan read
    raw by rosbag's API and by bagread, through the chunks' index and record by record."""
    if not REAL_BAG.is_file():
        print("Real recording: %s is absent (shared data not beside the repository): skipped" % REAL_BAG)
        return

    def bagread_scans(indexed):
        with bagread.BagReader(str(REAL_BAG)) as reader:
            if not indexed:
                reader.chunk_counts = {}
            ids = [c.id for c in reader.connections_on("/scan")]
            return sum(len(messages[conn]) for messages, _ in reader.chunk_messages(ids) for conn in ids)

    def rosbag_scans():
        import rosbag
        with rosbag.Bag(str(REAL_BAG)) as bag:
            return sum(1 for _ in bag.read_messages(topics=["/scan"], raw=True))

    print("Real recording %s (rosbag record; scans/s, raw iteration of /scan, best of %d)" % (REAL_BAG.name,
                                                                                          repeat))
    for label, function in (("rosbag API, read_messages(raw=True)", rosbag_scans),
                            ("bagread through the chunks' index", lambda: bagread_scans(True)),
                            ("bagread record by record", lambda: bagread_scans(False))):
        count, elapsed = best(function, repeat)
        print("  %-44s %12.0f" % (label, count / elapsed))


def accuracy(folder):
    print("Accuracy per driver layout (30 deg/s, 8 s, mcap; RMS / p95 point-to-surface in mm; floor 8.0 mm RMS)")
    print("  %-18s %-40s %16s %16s" % ("layout", "flags", "with the flags", "forward assumed"))
    scene = load_scene("room")
    config_path = os.path.join(folder, "truth.yaml")
    with open(config_path, "w") as stream:
        yaml.safe_dump(rigbags.TRUTH_CONFIG, stream)
    for layout in rigbags.LAYOUTS:
        target = os.path.join(folder, "layout_" + layout)
        flags = rigbags.write_rig_recording(target, "mcap", "servo", layout=layout)
        forward = [f for f in flags if f not in ("--beam-order", "reverse")]
        cells = []
        for run_flags in (flags, forward):
            out = run_bag_to_cloud(target, folder, ["--config", config_path] + run_flags)
            error = surface_error(scene, read_cloud(out).points)
            cells.append("%5.1f / %5.1f" % (1000 * error["rms"], 1000 * error["p95"]))
        shown = " ".join(f for f in flags if f not in ("--scan-stamp",)) + " (stamp %s)" % rigbags.LAYOUTS[layout][2]
        print("  %-18s %-40s %16s %16s" % (layout, shown, cells[0], cells[1] if forward != flags else "(same)"))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a 60 s bag, one run each")
    args = parser.parse_args()
    folder = tempfile.mkdtemp(prefix="bench_readers_")
    # bag_to_cloud sets glibc's heap for its chunks (lidar_sweep.heap) when it runs; set here from the start, so
    # every way measured in this process, rosbag's too, runs with the same allocator settings.
    heap.keep_freed_memory()
    try:
        throughput(folder, 60.0 if args.quick else 300.0, 1 if args.quick else 3)
        real_recording(1 if args.quick else 5)
        accuracy(folder)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
