"""The live node's pose hook: poses of the sweep base frame in the fixed frame from a tf2 buffer (DESIGN.md,
Motion: clouds in a fixed frame).

A tf2 lookup from Python costs 10-30 us, too much for every beam (0.7 s a pass). For a batch of beam times the
hook looks up a few poses (both ends and every ``step`` s between, only where there are beams) and interpolates
each beam between them with lidar_sweep.poses.PoseTrack (position linearly, rotation by slerp), vectorised.
Nothing is extrapolated: a time tf2 cannot give (ExtrapolationException, LookupException, ...) gives no pose to
the beams around it, and neither does a hole in the TF samples longer than ``max_gap`` (tf2 would interpolate
across it) or a jump (an odometry reset; poses.PoseTrack finds it between looked-up poses; a segment that is
merely fast is looked up again more finely first, so that a jump shows as one).

Works on any tf2_py.BufferCore (a tf2_ros.Buffer filled by a TransformListener, or one filled by hand).
"""
import math
import threading

import numpy as np
import rospy
import tf2_py
import tf2_ros

from lidar_sweep.poses import IDENTITY, MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED, Poses, PoseTrack

DEFAULT_STEP = 0.05        # s between looked-up poses: within 0.5 mm of per-beam lookups at 0.5 m/s, 0.5 rad/s
REFINE_STEP = 0.005        # s between poses looked up again in a segment fast enough to hide a jump
# A segment of looked-up poses this much faster than a robot drives is looked up again at REFINE_STEP: a jump
# between two TF samples shows, between looked-up poses that straddle it, as a fraction of its size.
SUSPICIOUS = 0.2
DEFAULT_MAX_GAP = 1.0      # s: TF samples of a moving link farther apart than this are a hole (TF stopped)
MERGE_EVERY = 1024         # stamps of one link collected before they are merged into its sorted array


def _no_poses(count):
    return Poses(np.tile(IDENTITY, (count, 1)), np.zeros((count, 3)), np.zeros(count, dtype=bool))


class TfStampLog:
    """Stamps of the /tf samples of every moving link (by child frame), to find holes in them: tf2 keeps no
    record of where its samples are and interpolates across any gap. Fed from a /tf subscriber."""

    def __init__(self, keep=60.0):
        self.keep = float(keep)
        self._lock = threading.Lock()
        self._new = {}            # child -> [stamp, ...] not yet merged
        self._stamps = {}         # child -> sorted np.ndarray

    def on_tf(self, msg):
        with self._lock:
            for transform in msg.transforms:
                child = transform.child_frame_id.lstrip("/")
                new = self._new.setdefault(child, [])
                new.append(transform.header.stamp.to_sec())
                if len(new) >= MERGE_EVERY:     # links nobody asks about stay bounded too
                    self._merge(child)

    def clear(self):
        with self._lock:
            self._new.clear()
            self._stamps.clear()

    def stamps(self, child):
        """Sorted stamps of ``child``'s samples (None for a frame never seen on /tf)."""
        with self._lock:
            return self._merge(child)

    def _merge(self, child):
        new = self._new.pop(child, None)
        old = self._stamps.get(child)
        if new:
            merged = np.asarray(new, dtype=np.float64)
            if old is not None:
                merged = np.concatenate([old, merged])
            if merged.size > 1 and np.any(np.diff(merged) < 0):
                merged = np.sort(merged, kind="stable")
            # Trimmed by the newest stamp, as tf2's cache is: a long run of samples stays bounded.
            if merged[0] < merged[-1] - self.keep:
                merged = merged[merged >= merged[-1] - self.keep]
            self._stamps[child] = old = merged
        return old

    def in_hole(self, child, times, max_gap):
        """True for each time that lies between two samples of ``child`` more than ``max_gap`` apart. Only the
        samples around the times are looked at, and only the holes among them touch the times one by one."""
        stamps = self.stamps(child)
        result = np.zeros(times.size, dtype=bool)
        if stamps is None or stamps.size < 2 or not times.size:
            return result
        first, last = float(times.min()), float(times.max())
        lo = max(int(np.searchsorted(stamps, first, side="right")) - 1, 0)
        hi = min(int(np.searchsorted(stamps, last, side="left")) + 1, stamps.size)
        around = stamps[lo:hi]
        holes = np.flatnonzero(np.diff(around) > max_gap)
        for start, end in zip(around[holes], around[holes + 1]):
            result |= (times > start) & (times < end)
        return result


