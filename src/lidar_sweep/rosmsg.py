"""Conversions between the core's arrays and ROS messages (the only core-side module that imports ROS
message classes). PointCloud2 is built straight from the structured NumPy array: no per-point packing."""
import math

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from lidar_sweep import plausibility
from lidar_sweep.cloud import FIELDS, POINT_DTYPE, Cloud
from lidar_sweep.timing import ScanBatch

_POINT_FIELDS = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                 for i, name in enumerate(FIELDS)]


def to_ros_time(seconds):
    """rospy.Time of a float seconds value, rounded to the nanosecond."""
    import rospy
    nanoseconds = int(round(seconds * 1e9))
    return rospy.Time(nanoseconds // 1000000000, nanoseconds % 1000000000)


def cloud_to_msg(cloud, seq=0):
    """PointCloud2 (fields x, y, z, intensity, t as float32; stamp = the first point's time)."""
    msg = PointCloud2()
    msg.header.seq = seq
    msg.header.stamp = to_ros_time(cloud.stamp)
    msg.header.frame_id = cloud.frame_id
    msg.height = 1
    msg.width = cloud.size
    msg.fields = _POINT_FIELDS
    msg.is_bigendian = False
    msg.point_step = POINT_DTYPE.itemsize
    msg.row_step = POINT_DTYPE.itemsize * cloud.size
    # Dense means no invalid point: say so only when it holds (a consumer may skip its own NaN checks).
    msg.is_dense = bool(np.isfinite(cloud.points).all())
    msg.data = cloud.structured().tobytes()
    return msg


def transform_to_msg(stamp, parent, child, translation, rotation, seq=0):
    """geometry_msgs/TransformStamped from ``parent`` to ``child`` at ``stamp`` (s): ``translation`` (x, y, z)
    and ``rotation`` a unit quaternion (x, y, z, w)."""
    from geometry_msgs.msg import TransformStamped
    msg = TransformStamped()
    msg.header.seq = seq
    msg.header.stamp = to_ros_time(stamp)
    msg.header.frame_id, msg.child_frame_id = parent, child
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (
        float(v) for v in translation)
    msg.transform.rotation.x, msg.transform.rotation.y, msg.transform.rotation.z, msg.transform.rotation.w = (
        float(v) for v in rotation)
    return msg


def planar_transform_to_msg(stamp, parent, child, x, y, z, yaw, seq=0):
    """transform_to_msg of a planar pose (yaw about z, radians): the simulated robot's odometry and mount."""
    return transform_to_msg(stamp, parent, child, (x, y, z), (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)),
                            seq)


def obstacle_scan_to_msg(ranges, geometry, stamp, frame_id, scan_time=0.0):
    """The LaserScan of sweep/obstacle_scan: ``ranges`` per bin of an obstacle.ObstacleScanGeometry, about
    ``frame_id`` as it is at ``stamp`` (s)."""
    from sensor_msgs.msg import LaserScan
    msg = LaserScan()
    msg.header.stamp = to_ros_time(stamp)
    msg.header.frame_id = frame_id
    msg.angle_min = geometry.angle_min
    msg.angle_max = geometry.angle_max
    msg.angle_increment = geometry.angle_increment
    msg.time_increment = 0.0
    msg.scan_time = scan_time
    msg.range_min = geometry.range_min
    msg.range_max = geometry.range_max
    msg.ranges = np.asarray(ranges, dtype=np.float32).tolist()
    return msg


