"""LDROBOT LD19 / LD06 protocol core, ROS-free: packet parser, sensor clock, revolutions, LaserScan geometry.

The pipeline, each stage a small class that can be tested on its own:

    bytes --Ld19Parser--> PacketBatch --Ld19Driver (SensorClock, RevolutionAssembler)--> SensorRevolution
          --revolution_to_scan--> ScanData (the fields of a sensor_msgs/LaserScan, as plain numbers and arrays)

Packet (47 bytes, little-endian): 0x54 0x2C, u16 speed (deg/s), u16 start angle (0.01 deg), 12 x (u16 distance mm,
u8 intensity), u16 end angle (0.01 deg), u16 timestamp (ms, wraps at 30000), u8 CRC8 (poly 0x4D) of bytes 0..45.
Sensor angles increase clockwise (seen from above); ROS angles (REP-103) increase counter-clockwise, so a ROS
bearing is a = 360 deg - sensor angle.

Timing model (documented in docs/ld19_driver.md): the sensor starts sending a packet when its last point is
measured. The host knows only when bytes arrived, late by an unknown and jittery delay that is never negative;
the sensor's millisecond timestamps are a clean clock. The offset between the two clocks is the lower envelope of
(host arrival - transmit time - sensor time) over a sliding window, which rejects scheduling jitter.
"""
import math
from typing import NamedTuple

import numpy as np

from lidar_sweep.filters import in_bearing_windows

BAUD = 230400
BYTE_TIME = 10.0 / BAUD  # 8N1: ten bit times a byte
PACKET_LEN = 47
POINTS_PER_PACKET = 12
HEADER = 0x54
VER_LEN = 0x2C
TIMESTAMP_WRAP_MS = 30000
PACKET_TX_TIME = PACKET_LEN * BYTE_TIME


def _crc_table():
    table = np.zeros(256, dtype=np.uint8)
    for i in range(256):
        crc = i
        for _ in range(8):
            crc = ((crc << 1) ^ 0x4D) if crc & 0x80 else (crc << 1)
            crc &= 0xFF
        table[i] = crc
    return table


CRC_TABLE = _crc_table()
_CRC_TABLE_LIST = CRC_TABLE.tolist()


def _crc_position_table():
    """(47, 256) table: row j < 46 is the CRC of a packet body holding byte v at position j and zeros elsewhere;
    row 46 is v itself. With initial value 0 the CRC is linear (XOR), so the XOR of a packet's 47 entries is 0
    exactly when its CRC byte is right: one gather and one reduction check any number of packets."""
    table = np.zeros((PACKET_LEN, 256), dtype=np.uint8)
    crc = CRC_TABLE.copy()                       # byte v followed by no zero bytes: position 45
    for j in range(PACKET_LEN - 2, -1, -1):
        table[j] = crc
        crc = CRC_TABLE[crc]                     # one more zero byte after it: one position earlier
    table[PACKET_LEN - 1] = np.arange(256)
    return table


CRC_POSITION_TABLE = _crc_position_table()
_PACKET_OFFSETS = np.arange(PACKET_LEN)

PACKET_DTYPE = np.dtype([
    ("header", "u1"), ("ver_len", "u1"), ("speed", "<u2"), ("start_angle", "<u2"),
    ("points", [("distance", "<u2"), ("intensity", "u1")], (POINTS_PER_PACKET,)),
    ("end_angle", "<u2"), ("timestamp", "<u2"), ("crc", "u1"),
])
assert PACKET_DTYPE.itemsize == PACKET_LEN


def crc8(data):
    """CRC8 of the LD19 protocol (poly 0x4D, init 0, not reflected, no final xor) of a bytes-like object."""
    crc = 0
    for byte in bytes(data):
        crc = _CRC_TABLE_LIST[crc ^ byte]
    return crc


def crc8_rows(rows):
    """CRC8 of each row of a (K, L) uint8 array, vectorised over rows (one table lookup per column)."""
    crc = np.zeros(rows.shape[0], dtype=np.uint8)
    for col in range(rows.shape[1]):
        crc = CRC_TABLE[crc ^ rows[:, col]]
    return crc


