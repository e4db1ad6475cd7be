"""Angles and scans from messages of any type, by field path (DESIGN.md, Recordings: angle sources).

Messages here are decoded objects (rosbags' dataclasses, or rospy messages: anything with attributes named
as the fields). A path names a field by attribute names and list indices: ``stepAngle``, ``position[0]``,
``servo.current_pos``, ``laserScan``. ROS-free: the decoding itself is lidar_sweep.rosbags_io's.
"""
import math
import re

import numpy as np

SERVO_ANGLE = "lidar_sweep/ServoAngle"
LASER_SCAN = "sensor_msgs/LaserScan"
JOINT_STATE = "sensor_msgs/JointState"
DYNAMIXEL_JOINT_STATE = "dynamixel_msgs/JointState"
TF_MESSAGE = "tf2_msgs/TFMessage"
# std_msgs numbers: unstamped (the receive time), degrees unless told otherwise.
NUMBER_TYPES = tuple("std_msgs/" + name for name in (
    "Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64", "Float32", "Float64"))
NUMERIC_BASES = ("bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
                 "uint64", "float32", "float64")

WHAT_WORKS = ("lidar_sweep/ServoAngle; a std_msgs number (Int8 ... UInt64, Float32, Float64); "
              "sensor_msgs/JointState with --angle-joint NAME; dynamixel_msgs/JointState (current_pos); "
              "any message with --angle-field PATH; or TF with --angle-from-tf PARENT CHILD")


class PathError(ValueError):
    """A field path that does not parse or does not name a field of the message type."""


def plain_type(name):
    """``pkg/msg/Name`` (ROS 2, rosbags) as ``pkg/Name`` (ROS 1, and how this package names types)."""
    parts = name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0] + "/" + parts[2]
    return name


def full_type(name):
    """``pkg/Name`` as ``pkg/msg/Name`` (rosbags' names)."""
    parts = name.split("/")
    return parts[0] + "/msg/" + parts[1] if len(parts) == 2 else name


_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[-?[0-9]+\])*)")


def parse_path(text):
    """The steps of a field path: attribute names (str) and list indices (int). Raises PathError."""
    if not isinstance(text, str) or not text.strip():
        raise PathError("empty field path")
    steps = []
    for part in text.strip().split("."):
        match = _STEP.fullmatch(part.replace(" ", ""))
        if not match:
            raise PathError("bad field path %r (expected names and [index]es, e.g. position[0] or "
                            "servo.current_pos)" % text)
        steps.append(match.group(1))
        steps.extend(int(i) for i in re.findall(r"-?[0-9]+", match.group(2)))
    return tuple(steps)


def format_path(steps):
    out = ""
    for step in steps:
        out += "[%d]" % step if isinstance(step, int) else ("." if out else "") + step
    return out


def resolve(message, steps):
    """The value at ``steps`` in a decoded message; raises LookupError (missing field, index out of range)."""
    value = message
    for step in steps:
        if isinstance(step, int):
            try:
                value = value[step]
            except (IndexError, TypeError, KeyError):
                raise LookupError("index %d out of range" % step)
        else:
            try:
                value = getattr(value, step)
            except AttributeError:
                raise LookupError("no field %s" % step)
    return value


def header_stamp(message):
    """Seconds of ``message.header.stamp`` (ROS 1 secs/nsecs or ROS 2 sec/nanosec names), None when the
    message has no header or its stamp is zero (a publisher that never set it: then the receive time)."""
    stamp = getattr(getattr(message, "header", None), "stamp", None)
    if stamp is None:
        return None
    secs = getattr(stamp, "sec", getattr(stamp, "secs", 0))
    nsecs = getattr(stamp, "nanosec", getattr(stamp, "nsecs", 0))
    value = secs + 1e-9 * nsecs
    return value if value else None


def number(value):
    """A finite float from a scalar field value (bools and NumPy scalars too), else None."""
    if isinstance(value, (list, tuple, np.ndarray, str, bytes)) or value is None:
        return None
    try:
        result = float(value)
    except (TypeError, ValueError):
        return None
    return result if math.isfinite(result) else None


