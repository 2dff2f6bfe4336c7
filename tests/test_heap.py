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


MMAP_PROBE = """
import ctypes, sys
from ros2_opennerf.node.heap import Heap
def rss_anon_mb():
    for line in open("/proc/self/status"):
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
if sys.argv[1] == "fixed":
    assert Heap().mmap_above(1 << 20)
libc.free(libc.malloc(4 << 20))  # glibc's dynamic threshold rises to 4 MiB on this free
blocks = [libc.malloc(3 << 20) for _ in range(40)]  # 120 MiB of 3 MiB blocks, the last kept
for b in blocks:
    ctypes.memset(b, 1, 3 << 20)
before = rss_anon_mb()
for b in blocks[:-1]:
    libc.free(b)
print(before - rss_anon_mb())
"""


@needs_glibc
def test_a_fixed_mmap_threshold_hands_freed_blocks_back_and_the_default_keeps_them():
    import subprocess
    import sys

    def returned_mb(mode: str) -> float:  # a process of its own: the threshold is the whole process's
        out = subprocess.run([sys.executable, "-c", MMAP_PROBE, mode], capture_output=True, text=True, check=True)
        return float(out.stdout.strip())

    assert returned_mb("fixed") > 100  # 117 MiB freed, all of it mmapped
    assert returned_mb("dynamic") < 20  # from the heap, under the kept last block
    assert not Heap().mmap_above(0)
