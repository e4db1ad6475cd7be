"""Per-beam timing and servo-angle interpolation (DESIGN.md, Timing), vectorised over many scans at once.

A batch of scans is held as concatenated beams plus one row per scan (see ScanBatch): the LD19's beam count
changes every revolution, so every per-beam quantity is derived from each scan's own header fields.
"""
from typing import NamedTuple

import numpy as np


class ScanBatch(NamedTuple):
    """Several LaserScans, their beams concatenated. Per scan: ``stamp`` (s), ``counts`` (beams),
    ``angle_min``, ``angle_increment``, ``time_increment``, ``scan_time``; per beam: ``ranges``,
    ``intensities`` (float32, zeros where a scan had none)."""
    stamp: np.ndarray
    counts: np.ndarray
    angle_min: np.ndarray
    angle_increment: np.ndarray
    time_increment: np.ndarray
    scan_time: np.ndarray
    ranges: np.ndarray
    intensities: np.ndarray

    @property
    def size(self):
        return int(self.stamp.size)

    def beam_index(self):
        """Index of each beam within its own scan (0 … count−1)."""
        starts = np.cumsum(self.counts) - self.counts
        return np.arange(int(self.counts.sum())) - np.repeat(starts, self.counts)

    def bearings(self):
        """a_i = angle_min + i·angle_increment, per beam."""
        return (np.repeat(self.angle_min, self.counts)
                + self.beam_index() * np.repeat(self.angle_increment, self.counts))

    def select(self, scan_mask):
        """The batch of the scans where ``scan_mask`` is true."""
        beam_mask = np.repeat(scan_mask, self.counts)
        return ScanBatch(self.stamp[scan_mask], self.counts[scan_mask], self.angle_min[scan_mask],
                         self.angle_increment[scan_mask], self.time_increment[scan_mask],
                         self.scan_time[scan_mask], self.ranges[beam_mask], self.intensities[beam_mask])

    @classmethod
    def concatenate(cls, batches):
        batches = [b for b in batches if b.size]
        if not batches:
            return empty_batch()
        return cls(*(np.concatenate([b[i] for b in batches]) for i in range(len(cls._fields))))


def empty_batch():
    f8 = np.zeros(0)
    f4 = np.zeros(0, dtype=np.float32)
    return ScanBatch(f8, np.zeros(0, dtype=np.int64), f8, f8, f8, f8, f4, f4)


def scan_duration(batch):
    """Time from each scan's earliest beam to its latest: scan_time when set, else (count − 1)·|time_increment|."""
    from_increments = np.maximum(batch.counts - 1, 0) * np.abs(batch.time_increment)
    return np.where(batch.scan_time > 0, batch.scan_time, from_increments)


BEAM_ORDERS = ("forward", "reverse")
SCAN_STAMPS = ("start", "end")


def beam_clock(batch, scan_stamp, beam_order="forward"):
    """(t0, step) of each scan: beam i of the scan was measured at t0 + i·step (DESIGN.md, Timing).

    ``forward``: the sign of time_increment gives the order. ``start``: the stamp is beam 0's time, as the
    LaserScan definition asks (and as ld19_driver stamps its negative-increment list); ``end``: the stamp is
    the revolution's latest beam (the manufacturer's driver), which is beam 0 itself when time_increment is
    negative. A time_increment of 0 with a scan_time spreads the beams evenly over scan_time.
    ``reverse``: the beams are listed against the order of measurement although time_increment is positive
    (ldlidar_stl_ros, rplidar_ros): beam N−1 is the earliest, at the stamp (``start``) or the stamp − duration
    (``end``). A negative time_increment keeps its meaning whatever ``beam_order`` says.
    """
    if scan_stamp not in SCAN_STAMPS:
        raise ValueError("scan_stamp must be start or end, not %r" % (scan_stamp,))
    if beam_order not in BEAM_ORDERS:
        raise ValueError("beam_order must be forward or reverse, not %r" % (beam_order,))
    stamp = np.asarray(batch.stamp, dtype=np.float64)
    steps = np.maximum(batch.counts - 1, 0).astype(np.float64)
    duration = scan_duration(batch)
    increment = np.where(batch.time_increment != 0, batch.time_increment,
                         np.where(steps > 0, batch.scan_time / np.maximum(steps, 1.0), 0.0))
    listed_backwards = increment < 0
    if beam_order == "reverse":
        reverse = ~listed_backwards
        increment = np.where(reverse, -duration / np.maximum(steps, 1.0), increment)
        listed_backwards = listed_backwards | reverse
    if scan_stamp == "start":
        # The stamp is the earliest beam: beam 0 when listed forward, beam N−1 when listed backwards.
        t0 = np.where(listed_backwards, stamp + np.where(batch.time_increment < 0, 0.0, duration), stamp)
    else:
        # The stamp is the latest beam: beam N−1 when listed forward, beam 0 when listed backwards.
        t0 = np.where(listed_backwards, stamp, stamp - duration)
    return t0, increment


