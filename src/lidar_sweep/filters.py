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


def voxel_groups(points, voxel_size):
    """Group points by voxel: returns (inverse, count), where ``inverse[i]`` is point i's voxel number in
    0 … count−1 (voxels numbered by first occurrence order is not promised)."""
    keys = np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    if np.prod(span.astype(np.float64)) < 2.0 ** 62:
        # One int64 per voxel sorts far faster than rows of three.
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        _, inverse = np.unique(flat, return_inverse=True)
    else:
        _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    return inverse, int(inverse.max()) + 1 if inverse.size else 0


def voxel_downsample(points, voxel_size, intensity=None, times=None):
    """One point per occupied voxel of edge ``voxel_size``: the centroid of its points, their mean
    intensity and their earliest time. Returns (points, intensity, times) (None stays None)."""
    points = np.asarray(points, dtype=np.float64)
    if voxel_size <= 0 or len(points) == 0:
        return points, intensity, times
    inverse, count = voxel_groups(points, voxel_size)
    members = np.bincount(inverse, minlength=count).astype(np.float64)
    centroids = np.stack([np.bincount(inverse, points[:, k], count) for k in range(3)], axis=1)
    centroids /= members[:, None]
    if intensity is not None:
        intensity = (np.bincount(inverse, intensity, count) / members).astype(np.float32)
    if times is not None:
        earliest = np.full(count, np.inf)
        np.minimum.at(earliest, inverse, times)
        times = earliest
    return centroids, intensity, times
