"""msgpath: field paths and angle sources on decoded messages (rosbags' types)."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from lidar_sweep import msgpath
from lidar_sweep.rosbags_io import Decoder


@pytest.fixture(scope="module")
def decoder():
    return Decoder(False)


def test_parse_and_format_paths():
    assert msgpath.parse_path("position[0]") == ("position", 0)
    assert msgpath.parse_path(" servo.current_pos ") == ("servo", "current_pos")
    assert msgpath.parse_path("a[1][2].b") == ("a", 1, 2, "b")
    assert msgpath.format_path(("a", 1, 2, "b")) == "a[1][2].b"
    for bad in ("", "a..b", "a[x]", "1a", "a[0"):
        with pytest.raises(msgpath.PathError):
            msgpath.parse_path(bad)


def test_resolve_and_stamps():
    message = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=5, nanosec=250000000)),
                              position=np.array([0.5, -1.0]))
    assert msgpath.resolve(message, ("position", 1)) == -1.0
    with pytest.raises(LookupError):
        msgpath.resolve(message, ("position", 5))
    assert msgpath.header_stamp(message) == 5.25
    zero = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0)))
    assert msgpath.header_stamp(zero) is None and msgpath.header_stamp(SimpleNamespace()) is None


def test_angle_sources_by_type(decoder):
    fields = decoder.fields
    assert msgpath.angle_source(fields, "std_msgs/Int64").units == "deg"
    assert not msgpath.angle_source(fields, "std_msgs/UInt8").stamped
    source = msgpath.angle_source(fields, "sensor_msgs/JointState", joint="tilt")
    state = SimpleNamespace(name=["pan", "tilt"], position=np.array([1.0, 0.25]))
    assert source.value(state) == 0.25 and source.stamped
    assert source.value(SimpleNamespace(name=["pan"], position=np.array([1.0]))) is None
    with pytest.raises(msgpath.PathError, match="its joints: pan, tilt"):
        msgpath.angle_source(fields, "sensor_msgs/JointState", joint_names=lambda: ["tilt", "pan"])
    with pytest.raises(msgpath.PathError, match="numeric fields of geometry_msgs/Vector3 for --angle-field: x, y, z"):
        msgpath.angle_source(fields, "geometry_msgs/Vector3")
    field = msgpath.angle_source(fields, "geometry_msgs/Vector3Stamped", field="vector.z")
    assert field.stamped and field.label == "geometry_msgs/Vector3Stamped field vector.z"
    with pytest.raises(msgpath.PathError, match="is not a number"):
        msgpath.angle_source(fields, "sensor_msgs/JointState", field="name[0]")


def test_scan_source(decoder):
    assert msgpath.scan_source(decoder.fields, "sensor_msgs/LaserScan") == ()
    with pytest.raises(msgpath.PathError, match="not sensor_msgs/LaserScan"):
        msgpath.scan_source(decoder.fields, "std_msgs/Float32")


def test_quaternion_angles_take_the_twist_about_the_axis():
    angles = np.radians([-170.0, -30.0, 0.0, 45.0, 179.0])
    q = np.stack([np.zeros(5), np.zeros(5), np.sin(angles / 2), np.cos(angles / 2)], axis=1)
    np.testing.assert_allclose(msgpath.quaternion_angles(q, (0, 0, 1)), angles, atol=1e-12)
    np.testing.assert_allclose(msgpath.quaternion_angles(-q, (0, 0, 2)), angles, atol=1e-12)   # q and −q alike
    # A small tilt about x on top does not change the angle about z much (swing-twist).
    tilt = math.radians(2.0)
    qx = np.array([math.sin(tilt / 2), 0.0, 0.0, math.cos(tilt / 2)])
    from lidar_sweep.poses import quaternion_multiply
    tilted = quaternion_multiply(np.tile(qx, (5, 1)), q)
    np.testing.assert_allclose(msgpath.quaternion_angles(tilted, (0, 0, 1)), angles, atol=math.radians(0.1))
