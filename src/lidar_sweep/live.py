"""ROS-free parts of the live pipeline: the streaming assembler as the node drives it, a rolling window of the
newest points, rate meters and the detection of time jumping backwards. Nothing here imports ROS, so it is
tested and benchmarked without a master.
"""
import collections
import math

import numpy as np

from lidar_sweep import timing
from lidar_sweep.assembler import SweepAssembler
from lidar_sweep.cloud import Cloud, empty_cloud

# Scans from one driver come in time order; the window only has to absorb a swap at a pass boundary, which
# costs this much latency. Angles that come late or out of order are handled by holding the scans instead.
DEFAULT_REORDER_WINDOW = 0.0
DEFAULT_HOLD_TIME = 1.0        # s of newer scans after which a scan still without angles is given up
DEFAULT_JUMP_BACK = 1.0        # s a stamp must go back by to count as a time jump (a looping bag, a restart)
# s of scans projected together when no pass can complete (a pass end is always processed at once): one
# call for many scans costs a fraction per scan of one call per scan, and holding 2 s of scans costs nothing.
DEFAULT_PROCESS_PERIOD = 2.0


class LiveAssembler(SweepAssembler):
    """SweepAssembler as the live node runs it (streaming, the one implementation of timing and geometry).

    One live-only behaviour on top of the core's own code: ``add_scans`` only collects; the core gets the
    scans together at ``process()``, which the node calls when ``should_process`` says so (a pass may
    complete, or ``period`` s of scans came). ``on_piece(cloud)`` (the core's hook) feeds the rolling window.
    """

    def __init__(self, config, on_piece=None, reorder_window=DEFAULT_REORDER_WINDOW,
                 hold_time=DEFAULT_HOLD_TIME, angle_history=30.0, **kwargs):
        # kwargs: the core's other options (poses, pose_wait for a fixed frame).
        super().__init__(config, hold_time=hold_time, angle_history=angle_history, reorder_window=reorder_window,
                         on_piece=on_piece, **kwargs)

    def reset(self):
        super().reset()
        self._incoming = []          # scans added since the last process(), handed to the core together
        self._incoming_newest = -math.inf
        self._last_processed = -math.inf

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


class JumpDetector:
    """Watches the stamps of all input streams together for time jumping backwards by more than ``threshold``
    seconds from the newest stamp (a looping bag, a restarted simulator).

    ``check`` says ``"jump"`` for the first stamp of the new timeline (the caller clears its state) and
    ``"stale"`` for a message of the old timeline still in flight on another topic shortly after a jump
    (within ``grace`` seconds of the caller's clock), which the caller drops; otherwise None.
    """

    JUMP, STALE = "jump", "stale"

    def __init__(self, threshold=DEFAULT_JUMP_BACK, grace=2.0):
        self.threshold = float(threshold)
        self.grace = float(grace)
        self.newest = -math.inf
        self._old_front = None       # newest stamp of the timeline left behind, during the grace
        self._jumped_at = -math.inf

    def check(self, stamp, now):
        if self._old_front is not None:
            if now - self._jumped_at > self.grace or self.newest >= self._old_front - self.threshold:
                self._old_front = None
            elif stamp >= self._old_front - self.threshold:
                return self.STALE
        if stamp < self.newest - self.threshold:
            self._old_front, self._jumped_at = self.newest, now
            self.newest = stamp
            return self.JUMP
        self.newest = max(self.newest, stamp)
        return None


class PeriodMeter:
    """Sweep period from the reversal times: the time of the last two passes (one full servo cycle)."""

    @staticmethod
    def period(reversals):
        if len(reversals) >= 3:
            return float(reversals[-1] - reversals[-3])
        if len(reversals) == 2:
            return 2.0 * float(reversals[-1] - reversals[-2])
        return None


def timing_summary(samples):
    """(mean, p95, max) of a sequence of durations in seconds, or Nones when empty."""
    if not len(samples):
        return None, None, None
    values = np.asarray(samples, dtype=np.float64)
    return float(values.mean()), float(np.percentile(values, 95)), float(values.max())


__all__ = ("LiveAssembler", "RollingWindow", "RateMeter", "JumpDetector", "PeriodMeter", "timing_summary",
           "DEFAULT_REORDER_WINDOW", "DEFAULT_HOLD_TIME", "DEFAULT_JUMP_BACK", "DEFAULT_PROCESS_PERIOD")