def encode_packets(speed, start_angle, distance, intensity, end_angle, timestamp):
    """Encode K packets as bytes. Angles in 0.01 deg, distance in mm (K, 12), intensity (K, 12), timestamp in ms.

    Scalars broadcast. Values are wrapped or clipped to their field's range as the sensor would send them."""
    distance = np.asarray(distance)
    k = distance.shape[0]
    packets = np.zeros(k, dtype=PACKET_DTYPE)
    packets["header"] = HEADER
    packets["ver_len"] = VER_LEN
    packets["speed"] = np.clip(np.rint(speed), 0, 65535)
    packets["start_angle"] = np.mod(np.rint(start_angle).astype(np.int64), 36000)
    packets["end_angle"] = np.mod(np.rint(end_angle).astype(np.int64), 36000)
    packets["timestamp"] = np.mod(np.rint(timestamp).astype(np.int64), TIMESTAMP_WRAP_MS)
    packets["points"]["distance"] = np.clip(np.rint(distance), 0, 65535)
    packets["points"]["intensity"] = np.clip(np.rint(intensity), 0, 255)
    rows = packets.view(np.uint8).reshape(k, PACKET_LEN)
    rows[:, PACKET_LEN - 1] = crc8_rows(rows[:, :PACKET_LEN - 1])
    return rows.tobytes()


class PacketBatch(NamedTuple):
    """Packets decoded from one chunk of bytes, as arrays (K rows).

    start_angle, end_angle: sensor degrees (clockwise); speed: deg/s; distance: mm (K, 12); intensity (K, 12);
    timestamp: sensor ms (wrapping); arrival: host time (s) by which the packet's last byte had arrived."""

    arrival: np.ndarray
    distance: np.ndarray
    end_angle: np.ndarray
    intensity: np.ndarray
    speed: np.ndarray
    start_angle: np.ndarray
    timestamp: np.ndarray

    @classmethod
    def of_packets(cls, packets, arrival):
        """The batch of a structured array of packets (PACKET_DTYPE rows) and their arrival times."""
        return cls(arrival=np.asarray(arrival, dtype=np.float64),
                   distance=packets["points"]["distance"].astype(np.float64),
                   end_angle=packets["end_angle"] / 100.0,
                   intensity=packets["points"]["intensity"].astype(np.float64),
                   speed=packets["speed"].astype(np.float64),
                   start_angle=packets["start_angle"] / 100.0,
                   timestamp=packets["timestamp"].astype(np.int64))

    @property
    def size(self):
        """The number of packets (len() of a NamedTuple is its number of fields)."""
        return self.speed.shape[0]

    @classmethod
    def concatenate(cls, batches):
        """One batch of the packets of several, in order."""
        if len(batches) == 1:
            return batches[0]
        return cls(*(np.concatenate(arrays) for arrays in zip(*batches)))

    def point_angles(self):
        """(K, 12) sensor angles of the points, spread evenly from start to end angle, wrapping at 360."""
        span = np.mod(self.end_angle - self.start_angle, 360.0)
        steps = np.arange(POINTS_PER_PACKET) / (POINTS_PER_PACKET - 1.0)
        return np.mod(self.start_angle[:, None] + span[:, None] * steps, 360.0)


