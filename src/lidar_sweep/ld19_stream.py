"""LD19 byte-stream emitter, ROS-free: revolutions of simulated beams -> real LD19 packets, paced into a pty.

A revolution is any object with `t_start`, `times` (n,) absolute beam times (s), `bearings` (n,) REP-103 radians
in the laser frame, `ranges` (n,) metres (NaN = no return, 0 = zero reading) and `intensities` (n,) 0-255, as the
rig simulator (lidar_sweep.sim) produces and RevolutionBeams below is. The beams of successive revolutions form one
continuous stream cut into 12-point packets, as the sensor does, so packets straddle revolution boundaries.

Timing follows the model the driver assumes (lidar_sweep.ld19): a packet is sent when its last point is measured,
so its last byte is complete PACKET_TX_TIME later; its timestamp is that point's time on the sensor's own
millisecond clock, which has an arbitrary origin (sensor_clock_offset).
"""
import errno
import os
import threading
import time
import tty
from typing import NamedTuple

import numpy as np

from lidar_sweep.ld19 import (
    PACKET_LEN,
    PACKET_TX_TIME,
    POINTS_PER_PACKET,
    encode_packets,
)


class RevolutionBeams(NamedTuple):
    """One simulated revolution of beams (see the module docstring): float64 arrays, t_start the first beam's
    time unless given (revolution_beams)."""

    times: np.ndarray
    bearings: np.ndarray
    ranges: np.ndarray
    intensities: np.ndarray
    t_start: float


def revolution_beams(times, bearings, ranges, intensities, t_start=None):
    """A RevolutionBeams of array-likes; t_start defaults to the first beam's time."""
    times = np.asarray(times, dtype=np.float64)
    return RevolutionBeams(times, np.asarray(bearings, dtype=np.float64), np.asarray(ranges, dtype=np.float64),
                           np.asarray(intensities, dtype=np.float64),
                           float(times[0]) if t_start is None else float(t_start))


def beams_to_packet_fields(times, bearings, ranges, intensities, sensor_clock_offset=0.0):
    """Encode beams (a multiple of 12, in time order) as packets; returns (bytes, completion time of each packet)."""
    k = len(times) // POINTS_PER_PACKET
    shape = (k, POINTS_PER_PACKET)
    times = np.asarray(times, dtype=np.float64)[:k * POINTS_PER_PACKET].reshape(shape)
    theta = np.mod(-np.degrees(np.asarray(bearings, dtype=np.float64)[:k * POINTS_PER_PACKET]), 360.0).reshape(shape)
    ranges = np.asarray(ranges, dtype=np.float64)[:k * POINTS_PER_PACKET].reshape(shape)
    intensities = np.asarray(intensities, dtype=np.float64)[:k * POINTS_PER_PACKET].reshape(shape)
    no_return = ~np.isfinite(ranges)
    distance = np.where(no_return, 0.0, np.clip(np.nan_to_num(ranges) * 1000.0, 0.0, 65535.0))
    distance = np.rint(distance)
    # The sensor's "no return" is distance 0 with intensity 0; a zero reading keeps a nonzero intensity.
    intensity = np.where(no_return, 0.0, np.clip(intensities, 0, 255))
    intensity = np.where(~no_return & (distance == 0) & (np.rint(intensity) == 0), 1.0, intensity)
    span = np.mod(theta[:, -1] - theta[:, 0], 360.0)
    duration = times[:, -1] - times[:, 0]
    speed = np.where(duration > 0, span / np.where(duration > 0, duration, 1.0), 0.0)
    stamp_ms = np.floor((times[:, -1] + sensor_clock_offset) * 1000.0)
    data = encode_packets(speed, theta[:, 0] * 100.0, distance, intensity, theta[:, -1] * 100.0, stamp_ms)
    return data, times[:, -1] + PACKET_TX_TIME


def _check_clockwise(rev):
    """The LD19 turns clockwise: its REP-103 bearings must decrease with time, or no real stream is possible."""
    bearings = np.asarray(rev.bearings, dtype=np.float64)
    if bearings.size > 1:
        steps = np.mod(bearings[1:] - bearings[:-1] + np.pi, 2 * np.pi) - np.pi
        if np.median(steps) > 0:
            raise ValueError("revolution bearings increase with time (counter-clockwise), but the LD19 turns "
                             "clockwise, so no real byte stream has them; for lidar_sweep.sim.RigSimulator use "
                             "ld19_stream.clockwise_revolutions(rig, duration)")


