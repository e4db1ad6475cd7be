"""The mount model: where a beam of the swept 2D laser lands in the sweep base frame (DESIGN.md, Geometry).

    p = R(u, d·φ + φ0) · (R_m · (r cos a, r sin a, 0) + t_m)

φ is the servo angle for the beam (already interpolated at t − lag by the timing module). Everything here is
vectorised over beams; nothing knows about ROS.
"""
import math
from typing import NamedTuple, Sequence

import numpy as np

PRESETS = ("perpendicular", "parallel")


def rotation_about_axis(axis, angle):
    """3×3 rotation matrix of ``angle`` radians about the unit vector ``axis`` (right-hand rule)."""
    u = np.asarray(axis, dtype=np.float64)
    c, s = math.cos(angle), math.sin(angle)
    ux = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return c * np.eye(3) + s * ux + (1.0 - c) * np.outer(u, u)


def rpy_matrix(roll, pitch, yaw):
    """Rotation for fixed-axis roll, pitch, yaw in radians (R = Rz(yaw)·Ry(pitch)·Rx(roll), as in tf)."""
    return (rotation_about_axis((0, 0, 1), yaw) @ rotation_about_axis((0, 1, 0), pitch)
            @ rotation_about_axis((1, 0, 0), roll))


class Mount(NamedTuple):
    """The rig's geometry. Angles in radians, lengths in metres.

    axis: u, the servo axis (unit vector) in the sweep base frame.
    direction: d = ±1, the sign relating the reported servo angle to the rotation about u.
    zero: φ0, added after the direction.
    rotation: R_m, the laser frame's orientation relative to the servo axis at φ = 0.
    offset: t_m, the laser origin relative to the servo axis at φ = 0.
    """
    axis: np.ndarray
    direction: int
    zero: float
    rotation: np.ndarray
    offset: np.ndarray

    @classmethod
    def preset(cls, name, axis=None, direction=1, zero=0.0, rpy=(0.0, 0.0, 0.0),
               offset=(0.0, 0.0, 0.0)):
        """A mount from a preset name with optional overrides (``rpy`` is applied after the preset's R_m)."""
        if name == "perpendicular":
            preset_axis, preset_rotation = (0.0, 0.0, 1.0), rotation_about_axis((1, 0, 0), math.pi / 2)
        elif name == "parallel":
            preset_axis, preset_rotation = (1.0, 0.0, 0.0), np.eye(3)
        else:
            raise ValueError("mount must be one of %s, not %r" % ("|".join(PRESETS), name))
        u = np.asarray(preset_axis if axis is None else axis, dtype=np.float64)
        norm = float(np.linalg.norm(u))
        if u.shape != (3,) or not np.isfinite(norm) or norm < 1e-9:
            raise ValueError("servo_axis must be a non-zero [x, y, z] vector, not %r" % (axis,))
        if direction not in (1, -1):
            raise ValueError("servo_direction must be 1 or -1, not %r" % (direction,))
        return cls(axis=u / norm, direction=int(direction), zero=float(zero),
                   rotation=rpy_matrix(*rpy) @ preset_rotation,
                   offset=np.asarray(offset, dtype=np.float64).reshape(3))

    def shaft_rotation(self, servo_angle):
        """Rotation matrix of the sweep at one servo angle φ (radians)."""
        return rotation_about_axis(self.axis, self.direction * servo_angle + self.zero)

    def laser_pose(self, servo_angle):
        """(R, t): the laser frame's orientation and origin in the sweep base frame at servo angle φ."""
        shaft = self.shaft_rotation(servo_angle)
        return shaft @ self.rotation, shaft @ self.offset

    def rays(self, bearings, servo_angles):
        """Origins and unit directions (N×3 each) of beams at ``bearings`` swept to ``servo_angles``."""
        bearings = np.asarray(bearings, dtype=np.float64)
        unit = np.zeros((bearings.size, 3))
        unit[:, 0] = np.cos(bearings)
        unit[:, 1] = np.sin(bearings)
        zeros = np.zeros((bearings.size, 3))
        return (self._sweep(zeros + self.offset, servo_angles),
                self._sweep(unit @ self.rotation.T, servo_angles))

    def project(self, ranges, bearings, servo_angles):
        """Points (N×3, float64) of beams with ``ranges`` at ``bearings`` when the servo is at ``servo_angles``.

        Every input is a 1-D array of the same length (one entry a beam); invalid ranges must be filtered
        out before, this only does the geometry.
        """
        ranges = np.asarray(ranges, dtype=np.float64)
        bearings = np.asarray(bearings, dtype=np.float64)
        in_laser = np.empty((ranges.size, 3))
        in_laser[:, 0] = ranges * np.cos(bearings)
        in_laser[:, 1] = ranges * np.sin(bearings)
        in_laser[:, 2] = 0.0
        return self._sweep(in_laser @ self.rotation.T + self.offset, servo_angles)

    def _sweep(self, q, servo_angles):
        """Rotate each row of q about the servo axis by d·φ + φ0 (Rodrigues' formula, vectorised)."""
        theta = self.direction * np.asarray(servo_angles, dtype=np.float64) + self.zero
        c = np.cos(theta)[:, None]
        s = np.sin(theta)[:, None]
        u = self.axis
        along = (q @ u)[:, None] * u
        return q * c + np.cross(u, q) * s + along * (1.0 - c)


def mount_from_config(config):
    """The Mount described by a validated configuration (see lidar_sweep.config)."""
    return Mount.preset(config["mount"], axis=config.get("servo_axis"), direction=config["servo_direction"],
                        zero=math.radians(config["servo_zero"]),
                        rpy=[math.radians(v) for v in config["mount_rpy"]], offset=config["mount_xyz"])


def bearings_of(angle_min, angle_increment, count):
    """Beam bearings a_i = angle_min + i·angle_increment of one scan."""
    return angle_min + angle_increment * np.arange(count, dtype=np.float64)


__all__: Sequence[str] = ("Mount", "mount_from_config", "rotation_about_axis", "rpy_matrix", "bearings_of",
                          "PRESETS")
