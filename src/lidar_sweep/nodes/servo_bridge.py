"""servo_bridge: the plain-serial servo firmware on a serial port -> lidar_sweep/ServoAngle on `servo/angle`.

For systems without rosserial (Debian's ROS has none). Decoding and the device-to-host clock estimate live in
lidar_sweep.servo_link (ROS-free); this node opens the port, feeds it bytes with their read times, publishes
the stamped angles, forwards sweep commands from `servo/sweep_command` (std_msgs/String, "key=value ...") to the
device and logs the device's replies. A port that cannot be opened, or a device that goes away or falls silent,
is reported and retried with backoff; the node never dies because of the device.

Private parameters: port (/dev/ttyACM0), baud (115200, as the firmware is built), frame_id (sweep_base),
latency (s, known fixed delay of the USB adapter, default 0), clock_window (s, 30), reconnect_max (s, 5), and the
sweep parameters sent to the device on every connect when set: min_deg, max_deg, speed_dps, accel_dps2,
rate_hz, center_us, us_per_deg (see firmware/README.md; the pulse-width-to-angle map is the firmware's).
"""
import math
import threading
import time

import rospy
import serial
from std_msgs.msg import String

from lidar_sweep.config import ConfigError, finite_number, frame_name
from lidar_sweep.msg import ServoAngle
from lidar_sweep.nodes.logs import Throttle, printable
from lidar_sweep.nodes.params import AskedParams
from lidar_sweep.servo_link import FrameDecoder, LogLine, SampleStamper, sweep_command

SWEEP_KEYS = ("min_deg", "max_deg", "speed_dps", "accel_dps2", "rate_hz", "center_us", "us_per_deg")
# (low, high, low open) of each, as the firmware takes them (firmware/README.md)
SWEEP_RANGES = {"min_deg": (-180.0, 180.0, False), "max_deg": (-180.0, 180.0, False),
                "speed_dps": (0.0, 1000.0, True), "accel_dps2": (0.0, 20000.0, True), "rate_hz": (50.0, 300.0, False),
                "center_us": (500.0, 2500.0, False), "us_per_deg": (-50.0, 50.0, False)}
READ_TIMEOUT = 0.01       # s: reads return this often at least, so reads are timed closely
WRITE_TIMEOUT = 0.5       # s: a device that takes no bytes this long is wedged: reopen (the loop must not hang)
COMMAND_MAX = 99          # characters of a command line the firmware reads (its COMMAND_MAX, less the NUL)
SILENCE_TIMEOUT = 2.0     # s without a frame: the device is gone or wedged; reopen
STATUS_FIRST, STATUS_EVERY = 10.0, 300.0  # s: when to log the clock estimate and frame losses


def read_params(get=rospy.get_param):
    """The node's private parameters, checked; raises ConfigError naming the bad one."""
    p = {
        "port": get("~port", "/dev/ttyACM0"),
        "baud": get("~baud", 115200),
        "frame_id": get("~frame_id", "sweep_base"),
        "latency": get("~latency", 0.0),
        "clock_window": get("~clock_window", 30.0),
        "reconnect_max": get("~reconnect_max", 5.0),
    }
    if not isinstance(p["port"], str) or not p["port"]:
        raise ConfigError("~port must be a device path, not %r" % (p["port"],))
    p["frame_id"] = frame_name("~frame_id", p["frame_id"])
    # latency: the adapter's fixed delay, milliseconds at most; a second or more is a unit mistake (ms for s).
    for name, low, high in (("baud", 300, math.inf), ("latency", 0.0, 1.0), ("clock_window", 5.0, 3600.0),
                            ("reconnect_max", 0.1, 3600.0)):
        p[name] = finite_number("~" + name, p[name], low, high, integer=name == "baud")
    sweep = {}
    for key in SWEEP_KEYS:
        value = get("~" + key, None)
        if value is None:
            continue
        low, high, low_open = SWEEP_RANGES[key]
        sweep[key] = finite_number("~" + key, value, low, high, low_open=low_open)
    if abs(sweep.get("us_per_deg", 10.0)) < 1.0:
        raise ConfigError("~us_per_deg must be 1 to 50 in size (negative: a longer pulse turns the other way), "
                          "not %r" % (sweep["us_per_deg"],))
    p["sweep_command"] = sweep_command(sweep)
    return p