def packets_from_revolutions(revolutions, sensor_clock_offset=12345.678):
    """Yield (completion time, packet bytes) for a (possibly endless) iterable of revolutions."""
    carry = [np.zeros(0)] * 4
    for rev in revolutions:
        _check_clockwise(rev)
        fields = [np.concatenate((c, np.asarray(f, dtype=np.float64))) for c, f in
                  zip(carry, (rev.times, rev.bearings, rev.ranges, rev.intensities))]
        usable = (len(fields[0]) // POINTS_PER_PACKET) * POINTS_PER_PACKET
        carry = [f[usable:] for f in fields]
        if usable == 0:
            continue
        data, done = beams_to_packet_fields(*[f[:usable] for f in fields], sensor_clock_offset=sensor_clock_offset)
        for j, t_done in enumerate(done.tolist()):
            yield t_done, data[j * PACKET_LEN:(j + 1) * PACKET_LEN]


def encode_stream(revolutions, sensor_clock_offset=12345.678):
    """All packets of the revolutions as one bytes object (for offline tests and benchmarks)."""
    return b"".join(p for _, p in packets_from_revolutions(revolutions, sensor_clock_offset))


def stream_to_pty(revolutions, port, time_offset=0.0, stop_event=None, sensor_clock_offset=12345.678):
    """Write the packets of the revolutions into `port` (an Ld19PtyPort or a file descriptor) in real time.

    Each packet is written when its last byte would have arrived over the 230400 baud line: at its completion
    time + time_offset on the host clock (time.time()). Returns the number of packets written."""
    write = port.write if hasattr(port, "write") else (lambda data: _write_fd(port, data))
    stop_event = stop_event or threading.Event()
    count = 0
    for t_done, packet in packets_from_revolutions(revolutions, sensor_clock_offset):
        delay = t_done + time_offset - time.time()
        if delay > 0 and stop_event.wait(delay):
            break
        if stop_event.is_set():
            break
        write(packet)
        count += 1
    return count


def _write_fd(fd, data):
    try:
        return os.write(fd, data) == len(data)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
            return False  # nobody listening or the buffer is full: the bytes are lost, as on a real line
        raise


class Ld19PtyPort:
    """A pseudo-terminal standing in for the sensor's USB serial port, reachable at a fixed path (a symlink).

    plug() creates a fresh pty and points the link at its slave side; unplug() closes it, so a reader gets EIO
    and the link disappears, as when the USB adapter is pulled. Writes while unplugged are dropped."""

    def __init__(self, link_path):
        self.link_path = str(link_path)
        self._lock = threading.Lock()
        self._master = None
        self._slave = None
        self.slave_name = None

    @property
    def plugged(self):
        return self._master is not None

    def plug(self):
        with self._lock:
            if self._master is not None:
                return
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo, no CR/LF translation: binary bytes pass untouched
            os.set_blocking(master, False)
            self.slave_name = os.ttyname(slave)
            tmp = self.link_path + ".tmp"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(self.slave_name, tmp)
            os.replace(tmp, self.link_path)
            self._master, self._slave = master, slave

    def unplug(self):
        with self._lock:
            if self._master is None:
                return
            if os.path.lexists(self.link_path):
                os.unlink(self.link_path)
            os.close(self._master)
            os.close(self._slave)
            self._master = self._slave = None

    close = unplug

    def write(self, data):
        with self._lock:
            if self._master is None:
                return False
            return _write_fd(self._master, data)


class Ld19Emitter(threading.Thread):
    """Background thread running stream_to_pty; stop() ends it."""

    def __init__(self, revolutions, port, time_offset=0.0, sensor_clock_offset=12345.678):
        super().__init__(daemon=True, name="ld19-emitter")
        self._args = (revolutions, port, time_offset)
        self._clock = sensor_clock_offset
        self._stop_event = threading.Event()
        self.packets = 0

    def run(self):
        revolutions, port, time_offset = self._args
        self.packets = stream_to_pty(revolutions, port, time_offset, self._stop_event, self._clock)

    def stop(self, timeout=5.0):
        self._stop_event.set()
        self.join(timeout)


def room_ranges(bearings, half_size=(3.0, 2.0), position=(0.7, -0.4)):
    """Ranges (m) from a point inside an axis-aligned rectangular room to its walls along REP-103 bearings."""
    c, s = np.cos(bearings), np.sin(bearings)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (half_size[0] - position[0]) / c, (-half_size[0] - position[0]) / c)
        ty = np.where(s > 0, (half_size[1] - position[1]) / s, (-half_size[1] - position[1]) / s)
    tx = np.where(np.abs(c) < 1e-12, np.inf, tx)
    ty = np.where(np.abs(s) < 1e-12, np.inf, ty)
    return np.minimum(tx, ty)


