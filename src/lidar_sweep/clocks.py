"""Header stamps from another clock, mapped onto the recording's receive clock (DESIGN.md, Timing: `stamps`).

A device that stamps by its own clock (time since boot, or a PC whose clock is off by seconds) gives stamps
that do not meet the receive times of other topics. Its messages still arrive after they were stamped: the
receive time minus the stamp is the clock offset plus a transport delay that is never negative. So the lower
envelope of (receive − stamp) over a sliding window is the offset, and its slope the drift between the two
clocks. Adding the envelope to each stamp puts the message on the receive clock while keeping the device's fine
timing (its stamps are steadier than the receive times, which carry the transport jitter).

ROS-free and vectorised; the offline reader and the live node use the same functions.
"""
import collections
from typing import NamedTuple

import numpy as np

STAMPS_MODES = ("auto", "header", "receive")
# Stamps whose median distance to their receive times exceeds this come plainly from another clock: a
# transport delay of seconds does not happen on a working rig, a clock offset of seconds does.
DIFFERENT_CLOCK = 1.0     # s
ENVELOPE_WINDOW = 5.0     # s of stamps per envelope point: long enough to hold a message sent without delay


class ClockMap(NamedTuple):
    """A piecewise-linear map from a topic's stamps to the receive clock: receive ≈ stamp + offset(stamp),
    with ``offset`` interpolated between the envelope points (``knots``, ``offsets``) and held beyond them."""
    knots: np.ndarray
    offsets: np.ndarray

    def __call__(self, stamps):
        stamps = np.asarray(stamps, dtype=np.float64)
        if self.knots.size == 0:
            return stamps.copy()
        return stamps + np.interp(stamps, self.knots, self.offsets)

    @property
    def offset(self):
        """Median clock offset (s): receive clock minus the stamps' clock."""
        return float(np.median(self.offsets)) if self.offsets.size else 0.0

    @property
    def drift(self):
        """Rate of the stamps' clock against the receive clock, less one (s per s; positive: the stamps' clock
        runs fast), over the whole span: the offset falls as a fast clock gains."""
        if self.knots.size < 2 or self.knots[-1] <= self.knots[0]:
            return 0.0
        return float(-(self.offsets[-1] - self.offsets[0]) / (self.knots[-1] - self.knots[0]))


def _finite_pairs(stamps, receive_times):
    """The (stamp, receive time) pairs where both are finite, as float64 arrays."""
    stamps = np.asarray(stamps, dtype=np.float64)
    receive_times = np.asarray(receive_times, dtype=np.float64)
    keep = np.isfinite(stamps) & np.isfinite(receive_times)
    return stamps[keep], receive_times[keep]


def lower_envelope(stamps, receive_times, window=ENVELOPE_WINDOW):
    """ClockMap of the lower envelope of (receive − stamp) against the stamp.

    The stamps are cut into windows of ``window`` seconds; each window's smallest delay gives one envelope point
    (at the stamp where it occurred). Between points the offset is linear, so a steady drift is followed
    exactly; the line is lowered where it would put a message after its own receive time (a delay is never
    negative). Stamps need not be sorted; non-finite pairs are ignored.
    """
    stamps, receive_times = _finite_pairs(stamps, receive_times)
    delays = receive_times - stamps
    if stamps.size == 0:
        return ClockMap(np.zeros(0), np.zeros(0))
    order = np.argsort(stamps, kind="stable")
    stamps, delays = stamps[order], delays[order]
    block = np.floor((stamps - stamps[0]) / window).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, block[1:] != block[:-1]])
    # Per window: the index of its smallest delay (sort by (window, delay), take each window's first).
    by_delay = np.lexsort((delays, block))
    first_of_block = by_delay[np.searchsorted(block[by_delay], block[starts])]
    knots, offsets = stamps[first_of_block], delays[first_of_block]
    # A message below the line between two envelope points had a smaller delay than the line claims: lower
    # both ends of its segment by the largest such excess (the line only goes down, so one pass suffices).
    line = np.interp(stamps, knots, offsets)
    excess = np.maximum(line - delays, 0.0)
    if excess.any():
        segment = np.searchsorted(knots, stamps, side="right")      # 0: before the first knot
        worst = np.zeros(knots.size + 1)
        np.maximum.at(worst, segment, excess)
        offsets = offsets - np.maximum(worst[:-1], worst[1:])
    return ClockMap(knots, offsets)


