"""ld19_driver node under a real roscore, reading a pty fed with the LD19 byte stream in real time.

The node runs as its own process (scripts/ld19_driver), as on a robot; a recorder process subscribes to its scan
and to /diagnostics and writes what it receives as JSON lines, so this test process needs no ROS node of its own.
Every wait is bounded; every process and pty is closed at the end, whatever happens."""
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from lidar_sweep import ld19_stream as stream

from conftest import REPO
from test_ld19_scan import ANGLE_TOL, RANGE_TOL, Truth, check_native_scans

RECORDER = r'''
import json, sys, time
import rospy
from sensor_msgs.msg import LaserScan
from diagnostic_msgs.msg import DiagnosticArray
out = open(sys.argv[1], "w", buffering=1)
lock = __import__("threading").Lock()
def write(record):
    with lock:
        out.write(json.dumps(record) + "\n")
def on_scan(m):
    write({"kind": "scan", "recv": time.time(), "stamp": m.header.stamp.to_sec(), "frame_id": m.header.frame_id,
           "angle_min": m.angle_min, "angle_max": m.angle_max, "angle_increment": m.angle_increment,
           "time_increment": m.time_increment, "scan_time": m.scan_time, "range_min": m.range_min,
           "range_max": m.range_max, "ranges": list(m.ranges), "intensities": list(m.intensities)})
def on_diag(m):
    for s in m.status:
        write({"kind": "diag", "recv": time.time(), "name": s.name, "level": int(s.level), "message": s.message,
               "values": {kv.key: kv.value for kv in s.values}})
rospy.init_node("ld19_test_recorder", anonymous=True)
rospy.Subscriber(sys.argv[2] + "/scan", LaserScan, on_scan, queue_size=200)
rospy.Subscriber("/diagnostics", DiagnosticArray, on_diag, queue_size=200)
rospy.spin()
'''


class ScanRecord:
    """A received LaserScan, with the ScanData methods the truth checks use."""

    def __init__(self, d):
        self.__dict__.update(d)
        self.ranges = np.array(d["ranges"], dtype=np.float64)
        self.intensities = np.array(d["intensities"], dtype=np.float64)

    def beam_angles(self):
        return self.angle_min + np.arange(len(self.ranges)) * self.angle_increment

    def beam_times(self):
        return self.stamp + np.arange(len(self.ranges)) * self.time_increment


def wait_for(predicate, timeout, step=0.1):
    """Poll predicate until it returns something truthy or timeout passes; returns its last value."""
    deadline = time.time() + timeout
    while True:
        value = predicate()
        if value or time.time() > deadline:
            return value
        time.sleep(step)


def final_scans(rig, quiet=0.6, timeout=5.0):
    """The scans received once no new one has come for `quiet` seconds (the stream has ended)."""
    deadline = time.time() + timeout
    count, since = -1, time.time()
    while time.time() < deadline:
        scans = rig.scans()
        if len(scans) != count:
            count, since = len(scans), time.time()
        elif time.time() - since >= quiet:
            break
        time.sleep(0.1)
    return rig.scans()


def stop(proc, sig=signal.SIGINT, timeout=10.0):
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
            proc.wait(timeout)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)
    return proc.returncode