class Ld19Parser:
    """Incremental packet parser: feed it chunks of any size; it resynchronises on the CRC after garbage.

    Counters: bytes_in, packets, crc_errors (a header whose 47 bytes fail the CRC or the angle range check),
    skipped_bytes (bytes that belong to no valid packet)."""

    MAX_ANGLE = 36000

    def __init__(self):
        self._buf = b""
        self.bytes_in = 0
        self.packets = 0
        self.crc_errors = 0
        self.skipped_bytes = 0

    def reset(self):
        """Forget buffered bytes (after a reconnect); counters are kept."""
        self._buf = b""

    def feed(self, data, t_recv=0.0):
        """Parse a chunk received (completely) by host time t_recv; returns a PacketBatch (possibly empty)."""
        self.bytes_in += len(data)
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        n = len(buf)
        if n < 2:
            self._buf = buf
            return self._batch(np.zeros(0, PACKET_DTYPE), np.zeros(0, dtype=np.int64), t_recv, n)
        raw = np.frombuffer(buf, dtype=np.uint8)
        starts = ((raw[:-1] == HEADER) & (raw[1:] == VER_LEN)).nonzero()[0]
        complete = starts[starts <= n - PACKET_LEN]
        rows = raw[complete[:, None] + _PACKET_OFFSETS]
        packets = rows.view(PACKET_DTYPE).reshape(-1)
        ok = ((np.bitwise_xor.reduce(CRC_POSITION_TABLE[_PACKET_OFFSETS, rows], axis=1) == 0)
              & (packets["start_angle"] < self.MAX_ANGLE) & (packets["end_angle"] < self.MAX_ANGLE))
        chosen = self._non_overlapping(complete, ok)
        accepted = complete[chosen]
        # Where parsing resumes next time: the first header candidate that is neither inside an accepted packet
        # nor complete, or a trailing 0x54 that may be the start of a header.
        consumed_to = int(accepted[-1]) + PACKET_LEN if accepted.size else 0
        pending = starts[(starts >= consumed_to) & (starts > n - PACKET_LEN)]
        if pending.size:
            keep_from = int(pending[0])
        elif raw[-1] == HEADER and n - 1 >= consumed_to:
            keep_from = n - 1
        else:
            keep_from = n
        # Failed candidates outside accepted packets are CRC errors; a header inside an accepted packet is data.
        failed = complete[~chosen]
        if failed.size:
            inside = np.zeros(failed.shape, dtype=bool)
            if accepted.size:
                pos = np.searchsorted(accepted, failed, side="right") - 1
                inside = (pos >= 0) & (failed < accepted[np.maximum(pos, 0)] + PACKET_LEN)
            self.crc_errors += int(np.count_nonzero(~inside))
        self.skipped_bytes += keep_from - PACKET_LEN * accepted.size
        self._buf = buf[keep_from:]
        self.packets += accepted.size
        return self._batch(packets[chosen], accepted, t_recv, n)

    @staticmethod
    def _batch(packets, offsets, t_recv, n):
        # The bytes after a packet took at least their line time to arrive, so this bounds its arrival from above.
        arrival = t_recv - (n - (np.asarray(offsets) + PACKET_LEN)) * BYTE_TIME
        return PacketBatch.of_packets(packets, arrival)

    @staticmethod
    def _non_overlapping(starts, ok):
        """Mask of the CRC-valid packets to accept: greedy earliest first, none overlapping (usually all)."""
        valid = starts[ok]
        if valid.size < 2 or np.all(valid[1:] - valid[:-1] >= PACKET_LEN):
            return ok
        chosen = np.zeros(ok.shape, dtype=bool)
        next_free = -1
        for index in np.flatnonzero(ok).tolist():  # only when a false header in data passed the CRC: rare
            if starts[index] >= next_free:
                chosen[index] = True
                next_free = starts[index] + PACKET_LEN
        return chosen


