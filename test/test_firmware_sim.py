"""End to end in simulation: the plain-serial firmware in simavr (paced to wall-clock time, its clock 2500 ppm
fast like a ceramic resonator), servo_bridge on its pty under a real roscore, servo/angle recorded, and
everything checked against the PWM pulses the simulated Timer1 produced.

One 23 s run, with commands sent through `servo/sweep_command` on the way (each reaches the device about a
second later, rostopic's start-up; the checks use the instant the harness saw it arrive):
    0-9 s    defaults: -45..45 deg, 30 deg/s, 120 deg/s^2, 50 Hz (both limits reached by 5 s)
    9 s      "speed_dps=-5"                                 nonsense: rejected, nothing changes
    10 s     "min_deg=-20 max_deg=150 speed_dps=60 accel_dps2=300"   max_deg clamped to the servo's 100 deg;
             a pass takes 2.2 s, so 2.5 s after it the shaft is inside and the next 5.5 s see both limits
    18 s     "rate_hz=100"                                  frames (and reports) at 100 Hz

Bounds, and why:
  * angle: published angle minus the angle of the pulse measured at that instant, |err| <= 1e-4 rad. The frame
    carries the angle in 1e-4 rad, so 0.5e-4 is rounding; anything larger means the report and the pulse
    disagree (off by one frame is 30 deg/s * 20 ms = 1e-2 rad).
  * timestamp: published stamp minus the host time of the pulse's rising edge, after the first 3 s (the clock
    fit needs a few seconds to see the drift): median |err| <= 0.7 ms and 99th percentile <= 2 ms. The wire
    model hands each byte over when its stop bit ends, so what remains is pty and scheduler latency (tens of
    µs, and positive, which the lower-envelope fit removes) plus simavr's UART pacing bytes at 11 bits against
    the 10 the bridge assumes (~0.1 ms late). Leaving out the transmit-time correction (1.5 ms at 115200 baud)
    breaks the median bound; trusting arrival times without the drift fit breaks both within seconds.
"""
import re
import statistics
from pathlib import Path

import pytest

from lidar_sweep.nodes.servo_bridge import STATUS_FIRST

from servo_simcheck import (
    SimRun,
    compare,
    make_firmware,
    motion,
    percentile,
)

REPO = Path(__file__).resolve().parents[1]

PPM = 2500.0
SECONDS = 23.0
COMMANDS = [
    (9.0, "speed_dps=-5"),
    (10.0, "min_deg=-20 max_deg=150 speed_dps=60 accel_dps2=300"),
    (18.0, "rate_hz=100"),
]
QUANTUM_DEG = 0.05  # one 0.5 µs timer tick at 10 µs/deg


@pytest.fixture(scope="module")
def run(roscore, tmp_path_factory):
    try:
        make_firmware(REPO / "firmware", "avr", "sim")
    except RuntimeError as exc:
        pytest.fail(str(exc))
    sim = SimRun(REPO, tmp_path_factory.mktemp("servo_sim"), SECONDS, ppm=PPM, commands=COMMANDS)
    truth, (stamps, angles) = sim.run()
    assert len(truth.commands) == 3, "the three command lines did not all reach the device"
    return sim, truth, stamps, angles


def test_bridge_reported_the_absent_port_then_connected(run):
    sim, truth, stamps, _ = run
    out = sim.bridge_output()
    assert "cannot open serial port" in out  # started before the simulator made the pty
    assert "servo_bridge: reading" in out
    assert len(stamps) > 0.9 * len(truth.times), "servo_bridge published far fewer angles than there were pulses"


def test_published_angles_match_the_measured_pulses(run):
    _, truth, stamps, angles = run
    c = compare(truth, stamps, angles, start=stamps[0] + 3.0)
    lag = f"simulation behind wall clock by {truth.max_lag_s * 1e3:.1f} ms at worst"
    assert c["unmatched"] == 0, lag
    assert c["matched"] > 800
    assert max(abs(e) for e in c["angle_err"]) <= 1e-4, lag