class TfPoses:
    """The assembler's pose hook (``poses(frame, times)``, ``covered_until(frame)``) backed by a tf2 buffer.

    ``stamp_log`` (a TfStampLog fed from /tf), when given, makes holes in the TF samples longer than
    ``max_gap`` give no pose. ``lookups`` counts tf2 lookups (the bench and tests read it); ``last_error`` is
    the message of the newest failed one.
    """

    def __init__(self, buffer, fixed_frame, step=DEFAULT_STEP, stamp_log=None, max_gap=DEFAULT_MAX_GAP):
        self.buffer = buffer
        self.fixed_frame = fixed_frame
        self.step = float(step)
        self.stamp_log = stamp_log
        self.max_gap = float(max_gap)
        self.lookups = 0
        self.failures = 0
        self.last_error = None

    # --- the hook ----------------------------------------------------------------------------------------
    def covered_until(self, frame):
        """Newest time at which tf2 has every link between the fixed frame and ``frame`` (+inf for a chain of
        static links only, -inf when there is no chain)."""
        try:
            latest = self.buffer.get_latest_common_time(self.fixed_frame, frame)
        except tf2_py.TransformException as error:
            self.last_error = str(error).strip()
            return -math.inf
        return math.inf if latest.is_zero() else latest.to_sec()

    def poses(self, frame, times):
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        if not times.size:
            return _no_poses(0)
        knots = self._knots(times)
        covered = self.covered_until(frame)
        if knots[0] < covered < knots[-1]:      # beams up to the newest TF, not only up to the knot before it
            knots = np.unique(np.append(knots, covered))
        found, track = self._track(frame, knots)
        if not found.any():
            return _no_poses(times.size)
        track = self._refined(frame, track)
        poses = interpolate(track, times)
        ok = poses.ok
        # A beam between two looked-up poses of which one failed gets none: nothing is assumed where tf2
        # could not answer.
        if not found.all() and knots.size > 1:
            segment = np.clip(np.searchsorted(knots, times, side="right") - 1, 0, knots.size - 2)
            ok = ok & found[segment] & found[segment + 1]
        if self.stamp_log is not None:
            for child in self._moving_links(frame):
                ok = ok & ~self.stamp_log.in_hole(child, times, self.max_gap)
        if not ok.all():
            rotations, translations = poses.rotations.copy(), poses.translations.copy()
            rotations[~ok], translations[~ok] = IDENTITY, 0.0
            poses = Poses(rotations, translations, ok)
        return poses

    # --- internals ---------------------------------------------------------------------------------------
    def _knots(self, times):
        """Both ends and every ``step`` s between, only in the steps that hold a beam (a batch of scans may
        span a long time with few scans in it)."""
        first, last = float(times.min()), float(times.max())
        if last - first <= self.step:
            return np.unique(np.array([first, last]))
        cells = np.flatnonzero(np.bincount(((times - first) * (1.0 / self.step)).astype(np.int64)))
        used = np.zeros(cells[-1] + 2, dtype=bool)
        used[cells] = used[cells + 1] = True
        knots = np.minimum(first + np.flatnonzero(used) * self.step, last)
        return knots if knots[-1] > knots[-2] else knots[:-1]

    def _lookup(self, frame, knots):
        """(found, translations, rotations) of ``frame`` in the fixed frame at each knot."""
        found = np.zeros(knots.size, dtype=bool)
        translations = np.zeros((knots.size, 3))
        rotations = np.tile(IDENTITY, (knots.size, 1))
        fixed = self.fixed_frame
        for i, knot in enumerate(knots):
            self.lookups += 1
            try:
                transform = self.buffer.lookup_transform_core(fixed, frame, rospy.Time.from_sec(float(knot)))
            except tf2_py.TransformException as error:
                self.failures += 1
                self.last_error = str(error).strip()
                continue
            t, r = transform.transform.translation, transform.transform.rotation
            translations[i] = (t.x, t.y, t.z)
            rotations[i] = (r.x, r.y, r.z, r.w)
            found[i] = True
        return found, translations, rotations

    def _track(self, frame, knots):
        found, translations, rotations = self._lookup(frame, knots)
        return found, PoseTrack(knots[found], translations[found], rotations[found])

    def _refined(self, frame, track):
        """The track with its suspiciously fast segments looked up again every REFINE_STEP s, so that a jump
        between two TF samples (which tf2 interpolates across) shows as one to PoseTrack."""
        if track.size < 2:
            return track
        dt = np.diff(track.times)
        distance = np.linalg.norm(np.diff(track.translations, axis=0), axis=1)
        dot = np.minimum(np.abs(np.sum(track.rotations[1:] * track.rotations[:-1], axis=1)), 1.0)
        turn = 2.0 * np.arccos(dot)
        fast = ((distance > SUSPICIOUS * MAX_LINEAR_SPEED * dt) | (turn > SUSPICIOUS * MAX_ANGULAR_SPEED * dt))
        fast &= dt > REFINE_STEP
        if not fast.any():
            return track
        extra = np.concatenate([np.arange(t0 + REFINE_STEP, t1, REFINE_STEP)
                                for t0, t1 in zip(track.times[:-1][fast], track.times[1:][fast])])
        found, translations, rotations = self._lookup(frame, extra)
        return PoseTrack(np.concatenate([track.times, extra[found]]),
                         np.concatenate([track.translations, translations[found]]),
                         np.concatenate([track.rotations, rotations[found]]))

    def _moving_links(self, frame):
        """Child frames of the links between the fixed frame and ``frame`` that come on /tf."""
        try:
            chain = self.buffer._chain(self.fixed_frame, rospy.Time(0), frame, rospy.Time(0), self.fixed_frame)
        except tf2_py.TransformException:
            return []
        return [child for child in chain if self.stamp_log.stamps(child) is not None]