class ServoBridge:
    def __init__(self, params, publish, log=None):
        self.p = params
        self.publish = publish      # publish(stamp_seconds, angle_radians)
        self.log = log or {"info": rospy.loginfo, "warn": rospy.logwarn, "error": rospy.logerr}
        self.port = None
        self.lock = threading.Lock()
        self.pending = []           # command lines waiting for the port
        self.published = 0
        # The firmware's log lines and its clock restarts come at frame rate from a misbehaving device.
        self.throttles = {"firmware": Throttle(), "restart": Throttle(burst=3, rate=0.1),
                          "stalled": Throttle(burst=1, rate=0.1)}

    def command(self, text):
        """Queue a command line for the device (sent as soon as the port is open); a line longer than the
        firmware reads is refused with a warning (it would keep only its start)."""
        line = " ".join(text.split())
        if len(line) > COMMAND_MAX:
            self.log["warn"]("servo_bridge: sweep command of %d characters not sent: the firmware reads lines of "
                             "at most %d" % (len(line), COMMAND_MAX))
            return
        if line:
            with self.lock:
                self.pending.append(line)

    def _send_pending(self):
        with self.lock:
            lines, self.pending = self.pending, []
        for line in lines:
            self.port.write((line + "\n").encode("ascii", "replace"))

    def run(self, is_shutdown):
        backoff = 0.2
        while not is_shutdown():
            try:
                self.port = serial.Serial(self.p["port"], self.p["baud"], timeout=READ_TIMEOUT,
                                          write_timeout=WRITE_TIMEOUT)
            except (serial.SerialException, OSError, ValueError) as exc:
                self.log["error"]("servo_bridge: cannot open serial port %s at %s baud (%s); retrying in %.1f s"
                                  % (self.p["port"], self.p["baud"], exc, backoff))
                self._sleep(backoff, is_shutdown)
                backoff = min(backoff * 2, self.p["reconnect_max"])
                continue
            self.log["info"]("servo_bridge: reading %s at %s baud" % (self.p["port"], self.p["baud"]))
            try:
                if self._session(is_shutdown):
                    backoff = 0.2
            except (serial.SerialException, OSError) as exc:
                self.log["warn"]("servo_bridge: lost %s (%s); reconnecting" % (self.p["port"], exc))
            finally:
                try:
                    self.port.close()
                except (serial.SerialException, OSError):
                    pass
                self.port = None
            self._sleep(backoff, is_shutdown)
            backoff = min(backoff * 2, self.p["reconnect_max"])

    def _session(self, is_shutdown):
        """Reads one connection until shutdown, error or silence; True if any frame came."""
        stamper = SampleStamper(self.p["baud"], latency=self.p["latency"], window=self.p["clock_window"])
        decoder = FrameDecoder(stamper.byte_time)
        self.port.reset_input_buffer()  # bytes queued before we opened have unknown arrival times
        if self.p["sweep_command"]:
            self.command(self.p["sweep_command"])
        last_frame = time.monotonic()
        next_status = last_frame + STATUS_FIRST
        got_any = False
        while not is_shutdown():
            if time.monotonic() > next_status and stamper.estimator.ready:
                next_status = time.monotonic() + STATUS_EVERY
                level = "warn" if stamper.missed or decoder.bad_frames else "info"
                # drift is d(host - device)/d(device): a device clock running fast makes it negative.
                fast_ppm = (1.0 / (1.0 + stamper.estimator.drift) - 1.0) * 1e6
                self.log[level]("servo_bridge: device clock %+.0f ppm against the host; %s frames missed, %s corrupt"
                                % (fast_ppm, stamper.missed, decoder.bad_frames))
            self._send_pending()
            data = self.port.read(max(1, self.port.in_waiting))
            now = time.time()  # rospy's clock (wall time) in a normal system
            if not data:
                if time.monotonic() - last_frame > SILENCE_TIMEOUT:
                    self.log["warn"]("servo_bridge: no frames from %s for %.0f s; reopening"
                                     % (self.p["port"], SILENCE_TIMEOUT))
                    return got_any
                continue
            for frame in decoder.feed(data, now):
                last_frame = time.monotonic()
                got_any = True
                if isinstance(frame, LogLine):
                    self.throttles["firmware"].log(self.log[frame.level], "servo firmware: %s" % printable(frame.text))
                    continue
                restarts = stamper.restarts
                stamped = stamper.stamp(frame)
                if stamped is None:
                    self.throttles["stalled"].log(self.log["warn"], "servo_bridge: the device clock does not "
                                                  "advance: %d frames not published" % stamper.stalled)
                    continue
                stamp, angle = stamped
                if stamper.restarts != restarts:
                    self.throttles["restart"].log(self.log["warn"], "servo_bridge: device clock restarted; "
                                                  "clock estimate reset")
                    if self.p["sweep_command"]:
                        self.command(self.p["sweep_command"])
                self.publish(stamp, angle)
                self.published += 1
        return got_any

    @staticmethod
    def _sleep(seconds, is_shutdown):
        end = time.monotonic() + seconds
        while not is_shutdown() and time.monotonic() < end:
            time.sleep(0.05)


def main():
    rospy.init_node("servo_bridge")
    asked = AskedParams(rospy)
    try:
        params = read_params(asked.get)
    except ConfigError as exc:
        rospy.logfatal("servo_bridge: %s" % exc)
        return 2
    asked.warn_unread("servo_bridge")
    pub = rospy.Publisher("servo/angle", ServoAngle, queue_size=50)
    msg = ServoAngle()
    msg.header.frame_id = params["frame_id"]

    def publish(stamp, angle):
        msg.header.stamp = rospy.Time.from_sec(stamp)
        msg.angle = angle
        pub.publish(msg)

    bridge = ServoBridge(params, publish)
    rospy.Subscriber("servo/sweep_command", String, lambda m: bridge.command(m.data), queue_size=10)
    bridge.run(rospy.is_shutdown)
    return 0
