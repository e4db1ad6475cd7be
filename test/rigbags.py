"""Recordings as other people's drivers and rigs make them, written with the rosbags writer from the rig
simulator (lidar_sweep.sim), so bag_to_cloud's points can be compared with the scene.

``write_rig_recording(path, storage, angle, ...)``: storage ros1 (a .bag), sqlite3 or mcap (rosbag2 folders);
angle one of ANGLE_SOURCES; ``layout``: how the driver lists and stamps the beams (LAYOUTS); ``device_clock``:
(offset s, drift) of the scan stamps' clock against the receive clock; ``angle_clock``: the same for the stamped
angle sources' stamps (ServoAngle, JointState, dynamixel, TF); ``zero_time_increment``: a driver that
does not time its beams; ``zero_joint_stamps``: a JointState publisher that never sets its stamp.
"""
import math

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from lidar_sweep import config as configuration
from lidar_sweep.geometry import mount_from_config
from lidar_sweep.scene import load_scene
from lidar_sweep.sim import DEFAULT_T0, RigSimulator, ServoModel

SERVO_ANGLE = ("lidar_sweep/msg/ServoAngle", "Header header\nfloat32 angle\n")
DYNAMIXEL = ("dynamixel_msgs/msg/JointState", "Header header\nstring name\nint32[] motor_ids\nint32[] motor_temps\n"
             "float64 goal_pos\nfloat64 current_pos\nfloat64 error\nfloat64 velocity\nfloat64 load\n"
             "bool is_moving\n")
TILT_SCAN = ("tilt_msgs/msg/TiltScan", "Header header\nsensor_msgs/LaserScan laserScan\nfloat64 stepAngle\n")
STEPPER = ("stepper_msgs/msg/Step", "uint32 count\nfloat32 stepAngle\n")
TF_MESSAGE = ("tf2_msgs/msg/TFMessage", "geometry_msgs/TransformStamped[] transforms\n")

ANGLE_SOURCES = ("servo", "float64_deg", "int32_deg", "uint8_deg", "joint_state", "dynamixel", "tf", "tilt_scan",
                 "stepper_field")
# Driver layouts: beams listed and stamped as these drivers publish an LD19's clockwise revolution.
LAYOUTS = {
    # lidar_sweep's own ld19_driver: counter-clockwise, beam 0 the latest, negative time_increment, start stamp
    "ld19_driver": ("sensor", "negative", "start"),
    # the maker's ldlidar_stl_ros(2), laser_scan_dir true: counter-clockwise, positive increment, end stamp
    "ldlidar_stl_ros": ("sensor", "reverse", "end"),
    # rplidar_ros / sllidar_ros2 (not inverted): as above, stamped at the revolution's start
    "rplidar_ros": ("sensor", "reverse", "start"),
    # beams in time order, stamped at the end: the layout sweep_sim writes
    "forward_end": ("driver", "forward", "end"),
}
BAD_SCANS = {5: "empty", 10: "mismatch", 15: "inf", 20: "zero"}
TRUTH_CONFIG = {"mount": "perpendicular", "servo_lag": 0.05}
SCAN_DELAY, ANGLE_DELAY = 0.0004, 0.0008       # s, fixed transport delays; plus an exponential tail


def typestore(storage):
    store = get_typestore(Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_HUMBLE)
    types = {}
    for name, text in (SERVO_ANGLE, DYNAMIXEL, TILT_SCAN, STEPPER, TF_MESSAGE):
        if name not in store.fielddefs:
            types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def build(store, type_name, **values):
    """A rosbags message of ``type_name`` with ``values`` and zeros / empty fields elsewhere."""
    cls = store.types[type_name]
    _, fields = store.fielddefs[type_name]
    kwargs = {}
    for name, (nodetype, detail) in fields:
        if name in values:
            kwargs[name] = values[name]
        elif int(nodetype) == 1:
            base = detail[0]
            kwargs[name] = "" if base == "string" else (False if base == "bool" else 0)
        elif int(nodetype) == 2:
            kwargs[name] = build(store, detail)
        else:
            element = detail[0]
            if int(element[0]) == 1 and element[1][0] != "string":
                kwargs[name] = np.zeros(0 if int(nodetype) == 4 else detail[1], dtype=_dtype(element[1][0]))
            else:
                kwargs[name] = []
    return cls(**kwargs)


def _dtype(base):
    return {"float32": np.float32, "float64": np.float64, "int32": np.int32, "uint32": np.uint32,
            "int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16, "int64": np.int64,
            "uint64": np.uint64, "bool": np.bool_}.get(base, np.float64)


def header(store, stamp, frame):
    time = store.types["builtin_interfaces/msg/Time"]
    secs = int(math.floor(stamp))
    nsecs = min(int(round((stamp - secs) * 1e9)), 999999999)
    return build(store, "std_msgs/msg/Header", stamp=time(sec=secs, nanosec=nsecs), frame_id=frame)


