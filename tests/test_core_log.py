"""The algorithm's log lines reach the node's ROS log (the map's evictions at its cap are logged there)."""

import logging

from ros2_opennerf.node.core_log import forward_core_logs, stop_forwarding


class FakeRosLogger:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, msg: str) -> None:
        self.lines.append(("info", msg))

    def warning(self, msg: str) -> None:
        self.lines.append(("warning", msg))

    def error(self, msg: str) -> None:
        self.lines.append(("error", msg))


def test_core_records_reach_the_ros_logger_at_their_severity_until_stopped():
    ros = FakeRosLogger()
    handler = forward_core_logs(ros)
    try:
        logging.getLogger("opennerf_core.map").info("map at its cap (%.0f MB): dropped %d blocks", 1024, 7)
        logging.getLogger("opennerf_core.engine").warning("careful")
        logging.getLogger("opennerf_core.map").debug("not this")
        logging.getLogger("elsewhere").warning("nor this")
    finally:
        stop_forwarding(handler)
    logging.getLogger("opennerf_core.map").info("after")
    assert ros.lines == [("info", "opennerf_core.map: map at its cap (1024 MB): dropped 7 blocks"),
                         ("warning", "opennerf_core.engine: careful")]