class Rig:
    """A pty port, a recorder and (once started) a driver node in namespace ns."""

    def __init__(self, tmp_path, ns):
        self.tmp, self.ns = tmp_path, ns
        self.port = stream.Ld19PtyPort(str(tmp_path / "ttyLD19"))
        self.port.plug()
        self.record_path = tmp_path / "record.jsonl"
        self.procs = []
        self.emitters = []
        self.recorder = self._spawn([sys.executable, "-c", RECORDER, str(self.record_path), ns], "recorder")
        self.node = None

    def _spawn(self, cmd, name):
        out = open(self.tmp / (name + ".out"), "w")
        err = open(self.tmp / (name + ".err"), "w")
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, start_new_session=True, cwd=str(self.tmp))
        out.close()
        err.close()
        self.procs.append(proc)
        return proc

    def start_node(self, *params):
        args = ["__ns:=" + self.ns, "_port:=" + self.port.link_path] + list(params)
        self.node = self._spawn([sys.executable, str(REPO / "scripts" / "ld19_driver")] + args, "node")
        return self.node

    def emit(self, revolutions):
        emitter = stream.Ld19Emitter(revolutions, self.port)
        emitter.start()
        self.emitters.append(emitter)
        return emitter

    def records(self, kind):
        if not self.record_path.exists():
            return []
        lines = self.record_path.read_text().splitlines()
        out = []
        for line in lines:
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a line being written
            if rec["kind"] == kind:
                out.append(rec)
        return out

    def scans(self):
        return [ScanRecord(r) for r in self.records("scan")]

    def diagnostics(self):
        return [r for r in self.records("diag") if r["name"].startswith(self.ns.strip("/") + "/")
                or r["name"].startswith(self.ns + "/")]

    def node_log(self):
        return (self.tmp / "node.err").read_text() + (self.tmp / "node.out").read_text()

    def close(self):
        for emitter in self.emitters:
            emitter.stop()
        for proc in self.procs:  # all asked to stop at once, then waited for
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        codes = [stop(p) for p in reversed(self.procs)]
        self.port.unplug()
        return codes


def assert_recording_since(rig, since, timeout=3.0):
    """The recorder is alive and has recorded diagnostics (1 Hz) from after ``since``: so a check that nothing
    was published since then means something (a dead recorder records nothing at all)."""
    assert rig.recorder.poll() is None, (rig.tmp / "recorder.err").read_text()
    assert wait_for(lambda: [d for d in rig.diagnostics() if d["recv"] > since], timeout), rig.diagnostics()[-3:]


@pytest.fixture
def rig(roscore, tmp_path, request):
    r = Rig(tmp_path, "/" + request.node.name.replace("[", "_").replace("]", "").replace("-", "_"))
    yield r
    r.close()


def test_scans_match_the_rig_simulators_truth(rig):
    from lidar_sweep import geometry, scene, sim
    sim_rig = sim.RigSimulator(scene.load_scene("room"), geometry.Mount.preset("perpendicular"))
    revs = list(stream.clockwise_revolutions(sim_rig, 4.5, t0=time.time() + 2.0))
    rig.start_node()
    emitter = rig.emit(revs)
    wait_for(lambda: not emitter.is_alive(), 15.0)
    streamed = time.time()
    scans = final_scans(rig)
    assert rig.node.poll() is None
    assert len(scans) >= 30, rig.node_log()  # 45 revolutions: allow for a slow node start
    assert all(s.frame_id == "laser" and s.range_min == pytest.approx(0.02) and s.range_max == 12.0 for s in scans)
    # Every beam at its simulated bearing, with its simulated range (to the mm) and time (within 2 ms).
    check_native_scans(scans, Truth(revs), time_tol=0.002)
    for s in scans:
        assert s.angle_increment > 0 > s.time_increment and s.recv > s.stamp
        assert s.scan_time == pytest.approx(0.1, abs=0.002)
    # A status from while the stream ran (one per second; rates are over the second before it).
    diags = [d for d in rig.diagnostics() if d["level"] == 0 and d["recv"] < streamed - 1.2]
    assert diags, rig.diagnostics()[-3:]
    values = diags[-1]["values"]
    assert 9.5 < float(values["Rotation rate (Hz)"]) < 10.5
    assert 447 <= int(values["Last scan beams"]) <= 461
    assert float(values["CRC errors (1/s)"]) == 0.0
    assert 330 < float(values["Packet rate (1/s)"]) < 420


