"""clocks: header stamps of another clock mapped onto the receive clock by the lower envelope of the delays."""
import numpy as np
import pytest

from lidar_sweep import clocks


def device_messages(seconds=60.0, rate=10.0, offset=-1.7e9 + 100.0, drift=4e-5, seed=0):
    """True send times, the device's stamps of them (offset, drifting clock) and receive times after a delay of
    0.3 ms plus an exponential tail (never negative)."""
    rng = np.random.default_rng(seed)
    true = 1.7e9 + np.arange(0.0, seconds, 1.0 / rate)
    stamps = (true - true[0]) * (1.0 + drift) + true[0] + offset
    receive = true + 0.0003 + rng.exponential(0.002, true.size)
    return true, stamps, receive


def test_envelope_recovers_offset_and_drift():
    true, stamps, receive = device_messages()
    mapping = clocks.lower_envelope(stamps, receive)
    mapped = mapping(stamps)
    # Within a fraction of a millisecond of the true times (plus the 0.3 ms minimum delay), all along.
    error = mapped - (true + 0.0003)
    assert np.max(np.abs(error)) < 3e-4
    assert mapping.drift == pytest.approx(4e-5, abs=1e-5)
    assert mapping.offset == pytest.approx(1.7e9 - 100.0, abs=0.01)
    # The device's fine timing is kept: mapped spacing follows the stamps, not the jittery receive times.
    assert np.std(np.diff(mapped)) < 0.2 * np.std(np.diff(receive))


def test_envelope_never_puts_a_message_after_its_receive_time():
    _, stamps, receive = device_messages(seed=3)
    mapped = clocks.lower_envelope(stamps, receive)(stamps)
    assert np.all(mapped <= receive + 1e-6)      # float64 resolution at 1.7e9 s is 0.2 µs


def test_envelope_of_unsorted_and_non_finite_input():
    true, stamps, receive = device_messages(seconds=20.0)
    order = np.random.default_rng(1).permutation(stamps.size)
    stamps, receive = stamps[order], receive[order]
    stamps[0] = np.nan
    mapping = clocks.lower_envelope(stamps, receive)
    assert np.all(np.isfinite(mapping(stamps[1:])))
    empty = clocks.lower_envelope([], [])
    np.testing.assert_array_equal(empty(np.array([1.0, 2.0])), [1.0, 2.0])


def test_choose_stamps():
    assert clocks.choose_stamps("auto", {"/scan": 0.0004, "/servo/angle": 0.001})[0] is False
    use, reason = clocks.choose_stamps("auto", {"/scan": 1.7e9, "/servo/angle": 0.001})
    assert use and "stamps from another clock" in reason and "/scan +1.7e+09 s" in reason
    assert clocks.choose_stamps("auto", {"/scan": -3.2})[0] is True          # a PC clock seconds off
    assert clocks.choose_stamps("header", {"/scan": 1.7e9})[0] is False
    assert clocks.choose_stamps("receive", {"/scan": 0.0})[0] is True
    assert "no topic is stamped" in clocks.choose_stamps("auto", {})[1]
    with pytest.raises(ValueError, match="stamps must be one of"):
        clocks.choose_stamps("device", {})


def test_the_flag_choices_name_the_modes():
    from lidar_sweep.tools.recording_args import STAMPS_MODES
    assert tuple(STAMPS_MODES) == tuple(clocks.STAMPS_MODES)


