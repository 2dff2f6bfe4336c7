"""The algorithm's log lines (Python ``logging`` under ``opennerf_core``: the map's evictions at its memory cap,
the surface cloud kept to its share) in the node's ROS log, where an operator reads them. Without this, Python's
default drops everything below a warning."""

from __future__ import annotations

import logging
from typing import Any

CORE_LOGGER = "opennerf_core"


class RosLogHandler(logging.Handler):
    """Hands ``logging`` records to an rclpy logger at the matching severity."""

    def __init__(self, ros_logger: Any) -> None:
        super().__init__(logging.INFO)
        self._ros = ros_logger

    def emit(self, record: logging.LogRecord) -> None:
        try:
            message = f"{record.name}: {record.getMessage()}"
            if record.levelno >= logging.ERROR:
                self._ros.error(message)
            elif record.levelno >= logging.WARNING:
                self._ros.warning(message)
            else:
                self._ros.info(message)
        except Exception:  # noqa: BLE001 - a log line must never break the code that logs
            self.handleError(record)


def forward_core_logs(ros_logger: Any) -> RosLogHandler:
    """Send ``opennerf_core``'s records of INFO and above to ``ros_logger``; returns the handler (remove it with
    :func:`stop_forwarding` when the node goes)."""
    core = logging.getLogger(CORE_LOGGER)
    handler = RosLogHandler(ros_logger)
    core.addHandler(handler)
    if core.getEffectiveLevel() > logging.INFO:
        core.setLevel(logging.INFO)
    return handler


def stop_forwarding(handler: RosLogHandler | None) -> None:
    if handler is not None:
        logging.getLogger(CORE_LOGGER).removeHandler(handler)


__all__ = ["RosLogHandler", "forward_core_logs", "stop_forwarding"]
