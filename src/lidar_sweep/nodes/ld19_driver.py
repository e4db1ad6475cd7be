"""ld19_driver: an LDROBOT LD19 / LD06 on a serial port -> sensor_msgs/LaserScan on `scan`, with diagnostics.

The protocol, timing and scan geometry live in lidar_sweep.ld19 (ROS-free); this node only opens the port,
feeds it bytes with their receive times, publishes what comes out and keeps going through device trouble:
a port that cannot be opened, a device that is unplugged or falls silent are reported, and the node reconnects
with backoff, never dying and never publishing a revolution that is not fresh and whole.

Private parameters (see docs/ld19_driver.md): port, baud, frame_id, bins, direction, crop_windows, range_min,
range_max, max_hole, silence_timeout, reconnect_max.
"""
import time

import diagnostic_updater
import rospy
import serial
from diagnostic_msgs.msg import DiagnosticStatus
from sensor_msgs.msg import LaserScan

from lidar_sweep.config import ConfigError, bearing_windows, finite_number, frame_name
from lidar_sweep.ld19 import BAUD, Ld19Driver
from lidar_sweep.nodes.logs import Throttle
from lidar_sweep.nodes.params import AskedParams
from lidar_sweep.rosmsg import scan_data_to_msg

READ_PERIOD = 0.02        # s between reads: ~7 packets a read, 50 wake-ups a second rather than one a packet
READ_TIMEOUT = 0.1        # s: how long a read of an empty port waits for its first byte
STALE_AFTER = 0.5         # s: a revolution whose last beam is older than this on arrival is not published
REOPEN_AFTER_SILENCE = 3.0  # s without a single byte: close and reopen the port (a wedged adapter)
COMPLAINT_PERIOD = 30.0   # s: a device problem that lasts is logged again this often


def read_params(get=rospy.get_param):
    """The node's private parameters, checked; raises ConfigError with a message naming the bad one."""
    p = {
        "port": str(get("~port", "/dev/ttyUSB0")),
        "baud": finite_number("~baud", get("~baud", BAUD), 1, integer=True),
        "frame_id": frame_name("~frame_id", get("~frame_id", "laser")),
        # 0: the sensor's own beams; more than 3600 (0.1° a bin) is no LD19's resolution, and costs memory.
        "bins": finite_number("~bins", get("~bins", 0), 0, 3600, integer=True),
        "direction": str(get("~direction", "ccw")),
        "range_min": finite_number("~range_min", get("~range_min", 0.02), 0.0),
        "range_max": finite_number("~range_max", get("~range_max", 12.0), 0.0, 1000.0, low_open=True),
        "max_hole": finite_number("~max_hole", get("~max_hole", 30.0), 0.0),
        "silence_timeout": finite_number("~silence_timeout", get("~silence_timeout", 1.0), 0.05),
        "reconnect_max": finite_number("~reconnect_max", get("~reconnect_max", 5.0), 0.1),
    }
    if p["direction"] not in ("ccw", "sensor", "cw"):
        raise ConfigError("~direction must be 'ccw' (REP-103 order) or 'sensor' (the sensor's clockwise order), "
                          "not %r" % (p["direction"],))
    if p["range_max"] <= p["range_min"]:
        raise ConfigError("~range_max (%g) must be greater than ~range_min (%g)" % (p["range_max"], p["range_min"]))
    p["crop_windows"] = [tuple(w) for w in bearing_windows("~crop_windows", get("~crop_windows", []))]
    return p


