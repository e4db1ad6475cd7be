"""A ground truth for the tests that shares no code with the package: DESIGN.md's Geometry written out again.

    p = R(u, d·φ + φ0) · (R_m · (r cos a, r sin a, 0) + t_m),   R_m = R_rpy · R_preset

R_rpy = Rz(yaw)·Ry(pitch)·Rx(roll) ("roll-pitch-yaw applied after the preset's R_m", fixed axes as in tf).
Presets: perpendicular u = +z, R_preset = +90° about x; parallel u = +x, R_preset = I. The rotation about the
servo axis is done with unit quaternions here (the package uses Rodrigues' matrix), and the elementary rotations
are typed out, so a convention error in lidar_sweep.geometry cannot cancel against itself. Nothing here imports
lidar_sweep. Also: an axis-aligned box room cast exactly, for recordings whose truth is known in x, y and z.
"""
import math

import numpy as np

PRESETS = {
    # name: (servo axis u, R_preset as rows)
    "perpendicular": ((0.0, 0.0, 1.0), ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))),
    "parallel": ((1.0, 0.0, 0.0), ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))),
}


def rot_x(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def laser_rotation(preset, rpy=(0.0, 0.0, 0.0)):
    """R_m: the preset's rotation, then roll, pitch, yaw (radians) about the fixed x, y, z axes."""
    roll, pitch, yaw = rpy
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll) @ np.array(PRESETS[preset][1])


def quaternion_rotate(axis, angles, vectors):
    """Rotate each row of ``vectors`` by the matching entry of ``angles`` about the unit ``axis``: v' = q v q*."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    half = 0.5 * np.asarray(angles, dtype=np.float64)
    w = np.cos(half)[:, None]
    q = np.sin(half)[:, None] * axis                  # vector part
    v = np.asarray(vectors, dtype=np.float64)
    # q v q* = v + 2w (q × v) + 2 q × (q × v)
    qxv = np.cross(q, v)
    return v + 2.0 * w * qxv + 2.0 * np.cross(q, qxv)


class TruthRig:
    """The rig as DESIGN.md states it. Angles in radians, lengths in metres."""

    def __init__(self, preset="perpendicular", axis=None, direction=1, zero=0.0, rpy=(0.0, 0.0, 0.0),
                 offset=(0.0, 0.0, 0.0)):
        self.axis = np.asarray(PRESETS[preset][0] if axis is None else axis, dtype=np.float64)
        self.axis = self.axis / np.linalg.norm(self.axis)
        self.direction, self.zero = direction, zero
        self.rotation = laser_rotation(preset, rpy)
        self.offset = np.asarray(offset, dtype=np.float64)

    def rays(self, bearings, servo_angles):
        """(origins, unit directions), N×3 each, of beams at ``bearings`` with the shaft at ``servo_angles``."""
        bearings = np.asarray(bearings, dtype=np.float64)
        theta = self.direction * np.asarray(servo_angles, dtype=np.float64) + self.zero
        in_plane = np.stack([np.cos(bearings), np.sin(bearings), np.zeros_like(bearings)], axis=1)
        directions = quaternion_rotate(self.axis, theta, in_plane @ self.rotation.T)
        origins = quaternion_rotate(self.axis, theta, np.tile(self.offset, (bearings.size, 1)))
        return origins, directions

    def points(self, ranges, bearings, servo_angles):
        origins, directions = self.rays(bearings, servo_angles)
        return origins + np.asarray(ranges, dtype=np.float64)[:, None] * directions


class BoxRoom:
    """The inside of an axis-aligned box, deliberately not centred on the sweep (so signs show)."""

    def __init__(self, low=(-1.3, -2.4, -0.45), high=(2.0, 1.1, 1.7)):
        self.low, self.high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)

    def ranges(self, origins, directions):
        """Distance along each ray from inside the box to its wall (the nearest exit), exactly."""
        with np.errstate(divide="ignore", invalid="ignore"):
            to_high = (self.high - origins) / directions
            to_low = (self.low - origins) / directions
        exits = np.where(directions > 0, to_high, np.where(directions < 0, to_low, np.inf))
        return np.min(exits, axis=1)

    def distance(self, points):
        """Each point's distance to the nearest of the six wall planes, within the wall's extent (N,)."""
        p = np.asarray(points, dtype=np.float64)
        clipped = np.clip(p, self.low, self.high)
        outside = np.linalg.norm(p - clipped, axis=1)
        inside = np.min(np.concatenate([p - self.low, self.high - p], axis=1), axis=1)
        return np.where(outside > 0, outside, np.abs(inside))

    def faces(self, points, tolerance):
        """Counts of points within ``tolerance`` of each face: (-x, +x, -y, +y, -z, +z)."""
        p = np.asarray(points, dtype=np.float64)
        return [int(np.sum(np.abs(p[:, axis] - bound[axis]) < tolerance))
                for axis in range(3) for bound in (self.low, self.high)]
