"""Small recordings written by the tests themselves, with an analytic truth.

The scene is one wall, the plane x = WALL_X in the sweep base frame, seen by a perpendicular mount
(perpendicular: x = r·cos a·cos φ). With the right pairing of beams and angles every point lies on the wall,
so any timing mistake shows as spread in x.
"""
import math

import numpy as np
import rosbag
import rospy
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float32, UInt16

from lidar_sweep.msg import ServoAngle

WALL_X = 2.0
T0 = 1700000000.0


def servo_angle(t, speed_deg=30.0, limit_deg=60.0):
    """Triangle sweep ±limit at speed, starting at 0 rising (radians)."""
    period = 4 * limit_deg / speed_deg
    return math.radians(limit_deg) * (2 / math.pi) * np.arcsin(np.sin(2 * math.pi * (t - T0) / period))


def wall_ranges(bearings, phi):
    with np.errstate(divide="ignore"):
        denominator = np.cos(bearings) * np.cos(phi)
        ranges = np.where(denominator > 0.2, WALL_X / denominator, np.nan)
    return ranges


def write_wall_bag(path, duration=20.0, lag=0.0, scan_stamp="end", angle_type="servo", angle_rate=50.0,
                   seed=0, angles_until=None, extra=None, compression="none", ranges_of=None):
    """Write a sweep recording of the wall. ``angle_type``: servo (ServoAngle, rad), uint16 (degrees 0–180,
    90 at the centre, unstamped), float32 (degrees, unstamped). ``angles_until``: stop the angles there
    (seconds after the start). ``extra(bag)`` may write more messages. ``ranges_of(bearings, phi, times)``
    replaces the wall's ranges (a rig that moves). Returns the number of scans."""
    rng = np.random.default_rng(seed)
    events = []
    for k in range(int(duration * angle_rate)):
        t = T0 + k / angle_rate
        if angles_until is None or t - T0 <= angles_until:
            events.append((t, "angle", None))
    t_start = T0 + 0.03
    scans = 0
    while t_start + 0.1 < T0 + duration:
        scan_time = 0.1 + rng.uniform(-0.002, 0.002)
        events.append((t_start + scan_time, "scan", (t_start, scan_time, int(rng.integers(447, 462)))))
        t_start += scan_time
        scans += 1
    events.sort(key=lambda e: e[0])
    with rosbag.Bag(path, "w", compression=compression) as bag:
        for t, kind, data in events:
            if kind == "angle":
                value = servo_angle(t)
                if angle_type == "servo":
                    msg = ServoAngle()
                    msg.header.stamp = rospy.Time.from_sec(t)
                    msg.angle = value
                elif angle_type == "uint16":
                    msg = UInt16(int(round(math.degrees(value) + 90)))
                else:
                    msg = Float32(math.degrees(value))
                bag.write("/servo/angle", msg, rospy.Time.from_sec(t + 0.002))
            else:
                first, scan_time, count = data
                times = first + np.arange(count) * scan_time / (count - 1)
                bearings = np.arange(count) * 2 * math.pi / (count - 1)
                phi = servo_angle(times - lag)
                ranges = wall_ranges(bearings, phi) if ranges_of is None else ranges_of(bearings, phi, times)
                scan = LaserScan()
                scan.header.stamp = rospy.Time.from_sec(first + scan_time if scan_stamp == "end" else first)
                scan.header.frame_id = "laser"
                scan.angle_min, scan.angle_max = 0.0, 2 * math.pi
                scan.angle_increment = 2 * math.pi / (count - 1)
                scan.time_increment = scan_time / (count - 1)
                scan.scan_time = scan_time
                scan.range_min, scan.range_max = 0.02, 12.0
                scan.ranges = ranges.astype(np.float32)
                scan.intensities = np.full(count, 100.0, dtype=np.float32)
                bag.write("/scan", scan, rospy.Time.from_sec(first + scan_time + 0.001))
        if extra is not None:
            extra(bag)
    return scans