# Share of a topic's messages that may arrive later than DIFFERENT_CLOCK after their mapped stamps before the
# map is refused: one offset and drift (the envelope) cannot follow a clock that jumps or a topic stamped by two
# clocks, and a map that leaves many messages seconds late would place their beams seconds off.
MISFIT_SHARE = 0.01


def misfits(clock_map, stamps, receive_times):
    """How many messages the map leaves received more than DIFFERENT_CLOCK after their mapped stamps."""
    stamps, receive_times = _finite_pairs(stamps, receive_times)
    return int(np.count_nonzero(receive_times - clock_map(stamps) > DIFFERENT_CLOCK))


class ReceiveClock:
    """lower_envelope for a stream (the live node): messages are added as they arrive and ``map`` uses the
    envelope of the last ``history`` seconds. The newest window's point is provisional (its smallest delay so far)
    and becomes final when a later window starts; beyond the last point the offset is held, so a clock that
    drifts is followed window by window."""

    def __init__(self, window=ENVELOPE_WINDOW, history=120.0):
        self.window = float(window)
        self.history = float(history)
        self._origin = None
        self._knots = []        # [(window index, stamp, delay)] in window order

    def add(self, stamps, receive_times):
        stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
        delays = np.asarray(receive_times, dtype=np.float64).reshape(-1) - stamps
        keep = np.isfinite(stamps) & np.isfinite(delays)
        for stamp, delay in zip(stamps[keep].tolist(), delays[keep].tolist()):
            if self._origin is None:
                self._origin = stamp
            index = int((stamp - self._origin) // self.window)
            if self._knots and self._knots[-1][0] == index:
                if delay < self._knots[-1][2]:
                    self._knots[-1] = (index, stamp, delay)
            elif not self._knots or index > self._knots[-1][0]:
                self._knots.append((index, stamp, delay))
            else:       # an older window (out-of-order message): lower its point if this delay is smaller
                for k, (i, _, d) in enumerate(self._knots):
                    if i == index:
                        if delay < d:
                            self._knots[k] = (index, stamp, delay)
                        break
        if self._knots:
            newest = self._knots[-1][1]
            while len(self._knots) > 2 and self._knots[0][1] < newest - self.history:
                self._knots.pop(0)

    @property
    def ready(self):
        return bool(self._knots)

    def clock_map(self):
        """The ClockMap of the envelope known so far. The newest window's point has seen only part of its
        messages: it is used only where it lies below the line through the two windows before it."""
        if not self._knots:
            return ClockMap(np.zeros(0), np.zeros(0))
        knots = np.array([k[1] for k in self._knots])
        offsets = np.array([k[2] for k in self._knots])
        if knots.size >= 3 and knots[-2] > knots[-3]:
            slope = (offsets[-2] - offsets[-3]) / (knots[-2] - knots[-3])
            offsets[-1] = min(offsets[-1], offsets[-2] + slope * (knots[-1] - knots[-2]))
        return ClockMap(knots, offsets)

    def map(self, stamps):
        return self.clock_map()(stamps)


# A clock whose central span (the middle half of its values: a few stray stamps, some zero, some from another
# clock, count for nothing) is under this share of the other clock's and under STILL_SPAN, where the other's is at
# least half of STILL_SPAN, stands still: stamps all alike (a clock stuck at one time), or receive times all alike
# (a recording written by a script with one time for every message). It cannot time anything. (A real clock runs
# within a thousandth of another; the jitter a beam count gives a stuck scan stamp stays well inside the share.)
STILL_SHARE = 1e-2
STILL_SPAN = 1.0          # s


def _central_span(values):
    low, high = np.percentile(values, [25.0, 75.0])
    return float(high - low)


def still_clock(stamps, receive_times):
    """"stamps" or "receive" when that clock stands still while the other runs (see STILL_SHARE), else None."""
    stamps, receive_times = _finite_pairs(stamps, receive_times)
    if stamps.size < 3:
        return None
    stamp_span, receive_span = _central_span(stamps), _central_span(receive_times)
    if receive_span >= 0.5 * STILL_SPAN and stamp_span < min(STILL_SHARE * receive_span, STILL_SPAN):
        return "stamps"
    if stamp_span >= 0.5 * STILL_SPAN and receive_span < min(STILL_SHARE * stamp_span, STILL_SPAN):
        return "receive"
    return None


def clock_offset(stamps, receive_times):
    """Median (receive − stamp) in seconds: the clock offset plus a typical transport delay (NaN if none)."""
    stamps, receive_times = _finite_pairs(stamps, receive_times)
    delays = receive_times - stamps
    return float(np.median(delays)) if delays.size else float("nan")


def choose_stamps(mode, offsets):
    """(use_receive_clock, reason) for the stamps mode and the stamped topics' clock offsets
    ({topic: median receive − stamp}).

    ``header``: the header stamps as they are. ``receive``: every stamped topic mapped onto the receive clock.
    ``auto``: ``receive`` when a topic's stamps are plainly from another clock (more than DIFFERENT_CLOCK s from
    its receive times), else ``header``.
    """
    if mode not in STAMPS_MODES:
        raise ValueError("stamps must be one of %s, not %r" % ("|".join(STAMPS_MODES), mode))
    described = ", ".join("%s %s" % (topic, format_offset(value)) for topic, value in sorted(offsets.items()))
    if mode == "header":
        return False, "header stamps as recorded (--stamps header)"
    if mode == "receive":
        return True, "header stamps mapped onto the receive clock (--stamps receive; %s)" % (described or
                                                                                           "no stamped topic")
    far = {topic: value for topic, value in offsets.items() if not abs(value) <= DIFFERENT_CLOCK}
    if far:
        return True, ("header stamps mapped onto the receive clock: stamps from another clock (%s; more than "
                      "%g s from their receive times)" % (described, DIFFERENT_CLOCK))
    if not offsets:
        return False, "receive times (no topic is stamped)"
    return False, "header stamps as recorded (%s from their receive times: one clock)" % described


def format_offset(seconds):
    if not np.isfinite(seconds):
        return "unknown"
    if abs(seconds) >= 100:
        return "%+.6g s" % seconds
    if abs(seconds) >= 1:
        return "%+.3f s" % seconds
    return "%+.1f ms" % (1e3 * seconds)


# After a stall of the node (a busy machine) the receive time of what it catches up on tells nothing of when that
# was sent, and under sim time it is even too early (the clock's own thread lags the data's: the clock stood while
# the messages came), which the lower envelope takes for the truth: a 1 s stall put a live cloud 17-34 mm RMS off
# the scene where 8 mm is the sensor's floor. Such a message is mapped but neither shapes the envelope nor votes
# in auto. It came in a burst where its stamp is ahead of the one before it on its topic by more than BURST_RATE
# times the wall time between their arrivals; the receive clock stood where, over more than STOOD_GAP s of wall
# time since the node's last message, it advanced less than STOOD_SHARE of what it does in that time (its rate
# against the wall clock: the median over the last RATE_PAIRS messages; a replay's -r).
BURST_RATE = 20.0
STOOD_GAP = 0.05          # s
STOOD_SHARE = 0.5
RATE_PAIRS = 32


class LiveStamps:
    """The live node's ``stamps`` mode: every topic's header stamps as they are, or mapped onto the node's receive
    clock (ROS time at arrival), each by its own ReceiveClock.

    ``auto`` maps when the topics' stamps plainly come from different clocks (DESIGN.md, Timing): once each of
    ``topics`` has ``decide_after`` messages in a row whose delays (receive − stamp) agree within ``spread`` s (a
    clock, not a stranger's scattered stamps), it compares the topics' delays: apart by more than
    DIFFERENT_CLOCK s, every topic is mapped from then on; otherwise the stamps stay as they are. A timeline that
    is merely shifted for all topics alike (a simulator started in the past, a replay) is one clock. Until the
    decision the stamps pass as they are, and a stamp of zero always does, for the node's stamp check. Messages
    caught up on after a stall (BURST_RATE, by the ``wall`` times given) and messages without a receive time (0)
    are mapped but not learnt from."""

    def __init__(self, mode, topics=("scan", "servo/angle"), decide_after=20, spread=0.5):
        if mode not in STAMPS_MODES:
            raise ValueError("stamps must be one of %s, not %r" % ("|".join(STAMPS_MODES), mode))
        self.mode = mode
        self.topics = tuple(topics)
        self.decide_after = int(decide_after)
        self.spread = float(spread)
        self._clocks = {}
        self._delays = {topic: [] for topic in self.topics}
        self._previous = {}      # topic -> (measured stamp, wall time) of its last message
        self._last_arrival = None    # (receive time, wall time) of the last message of any topic
        self._clock_rates = collections.deque(maxlen=RATE_PAIRS)   # receive clock / wall clock, message to message
        self.mapping = True if mode == "receive" else (False if mode == "header" else None)
        self.reason = ""

    @property
    def active(self):
        """Whether stamps may still be mapped (False: header stamps, asked for or decided; nothing to do)."""
        return self.mapping is not False

    def map(self, topic, stamp, received, latest=0.0, wall=None):
        """The stamp to use for a message stamped ``stamp`` received at ``received``; ``latest``: how far after
        its stamp the message's latest measurement lies (a scan's last beam), so that the envelope sees the
        transport delay alone; ``wall``: a monotonic clock's time of its arrival (s), to tell a burst."""
        if self.mapping is False or stamp == 0.0:
            return stamp         # header stamps (asked for, or decided): no work per message
        measured = stamp + latest
        clock = self._clocks.setdefault(topic, ReceiveClock())
        # No receive time (ROS time 0: sim time before the first /clock) is learnt from; a topic's first message
        # with one is, whatever came with it: a map needs a point.
        if received > 0 and (not self._caught_up(topic, measured, received, wall) or not clock.ready):
            clock.add([measured], [received])
            if self.mapping is None:
                self._decide(topic, received - measured)
        if not self.mapping:
            return stamp
        return float(clock.map(np.array([measured]))[0]) - latest

    def _caught_up(self, topic, measured, received, wall):
        """Whether the message came in a burst or while the receive clock stood (BURST_RATE): its receive time
        is not to be learnt from."""
        if wall is None:
            return False
        previous, last = self._previous.get(topic), self._last_arrival
        self._previous[topic], self._last_arrival = (measured, wall), (received, wall)
        burst = previous is not None and measured - previous[0] > BURST_RATE * max(0.0, wall - previous[1])
        if last is None:
            return burst
        waited, advanced = wall - last[1], received - last[0]
        stood = False
        if waited > STOOD_GAP:
            if self._clock_rates:
                stood = advanced < STOOD_SHARE * float(np.median(self._clock_rates)) * waited
        if waited > 1e-3 and not stood:
            self._clock_rates.append(advanced / waited)
        return burst or stood

    def _decide(self, topic, delay):
        delays = self._delays.setdefault(topic, [])
        delays.append(delay)
        if len(delays) > self.decide_after:
            del delays[0]
        medians = {}
        for name in self.topics:
            window = self._delays.get(name, [])
            if len(window) < self.decide_after:
                return
            median = float(np.median(window))
            if max(abs(d - median) for d in window) > self.spread:
                return           # not one clock yet (scattered stamps): wait
            medians[name] = median
        self.mapping = max(medians.values()) - min(medians.values()) > DIFFERENT_CLOCK
        self.reason = ", ".join("%s %s" % (name, format_offset(value)) for name, value in sorted(medians.items()))

    def describe(self):
        if self.mapping is None:
            return "header stamps until the topics' clocks are known (~stamps auto)"
        if not self.mapping:
            return "header stamps (~stamps %s%s)" % (self.mode, "; one clock: " + self.reason if self.reason else "")
        return "mapped onto the receive clock (~stamps %s%s)" % (
            self.mode, "; different clocks: " + self.reason if self.reason else "")