class SensorClock:
    """Maps the sensor's millisecond timestamps to host time, rejecting host scheduling jitter.

    unwrap() turns the wrapping timestamps into continuous sensor seconds. For each revolution the driver fits
    a line to its packets' sensor times against angle, which averages out the millisecond quantisation, and
    hands settle() the smallest gap between the host's upper bounds for those packets' transmit times and the
    line. The host-minus-sensor offset is the lower envelope (minimum) of these gaps over a sliding window: a
    prompt read anywhere in the window pins it, however late the other reads were. When the timestamps do not
    advance (some firmware sends none) the clock reports itself unusable and the driver uses host times alone."""

    WINDOW = 3.0        # s of history in the envelope: long enough to catch a prompt read, short for drift
    SETTLE = 0.3        # s of history before the envelope is trusted: the first revolutions are not published
    MAX_LATE = 0.5      # s: a gap this far above the envelope means the clocks lost each other: restart
    MAX_EARLY = 0.05    # s: a gap this far below it means the sensor clock jumped: restart

    def __init__(self):
        self.resets = 0
        self.reset()

    def reset(self):
        self._last_ms = None
        self._sensor_s = 0.0
        self._hosts = []
        self._gaps = []
        self._stuck = 0

    @property
    def usable(self):
        return self._last_ms is not None and self._stuck < 8

    def unwrap(self, timestamp_ms):
        """Continuous sensor time (s) of each timestamp, continuing from the previous call."""
        ts = np.asarray(timestamp_ms, dtype=np.int64)
        if ts.size == 0:
            return np.zeros(0)
        steps = np.empty(ts.size, dtype=np.int64)
        steps[0] = 0 if self._last_ms is None else ts[0] - self._last_ms
        steps[1:] = ts[1:] - ts[:-1]
        steps %= TIMESTAMP_WRAP_MS
        moved = steps.nonzero()[0]
        self._stuck = ts.size - 1 - int(moved[-1]) if moved.size else self._stuck + ts.size
        sensor_s = self._sensor_s + steps.cumsum() * 0.001
        self._last_ms = int(ts[-1])
        self._sensor_s = float(sensor_s[-1])
        return sensor_s

    @property
    def settled(self):
        return bool(self._hosts) and self._hosts[-1] - self._hosts[0] >= self.SETTLE

    def settle(self, gap, host_time):
        """Add one revolution's gap (host bound minus sensor line, s) seen at host_time; returns the offset."""
        if self._gaps:
            envelope = min(self._gaps)
            if gap > envelope + self.MAX_LATE or gap < envelope - self.MAX_EARLY:
                self.resets += 1
                self._hosts, self._gaps = [], []
        self._hosts.append(host_time)
        self._gaps.append(gap)
        while self._hosts[0] < host_time - self.WINDOW:
            self._hosts.pop(0)
            self._gaps.pop(0)
        return min(self._gaps)


class SensorRevolution(NamedTuple):
    """One revolution's points in sensor terms plus its time model.

    theta: (n,) sensor angles (deg, clockwise, within [0, 360), increasing); distance (mm), intensity: (n,);
    time_at(theta) = t0 + seconds_per_degree * theta gives the host time at which the sensor pointed at theta;
    step: the sensor's angular step between points (deg); packets: number of packets it came from;
    before, after: angles of the neighbouring revolutions' nearest points on the same scale (< 0 and >= 360),
    which bound any points lost at its edges."""

    theta: np.ndarray
    distance: np.ndarray
    intensity: np.ndarray
    t0: float
    seconds_per_degree: float
    step: float
    packets: int
    before: float = -math.inf
    after: float = math.inf

    def time_at(self, theta):
        return self.t0 + self.seconds_per_degree * np.asarray(theta)

    @property
    def rate_hz(self):
        return 1.0 / (360.0 * self.seconds_per_degree)


