"""sweep_assembler: the live front end. `scan` + `servo/angle` in, `sweep/cloud` (one PointCloud2 per sweep pass),
`sweep/obstacle_scan`, optionally `sweep/cloud_live`, TF of the moving laser frame and diagnostics out.

It runs the same core as bag_to_cloud (lidar_sweep.assembler, through lidar_sweep.live.LiveAssembler): each scan
is held until the angle samples cover its last beam (or given up after ``~hold_time`` s of newer scans, here for
half a second, and counted), projected beam by beam at the interpolated servo angle, and a pass's cloud is
published as soon as the reversal that ends it is known and a scan past it has come.

Private parameters: every configuration key of DESIGN.md (mount, servo_axis, frame_id, servo_lag, servo_zero,
servo_direction, mount_xyz, mount_rpy, scan_stamp, max_angle_gap, range_min, range_max, keep_bearings,
voxel_size, reversal_hysteresis, angle_units, min_height, max_height: `rosparam load config/perpendicular.yaml`
into the node's namespace) and, for the node only:

  ~rolling_window (s, 0 = off)   publish the points of the last this many seconds on sweep/cloud_live
  ~live_rate (Hz, 5)             how often the rolling cloud (and the obstacle scan from it) is published
  ~obstacle_bins (720)           beams of sweep/obstacle_scan over the full circle, 1 to 36000 (0.5°: a coarser bin puts
                                 a far obstacle off by its width, 26 mm at 3 m for 1°)
  ~obstacle_empty ("nan")        range of a bearing without a point in the band: nan (unknown) or inf (free)
  ~publish_tf (true)             broadcast sweep base -> laser frame from the servo angle
  ~laser_frame ("laser")         child frame of that transform until a scan names its own frame
  ~tf_period (s, 0.1)            that transform's samples go out together, one TFMessage at most this often
                                 (0: one per angle sample); one message per sample cost the node more CPU
                                 than everything else it does at 50 Hz angles
  ~reorder_window (s, 0)         how far scans may arrive out of order (adds as much latency)
  ~process_period (s, 2)         project held scans at least this often (and whenever a pass can complete,
                                 and at ~live_rate for the rolling cloud): projecting many scans at once is
                                 several times cheaper per scan than one by one
  ~hold_time (s, 1)              newer scans after which a scan still lacking angles is given up (once
                                 they have been here 0.5 s: after a stall, the angles' burst may come
                                 just after the scans')
  ~jump_threshold (s, 1)         how far stamps must go back (the ROS clock, or both topics together) to
                                 count as time jumping backwards; a lone implausible stamp is dropped and
                                 counted instead (lidar_sweep.live.JumpDetector)
  ~max_pass_time (s, 120)        a pass still open after this long (servo stopped) is published and restarted
  ~diagnostic_period (s, 1)
  ~tf_timeout (s, 0.5)           with ~fixed_frame: how long (in scans newer) a scan waits for TF to cover its
                                 last beam before its beams without a pose are dropped ("no transform"; the
                                 newer scans here 0.5 s, as for ~hold_time)

With ~fixed_frame (a configuration key, e.g. odom) every point is moved by the pose of frame_id in the fixed
frame at its own beam time, from TF (lidar_sweep.nodes.tf_poses: /tf and /tf_static kept in the
TransformStore that bag_to_cloud fills from a recording, interpolated per beam, never extrapolated);
sweep/cloud and sweep/cloud_live are then in ~target_frame (default the fixed frame), the rolling window is
kept in the fixed frame and sweep/obstacle_scan is built from it in frame_id as it is at the newest time TF
covers. A scan waits for its TF as for its angles; a pass is published as
soon as TF covers its last beam (checked on each TF message, not only when scans come).
"""
import math
import sys
import threading
import time

import diagnostic_updater
import numpy as np
import rospy
import tf2_ros
from diagnostic_msgs.msg import DiagnosticStatus
from rospy.numpy_msg import numpy_msg
from sensor_msgs.msg import LaserScan, PointCloud2

