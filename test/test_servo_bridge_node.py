"""The servo_bridge process on a pty driven from Python: it survives the device going away and coming back
(rebooted, its clock restarted), sends its sweep parameters on every connect, and refuses bad parameters with a
clear message."""
import os
import signal
import subprocess
import threading
import time
import tty

import pytest

from lidar_sweep.servo_link import encode_sample

from servo_simcheck import read_echo


class FakeDevice:
    """A pty with frames at 50 Hz whose device clock starts at 0 when the device 'boots'."""

    def __init__(self, link):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        if os.path.lexists(link):
            os.unlink(link)
        os.symlink(os.ttyname(self.slave), link)
        self.link = link
        self.stop_event = threading.Event()
        self.sent = []  # (host time of the edge, angle)
        self.received = b""  # what the bridge wrote to the device
        os.set_blocking(self.master, False)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        boot = time.time()
        seq = 0
        while not self.stop_event.is_set():
            edge = time.time()
            angle_e4 = (seq * 37) % 10000 - 5000
            try:
                os.write(self.master, encode_sample(seq, int((edge - boot) * 1e6), 0, 3000, angle_e4))
            except OSError:
                break
            self.sent.append((edge, angle_e4 * 1e-4))
            try:
                self.received += os.read(self.master, 1024)
            except BlockingIOError:
                pass
            seq = (seq + 1) % 256
            time.sleep(0.02)

    def unplug(self):
        self.stop_event.set()
        self.thread.join(5)
        os.unlink(self.link)
        os.close(self.master)
        os.close(self.slave)


def wait_for(path, text, proc, timeout=30.0):
    deadline = time.monotonic() + timeout
    while True:
        with open(path) as f:
            out = f.read()
        if out.count(text) >= 1:
            return out
        assert proc.poll() is None, f"servo_bridge exited:\n{out[-2000:]}"
        assert time.monotonic() < deadline, f"servo_bridge never logged {text!r}:\n{out[-2000:]}"
        time.sleep(0.1)


def stop(procs):
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)


def start(args, out):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(out, "w") as f:
        return subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)


def test_bridge_survives_unplug_and_device_restart(roscore, tmp_path):
    link = str(tmp_path / "servo.pty")
    log, echo = str(tmp_path / "bridge.log"), str(tmp_path / "angle.csv")
    procs = [start(["rosrun", "lidar_sweep", "servo_bridge", f"_port:={link}", "_reconnect_max:=0.5",
                    "_max_deg:=30", "_speed_dps:=20.5", "__name:=servo_bridge_unplug"], log)]
    try:
        procs.append(start(["rostopic", "echo", "-p", "/servo/angle"], echo))
        wait_for(log, "cannot open serial port", procs[0])
        first = FakeDevice(link)
        wait_for(log, "servo_bridge: reading", procs[0])
        time.sleep(2.0)
        first.unplug()
        time.sleep(1.5)  # the bridge notices (read error or silence) and retries
        second = FakeDevice(link)
        time.sleep(2.0)
        second.unplug()
        time.sleep(0.5)
        assert procs[0].poll() is None, "servo_bridge died with the device"
    finally:
        stop(procs)
    stamps, angles = read_echo(echo)
    out = open(log).read()
    assert "lost" in out or "no frames" in out, out[-2000:]
    # The sweep parameters given to the bridge go to the device on every connect.
    assert first.received == second.received == b"max_deg=30 speed_dps=20.5\n"
    for device in (first, second):
        got = [(s, a) for s, a in zip(stamps, angles) if device.sent[0][0] - 0.1 <= s <= device.sent[-1][0] + 0.1]
        assert len(got) >= 0.8 * len(device.sent) - 25, f"{len(got)} published of {len(device.sent)} sent"
        # Stamps follow the edges (the writer's own jitter included), angles are carried unchanged.
        sent = dict((round(a, 4), t) for t, a in device.sent)
        for s, a in got:
            assert abs(s - sent[round(a, 4)]) < 0.02


def test_bad_parameter_is_refused_clearly(roscore, tmp_path):
    proc = subprocess.run(["rosrun", "lidar_sweep", "servo_bridge", "_baud:=-5", "__name:=servo_bridge_bad"],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert "~baud must be at least 300" in proc.stdout


@pytest.mark.parametrize("given, message", [
    ({"~latency": 5.0}, "~latency must be in [0, 1]"),         # milliseconds given for seconds
    ({"~speed_dps": -5.0}, "~speed_dps must be in (0, 1000]"),
    ({"~rate_hz": 1000.0}, "~rate_hz must be in [50, 300]"),
    ({"~us_per_deg": 0.5}, "~us_per_deg must be 1 to 50 in size"),
    ({"~frame_id": "a b"}, "~frame_id must be a frame name"),
])
def test_parameters_beyond_what_the_firmware_takes_are_refused_by_name(given, message):
    from lidar_sweep.config import ConfigError
    from lidar_sweep.nodes.servo_bridge import read_params
    with pytest.raises(ConfigError) as refused:
        read_params(lambda name, default=None: given.get(name, default))
    assert message in str(refused.value)


def test_a_command_longer_than_the_firmware_reads_is_not_sent():
    """The firmware keeps 99 characters of a line: a longer one is refused with a warning, not cut short (or,
    to a device that reads nothing, written until the node's only loop blocks)."""
    from lidar_sweep.nodes.servo_bridge import COMMAND_MAX, ServoBridge, read_params
    warnings = []
    bridge = ServoBridge(read_params(lambda name, default=None: default), publish=None,
                         log={"info": print, "warn": warnings.append, "error": print})
    bridge.command("speed_dps=30 " * 2000)
    assert bridge.pending == [] and "25999 characters not sent" in warnings[0] and str(COMMAND_MAX) in warnings[0]
    bridge.command("  min_deg=-30\tmax_deg=60\n")
    assert bridge.pending == ["min_deg=-30 max_deg=60"]


def test_firmware_text_is_escaped_and_a_flood_is_held_back_and_counted():
    from lidar_sweep.nodes.logs import Throttle, printable
    assert printable("boot\x00\x1b[2J\rok \u2028") == "boot\\x00\\x1b[2J\\x0dok \\u2028"
    now = [0.0]
    throttle = Throttle(burst=3, rate=1.0, clock=lambda: now[0])
    said = [throttle.let_through("line %d" % k) for k in range(50)]     # a flood in one instant
    assert said[:3] == ["line 0", "line 1", "line 2"] and said[3:] == [None] * 47
    now[0] = 2.0
    assert throttle.let_through("later") == "later (47 more like it not logged)"
    assert throttle.let_through("next") == "next"