class Ld19Node:
    def __init__(self, params):
        self.params = params
        self.driver = Ld19Driver(bins=params["bins"], direction=params["direction"],
                                 crop_windows=params["crop_windows"], range_min=params["range_min"],
                                 range_max=params["range_max"], max_hole=params["max_hole"])
        self.pub = rospy.Publisher("scan", LaserScan, queue_size=10)
        self.msg = LaserScan()
        self.state, self.state_level = "starting", DiagnosticStatus.WARN
        self.published = 0
        self.stale = 0
        self.last_beams = 0
        self._diag_last = None
        self._complaints = {}       # key -> Throttle: a device problem logged once, then every 30 s
        self.updater = diagnostic_updater.Updater()
        self.updater.setHardwareID("LD19 on %s" % params["port"])
        self.updater.add("LD19 driver", self._diagnose)

    # -- device handling ------------------------------------------------------------------------------------
    def run(self):
        backoff = 0.5
        while not rospy.is_shutdown():
            port = self._open()
            if port is None:
                self._wait(backoff)
                backoff = min(backoff * 2.0, self.params["reconnect_max"])
                continue
            backoff = 0.5
            try:
                self._read(port)
            except (serial.SerialException, OSError) as exc:
                self._set_state(DiagnosticStatus.ERROR, "device lost")
                self._complain("lost", "LD19 on %s lost (%s): unplugged? reconnecting"
                               % (self.params["port"], _reason(exc)), rospy.logerr)
            finally:
                try:
                    port.close()
                except (serial.SerialException, OSError):
                    pass
                self.driver.reset()  # nothing from before the break may end up in a scan

    def _open(self):
        try:
            port = serial.Serial(self.params["port"], self.params["baud"], timeout=READ_TIMEOUT, exclusive=True)
            port.reset_input_buffer()  # bytes queued while nobody listened would carry wrong receive times
        except (serial.SerialException, OSError, ValueError) as exc:
            reason = _reason(exc)
            hint = ""
            if "ermission" in reason:
                hint = " (is the user in group dialout?)"
            elif "No such file" in reason:
                hint = " (is the sensor plugged in?)"
            self._set_state(DiagnosticStatus.ERROR, "cannot open port")
            self._complain("open:" + reason, "cannot open LD19 port %s: %s%s; retrying"
                           % (self.params["port"], reason, hint), rospy.logerr)
            return None
        self._set_state(DiagnosticStatus.WARN, "port open, waiting for packets")
        rospy.loginfo("opened LD19 port %s at %d baud", self.params["port"], self.params["baud"])
        for key in [k for k in self._complaints if k != "reopen"]:
            del self._complaints[key]  # a new connection's troubles are news again
        return port

    def _read(self, port):
        now = time.time()
        last_byte = last_packet = now
        silent = False
        packets = self.driver.parser.packets
        while not rospy.is_shutdown():
            time.sleep(READ_PERIOD)
            waiting = port.in_waiting
            # With nothing waiting, read one byte: it blocks until data comes, and a lost device raises here.
            data = port.read(waiting if waiting else 1)
            now = time.time()
            if data:
                last_byte = now
                for scan in self._feed(data, now):
                    self._publish(scan, now)
            if self.driver.parser.packets != packets:
                packets = self.driver.parser.packets
                last_packet = now
                if silent:
                    rospy.loginfo("LD19 on %s: packets again", self.params["port"])
                    self._set_state(DiagnosticStatus.WARN, "packets again, waiting for a whole revolution")
                    silent = False
                stalled = self.driver.stall_reason(now)
                if stalled is not None and self.state != stalled:
                    # Valid packets, yet no revolution: say why instead of "publishing" with nothing published.
                    self._set_state(DiagnosticStatus.ERROR, stalled)
                    self._complain("stall", "LD19 on %s: %s; publishing nothing until revolutions form"
                                   % (self.params["port"], stalled), rospy.logwarn)
            elif now - last_packet > self.params["silence_timeout"]:
                if not silent:
                    silent = True
                    self.driver.reset()  # drop the revolution in progress: it will never be whole
                    if now - last_byte > self.params["silence_timeout"]:
                        what = "device silent: no bytes"
                    else:
                        baud = self.params["baud"]
                        what = "bytes but no valid packets (not an LD19, or not at %s baud?)" % baud
                    self._set_state(DiagnosticStatus.ERROR, what)
                    rospy.logwarn("LD19 on %s: %s for %.1f s; publishing nothing until it recovers",
                                  self.params["port"], what, now - last_packet)
                if now - last_byte > REOPEN_AFTER_SILENCE:
                    self._complain("reopen", "LD19 on %s: still silent, reopening the port "
                                             "(and every few seconds while it stays silent)" % self.params["port"],
                                   rospy.logwarn)
                    return
            self.updater.update()

    def _feed(self, data, now):
        try:
            return self.driver.feed(data, now)
        except Exception as exc:  # noqa: BLE001 - whatever the bytes were, the node keeps running
            self.driver.reset()
            self._complain("feed", "LD19 on %s: dropped data that broke the decoder (%s: %s); please report this"
                                   % (self.params["port"], type(exc).__name__, exc), rospy.logerr)
            return []

    def _publish(self, scan, now):
        last_beam = max(scan.stamp, scan.stamp + (len(scan.ranges) - 1) * scan.time_increment)
        if now - last_beam > STALE_AFTER:
            self.stale += 1
            return
        self.pub.publish(scan_data_to_msg(scan, self.params["frame_id"], self.msg))
        self.published += 1
        self.last_beams = len(scan.ranges)
        if self.state_level != DiagnosticStatus.OK:
            self._set_state(DiagnosticStatus.OK, "publishing")

    def _wait(self, seconds):
        end = time.time() + seconds
        while not rospy.is_shutdown() and time.time() < end:
            self.updater.update()
            time.sleep(min(0.05, max(end - time.time(), 0.0)))

    def _set_state(self, level, text):
        self.state_level, self.state = level, text

    def _complain(self, key, text, log):
        """Log a device problem once, then at most every COMPLAINT_PERIOD s while it lasts (with the count of
        those held back)."""
        self._complaints.setdefault(key, Throttle(burst=1, rate=1.0 / COMPLAINT_PERIOD)).log(log, text)

    # -- diagnostics --------------------------------------------------------------------------------------------
    def _diagnose(self, stat):
        parser, now = self.driver.parser, time.time()
        counts = (now, parser.packets, parser.crc_errors, self.published)
        prev = self._diag_last or counts
        self._diag_last = counts
        dt = max(counts[0] - prev[0], 1e-9)
        packet_rate = (counts[1] - prev[1]) / dt
        crc_rate = (counts[2] - prev[2]) / dt
        publish_rate = (counts[3] - prev[3]) / dt
        level, text = self.state_level, self.state
        share = crc_rate / max(packet_rate + crc_rate, 1e-9)
        if level == DiagnosticStatus.OK and share > 0.01:
            level, text = DiagnosticStatus.WARN, "publishing, with CRC errors"
        stat.summary(level, text)
        rev = self.driver.last_revolution
        recent = self.driver.last_revolution_time is not None and now - self.driver.last_revolution_time < 1.0
        stat.add("Port", self.params["port"])
        # From what happens now: a revolution of long ago says nothing about the rate (0 when none came).
        stat.add("Rotation rate (Hz)", "%.2f" % (rev.rate_hz if rev is not None and recent else 0.0))
        stat.add("Publish rate (Hz)", "%.2f" % publish_rate)
        stat.add("Speed in packets (deg/s)", "none" if self.driver.last_speed is None
                 else "%.0f" % self.driver.last_speed)
        stat.add("Stalls (packets but no revolution)", str(self.driver.stalls))
        stat.add("Packet rate (1/s)", "%.1f" % packet_rate)
        stat.add("CRC errors (1/s)", "%.2f" % crc_rate)
        stat.add("CRC error share (%)", "%.3f" % (100.0 * share))
        stat.add("Skipped bytes (total)", str(parser.skipped_bytes))
        stat.add("Last revolution points", str(rev.theta.size if rev is not None else 0))
        stat.add("Last scan beams", str(self.last_beams))
        stat.add("Scans published", str(self.published))
        stat.add("Revolutions dropped (incomplete)", str(self.driver.assembler.dropped))
        stat.add("Revolutions dropped (stale)", str(self.stale))
        stat.add("Stamp clock", "sensor timestamps" if self.driver.clock.usable else "host receive times")
        return stat


def _reason(exc):
    """The useful part of a serial/OS error, without errno boilerplate repeated by pyserial."""
    text = str(exc)
    if isinstance(exc, OSError) and exc.strerror:
        text = exc.strerror
    return text.replace("[Errno ", "[").strip()


def main(argv=None):
    rospy.init_node("ld19_driver")
    asked = AskedParams(rospy)
    try:
        params = read_params(asked.get)
    except ConfigError as exc:
        rospy.logfatal("ld19_driver: %s", exc)
        return 2
    asked.warn_unread("ld19_driver")
    node = Ld19Node(params)
    rospy.loginfo("ld19_driver: port %s, frame %s, %s beams, %s order", params["port"], params["frame_id"],
                  params["bins"] or "native", params["direction"])
    try:
        node.run()
    except (rospy.ROSInterruptException, KeyboardInterrupt):
        pass
    return 0