class RevolutionAssembler:
    """Collects decoded packets and cuts them into revolutions where the sensor angle wraps past 360.

    A revolution is only emitted whole: its beginning must have been seen (the first one after a start or
    reset is dropped), and no hole in it (packets lost to CRC errors or resynchronisation) may exceed max_hole
    degrees. Smaller holes stay holes: the scan reads NaN there."""

    def __init__(self, max_hole=30.0, clock=None):
        self.max_hole = max_hole
        self.clock = SensorClock() if clock is None else clock
        self.dropped = 0
        self._use_sensor = True
        self.reset()

    def reset(self):
        self._queue, self._queued, self._queue_last = [], 0, None
        self._prev_start = None  # unwrapped start angle of the last packet
        self._rev = None         # index of the revolution being collected
        self._last_theta = None  # unwrapped angle of the last point before the current revolution
        self._max_theta = -math.inf
        # Pending points and packets, as lists of per-batch arrays: joined only when a revolution ends.
        self._points = {name: [] for name in self.POINT_FIELDS}
        self._packets = {name: [] for name in self.PACKET_FIELDS}

    POINT_FIELDS = ("theta", "dist", "inten")
    PACKET_FIELDS = ("first", "last", "sensor", "host", "step", "speed")
    _FRACTIONS = np.arange(POINTS_PER_PACKET) / (POINTS_PER_PACKET - 1.0)

    QUEUE_LIMIT = 64  # packets held back before they are unwrapped anyway (a turn is ~38 at 10 Hz)

    def push(self, batch, sensor_s, tx_host, use_sensor=True):
        """Add a PacketBatch; returns the revolutions it completed.

        sensor_s: each packet's continuous sensor time (s, from self.clock.unwrap); tx_host: the host's upper
        bound for its transmit start; use_sensor False times packets by tx_host alone."""
        self._use_sensor = use_sensor
        if batch.size == 0:
            return []
        # Most reads end no revolution: queue them with three cheap checks and do the work once a turn.
        start, end = batch.start_angle, batch.end_angle
        wraps = (bool((end < start).any()) or bool((start[1:] < start[:-1]).any())
                 or (self._queue_last is not None and start[0] < self._queue_last))
        self._queue_last = float(start[-1])
        self._queue.append((batch, sensor_s, tx_host))
        self._queued += batch.size
        if not wraps and self._queued < self.QUEUE_LIMIT:
            return []
        queue, self._queue, self._queued = self._queue, [], 0
        return self._add(PacketBatch.concatenate([q[0] for q in queue]),
                         np.concatenate([q[1] for q in queue]), np.concatenate([q[2] for q in queue]))

    def _add(self, batch, sensor_s, tx_host):
        k = batch.size
        raw_start = batch.start_angle
        span = np.mod(batch.end_angle - raw_start, 360.0)
        # Unwrap start angles: a step is taken as forward unless it goes back by more than half a turn.
        steps = np.empty(k)
        steps[0] = 0.0 if self._prev_start is None else raw_start[0] - self._prev_start
        steps[1:] = raw_start[1:] - raw_start[:-1]
        steps = np.mod(steps + 180.0, 360.0) - 180.0
        start = (raw_start[0] if self._prev_start is None else self._prev_start) + steps.cumsum()
        last = start + span
        self._prev_start = float(start[-1])
        self._max_theta = float(last[-1])
        if self._rev is None:
            self._rev = math.floor(start[0] / 360.0)
        points, packets = self._points, self._packets
        points["theta"].append((start[:, None] + span[:, None] * self._FRACTIONS).reshape(-1))
        points["dist"].append(batch.distance.reshape(-1))
        points["inten"].append(batch.intensity.reshape(-1))
        for name, values in zip(self.PACKET_FIELDS, (start, last, sensor_s, tx_host,
                                                     span / (POINTS_PER_PACKET - 1.0), batch.speed)):
            packets[name].append(values)
        if self._max_theta < 360.0 * (self._rev + 1):
            return []
        for table in (points, packets):
            for name, parts in table.items():
                table[name] = [np.concatenate(parts)] if len(parts) > 1 else parts
        self._theta, self._dist, self._inten = (points[name][0] for name in self.POINT_FIELDS)
        (self._pkt_first, self._pkt_last, self._pkt_sensor, self._pkt_host, self._pkt_step,
         self._pkt_speed) = (packets[name][0] for name in self.PACKET_FIELDS)
        done = []
        while self._theta.size and self._theta[-1] >= 360.0 * (self._rev + 1):
            rev = self._cut()
            if rev is not None:
                done.append(rev)
        for name, values in zip(self.POINT_FIELDS, (self._theta, self._dist, self._inten)):
            points[name] = [values]
        for name, values in zip(self.PACKET_FIELDS, (self._pkt_first, self._pkt_last, self._pkt_sensor,
                                                     self._pkt_host, self._pkt_step, self._pkt_speed)):
            packets[name] = [values]
        return done

    def _cut(self):
        lo, hi = 360.0 * self._rev, 360.0 * (self._rev + 1)
        in_rev = (self._theta >= lo) & (self._theta < hi)
        after = self._theta >= hi
        theta = self._theta[in_rev]
        pkts = (self._pkt_last >= lo) & (self._pkt_first < hi)
        result = None
        if theta.size and np.count_nonzero(pkts) >= 3:
            # Timed even when it will be dropped: its packets teach the clock's envelope all the same.
            result = self._make(theta - lo, self._dist[in_rev], self._inten[in_rev], pkts, lo)
            edges = np.concatenate(([-math.inf if self._last_theta is None else self._last_theta], theta,
                                    [self._theta[after][0]]))
            if np.max(edges[1:] - edges[:-1]) > self.max_hole:
                result = None  # begun before we saw it, or with a hole too long to leave as NaN
            elif result is not None:
                result = result._replace(before=float(edges[0]) - lo, after=float(edges[-1]) - lo)
        if result is None:
            self.dropped += 1
        before_next = self._theta[~after]
        self._last_theta = float(before_next.max()) if before_next.size else None
        self._theta, self._dist, self._inten = self._theta[after], self._dist[after], self._inten[after]
        keep = self._pkt_last >= hi
        for name in ("_pkt_first", "_pkt_last", "_pkt_sensor", "_pkt_host", "_pkt_step", "_pkt_speed"):
            setattr(self, name, getattr(self, name)[keep])
        self._rev += 1
        if self._theta.size and self._theta[0] >= 360.0 * (self._rev + 1):
            # A jump of more than a turn (a long gap): restart from where the data is.
            self._rev = math.floor(self._theta[0] / 360.0)
            self._last_theta = None
        return result

    def _make(self, theta, dist, inten, pkts, lo):
        # The angle of a packet's last point, when (the model says) it started to be sent.
        angle = self._pkt_last[pkts] - lo
        host = self._pkt_host[pkts]
        times = self._pkt_sensor[pkts] if self._use_sensor else host
        count = angle.size
        speed = float(self._pkt_speed[pkts].sum()) / count
        # Least squares over the revolution's packets averages out the timestamps' millisecond quantisation.
        angle_mean, time_mean = float(angle.sum()) / count, float(times.sum()) / count
        a = angle - angle_mean
        slope = float(np.dot(a, times - time_mean) / max(np.dot(a, a), 1e-12))
        if speed > 0 and not (0.8 < slope * speed < 1.25):
            slope = 1.0 / speed  # timing too disturbed to fit: trust the sensor's own speed
        if not (1.0 / 40.0 < 360.0 * slope < 1.0):
            return None          # not a plausible rotation rate (1-40 Hz): not a revolution of a real sensor
        if self._use_sensor:
            # Timestamps are whole milliseconds, truncated: the true line runs half a millisecond above theirs.
            line0 = time_mean - slope * angle_mean + 0.0005
            offset = self.clock.settle(float((host - (line0 + slope * angle)).min()), float(host.max()))
            if not self.clock.settled:
                return None  # too few reads seen yet to know how late they were
            t0 = line0 + offset
        else:
            # Host times only: each is an upper bound, so the line under all of them is the best estimate.
            t0 = float((times - slope * angle).min())
        # The mean of 0.01-degree-quantised packet spans is a finer step than any one of them.
        step = float(self._pkt_step[pkts].sum()) / count
        return SensorRevolution(theta, dist, inten, t0, slope, step, int(np.count_nonzero(pkts)))


