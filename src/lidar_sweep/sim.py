"""The rig simulator: an LDROBOT LD19 on a sweeping servo inside a Scene, with the real sensor's statistics.

- Ld19Model: revolution timing, beam counts, range noise, dropouts, zero readings, maximum range and intensities,
  fitted to a real recording (see the constants' comments).
- ServoModel: the servo's commanded (reported) angle over time, and the shaft that trails it.
- RigSimulator: combines a Scene, a geometry.Mount, an Ld19Model, a ServoModel and optionally the robot base
  that carries the rig (lidar_sweep.robot_motion.RobotBase); yields SimulatedRevolution objects and the angle samples
  the servo would report. Deterministic for a seed.

Every beam is cast at the TRUE shaft angle and from the robot's TRUE pose at its own time, so lag, sweep motion
during a revolution, jitter and the robot's driving are in the data exactly as the reconstruction must undo
them. Nothing here knows about ROS.
"""
import math
from typing import NamedTuple

import numpy as np

from lidar_sweep.config import finite_number

DEFAULT_T0 = 1700000000.0   # s, epoch of simulated recordings: realistic stamps, identical from run to run
DEFAULT_SEED = 1
PROFILES = ("triangle", "smooth")


class SimulatedRevolution(NamedTuple):
    """One LD19 revolution as the sensor measured it (another tool turns these into LD19 byte streams).

    Beam i is measured at ``times[i] = t_start + i·scan_time/(n−1)`` at bearing ``bearings[i] = i·2π/(n−1)``
    (laser frame, counter-clockwise), as the manufacturer's driver lays a scan out. ``ranges`` in metres: NaN =
    no return, 0.0 = a zero reading. ``intensities`` 0–255 (whole numbers; 0 where there is no return).
    ``shaft_angles`` (rad, the reported-angle scale) and ``exact_ranges`` (noise-free ray cast, inf on a miss)
    are the simulation's truth for each beam.
    """
    t_start: float
    scan_time: float
    times: np.ndarray
    bearings: np.ndarray
    ranges: np.ndarray
    intensities: np.ndarray
    shaft_angles: np.ndarray
    exact_ranges: np.ndarray

    @property
    def t_end(self):
        """Time of the last beam: where the manufacturer's driver stamps the scan."""
        return self.t_start + self.scan_time

    @property
    def angle_increment(self):
        return 2.0 * math.pi / (len(self.ranges) - 1)

    @property
    def time_increment(self):
        return self.scan_time / (len(self.ranges) - 1)


def _bursts(rng, count, fraction, mean_run):
    """Boolean mask (count,) marking runs of consecutive beams, about ``fraction`` of them in all.

    Runs start independently and last a geometric number of beams with mean ``mean_run``, because real LD19
    dropouts and zero readings come in short runs, not as isolated beams.
    """
    mask = np.zeros(count, dtype=bool)
    if fraction <= 0.0 or count == 0:
        return mask
    start_probability = -math.log(1.0 - fraction) / mean_run   # overlapping runs would otherwise undershoot
    starts = np.flatnonzero(rng.random(count) < start_probability)
    lengths = rng.geometric(1.0 / mean_run, size=starts.size)
    edges = np.zeros(count + 1, dtype=np.int64)
    np.add.at(edges, starts, 1)
    np.add.at(edges, np.minimum(starts + lengths, count), -1)
    return np.cumsum(edges[:count]) > 0


