"""The mount model against points computed by hand from DESIGN.md's formulas."""
import math

import numpy as np
import pytest

from lidar_sweep import config as configuration
from lidar_sweep.geometry import Mount, mount_from_config, rpy_matrix

R = np.array([2.0, 3.0, 1.5, 4.0])
A = np.radians([0.0, 30.0, -60.0, 135.0])
PHI = np.radians([0.0, 45.0, -20.0, 90.0])


def test_perpendicular_preset_matches_design_formula():
    points = Mount.preset("perpendicular").project(R, A, PHI)
    expected = np.c_[R * np.cos(A) * np.cos(PHI), R * np.cos(A) * np.sin(PHI), R * np.sin(A)]
    np.testing.assert_allclose(points, expected, atol=5e-6)


def test_parallel_preset_matches_design_formula():
    points = Mount.preset("parallel").project(R, A, PHI)
    expected = np.c_[R * np.cos(A), R * np.sin(A) * np.cos(PHI), R * np.sin(A) * np.sin(PHI)]
    np.testing.assert_allclose(points, expected, atol=5e-6)


def test_one_hand_computed_point_each_mount():
    # Perpendicular, beam straight ahead at 2 m, servo at +90°: the point swings to +y.
    p = Mount.preset("perpendicular").project([2.0], [0.0], [math.pi / 2])[0]
    np.testing.assert_allclose(p, [0.0, 2.0, 0.0], atol=1e-6)
    # Perpendicular, beam at +90° in the scan plane points up whatever the servo does.
    p = Mount.preset("perpendicular").project([1.0], [math.pi / 2], [0.7])[0]
    np.testing.assert_allclose(p, [0.0, 0.0, 1.0], atol=1e-6)
    # Parallel, beam to the left (+y) at 1 m, servo +90° about +x: it points up.
    p = Mount.preset("parallel").project([1.0], [math.pi / 2], [math.pi / 2])[0]
    np.testing.assert_allclose(p, [0.0, 0.0, 1.0], atol=1e-6)


def test_nodding_rig_axis_override():
    # parallel + servo_axis [0, 1, 0]: a level scanner tilted about its lateral axis.
    points = Mount.preset("parallel", axis=[0, 1, 0]).project(R, A, PHI)
    expected = np.c_[R * np.cos(A) * np.cos(PHI), R * np.sin(A), -R * np.cos(A) * np.sin(PHI)]
    np.testing.assert_allclose(points, expected, atol=5e-6)


def test_direction_and_zero_offset():
    zero = math.radians(-90)
    points = Mount.preset("perpendicular", direction=-1, zero=zero).project(R, A, PHI)
    reference = Mount.preset("perpendicular").project(R, A, -PHI + zero)
    np.testing.assert_allclose(points, reference, atol=5e-6)


def test_mount_offset_rotates_with_the_shaft():
    # A laser 5 cm in front of the axis (t_m = [0.05, 0, 0]), perpendicular mount, servo at 90°:
    # the origin of the laser is carried to +y.
    mount = Mount.preset("perpendicular", offset=[0.05, 0.0, 0.0])
    p = mount.project([0.0], [0.0], [math.pi / 2])[0]
    np.testing.assert_allclose(p, [0.0, 0.05, 0.0], atol=1e-6)
    p = mount.project([1.0], [0.0], [0.0])[0]
    np.testing.assert_allclose(p, [1.05, 0.0, 0.0], atol=1e-6)


def test_mount_rpy_applied_after_preset():
    # A 2° tilt of the beam plane (roll about the laser's x after the preset) on the parallel mount.
    roll = math.radians(2.0)
    mount = Mount.preset("parallel", rpy=(roll, 0.0, 0.0))
    np.testing.assert_allclose(mount.rotation, rpy_matrix(roll, 0, 0), atol=1e-12)
    p = mount.project([1.0], [math.pi / 2], [0.0])[0]
    np.testing.assert_allclose(p, [0.0, math.cos(roll), math.sin(roll)], atol=1e-6)
    # General case against an explicit matrix product per beam.
    mount = Mount.preset("perpendicular", axis=[0.1, 0.2, 1.0], direction=-1, zero=0.2,
                         rpy=(0.05, -0.03, 0.4), offset=(0.02, -0.01, 0.03))
    q = np.c_[R * np.cos(A), R * np.sin(A), np.zeros(4)] @ mount.rotation.T + mount.offset
    expected = np.array([mount.shaft_rotation(phi) @ row for phi, row in zip(PHI, q)])
    np.testing.assert_allclose(mount.project(R, A, PHI), expected, atol=5e-6)


def test_rays_agree_with_project():
    mount = Mount.preset("parallel", offset=(0.03, 0.0, 0.02), rpy=(0.01, 0.02, 0.03))
    origins, directions = mount.rays(A, PHI)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(origins + directions * R[:, None], mount.project(R, A, PHI), atol=5e-6)


def test_mount_from_config_uses_degrees():
    config = configuration.validate({"mount": "parallel", "servo_zero": 90.0, "mount_rpy": [0, 0, 90]})
    mount = mount_from_config(config)
    assert mount.zero == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(mount.rotation, rpy_matrix(0, 0, math.pi / 2), atol=1e-12)


@pytest.mark.parametrize("kwargs, message", [
    ({"name": "sideways"}, "mount must be one of"),
    ({"name": "parallel", "axis": [0, 0, 0]}, "servo_axis"),
    ({"name": "parallel", "direction": 2}, "servo_direction"),
])
def test_bad_mounts_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Mount.preset(**kwargs)