def test_fixed_bins_sensor_order_and_crop_windows(rig):
    revs = list(stream.synthetic_revolutions(time.time() + 2.0, duration=3.5, seed=3))
    rig.start_node("_bins:=720", "_direction:=sensor", "_frame_id:=ld19", "_crop_windows:=[[80, 100]]")
    emitter = rig.emit(revs)
    wait_for(lambda: not emitter.is_alive(), 15.0)
    scans = final_scans(rig)
    assert len(scans) >= 20, rig.node_log()
    truth = Truth(revs)
    for s in scans:
        assert s.frame_id == "ld19" and len(s.ranges) == 720 and len(s.intensities) == 720
        assert s.angle_increment == pytest.approx(-2 * np.pi / 720) and s.time_increment > 0
        bearing = np.mod(np.degrees(s.beam_angles()), 360.0)
        cropped = (bearing >= 80) & (bearing <= 100)
        assert np.all(np.isnan(s.ranges[cropped])) and np.count_nonzero(cropped) == 40
        # Stamp: when the sensor pointed at bin 0's centre (sensor angle 0.25 deg), just after the wrap.
        after_wrap = np.flatnonzero((np.abs(truth.times - s.stamp) < 0.02) & (truth.theta < 1.0))
        assert after_wrap.size
        t_true = np.interp(0.25, truth.theta[after_wrap], truth.times[after_wrap])
        assert abs(s.stamp - t_true) < 0.002
        # Each uncropped bin's range is that of a beam measured in it (nearest first).
        best, angle_err, time_err = truth.match(s)
        ok = ~np.isnan(s.ranges) & (s.ranges > 0)
        assert np.max(angle_err[ok]) < 0.25 + ANGLE_TOL and np.max(time_err[ok]) < 0.002
        assert np.all(s.ranges[ok] <= truth.ranges[best][ok] + 0.3)  # nearest of the beams near the bin centre
        # Two-sided: each bin's range is one of the ranges measured inside it (0.5 deg wide, packet angles to
        # 0.01 deg), and none of its beams measured nearer.
        revolution = (truth.times > s.stamp - 0.01) & (truth.times < s.stamp + 0.11)
        times, theta, measured = truth.times[revolution], truth.theta[revolution], truth.ranges[revolution]
        centres, bin_times = np.mod(-np.degrees(s.beam_angles()), 360.0), s.beam_times()
        checked = 0
        for j in np.flatnonzero(ok):
            offset = np.abs((theta - centres[j] + 180.0) % 360.0 - 180.0)
            now = np.abs(times - bin_times[j]) < 0.002
            inside = measured[(offset <= 0.27) & now & (measured > 0)]
            core = measured[(offset <= 0.23) & now & (measured > 0)]
            assert inside.size and np.min(np.abs(inside - s.ranges[j])) <= RANGE_TOL, (j, s.ranges[j], inside)
            assert not np.any(core < s.ranges[j] - RANGE_TOL), (j, s.ranges[j], core)
            checked += 1
        assert checked > 350          # ~455 beams into 680 uncropped bins


def test_unplug_and_replug_recovers_without_stale_scans(rig):
    revs = stream.synthetic_revolutions(time.time() + 2.0, duration=30.0, seed=4)
    revs = list(revs)
    truth = Truth(revs)
    rig.start_node("_reconnect_max:=1.0")
    rig.emit(revs)
    assert wait_for(lambda: len(rig.scans()) >= 5, 15.0), rig.node_log()
    t_unplug = time.time()
    rig.port.unplug()
    lost = wait_for(lambda: [d for d in rig.diagnostics() if d["level"] == 2 and d["recv"] > t_unplug], 6.0)
    assert lost, rig.diagnostics()[-3:]
    time.sleep(1.0)
    assert rig.node.poll() is None
    t_replug = time.time()
    assert_recording_since(rig, t_unplug + 0.3)
    during = [s for s in rig.scans() if s.recv > t_unplug + 0.3]
    assert not during                                    # nothing published while unplugged
    rig.port.plug()
    back = wait_for(lambda: [s for s in rig.scans() if s.recv > t_replug], 15.0)
    assert back, rig.node_log()
    assert all(s.stamp > t_replug for s in back)         # nothing from before the unplug came out later
    assert wait_for(lambda: len([s for s in rig.scans() if s.recv > t_replug]) >= 5, 5.0)
    back = [s for s in rig.scans() if s.recv > t_replug]
    check_native_scans(back[1:], truth, time_tol=0.002)  # the first may still carry a few jittery reads
    log = rig.node_log()
    assert "lost" in log and "Traceback" not in log


