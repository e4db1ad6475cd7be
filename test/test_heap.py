"""lidar_sweep.heap: with keep_freed_memory, a large temporary freed and made again reuses its pages (no new
page faults); as glibc comes, each one is fresh pages. Each case in a process of its own."""
import subprocess
import sys

import pytest

from lidar_sweep import heap

PROGRAM = r"""
import resource, sys
import numpy as np
from lidar_sweep import heap
if sys.argv[1] == "keep":
    assert heap.keep_freed_memory()
def temporaries():
    # A chunk's temporaries: arrays of 1 to 4 MiB made one after the other, then freed (10 chunks).
    for _ in range(10):
        arrays = []
        for mebibytes in (1, 2, 3, 4):
            array = np.empty(mebibytes << 17)
            array[:] = 1.0                 # touch every page
            arrays.append(array)
        del array
        while arrays:
            arrays.pop()
temporaries()                          # the first chunk faults its pages in either way
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
temporaries()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def faults(mode):
    result = subprocess.run([sys.executable, "-c", PROGRAM, mode], stdout=subprocess.PIPE, check=True,
                            universal_newlines=True, timeout=60)
    return int(result.stdout.split()[-1])


@pytest.mark.skipif(not heap._glibc(), reason="the C library is not glibc: keep_freed_memory does nothing")
def test_large_temporaries_reuse_their_pages_once_the_heap_keeps_them():
    # 10 chunks of 2560 pages: as glibc comes, most are faulted in again, chunk after chunk.
    assert faults("default") > 10 * 1000
    assert faults("keep") < 500
    heap.give_back_freed_memory()       # callable, returns nothing


def test_without_glibc_the_heap_is_left_as_it_comes(monkeypatch):
    """No libc.so.6 to open (another C library): keep_freed_memory says so and changes nothing, and giving
    memory back does nothing; neither raises."""
    def cdll(name, *args, **kwargs):
        raise OSError("%s: cannot open shared object file" % name)

    monkeypatch.setattr(heap.ctypes, "CDLL", cdll)
    monkeypatch.setattr(heap, "_libc", None)
    assert heap.keep_freed_memory() is False
    heap.give_back_freed_memory()
