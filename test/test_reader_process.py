"""reader_process: a generator run in a child process, its items, its end state and its errors handed back."""
import os
import signal
import time

import numpy as np
import pytest

from lidar_sweep import reader_process
from lidar_sweep.reader_process import ReaderProcessError


def numbered(count, state):
    for i in range(count):
        state.append(i)      # changes the child's copy only
        yield i, os.getpid(), np.full(100000, i, dtype=np.float32)   # 400 kB: more than one pipe write


def test_items_in_order_and_the_childs_end_state():
    state = []
    received = []

    def consume():
        result = yield from reader_process.iterate(lambda: numbered(12, state), lambda: list(state))
        received.append(result)

    items = list(consume())
    assert [i for i, _, _ in items] == list(range(12))
    assert {pid for _, pid, _ in items} != {os.getpid()}          # read in another process
    for i, _, array in items:
        assert array.dtype == np.float32 and array.shape == (100000,) and np.all(array == i)
        array[0] = -1.0                                           # the caller may change what it gets
    assert received == [list(range(12))]                          # the child's state, not this copy's
    assert state == []


def test_nothing_to_iterate():
    assert list(reader_process.iterate(lambda: iter(()))) == []


class Unreadable(Exception):
    pass


class Unpicklable(Exception):
    def __reduce__(self):
        raise TypeError("cannot pickle")


def failing(error, after):
    for i in range(after):
        yield i
    raise error


def test_an_error_in_the_child_is_raised_here_after_the_items_before_it():
    received = []
    with pytest.raises(Unreadable, match="chunk 3 is corrupt"):
        for item in reader_process.iterate(lambda: failing(Unreadable("chunk 3 is corrupt"), 3)):
            received.append(item)
    assert received == [0, 1, 2]


def test_an_error_that_does_not_pickle_comes_as_its_text():
    with pytest.raises(ReaderProcessError, match="Unpicklable: broken"):
        list(reader_process.iterate(lambda: failing(Unpicklable("broken"), 0)))


def endless():
    while True:
        yield os.getpid()


def gone(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_stopping_early_ends_the_child():
    items = reader_process.iterate(endless)
    child = next(items)
    assert not gone(child)
    items.close()            # what a for loop left by an exception does to the generator
    assert gone(child)       # ended and reaped, not left running or as a zombie


def test_a_child_that_dies_is_an_error_not_a_hang():
    items = reader_process.iterate(endless)
    child = next(items)
    os.kill(child, signal.SIGKILL)
    started = time.monotonic()
    with pytest.raises(ReaderProcessError, match="ended before the end .*exit status -9"):
        for _ in items:
            pass
    assert time.monotonic() - started < 10
    assert gone(child)


def test_without_a_child_process_the_work_is_done_here(monkeypatch):
    import errno
    import multiprocessing.context

    def refused(self):
        raise OSError(errno.EAGAIN, "Resource temporarily unavailable")
    monkeypatch.setattr(multiprocessing.context.ForkProcess, "start", refused)
    state = []
    received = []

    def consume():
        received.append((yield from reader_process.iterate(lambda: numbered(3, state), lambda: list(state))))

    assert [(i, pid) for i, pid, _ in consume()] == [(0, os.getpid()), (1, os.getpid()), (2, os.getpid())]
    assert received == [[0, 1, 2]] and state == [0, 1, 2]
