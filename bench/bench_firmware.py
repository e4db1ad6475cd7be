"""Firmware figures: flash and RAM of the AVR build (avr-size), and, from a 20 s simavr run under a private
roscore, the PWM frame jitter, the angle-report jitter and servo_bridge's timestamp error against the pulses.

    python3 bench/bench_firmware.py      (in the ROS environment: make bench)
"""
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))      # the firmware-in-simavr harness is test support code

from servo_simcheck import SimRun, compare, make_firmware, percentile  # noqa: E402

SECONDS = 20.0
PPM = 2500.0
WARMUP = 3.0


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_roscore(logdir):
    port = free_port()
    uri = f"http://127.0.0.1:{port}"
    os.environ.update(ROS_MASTER_URI=uri, ROS_HOSTNAME="127.0.0.1", ROS_LOG_DIR=logdir)
    proc = subprocess.Popen(["roscore", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    import rosgraph
    deadline = time.monotonic() + 30
    while not rosgraph.is_master_online(uri):
        if time.monotonic() > deadline or proc.poll() is not None:
            raise RuntimeError("roscore did not come up")
        time.sleep(0.2)
    return proc


def us(x):
    return f"{x * 1e6:8.1f} µs"


def main():
    out = make_firmware(REPO / "firmware", "size", "sim")
    flash = int(re.search(r"Program:\s+(\d+) bytes", out).group(1))
    ram = int(re.search(r"Data:\s+(\d+) bytes", out).group(1))
    print("plain-serial firmware (make -C firmware size, avr-gcc 5.4 -Os, atmega328p):")
    print(f"  flash {flash} bytes ({flash / 32256:.1%} of the Uno's 32256), static RAM {ram} bytes "
          f"({ram / 2048:.1%} of 2048)")
    print("rosserial firmware: needs ros_lib, not available here; measure with arduino-cli (firmware/README.md)")

    with tempfile.TemporaryDirectory() as tmp:
        core = start_roscore(tmp)
        try:
            run = SimRun(REPO, tmp, SECONDS, ppm=PPM)
            truth, (stamps, angles) = run.run()
        finally:
            os.killpg(core.pid, signal.SIGINT)
            try:
                core.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(core.pid, signal.SIGKILL)
    c = compare(truth, stamps, angles, start=stamps[0] + WARMUP)
    errs = c["stamp_err"]
    abs_errs = [abs(e) for e in errs]
    frame_dev = [(b - a) / 16e6 for a, b in zip(truth.cycles, truth.cycles[1:])]
    report = [b - a for a, b in zip(stamps, stamps[1:]) if a >= stamps[0] + WARMUP]
    print(f"simavr run: {SECONDS:.0f} s paced to wall time, device clock {PPM:+.0f} ppm, 50 Hz, 115200 baud; "
          f"simulation fell behind by {truth.max_lag_s * 1e3:.2f} ms at worst")
    print(f"  pulses {len(truth.times)}, published {len(stamps)}, compared after {WARMUP:.0f} s warm-up "
          f"{c['matched']} (unmatched {c['unmatched']})")
    print(f"  PWM frame period (device clock): mean {us(statistics.mean(frame_dev))}, "
          f"jitter (sd) {us(statistics.pstdev(frame_dev))}")
    print(f"  angle-report interval (published stamps): mean {us(statistics.mean(report))}, "
          f"jitter (sd) {us(statistics.pstdev(report))}, max deviation "
          f"{us(max(abs(r - statistics.mean(report)) for r in report))}")
    print(f"  timestamp error (stamp - pulse edge): mean {us(statistics.mean(errs))}, median |e| "
          f"{us(statistics.median(abs_errs))}, p99 |e| {us(percentile(abs_errs, 99))}, max |e| {us(max(abs_errs))}")
    print(f"  angle error: max {max(abs(e) for e in c['angle_err']):.2e} rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
