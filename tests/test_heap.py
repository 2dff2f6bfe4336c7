"""The node's heap controls (glibc): arenas limited, free pages handed back, periodic trims."""

import ctypes
import time

import pytest

from ros2_opennerf.node.heap import Heap


def _rss_anon_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("RssAnon:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no RssAnon in /proc/self/status")


heap = Heap()
needs_glibc = pytest.mark.skipif(not heap.available, reason="not a glibc process")


@needs_glibc
def test_trim_hands_freed_heap_memory_back():
    # 4,000 blocks of 16 KiB (below the mmap threshold: they come from the heap), then every other one freed and
    # the last one kept, so the freed memory is not at the heap's top and free() alone does not return it.
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    blocks = [libc.malloc(16384) for _ in range(4000)]
    for b in blocks:
        ctypes.memset(b, 1, 16384)
    for b in blocks[:-1]:
        libc.free(b)
    before = _rss_anon_mb()
    assert heap.trim()
    after = _rss_anon_mb()
    libc.free(blocks[-1])
    assert before - after > 30, (before, after)  # ~62 MiB were freed


@needs_glibc
def test_trim_every_waits_for_its_period_and_zero_never_trims():
    h = Heap()
    assert not h.trim_every(0.0)
    assert not h.trim_every(60.0)  # just made
    h._last_trim = time.monotonic() - 61.0
    assert h.trim_every(60.0) and h.trims == 1
    assert not h.trim_every(60.0)


@needs_glibc
def test_arena_limit_is_applied_and_zero_keeps_the_default():
    assert Heap().limit_arenas(4)
    assert not Heap().limit_arenas(0)