def test_random_bytes_publish_nothing_then_real_data_does(rig):
    rig.start_node()
    stop_noise = threading.Event()

    def noise():
        rng = np.random.RandomState(5)
        while not stop_noise.wait(0.05):
            rig.port.write(rng.randint(0, 256, 880).astype(np.uint8).tobytes())  # 17.6 kB/s, like the sensor

    thread = threading.Thread(target=noise, daemon=True)
    thread.start()
    try:
        warned = wait_for(lambda: [d for d in rig.diagnostics() if "no valid packets" in d["message"]], 10.0)
        time.sleep(1.0)
    finally:
        stop_noise.set()
        thread.join(5)
    assert warned, rig.diagnostics()[-3:]
    assert_recording_since(rig, warned[-1]["recv"])
    assert rig.node.poll() is None and not rig.scans()
    # The same node, port and recorder publish as soon as the bytes are an LD19's.
    rig.emit(stream.synthetic_revolutions(time.time() + 0.2, duration=3.0, seed=6))
    assert wait_for(lambda: len(rig.scans()) >= 3, 10.0), rig.node_log()
    assert "Traceback" not in rig.node_log()


def test_port_that_cannot_be_opened_gives_a_clear_message(rig, tmp_path):
    rig.start_node("_port:=" + str(tmp_path / "no_such_tty"))
    msg = "cannot open LD19 port " + str(tmp_path / "no_such_tty")
    assert wait_for(lambda: msg in rig.node_log(), 10.0), rig.node_log()
    assert wait_for(lambda: [d for d in rig.diagnostics() if d["level"] == 2], 5.0)
    time.sleep(1.0)
    assert rig.node.poll() is None
    assert "Traceback" not in rig.node_log()
    assert stop(rig.node) == 0


def test_bad_parameter_is_refused_by_name(rig):
    rig.start_node("_bins:=-3")
    assert wait_for(lambda: rig.node.poll() is not None, 15.0)
    assert rig.node.returncode == 2
    assert "~bins must be in [0, 3600]" in rig.node_log() and "Traceback" not in rig.node_log()


def bag_revolutions(bag_path, first_scan, count, t0):
    """`count` scans from scan `first_scan` of a recording made by the manufacturer's driver, as the LD19
    measured them.

    That driver lays a revolution out counter-clockwise from bearing 0 to 2*pi inclusive (N beams, the first
    and last in the same direction) and stamps it at its end. Beams 1..N-1 are re-measured in the sensor's
    clockwise order, half a beam off the wrap so no beam sits exactly on it, at their times within the
    revolution, shifted to start at t0."""
    import rosbag
    scans = []
    with rosbag.Bag(str(bag_path)) as bag:
        for index, (_, msg, _) in enumerate(bag.read_messages(topics=["/scan"])):
            if index >= first_scan:
                scans.append(msg)
            if len(scans) == count:
                break
    shift = t0 - (scans[0].header.stamp.to_sec() - scans[0].scan_time)
    revs, expected = [], []
    for m in scans:
        n = len(m.ranges)
        ranges = np.array(m.ranges, dtype=np.float64)
        intensities = np.nan_to_num(np.array(m.intensities, dtype=np.float64))
        bearings = m.angle_min + (np.arange(n) - 0.5) * m.angle_increment
        first = m.header.stamp.to_sec() - m.scan_time + shift
        k = np.arange(n - 1)
        index = n - 1 - k   # sensor order: bag beam N-1 first
        revs.append(stream.revolution_beams(first + (k + 0.5) * m.time_increment, bearings[index], ranges[index],
                                            intensities[index]))
        expected.append({"stamp": first + (n - 1.5) * m.time_increment, "bearings": bearings[1:],
                         "ranges": ranges[1:], "intensities": intensities[1:], "scan_time": m.scan_time})
    return revs, expected


def test_real_recording_is_reproduced(rig, real_bag):
    # Scans 55-90: the first zero readings of the recording are among them.
    revs, expected = bag_revolutions(real_bag, 55, 36, time.time() + 2.0)
    rig.start_node()
    emitter = rig.emit(revs)
    wait_for(lambda: not emitter.is_alive(), 15.0)
    scans = final_scans(rig)
    assert len(scans) >= 22, rig.node_log()
    stamps = np.array([e["stamp"] for e in expected])
    for s in scans:
        e = expected[int(np.argmin(np.abs(stamps - s.stamp)))]
        assert abs(s.stamp - e["stamp"]) < 0.002
        assert len(s.ranges) == len(e["ranges"])          # the recording's beam count, revolution by revolution
        assert np.degrees(np.max(np.abs(s.beam_angles() - e["bearings"]))) < 0.1
        assert np.array_equal(np.isnan(s.ranges), np.isnan(e["ranges"]))
        finite = ~np.isnan(s.ranges)
        assert np.max(np.abs(s.ranges[finite] - e["ranges"][finite])) <= RANGE_TOL
        lit = finite & (e["ranges"] > 0)
        np.testing.assert_array_equal(s.intensities[lit], e["intensities"][lit])
        assert s.scan_time == pytest.approx(e["scan_time"], abs=0.001)
    assert np.mean([np.mean(s.ranges == 0) for s in scans]) > 0.001  # its zero readings survive as 0.0


