"""The node's 2D-stage worker triangulates the keyframes without depth left over at the end of a bag."""

import time

from ros2_opennerf.node.workers import TRIANGULATE_IDLE_S, WorkersMixin


class Engine:
    def __init__(self) -> None:
        self.triangulations = 0

    def triangulate_keyframes(self) -> int:
        self.triangulations += 1
        return 3


class Worker(WorkersMixin):
    def __init__(self) -> None:
        self.engine = Engine()
        self._without_depth_since = 0
        self._last_keyframe_t = time.monotonic()


def test_keyframes_left_over_are_triangulated_once_no_keyframe_came_for_a_while():
    w = Worker()
    w._triangulate_when_idle()
    assert w.engine.triangulations == 0  # none waiting
    w._without_depth_since = 3  # three keyframes since the last triangulation, the latest just now
    w._triangulate_when_idle()
    assert w.engine.triangulations == 0
    w._last_keyframe_t = time.monotonic() - TRIANGULATE_IDLE_S
    w._triangulate_when_idle()
    assert w.engine.triangulations == 1 and w._without_depth_since == 0
    w._triangulate_when_idle()
    assert w.engine.triangulations == 1  # once