class ScanData(NamedTuple):
    """The fields of a sensor_msgs/LaserScan for one revolution (angles in radians, stamp in host seconds)."""

    angle_increment: float
    angle_max: float
    angle_min: float
    intensities: np.ndarray
    range_max: float
    range_min: float
    ranges: np.ndarray
    scan_time: float
    stamp: float
    time_increment: float

    def beam_angles(self):
        return self.angle_min + np.arange(len(self.ranges)) * self.angle_increment

    def beam_times(self):
        return self.stamp + np.arange(len(self.ranges)) * self.time_increment


def _best_per_slot(slot, ranges, intensities, n):
    """Reduce points to n slots: per slot the nearest valid range, else a zero reading, else NaN (no return)."""
    out_r = np.full(n, np.nan, dtype=np.float32)
    out_i = np.zeros(n, dtype=np.float32)
    if slot.size == 0:
        return out_r, out_i
    if slot.size == 1 or (slot[1:] > slot[:-1]).all():
        out_r[slot] = ranges    # one point a slot (the native layout, usually): nothing to choose
        out_i[slot] = intensities
        return out_r, out_i
    missing = np.isnan(ranges)
    # NaN compared with 0 warns under NumPy 1.17 (the robots' version): compare the real ranges only.
    key = np.where(missing, 3e9, np.where(np.where(missing, 1.0, ranges) <= 0, 2e9, ranges))
    order = np.lexsort((key, slot))
    first = np.concatenate(([True], np.diff(slot[order]) != 0))
    chosen = order[first]
    out_r[slot[chosen]] = ranges[chosen]
    out_i[slot[chosen]] = intensities[chosen]
    return out_r, out_i