class CorruptingPort:
    """Passes packets to a port, flipping one bit in every `every`-th (a noisy line)."""

    def __init__(self, port, every):
        self.port, self.every, self.count = port, every, 0

    def write(self, data):
        self.count += 1
        if self.count % self.every == 0:
            data = bytearray(data)
            data[10] ^= 0x10
            data = bytes(data)
        return self.port.write(data)


def test_noisy_line_holes_scans_and_reports_crc_errors(rig):
    revs = list(stream.synthetic_revolutions(time.time() + 2.0, duration=4.0, seed=7))
    truth = Truth(revs)
    rig.start_node()
    emitter = stream.Ld19Emitter(revs, CorruptingPort(rig.port, 40))
    emitter.start()
    rig.emitters.append(emitter)
    wait_for(lambda: not emitter.is_alive(), 15.0)
    streamed = time.time()
    scans = final_scans(rig)
    assert len(scans) >= 24, rig.node_log()
    # A lost packet is a hole of 12 NaN beams; the beams around it stay where they were measured.
    check_native_scans_with_holes = [np.count_nonzero(np.isnan(s.ranges) & ~np.isnan(truth.ranges[truth.match(s)[0]]))
                                     for s in scans]
    assert sum(n >= 12 for n in check_native_scans_with_holes) >= len(scans) // 2
    for s in scans:
        best, angle_err, time_err = truth.match(s)
        assert len(s.ranges) == 450 and angle_err.max() < ANGLE_TOL and time_err.max() < 0.002
        got = ~np.isnan(s.ranges)
        assert np.max(np.abs(s.ranges[got] - truth.ranges[best][got])) <= RANGE_TOL
    diags = [d for d in rig.diagnostics() if d["recv"] < streamed - 1.2 and d["values"].get("CRC errors (1/s)")]
    assert diags and float(diags[-1]["values"]["CRC errors (1/s)"]) > 5
    assert float(diags[-1]["values"]["CRC error share (%)"]) == pytest.approx(2.5, abs=1.0)
    assert diags[-1]["level"] == 1 and "CRC" in diags[-1]["message"]  # WARN: more than 1 % lost


def test_device_falling_silent_is_reported_and_recovers(rig):
    rig.start_node()
    first = rig.emit(stream.synthetic_revolutions(time.time() + 2.0, duration=3.0, seed=8))
    assert wait_for(lambda: len(rig.scans()) >= 5, 15.0), rig.node_log()
    wait_for(lambda: not first.is_alive(), 10.0)
    t_silent = time.time()
    silent = wait_for(lambda: [d for d in rig.diagnostics() if "silent" in d["message"] and d["level"] == 2], 6.0)
    assert silent, rig.diagnostics()[-3:]
    assert wait_for(lambda: "reopening the port" in rig.node_log(), 6.0)  # 3 s without a byte
    assert_recording_since(rig, t_silent + 0.3)
    assert not [s for s in rig.scans() if s.recv > t_silent + 0.3]
    t_back = time.time()
    revs = list(stream.synthetic_revolutions(t_back + 0.2, duration=3.0, seed=9))
    rig.emit(revs)
    back = wait_for(lambda: [s for s in rig.scans() if s.recv > t_back], 10.0)
    assert back and all(s.stamp > t_back for s in back), rig.node_log()
    check_native_scans(back, Truth(revs), time_tol=0.002)
    assert rig.node.poll() is None and "Traceback" not in rig.node_log()


