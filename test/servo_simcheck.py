"""Check the servo firmware and servo_bridge against the simulated servo pulses (used by the tests and the bench).

`SimRun` builds nothing; it runs firmware/build/sim/servo_sim on the plain-serial ELF, servo_bridge on its pty
(under the roscore that ROS_MASTER_URI names), records `servo/angle` with rostopic, sends sweep commands at
given times, and stops everything. `read_sim_log` turns the harness log into the truth: every PWM frame's
start in host time (from pin 9's rising edges) and its commanded width (from the OCR1A writes, latched at the
next frame start as the hardware does). `compare` matches the published angles to it.

The truth's angle uses the firmware's default map (1500 µs = 0, 10 µs per degree), stated here independently
of the firmware so that a wrong map there is caught.
"""
import bisect
import collections
import math
import os
import shutil
import signal
import subprocess
import time

CENTER_US = 1500.0
US_PER_DEG = 10.0

Truth = collections.namedtuple("Truth", "times widths cycles commands max_lag_s dropped")
Truth.__doc__ = """times: host time (s) of each frame's rising edge; widths: pulse width (µs) of that frame;
cycles: the edges' CPU cycles; commands: host times at which each command line's newline reached the device;
max_lag_s: how far the simulation fell behind the wall clock at worst; dropped: bytes the pty refused."""


def make_firmware(firmware_dir, *targets, timeout=300):
    """Run make in firmware/ (host tests, the AVR build, the simulator); returns its output, raises on failure
    with the tail of it, and says which tool is missing if one is."""
    for tool in ("make", "g++", "gcc", "avr-gcc", "avr-size"):
        if shutil.which(tool) is None:
            raise RuntimeError("%s is not installed (apt-packages.txt lists build-essential, gcc-avr, "
                               "avr-libc, arduino-core-avr, simavr, libsimavr-dev, libgtest-dev)" % tool)
    proc = subprocess.run(["make", "-j2", "-C", str(firmware_dir), *targets], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        raise RuntimeError("make -C %s %s failed:\n%s" % (firmware_dir, " ".join(targets), proc.stdout[-4000:]))
    return proc.stdout


def width_to_deg(width_us):
    return (width_us - CENTER_US) / US_PER_DEG


def read_sim_log(path):
    t0_ns = None
    cps = None
    rises = []
    writes = []
    commands = []
    max_lag_s = float("nan")
    dropped = 0
    with open(path) as f:
        for line in f:
            parts = line.split()
            if not parts:
                continue
            kind = parts[0]
            if kind == "R":
                rises.append(int(parts[1]))
            elif kind == "W":
                writes.append((int(parts[1]), int(parts[2])))
            elif kind == "I" and parts[2] == "10":
                commands.append(int(parts[1]))
            elif kind == "H":
                t0_ns, cps = int(parts[1]), float(parts[2])
            elif kind == "L":
                max_lag_s, dropped = int(parts[1]) * 1e-9, int(parts[2])
    if t0_ns is None:
        raise ValueError("%s: no header line; did servo_sim start?" % (path,))
    write_cycles = [c for c, _ in writes]
    times, widths, cycles = [], [], []
    for c in rises:
        i = bisect.bisect_left(write_cycles, c) - 1  # last OCR1A write before this frame started
        if i < 0:
            continue
        times.append(t0_ns * 1e-9 + c / cps)
        widths.append(writes[i][1] / 2.0)
        cycles.append(c)
    commands = [t0_ns * 1e-9 + c / cps for c in commands]
    return Truth(times, widths, cycles, commands, max_lag_s, dropped)


def read_echo(path):
    """(stamps, angles) from `rostopic echo -p` of lidar_sweep/ServoAngle."""
    stamps, angles = [], []
    with open(path) as f:
        header = None
        for line in f:
            cols = line.strip().split(",")
            if header is None:
                if not cols[0].startswith("%time"):
                    continue  # rostopic's warnings before the first message
                header = cols
                i_stamp = header.index("field.header.stamp")
                i_angle = header.index("field.angle")
                continue
            if len(cols) != len(header):
                continue
            stamps.append(int(cols[i_stamp]) * 1e-9)
            angles.append(float(cols[i_angle]))
    return stamps, angles


def percentile(values, q):
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, round(q / 100.0 * (len(s) - 1)))]


def compare(truth, stamps, angles, start=None, end=None):
    """Match each published sample to the truth frame nearest in time (within half a frame). Returns a dict:
    matched, unmatched, stamp_err (list, s, published minus true), angle_err (list, rad)."""
    stamp_err, angle_err = [], []
    unmatched = 0
    for stamp, angle in zip(stamps, angles):
        if (start is not None and stamp < start) or (end is not None and stamp > end):
            continue
        i = bisect.bisect_left(truth.times, stamp)
        best = min((j for j in (i - 1, i) if 0 <= j < len(truth.times)),
                   key=lambda j: abs(truth.times[j] - stamp), default=None)
        if best is None:
            unmatched += 1
            continue
        period = (truth.times[min(best + 1, len(truth.times) - 1)] - truth.times[max(best - 1, 0)]) / 2
        err = stamp - truth.times[best]
        if abs(err) >= period / 2:
            unmatched += 1
            continue
        stamp_err.append(err)
        angle_err.append(angle - math.radians(width_to_deg(truth.widths[best])))
    return {"matched": len(stamp_err), "unmatched": unmatched, "stamp_err": stamp_err, "angle_err": angle_err}