def _check_direction(direction):
    if direction == "cw":
        return "sensor"
    if direction not in ("ccw", "sensor"):
        raise ValueError("direction must be 'ccw' (REP-103) or 'sensor' (the sensor's clockwise order), "
                         "not %r" % (direction,))
    return direction


def revolution_to_scan(rev, bins=0, direction="ccw", crop_windows=(), range_min=0.02, range_max=12.0):
    """Turn a SensorRevolution into ScanData.

    bins: 0 keeps the sensor's native beam spacing (a beam per point, holes as NaN); N > 0 resamples into exactly
    N fixed bins of 360/N deg whose edges fall on the wrap, keeping the nearest return per bin.
    direction: "ccw" orders beams counter-clockwise (REP-103, angle_increment > 0); "sensor" keeps the sensor's
    order (clockwise, angle_increment < 0). Either way angle_i = angle_min + i*angle_increment are REP-103 bearings
    and t_i = stamp + i*time_increment is beam i's time: stamp is beam 0's time, so with "ccw" beam 0 is the
    revolution's last-measured beam and time_increment is negative.
    crop_windows: [[from, to], ...] REP-103 bearings in degrees whose beams read NaN."""
    direction = _check_direction(direction)
    ranges = rev.distance / 1000.0
    ranges[(rev.distance == 0) & (rev.intensity == 0)] = np.nan  # the sensor's "no return", as its maker reads it
    if bins > 0:
        step = 360.0 / bins
        slot = np.minimum((rev.theta / step).astype(np.int64), bins - 1)
        n = bins
        theta0 = 0.5 * step
    else:
        # A beam per measured point plus one per point missing in holes. (Dividing the whole span by the step
        # instead would be half a beam out: the step read from 0.01-degree packet angles is that coarse.)
        step = rev.step if rev.step > 0 else 360.0 / max(rev.theta.size, 1)
        theta0 = float(rev.theta[0])
        gaps = np.diff(rev.theta)
        holes = gaps > 1.5 * step
        n = rev.theta.size + int(np.sum(np.rint(gaps[holes] / step) - 1))
        if n > 1:
            step = float(rev.theta[-1] - theta0) / (n - 1)  # the mean spacing keeps the grid on the points
        # Points lost at the edges: grid places inside this turn, and clear of the neighbours' points.
        lead = max(0, min(math.floor(theta0 / step + 1e-6), math.floor((theta0 - rev.before) / step - 0.5)))
        last = float(rev.theta[-1])
        trail = max(0, min(math.floor((360.0 - last) / step - 1e-6), math.floor((rev.after - last) / step - 0.5)))
        theta0 -= lead * step
        n += lead + trail
        slot = np.clip(np.rint((rev.theta - theta0) / step).astype(np.int64), 0, n - 1)
    out_r, out_i = _best_per_slot(slot, ranges, rev.intensity, n)
    # Sensor-order beam k looks at sensor angle theta0 + k*step, i.e. REP-103 bearing 360 - that.
    if direction == "ccw":
        out_r, out_i = out_r[::-1].copy(), out_i[::-1].copy()
        theta_first = theta0 + (n - 1) * step
        angle_increment = step
    else:
        theta_first = theta0
        angle_increment = -step
    angle_min = 360.0 - theta_first
    if crop_windows:
        crop = in_bearing_windows(angle_min + np.arange(n) * angle_increment, crop_windows)
        out_r[crop] = np.nan
        out_i[crop] = 0.0
    seconds_per_degree = rev.seconds_per_degree
    return ScanData(
        stamp=float(rev.time_at(theta_first)),
        angle_min=math.radians(angle_min),
        angle_max=math.radians(angle_min + (n - 1) * angle_increment),
        angle_increment=math.radians(angle_increment),
        time_increment=-angle_increment * seconds_per_degree,
        scan_time=360.0 * seconds_per_degree,
        range_min=range_min, range_max=range_max,
        ranges=out_r, intensities=out_i)


# Packets that form no revolution for this long (s): the driver says why and drops what it collected.
STALL_AFTER = 1.0
# Rotation speeds (deg/s) of a sensor that spins (1-40 Hz, as RevolutionAssembler accepts).
MIN_SPEED, MAX_SPEED = 360.0, 14400.0