from lidar_sweep import config as configuration
from lidar_sweep.beams import NO_TRANSFORM
from lidar_sweep.clocks import LiveStamps
from lidar_sweep.cloud import Cloud
from lidar_sweep.geometry import LaserTransforms
from lidar_sweep.heap import give_back_freed_memory
from lidar_sweep.live import (
    DEFAULT_PROCESS_PERIOD,
    JumpDetector,
    LiveAssembler,
    PeriodMeter,
    RateMeter,
    RollingWindow,
)
from lidar_sweep.msg import ServoAngle
from lidar_sweep.nodes.logs import Throttle
from lidar_sweep.nodes.params import AskedParams
from lidar_sweep.nodes.tf_poses import make_tf_poses
from lidar_sweep.obstacle import ObstacleScanGeometry, nearest_per_bearing
from lidar_sweep.rosmsg import batch_from_scan, cloud_to_msg, obstacle_scan_to_msg, to_ros_time, transform_to_msg

# Per-message timings kept for diagnostics (and the bench).
TIMING_WINDOW = 200
TRIM_PERIOD = 10.0    # s between returns of freed memory to the system
NO_TF_WARN_SECONDS = 5.0    # s (wall) the diagnostics stay WARN after beams were last dropped for want of TF
OBSTACLE_BINS_MAX = 36000
ANGLE_TOPIC_CHECK = 10.0    # s (wall) between looks at the angle topic's type while scans come and no angle does
DROP_LOG_PERIOD = 10.0      # s (wall) between warnings of dropped input


def read_config(get, has):
    """The validated configuration from the node's private parameters (ConfigError names a bad one)."""
    overrides = {}
    for key in configuration.DEFAULTS:
        if has("~" + key):
            overrides[key] = get("~" + key)
    return configuration.validate(overrides)


class NodeParams:
    def __init__(self, get):
        def number(name, default, low=-math.inf, high=math.inf, integer=False):
            return configuration.finite_number("~" + name, get("~" + name, default), low, high, integer=integer)
        self.rolling_window = number("rolling_window", 0.0, 0.0)
        self.live_rate = number("live_rate", 5.0, 0.01)
        # Up to 0.01° bins: finer than any 2D LiDAR's beams (20 million bins took 1.25 GB and stalled the node).
        self.obstacle_bins = number("obstacle_bins", 720, 1, OBSTACLE_BINS_MAX, integer=True)
        self.obstacle_empty = str(get("~obstacle_empty", "nan"))
        if self.obstacle_empty not in ("nan", "inf"):
            raise configuration.ConfigError("~obstacle_empty must be nan or inf, not %r" % (self.obstacle_empty,))
        self.publish_tf = configuration.flag("~publish_tf", get("~publish_tf", True))
        self.laser_frame = configuration.frame_name("~laser_frame", get("~laser_frame", "laser"))
        self.tf_period = number("tf_period", 0.1, 0.0)
        self.reorder_window = number("reorder_window", 0.0, 0.0)
        self.hold_time = number("hold_time", 1.0, 0.0)
        self.jump_threshold = number("jump_threshold", 1.0, 0.01)
        self.max_pass_time = number("max_pass_time", 120.0, 1.0)
        self.diagnostic_period = number("diagnostic_period", 1.0, 0.05)
        self.process_period = number("process_period", DEFAULT_PROCESS_PERIOD, 0.0)
        self.tf_timeout = number("tf_timeout", 0.5, 0.0)


