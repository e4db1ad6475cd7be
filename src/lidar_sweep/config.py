"""Configuration keys shared by the sweep_assembler node's private parameters, `--config` YAML files and
bag_to_cloud's flags (DESIGN.md, Configuration keys). One validator for all of them, so a bad value gets the
same clear message everywhere.
"""
import math

from lidar_sweep.filters import VOXEL_KEY_SPAN
from lidar_sweep.geometry import PRESETS


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key and the problem."""


DEFAULTS = {
    "mount": "perpendicular",
    "servo_axis": None,          # [x, y, z]; None keeps the preset's axis
    "frame_id": "sweep_base",
    "servo_lag": 0.0,            # s, the shaft trails its reported angle by this much
    "servo_zero": 0.0,           # deg, φ0
    "servo_direction": 1,        # d
    "mount_xyz": [0.0, 0.0, 0.0],  # m, t_m
    "mount_rpy": [0.0, 0.0, 0.0],  # deg, applied after the preset's R_m
    "scan_stamp": "start",       # start | end of the revolution
    "beam_order": "forward",     # forward | reverse: beams listed against the order of measurement (DESIGN.md)
    "stamps": "auto",            # auto | header | receive: which clock the header stamps are on
    "max_angle_gap": 0.2,        # s, widest gap between angle samples a beam may be interpolated across
    "range_min": 0.02,           # m
    "range_max": 12.0,           # m
    "keep_bearings": [],         # [[from_deg, to_deg], ...]; empty keeps every bearing
    "voxel_size": 0.0,           # m, 0 = no downsampling
    "reversal_hysteresis": 2.0,  # deg the servo must move back from an extreme before it counts as a reversal
    "angle_units": None,         # deg | rad for unstamped angle recordings; None: by message type
    "min_height": -0.1,          # m, obstacle scan height band (sweep base frame)
    "max_height": 1.5,
    "angle_limit": math.pi,      # rad, reported servo angles beyond ± this are implausible (dropped, counted)
    "max_servo_speed": 20.0,     # rad/s, a sample farther than this allows from the one before is dropped
    "fixed_frame": "",           # e.g. odom: every point moved by the rig's pose at its beam time; "" = off
    "target_frame": "",          # frame of the clouds when fixed_frame is set ("" = the fixed frame)
}


def finite_number(name, value, low=-math.inf, high=math.inf, low_open=False, integer=False):
    """``value`` as a float (an int with ``integer``), checked: a finite number (not a bool, not a string) in
    [low, high] (or (low, high] with ``low_open``), whole with ``integer``. The one check of a numeric setting
    (configuration keys, node parameters); ConfigError names ``name`` and the problem."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        hint = ""
        if isinstance(value, str):
            try:     # YAML 1.1 (PyYAML) reads 1e-3 as text, 1.0e-3 and 0.001 as numbers
                number = float(value)
                hint = " (YAML reads that as text: write %r)" % number if math.isfinite(number) else ""
            except ValueError:
                pass
        raise ConfigError("%s must be a finite number, not %r%s" % (name, value, hint))
    if integer and int(value) != value:
        raise ConfigError("%s must be a whole number, not %r" % (name, value))
    if value < low or value > high or (low_open and value == low):
        if high == math.inf:
            bound = "greater than %g" % low if low_open else "at least %g" % low
        elif low == -math.inf:
            bound = "at most %g" % high
        else:
            bound = "in %s%g, %g]" % ("(" if low_open else "[", low, high)
        raise ConfigError("%s must be %s, not %r" % (name, bound, value))
    return int(value) if integer else float(value)


def frame_name(name, value, empty=False):
    """``value`` as a frame name as tf2 takes it: text with no spaces and no leading slash (tf2 refuses one:
    "/sweep_base" is sweep_base); "" only where ``empty``. The one check of a frame setting; ConfigError
    names ``name``."""
    if not isinstance(value, str) or value != value.strip() or " " in value or not (
            value.lstrip("/") or (empty and not value)):
        raise ConfigError("%s must be a frame name%s, not %r" % (name, " (or empty)" if empty else "", value))
    return value.lstrip("/")


def flag(name, value):
    """``value`` as a bool, checked: true or false (a node parameter ``_publish_tf:=maybe`` arrives as text,
    which bool() took for true); ConfigError names ``name``."""
    if not isinstance(value, bool):
        raise ConfigError("%s must be true or false, not %r" % (name, value))
    return value


def bearing_windows(name, windows):
    """``windows`` as a list of [from_deg, to_deg] pairs, each bound within ±720°: the one check of a bearing-
    window setting (keep_bearings, the LD19 driver's crop windows), as filters.in_bearing_windows reads them
    (counter-clockwise from ``from`` to ``to``, across 0 where from > to: [350, 10] is the 20° around 0°);
    ConfigError names ``name``."""
    if not isinstance(windows, (list, tuple)):
        raise ConfigError("%s must be a list of [from_deg, to_deg] pairs, not %r" % (name, windows))
    checked = []
    for window in windows:
        if not isinstance(window, (list, tuple)) or len(window) != 2:
            raise ConfigError("%s entries must be [from_deg, to_deg] pairs, not %r" % (name, window))
        checked.append([finite_number(name, v, -720.0, 720.0) for v in window])
    return checked


def _vector3(key, value):
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ConfigError("%s must be a list of three numbers [x, y, z], not %r" % (key, value))
    return [finite_number(key, v) for v in value]


