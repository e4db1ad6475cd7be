"""The beam pipeline, once: scans → the beams that can make a point → each beam's time, bearing and servo
angle → its point in the sweep base frame → (with a fixed frame) the point moved by the rig's pose at the
beam's own time (DESIGN.md, Geometry, Timing, Motion).

The assembler (offline and live) and calibration both build their points from these functions; only what
they do around them differs (streaming and passes; re-projecting with candidate parameters).
"""
from typing import NamedTuple

import numpy as np

from lidar_sweep import filters, timing

# Why a beam makes no point, as the summaries and diagnostics count them.
INVALID_RANGE = "invalid range"
OUTSIDE_WINDOWS = "outside bearing windows"
NO_ANGLE = "no servo angle"
NO_TRANSFORM = "no transform"


class Beams(NamedTuple):
    """Candidate beams of a ScanBatch (those with a valid range inside the bearing windows), in the batch's
    order (so ``scan`` never decreases): ``index`` into the batch's concatenated beams, ``scan`` the scan each
    belongs to, ``times`` t_i (s), ``bearings`` a_i (rad), ``ranges`` (m, float64)."""
    index: np.ndarray
    scan: np.ndarray
    times: np.ndarray
    bearings: np.ndarray
    ranges: np.ndarray

    @property
    def size(self):
        return int(self.index.size)

    def select(self, mask):
        """The beams where ``mask`` (bool or indices) selects."""
        return Beams(*(field[mask] for field in self))


def candidate_beams(batch, config):
    """(Beams, counts): the beams of ``batch`` that can make a point, timed and with their bearings, and how
    many were left out ({INVALID_RANGE: n, OUTSIDE_WINDOWS: n}). Times and bearings are only computed for
    the beams kept."""
    in_range = filters.valid_ranges(batch.ranges, config["range_min"], config["range_max"])
    index = np.flatnonzero(in_range)
    scan = np.repeat(np.arange(batch.size), batch.counts)[index]
    in_scan = index - (np.cumsum(batch.counts) - batch.counts)[scan]
    t0, step = timing.beam_clock(batch, config["scan_stamp"], config.get("beam_order", "forward"))
    times = t0[scan] + in_scan * step[scan]
    bearings = batch.angle_min[scan] + in_scan * batch.angle_increment[scan]
    beams = Beams(index, scan, times, bearings, np.asarray(batch.ranges, dtype=np.float64)[index])
    counts = {INVALID_RANGE: int(batch.ranges.size - index.size), OUTSIDE_WINDOWS: 0}
    if config["keep_bearings"]:
        kept = filters.bearing_mask(bearings, config["keep_bearings"])
        counts[OUTSIDE_WINDOWS] = int(kept.size - np.count_nonzero(kept))
        beams = beams.select(kept)
    return beams, counts


def servo_angles(angle_times, angle_values, times, lag, max_gap):
    """(angles, ok): the servo angle at each beam time t − lag, interpolated between the samples around it
    and never extrapolated (timing.interpolate_angles)."""
    return timing.interpolate_angles(angle_times, angle_values, np.asarray(times) - lag, max_gap)


def project(mount, beams, angles, poses=None):
    """Points (N×3) of ``beams`` at servo ``angles``: in the sweep base frame, or moved by ``poses`` (a
    poses.Poses, one per beam: the sweep base frame's pose in the fixed frame at each beam's time)."""
    points = mount.project(beams.ranges, beams.bearings, angles)
    # The points are this call's own temporary: the poses move them in place.
    return points if poses is None else poses.apply(points, overwrite=True)
