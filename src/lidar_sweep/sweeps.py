"""Segmentation of the servo motion into sweep passes: a pass runs from one reversal of the servo's direction
to the next (DESIGN.md, Timing).

The detector is incremental (the live node feeds it as angles arrive; bag_to_cloud feeds it a recording's
angles in blocks) and robust to jitter (a reversal counts only once the angle has come back by a hysteresis
from its extreme) and to a servo that dwells at the ends (the reversal is put in the middle of the dwell).
"""
import math

import numpy as np


class ReversalDetector:
    """Finds the servo's reversals in a stream of (time, angle) samples given in time order."""

    def __init__(self, hysteresis=math.radians(2.0), plateau_tolerance=None):
        if hysteresis <= 0:
            raise ValueError("hysteresis must be positive")
        self.hysteresis = float(hysteresis)
        # Samples within this much of the extreme still belong to its dwell; jitter below it is ignored.
        self.plateau_tolerance = hysteresis / 4 if plateau_tolerance is None else float(plateau_tolerance)
        self.reversals = []          # confirmed reversal times, increasing
        self.direction = 0           # +1 rising, −1 falling, 0 not known yet
        self.last_time = -math.inf
        self._origin = None          # the first sample's angle
        self._first_time = -math.inf
        self._extreme = 0.0
        self._extreme_first = 0.0    # first and last time the angle was at the current extreme
        self._extreme_last = 0.0

    @property
    def settled_until(self):
        """Every reversal before this time is already in ``reversals``: a later one can only be found at or
        after the time the current extreme was first reached (before a direction is known: the first
        sample's time)."""
        if self._origin is None:
            return -math.inf
        if self.direction == 0:
            return self._first_time
        return self._extreme_first

    def feed(self, times, angles):
        """Feed samples (each later than every sample fed so far; older ones and NaNs are ignored).
        Returns the reversal times these samples confirm."""
        found = []
        hysteresis = self.hysteresis
        for t, a in zip(np.asarray(times, dtype=np.float64).tolist(),
                        np.asarray(angles, dtype=np.float64).tolist()):
            if t <= self.last_time or not math.isfinite(a):
                continue
            self.last_time = t
            if self._origin is None:
                self._origin, self._first_time = a, t
                self._low = self._high = (a, t, t)
                continue
            if self.direction == 0:
                # Direction unknown: follow both extremes until the angle leaves one by the hysteresis.
                self._low = self._follow(self._low, a, t, -1)
                self._high = self._follow(self._high, a, t, +1)
                for extreme, direction in ((self._low, +1), (self._high, -1)):
                    if (a - extreme[0]) * direction > hysteresis:
                        if (self._origin - extreme[0]) * direction > hysteresis:
                            # It had moved the other way by more than the hysteresis first: a reversal.
                            found.append(self._confirm(extreme[1], extreme[2]))
                        self._start(direction, a, t)
                        break
                continue
            value, first, last = self._follow((self._extreme, self._extreme_first, self._extreme_last),
                                              a, t, self.direction)
            if (value - a) * self.direction > hysteresis:
                found.append(self._confirm(first, last))
                self._start(-self.direction, a, t)
            else:
                self._extreme, self._extreme_first, self._extreme_last = value, first, last
        return found

    def _follow(self, extreme, a, t, sign):
        """The running extreme (value, first time, last time) in direction ``sign`` after sample (t, a):
        a new extreme beyond the dwell tolerance restarts it; a sample within the tolerance extends its
        dwell."""
        value, first, last = extreme
        beyond = (a - value) * sign
        if beyond > self.plateau_tolerance:
            return (a, t, t)
        if beyond >= -self.plateau_tolerance:
            return (max(value, a) if sign > 0 else min(value, a), first, t)
        return extreme

    def _start(self, direction, a, t):
        self.direction = direction
        self._extreme, self._extreme_first, self._extreme_last = a, t, t

    def _confirm(self, first, last):
        reversal = 0.5 * (first + last)
        self.reversals.append(reversal)
        return reversal


def pass_index(reversal_times, times):
    """Index of the pass each time falls in: the number of reversals at or before it."""
    return np.searchsorted(np.asarray(reversal_times, dtype=np.float64), times, side="right")


def find_reversals(times, angles, hysteresis=math.radians(2.0)):
    """All reversal times of a whole recording's angle samples (sorted by time)."""
    detector = ReversalDetector(hysteresis)
    detector.feed(times, angles)
    return np.asarray(detector.reversals)
