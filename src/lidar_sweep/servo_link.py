"""The plain-serial servo link, ROS-free: frame decoding and the device-to-host clock estimate.

The firmware (firmware/servo_sweep_serial, frames defined in firmware/libraries/ServoSweep/src/servo_frame.h)
sends, for every PWM pulse, the device time of the pulse's rising edge, the pulse width and the angle it
stands for. The pulse-width-to-angle map lives in the firmware (ServoSweep's sweep_trajectory.h) and nowhere
else: this side only carries the angle through.

Host stamps: a frame's arrival time is only an upper bound of when it was sent (USB and scheduler delays are
positive and variable), and the Uno's clock is a ceramic resonator that can be thousands of ppm off. So each
frame gives one point (device send time, host send time bound), the bound corrected for the frame's own
transmit time; the host time of a device instant is then read off a line fitted under those points: slope from
a least-squares line through per-bucket minima (each bucket holds many frames, so its minimum is nearly
undelayed: delays only ever add), leaving out minima that a stall lifted above the lower hull. That is the
device-to-host offset and drift, estimated rather than trusting arrival times.
"""
import collections
import struct

SYNC = b"\xa5\x5a"
TYPE_SAMPLE = 1
TYPE_LOG = 2
SAMPLE_LEN = 11
MAX_PAYLOAD = 200
LOG_LEVELS = ("info", "warn", "error")

Sample = collections.namedtuple("Sample", "seq t_edge_us tx_lag_us width_ticks angle end_time")
Sample.__doc__ = """One PWM pulse as the device reports it.

t_edge_us, tx_lag_us: device clock (µs, wrapping at 2**32) at the pulse's rising edge, and from then to when the
frame started to leave; width_ticks: pulse width in 0.5 µs; angle: radians; end_time: host-time upper bound for
the arrival of the frame's last byte."""
LogLine = collections.namedtuple("LogLine", "level text")


def crc16_ccitt(data, crc=0xFFFF):
    """CRC-16/CCITT-FALSE, as servo_frame.cpp computes it."""
    for byte in bytearray(data):
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def encode_sample(seq, t_edge_us, tx_lag_us, width_ticks, angle_e4rad):
    """The bytes the firmware sends for one pulse (used by tests and the bench)."""
    body = struct.pack("<BBBIHHh", TYPE_SAMPLE, SAMPLE_LEN, seq & 0xFF, t_edge_us & 0xFFFFFFFF, tx_lag_us,
                       width_ticks, angle_e4rad)
    return SYNC + body + struct.pack("<H", crc16_ccitt(body))


class FrameDecoder:
    """Bytes in (with the host time of each read), frames out; resynchronises on any corruption."""

    def __init__(self, byte_time):
        self.byte_time = float(byte_time)  # seconds per byte on the line (10 bits for 8N1)
        self.buf = bytearray()
        self.bad_frames = 0

    def feed(self, data, read_time):
        """Decode what `data` completes. read_time is when the read returned: no byte of it arrived later, and a
        frame ending n bytes before the end of the read arrived at least n byte times earlier still."""
        self.buf += data
        out = []
        pos = 0
        buf = self.buf
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                pos = max(pos, len(buf) - 1)
                break
            if len(buf) - start < 6:
                pos = start
                break
            ftype, length = buf[start + 2], buf[start + 3]
            if (ftype not in (TYPE_SAMPLE, TYPE_LOG) or length > MAX_PAYLOAD
                    or (ftype == TYPE_SAMPLE and length != SAMPLE_LEN) or (ftype == TYPE_LOG and length < 1)):
                self.bad_frames += 1
                pos = start + 1
                continue
            end = start + 6 + length
            if len(buf) < end:
                pos = start
                break
            body = bytes(buf[start + 2:end - 2])
            if crc16_ccitt(body) != struct.unpack_from("<H", buf, end - 2)[0]:
                self.bad_frames += 1
                pos = start + 1
                continue
            end_time = read_time - (len(buf) - end) * self.byte_time
            if ftype == TYPE_SAMPLE:
                seq, t_edge, lag, width, angle = struct.unpack_from("<BIHHh", body, 2)
                out.append(Sample(seq, t_edge, lag, width, angle * 1e-4, end_time))
            else:
                level = LOG_LEVELS[min(body[2], 2)]
                out.append(LogLine(level, body[3:].decode("ascii", "replace")))
            pos = end
        del self.buf[:pos]
        return out


