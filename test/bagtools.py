"""Small recordings written by the tests themselves, with an analytic truth.

The scene is one wall, the plane x = WALL_X in the sweep base frame, seen by a perpendicular mount
(perpendicular: x = r·cos a·cos φ). With the right pairing of beams and angles every point lies on the wall,
so any timing mistake shows as spread in x.

``scene="box"`` instead: the inside of an axis-aligned box that is not centred on the sweep
(truth_rays.BoxRoom), seen by any rig (``rig``: configuration keys), its ranges cast with truth_rays'
independent formula. Cosine is even, so the wall alone cannot show a flipped servo direction or bearing
sign; the box's walls at different distances on every side show it in x, y and z.
"""
import math

import numpy as np
import rosbag
import rospy
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float32, Float64, UInt16
from truth_rays import BoxRoom, TruthRig

from lidar_sweep.msg import ServoAngle

WALL_X = 2.0
T0 = 1700000000.0
BOX = BoxRoom()


def truth_rig(rig=None):
    """The TruthRig of configuration keys ``rig`` (degrees as in the keys; only the geometric ones)."""
    rig = dict(rig or {})
    return TruthRig(rig.get("mount", "perpendicular"), axis=rig.get("servo_axis"),
                    direction=rig.get("servo_direction", 1), zero=math.radians(rig.get("servo_zero", 0.0)),
                    rpy=[math.radians(v) for v in rig.get("mount_rpy", (0.0, 0.0, 0.0))],
                    offset=rig.get("mount_xyz", (0.0, 0.0, 0.0)))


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
                   seed=0, angles_until=None, extra=None, compression="none", scene="wall", rig=None,
                   angle_units="deg", wiggle=None, hold_from=None, receive_delay=None, ranges_of=None):
    """Write a sweep recording of the wall (or of the box, ``scene="box"``, seen by the rig of configuration
    keys ``rig``). ``angle_type``: servo (ServoAngle, rad), uint16 (degrees 0–180, 90 at the centre,
    unstamped), float32 / float64 (unstamped, in ``angle_units`` deg or rad). ``angles_until``: stop the angles
    there (seconds after the start). ``wiggle``: (amplitude_deg, hz) of a sinusoid added to the sweep (the
    servo jerking back and forth on its way). ``hold_from``: the servo stops there (seconds after the start)
    and stays. ``receive_delay(t_start)``: seconds after its end a scan is received (default 1 ms; more makes
    scans arrive out of order). ``extra(bag)`` may write more messages. ``ranges_of(bearings, phi, times)``
    replaces the scene's ranges (a rig that moves). Returns the number of scans."""
    if scene not in ("wall", "box"):
        raise ValueError(scene)
    truth = truth_rig(rig) if scene == "box" else None

    def angle_at(t):
        if hold_from is not None:
            t = np.minimum(t, T0 + hold_from)
        angle = servo_angle(t)
        if wiggle is not None:
            angle = angle + math.radians(wiggle[0]) * np.sin(2 * math.pi * wiggle[1] * (np.asarray(t) - T0))
        return angle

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
                value = float(angle_at(t))
                if angle_type == "servo":
                    msg = ServoAngle()
                    msg.header.stamp = rospy.Time.from_sec(t)
                    msg.angle = value
                elif angle_type == "uint16":
                    msg = UInt16(int(round(math.degrees(value) + 90)))
                else:
                    number = math.degrees(value) if angle_units == "deg" else float(value)
                    msg = Float32(number) if angle_type == "float32" else Float64(number)
                bag.write("/servo/angle", msg, rospy.Time.from_sec(t + 0.002))
            else:
                first, scan_time, count = data
                times = first + np.arange(count) * scan_time / (count - 1)
                bearings = np.arange(count) * 2 * math.pi / (count - 1)
                phi = angle_at(times - lag)
                if ranges_of is not None:
                    ranges = ranges_of(bearings, phi, times)
                elif truth is None:
                    ranges = wall_ranges(bearings, phi)
                else:
                    ranges = BOX.ranges(*truth.rays(bearings, phi))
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
                delay = 0.001 if receive_delay is None else receive_delay(first - T0)
                bag.write("/scan", scan, rospy.Time.from_sec(first + scan_time + delay))
        if extra is not None:
            extra(bag)
    return scans