# --- the message types' fields, from the decoder's type table --------------------------------------------
# ``fields(type)`` is a callable giving [(name, kind, detail)] of a type: kind "base" (detail: the base type
# name), "name" (detail: a message type), "array"/"sequence" (detail: (element kind, element detail)).

def numeric_paths(fields, type_name, depth=3, prefix=()):
    """The paths of every numeric field of a type (arrays as [0]), for helpful errors."""
    out = []
    for name, kind, detail in fields(type_name) or ():
        path = prefix + (name,)
        if kind == "base" and detail in NUMERIC_BASES:
            out.append(format_path(path))
        elif kind in ("array", "sequence"):
            element_kind, element = detail
            if element_kind == "base" and element in NUMERIC_BASES:
                out.append(format_path(path + (0,)))
        elif kind == "name" and depth > 1 and plain_type(detail) not in ("std_msgs/Header",):
            out.extend(numeric_paths(fields, detail, depth - 1, path))
    return out


def paths_of_type(fields, type_name, wanted, depth=3, prefix=()):
    """The paths of fields of message type ``wanted`` inside ``type_name`` (e.g. a LaserScan in a custom
    message)."""
    out = []
    for name, kind, detail in fields(type_name) or ():
        if kind == "name":
            if plain_type(detail) == wanted:
                out.append(format_path(prefix + (name,)))
            elif depth > 1:
                out.extend(paths_of_type(fields, detail, wanted, depth - 1, prefix + (name,)))
    return out


def path_leaf(fields, type_name, steps):
    """(kind, detail) of the field at ``steps`` of ``type_name``; raises PathError naming what exists."""
    kind, detail = "name", type_name
    walked = ()
    for step in steps:
        if isinstance(step, int):
            if kind not in ("array", "sequence"):
                raise PathError("%s is not a list (cannot take [%d])" % (format_path(walked) or type_name, step))
            kind, detail = detail
        else:
            if kind != "name":
                raise PathError("%s has no field %s" % (format_path(walked), step))
            known = {name: (k, d) for name, k, d in fields(detail) or ()}
            if step not in known:
                raise PathError("%s has no field %r (its fields: %s)" % (
                    plain_type(detail), step, ", ".join(known) or "none"))
            kind, detail = known[step]
        walked = walked + (step,)
    return kind, detail


# --- angle sources ---------------------------------------------------------------------------------------

class AngleSource:
    """How to take an angle out of a message: ``value(message)`` → float or None (no such joint, a value
    that is not a finite number), ``stamped``: whether its time is a header stamp (else the receive time),
    ``units``: the default units, ``label``: what the summary calls it."""

    def __init__(self, label, units, stamped, value, stamp=header_stamp):
        self.label, self.units, self.stamped = label, units, stamped
        self.value = value
        self._stamp = stamp

    def stamp(self, message):
        return self._stamp(message) if self.stamped else None


def joint_value(joint):
    def value(message):
        names = list(getattr(message, "name", ()) or ())
        if joint not in names:
            return None
        index = names.index(joint)
        positions = getattr(message, "position", ())
        return number(positions[index]) if index < len(positions) else None
    return value


def field_value(steps):
    def value(message):
        try:
            return number(resolve(message, steps))
        except LookupError:
            return None
    return value


def stamp_near(steps):
    """The header stamp nearest the field: of the message holding it, else of the ones above it."""
    holders = [tuple(steps[:k]) for k in range(len(steps) - 1, -1, -1)]

    def stamp(message):
        for holder in holders:
            try:
                found = header_stamp(resolve(message, holder))
            except LookupError:
                continue
            if found is not None:
                return found
        return None
    return stamp


def has_header(fields, type_name):
    return any(name == "header" and kind == "name" and plain_type(detail) == "std_msgs/Header"
               for name, kind, detail in fields(type_name) or ())


