"""Nearest obstacle per bearing from a 3D cloud, as pointcloud_to_laserscan does it (ROS-free).

The live node turns each sweep pass and its rolling window into a planar LaserScan on `sweep/obstacle_scan`:
for each bearing about the sweep base frame's z axis, the horizontal distance to the nearest point whose height
lies inside a band. A 2D costmap fed with it sees table tops, chair seats and hanging things that the laser's
own plane misses.
"""
import math
from typing import NamedTuple

import numpy as np


class ObstacleScanGeometry(NamedTuple):
    """The beams of the obstacle scan: beam k = 0 … bins − 1 points along angle_min + k·increment and holds
    the points whose bearing lies within half an increment of it (as a LaserScan consumer reads it)."""
    angle_min: float
    angle_increment: float
    bins: int
    range_min: float
    range_max: float

    @classmethod
    def full_circle(cls, bins=360, range_min=0.0, range_max=math.inf):
        if int(bins) < 1:
            raise ValueError("obstacle scan bins must be at least 1, not %r" % (bins,))
        return cls(-math.pi, 2.0 * math.pi / int(bins), int(bins), float(range_min), float(range_max))

    @property
    def angle_max(self):
        """Bearing of the last bin's beam (LaserScan.angle_max)."""
        return self.angle_min + (self.bins - 1) * self.angle_increment


def _bins(points, geometry):
    """(bin index, horizontal range) of the points that fall in a bin and in [range_min, range_max]."""
    x, y = points[:, 0], points[:, 1]
    ranges = np.hypot(x, y)
    with np.errstate(invalid="ignore"):
        keep = (ranges >= geometry.range_min) & (ranges <= geometry.range_max) & np.isfinite(ranges)
    ranges = ranges[keep]
    bearings = np.arctan2(y[keep], x[keep])
    # The beam nearest the bearing: beam k covers bearings within half an increment of its own.
    index = np.floor((bearings - geometry.angle_min) / geometry.angle_increment + 0.5).astype(np.int64)
    if abs(2.0 * math.pi / geometry.angle_increment - geometry.bins) < 1e-6:
        index %= geometry.bins          # a full circle: the last half-bin wraps to beam 0
    inside = (index >= 0) & (index < geometry.bins)
    return index[inside], ranges[inside]


def nearest_per_bearing(points, geometry, min_height, max_height, empty=math.nan):
    """Ranges (float32, one per beam) of the nearest point in each bearing bin whose z lies in
    [min_height, max_height] and whose horizontal range lies in [range_min, range_max]; ``empty`` where no
    such point falls in a bin.

    The default for an empty bin is NaN (REP 117: no measurement, so a costmap clears nothing there): a swept
    scanner leaves bearings between its scan planes unseen, and points outside the band (floor, ceiling) do
    not prove the band free. ``empty=inf`` gives pointcloud_to_laserscan's "nothing within range" instead.
    ``points`` N×3 in the frame the scan is about (the sweep base frame).
    """
    out = np.full(geometry.bins, empty, dtype=np.float32)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(points):
        return out
    z = points[:, 2]
    with np.errstate(invalid="ignore"):
        band = (z >= min_height) & (z <= max_height)
    if not band.any():
        return out
    index, ranges = _bins(points[band], geometry)
    if not index.size:
        return out
    # The minimum per bin: sort by range, the first occurrence of each bin is its nearest point.
    order = np.argsort(ranges, kind="stable")
    bins, first = np.unique(index[order], return_index=True)
    out[bins] = ranges[order][first]
    return out


__all__ = ("ObstacleScanGeometry", "nearest_per_bearing")
