"""Beam and point filters: which ranges make points, which bearings to keep, voxel downsampling."""
import numpy as np


def valid_ranges(ranges, range_min, range_max):
    """True where a range makes a point: finite, non-zero and inside [range_min, range_max].

    NaN (no return), inf and the LD19's 0.0 readings never become points (never a point at the origin).
    """
    ranges = np.asarray(ranges)
    with np.errstate(invalid="ignore"):
        return np.isfinite(ranges) & (ranges > 0) & (ranges >= range_min) & (ranges <= range_max)


def bearing_mask(bearings, windows_deg):
    """True where a bearing (radians) lies in one of the windows [from_deg, to_deg] to keep.

    Windows wrap around the circle (a window [170, 190] keeps the beams behind the laser), so a bearing of
    −170° and one of 190° are the same. No windows keeps every bearing.
    """
    bearings = np.asarray(bearings, dtype=np.float64)
    if not len(windows_deg):
        return np.ones(bearings.shape, dtype=bool)
    degrees = np.degrees(bearings)
    keep = np.zeros(bearings.shape, dtype=bool)
    for low, high in windows_deg:
        if high - low >= 360.0:
            keep[:] = True
        else:
            keep |= np.mod(degrees - low, 360.0) <= (high - low)
    return keep


class VoxelGrid:
    """Voxel downsampling that can be fed in parts (one sweep pass at a time), keeping per occupied voxel
    only the sums it needs: the memory is that of the output cloud, not of everything fed.

    Each voxel of edge ``size`` yields the centroid of its points, their mean intensity and their earliest
    time.

    The voxels are kept as a few runs sorted by key, each key in exactly one run (a log-structured merge):
    a part costs a sort of its own points, a binary search of its voxels in each run, and, amortised, a
    few merges of runs (``_FANOUT`` runs of one level make one of the next), so the cost per point stays
    near constant however large the map grows, where one sorted array re-sorted with every part costs the
    whole map each time.
    """

    _BITS = 21                       # per axis in the packed key: ±2^20 voxels (±10 km at 1 cm)
    _FANOUT = 4

    def __init__(self, size):
        if size <= 0:
            raise ValueError("voxel size must be positive")
        self.size = float(size)
        self._runs = []              # _VoxelRun objects, oldest (highest level) first

    def _keys(self, points):
        cells = np.floor(points / self.size).astype(np.int64)
        half = 1 << (self._BITS - 1)
        if cells.min() < -half or cells.max() >= half:
            raise ValueError("points more than %.0f m from the origin do not fit voxels of %g m"
                             % (half * self.size, self.size))
        cells += half
        return (cells[:, 0] << (2 * self._BITS)) | (cells[:, 1] << self._BITS) | cells[:, 2]

    def add(self, points, intensity, times):
        points = np.asarray(points, dtype=np.float64)
        if not len(points):
            return
        part = _VoxelRun.reduce(self._keys(points), points, np.asarray(intensity, dtype=np.float64),
                                np.asarray(times, dtype=np.float64))
        # Voxels already in a run take the part's sums there; the rest make a new run.
        new = np.ones(part.keys.size, dtype=bool)
        for run in self._runs:
            run.absorb(part, new)
        if new.any():
            self._runs.append(part if new.all() else part.subset(new))
        runs = self._runs
        while len(runs) >= self._FANOUT and len({run.level for run in runs[-self._FANOUT:]}) == 1:
            runs[-self._FANOUT:] = [_VoxelRun.merge(runs[-self._FANOUT:])]

    @property
    def occupied(self):
        return int(sum(run.keys.size for run in self._runs))

    def result(self):
        """(centroids N×3, mean intensity (float32), earliest time) of every occupied voxel, in key order."""
        if len(self._runs) > 1:
            self._runs = [_VoxelRun.merge(self._runs)]
        if not self._runs:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.float32), np.zeros(0)
        values = self._runs[0].values
        count = values[:, _COUNT]
        return (values[:, _SUMS] / count[:, None], (values[:, _INTENSITY] / count).astype(np.float32),
                values[:, _EARLIEST].copy())


# Columns of a _VoxelRun's values: one array, so that merging runs moves two arrays, not five.
_SUMS, _INTENSITY, _COUNT, _EARLIEST = slice(0, 3), 3, 4, 5


class _VoxelRun:
    """Voxels sorted by key, with per voxel the sums of points (x, y, z) and intensities, the count of
    points and the earliest time (columns of ``values``); ``level``: how many merges made it."""

    __slots__ = ("keys", "values", "level")

    def __init__(self, keys, values, level=0):
        self.keys, self.values, self.level = keys, values, level

    @classmethod
    def reduce(cls, keys, points, intensity, times):
        """The voxels of one part: its points grouped by key (a stable sort keeps each voxel's points in the
        order fed, so each sum adds them in that order)."""
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        starts = np.flatnonzero(np.concatenate(([True], keys[1:] != keys[:-1])))
        values = np.empty((starts.size, 6))
        values[:, _SUMS] = np.add.reduceat(np.take(points, order, axis=0), starts, axis=0)
        values[:, _INTENSITY] = np.add.reduceat(intensity[order], starts)
        values[:, _COUNT] = np.diff(np.append(starts, keys.size))
        values[:, _EARLIEST] = np.minimum.reduceat(times[order], starts)
        return cls(keys[starts], values)

    def absorb(self, part, pending):
        """Add into this run the voxels of ``part`` still ``pending`` that it holds, and clear them there."""
        if not self.keys.size:
            return
        at = np.minimum(np.searchsorted(self.keys, part.keys), self.keys.size - 1)
        held = pending & (self.keys[at] == part.keys)
        if not held.any():
            return
        at = at[held]                 # distinct, as the part's keys are
        mine, theirs = np.take(self.values, at, axis=0), np.compress(held, part.values, axis=0)
        mine[:, :_COUNT + 1] += theirs[:, :_COUNT + 1]
        np.minimum(mine[:, _EARLIEST], theirs[:, _EARLIEST], out=mine[:, _EARLIEST])
        self.values[at] = mine
        pending &= ~held

    def subset(self, mask):
        return _VoxelRun(self.keys[mask], np.compress(mask, self.values, axis=0), self.level)

    @staticmethod
    def merge(runs):
        """One run of the voxels of runs with no key in common (a stable sort of sorted runs merges them)."""
        keys = np.concatenate([run.keys for run in runs])
        order = np.argsort(keys, kind="stable")
        # np.take, not values[order]: fancy indexing of rows is many times slower.
        return _VoxelRun(keys[order], np.take(np.concatenate([run.values for run in runs]), order, axis=0),
                         max(run.level for run in runs) + 1)


def voxel_downsample(points, voxel_size, intensity=None, times=None):
    """One point per occupied voxel of edge ``voxel_size`` (see VoxelGrid). Returns (points, intensity,
    times); a voxel size of 0 returns the input unchanged."""
    points = np.asarray(points, dtype=np.float64)
    if voxel_size <= 0 or len(points) == 0:
        return points, intensity, times
    grid = VoxelGrid(voxel_size)
    grid.add(points, np.zeros(len(points)) if intensity is None else intensity,
             np.zeros(len(points)) if times is None else times)
    centroids, mean_intensity, earliest = grid.result()
    return centroids, None if intensity is None else mean_intensity, None if times is None else earliest