def first_beam_times(batch, scan_stamp, beam_order="forward"):
    """Time of each scan's beam 0."""
    return beam_clock(batch, scan_stamp, beam_order)[0]


def last_beam_times(batch, scan_stamp, beam_order="forward"):
    """Time of each scan's last beam (index count − 1)."""
    t0, step = beam_clock(batch, scan_stamp, beam_order)
    return t0 + np.maximum(batch.counts - 1, 0) * step


def beam_time_span(batch, scan_stamp, beam_order="forward"):
    """(earliest, latest) beam time of each scan, whichever way its beams are listed."""
    t0, step = beam_clock(batch, scan_stamp, beam_order)
    last = t0 + np.maximum(batch.counts - 1, 0) * step
    return np.minimum(t0, last), np.maximum(t0, last)


def beam_times(batch, scan_stamp, beam_order="forward"):
    """t_i for every beam of the batch (float64 seconds)."""
    t0, step = beam_clock(batch, scan_stamp, beam_order)
    return np.repeat(t0, batch.counts) + batch.beam_index() * np.repeat(step, batch.counts)


def interpolate_angles(sample_times, sample_angles, query_times, max_gap):
    """Servo angle at each query time by linear interpolation between the samples around it.

    ``sample_times`` must be sorted. Returns (angles, ok): ok is false where a query lies before the first
    sample, after the last, or strictly between two samples more than ``max_gap`` seconds apart; angles are
    never extrapolated (their value there is NaN).
    """
    sample_times = np.asarray(sample_times, dtype=np.float64)
    query_times = np.asarray(query_times, dtype=np.float64)
    if sample_times.size == 0:
        return np.full(query_times.shape, np.nan), np.zeros(query_times.shape, dtype=bool)
    ok = (query_times >= sample_times[0]) & (query_times <= sample_times[-1])
    wide = np.flatnonzero(np.diff(sample_times) > max_gap)
    if wide.size:
        ok &= ~strictly_inside(query_times, sample_times[wide], sample_times[wide + 1])
    angles = np.interp(query_times, sample_times, sample_angles)
    if not ok.all():
        angles[~ok] = np.nan
    return angles, ok


def strictly_inside(times, starts, ends):
    """Where each of ``times`` lies strictly inside one of the intervals (starts[k], ends[k]): sorted intervals
    that do not overlap (they may touch; their shared end is inside neither). A search among the intervals
    (few: gaps, jumps), not among the times."""
    if not len(starts):
        return np.zeros(np.shape(times), dtype=bool)
    last_before = np.searchsorted(starts, times, side="left") - 1     # the last interval starting before
    inside = last_before >= 0
    with np.errstate(invalid="ignore"):      # a NaN time is inside none (NumPy 1.17 warned of the comparison)
        inside &= times < ends[np.maximum(last_before, 0)]
    return inside
