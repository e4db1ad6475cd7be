"""glibc's heap, set for NumPy's large temporaries (ROS-free; a no-op where the C library is not glibc).

By default glibc serves every allocation of 128 KB or more by a fresh mmap, gives it back to the system when it
is freed, and trims the heap's top whenever 128 KB or more of it is free. The beam pipeline's temporaries are of
that size (a chunk's beams: hundreds of kB to a few MB an array), so each one starts as untouched pages,
faulted in on its first write (some 2 µs a page on this machine). bag_to_cloud keeps them in the heap instead
(keep_freed_memory). Measured ad hoc on a 60 s recording (600 scans, its 4 chunks), each run after a first in
the same process: 3820 page faults a run as glibc comes and 1 with the heap kept (5083 and 4 with
--fixed-frame); CPU, best of 5, interleaved rounds: 28-34 ms against 32-48 ms, 41-46 against 48-75 with
--fixed-frame. On bench_scale's recordings: 1.4 and 0.4 faults a scan. The live node gives back what its bursts
left instead (give_back_freed_memory, every few seconds), so that it does not stay at its peak size.
"""
import ctypes

# mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
# Blocks up to this size from the heap (glibc's most: 32 MiB on 64-bit), and this much free at its top kept.
HEAP_BLOCKS = 32 << 20
KEEP_FREE = 64 << 20

_libc = None


def _glibc():
    """The C library when it is glibc (its soname is libc.so.6 on every Linux), else False."""
    global _libc
    if _libc is None:
        try:
            libc = ctypes.CDLL("libc.so.6")
        except OSError:
            libc = None
        _libc = libc if libc is not None and hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else False
    return _libc


def keep_freed_memory():
    """Serve large blocks from the heap and keep up to KEEP_FREE of it when freed, for the rest of the process
    (its children inherit it). Returns whether glibc took it."""
    libc = _glibc()
    if not libc:
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, HEAP_BLOCKS)) and bool(libc.mallopt(M_TRIM_THRESHOLD, KEEP_FREE))


def give_back_freed_memory():
    """Return the heap's free memory to the system now (glibc keeps what a burst of large temporaries left)."""
    libc = _glibc()
    if libc:
        libc.malloc_trim(0)
