"""lidar_sweep.servo_link (ROS-free): frame codec, device clock, clock estimate, stamping."""
import random
import struct

import pytest

from lidar_sweep.servo_link import (
    ClockEstimator,
    DeviceClock,
    FrameDecoder,
    LogLine,
    Sample,
    SampleStamper,
    crc16_ccitt,
    encode_sample,
    sweep_command,
)


def test_crc_check_value():
    assert crc16_ccitt(b"123456789") == 0x29B1


def log_frame(level, text):
    body = bytes([2, len(text) + 1, level]) + text.encode()
    return b"\xa5\x5a" + body + struct.pack("<H", crc16_ccitt(body))


def test_decoder_survives_noise_corruption_and_split_reads():
    good = [encode_sample(i, 1000 * i, 50, 3000 + i, 10 * i) for i in range(5)]
    bad = bytearray(good[2])
    bad[8] ^= 0x40  # corrupt a payload byte: CRC must catch it
    empty_log = b"\xa5\x5a\x02\x00" + struct.pack("<H", crc16_ccitt(b"\x02\x00"))  # no level byte: invalid
    stream = b"\x5a\xa5\xff" + empty_log + good[0] + good[1] + bytes(bad) + b"\xa5\x5a\x01\x0b" + good[3] \
        + log_frame(1, "clamped") + good[4]
    decoder = FrameDecoder(byte_time=1e-4)
    out = []
    for i in range(0, len(stream), 7):  # arbitrary read boundaries
        out += decoder.feed(stream[i:i + 7], float(i))
    samples = [f for f in out if isinstance(f, Sample)]
    assert [s.seq for s in samples] == [0, 1, 3, 4]
    assert [s.width_ticks for s in samples] == [3000, 3001, 3003, 3004]
    assert [f for f in out if isinstance(f, LogLine)] == [LogLine("warn", "clamped")]
    assert decoder.bad_frames >= 1


def test_end_time_accounts_for_bytes_read_after_the_frame():
    frames = encode_sample(1, 0, 0, 3000, 0) + encode_sample(2, 20000, 0, 3000, 0)
    out = FrameDecoder(byte_time=1e-4).feed(frames, 10.0)
    assert out[0].end_time == pytest.approx(10.0 - 17e-4)
    assert out[1].end_time == pytest.approx(10.0)


def test_device_clock_unwraps_and_detects_restart():
    clock = DeviceClock()
    assert clock.seconds(2**32 - 10000) == pytest.approx((2**32 - 10000) * 1e-6)
    assert clock.seconds(10000) == pytest.approx((2**32 + 10000) * 1e-6)  # wrapped
    assert clock.extend(2**32 - 5000) == pytest.approx((2**32 - 5000) * 1e-6)  # just before the wrap
    assert clock.seconds(30000) == pytest.approx((2**32 + 30000) * 1e-6)
    clock2 = DeviceClock()
    clock2.seconds(500 * 1000000)
    assert clock2.seconds(20000) is None  # went back 500 s: the device restarted
    assert clock2.seconds(40000) == pytest.approx(0.04)


@pytest.mark.parametrize("ppm", [-5000, 0, 3000])
def test_estimator_recovers_offset_and_drift_under_positive_delays(ppm):
    rng = random.Random(ppm)
    est = ClockEstimator()
    errors = []
    for k in range(3000):  # 60 s at 50 Hz
        dev = 123.0 + k * 0.02
        host = 1.7e9 + dev * (1 + ppm * 1e-6)
        delay = rng.expovariate(1 / 0.002) + (0.05 if rng.random() < 0.02 else 0)  # 2 ms mean, rare 50 ms stalls
        est.add(dev, host + delay)
        errors.append(est.host_time(dev) - host)
    assert est.drift == pytest.approx(ppm * 1e-6, abs=20e-6)
    # After 5 s the minima have found nearly undelayed frames (arrival times alone would be 2 ms off on average
    # and 50 ms at worst); in seconds 1-5 the drift is still coarse, so the error is larger but bounded. (The
    # very first frames can only be as good as their own delays.)
    assert max(abs(e) for e in errors[250:]) < 0.3e-3
    assert max(abs(e) for e in errors[50:250]) < 3e-3