class Ld19Model:
    """What an LD19 reports, with constants fitted to ../shared/data/ld19_room_static.bag.

    That recording (597 scans, 60 s, manufacturer's driver) was read once with rosbag to measure: the stamp
    spacing (mean 0.1000 s, σ 0.61 ms, lag-1 autocorrelation −0.58, i.e. a steady 10 Hz clock with independent
    jitter of σ ≈ 0.43 ms on each revolution's end), the beam count (mean 454.6, σ 2.8, lag-1 autocorrelation
    0.59), NaN ranges (4.3 %, in runs of mean length 2.2 beams), exact 0.0 ranges (0.9 %, runs of mean 3.3),
    and the intensity against range (median of the bright mode and the share of a dim mode per range bin, below).
    Range noise (σ 10 mm) and the 12 m maximum are the datasheet's; the recording reports millimetres.
    """

    def __init__(self, rate=10.0, clock_jitter=0.00043, max_clock_jitter=0.001, beams_mean=455.0,
                 beams_sigma=2.8, beams_correlation=0.59, beams_min=447, beams_max=461, range_noise=0.010,
                 range_resolution=0.001, max_range=12.0, dropout_fraction=0.043, dropout_run=2.2,
                 zero_fraction=0.009, zero_run=3.3):
        self.rate = finite_number("rate", rate, 0.0, 100.0, low_open=True)
        self.clock_jitter = finite_number("clock_jitter", clock_jitter, 0.0, 0.1)
        self.max_clock_jitter = finite_number("max_clock_jitter", max_clock_jitter, 0.0, 0.4 / self.rate)
        self.beams_mean = finite_number("beams_mean", beams_mean, 3.0)
        self.beams_sigma = finite_number("beams_sigma", beams_sigma, 0.0)
        self.beams_correlation = finite_number("beams_correlation", beams_correlation, 0.0, 0.999)
        if not 3 <= int(beams_min) <= int(beams_max):
            raise ValueError("beams_min/beams_max must satisfy 3 <= min <= max, not %r, %r" % (beams_min, beams_max))
        self.beams_min, self.beams_max = int(beams_min), int(beams_max)
        self.range_noise = finite_number("range_noise", range_noise, 0.0, 1.0)
        self.range_resolution = finite_number("range_resolution", range_resolution, 0.0, 0.1)
        self.max_range = finite_number("max_range", max_range, 0.0, 100.0, low_open=True)
        self.dropout_fraction = finite_number("dropout_fraction", dropout_fraction, 0.0, 0.9)
        self.dropout_run = finite_number("dropout_run", dropout_run, 1.0, 1000.0)
        self.zero_fraction = finite_number("zero_fraction", zero_fraction, 0.0, 0.9)
        self.zero_run = finite_number("zero_run", zero_run, 1.0, 1000.0)

    # Intensity of a return against its range, from the same recording. Returns fall in a bright mode (median
    # below, spread σ ≈ 6) and, increasingly with range, a dim mode (median ≈ 125, spread ≈ 35).
    INTENSITY_RANGES = (0.0, 1.0, 2.0, 4.0, 5.5, 12.0)
    INTENSITY_BRIGHT = (241.0, 237.0, 232.0, 221.0, 215.0, 212.0)
    INTENSITY_BRIGHT_SIGMA = 6.0
    DIM_RANGES = (0.0, 3.0, 4.0, 5.5, 7.0, 12.0)
    DIM_SHARE = (0.004, 0.004, 0.012, 0.07, 0.2, 0.4)
    INTENSITY_DIM_MEDIAN, INTENSITY_DIM_SIGMA = 125.0, 35.0

    def settings(self):
        """Every setting, as plain data (for a truth file)."""
        return {key: getattr(self, key) for key in (
            "rate", "clock_jitter", "max_clock_jitter", "beams_mean", "beams_sigma", "beams_correlation",
            "beams_min", "beams_max", "range_noise", "range_resolution", "max_range", "dropout_fraction",
            "dropout_run", "zero_fraction", "zero_run")}

    def revolution_bounds(self, rng, t0, duration, beams_rng=None):
        """(boundaries, counts): revolution j spans boundaries[j]..boundaries[j+1] and has counts[j] beams.

        Boundaries tick a steady clock with small independent jitter (the first is exactly t0); only
        revolutions that end by t0 + duration are kept. The clock jitter is drawn from ``rng``, the beam counts
        from ``beams_rng`` (default: ``rng`` too). With two generators every draw is in time order, so a longer
        recording starts exactly like a shorter one with the same seed.
        """
        clock_rng, beams_rng = rng, rng if beams_rng is None else beams_rng
        ticks = math.floor(duration * self.rate) + 2
        jitter = np.clip(clock_rng.normal(0.0, self.clock_jitter, ticks), -self.max_clock_jitter,
                         self.max_clock_jitter)
        jitter[0] = 0.0
        boundaries = t0 + np.arange(ticks) / self.rate + jitter
        boundaries = boundaries[boundaries <= t0 + duration + 1e-9]
        revolutions = max(boundaries.size - 1, 0)
        # Beam count: AR(1) around the mean, as consecutive real revolutions are correlated.
        previous = beams_rng.normal(0.0, self.beams_sigma)
        shocks = beams_rng.normal(0.0, self.beams_sigma * math.sqrt(1.0 - self.beams_correlation ** 2),
                                  revolutions)
        offsets = np.empty(revolutions)
        for j in range(revolutions):       # one step per revolution, not per beam
            previous = self.beams_correlation * previous + shocks[j]
            offsets[j] = previous
        counts = np.clip(np.round(self.beams_mean + offsets), self.beams_min, self.beams_max).astype(np.int64)
        return boundaries, counts

    def measure(self, rng, exact_ranges):
        """(ranges, intensities) the sensor reports for beams whose exact ranges are ``exact_ranges``."""
        exact = np.asarray(exact_ranges, dtype=np.float64)
        count = exact.size
        noisy = exact + rng.normal(0.0, self.range_noise, count)
        if self.range_resolution > 0:
            noisy = np.round(noisy / self.range_resolution) * self.range_resolution
        noisy = np.maximum(noisy, 0.0)
        bright = np.interp(exact, self.INTENSITY_RANGES, self.INTENSITY_BRIGHT) + rng.normal(
            0.0, self.INTENSITY_BRIGHT_SIGMA, count)
        dim = rng.normal(self.INTENSITY_DIM_MEDIAN, self.INTENSITY_DIM_SIGMA, count)
        is_dim = rng.random(count) < np.interp(exact, self.DIM_RANGES, self.DIM_SHARE)
        intensities = np.clip(np.round(np.where(is_dim, dim, bright)), 0.0, 255.0)
        dropout = _bursts(rng, count, self.dropout_fraction, self.dropout_run)
        # Zero readings are drawn among the beams that returned, so their share of all beams meets the target.
        zero_share = min(self.zero_fraction / max(1.0 - self.dropout_fraction, 1e-9), 0.99)
        zero = _bursts(rng, count, zero_share, self.zero_run) & ~dropout
        no_return = dropout | ~np.isfinite(exact) | (exact > self.max_range)
        ranges = np.where(zero, 0.0, noisy)
        ranges[no_return] = np.nan
        intensities[no_return] = 0.0
        return ranges, intensities


