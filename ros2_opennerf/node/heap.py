"""The node process's C heap (glibc's malloc, which torch's CPU tensors and the middleware allocate from).

A long-running node allocates and frees large tensors from several threads: the executor's, the 2D stage's, the
training worker's and torch's intra-op pool. glibc gives each thread that contends an arena of its own (up to 8 per
core), and memory freed in one arena is not reused by another or handed back to the system unless it lies at the top
of its heap. The resident set then follows the history of allocations rather than what the node holds. Two levers,
both node parameters: fewer arenas (``mallopt(M_ARENA_MAX)``, for arenas created after the node starts) and a
periodic ``malloc_trim(0)``, which returns the free pages of every arena to the system. The trim is off by default:
in the soak bench the pages it returned were faulted back in within seconds, so the resident set swung by hundreds
of MB instead of holding its level. A third lever is the mmap threshold (``mallopt(M_MMAP_THRESHOLD)``): glibc
serves blocks above it with mmap, which hands them back to the system on free. Its default starts at 128 KiB and rises
to the size of each mmapped block freed, up to 32 MiB, so that a node's tensors of a few MB soon come from the heaps,
where they strand memory. A fixed threshold keeps them mmapped, at the cost of fresh pages on every allocation.

Elsewhere (musl, macOS) there is nothing to tune: :class:`Heap` reports itself unavailable and does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
import time

M_ARENA_MAX = -8
"""glibc's mallopt parameter number for the arena limit (malloc.h)."""
M_MMAP_THRESHOLD = -3
M_TRIM_THRESHOLD = -1
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024
"""glibc's largest mmap threshold on 64-bit systems (DEFAULT_MMAP_THRESHOLD_MAX)."""


class Heap:
    """glibc's heap controls, when the process runs on glibc."""

    def __init__(self) -> None:
        self._libc = None
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            libc.malloc_trim.argtypes = [ctypes.c_size_t]
            libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
            self._libc = libc
        except (OSError, AttributeError):
            pass  # not glibc
        self._lock = threading.Lock()
        self._last_trim = time.monotonic()
        self.trims = 0

    @property
    def available(self) -> bool:
        return self._libc is not None

    def limit_arenas(self, count: int) -> bool:
        """At most ``count`` malloc arenas from now on (0 keeps glibc's default); True if applied."""
        if count <= 0 or self._libc is None:
            return False
        return bool(self._libc.mallopt(M_ARENA_MAX, int(count)))

    def mmap_above(self, size: int) -> bool:
        """Serve every block of at least ``size`` bytes (0 < size <= 32 MiB) with mmap from now on, and trim a heap's
        top when that much of it is free (a fixed ``M_MMAP_THRESHOLD`` and ``M_TRIM_THRESHOLD``, which also stops
        glibc's dynamic threshold); 0 keeps glibc's default. True if applied."""
        if size <= 0 or self._libc is None:
            return False
        size = int(min(size, MMAP_THRESHOLD_MAX))
        return bool(self._libc.mallopt(M_MMAP_THRESHOLD, size)) and bool(self._libc.mallopt(M_TRIM_THRESHOLD, size))

    def trim(self) -> bool:
        """Return free heap pages of every arena to the system; True if some were."""
        if self._libc is None:
            return False
        with self._lock:
            self._last_trim = time.monotonic()
            self.trims += 1
            return bool(self._libc.malloc_trim(0))

    def trim_every(self, period_s: float) -> bool:
        """:meth:`trim` if ``period_s`` (> 0) has passed since the last trim; True if it trimmed."""
        if period_s <= 0 or self._libc is None or time.monotonic() - self._last_trim < period_s:
            return False
        self.trim()
        return True