def motion(truth, start, end, span=5):
    """Extremes of the commanded angle (deg) and of its speed (deg/s of device time, over `span` frames to
    average out the 0.05 deg width quantum), and the median frame period (s of device time), for the frames
    whose edges lie in [start, end] (host time). Device time: the firmware's own clock (16 MHz cycles)."""
    idx = [i for i, t in enumerate(truth.times) if start <= t <= end]
    if len(idx) <= span:
        raise ValueError("too few frames in the interval")
    deg = [width_to_deg(truth.widths[i]) for i in idx]
    times = [truth.cycles[i] / 16e6 for i in idx]
    speeds = [abs(deg[k + span] - deg[k]) / (times[k + span] - times[k]) for k in range(len(idx) - span)]
    periods = [b - a for a, b in zip(times, times[1:])]
    return {"min_deg": min(deg), "max_deg": max(deg), "max_speed": max(speeds), "frames": len(idx),
            "period_median": percentile(periods, 50)}


class SimRun:
    """servo_sim + servo_bridge + a recorder, run for `seconds` of simulated (= wall) time."""

    def __init__(self, repo, workdir, seconds, ppm=0.0, commands=(), bridge_args=()):
        self.repo = str(repo)
        self.workdir = str(workdir)
        self.seconds = float(seconds)
        self.ppm = float(ppm)
        self.commands = sorted(commands)  # (seconds after the sim starts, command text)
        self.bridge_args = list(bridge_args)
        self.link = os.path.join(self.workdir, "servo.pty")
        self.sim_log = os.path.join(self.workdir, "sim.log")
        self.echo_out = os.path.join(self.workdir, "angle.csv")
        self.bridge_log = os.path.join(self.workdir, "bridge.log")
        self.procs = []

    def _start(self, args, out, **kw):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(out, "w") as f:
            proc = subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True, **kw)
        self.procs.append(proc)
        return proc

    def run(self):
        elf = os.path.join(self.repo, "firmware", "build", "avr", "servo_sweep_serial.elf")
        sim = os.path.join(self.repo, "firmware", "build", "sim", "servo_sim")
        for path in (elf, sim):
            if not os.path.exists(path):
                raise RuntimeError("%s is missing: run make -C firmware avr sim first" % path)
        try:
            # The bridge first, on a port that does not exist yet: it must say so and keep retrying.
            self._start(["rosrun", "lidar_sweep", "servo_bridge", "_port:=%s" % self.link, "_reconnect_max:=0.5",
                         "__name:=servo_bridge_sim", *self.bridge_args], self.bridge_log)
            self._start(["rostopic", "echo", "-p", "/servo/angle"], self.echo_out)
            self._wait_for_bridge("cannot open serial port", 30.0)
            sim_proc = self._start([sim, "--elf", elf, "--log", self.sim_log, "--seconds", str(self.seconds),
                                    "--ppm", str(self.ppm), "--link", self.link],
                                   os.path.join(self.workdir, "sim.out"))
            started = time.monotonic()
            pubs = []
            for at, text in self.commands:
                delay = started + at - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                pubs.append(self._start(["rostopic", "pub", "-1", "/servo/sweep_command", "std_msgs/String",
                                         "data: '" + text + "'"], os.path.join(self.workdir, "pub.log")))
            try:
                sim_proc.wait(timeout=self.seconds + 30)
            except subprocess.TimeoutExpired:
                raise RuntimeError("servo_sim did not finish in time") from None
            if sim_proc.returncode != 0:
                with open(os.path.join(self.workdir, "sim.out")) as f:
                    raise RuntimeError("servo_sim failed (%s): %s" % (sim_proc.returncode, f.read()[-2000:]))
            time.sleep(0.5)  # the last frames through the bridge and the recorder
        finally:
            self.stop()
        return read_sim_log(self.sim_log), read_echo(self.echo_out)

    def _wait_for_bridge(self, text, timeout):
        deadline = time.monotonic() + timeout
        while text not in self.bridge_output():
            if time.monotonic() > deadline or self.procs[0].poll() is not None:
                raise RuntimeError("servo_bridge did not report %r:\n%s" % (text, self.bridge_output()[-2000:]))
            time.sleep(0.1)

    def stop(self):
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        for proc in self.procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)

    def bridge_output(self):
        with open(self.bridge_log) as f:
            return f.read()