class ServoModel:
    """The sweeping servo: commanded angle over time, and a shaft that trails it.

    The command moves between ``limits`` (deg, 0 = centre of the sweep) at ``speed`` deg/s, holding ``dwell`` s
    at each end. ``triangle`` moves at constant speed; ``smooth`` follows a half cosine on each leg (same period;
    the mean speed is ``speed``, the peak π/2 times that, and the turnarounds are gentle). ``phase`` (0–1) is the
    fraction of the cycle the profile has run at ``t_ref``; phase 0 is the start of a rise from the lower limit.
    The shaft is ``command(t − lag)`` plus independent jitter of σ ``shaft_jitter`` deg. Angle messages are sent
    at ``rate`` Hz, each reporting ``command(t_k)`` stamped ``t_k`` plus jitter of σ ``stamp_jitter`` s.
    """

    def __init__(self, limits=(-90.0, 90.0), speed=30.0, profile="triangle", dwell=0.0, phase=0.0, lag=0.05,
                 shaft_jitter=0.05, rate=50.0, stamp_jitter=0.0, t_ref=DEFAULT_T0):
        if not isinstance(limits, (list, tuple)) or len(limits) != 2:
            raise ValueError("limits must be [min, max] in degrees, not %r" % (limits,))
        low, high = (finite_number("limits", v, -180.0, 180.0) for v in limits)
        if not high > low:
            raise ValueError("limits must have min < max, not %g %g" % (low, high))
        if profile not in PROFILES:
            raise ValueError("profile must be one of %s, not %r" % ("|".join(PROFILES), profile))
        self.limits = (low, high)
        self.speed = finite_number("speed", speed, 0.0, 10000.0, low_open=True)
        self.profile = profile
        self.dwell = finite_number("dwell", dwell, 0.0, 3600.0)
        self.phase = finite_number("phase", phase, 0.0, 1.0)
        self.lag = finite_number("lag", lag, -1.0, 1.0)
        self.shaft_jitter = finite_number("shaft_jitter", shaft_jitter, 0.0, 10.0)
        self.rate = finite_number("rate", rate, 0.0, 10000.0, low_open=True)
        self.stamp_jitter = finite_number("stamp_jitter", stamp_jitter, 0.0, 1.0)
        self.t_ref = finite_number("t_ref", t_ref)

    @property
    def leg_time(self):
        """Seconds one leg (lower to upper limit or back) takes, without the dwell."""
        return (self.limits[1] - self.limits[0]) / self.speed

    @property
    def period(self):
        """Seconds of one full cycle: rise, dwell, fall, dwell."""
        return 2.0 * (self.leg_time + self.dwell)

    def settings(self):
        """Every setting, as plain data (angles in degrees, times in seconds)."""
        return {"limits": list(self.limits), "speed": self.speed, "profile": self.profile, "dwell": self.dwell,
                "phase": self.phase, "lag": self.lag, "shaft_jitter": self.shaft_jitter, "rate": self.rate,
                "stamp_jitter": self.stamp_jitter, "t_ref": self.t_ref}

    def command(self, t):
        """The commanded (and reported) angle in radians at absolute time(s) ``t``."""
        t = np.asarray(t, dtype=np.float64)
        low, high = (math.radians(v) for v in self.limits)
        leg, dwell = self.leg_time, self.dwell
        tau = np.mod(t - self.t_ref + self.phase * self.period, self.period)
        rising = tau < leg
        falling = (tau >= leg + dwell) & (tau < 2.0 * leg + dwell)
        progress = np.clip(np.where(rising, tau, tau - leg - dwell) / leg, 0.0, 1.0)
        if self.profile == "smooth":
            progress = 0.5 * (1.0 - np.cos(math.pi * progress))
        # Outside the two legs the servo dwells: at the upper limit after a rise, at the lower after a fall.
        at_upper = (tau >= leg) & (tau < leg + dwell)
        angle = np.where(rising, low + (high - low) * progress,
                         np.where(falling, high - (high - low) * progress, np.where(at_upper, high, low)))
        return angle

    def shaft(self, t, rng=None):
        """The true shaft angle (rad) at time(s) ``t``: the command ``lag`` s earlier, plus jitter if ``rng``."""
        angle = self.command(np.asarray(t, dtype=np.float64) - self.lag)
        if rng is not None and self.shaft_jitter > 0:
            angle = angle + rng.normal(0.0, math.radians(self.shaft_jitter), np.shape(angle))
        return angle

    def legs(self, t_from, t_to):
        """(start, end) times of the commanded legs (sweep passes) that lie wholly within [t_from, t_to]."""
        leg, dwell, period = self.leg_time, self.dwell, self.period
        origin = self.t_ref - self.phase * period     # a time at which a rise starts
        first = math.floor((t_from - origin) / period) - 1
        out = []
        for cycle in range(first, first + int((t_to - t_from) / period) + 3):
            for start in (origin + cycle * period, origin + cycle * period + leg + dwell):
                if start >= t_from - 1e-9 and start + leg <= t_to + 1e-9:
                    out.append((start, start + leg))
        return sorted(out)