def interpolate(track, times):
    """Poses of a PoseTrack at ``times`` as PoseTrack.at gives them (ok within its samples, not inside a jump),
    and none at a sample with a jump on either side (it lies on tf2's interpolation across the jump). The
    rotation is blended linearly and renormalised instead of by slerp: between looked-up poses at most 50 ms
    apart (0.025 rad at 0.5 rad/s) the two differ by under a micro-radian, and it costs far less per beam."""
    if track.size < 2:
        return track.at(times)
    knots = track.times
    segment = np.searchsorted(knots, times, side="right") - 1
    np.clip(segment, 0, track.size - 2, out=segment)
    t0 = np.take(knots, segment)
    s = (times - t0) / (np.take(knots, segment + 1) - t0)
    ok = (times >= knots[0]) & (times <= knots[-1])
    if track.jumps.any():
        inside = np.concatenate([[False], track.jumps[:-1] & track.jumps[1:], [False]])
        at_start, at_end = s == 0.0, s == 1.0
        ok &= ~(np.take(track.jumps, segment) & ~at_start & ~at_end)
        ok &= ~(at_start & np.take(inside, segment)) & ~(at_end & np.take(inside, segment + 1))
    # Rotation and translation together, per segment first (few), then gathered per beam (np.take: several
    # times faster than fancy indexing).
    samples = np.concatenate([track.rotations, track.translations], axis=1)
    blended = np.take(samples, segment, axis=0)
    blended += s[:, None] * np.take(np.diff(samples, axis=0), segment, axis=0)
    rotations, translations = blended[:, :4], blended[:, 4:]
    rotations /= np.sqrt(np.einsum("ij,ij->i", rotations, rotations))[:, None]
    if not ok.all():
        rotations[~ok], translations[~ok] = IDENTITY, 0.0
    return Poses(rotations, translations, ok)


def make_tf_poses(fixed_frame, cache_time, on_tf=None, max_gap=DEFAULT_MAX_GAP):
    """A TfPoses on a tf2_ros.Buffer of ``cache_time`` s filled by a tf2_ros.TransformListener (in a running
    node) whose /tf callback also feeds the stamp log and then calls ``on_tf()``: one callback per message
    (rospy costs about 0.1 ms per callback), and the node learns at once that TF has come to cover held scans."""
    stamp_log = TfStampLog(keep=cache_time)

    class Listener(tf2_ros.TransformListener):
        def callback(self, data):
            super().callback(data)
            stamp_log.on_tf(data)
            if on_tf is not None:
                on_tf()

    buffer = tf2_ros.Buffer(rospy.Duration(cache_time))
    hook = TfPoses(buffer, fixed_frame, stamp_log=stamp_log, max_gap=max_gap)
    hook.listener = Listener(buffer)        # kept alive with the hook
    return hook
