"""ROS-free parts of the live pipeline: the streaming assembler as the node drives it, a rolling window of the
newest points, rate meters and the detection of time jumping backwards. Nothing here imports ROS, so it is
tested and benchmarked without a master.
"""
import collections
import math
import time
from typing import NamedTuple

import numpy as np

from lidar_sweep import timing
from lidar_sweep.assembler import PENDING_CAP, SweepAssembler
from lidar_sweep.cloud import Cloud, empty_cloud

# Scans from one driver come in time order; the window only has to absorb a swap at a pass boundary, which
# costs this much latency. Angles that come late or out of order are handled by holding the scans instead.
DEFAULT_REORDER_WINDOW = 0.0
DEFAULT_HOLD_TIME = 1.0        # s of newer scans after which a scan still without angles is given up
DEFAULT_JUMP_BACK = 1.0        # s a stamp must go back by to count as a time jump (a looping bag, a restart)
# s of scans projected together when no pass can complete (a pass end is always processed at once): one
# call for many scans costs a fraction per scan of one call per scan, and holding 2 s of scans costs nothing.
DEFAULT_PROCESS_PERIOD = 2.0
# s of wall time the newer scans that give a scan up must have been here: after a stall of the node (a busy
# machine), its scans and its angles, queued on connections of their own, come in turn, the scans' thread
# often first; taken alone, the scans' burst would give up beams whose angles are only a moment behind.
ARRIVAL_GRACE = 0.5


class LiveAssembler(SweepAssembler):
    """SweepAssembler as the live node runs it (streaming, the one implementation of timing and geometry).

    Two live-only behaviours on top of the core's own code: ``add_scans`` only collects; the core gets the
    scans together at ``process()``, which the node calls when ``should_process`` says so (a pass may
    complete, or ``period`` s of scans came). And a scan is given up (hold_time, pose_wait) only by newer
    scans that came at least ARRIVAL_GRACE s ago by ``clock`` (a monotonic clock, s), so that a burst of
    scans after a stall does not give up what the angles' burst brings a moment later. ``on_piece(cloud)``
    (the core's hook) feeds the rolling window.
    """

    def __init__(self, config, on_piece=None, reorder_window=DEFAULT_REORDER_WINDOW,
                 hold_time=DEFAULT_HOLD_TIME, angle_history=30.0, clock=time.monotonic, **kwargs):
        # kwargs: the core's other options (poses, pose_wait for a fixed frame).
        self._clock = clock
        super().__init__(config, hold_time=hold_time, angle_history=angle_history, reorder_window=reorder_window,
                         on_piece=on_piece, **kwargs)

    def reset(self):
        super().reset()
        self._incoming = []          # scans added since the last process(), handed to the core together
        self._incoming_newest = -math.inf
        self._last_processed = -math.inf
        self._arrivals = collections.deque()    # (clock when scans came, newest stamp then)
        self._settled_stamp = -math.inf         # newest stamp of the scans here ARRIVAL_GRACE s

    def should_process(self, period):
        """Whether a process() call now is worth it: the pass being collected can complete, or scans ``period``
        s newer than at the last call came. Projecting many scans at once costs a fraction per scan of
        projecting them one by one (the per-call overhead of the vectorised code dominates a single scan)."""
        if self.pass_end_known:
            return True
        newest = self._incoming_newest
        return not newest - period < self._last_processed <= newest

    def add_scans(self, batch):
        """Scans are only collected here; the core sees them, all together, at the next process()."""
        if batch.size:
            self._incoming.append(batch)
            self._incoming_newest = max(self._incoming_newest, float(batch.stamp.max()))
            self._arrivals.append((self._clock(), self._incoming_newest))
            while len(self._incoming) > 1 and self.pending_scans > self.max_pending:
                self.scans.add("read", self._incoming[0].size)
                self.scans.add(PENDING_CAP, self._incoming.pop(0).size)

    def _waited_until(self):
        settled_at = self._clock() - ARRIVAL_GRACE
        while self._arrivals and self._arrivals[0][0] <= settled_at:
            self._settled_stamp = self._arrivals.popleft()[1]
        if self._settled_stamp == -math.inf:
            return -math.inf
        # The core's newest scan end, less how much newer the newest stamp is than the settled one (a scan's
        # stamp and its latest beam lie the same way apart in every scan of a driver).
        return self._newest_scan_end - (self._incoming_newest - self._settled_stamp)

    def _flush(self):
        if self._incoming:
            batch = self._incoming[0] if len(self._incoming) == 1 else timing.ScanBatch.concatenate(self._incoming)
            self._incoming = []
            super().add_scans(batch)

    def process(self, final=False):
        self._flush()
        self._last_processed = self._incoming_newest
        return super().process(final)

    @property
    def pending_scans(self):
        return super().pending_scans + sum(b.size for b in self._incoming)

    def held_scan_ends(self):
        """Latest beam times of the scans the core holds (waiting for angles or poses), as one array."""
        if not self._pending:
            return np.zeros(0)
        return np.concatenate([last for _, _, last in self._pending])

    def in_target_frame(self, cloud):
        """A cloud in the fixed frame expressed in the clouds' frame (target_frame) as it was at the cloud's
        stamp, as the core does for the passes; None without a pose then."""
        return self._in_target_frame(cloud)


