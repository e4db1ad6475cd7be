"""Plausibility of the inputs, before anything is computed from them (ROS-free; the live node and the offline
reader use the same checks). A LaserScan header field that is not finite or absurd, a servo angle outside the
servo's range or one that jumps faster than a servo moves is dropped and counted by reason, never obeyed:
anyone who can reach a ROS master can publish such messages, and one of them must not put NaN points into a
cloud, hold scans forever or split the passes.
"""
import math

import numpy as np

# More beams than any LiDAR makes in one scan (the LD19 makes ~450, a 40 Hz Ouster ring ~4096).
MAX_BEAMS = 100000
# A single scan lasting longer than this (s) is no LiDAR's revolution.
MAX_SCAN_SECONDS = 10.0

# Reasons a whole scan is dropped, as diagnostics and summaries print them (every reader and the live node).
NO_BEAMS = "no beams"
LENGTH_MISMATCH = "ranges and intensities of different lengths"
TOO_MANY_BEAMS = "more beams than any LiDAR makes (> %d)" % MAX_BEAMS
BAD_ANGLE_MIN = "angle_min not finite or absurd"
BAD_ANGLE_INCREMENT = "angle_increment not finite or absurd"
BAD_TIME_INCREMENT = "time_increment not finite or absurd"
BAD_SCAN_TIME = "scan_time not finite or absurd"
BEAMS_OUTLAST_SCAN = "beams timed over longer than scan_time (time_increment contradicts it)"
# A scan's beams, timed by time_increment, may span less than its scan_time (a scanner of 270°, cropped beams)
# but not this much more: a time_increment ten times too large put the beams a second apart, 10 cm off.
OUTLAST_FACTOR = 1.5

# Reasons a servo angle sample is dropped.
ANGLE_NOT_FINITE = "angle or stamp not finite"
ANGLE_OUT_OF_RANGE = "angle outside the plausible range (angle_limit)"
ANGLE_TOO_FAST = "angle jumps faster than the servo moves (max_servo_speed)"


def scan_problem(count, angle_min, angle_increment, time_increment, scan_time):
    """The reason one scan's header cannot be used, or None (the checks of scan_problems, in plain floats: a
    live scan at a time costs a microsecond, not the NumPy calls' tens)."""
    span = max(count - 1, 0)
    if count > MAX_BEAMS:
        return TOO_MANY_BEAMS
    if not abs(angle_min) <= 4.0 * math.pi:
        return BAD_ANGLE_MIN
    if not (abs(angle_increment) <= 2.0 * math.pi and abs(angle_increment) * span <= 4.0 * math.pi
            and (angle_increment != 0.0 or span == 0)):
        return BAD_ANGLE_INCREMENT
    if not abs(time_increment) * span <= MAX_SCAN_SECONDS:
        return BAD_TIME_INCREMENT
    if not 0.0 <= scan_time <= MAX_SCAN_SECONDS:
        return BAD_SCAN_TIME
    if scan_time > 0.0 and abs(time_increment) * span > OUTLAST_FACTOR * scan_time:
        return BEAMS_OUTLAST_SCAN
    return None


def scan_problems(batch):
    """Per scan of a ScanBatch, the reason it cannot be used (None where it can): an object array.
    Vectorised over the scans; the first failing check in the order above names the scan."""
    if batch.size == 1:
        return np.array([scan_problem(int(batch.counts[0]), float(batch.angle_min[0]),
                                      float(batch.angle_increment[0]), float(batch.time_increment[0]),
                                      float(batch.scan_time[0]))], dtype=object)
    counts = np.asarray(batch.counts)
    span = np.maximum(counts - 1, 0)
    with np.errstate(invalid="ignore", over="ignore"):
        checks = (
            (TOO_MANY_BEAMS, counts > MAX_BEAMS),
            (BAD_ANGLE_MIN, ~(np.abs(batch.angle_min) <= 4.0 * math.pi)),
            # One beam spanning more than a turn, the scan more than two turns, or every beam of it at one
            # bearing is no scanner's layout.
            (BAD_ANGLE_INCREMENT, ~((np.abs(batch.angle_increment) <= 2.0 * math.pi)
                                    & (np.abs(batch.angle_increment) * span <= 4.0 * math.pi)
                                    & ((batch.angle_increment != 0.0) | (span == 0)))),
            (BAD_TIME_INCREMENT, ~(np.abs(batch.time_increment) * span <= MAX_SCAN_SECONDS)),
            (BAD_SCAN_TIME, ~((batch.scan_time >= 0.0) & (batch.scan_time <= MAX_SCAN_SECONDS))),
            (BEAMS_OUTLAST_SCAN, (batch.scan_time > 0.0)
             & (np.abs(batch.time_increment) * span > OUTLAST_FACTOR * batch.scan_time)),
        )
    problems = np.full(batch.size, None, dtype=object)
    for reason, bad in reversed(checks):
        problems[bad] = reason
    return problems