class DeviceClock:
    """Unwraps the device's 32-bit µs clock into seconds, and notices a reboot (the clock going back)."""

    WRAP = 1 << 32
    MAX_FORWARD_US = 10 * 1000000  # a larger forward step is not a frame-to-frame step: the device restarted

    def __init__(self):
        self.last = None
        self.base = 0

    def reset(self):
        self.last = None
        self.base = 0

    def seconds(self, t_us):
        """Seconds since the device clock started; returns None (and restarts) when the device has restarted."""
        restarted = False
        if self.last is not None:
            step = (t_us - self.last) % self.WRAP
            if step > self.MAX_FORWARD_US:
                restarted = True
                self.base = 0
            elif t_us < self.last:
                self.base += self.WRAP
        self.last = t_us
        return None if restarted else (self.base + t_us) * 1e-6

    def extend(self, t_us):
        """Seconds for a device time near the last one seen (e.g. a pulse edge just before a send)."""
        delta = (t_us - self.last + (self.WRAP >> 1)) % self.WRAP - (self.WRAP >> 1)
        return (self.base + self.last + delta) * 1e-6


def _lower_hull(xs, ys):
    """Lower convex hull of points sorted by x (monotone chain)."""
    hull = []
    for p in zip(xs, ys):
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            if (x2 - x1) * (p[1] - y1) - (y2 - y1) * (p[0] - x1) <= 0:  # hull[-1] is not below the chord
                hull.pop()
            else:
                break
        hull.append(p)
    return hull


def _support_line(hull, x):
    """(slope, intercept) of the hull edge under x: the highest line below every point, there."""
    if len(hull) < 2:
        return 0.0, hull[0][1]
    for (x1, y1), (x2, y2) in zip(hull, hull[1:]):
        if x <= x2 or (x2, y2) == hull[-1]:
            slope = (y2 - y1) / (x2 - x1) if x2 > x1 else 0.0
            return slope, y1 - slope * x1
    return 0.0, hull[-1][1]  # not reached


def _line(xs, ys):
    """Least-squares line: (mean x, mean y, slope)."""
    mx = sum(xs) / len(xs)
    my = sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if sxx > 0 else 0.0
    return mx, my, slope