class RollingWindow:
    """The points of the last ``seconds`` (by their own beam times), kept as the pieces they came in."""

    def __init__(self, seconds, frame_id="sweep_base"):
        self.seconds = float(seconds)
        self.frame_id = frame_id
        self._pieces = collections.deque()
        self.newest = -math.inf

    def clear(self):
        self._pieces.clear()
        self.newest = -math.inf

    def add(self, cloud):
        if not cloud.size:
            return
        self._pieces.append(cloud)
        self.newest = max(self.newest, float(cloud.times.max()))
        self._trim()

    def _trim(self):
        oldest_kept = self.newest - self.seconds
        while self._pieces and float(self._pieces[0].times.max()) < oldest_kept:
            self._pieces.popleft()

    def cloud(self):
        """The window's points (points older than the window inside a boundary piece are cut off)."""
        if not self._pieces:
            return empty_cloud(self.frame_id)
        cloud = Cloud.concatenate(list(self._pieces), self.frame_id)
        keep = cloud.times >= self.newest - self.seconds
        if keep.all():
            return cloud
        return Cloud(cloud.points[keep], cloud.intensity[keep], cloud.times[keep], self.frame_id)

    @property
    def size(self):
        return sum(p.size for p in self._pieces)


class RateMeter:
    """Messages per second over the last ``window`` arrivals (by a clock the caller gives)."""

    def __init__(self, window=50):
        self._times = collections.deque(maxlen=window)
        self.count = 0

    def tick(self, now):
        self._times.append(now)
        self.count += 1

    def clear(self):
        self._times.clear()

    def rate(self, now=None):
        """Rate in Hz (0 when fewer than two arrivals; decays when arrivals stop and ``now`` is given)."""
        if len(self._times) < 2:
            return 0.0
        span = self._times[-1] - self._times[0]
        if now is not None:
            span = max(span, now - self._times[0] - (span / (len(self._times) - 1)))
        return (len(self._times) - 1) / span if span > 0 else 0.0

    def last(self):
        return self._times[-1] if self._times else None


class Admission(NamedTuple):
    """What ``JumpDetector.offer`` says to do: ``jump`` (clear the state first: time jumped), then handle
    ``items``, the (topic, item) pairs now on the timeline, in arrival order (held ones before the new one)."""
    jump: bool
    items: list


# Reasons a message is dropped for its stamp, as diagnostics print them.
STAMP_ZERO = "stamp zero or not finite"
STAMP_FAR_FROM_CLOCK = "stamp far from the clock"
STAMP_FAR_FROM_OTHERS = "stamp far from the others"
STAMP_BEFORE_MAPPING = "stamped before the clocks were known (~stamps auto)"