def write_paced(port, packets, stop_event):
    """Write (completion time, bytes) packets to the pty at their times (relative to now), 20 ms at a time."""
    start = time.time()
    t0 = packets[0][0]
    j = 0
    while j < len(packets) and not stop_event.is_set():
        now = time.time() - start + t0
        k = j
        while k < len(packets) and packets[k][0] <= now:
            k += 1
        if k > j:
            port.write(b"".join(p for _, p in packets[j:k]))
            j = k
        time.sleep(0.02)


@pytest.mark.parametrize("kind,reason", [("stopped", "motor stopped"), ("fast", "out of range"),
                                         ("stuck", "never wrap")], ids=["stopped", "fast", "stuck"])
def test_valid_packets_that_form_no_revolution_are_reported_with_the_reason(rig, kind, reason):
    from test_ld19_scan import stalled_packets
    rig.start_node()
    # First a healthy sensor, so that a stale rate from its revolutions would show.
    rig.emit(stream.synthetic_revolutions(time.time() + 1.0, duration=2.0, seed=11))
    assert wait_for(lambda: len(rig.scans()) >= 5, 15.0), rig.node_log()
    wait_for(lambda: not rig.emitters[-1].is_alive(), 10.0)
    stop_event = threading.Event()
    writer = threading.Thread(target=write_paced, daemon=True,
                              args=(rig.port, stalled_packets(kind, 0.0, 6.0), stop_event))
    t_stall = time.time()
    writer.start()
    try:
        named = wait_for(lambda: [d for d in rig.diagnostics() if d["recv"] > t_stall + 1.5 and d["level"] == 2
                                  and reason in d["message"]], 8.0)
        assert named, rig.diagnostics()[-3:]
        published = len(rig.scans())
        # Still named, and the rates are what is published now: nothing.
        later = wait_for(lambda: [d for d in rig.diagnostics() if d["recv"] > named[-1]["recv"] + 1.5], 5.0)
        assert later and reason in later[-1]["message"] and later[-1]["level"] == 2, later[-1:]
        values = later[-1]["values"]
        assert float(values["Publish rate (Hz)"]) == 0.0 and float(values["Rotation rate (Hz)"]) == 0.0, values
        assert len(rig.scans()) == published
    finally:
        stop_event.set()
        writer.join(10)
    assert rig.node.poll() is None and "Traceback" not in rig.node_log()
    assert reason in rig.node_log()


def log_times(log, text):
    """Wall times of the node's log lines containing ``text`` (rospy: "[LEVEL] [seconds]: message")."""
    import re
    return [float(m.group(1)) for line in log.splitlines() if text in line
            for m in [re.search(r"\[(\d+\.\d+)\]", line)] if m]


def test_reconnect_backoff_doubles_up_to_reconnect_max(rig):
    # No device: the node tries to open the port after waits of 0.5, 1, 2, 2, 2 ... s (doubling, capped by
    # reconnect_max = 2), i.e. at 0, 0.5, 1.5, 3.5, 5.5, 7.5, 9.5 s after its first try. The device appears
    # at 7.7 s: the next try, at 9.5 s, opens it (without backoff it would open at once; uncapped, at 15.5 s).
    rig.port.unplug()
    rig.start_node("_reconnect_max:=2.0")
    assert wait_for(lambda: log_times(rig.node_log(), "cannot open LD19 port"), 15.0), rig.node_log()
    first_try = log_times(rig.node_log(), "cannot open LD19 port")[0]
    time.sleep(max(first_try + 7.7 - time.time(), 0.0))
    assert not log_times(rig.node_log(), "opened LD19 port")
    rig.port.plug()
    assert wait_for(lambda: log_times(rig.node_log(), "opened LD19 port"), 10.0), rig.node_log()
    opened = log_times(rig.node_log(), "opened LD19 port")[0] - first_try
    assert 9.5 - 0.1 < opened < 9.5 + 0.5, opened
    assert rig.node.poll() is None and "Traceback" not in rig.node_log()


