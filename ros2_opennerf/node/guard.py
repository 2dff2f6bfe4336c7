"""Error handling of every callback in one place: nothing a callback raises reaches rclpy's executor (which would
re-raise it and end the node).

- A refused input (:class:`~ros2_opennerf.node.edge.InputRejected` or any ValueError) is logged throttled with the
  topic and the reason, and counted under ``rejected`` (by reason) in ``~/status``.
- Any other exception is a programming error: logged with its traceback once per distinct site (callback, type,
  file and line), then throttled like the rest, and counted under ``rejected["internal error"]``. Never silent.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

from ros2_opennerf.node.edge import InputRejected

INTERNAL = "internal error"
"""The ``rejected`` key of programming errors."""


class GuardMixin:
    """Warnings, rejection counts and the callback wrapper of the node."""

    def _init_guard(self) -> None:
        self.warnings: deque[str] = deque(maxlen=500)
        """Every warning raised (throttling applies to the log only), newest last."""
        self.warning_counts: Counter = Counter()
        self.rejected: Counter = Counter()
        """reason -> inputs refused for it (``rejected`` in ~/status)."""
        self.counters: Counter = Counter()
        """frames_received, frames_assembled, keyframes_selected, keyframes_skipped, queries, ..."""
        self.error_sites: set[tuple[str, str, str, int]] = set()
        """(where, exception type, file, line) of each programming error logged with its traceback."""
        self._warned_at: dict[str, float] = {}
        self._guard_lock = threading.Lock()  # callbacks and queries run in several threads

    def count(self, key: str, n: int = 1) -> None:
        with self._guard_lock:
            self.counters[key] += n

    def warn(self, key: str, message: str) -> None:
        """A warning naming the input and what was expected; logged at most once per ``warn_throttle_s`` per key."""
        now = time.monotonic()
        with self._guard_lock:
            self.warnings.append(message)
            self.warning_counts[key] += 1
            repeats = self.warning_counts[key]
            due = now - self._warned_at.get(key, -math.inf) >= self._params["warn_throttle_s"]
            if due:
                self._warned_at[key] = now
        if due:
            self.get_logger().warning(message + (f" ({repeats} so far)" if repeats > 1 else ""))

    def reject(self, reason: str, message: str) -> None:
        """An input refused for ``reason``: counted in ~/status ``rejected`` and warned (throttled per reason)."""
        with self._guard_lock:
            self.rejected[reason] += 1
        self.warn(f"rejected {reason}", f"rejected ({reason}): {message}")

    def internal_error(self, where: str, exc: BaseException) -> None:
        """A programming error in ``where``: traceback logged once per site, counted, and the node goes on."""
        frames = traceback.extract_tb(exc.__traceback__)
        last = frames[-1] if frames else None
        site = (where, type(exc).__name__, last.filename if last else "?", last.lineno if last else 0)
        with self._guard_lock:
            self.rejected[INTERNAL] += 1
            first = site not in self.error_sites
            self.error_sites.add(site)
        if first:
            text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
            self.get_logger().error(f"{where}: internal error {type(exc).__name__}: {exc} (logged once for this "
                                    f"site; the node goes on)\n{text}")
        self.warn(f"internal {site}", f"{where}: internal error {type(exc).__name__}: {exc}")

    def guarded(self, where: str, handle: Callable[..., Any]) -> Callable[..., None]:
        """``handle`` wrapped for a subscription or timer: whatever it raises is reported, never re-raised."""

        def callback(*args: Any) -> None:
            try:
                handle(*args)
            except InputRejected as exc:
                self.reject(exc.reason, f"{where}: {exc}")
            except ValueError as exc:
                self.reject("invalid message", f"{where}: {exc}")
            except Exception as exc:  # noqa: BLE001 - the point: no input may end the node
                if not self.context.ok():
                    return  # the node is stopping (a signal shut the context down): publishing fails, nothing else
                self.internal_error(where, exc)

        callback.__name__ = f"guarded_{getattr(handle, '__name__', 'callback')}"
        return callback