def check_scans(batch):
    """(boolean mask of the plausible scans of a ScanBatch, {reason: count} of the others)."""
    problems = scan_problems(batch)
    ok = problems == None  # noqa: E711 - element-wise on an object array
    if ok.all():
        return ok, {}
    reasons, counts = np.unique(problems[~ok].astype(str), return_counts=True)
    return ok, {str(r): int(c) for r, c in zip(reasons, counts)}


class AngleFilter:
    """Drops servo angle samples a servo cannot have reported: not finite, outside ±``limit`` rad (as
    reported, before servo_zero), or farther from the last accepted sample than ``max_speed`` rad/s allows
    (plus ``slack`` rad for quantisation). A servo that really jumped (re-homed, restarted) is followed again
    after ``recover_after`` consecutive samples that agree with each other but not with the old one.

    Good data costs one vectorised comparison per call (plain floats for a single sample); only a call with
    a suspect sample is looked at sample by sample. ``dropped``: {reason: count}.
    """

    def __init__(self, limit=math.pi, max_speed=20.0, slack=0.05, recover_after=5):
        self.limit = float(limit)
        self.max_speed = float(max_speed)
        self.slack = float(slack)
        self.recover_after = int(recover_after)
        self.dropped = {}
        self.reset()

    def reset(self):
        """Forget the last accepted sample (time jumped); the counters are kept."""
        self._last = None        # (time, angle) of the last accepted sample
        self._run = []           # consecutive rejected samples that agree with each other

    def count(self, reason, amount=1):
        """Count samples the caller dropped itself (as ``reason``)."""
        if amount:
            self.dropped[reason] = self.dropped.get(reason, 0) + int(amount)

    def _agree(self, t0, a0, t1, a1):
        return abs(a1 - a0) <= self.max_speed * abs(t1 - t0) + self.slack

    def keep(self, times, angles):
        """Boolean mask of the samples to use, for samples in time order (the caller sorts)."""
        times = np.asarray(times, dtype=np.float64)
        angles = np.asarray(angles, dtype=np.float64)
        if times.size == 1:     # the live node's one sample at a time: plain floats
            return np.array([self._keep_one(float(times[0]), float(angles[0]))])
        with np.errstate(invalid="ignore"):
            finite = np.isfinite(times) & np.isfinite(angles)
            in_range = finite & (np.abs(angles) <= self.limit + 1e-9)
        self.count(ANGLE_NOT_FINITE, np.count_nonzero(~finite))
        self.count(ANGLE_OUT_OF_RANGE, np.count_nonzero(finite & ~in_range))
        candidates = np.flatnonzero(in_range)
        if not candidates.size:
            return in_range
        t, a = times[candidates], angles[candidates]
        if (self._last is None and t.size >= 3 and not self._agree(t[0], a[0], t[1], a[1])
                and self._agree(t[1], a[1], t[2], a[2])):
            # The very first sample has nothing before it to be checked by: where it disagrees with the two after
            # it, which agree, it is the odd one (taken, it made the good samples after it wait to be believed).
            self.count(ANGLE_TOO_FAST)
            in_range[candidates[0]] = False
            candidates, t, a = candidates[1:], t[1:], a[1:]
        # Fast path: every sample agrees with the one before it (the first with the last accepted one).
        prev_t = np.concatenate([[self._last[0] if self._last else t[0]], t[:-1]])
        prev_a = np.concatenate([[self._last[1] if self._last else a[0]], a[:-1]])
        if not self._run and np.all(np.abs(a - prev_a) <= self.max_speed * np.abs(t - prev_t) + self.slack):
            self._last = (float(t[-1]), float(a[-1]))
            return in_range
        keep = in_range.copy()
        for index, ti, ai in zip(candidates, t.tolist(), a.tolist()):
            keep[index] = self._keep_slow(ti, ai)
        return keep

    def _keep_one(self, t, a):
        if not (math.isfinite(t) and math.isfinite(a)):
            self.count(ANGLE_NOT_FINITE)
            return False
        if not abs(a) <= self.limit + 1e-9:
            self.count(ANGLE_OUT_OF_RANGE)
            return False
        return self._keep_slow(t, a)

    def _keep_slow(self, t, a):
        """One sample, in range, through the sample-by-sample rule."""
        if self._last is None or self._agree(self._last[0], self._last[1], t, a):
            self._last, self._run = (t, a), []
            return True
        if self._run and self._agree(self._run[-1][0], self._run[-1][1], t, a):
            self._run.append((t, a))
        else:
            self._run = [(t, a)]
        if len(self._run) >= self.recover_after:
            self._last, self._run = (t, a), []
            return True
        self.count(ANGLE_TOO_FAST)
        return False


def angle_filter_from_config(config):
    return AngleFilter(limit=config.get("angle_limit", math.pi), max_speed=config.get("max_servo_speed", 20.0))


__all__ = ("MAX_BEAMS", "scan_problems", "check_scans", "AngleFilter", "angle_filter_from_config")
