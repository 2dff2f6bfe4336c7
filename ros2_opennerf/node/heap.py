"""The node process's C heap (glibc's malloc, which torch's CPU tensors and the middleware allocate from).

A long-running node allocates and frees large tensors from several threads: the executor's, the 2D stage's, the
training worker's and torch's intra-op pool. glibc gives each thread that contends an arena of its own (up to 8 per
core), and memory freed in one arena is not reused by another or handed back to the system unless it lies at the top
of its heap. The resident set then follows the history of allocations rather than what the node holds. Two levers,
both node parameters: fewer arenas (``mallopt(M_ARENA_MAX)``, for arenas created after the node starts) and a
periodic ``malloc_trim(0)``, which returns the free pages of every arena to the system. The trim is off by default:
in the soak bench the pages it returned were faulted back in within seconds, so the resident set swung by hundreds
of MB instead of holding its level.

Elsewhere (musl, macOS) there is nothing to tune: :class:`Heap` reports itself unavailable and does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
import time

M_ARENA_MAX = -8
"""glibc's mallopt parameter number for the arena limit (malloc.h)."""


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