def validate(overrides, base=None):
    """A complete, checked configuration: ``base`` (default DEFAULTS) updated with ``overrides``.

    Unknown keys are refused (a typo would otherwise be silently ignored). Raises ConfigError.
    """
    config = dict(DEFAULTS if base is None else base)
    unknown = sorted(str(key) for key in set(overrides) - set(DEFAULTS))     # a YAML key may be a number
    if unknown:
        raise ConfigError("unknown configuration key%s: %s (known: %s)" % (
            "s" if len(unknown) > 1 else "", ", ".join(unknown), ", ".join(sorted(DEFAULTS))))
    config.update(overrides)
    if config["mount"] not in PRESETS:
        raise ConfigError("mount must be one of %s, not %r" % ("|".join(PRESETS), config["mount"]))
    if config["servo_axis"] is not None:
        axis = _vector3("servo_axis", config["servo_axis"])
        if math.sqrt(sum(v * v for v in axis)) < 1e-9:
            raise ConfigError("servo_axis must not be the zero vector")
        config["servo_axis"] = axis
    config["frame_id"] = frame_name("frame_id", config["frame_id"])
    config["servo_lag"] = finite_number("servo_lag", config["servo_lag"], -1.0, 1.0)
    config["servo_zero"] = finite_number("servo_zero", config["servo_zero"], -360.0, 360.0)
    if config["servo_direction"] not in (1, -1) or isinstance(config["servo_direction"], bool):
        raise ConfigError("servo_direction must be 1 or -1, not %r" % (config["servo_direction"],))
    config["servo_direction"] = int(config["servo_direction"])
    config["mount_xyz"] = _vector3("mount_xyz", config["mount_xyz"])
    config["mount_rpy"] = _vector3("mount_rpy", config["mount_rpy"])
    if config["scan_stamp"] not in ("start", "end"):
        raise ConfigError("scan_stamp must be start or end, not %r" % (config["scan_stamp"],))
    if config["beam_order"] not in ("forward", "reverse"):
        raise ConfigError("beam_order must be forward or reverse, not %r" % (config["beam_order"],))
    if config["stamps"] not in ("auto", "header", "receive"):
        raise ConfigError("stamps must be auto, header or receive, not %r" % (config["stamps"],))
    for key in ("fixed_frame", "target_frame"):
        config[key] = frame_name(key, "" if config[key] is None else config[key], empty=True)
    if config["target_frame"] and not config["fixed_frame"]:
        raise ConfigError("target_frame (%s) needs fixed_frame: without a fixed frame the clouds stay in "
                          "frame_id" % config["target_frame"])
    if config["fixed_frame"] and config["fixed_frame"] == config["frame_id"]:
        raise ConfigError("fixed_frame must differ from frame_id (%s): the clouds are in frame_id already"
                          % config["frame_id"])
    config["max_angle_gap"] = finite_number("max_angle_gap", config["max_angle_gap"], 0.0, 60.0, low_open=True)
    config["range_min"] = finite_number("range_min", config["range_min"], 0.0)
    config["range_max"] = finite_number("range_max", config["range_max"], 0.0, low_open=True)
    if config["range_max"] <= config["range_min"]:
        raise ConfigError("range_max (%g) must be greater than range_min (%g)"
                          % (config["range_max"], config["range_min"]))
    config["keep_bearings"] = bearing_windows("keep_bearings", config["keep_bearings"])
    config["voxel_size"] = finite_number("voxel_size", config["voxel_size"], 0.0, 100.0)
    if 0.0 < config["voxel_size"] and 2.0 * config["range_max"] >= VOXEL_KEY_SPAN * config["voxel_size"]:
        # A pass's points lie within range_max of the sensor: voxels must be able to hold that span.
        raise ConfigError("voxel_size %g m is too small for range_max %g m: a pass may span 2 x range_max, and "
                          "voxels hold %d a side (use at least %.2g m, or 0 for none)"
                          % (config["voxel_size"], config["range_max"], VOXEL_KEY_SPAN,
                             1.01 * 2.0 * config["range_max"] / VOXEL_KEY_SPAN))
    config["reversal_hysteresis"] = finite_number("reversal_hysteresis", config["reversal_hysteresis"], 0.0, 90.0,
                                            low_open=True)
    if config["angle_units"] not in (None, "deg", "rad"):
        raise ConfigError("angle_units must be deg or rad, not %r" % (config["angle_units"],))
    config["min_height"] = finite_number("min_height", config["min_height"])
    config["max_height"] = finite_number("max_height", config["max_height"])
    if config["max_height"] <= config["min_height"]:
        raise ConfigError("max_height must be greater than min_height")
    config["angle_limit"] = finite_number("angle_limit", config["angle_limit"], 0.0, 1000.0, low_open=True)
    config["max_servo_speed"] = finite_number("max_servo_speed", config["max_servo_speed"], 0.0, 1e4, low_open=True)
    return config


def load_yaml(path):
    """The mapping in a YAML configuration file (unchecked; pass it to validate). Raises ConfigError."""
    import yaml
    try:
        with open(path, encoding="utf-8") as stream:
            data = yaml.safe_load(stream)
    except OSError as error:
        raise ConfigError("cannot read config %s: %s" % (path, error.strerror or error))
    except UnicodeDecodeError as error:
        raise ConfigError("config %s is not UTF-8 text (%s)" % (path, error))
    except yaml.YAMLError as error:
        raise ConfigError("config %s is not valid YAML: %s" % (path, error))
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("config %s must hold a mapping of keys, not %s" % (path, type(data).__name__))
    if data.get("generator") == "sweep_sim" and isinstance(data.get("config"), dict):
        return data["config"]     # a simulated recording's truth file: its rig is its config: section
    return data