class RigSimulator:
    """An LD19 on a servo inside a scene, on a robot ``base`` (None: standing at the scene's origin). Every
    output is a function of the seed and the arguments alone."""

    CHUNK_REVOLUTIONS = 32   # revolutions cast together: big enough to vectorise well, small for memory

    def __init__(self, scene, mount, ld19=None, servo=None, seed=DEFAULT_SEED, base=None):
        self.scene = scene
        self.mount = mount
        self.base = base
        self.ld19 = Ld19Model() if ld19 is None else ld19
        self.servo = ServoModel() if servo is None else servo
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError("seed must be a non-negative integer, not %r" % (seed,))
        self.seed = seed

    # Generators: one per concern and one per revolution, seeded from (seed, stream[, revolution]). So asking
    # for angle samples never shifts the noise, and a longer recording begins exactly like a shorter one.
    _CLOCK, _BEAMS, _STAMPS, _REVOLUTION = range(4)

    def _rng(self, *stream):
        return np.random.default_rng([self.seed, *stream])

    def revolutions(self, duration, t0=DEFAULT_T0, layout="driver"):
        """Yield the SimulatedRevolution objects of a recording of ``duration`` s starting at ``t0``.

        ``layout="driver"``: beams as the manufacturer's driver publishes them, beam i of n at
        ``t_start + i·scan_time/(n−1)`` and bearing ``i·2π/(n−1)`` (counter-clockwise), the first at ``t0``.
        ``layout="sensor"``: beams in the order the clockwise-turning sensor measures them, beam i at
        ``t_start + (i + ½)·scan_time/n`` and bearing ``−(i + ½)·2π/n`` (for an LD19 byte-stream emitter; the
        increments properties of SimulatedRevolution describe the driver layout only). Same seed, same scene truth.
        """
        duration = finite_number("duration", duration, 0.0, 1e6)
        if layout not in ("driver", "sensor"):
            raise ValueError("layout must be driver or sensor, not %r" % (layout,))
        boundaries, counts = self.ld19.revolution_bounds(self._rng(self._CLOCK), float(t0), duration,
                                                         beams_rng=self._rng(self._BEAMS))
        jitter_sigma = math.radians(self.servo.shaft_jitter)
        for first in range(0, counts.size, self.CHUNK_REVOLUTIONS):
            chunk = range(first, min(first + self.CHUNK_REVOLUTIONS, counts.size))
            chunk_counts = counts[first:chunk.stop]
            starts, ends = boundaries[first:chunk.stop], boundaries[first + 1:chunk.stop + 1]
            generators = [self._rng(self._REVOLUTION, k) for k in chunk]
            # Beam index within its revolution, for every beam of the chunk at once.
            offsets = np.repeat(np.cumsum(chunk_counts) - chunk_counts, chunk_counts)
            index = np.arange(offsets.size) - offsets
            if layout == "driver":
                steps = np.repeat(chunk_counts - 1, chunk_counts).astype(np.float64)
                position, sign = index.astype(np.float64), 1.0
            else:
                # Half a step off the wrap, so no beam sits exactly where rounding would decide its revolution.
                steps = np.repeat(chunk_counts, chunk_counts).astype(np.float64)
                position, sign = index + 0.5, -1.0
            times = np.repeat(starts, chunk_counts) + position * (np.repeat(ends - starts, chunk_counts) / steps)
            bearings = sign * position * (2.0 * math.pi / steps)
            shaft = self.servo.shaft(times)
            if jitter_sigma > 0:
                shaft += np.concatenate([rng.normal(0.0, jitter_sigma, n)
                                         for rng, n in zip(generators, chunk_counts)])
            origins, directions = self.mount.rays(bearings, shaft)
            if self.base is not None and not self.base.places_sweep_base_at_origin:
                # world ← base_link(t_i) · base_link ← sweep_base, beam by beam
                origins, directions = self.base.to_world(times, origins, directions)
            exact = self.scene.ray_cast(origins, directions)
            split = np.cumsum(chunk_counts)[:-1]
            for k, (t, b, s, e) in enumerate(zip(*(np.split(a, split) for a in (times, bearings, shaft, exact)))):
                ranges, intensities = self.ld19.measure(generators[k], e)
                yield SimulatedRevolution(t_start=float(starts[k]), scan_time=float(ends[k] - starts[k]), times=t,
                                 bearings=b, ranges=ranges, intensities=intensities, shaft_angles=s,
                                 exact_ranges=e)

    def angle_samples(self, duration, t0=DEFAULT_T0):
        """(stamps, angles_rad) of the servo's angle messages over ``duration`` s from ``t0``.

        Sample k reports ``command(t0 + k/rate)``; its stamp carries the configured stamp jitter (kept below
        40 % of the spacing so stamps stay in order).
        """
        duration = finite_number("duration", duration, 0.0, 1e6)
        count = math.floor(duration * self.servo.rate + 1e-9) + 1
        times = float(t0) + np.arange(count) / self.servo.rate
        angles = self.servo.command(times)
        if self.servo.stamp_jitter > 0:
            bound = 0.4 / self.servo.rate
            jitter = self._rng(self._STAMPS).normal(0.0, self.servo.stamp_jitter, count)
            times = times + np.clip(jitter, -bound, bound)
        return times, angles


__all__ = ("DEFAULT_SEED", "DEFAULT_T0", "PROFILES", "Ld19Model", "SimulatedRevolution", "RigSimulator", "ServoModel")