def simulator(seed=3, speed=30.0):
    config = configuration.validate(dict(TRUTH_CONFIG))
    servo = ServoModel(limits=(-60.0, 60.0), speed=speed, lag=TRUTH_CONFIG["servo_lag"], rate=50.0)
    return RigSimulator(load_scene("room"), mount_from_config(config), servo=servo, seed=seed)


def scan_message(store, revolution, layout, stamp_of, zero_time_increment):
    """The LaserScan of a revolution in a driver layout; ``stamp_of(t)`` maps a true time to the stamp's
    clock."""
    order, kind, stamp_mark = LAYOUTS[layout]
    n = len(revolution.ranges)
    ranges = revolution.ranges.astype(np.float32)
    intensities = np.where(np.isnan(revolution.ranges), np.nan, revolution.intensities).astype(np.float32)
    if order == "driver":         # bearings i·2π/(n−1), in time order
        angle_min, increment, step = 0.0, 2 * math.pi / (n - 1), revolution.scan_time / (n - 1)
        stamp = revolution.t_end if stamp_mark == "end" else revolution.t_start
    else:                         # the clockwise sensor listed counter-clockwise: reversed arrays
        ranges, intensities = ranges[::-1].copy(), intensities[::-1].copy()
        angle_min, increment = math.pi / n, 2 * math.pi / n
        step = revolution.scan_time / n
        if kind == "negative":    # ld19_driver: beam 0 is the latest beam, time_increment negative
            stamp, step = float(revolution.times[-1]), -step
        else:
            stamp = revolution.t_end if stamp_mark == "end" else float(revolution.times[0])
    return build(store, "sensor_msgs/msg/LaserScan", header=header(store, stamp_of(stamp), "laser"),
                 angle_min=angle_min, angle_max=angle_min + (n - 1) * increment, angle_increment=increment,
                 time_increment=0.0 if zero_time_increment else step, scan_time=revolution.scan_time,
                 range_min=0.02, range_max=12.0, ranges=ranges, intensities=intensities)