def msg_to_cloud(msg):
    """A Cloud from a PointCloud2 with float32 fields x, y, z, intensity, t (as cloud_to_msg writes)."""
    names = [f.name for f in msg.fields]
    if any(n not in names for n in FIELDS):
        raise ValueError("PointCloud2 lacks fields %s" % [n for n in FIELDS if n not in names])
    dtype = np.dtype({"names": [f.name for f in msg.fields if f.name in FIELDS],
                      "formats": ["<f4"] * len(FIELDS),
                      "offsets": [f.offset for f in msg.fields if f.name in FIELDS],
                      "itemsize": msg.point_step})
    rows = np.frombuffer(msg.data, dtype=dtype, count=msg.width * msg.height)
    points = np.stack([rows["x"], rows["y"], rows["z"]], axis=1).astype(np.float64)
    return Cloud(points, rows["intensity"].copy(), msg.header.stamp.to_sec() + rows["t"].astype(np.float64),
                 msg.header.frame_id)


def batch_from_scan(scan):
    """A one-scan ScanBatch straight from a LaserScan's fields (the live node's path), or a reason string
    when the scan cannot be used (lidar_sweep.plausibility names implausible header fields)."""
    count = len(scan.ranges)
    if count == 0:
        return plausibility.NO_BEAMS
    if count > plausibility.MAX_BEAMS:
        return plausibility.TOO_MANY_BEAMS
    if len(scan.intensities) not in (0, count):
        return plausibility.LENGTH_MISMATCH
    ranges = np.asarray(scan.ranges, dtype=np.float32)
    intensities = (np.asarray(scan.intensities, dtype=np.float32) if len(scan.intensities)
                   else np.zeros(count, dtype=np.float32))
    row = lambda v: np.array([v], dtype=np.float64)  # noqa: E731
    batch = ScanBatch(row(scan.header.stamp.to_sec()), np.array([count], dtype=np.int64), row(scan.angle_min),
                      row(scan.angle_increment), row(scan.time_increment), row(scan.scan_time), ranges,
                      intensities)
    problem = plausibility.scan_problems(batch)[0]
    return batch if problem is None else problem


def scan_data_to_msg(scan, frame_id, msg=None):
    """The LaserScan of one decoded LD19 revolution (lidar_sweep.ld19.ScanData), filled into ``msg`` when given
    (ld19_driver reuses one message: its frame_id and seq stay)."""
    if msg is None:
        from sensor_msgs.msg import LaserScan
        msg = LaserScan()
    msg.header.stamp = to_ros_time(scan.stamp)
    msg.header.frame_id = frame_id
    msg.angle_min, msg.angle_max, msg.angle_increment = scan.angle_min, scan.angle_max, scan.angle_increment
    msg.time_increment, msg.scan_time = scan.time_increment, scan.scan_time
    msg.range_min, msg.range_max = scan.range_min, scan.range_max
    msg.ranges = scan.ranges.tolist()
    msg.intensities = scan.intensities.tolist()
    return msg


# What the manufacturer's LD19 driver puts in every LaserScan (and the simulator copies).
LD19_RANGE_MIN, LD19_RANGE_MAX = 0.02, 12.0


def revolution_to_msg(revolution, seq, frame_id, scan_stamp):
    """A LaserScan of one simulated revolution (lidar_sweep.sim.SimulatedRevolution) laid out as the manufacturer's
    driver publishes it: beams 0 … 2π, stamped at the first beam (``start``) or the last (``end``); a beam
    without a return has NaN range and intensity, as in the real recording."""
    from sensor_msgs.msg import LaserScan
    count = len(revolution.ranges)
    msg = LaserScan()
    msg.header.seq = seq
    msg.header.stamp = to_ros_time(revolution.t_start if scan_stamp == "start" else revolution.t_end)
    msg.header.frame_id = frame_id
    msg.angle_min, msg.angle_max = 0.0, 2.0 * np.pi
    msg.angle_increment = 2.0 * np.pi / (count - 1)
    msg.time_increment = revolution.scan_time / (count - 1)
    msg.scan_time = revolution.scan_time
    msg.range_min, msg.range_max = LD19_RANGE_MIN, LD19_RANGE_MAX
    msg.ranges = revolution.ranges.astype(np.float32).tolist()
    msg.intensities = np.where(np.isnan(revolution.ranges), np.nan,
                               revolution.intensities).astype(np.float32).tolist()
    return msg