def test_timestamps_match_the_pulse_edges(run):
    _, truth, stamps, angles = run
    c = compare(truth, stamps, angles, start=stamps[0] + 3.0)
    errs = [abs(e) for e in c["stamp_err"]]
    # (If these fail, see how far the simulation fell behind the wall clock: a host too busy to run it in real
    # time delays every frame, which no clock fit can tell from a clock offset.)
    lag = f"; simulation behind wall clock by {truth.max_lag_s * 1e3:.1f} ms at worst"
    assert statistics.median(errs) <= 0.7e-3, f"median {statistics.median(errs) * 1e3:.3f} ms" + lag
    assert percentile(errs, 99) <= 2e-3, f"p99 {percentile(errs, 99) * 1e3:.3f} ms" + lag


def test_default_limits_and_speed_until_a_valid_command(run):
    _, truth, _, _ = run
    m = motion(truth, truth.times[0], truth.commands[1])  # the rejected command changed nothing
    assert m["min_deg"] == pytest.approx(-45.0, abs=QUANTUM_DEG)
    assert m["max_deg"] == pytest.approx(45.0, abs=QUANTUM_DEG)
    assert 29.0 <= m["max_speed"] <= 30.0 + QUANTUM_DEG / 0.1  # speed over 5 frames: quantum / 100 ms
    assert m["period_median"] == pytest.approx(0.020, abs=1e-6)


def test_bridge_reports_the_device_clock_error(run):
    m = re.search(r"device clock ([+-]\d+) ppm against the host", run[0].bridge_output())
    assert m, "servo_bridge logged no clock estimate"
    # 20 ppm, plus what the simulation's own pacing adds: it falls behind the wall clock on a busy machine (by
    # max_lag_s at worst), which a fit over the estimate's frames (from about 2 s after the bridge started
    # until STATUS_FIRST) reads as a clock running slow (a loaded fresh-clone run here saw 23 ppm off).
    pacing = 1e6 * run[1].max_lag_s / (STATUS_FIRST - 2.0)
    assert abs(int(m.group(1)) - PPM) <= 20 + pacing, (m.group(0), run[1].max_lag_s)


def test_nonsense_command_rejected_with_a_message(run):
    sim = run[0]
    assert "servo firmware: rejected: speed_dps" in sim.bridge_output()


def test_command_changes_limits_and_speed_clamped_to_the_servo(run):
    sim, truth, _, _ = run
    assert "servo firmware: clamped to the servo range: min_deg=-20.0 max_deg=100.0" in sim.bridge_output()
    # Speed is obeyed from the command on; the new limits once the shaft has come inside them.
    m = motion(truth, truth.commands[1], truth.commands[2])
    assert m["max_speed"] <= 60.0 + QUANTUM_DEG / 0.1
    m = motion(truth, truth.commands[1] + 2.5, truth.commands[2])
    assert m["min_deg"] == pytest.approx(-20.0, abs=QUANTUM_DEG)
    assert m["max_deg"] == pytest.approx(100.0, abs=QUANTUM_DEG)  # 2500 µs, the servo's end
    assert m["max_speed"] >= 59.0


def test_rate_change_gives_100_hz_frames_and_reports(run):
    _, truth, stamps, angles = run
    start = truth.commands[2] + 0.1
    m = motion(truth, start, truth.times[-1])
    assert m["period_median"] == pytest.approx(0.010, abs=1e-6)
    assert m["min_deg"] >= -20.0 - 1e-9 and m["max_deg"] <= 100.0 + 1e-9
    c = compare(truth, stamps, angles, start=start)
    assert c["unmatched"] == 0
    assert c["matched"] >= 0.95 * m["frames"]
    assert max(abs(e) for e in c["angle_err"]) <= 1e-4