class SweepAssemblerNode:
    """The node's state; every callback takes ``self.lock`` (rospy runs each subscription in its thread)."""

    def __init__(self, config, params):
        self.rospy = rospy
        self.config = config
        self.params = params
        self.lock = threading.RLock()
        self.frame_id = config["frame_id"]
        self.laser_frame = params.laser_frame
        self.laser_frame_from_scans = False    # set once a scan has named the laser frame
        self.to_radians = math.pi / 180.0 if config["angle_units"] == "deg" else 1.0
        self.assembler = None
        motion = self._setup_motion()
        self.rolling = (RollingWindow(params.rolling_window, self.fixed_frame or self.frame_id)
                        if params.rolling_window > 0 else None)
        self.assembler = LiveAssembler(config, on_piece=self.rolling.add if self.rolling else None,
                                       reorder_window=params.reorder_window, hold_time=params.hold_time, **motion)
        self.mount = self.assembler.mount
        self.laser_transforms = LaserTransforms(self.mount)
        self.obstacle_geometry = ObstacleScanGeometry.full_circle(params.obstacle_bins, config["range_min"],
                                                                  config["range_max"])
        self.jumps = JumpDetector(params.jump_threshold)
        self.stamps = LiveStamps(config["stamps"])
        self.scan_rate, self.angle_rate = RateMeter(), RateMeter(250)
        self.scan_seconds = []       # per-scan processing time (s), newest TIMING_WINDOW
        self.pass_seconds = []       # per-pass publishing time (s)
        self.latencies = []          # pass's last beam to its cloud published (s, ROS clock)
        self.passes_published = 0
        self.restarted_at = -math.inf   # scan time of the last max_pass_time restart: opens the next pass
        self.time_jumps = 0
        self.node_drops = {}         # scans dropped before the assembler, by reason
        self._implausible_seen = {}  # drop counts at the last diagnostics report
        self._drops_logged = {}      # what was dropped, by reason, at the last warning of it
        self.drop_log = Throttle(burst=1, rate=1.0 / DROP_LOG_PERIOD)
        self.next_angle_check = time.monotonic() + ANGLE_TOPIC_CHECK
        self.last_pass = None        # (index, start, end, points) of the newest published pass
        self.last_pass_cloud = None
        self.last_live_publish = -math.inf
        self.last_tf_stamp = -math.inf
        self.tf_sent = 0
        self.tf_pending = []         # laser transforms not sent yet (~tf_period), oldest first
        self.tf_pending_since = 0.0  # monotonic time the oldest of them was made ...
        self.tf_pending_first = 0.0  # ... and its sample's stamp
        self.seq = 0

        self.cloud_pub = rospy.Publisher("sweep/cloud", PointCloud2, queue_size=2)
        self.live_pub = rospy.Publisher("sweep/cloud_live", PointCloud2, queue_size=2) if self.rolling else None
        self.obstacle_pub = rospy.Publisher("sweep/obstacle_scan", LaserScan, queue_size=5)
        self.tf = tf2_ros.TransformBroadcaster() if params.publish_tf else None
        self._setup_diagnostics()
        # Large buffers: the callbacks are quick, but a busy machine must not make rospy drop messages. Scans
        # are deserialised straight into NumPy arrays (rospy.numpy_msg), not into tuples of Python floats.
        self.angle_sub = rospy.Subscriber("servo/angle", ServoAngle, self.on_angle, queue_size=500,
                                          tcp_nodelay=True)
        self.scan_sub = rospy.Subscriber("scan", numpy_msg(LaserScan), self.on_scan, queue_size=50,
                                         buff_size=1 << 20, tcp_nodelay=True)

    # --- input -------------------------------------------------------------------------------------------
    def on_angle(self, msg):
        stamp = msg.header.stamp.to_sec()
        angle = float(msg.angle) * self.to_radians
        with self.lock:
            now = time.monotonic()
            self.angle_rate.tick(now)
            if self.stamps.active:
                stamp = self._mapped("servo/angle", stamp, now)
            self._admit("servo/angle", stamp, (stamp, angle), now)

    def on_scan(self, msg):
        started = time.perf_counter()
        with self.lock:
            now = time.monotonic()
            self.scan_rate.tick(now)
            stamp = msg.header.stamp.to_sec()
            if self.stamps.active:
                mapped = self._mapped("scan", stamp, now, self._latest_after_stamp(msg))
                if mapped != stamp:
                    msg.header.stamp, stamp = to_ros_time(mapped), mapped
            published = self._admit("scan", stamp, msg, now)
            elapsed = time.perf_counter() - started - published
            _keep(self.scan_seconds, elapsed)

    def _mapped(self, topic, stamp, now, latest=0.0):
        """``stamp`` as ~stamps has it; where auto has just decided to map onto the receive clock, the stamp check
        starts its timeline afresh: the mapped stamps are not a time jump (it cleared the state, costing the
        first pass)."""
        undecided = self.stamps.mapping is None
        mapped = self.stamps.map(topic, stamp, self.rospy.get_time(), latest, wall=now)
        if undecided and self.stamps.mapping:
            self.jumps.rebase(now)
        return mapped

    def _latest_after_stamp(self, msg):
        """How long after its stamp a scan's latest beam was measured (the envelope of ~stamps receive must see
        the transport delay alone): its duration for a start stamp, nothing for an end stamp."""
        if self.config["scan_stamp"] == "end":
            return 0.0
        duration = msg.scan_time if msg.scan_time > 0 else max(len(msg.ranges) - 1, 0) * abs(msg.time_increment)
        return float(duration) if math.isfinite(duration) else 0.0

    def _admit(self, topic, stamp, item, now):
        """Through the stamp check (lidar_sweep.live.JumpDetector): clear the state on a believed time jump,
        then take each message it admits (a held one may come with this one). Returns the s spent publishing."""
        clock = self.rospy.get_time()
        admission = self.jumps.offer(topic, stamp, item, clock if clock > 0 else None, now)
        if admission.jump:
            self._time_jump(topic, stamp)
        published = 0.0
        for admitted_topic, admitted in admission.items:
            if admitted_topic == "scan":
                published += self._take_scan(admitted)
            else:
                published += self._take_angle(*admitted)
        return published

    def _take_angle(self, stamp, angle):
        before = self.assembler.angle_filter.dropped.copy()
        self.assembler.add_angles(np.array([stamp]), np.array([angle]))
        if before != self.assembler.angle_filter.dropped:
            return 0.0    # implausible: counted by the filter, no TF for it
        if self.tf is not None and stamp > self.last_tf_stamp:
            self._broadcast_tf(stamp, angle)
        if self.assembler.pending_scans and self.assembler.pass_end_known:
            return self._process()
        return 0.0

    def _take_scan(self, msg):
        batch = batch_from_scan(msg)
        if isinstance(batch, str):
            self.assembler.count_dropped(batch)
            self.node_drops[batch] = self.node_drops.get(batch, 0) + 1
            return 0.0
        if msg.header.frame_id and msg.header.frame_id != self.laser_frame:
            self._adopt_laser_frame(msg.header.frame_id)
        self.assembler.add_scans(batch)
        return self._process() if self._due() else 0.0

    def _adopt_laser_frame(self, named):
        """The scans' frame becomes the child of the sweep_base → laser transform, if it can be one: a frame
        name, not frame_id itself (tf2 refuses a transform of a frame to itself). Scans that keep naming
        different frames (two lasers on one topic) are warned of, not logged at every switch."""
        try:
            frame = configuration.frame_name("the scans' frame_id", named)
        except configuration.ConfigError as error:
            frame, problem = None, str(error)
        else:
            problem = None if frame != self.frame_id else "the scans' frame_id is %s, this node's own frame_id" % frame
        if problem:
            self.rospy.logwarn_throttle(10, "sweep_assembler: %s: the %s -> %s transform keeps its child frame"
                                        % (problem, self.frame_id, self.laser_frame))
            return
        if frame == self.laser_frame:
            return
        if self.laser_frame_from_scans:
            self.rospy.logwarn_throttle(10, "sweep_assembler: the scans name frame %s, then %s: one laser is "
                                        "expected on the scan topic" % (self.laser_frame, frame))
        else:
            self.rospy.loginfo("laser frame is %s (from the scans)", frame)
        self.laser_frame, self.laser_frame_from_scans = frame, True

    # --- processing --------------------------------------------------------------------------------------
    def _due(self):
        """Whether to project now: a pass may complete, the rolling cloud is due, or ~process_period passed."""
        period = self.params.process_period
        if self.rolling is not None:
            period = min(period, 1.0 / self.params.live_rate)
        return self.assembler.should_process(period)

    def _process(self):
        """Project what is ready and publish what completed; returns the seconds spent publishing."""
        spent = 0.0
        self._note_pose_coverage()
        passes = self.assembler.process()
        if not passes and self._pass_too_long():
            self.rospy.logwarn("sweep pass open for more than %.0f s (servo stopped?): publishing it and "
                               "starting over", self.params.max_pass_time)
            restarted_at = self.assembler.newest_scan_end
            passes = self.assembler.process(final=True)
            self.assembler.reset()
            self.restarted_at = restarted_at
        for sweep_pass in passes:
            started = time.perf_counter()
            self._publish_pass(sweep_pass)
            seconds = time.perf_counter() - started
            _keep(self.pass_seconds, seconds)
            spent += seconds
        if self.rolling is not None and self.rolling.size:
            now = self.rolling.newest
            if now - self.last_live_publish >= 1.0 / self.params.live_rate or now < self.last_live_publish:
                started = time.perf_counter()
                self.last_live_publish = now
                self._publish_live()
                spent += time.perf_counter() - started
        if self.poses is not None:
            self._check_transform_drops()
        return spent

    def _pass_too_long(self):
        opened = self.assembler.unpublished_since()
        if not math.isfinite(opened):
            opened = self.restarted_at   # a pass begun by a restart has no reversal (the servo still stands)
        newest = self.assembler.newest_scan_end
        return math.isfinite(opened) and newest - opened > self.params.max_pass_time

    def _publish_pass(self, sweep_pass):
        cloud = sweep_pass.cloud
        msg = cloud_to_msg(cloud, seq=self.seq)
        self.seq += 1
        self.cloud_pub.publish(msg)
        self.passes_published += 1
        last_beam = float(cloud.times.max()) if cloud.size else None
        if last_beam is not None:
            _keep(self.latencies, self.rospy.get_time() - last_beam)
        self.last_pass = (sweep_pass.index, sweep_pass.start, sweep_pass.end, cloud.size)
        self.last_pass_cloud = self._in_fixed_frame(cloud) if self.poses is not None else cloud
        self._publish_obstacles()

    def _publish_live(self):
        cloud = self.rolling.cloud()
        if cloud.size and self.poses is not None:
            cloud = self.assembler.in_target_frame(cloud)    # kept in the fixed frame, published in the target
        if cloud is not None and cloud.size:
            self.live_pub.publish(cloud_to_msg(cloud))
        self._publish_obstacles()

    def _publish_obstacles(self):
        """The obstacle scan from the newest pass and the rolling window together: the pass covers every
        bearing, the window brings what moved since."""
        clouds = [c for c in (self.last_pass_cloud, self.rolling.cloud() if self.rolling else None)
                  if c is not None and c.size]
        if not clouds:
            return
        points = np.concatenate([c.points for c in clouds])
        stamp = max(float(c.times.max()) for c in clouds)
        if self.poses is not None:
            placed = self._in_frame_now(points, stamp)
            if placed is None:
                return
            points, stamp = placed
        geometry = self.obstacle_geometry
        ranges = nearest_per_bearing(points, geometry, self.config["min_height"], self.config["max_height"],
                                     empty=float(self.params.obstacle_empty))
        self.obstacle_pub.publish(obstacle_scan_to_msg(ranges, geometry, stamp, self.frame_id,
                                                       1.0 / self.params.live_rate if self.rolling else 0.0))

    def _broadcast_tf(self, stamp, angle):
        """sweep base -> laser at the instant the shaft is at ``angle`` (the sample's time + lag); tf's
        interpolation between consecutive samples is then the interpolated servo angle. Sent with the others
        of the last ~tf_period in one TFMessage."""
        origin, rotation = self.laser_transforms.at(angle)
        if not self.tf_pending:
            self.tf_pending_since, self.tf_pending_first = time.monotonic(), stamp
        self.tf_pending.append(transform_to_msg(stamp + self.config["servo_lag"], self.frame_id, self.laser_frame,
                                                origin, rotation))
        self.last_tf_stamp = stamp
        self._send_tf()

    def _send_tf(self, now=None):
        """Send the pending laser transforms once the oldest of them is ~tf_period old (by their stamps, or by
        the wall clock when no newer sample comes)."""
        if not self.tf_pending:
            return
        waited = now is not None and now - self.tf_pending_since >= self.params.tf_period
        if waited or self.last_tf_stamp - self.tf_pending_first >= self.params.tf_period:
            pending, self.tf_pending = self.tf_pending, []
            self.tf.sendTransform(pending)
            self.tf_sent += len(pending)

    def _time_jump(self, topic, stamp):
        self.time_jumps += 1
        self.stamps = LiveStamps(self.config["stamps"])     # the clocks' offsets belong to the old timeline
        self.rospy.logwarn("time jumped backwards or ahead (%s; at a %s stamped %.3f): clearing the sweep state "
                           "and going on", self.jumps.last_jump, topic, stamp)
        self.assembler.reset()
        self.restarted_at = -math.inf
        if self.rolling is not None:
            self.rolling.clear()
        self.last_pass_cloud = None
        self.last_live_publish = -math.inf
        self.last_tf_stamp = -math.inf
        self.tf_pending = []         # the old timeline's: a listener would take them as a jump back
        self.scan_rate.clear()
        self.angle_rate.clear()
        if self.poses is not None:
            self._clear_motion()

    # --- motion: a fixed frame ---------------------------------------------------------------------------
    def _setup_motion(self):
        """The pose hook (a TransformStore fed by /tf and /tf_static) when ~fixed_frame is set; the
        assembler's keyword arguments for it."""
        self.fixed_frame = self.config["fixed_frame"]
        self.cloud_frame = self.config["target_frame"] or self.fixed_frame or self.frame_id
        self.poses = None
        self.transform_drops = 0             # beams dropped for want of TF, as last seen
        self.last_transform_drop = -math.inf  # monotonic time they last grew
        self.posed_at_process = -math.inf    # TF coverage at the last process()
        self.obstacle_scans_without_tf = 0
        self.static_changes_warned = 0       # changes to the static TF warned of
        if not self.fixed_frame:
            return {}
        # The cache outlasts a pass: a pass held open up to max_pass_time may still need its first poses.
        self.poses = make_tf_poses(self.fixed_frame, max(60.0, 2.0 * self.params.max_pass_time), self.lock,
                                   on_tf=self._on_tf, own_name=self.rospy.get_name())
        return {"poses": self.poses, "pose_wait": self.params.tf_timeout}

    def _note_pose_coverage(self):
        if self.poses is not None:
            self.posed_at_process = self.poses.covered_until(self.frame_id)

    def _on_tf(self):
        """After each /tf message: re-process when TF has come to cover held scans of a pass that can complete
        (odometry arrives after the scans), so that its cloud goes out as soon as TF covers its last beam, not
        only when the next scan comes."""
        if self.assembler is None or not self.assembler.pass_end_known:   # a cheap look first, unlocked
            return
        with self.lock:
            ends = self.assembler.held_scan_ends()
            if not ends.size or not self.assembler.pass_end_known:
                return
            covered = self.poses.covered_until(self.frame_id)
            if np.any((ends > self.posed_at_process) & (ends <= covered)):
                self._process()

    def _check_transform_drops(self):
        dropped = self.assembler.beams.get(NO_TRANSFORM, 0)
        if dropped > self.transform_drops:
            self.rospy.logwarn_throttle(
                10, "sweep_assembler: no transform from %s to %s at the scans' times within ~tf_timeout "
                "(%.2f s): %d beams dropped so far (%s)" % (self.fixed_frame, self.frame_id, self.params.tf_timeout,
                                                           dropped, self.poses.last_error or "no TF"))
            self.last_transform_drop = time.monotonic()
        self.transform_drops = dropped

    def _in_fixed_frame(self, cloud):
        """A pass's cloud back in the fixed frame (the obstacle scan is built there) from the target frame."""
        if cloud.frame_id == self.fixed_frame or not cloud.size:
            return Cloud(cloud.points, cloud.intensity, cloud.times, self.fixed_frame)
        pose = self.poses.poses(cloud.frame_id, np.array([cloud.stamp]))
        if not pose.ok[0]:
            return None
        return Cloud(pose.apply(cloud.points), cloud.intensity, cloud.times, self.fixed_frame)

    def _in_frame_now(self, points, newest):
        """Points of the fixed frame in frame_id as it is at the newest time TF covers (a costmap sees each
        obstacle where it is now): (points, that time), or None without a pose."""
        covered = self.poses.covered_until(self.frame_id)
        stamp = newest if covered == math.inf else covered
        pose = self.poses.poses(self.frame_id, np.array([stamp])) if math.isfinite(stamp) else None
        if pose is None or not pose.ok[0]:
            self.obstacle_scans_without_tf += 1
            return None
        return pose.inverse().apply(points), stamp

    def _clear_motion(self):
        """Time jumped back: TF of the old timeline must not place scans of the new one (its static links stay)."""
        self.poses.clear_moving()
        self.posed_at_process = -math.inf

    def _warn_static_changes(self):
        """Warn once of each change to the static part of the TF tree (a /tf_static pose re-sent otherwise, a
        frame given another parent): the new one holds from when it came, so the clouds before and after differ."""
        store = self.poses.store
        changes = sum(store.static_changes.values()) + sum(len(pairs) for pairs in store.reparented.values())
        if changes > self.static_changes_warned:
            self.static_changes_warned = changes
            self.rospy.logwarn("sweep_assembler: the static TF changed while running: %s" % store.describe())

    def _motion_status(self, level, message, now):
        if level == DiagnosticStatus.OK and now - self.last_transform_drop < NO_TF_WARN_SECONDS:
            return DiagnosticStatus.WARN, "no transform from %s to %s: %d beams dropped" % (
                self.fixed_frame, self.frame_id, self.transform_drops)
        return level, message

    def _motion_values(self, stat, beams):
        stat.add("fixed frame", self.fixed_frame)
        stat.add("cloud frame", self.cloud_frame)
        stat.add("beams without transform", str(beams.get(NO_TRANSFORM, 0)))
        covered = self.poses.covered_until(self.frame_id)
        newest = self.assembler.newest_scan_end
        stat.add("TF behind newest scan (s)", "%.3f" % (newest - covered) if math.isfinite(newest) and
                 math.isfinite(covered) else ("none" if covered == -math.inf else "static"))
        stat.add("TF lookups (pose queries)", str(self.poses.lookups))
        stat.add("TF transforms received", str(self.poses.transforms))
        stat.add("obstacle scans skipped without TF", str(self.obstacle_scans_without_tf))
        if self.poses.last_error:
            stat.add("last TF error", self.poses.last_error)

    # --- diagnostics -------------------------------------------------------------------------------------
    def _setup_diagnostics(self):
        self.updater = diagnostic_updater.Updater()
        self.updater.setHardwareID("sweep assembler (%s mount)" % self.config["mount"])
        self.updater.add("Sweep assembler", self._diagnose)

    def _diagnose(self, stat):
        with self.lock:
            now = time.monotonic()
            scans = dict(self.assembler.scans)
            beams = dict(self.assembler.beams)
            scan_hz, angle_hz = self.scan_rate.rate(now), self.angle_rate.rate(now)
            dropped = {k: v for k, v in scans.items() if k not in ("read", "used") and v}
            period = PeriodMeter.period(self.assembler.reversals)
            last_scan, last_angle = self.scan_rate.last(), self.angle_rate.last()
            level, message = DiagnosticStatus.OK, "assembling"
            if last_scan is None or now - last_scan > 1.0:
                level, message = DiagnosticStatus.WARN, "no scans"
            elif last_angle is None or now - last_angle > 1.0:
                level, message = DiagnosticStatus.WARN, "no servo angles"
            elif not self.passes_published:
                message = "waiting for the first sweep pass"
            # Implausible input dropped since the last report (a stranger's publisher, a broken driver): said
            # in the summary, so that it shows beside the clouds still coming.
            implausible = dict(self.node_drops)
            implausible.update(("stamp: " + k, v) for k, v in self.jumps.dropped.items())
            implausible.update(("angle: " + k, v) for k, v in self.assembler.angle_filter.dropped.items())
            recent = {k: v - self._implausible_seen.get(k, 0) for k, v in implausible.items()
                      if v > self._implausible_seen.get(k, 0)}
            self._implausible_seen = implausible
            if recent and level == DiagnosticStatus.OK:
                level = DiagnosticStatus.WARN
                message = "%s; dropping implausible input (%s)" % (message, max(recent, key=recent.get))
            self._log_drops(implausible, dropped)
            if self.poses is not None:
                level, message = self._motion_status(level, message, now)
                self._warn_static_changes()
            stat.summary(level, message)
            stat.add("scan rate (Hz)", "%.2f" % scan_hz)
            stat.add("angle rate (Hz)", "%.2f" % angle_hz)
            stat.add("sweep period (s)", "%.3f" % period if period else "unknown")
            stat.add("scans received", str(self.scan_rate.count))
            stat.add("angles received", str(self.angle_rate.count))
            stat.add("scans read", str(scans.get("read", 0)))
            stat.add("scans used", str(scans.get("used", 0)))
            stat.add("scans dropped", str(sum(dropped.values())))
            for reason, count in sorted(dropped.items()):
                stat.add("scans dropped: %s" % reason, str(count))
            stat.add("beams used", str(beams.get("used", 0)))
            stat.add("beams without servo angle", str(beams.get("no servo angle", 0)))
            stat.add("scans waiting for angles", str(self.assembler.pending_scans))
            stat.add("passes published", str(self.passes_published))
            stat.add("time jumps", str(self.time_jumps))
            stat.add("stamps", self.stamps.describe())
            stamp_drops = self.jumps.dropped
            stat.add("messages dropped for their stamps", str(sum(stamp_drops.values())))
            for reason, count in sorted(stamp_drops.items()):
                stat.add("messages dropped: %s" % reason, str(count))
            stat.add("messages held for their stamps", str(self.jumps.held))
            angle_drops = self.assembler.angle_filter.dropped
            stat.add("angles dropped", str(sum(angle_drops.values())))
            for reason, count in sorted(angle_drops.items()):
                stat.add("angles dropped: %s" % reason, str(count))
            if self.poses is not None:
                self._motion_values(stat, beams)
            for name, values in (("scan processing (ms)", self.scan_seconds),
                                 ("pass publishing (ms)", self.pass_seconds),
                                 ("pass latency (ms)", self.latencies)):
                if values:
                    stat.add(name + " mean", "%.3f" % (1000.0 * float(np.mean(values))))
                    stat.add(name + " max", "%.3f" % (1000.0 * float(np.max(values))))
        return stat

    def _log_drops(self, implausible, dropped):
        """A throttled warning of what was dropped since the last one (the diagnostics count it all), from the
        totals: implausible input by reason, and scans dropped by reason."""
        totals = dict(implausible)
        totals.update(("scans: " + reason, count) for reason, count in dropped.items())
        grown = {reason: count - self._drops_logged.get(reason, 0) for reason, count in totals.items()
                 if count > self._drops_logged.get(reason, 0)}
        if grown and self.drop_log.allow():
            self._drops_logged = totals
            self.rospy.logwarn("sweep_assembler: dropped since the last warning: %s (the diagnostics count them)"
                               % "; ".join("%d %s" % (count, reason) for reason, count in sorted(grown.items())))

    def _check_angle_topic(self):
        """Scans come and no angle ever did: name the angle topic's type where it is published as another one
        (a JointState remapped onto servo/angle: rospy drops the connection and says nothing here)."""
        topic = self.angle_sub.resolved_name
        try:
            types = dict(self.rospy.get_published_topics())
        except Exception:       # the master gone (shutdown): nothing to tell
            return
        published = types.get(topic)
        if published and published != ServoAngle._type:
            self.rospy.logwarn("sweep_assembler: %s is published as %s, not %s: the node takes its servo angles "
                               "as lidar_sweep/ServoAngle only (bag_to_cloud reads the other angle sources from "
                               "recordings)" % (topic, published, ServoAngle._type))
        elif not published:
            self.rospy.logwarn("sweep_assembler: scans come but nobody publishes %s (lidar_sweep/ServoAngle)"
                               % topic)

    def spin(self):
        """Publish diagnostics on a wall-clock period until shutdown (sim time may stop or jump)."""
        period = self.params.diagnostic_period
        next_time = next_trim = time.monotonic()
        while not self.rospy.is_shutdown():
            now = time.monotonic()
            if now >= next_trim:
                next_trim = now + TRIM_PERIOD
                give_back_freed_memory()
            if self.tf_pending:
                with self.lock:         # the servo stopped sending: what is pending goes out anyway
                    self._send_tf(now)
            if self.angle_rate.count == 0 and self.scan_rate.count and now >= self.next_angle_check:
                self.next_angle_check = now + ANGLE_TOPIC_CHECK
                self._check_angle_topic()
            if now >= next_time:
                try:
                    self.updater.force_update()
                except Exception as error:   # a publisher closing at shutdown
                    if self.rospy.is_shutdown():
                        break
                    self.rospy.logwarn_throttle(10, "diagnostics: %s" % error)
                next_time = now + period
            time.sleep(min(0.1, max(0.0, next_time - now)))


