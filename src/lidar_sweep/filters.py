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
    """

    _BITS = 21                       # per axis in the packed key: ±2^20 voxels (±10 km at 1 cm)

    def __init__(self, size):
        if size <= 0:
            raise ValueError("voxel size must be positive")
        self.size = float(size)
        self._keys = np.zeros(0, dtype=np.int64)
        self._sums = np.zeros((0, 3))
        self._intensity = np.zeros(0)
        self._count = np.zeros(0)
        self._earliest = np.zeros(0)

    def add(self, points, intensity, times):
        points = np.asarray(points, dtype=np.float64)
        if not len(points):
            return
        cells = np.floor(points / self.size).astype(np.int64)
        half = 1 << (self._BITS - 1)
        if cells.min() < -half or cells.max() >= half:
            raise ValueError("points more than %.0f m from the origin do not fit voxels of %g m"
                             % (half * self.size, self.size))
        cells += half
        keys = (cells[:, 0] << (2 * self._BITS)) | (cells[:, 1] << self._BITS) | cells[:, 2]
        keys = np.concatenate([self._keys, keys])
        unique, inverse = np.unique(keys, return_inverse=True)
        inverse = inverse.reshape(-1)
        count = unique.size

        def reduce(previous, new, weights=None):
            return np.bincount(inverse, np.concatenate([previous, new if weights is None else weights]), count)

        self._sums = np.stack([reduce(self._sums[:, k], points[:, k]) for k in range(3)], axis=1)
        self._intensity = reduce(self._intensity, np.asarray(intensity, dtype=np.float64))
        self._count = reduce(self._count, np.ones(len(points)))
        earliest = np.full(count, np.inf)
        np.minimum.at(earliest, inverse, np.concatenate([self._earliest, np.asarray(times, dtype=np.float64)]))
        self._earliest = earliest
        self._keys = unique

    @property
    def occupied(self):
        return int(self._keys.size)

    def result(self):
        """(centroids N×3, mean intensity (float32), earliest time) of every occupied voxel."""
        return (self._sums / self._count[:, None], (self._intensity / self._count).astype(np.float32),
                self._earliest.copy())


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