def test_estimator_ignores_host_stalls():
    # A busy host delays every frame for 0.6 s and later for 1.5 s, then delivers them in a burst.
    rng = random.Random(7)
    est = ClockEstimator()
    errors = []
    for k in range(3000):
        dev = k * 0.02
        host = 5000.0 + dev * (1 + 3000e-6)
        delay = rng.expovariate(1 / 0.0003)
        for start, length in ((10.0, 0.6), (30.0, 1.5)):
            if start <= dev < start + length:
                delay += start + length - dev
        est.add(dev, host + delay)
        errors.append(est.host_time(dev) - host)
    assert max(abs(e) for e in errors[250:]) < 0.1e-3  # stamps follow device time, not the late arrivals


def test_estimator_rides_out_an_overload_just_after_warm_up():
    # As seen in simavr on a loaded host: from 1.5 s to 2.9 s every frame is late by 15 ms growing to 110 ms.
    rng = random.Random(3)
    est = ClockEstimator()
    errors = []
    for k in range(1000):
        dev = k * 0.02
        host = 100.0 + dev * (1 - 2500e-6)
        delay = rng.expovariate(1 / 0.0003) + (0.015 + (dev - 1.5) / 1.4 * 0.095 if 1.5 <= dev < 2.9 else 0.0)
        est.add(dev, host + delay)
        errors.append(est.host_time(dev) - host)
    assert max(abs(e) for e in errors[75:]) < 0.5e-3


def test_stamper_takes_off_transmit_time():
    baud = 115200
    stamper = SampleStamper(baud)
    byte = 10.0 / baud
    stamps = []
    for k in range(200):
        t_edge = 5000000 + k * 20000
        lag = 300
        host_send = 1000.0 + (t_edge + lag) * 1e-6
        frame = encode_sample(k, t_edge, lag, 3000, 0)
        (sample,) = FrameDecoder(byte).feed(frame, host_send + 17 * byte)  # arrives exactly on time
        stamps.append(stamper.stamp(sample)[0] - (1000.0 + t_edge * 1e-6))
    assert max(abs(s) for s in stamps) < 1e-6
    assert stamper.missed == 0


def test_stamper_counts_missed_frames_and_resets_on_restart():
    stamper = SampleStamper(115200)
    for seq, t in ((1, 100000000), (2, 100020000), (5, 100080000), (0, 20000)):
        s = Sample(seq, t, 0, 3000, 0.0, 1.0 + t * 1e-6)
        assert stamper.stamp(s) is not None          # the frame after a restart is stamped, not taken as stalled
    assert stamper.missed == 2
    assert stamper.restarts == 1


def test_sweep_command_text():
    assert sweep_command({}) is None
    assert sweep_command({"max_deg": 30.0, "min_deg": -12.5, "rate_hz": 100}) == \
        "min_deg=-12.5 max_deg=30 rate_hz=100"
    assert sweep_command({"speed_dps": 1e-7}) == "speed_dps=0"


def test_a_device_clock_that_stands_still_stamps_nothing_and_one_that_jumps_ahead_starts_anew():
    """A frame's device time that does not advance (a frozen clock) cannot be stamped: dropped and counted,
    where every stamp fell further behind. A device clock that runs ahead of the host's by seconds between two
    frames (it jumped) is a restart: the fit begins anew, where the stamps ran 4 s into the future."""
    stamper = SampleStamper(115200)
    host = 1000.0
    stamps = []
    for k in range(60):
        t = 5000000 + (k if k < 30 else 30) * 20000                    # frozen from frame 30 on
        stamped = stamper.stamp(Sample(k % 256, t, 10 * (k % 7), 3000, 0.0, host + k * 0.02))  # lag varies
        stamps.append(None if stamped is None else stamped[0])
    assert stamps[30] is not None and stamps[31:] == [None] * 29 and stamper.stalled == 29
    stamper = SampleStamper(115200)
    for k in range(100):
        t = 5000000 + k * 20000 + (4000000 if k >= 50 else 0)           # 4 s ahead from frame 50 on
        stamp, _ = stamper.stamp(Sample(k % 256, t, 0, 3000, 0.0, host + k * 0.02 + 0.001))
        assert abs(stamp - (host + k * 0.02)) < 0.01, (k, stamp - host - k * 0.02)
    assert stamper.restarts == 1 and stamper.stalled == 0