class Ld19Driver:
    """Bytes in, ScanData out: parser, sensor clock, revolution assembler and scan conversion together.

    feed(data, t_recv) takes each chunk read from the port with the host time of the read's return.
    stall_reason(now) says why valid packets have formed no revolution for STALL_AFTER s (None otherwise)."""

    def __init__(self, bins=0, direction="ccw", crop_windows=(), range_min=0.02, range_max=12.0, max_hole=30.0,
                 max_gap=0.1):
        direction = _check_direction(direction)
        if bins < 0:
            raise ValueError("bins must be 0 (native) or positive, not %r" % (bins,))
        self.scan_options = {"bins": int(bins), "direction": direction,
                             "crop_windows": [tuple(w) for w in crop_windows],
                             "range_min": range_min, "range_max": range_max}
        self.max_gap = max_gap
        self.parser = Ld19Parser()
        self.clock = SensorClock()
        self.assembler = RevolutionAssembler(max_hole=max_hole, clock=self.clock)
        self.revolutions = 0
        self.last_packet_time = None
        self.last_revolution = None
        self.last_revolution_time = None   # host time of the newest revolution emitted
        self.stalls = 0                    # times packets formed no revolution for STALL_AFTER s
        self._reset_stall()

    def _reset_stall(self):
        self.last_speed = None             # deg/s in the newest packet
        self._since = None                 # host time from which a revolution is awaited
        self._let_go = None                # host time the assembler was last emptied during a stall
        self._angles = (math.inf, -math.inf)   # range of packet start angles (deg) since then

    def reset(self):
        """Drop everything in flight (after a reconnect or a silence): nothing stale is emitted later."""
        self.parser.reset()
        self.clock.reset()
        self.assembler.reset()
        self.last_packet_time = None
        self._reset_stall()

    def stall_reason(self, now):
        """Why valid packets have formed no revolution for STALL_AFTER s, or None."""
        if self._since is None or self.last_speed is None or now - self._since < STALL_AFTER:
            return None
        speed = self.last_speed
        if speed == 0:
            return "motor stopped (speed 0 in the packets)"
        if not MIN_SPEED <= speed <= MAX_SPEED:
            return "rotation speed %.0f deg/s out of range (%.0f-%.0f)" % (speed, MIN_SPEED, MAX_SPEED)
        low, high = self._angles
        if high - low < 350.0:
            return "packet angles never wrap (they stay within %.1f-%.1f deg)" % (low, high)
        return "packets form no whole revolution (%d dropped as incomplete)" % self.assembler.dropped

    def feed(self, data, t_recv):
        batch = self.parser.feed(data, t_recv)
        if batch.size == 0:
            return []
        # A silence longer than max_gap between reads with packets breaks the revolution in progress.
        if self.last_packet_time is not None and batch.arrival[0] - self.last_packet_time > self.max_gap + 0.05:
            self.assembler.reset()
            self.clock.reset()
        self.last_packet_time = float(batch.arrival[-1])
        tx_host = batch.arrival - PACKET_TX_TIME
        sensor_s = self.clock.unwrap(batch.timestamp)
        scans = []
        for rev in self.assembler.push(batch, sensor_s, tx_host, self.clock.usable):
            self.revolutions += 1
            self.last_revolution = rev
            scans.append(revolution_to_scan(rev, **self.scan_options))
        self._watch_stall(batch, bool(scans))
        return scans

    def _watch_stall(self, batch, formed):
        now = float(batch.arrival[-1])
        self.last_speed = float(batch.speed[-1])
        if formed:
            self.last_revolution_time = now
            self._since = self._let_go = now
            self._angles = (math.inf, -math.inf)
            return
        if self._since is None:
            self._since = self._let_go = now
        low, high = self._angles
        self._angles = (min(low, float(batch.start_angle.min())), max(high, float(batch.start_angle.max())))
        if now - self._let_go >= STALL_AFTER:
            # Packets that never close a revolution would pile up in the assembler: let them go.
            if self._let_go == self._since:
                self.stalls += 1
            self._let_go = now
            self.assembler.reset()