def write_rig_recording(path, storage="ros1", angle="servo", layout="forward_end", duration=8.0,
                        device_clock=None, zero_time_increment=False, zero_joint_stamps=False, seed=3,
                        speed=30.0, rosbag2_version=9, bad_scans=False, angle_clock=None):
    """Write the recording; returns the bag_to_cloud flags its layout needs besides the truth config."""
    store = typestore(storage)
    sim = simulator(seed, speed)
    rng = np.random.default_rng(seed)
    t0 = DEFAULT_T0
    offset, drift = device_clock or (0.0, 0.0)

    def device(t):
        return t - t0 + offset + (t - t0) * drift + (t0 if device_clock is None else 0.0)

    def angle_device(t):
        if angle_clock is None:
            return t
        return t - t0 + angle_clock[0] + (t - t0) * angle_clock[1]

    events = []       # (receive time, topic, type, message)
    scan_topic = "/scan"
    for index, revolution in enumerate(sim.revolutions(duration, t0=t0, layout=LAYOUTS[layout][0])):
        scan = scan_message(store, revolution, layout, device, zero_time_increment)
        if bad_scans and index in BAD_SCANS:
            # What drivers send now and then: an empty scan, intensities of another length, all inf, all 0.
            kind = BAD_SCANS[index]
            if kind == "empty":
                scan.ranges, scan.intensities = np.zeros(0, np.float32), np.zeros(0, np.float32)
            elif kind == "mismatch":
                scan.intensities = scan.intensities[:10].copy()
            else:
                scan.ranges = np.full(scan.ranges.size, np.inf if kind == "inf" else 0.0, np.float32)
        received = revolution.t_end + SCAN_DELAY + rng.exponential(0.0002)
        if angle == "tilt_scan":
            value = float(sim.servo.command(np.array([revolution.t_end]))[0])
            events.append((received, "/tilt_scan", TILT_SCAN[0], build(
                store, TILT_SCAN[0], header=header(store, revolution.t_end, "tilt"), laserScan=scan,
                stepAngle=value)))
            scan_topic = "/tilt_scan"
        else:
            events.append((received, scan_topic, "sensor_msgs/msg/LaserScan", scan))
    stamps, values = sim.angle_samples(duration, t0=t0)
    arrivals = stamps + ANGLE_DELAY + rng.exponential(0.0003, stamps.size)
    if angle == "tf":
        static = build(store, "geometry_msgs/msg/TransformStamped", header=header(store, t0, "base_link"),
                       child_frame_id="servo_base", transform=build(
                           store, "geometry_msgs/msg/Transform",
                           rotation=build(store, "geometry_msgs/msg/Quaternion", w=1.0)))
        events.append((t0, "/tf_static", "tf2_msgs/msg/TFMessage",
                       build(store, "tf2_msgs/msg/TFMessage", transforms=[static])))
    for true_stamp, value, received in zip(stamps.tolist(), values.tolist(), arrivals.tolist()):
        stamp = angle_device(true_stamp)
        degrees = math.degrees(value)
        if angle == "servo":
            msg = (SERVO_ANGLE[0], build(store, SERVO_ANGLE[0], header=header(store, stamp, "servo"), angle=value))
        elif angle == "float64_deg":
            msg = ("std_msgs/msg/Float64", build(store, "std_msgs/msg/Float64", data=degrees))
        elif angle == "int32_deg":
            msg = ("std_msgs/msg/Int32", build(store, "std_msgs/msg/Int32", data=int(round(degrees))))
        elif angle == "uint8_deg":
            msg = ("std_msgs/msg/UInt8", build(store, "std_msgs/msg/UInt8", data=int(round(degrees + 90))))
        elif angle == "joint_state":
            msg = ("sensor_msgs/msg/JointState", build(
                store, "sensor_msgs/msg/JointState", header=header(store, 0.0 if zero_joint_stamps else stamp, ""),
                name=["wheel_left", "tilt_joint", "wheel_right"], position=np.array([1.5, value, -2.0]),
                velocity=np.zeros(3), effort=np.zeros(3)))
        elif angle == "dynamixel":
            msg = (DYNAMIXEL[0], build(store, DYNAMIXEL[0], header=header(store, stamp, ""), name="tilt_joint",
                                       current_pos=value, goal_pos=value))
        elif angle == "stepper_field":
            msg = (STEPPER[0], build(store, STEPPER[0], count=0, stepAngle=value))
        elif angle == "tf":
            rotation = build(store, "geometry_msgs/msg/Quaternion", z=math.sin(value / 2), w=math.cos(value / 2))
            transform = build(store, "geometry_msgs/msg/TransformStamped", header=header(store, stamp, "servo_base"),
                              child_frame_id="laser_tilt", transform=build(
                                  store, "geometry_msgs/msg/Transform", rotation=rotation))
            msg = ("tf2_msgs/msg/TFMessage", build(store, "tf2_msgs/msg/TFMessage", transforms=[transform]))
        else:
            continue        # tilt_scan: the angle rides in the scan messages
        topic = {"joint_state": "/joint_states", "dynamixel": "/tilt_controller/state", "tf": "/tf",
                 "stepper_field": "/stepper"}.get(angle, "/servo/angle")
        if angle == "tf" and angle_clock is None:
            received = true_stamp + 0.0002
        events.append((received, topic) + msg)
    events.sort(key=lambda e: e[0])
    _write(path, storage, store, events, rosbag2_version)
    flags = {
        "servo": [], "float64_deg": [], "int32_deg": [], "uint8_deg": ["--servo-zero", "-90"],
        "joint_state": ["--angle-topic", "/joint_states", "--angle-joint", "tilt_joint"],
        "dynamixel": ["--angle-topic", "/tilt_controller/state"],
        "tf": ["--angle-from-tf", "servo_base", "laser_tilt"],
        "tilt_scan": ["--scan-topic", "/tilt_scan", "--scan-field", "laserScan", "--angle-topic", "/tilt_scan",
                      "--angle-field", "stepAngle"],
        "stepper_field": ["--angle-topic", "/stepper", "--angle-field", "stepAngle"],
    }[angle]
    order, kind, stamp_mark = LAYOUTS[layout]
    flags = flags + ["--scan-stamp", stamp_mark] + (["--beam-order", "reverse"] if kind == "reverse" else [])
    return flags


def _write(path, storage, store, events, rosbag2_version=9):
    if storage == "ros1":
        from rosbags.rosbag1 import Writer
        writer = Writer(path)
        serialize = store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=rosbag2_version, storage_plugin=plugin)
        serialize = store.serialize_cdr
    connections = {}
    with writer:
        for received, topic, type_name, msg in events:
            key = (topic, type_name)
            if key not in connections:
                connections[key] = writer.add_connection(topic, type_name, typestore=store)
            writer.write(connections[key], int(round(received * 1e9)), serialize(msg, type_name))


def strip_definitions(folder):
    """Make a sqlite3 rosbag2 recording look like one from before ROS 2 Iron: no message definitions stored."""
    import os
    import sqlite3
    database = [os.path.join(folder, n) for n in os.listdir(folder) if n.endswith(".db3")][0]
    connection = sqlite3.connect(database)
    with connection:
        connection.execute("DROP TABLE message_definitions")
        connection.execute("UPDATE schema SET schema_version = 3")
    connection.close()