class ClockEstimator:
    """host_time ~= offset + (1 + drift) * device_time, fitted under the (device, host upper bound) points."""

    INLIER = 5e-4       # s: bucket minima this close above the floor line count for the fit
    DRIFT_TOL = 300e-6  # how far the drift estimate may be off, widening that band away from the newest point

    def __init__(self, window=30.0, bucket=0.5, min_span=0.5):
        self.window = float(window)   # s of history used; long enough to average, short enough to follow drift
        self.bucket = float(bucket)   # s per minimum taken; many frames each, so one is nearly undelayed
        self.min_span = float(min_span)  # s of history needed before a drift is fitted
        self.buckets = collections.deque()  # [bucket index, device time, min(host - device)]
        self.origin = None
        self.offset = 0.0   # host - device at device time `origin`
        self.drift = 0.0
        self.fitted = False  # a line has been fitted (not just the warm-up guess)

    def reset(self):
        self.buckets.clear()
        self.origin = None
        self.offset = 0.0
        self.drift = 0.0
        self.fitted = False

    @property
    def ready(self):
        return self.origin is not None

    def add(self, device_time, host_bound):
        y = host_bound - device_time
        index = int(device_time // self.bucket)
        if self.buckets and self.buckets[-1][0] == index:
            # Lowest after taking out the drift seen so far: at thousands of ppm the drift across a bucket
            # would otherwise decide which frame counts as the least delayed.
            _, x_best, y_best = self.buckets[-1]
            if y - self.drift * (device_time - x_best) < y_best:
                self.buckets[-1][1:] = [device_time, y]
        else:
            self.buckets.append([index, device_time, y])
        while self.buckets and self.buckets[0][1] < device_time - self.window:
            self.buckets.popleft()
        self._fit()

    def _fit(self):
        # Only whole buckets: the newest one may hold a single, delayed frame so far.
        done = list(self.buckets)[:-1]
        newest = self.buckets[-1]
        if len(done) >= 2 and done[-1][1] - done[0][1] >= self.min_span:
            xs = [b[1] for b in done]
            ys = [b[2] for b in done]
            keep = None
            if self.fitted:
                # A busy host can delay every frame for seconds. The drift of a resonator changes slowly, so
                # minima far from the line so far (allowing DRIFT_TOL for its error) are delays, not news.
                keep = [(x, y) for x, y in zip(xs, ys)
                        if y - (self.host_time(x) - x) <= self.INLIER + self.DRIFT_TOL * abs(x - self.origin)]
                if len(keep) < 2 or keep[-1][0] - keep[0][0] < self.min_span:
                    keep = None  # the line so far is contradicted: start afresh
            if keep is None:
                # The lower hull's support line under the middle of the window ignores minima that a stall
                # lifted; the minima near it are the inliers.
                slope, icpt = _support_line(_lower_hull(xs, ys), sum(xs) / len(xs))
                keep = [(x, y) for x, y in zip(xs, ys) if y - (icpt + slope * x) <= self.INLIER]
            if len(keep) >= 2:
                # The least-squares line through the inlying minima averages their noise.
                mx, my, slope = _line([k[0] for k in keep], [k[1] for k in keep])
                icpt = my - slope * mx
            self.drift = slope
            self.origin = newest[1]
            self.offset = icpt + slope * self.origin
            self.fitted = True
        else:
            # Too short to see the drift (which can be thousands of ppm): trust only the newest minima.
            self.drift = 0.0
            self.offset = min(done[-1][2], newest[2]) if done else newest[2]
            self.origin = newest[1]

    def host_time(self, device_time):
        return device_time + self.offset + self.drift * (device_time - self.origin)


class SampleStamper:
    """Turns decoded samples into (host stamp, angle): unwraps device time, corrects for the transmit time,
    feeds the clock estimate and reads the pulse edge's host time off it."""

    FRAME_BYTES = 6 + SAMPLE_LEN
    # The device's clock may run ahead of the host's between two frames by this much at most: frames arrive
    # after they are sent, so a device step larger than the host's by more is the clock jumping, not time.
    MAX_AHEAD = 1.0      # s

    def __init__(self, baud, latency=0.0, bits_per_byte=10, window=30.0):
        self.byte_time = bits_per_byte / float(baud)
        self.latency = float(latency)  # fixed, known part of the delay (e.g. a USB adapter's), taken off too
        self.clock = DeviceClock()
        self.estimator = ClockEstimator(window=window)
        self.last_seq = None
        self.last_send = None        # (device send s, host send s, raw pulse edge µs) of the last frame
        self.missed = 0
        self.restarts = 0
        self.stalled = 0             # frames whose device time did not advance: not stamped

    def reset(self):
        self.clock.reset()
        self.estimator.reset()
        self.last_seq = None
        self.last_send = None

    def stamp(self, sample):
        """Returns (stamp, angle), both floats (s, rad), or None for a frame whose pulse edge has the last one's
        device time (a clock that stands still stamps nothing rightly)."""
        if self.last_send is not None and sample.t_edge_us == self.last_send[2]:
            self.stalled += 1
            return None
        send_dev = self.clock.seconds((sample.t_edge_us + sample.tx_lag_us) & 0xFFFFFFFF)
        # The frame left over FRAME_BYTES byte times before its last byte arrived.
        send_host = sample.end_time - self.FRAME_BYTES * self.byte_time - self.latency
        if send_dev is not None and self.last_send is not None and (
                send_dev - self.last_send[0]) - (send_host - self.last_send[1]) > self.MAX_AHEAD:
            send_dev = None      # the device clock jumped forward: as a restart, the fit begins anew
        if send_dev is None:  # device restarted: its clock, and so the fit, begins anew
            self.restarts += 1
            self.estimator.reset()
            self.last_seq = None
            self.clock.reset()
            send_dev = self.clock.seconds((sample.t_edge_us + sample.tx_lag_us) & 0xFFFFFFFF)
        if self.last_seq is not None:
            self.missed += (sample.seq - self.last_seq - 1) % 256
        self.last_seq = sample.seq
        self.last_send = (send_dev, send_host, sample.t_edge_us)
        self.estimator.add(send_dev, send_host)
        edge_dev = self.clock.extend(sample.t_edge_us)
        return self.estimator.host_time(edge_dev), sample.angle


def sweep_command(params):
    """The command line that sets the given sweep parameters (a dict of the firmware's keys), or None."""
    keys = ("min_deg", "max_deg", "speed_dps", "accel_dps2", "rate_hz", "center_us", "us_per_deg")
    parts = ["%s=%s" % (k, _decimal(params[k])) for k in keys if params.get(k) is not None]
    return " ".join(parts) if parts else None


def _decimal(value):
    # The firmware takes plain decimals only (no exponent).
    text = ("%.4f" % float(value)).rstrip("0").rstrip(".")
    return text if text not in ("", "-0") else "0"