def _keep(values, value):
    values.append(value)
    if len(values) > TIMING_WINDOW:
        del values[: len(values) - TIMING_WINDOW]


def main(argv=None):
    argv = rospy.myargv(sys.argv if argv is None else ["sweep_assembler"] + list(argv))
    if len(argv) > 1:
        sys.stderr.write("sweep_assembler: takes no arguments but ROS remappings and _param:=value, not %s\n"
                         % " ".join(argv[1:]))
        return 2
    rospy.init_node("sweep_assembler")
    asked = AskedParams(rospy)
    try:
        config = read_config(asked.get, asked.has)
        params = NodeParams(asked.get)
        if params.laser_frame == config["frame_id"]:
            raise configuration.ConfigError("~laser_frame must differ from frame_id (%s): the node broadcasts the "
                                            "transform between them" % config["frame_id"])
    except configuration.ConfigError as error:
        rospy.logfatal("sweep_assembler: %s" % error)
        sys.stderr.write("sweep_assembler: error: %s\n" % error)
        return 2
    asked.warn_unread("sweep_assembler")
    node = SweepAssemblerNode(config, params)
    rospy.loginfo("sweep_assembler: %s mount, frame %s, lag %.3f s, scans stamped at their %s; publishing "
                  "sweep/cloud%s%s", config["mount"], config["frame_id"], config["servo_lag"],
                  config["scan_stamp"], " and sweep/cloud_live (%.1f s)" % params.rolling_window
                  if params.rolling_window else "",
                  " in %s, points moved into %s by TF at each beam's time (tf_timeout %.2f s)" % (
                      node.cloud_frame, config["fixed_frame"], params.tf_timeout) if config["fixed_frame"] else "")
    node.spin()
    return 0


if __name__ == "__main__":
    sys.exit(main())