def test_ld19_launch_and_the_simulated_stream_on_a_link(roscore, tmp_path):
    # What the README tells a user without hardware: python3 -m lidar_sweep.ld19_stream --scene room --link L,
    # then roslaunch lidar_sweep ld19.launch port:=L (here with bins:=720). Scans come out on /scan, 720 bins,
    # with the simulated room's ranges.
    rig = Rig(tmp_path, "")
    link = tmp_path / "ttySim"
    procs = []
    try:
        env = dict(os.environ)
        stream_proc = subprocess.Popen([sys.executable, "-m", "lidar_sweep.ld19_stream", "--scene", "room", "--link",
                                        str(link), "--duration", "8", "--seed", "3"], stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, universal_newlines=True, start_new_session=True)
        procs.append(stream_proc)
        assert wait_for(lambda: os.path.islink(str(link)), 10.0)
        launch = subprocess.Popen(["roslaunch", "--wait", "lidar_sweep", "ld19.launch", "port:=%s" % link,
                                   "bins:=720", "frame_id:=ld19_sim"], stdout=open(str(tmp_path / "launch.out"), "w"),
                                  stderr=subprocess.STDOUT, start_new_session=True, env=env)
        procs.append(launch)
        assert wait_for(lambda: len(rig.scans()) >= 15, 25.0), (tmp_path / "launch.out").read_text()
        scans = rig.scans()
        for s in scans:
            assert s.frame_id == "ld19_sim" and len(s.ranges) == 720
            assert s.angle_increment == pytest.approx(2 * np.pi / 720)
            finite = np.isfinite(s.ranges) & (s.ranges > 0)
            # The room's walls, floor and ceiling, as the perpendicular rig sees them: 0.2 .. 12 m, most bins lit.
            assert finite.mean() > 0.5 and s.ranges[finite].min() > 0.2 and s.ranges[finite].max() < 12.0
        stream_proc.wait(20)
        assert stream_proc.returncode == 0, stream_proc.stderr.read()
        assert "LD19 stream on %s" % link in stream_proc.stderr.read()
        assert not os.path.lexists(str(link))                  # the link is removed when the stream ends
    finally:
        for proc in procs:
            stop(proc)
        rig.close()


@pytest.mark.parametrize("given, message", [
    ({"~bins": 10000000}, "~bins must be in [0, 3600]"),
    ({"~range_max": 0.0}, "~range_max must be in (0, 1000]"),
    ({"~range_min": 20.0}, "~range_max (12) must be greater than ~range_min (20)"),
    ({"~frame_id": "my laser"}, "~frame_id must be a frame name"),
    ({"~frame_id": ""}, "~frame_id must be a frame name"),
    ({"~crop_windows": ["12", "34"]}, "~crop_windows entries must be [from_deg, to_deg] pairs"),
    ({"~crop_windows": [[float("nan"), 10]]}, "~crop_windows must be a finite number"),
    ({"~crop_windows": [[0, 1e300]]}, "~crop_windows must be in [-720, 720]"),
])
def test_parameters_that_make_no_sense_are_refused_by_name(given, message):
    from lidar_sweep.config import ConfigError
    from lidar_sweep.nodes.ld19_driver import read_params
    with pytest.raises(ConfigError) as refused:
        read_params(lambda name, default=None: given.get(name, default))
    assert message in str(refused.value)


def test_crop_windows_may_wrap_through_zero():
    from lidar_sweep.nodes.ld19_driver import read_params
    params = read_params(lambda name, default=None: {"~crop_windows": [[350, 10]]}.get(name, default))
    assert params["crop_windows"] == [(350.0, 10.0)] and params["frame_id"] == "laser"


def test_a_lasting_device_problem_is_logged_once_then_every_period_with_the_count_held_back(monkeypatch):
    """The driver's complaints go through the nodes' one throttle (nodes.logs.Throttle): once, then every
    COMPLAINT_PERIOD s with how many were held back; another problem is news at once; a new connection's are too."""
    from types import SimpleNamespace

    from lidar_sweep.nodes import ld19_driver, logs
    now = [100.0]
    monkeypatch.setattr(logs.time, "monotonic", lambda: now[0])
    node, logged = SimpleNamespace(_complaints={}), []
    complain = ld19_driver.Ld19Node._complain
    for _ in range(5):
        complain(node, "lost", "device lost", logged.append)
    complain(node, "open:busy", "cannot open", logged.append)
    assert logged == ["device lost", "cannot open"]
    now[0] += ld19_driver.COMPLAINT_PERIOD
    complain(node, "lost", "device lost", logged.append)
    assert logged[-1] == "device lost (4 more like it not logged)"