def synthetic_revolutions(t_start, duration=None, rate_hz=10.0, points_per_second=4500.0, start_angle=123.4,
                          no_return_fraction=0.04, zero_fraction=0.01, seed=0):
    """Revolutions of an LD19 turning clockwise at rate_hz in a rectangular room, from host time t_start.

    Endless when duration is None. Ranges are rounded to the mm (what the sensor can say), with a fraction of
    no returns (NaN) and zero readings (0.0), so a decoded stream can be compared exactly with this truth."""
    rng = np.random.RandomState(seed)
    dt = 1.0 / points_per_second
    deg_per_beam = 360.0 * rate_hz * dt
    k = 0
    theta = start_angle
    while duration is None or k * dt < duration:
        # Beams from here up to the next wrap of the sensor angle.
        n = int(np.floor((360.0 - theta) / deg_per_beam - 1e-9)) + 1
        idx = np.arange(n)
        times = t_start + (k + idx) * dt
        thetas = theta + idx * deg_per_beam
        bearings = np.radians(-thetas)
        ranges = np.rint(room_ranges(bearings) * 1000.0) / 1000.0
        draw = rng.random_sample(n)
        ranges[draw < no_return_fraction] = np.nan
        ranges[(draw >= no_return_fraction) & (draw < no_return_fraction + zero_fraction)] = 0.0
        intensities = rng.randint(20, 256, n).astype(np.float64)
        yield revolution_beams(times, bearings, ranges, intensities)
        k += n
        theta = theta + n * deg_per_beam - 360.0


def clockwise_revolutions(rig, duration, t0=None):
    """Revolutions of a lidar_sweep.sim.RigSimulator as a real LD19 measures them, for the byte stream: the
    simulator's ``sensor`` layout (clockwise, beam i of n at t_start + (i + 1/2)·scan_time/n and sensor angle
    (i + 1/2)·360/n, bearing −(i + 1/2)·2π/n), each with its truth (shaft angles, noise-free ranges). ``t0``
    defaults to half a second from now."""
    return rig.revolutions(duration, t0=time.time() + 0.5 if t0 is None else float(t0), layout="sensor")


def main(argv=None):
    """python3 -m lidar_sweep.ld19_stream: a simulated LD19 on a pty, for running ld19_driver without hardware."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(
        prog="python3 -m lidar_sweep.ld19_stream",
        description="Stream the LD19 byte stream of a simulated rig (or of a plain room) into a pty, in real "
                    "time, for: rosrun lidar_sweep ld19_driver _port:=LINK")
    parser.add_argument("--link", default="/tmp/ttyLD19", help="path of the pty's link (default %(default)s)")
    parser.add_argument("--scene", default=None,
                        help="rig simulator scene (room, corridor, ... or a YAML file); default: a plain room, "
                             "sensor standing still")
    parser.add_argument("--mount", default="perpendicular", help="mount preset with --scene (default %(default)s)")
    parser.add_argument("--duration", type=float, default=600.0, help="seconds to stream (default %(default)s)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (default %(default)s)")
    args = parser.parse_args(argv)
    t0 = time.time() + 0.5
    if args.scene is None:
        revolutions = synthetic_revolutions(t0, duration=args.duration, seed=args.seed)
    else:
        from lidar_sweep import geometry, scene, sim
        try:
            rig = sim.RigSimulator(scene.load_scene(args.scene), geometry.Mount.preset(args.mount), seed=args.seed)
        except ValueError as error:
            parser.exit(2, "%s: error: %s\n" % (parser.prog, error))
        revolutions = clockwise_revolutions(rig, args.duration, t0=t0)
    port = Ld19PtyPort(args.link)
    try:
        port.plug()
    except OSError as error:
        parser.exit(2, "%s: error: cannot create the pty link %s: %s\n" % (parser.prog, args.link, error.strerror))
    print("LD19 stream on %s -> %s; run: rosrun lidar_sweep ld19_driver _port:=%s"
          % (args.link, port.slave_name, args.link), file=sys.stderr)
    try:
        stream_to_pty(revolutions, port)
    except KeyboardInterrupt:
        pass
    finally:
        port.unplug()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