def test_receive_clock_for_a_stream_follows_offset_and_drift():
    true, stamps, receive = device_messages(seconds=60.0)
    stream = clocks.ReceiveClock(history=30.0)
    mapped = []
    for start in range(0, stamps.size, 7):          # messages as they come, a few at a time
        part = slice(start, start + 7)
        stream.add(stamps[part], receive[part])
        mapped.append(stream.map(stamps[part]))
    error = np.concatenate(mapped) - (true + 0.0003)
    # The first window's point starts from its first message's delay and can only come down: early messages
    # map late by at most their own delay; once a few windows are known, within a millisecond.
    assert np.all(error > -1e-3) and np.max(np.abs(error[stamps.size // 4:])) < 1e-3
    assert stream.clock_map().knots.size <= 30.0 / clocks.ENVELOPE_WINDOW + 2


def test_a_clock_that_stands_still_is_told_from_one_that_runs_off():
    from lidar_sweep.clocks import still_clock
    receive = 100.0 + np.arange(200) * 0.1
    assert still_clock(np.zeros(200), receive) == "stamps"                 # a driver that never stamps
    assert still_clock(5e3 + receive * 1.001, receive) is None              # another clock, drifting: it runs
    assert still_clock(receive - 0.01, np.full(200, 100.0)) == "receive"    # one receive time for all
    assert still_clock(np.zeros(5), np.linspace(0, 0.5, 5)) is None         # too short to tell
    assert still_clock([np.nan, 1.0], [0.0, 2.0]) is None


def test_a_few_stray_stamps_do_not_make_a_running_clock_look_still():
    """The summary said "the receive times do not advance" of a topic whose every fifth stamp was never set, or
    whose messages two clocks stamp: the middle half of each clock's values decides, not their whole spans."""
    from lidar_sweep.clocks import still_clock
    receive = 100.0 + np.arange(200) * 0.1
    stamps = receive - 0.01
    stamps[::5] = 0.0
    assert still_clock(stamps, receive) is None
    two_clocks = receive - 0.01
    two_clocks[::2] -= 18000.0
    assert still_clock(two_clocks, receive) is None
    stuck = np.zeros(200)
    stuck[::7] = receive[::7]          # a stamp that stands still with a few set: still
    assert still_clock(stuck, receive) == "stamps"


def test_a_clock_map_that_leaves_messages_seconds_late_is_told():
    """One offset and drift cannot follow a clock that jumps back 5 s halfway, nor two clocks on one topic: misfits
    counts the messages the map leaves more than DIFFERENT_CLOCK late (bag_to_cloud refuses the map), none on a
    steady clock."""
    from lidar_sweep.clocks import lower_envelope, misfits
    receive = 1000.0 + np.arange(400) * 0.02
    steady = receive - 900.0 - 0.001
    assert misfits(lower_envelope(steady, receive), steady, receive) == 0
    jumped = steady.copy()
    jumped[200:] -= 5.0
    assert misfits(lower_envelope(jumped, receive), jumped, receive) > 0.01 * receive.size
    two_clocks = steady.copy()
    two_clocks[::2] -= 9000.0           # two publishers on one topic, their clocks 2.5 h apart
    assert misfits(lower_envelope(two_clocks, receive), two_clocks, receive) > 0.01 * receive.size


def stalled_stream(stall=(19.95, 21.0)):
    """device_messages as a stalled node meets them: nothing is handled from stall[0] to stall[1] s; then the
    messages sent meanwhile come at once (0.1 ms apart, just before the next one sent) with the receive time the
    clock stood at (a sim clock's thread not caught up yet), and the rest as sent. Returns (true, stamps,
    receive, wall times)."""
    true, stamps, receive = device_messages(seconds=60.0)
    since = true - true[0]
    wall = since + 0.0003
    held = (since >= stall[0]) & (since < stall[1])
    wall[held] = stall[1] + 1e-4 * np.arange(held.sum()) - 0.002
    receive[held] = true[0] + stall[0]
    return true, stamps, receive, wall


def test_what_a_stalled_node_catches_up_on_does_not_move_the_map(monkeypatch):
    true, stamps, receive, wall = stalled_stream()

    def errors():
        live = clocks.LiveStamps("receive", topics=("scan",))
        mapped = np.array([live.map("scan", s, r, wall=w) for s, r, w in zip(stamps, receive, wall)])
        return mapped - (true + 0.0003)

    after = (true - true[0]) > 21.0
    assert np.max(np.abs(errors()[after])) < 1e-3
    # Learnt from, the first message after the stall (the clock stood 50 ms before it was sent) maps the next
    # ones 50 ms early and more (the envelope's newest window follows the line through the two before it), and
    # the burst's up to a second.
    monkeypatch.setattr(clocks, "STOOD_SHARE", 0.0)
    assert np.min(errors()[after]) < -0.04
    monkeypatch.setattr(clocks, "BURST_RATE", np.inf)
    assert np.min(errors()[after]) < -0.5


def test_a_topics_first_message_is_learnt_from_even_when_the_clock_stood():
    live = clocks.LiveStamps("receive")
    for k in range(100):           # scans every 10 ms on a clock 900 s ahead of their stamps: its rate learnt
        live.map("scan", 100.0 + 0.01 * k, 1000.0 + 0.01 * k, wall=0.01 * k)
    # The first angle, 0.2 s later, with the clock standing since the last scan: there is nothing else to map by.
    assert live.map("servo/angle", 101.2, 1000.99, wall=1.19) == pytest.approx(1000.99)
    assert live.map("servo/angle", 101.21, 1001.0, wall=1.2) == pytest.approx(1001.0)


def test_no_receive_time_before_the_first_clock_is_learnt_from():
    # Under sim time ROS time is 0 until the first /clock: messages the node handles before it came have no
    # receive time. Learnt from, a delay of -1.7e9 s was the envelope's minimum (and auto's vote) for a window.
    true, stamps, receive = device_messages(seconds=30.0)
    wall = true - true[0]
    receive[:5] = 0.0
    live = clocks.LiveStamps("receive", topics=("scan",))
    mapped = np.array([live.map("scan", s, r, wall=w) for s, r, w in zip(stamps, receive, wall)])
    assert np.max(np.abs(mapped[10:] - (true[10:] + 0.0003))) < 3e-3
    both = clocks.LiveStamps("auto")
    for s, r, w in zip(stamps, receive, wall):
        both.map("scan", s, r, wall=w)
        both.map("servo/angle", r - 0.001 if r else 0.0, r, wall=w + 1e-3)    # angles on the receive clock
    assert both.mapping is True, both.describe()