def angle_source(fields, type_name, joint=None, field=None, joint_names=None):
    """The AngleSource for messages of ``type_name``. ``joint``: --angle-joint; ``field``: --angle-field;
    ``joint_names()``: the joint names seen on the topic (called only to explain a missing --angle-joint).
    Raises PathError with what would work."""
    plain = plain_type(type_name)
    if field is not None:
        steps = parse_path(field)
        kind, detail = path_leaf(fields, type_name, steps)
        if kind != "base" or detail not in NUMERIC_BASES:
            raise PathError("field %s of %s is not a number (numeric fields: %s)" % (
                field, plain, ", ".join(numeric_paths(fields, type_name)) or "none"))
        stamped = any(has_header(fields, t) for t in _types_along(fields, type_name, steps))
        return AngleSource("%s field %s" % (plain, format_path(steps)), "rad", stamped, field_value(steps),
                           stamp_near(steps))
    if joint is not None:
        if plain != JOINT_STATE:
            raise PathError("--angle-joint needs a sensor_msgs/JointState topic, not %s" % plain)
        return AngleSource("JointState joint %s" % joint, "rad", True, joint_value(joint))
    if plain == SERVO_ANGLE:
        return AngleSource(plain, "rad", True, field_value(("angle",)))
    if plain in NUMBER_TYPES:
        return AngleSource(plain, "deg", False, field_value(("data",)))
    if plain == DYNAMIXEL_JOINT_STATE:
        return AngleSource("%s current_pos" % plain, "rad", True, field_value(("current_pos",)))
    if plain == JOINT_STATE:
        names = sorted(joint_names() if joint_names is not None else [])
        if len(names) == 1:
            return AngleSource("JointState joint %s" % names[0], "rad", True, joint_value(names[0]))
        raise PathError("sensor_msgs/JointState carries several joints: name the servo's with --angle-joint "
                        "NAME (its joints: %s)" % (", ".join(names) or "none seen"))
    numeric = numeric_paths(fields, type_name)
    raise PathError("has type %s; expected one of: %s%s" % (
        plain, WHAT_WORKS, " (numeric fields of %s for --angle-field: %s)" % (plain, ", ".join(numeric))
        if numeric else ""))


def _types_along(fields, type_name, steps):
    """The message types along a path (the root first), for finding a header above a field."""
    types, kind, detail = [type_name], "name", type_name
    for step in steps[:-1]:
        if isinstance(step, int):
            kind, detail = detail
        else:
            kind, detail = {n: (k, d) for n, k, d in fields(detail) or ()}[step]
        if kind == "name":
            types.append(detail)
    return types


def scan_source(fields, type_name, field=None):
    """The path (steps) of the LaserScan in messages of ``type_name``: () for a LaserScan topic. Raises
    PathError naming where LaserScans are, if anywhere."""
    plain = plain_type(type_name)
    if field is None:
        if plain == LASER_SCAN:
            return ()
        inside = paths_of_type(fields, type_name, LASER_SCAN)
        raise PathError("has type %s, not sensor_msgs/LaserScan%s" % (
            plain, "; it carries a LaserScan: name it with --scan-field %s" % " or ".join(inside)
            if inside else ""))
    steps = parse_path(field)
    kind, detail = path_leaf(fields, type_name, steps)
    if kind != "name" or plain_type(detail) != LASER_SCAN:
        inside = paths_of_type(fields, type_name, LASER_SCAN)
        raise PathError("field %s of %s is not a sensor_msgs/LaserScan (LaserScans in it: %s)" % (
            field, plain, ", ".join(inside) or "none"))
    return steps


def quaternion_angles(quaternions, axis):
    """Rotation angle (rad) about the unit ``axis`` of each quaternion (N×4, x y z w): the twist part of a
    swing-twist split, so a small tilt of the axis itself does not leak into the angle."""
    q = np.asarray(quaternions, dtype=np.float64)
    u = np.asarray(axis, dtype=np.float64)
    u = u / np.linalg.norm(u)
    angles = 2.0 * np.arctan2(q[:, :3] @ u, q[:, 3])
    return (angles + np.pi) % (2.0 * np.pi) - np.pi
