"""The mount model: where a beam of the swept 2D laser lands in the sweep base frame (DESIGN.md, Geometry).

    p = R(u, d·φ + φ0) · (R_m · (r cos a, r sin a, 0) + t_m)

φ is the servo angle for the beam (already interpolated at t − lag by the timing module). Everything here is
vectorised over beams; nothing knows about ROS.
"""
import math
from typing import NamedTuple

import numpy as np

PRESETS = ("perpendicular", "parallel")
# The rows of Mount._projection_matrix: (laser-plane factor, angular factor) of each product.
_BASIS = tuple((f, g) for f in ("x", "y", "1") for g in ("1", "sin", "1-cos"))


def rotation_about_axis(axis, angle):
    """3×3 rotation matrix of ``angle`` radians about the unit vector ``axis`` (right-hand rule)."""
    u = np.asarray(axis, dtype=np.float64)
    c, s = math.cos(angle), math.sin(angle)
    ux = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return c * np.eye(3) + s * ux + (1.0 - c) * np.outer(u, u)


def rotation_from_matrix(matrix):
    """SciPy's Rotation of a 3×3 rotation matrix, for one-off conversions (quaternions, roll-pitch-yaw); not
    for per-beam work. SciPy is imported here, not with the module: the core's numbers need only NumPy."""
    from scipy.spatial.transform import Rotation
    # from_matrix since SciPy 1.4; Ubuntu 20.04 has 1.3, where it is from_dcm (removed in 1.6).
    make = getattr(Rotation, "from_matrix", None) or Rotation.from_dcm
    return make(np.asarray(matrix, dtype=np.float64))


def quaternion_from_matrix(matrix):
    """(x, y, z, w) of a rotation matrix (the live node's TF of the laser frame)."""
    return tuple(float(v) for v in rotation_from_matrix(matrix).as_quat())


class LaserTransforms:
    """The laser frame's pose in the sweep base frame at one servo angle, as plain floats: the live node's TF,
    once per angle sample. Closed form (the shaft's quaternion about u times R_m's, worked out once): a few µs,
    where the shaft's rotation matrix and a matrix-to-quaternion conversion take about 40."""

    def __init__(self, mount):
        self.axis = tuple(float(v) for v in mount.axis)
        self.direction, self.zero = int(mount.direction), float(mount.zero)
        self.offset = tuple(float(v) for v in mount.offset)
        self.mount_quaternion = quaternion_from_matrix(mount.rotation)

    def at(self, servo_angle):
        """(origin (x, y, z), rotation (x, y, z, w)) of the laser frame at servo angle φ (radians)."""
        theta = self.direction * servo_angle + self.zero
        ux, uy, uz = self.axis
        half_sin = math.sin(0.5 * theta)
        ax, ay, az, aw = ux * half_sin, uy * half_sin, uz * half_sin, math.cos(0.5 * theta)
        bx, by, bz, bw = self.mount_quaternion
        rotation = (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                    aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)
        # Rodrigues: t·cos θ + (u×t)·sin θ + u(u·t)(1 − cos θ).
        tx, ty, tz = self.offset
        c, s = math.cos(theta), math.sin(theta)
        along = (ux * tx + uy * ty + uz * tz) * (1.0 - c)
        origin = (tx * c + (uy * tz - uz * ty) * s + ux * along, ty * c + (uz * tx - ux * tz) * s + uy * along,
                  tz * c + (ux * ty - uy * tx) * s + uz * along)
        return origin, rotation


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
        theta = self.direction * np.asarray(servo_angles, dtype=np.float64) + self.zero
        # R(u, θ) = I + sin θ·K + (1 − cos θ)·K², so each coordinate of p is a fixed combination of the nine
        # products of (x, y, 1) with (1, sin θ, 1 − cos θ), x and y being the beam in the laser plane. Only
        # the products with a non-zero coefficient are formed (a preset needs four), and the trigonometry is
        # done in float32, whose error (< 1 µm at 12 m) is far below the sensor's millimetre.
        bearings32 = bearings.astype(np.float32)
        theta32 = theta.astype(np.float32)
        factors = {"x": ranges * np.cos(bearings32), "y": ranges * np.sin(bearings32)}
        sin_theta = np.sin(theta32).astype(np.float64)
        one_minus_cos = 1.0 - np.cos(theta32).astype(np.float64)
        coefficients = self._projection_matrix()
        columns = np.zeros((3, ranges.size))   # coordinate-major: each row is contiguous
        # Products and scaled products go into two reused buffers: fewer fresh arrays, the same arithmetic.
        product, scaled = np.empty(ranges.size), np.empty(ranges.size)
        for row, (factor, angular) in enumerate(_BASIS):
            used = np.abs(coefficients[row]) > 1e-12
            if not used.any():
                continue
            term = factors.get(factor)
            if angular == "sin":
                term = sin_theta if term is None else np.multiply(term, sin_theta, out=product)
            elif angular == "1-cos":
                term = one_minus_cos if term is None else np.multiply(term, one_minus_cos, out=product)
            for column in np.flatnonzero(used).tolist():
                coefficient = coefficients[row, column]
                if term is None:
                    columns[column] += coefficient
                elif coefficient == 1.0:
                    columns[column] += term
                elif coefficient == -1.0:      # a + (−1·b) is a − b exactly
                    columns[column] -= term
                else:
                    columns[column] += np.multiply(coefficient, term, out=scaled)
        return columns.T

    def _projection_matrix(self):
        """9×3 coefficients of project's basis: for each of R_m's x column, y column and t_m, the vector
        itself, K times it and K² times it (K the cross-product matrix of the axis)."""
        u = self.axis
        k = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
        rows = []
        for vector in (self.rotation[:, 0], self.rotation[:, 1], self.offset):
            rows += [vector, k @ vector, k @ (k @ vector)]
        return np.array(rows)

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