class JumpDetector:
    """Decides, message by message, which stamps belong to the timeline the node is following, and when time
    has really jumped (a looping bag, a restarted simulator), which clears the node's state.

    A jump is believed only when
    - the clock itself (ROS time: under ``rosbag play --clock`` it jumps back when the bag loops) goes back by
      more than ``threshold`` s, or
    - every topic agrees on a new timeline: ``agree_count`` messages on each, consistent with each other, while
      the old timeline has gone quiet for ``quiet`` s (``agree_time`` s when the data followed the clock).
    A message whose stamp fits neither (zero, far from the others and from the clock) is held for up to
    ``agree_time`` s of wall time as a candidate for a new timeline, then dropped and counted in ``dropped``
    by reason; one such message, a stamp-0 publisher or a late burst on one topic never clears the state.

    On the timeline means: while the accepted stamps follow the clock (within ``clock_tolerance`` s), within
    that of the clock; otherwise no more than ``threshold`` s behind its topic's newest stamp and no further
    ahead than ``threshold`` s plus ``max_rate`` times the wall time since that stamp came (data may pause;
    they cannot leap ahead faster than ``max_rate`` times real time).
    """

    def __init__(self, threshold=DEFAULT_JUMP_BACK, clock_tolerance=5.0, agree_count=5, agree_time=3.0,
                 quiet=0.5, max_rate=10.0, max_held=1000):
        self.threshold = float(threshold)
        self.clock_tolerance = float(clock_tolerance)
        self.agree_count = int(agree_count)
        self.agree_time = float(agree_time)
        self.quiet = float(quiet)
        self.max_rate = float(max_rate)
        self.max_held = int(max_held)
        self.dropped = {}            # messages dropped for their stamps, by reason
        self.jumps = 0
        self.last_jump = None        # (cause, stamp) of the newest jump
        self._clock = None
        self._topics = set()
        self._restart(-math.inf)

    def _restart(self, wall):
        self._front = {}             # topic -> (newest accepted stamp, wall time it came)
        self._held = []              # (topic, stamp, item, wall) not (yet) on the timeline
        self._last_accept = wall
        self._followed_clock = False

    def rebase(self, wall):
        """The stamps change meaning (``~stamps auto`` decided to map them onto the receive clock): start the
        timeline afresh from the next messages, without counting a jump; the messages held so far carry the
        old stamps and are dropped (counted)."""
        if self._held:
            self._drop(STAMP_BEFORE_MAPPING, len(self._held))
        self._restart(wall)

    @property
    def held(self):
        return len(self._held)

    def _drop(self, reason, amount=1):
        self.dropped[reason] = self.dropped.get(reason, 0) + amount

    def _near_clock(self, stamp):
        return self._clock is not None and abs(stamp - self._clock) <= self.clock_tolerance

    def _tracking(self):
        """The accepted data follow the clock: the clock is then the judge of every stamp."""
        if self._clock is None or not self._front:
            return False
        return self._near_clock(max(front for front, _ in self._front.values()))

    def _on_timeline(self, topic, stamp, wall):
        if not self._front:
            return self._near_clock(stamp)
        if self._tracking():
            return self._near_clock(stamp)
        front = self._front.get(topic)
        if front is None:      # a topic's first message: judged by the newest of the others
            front = max(self._front.values())
        newest, came = front
        return newest - self.threshold <= stamp <= newest + self.threshold + self.max_rate * max(0.0, wall - came)

    def _accept(self, topic, stamp, wall):
        newest = self._front.get(topic)
        if newest is None or stamp > newest[0]:
            self._front[topic] = (stamp, wall)
        self._last_accept = wall
        if self._near_clock(stamp):
            self._followed_clock = True

    def offer(self, topic, stamp, item, clock, wall):
        """A message on ``topic`` stamped ``stamp`` (s); ``clock``: ROS time now (None or 0 when unknown: sim
        time before the first /clock); ``wall``: a monotonic clock (s). Returns an Admission."""
        jump = False
        items = []
        if clock is not None and clock > 0:
            if self._clock is not None and clock < self._clock - self.threshold:
                held = self._held
                jump = self._jump("the clock went back from %.3f to %.3f" % (self._clock, clock), wall)
                # Messages of the old timeline still in flight must not win a vote on the new clock's
                # timeline: the data followed the clock, so the clock stays the judge.
                self._followed_clock = True
                self._clock = clock
                self._held = held
                items.extend(self._release(wall))
            self._clock = clock
        if not (isinstance(stamp, (int, float)) and math.isfinite(stamp) and stamp > 0):
            self._drop(STAMP_ZERO)
            self._expire(wall)
            return Admission(jump, items)
        self._topics.add(topic)
        if self._on_timeline(topic, stamp, wall):
            items.extend(self._release(wall))   # held ones the timeline reaches now (the clock came) first
            self._accept(topic, stamp, wall)
            items.append((topic, item))
            self._expire(wall)
            return Admission(jump, items)
        self._held.append((topic, stamp, item, wall))
        if len(self._held) > self.max_held:
            self._held.pop(0)
            self._drop(STAMP_FAR_FROM_OTHERS)
        self._expire(wall)
        agreed = self._agreement(wall)
        if agreed is not None:
            if self._front:
                jump = self._jump("every topic moved to stamps around %.3f" % agreed[0][1], wall) or jump
            self._restart(wall)
            for held_topic, held_stamp, held_item, _ in agreed:
                self._accept(held_topic, held_stamp, wall)
                items.append((held_topic, held_item))
        return Admission(jump, items)

    def _release(self, wall):
        """The held (topic, item) pairs that are on the timeline now, accepted; the others stay held."""
        released = []
        held, self._held = self._held, []
        for held_topic, held_stamp, held_item, held_wall in held:
            if self._on_timeline(held_topic, held_stamp, wall):
                self._accept(held_topic, held_stamp, wall)
                released.append((held_topic, held_item))
            else:
                self._held.append((held_topic, held_stamp, held_item, held_wall))
        return released

    def _jump(self, cause, wall):
        self.jumps += 1
        self.last_jump = cause
        self._restart(wall)
        return True

    def _expire(self, wall):
        while self._held and wall - self._held[0][3] > self.agree_time:
            self._held.pop(0)
            self._drop(STAMP_FAR_FROM_CLOCK if self._tracking() else STAMP_FAR_FROM_OTHERS)

    def _agreement(self, wall):
        """The held messages of a new timeline every topic agrees on (in arrival order), or None."""
        quiet = self.agree_time if self._followed_clock else self.quiet
        if (self._front or self._followed_clock) and wall - self._last_accept < quiet:
            return None
        per_topic = {}
        for topic, _, _, _ in self._held:
            per_topic[topic] = per_topic.get(topic, 0) + 1
        if any(per_topic.get(topic, 0) < self.agree_count for topic in self._topics):
            return None
        stamps = np.array([held[1] for held in self._held])
        centre = float(np.median(stamps))
        span = self.threshold + self.max_rate * (wall - self._held[0][3])
        near = np.abs(stamps - centre) <= span
        members = [held for held, ok in zip(self._held, near) if ok]
        per_topic = {}
        for topic, _, _, _ in members:
            per_topic[topic] = per_topic.get(topic, 0) + 1
        if any(per_topic.get(topic, 0) < self.agree_count for topic in self._topics):
            return None
        self._drop(STAMP_FAR_FROM_OTHERS, len(self._held) - len(members))
        self._held = []
        return members


class PeriodMeter:
    """Sweep period from the reversal times: the time of the last two passes (one full servo cycle)."""

    @staticmethod
    def period(reversals):
        if len(reversals) >= 3:
            return float(reversals[-1] - reversals[-3])
        if len(reversals) == 2:
            return 2.0 * float(reversals[-1] - reversals[-2])
        return None


__all__ = ("LiveAssembler", "RollingWindow", "RateMeter", "JumpDetector", "Admission", "PeriodMeter",
           "DEFAULT_REORDER_WINDOW", "DEFAULT_HOLD_TIME", "DEFAULT_JUMP_BACK", "DEFAULT_PROCESS_PERIOD")
