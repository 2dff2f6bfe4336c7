"""The two worker threads: the 2D stage (``Engine.add_keyframe``, then the keyframe cap) and training
(``Engine.train_step``). A worker never dies of what one keyframe or step raises: a refusal (ValueError,
RuntimeError) is counted and warned, anything else is a programming error reported by
:meth:`GuardMixin.internal_error`; then the worker goes on."""

from __future__ import annotations

import os
import queue
import sys
import threading
import time

from opennerf_core.grid_kernels import warm_up
from ros2_opennerf.keyframes import keyframe_nbytes

TRIANGULATE_EVERY = 8
"""Keyframes without depth between two triangulations over the latest ones (Engine.triangulate_window)."""
TRIANGULATE_IDLE_S = 2.0
"""Keyframes without depth still waiting for a triangulation get it once no keyframe came for this long (the end of a
bag, a robot that stopped): else the last few of a bag would train without depth targets or blocks of their own."""
ERROR_PAUSE_S = 1.0
"""A worker waits this long after an error, so a persistent fault is reported, not spun on."""


class WorkersMixin:
    """The 2D-stage and training workers of the node."""

    def _start_workers(self) -> None:
        self._without_depth_since = 0
        self._last_keyframe_t = time.monotonic()
        self._workers = [
            threading.Thread(target=self._keyframe_worker, name="opennerf-2d", daemon=True),
            threading.Thread(target=self._training_worker, name="opennerf-train", daemon=True),
        ]
        for w in self._workers:
            w.start()

    def _take_labels(self) -> None:
        with self._labels_lock:
            labels, self._pending_labels = self._pending_labels, None
        if labels is not None:
            self.engine.set_labels(labels)

    def _lower_priority(self) -> None:
        """Make the calling worker thread nicer by ``worker_nice`` (Linux schedules threads by their own nice value;
        threads it starts inherit it), so that on a small CPU the executor's callbacks and queries run first."""
        nice = self._params["worker_nice"]
        if nice <= 0 or not hasattr(os, "setpriority") or not sys.platform.startswith("linux"):
            return
        tid = threading.get_native_id()
        try:
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
        except OSError as exc:
            self.warn("worker_nice", f"worker_nice {nice}: could not lower {threading.current_thread().name}'s "
                      f"priority ({exc}); expected a Linux thread that may raise its nice value")

    def _keyframe_worker(self) -> None:
        self._lower_priority()
        while not self._stop.is_set():
            try:
                frame = self._keyframes.get(timeout=0.1)
            except queue.Empty:
                frame = None
            try:
                if frame is None:
                    self._triangulate_when_idle()
                else:
                    self._process_keyframe(frame)
                    self._last_keyframe_t = time.monotonic()
            except (ValueError, RuntimeError) as exc:
                what = "triangulation" if frame is None else f"keyframe at {frame.stamp_ns} ns"
                self.reject("2d stage", f"{what}: {exc}")
            except Exception as exc:  # noqa: BLE001 - reported with its traceback; the worker goes on
                self.internal_error("2D-stage worker", exc)
                self._stop.wait(ERROR_PAUSE_S)

    def _process_keyframe(self, frame) -> None:
        self._take_labels()
        while self.engine.config.backend == "simulated" and not self.engine.labels.objects:
            if self._stop.wait(0.1):
                return
            self._take_labels()
            self.warn("waiting for labels", f"simulated backend: waiting for {self._params['labels_topic']} "
                      "(std_msgs/String SceneLabels JSON, transient local) before the 2D stage")
        t0 = time.perf_counter()
        knowledge = self.engine.add_keyframe(frame)
        self.keyframe_seconds.append(time.perf_counter() - t0)
        kept = self.engine.store.keyframes[-1].frame
        nbytes = keyframe_nbytes(kept.rgb, kept.depth, kept.gt_objects, kept.gt_parts, kept.gt_depth,
                                 knowledge.background, *knowledge.rows.values())
        self.buffer.add(kept.pose_c2w, nbytes)
        for position in self.buffer.evictions():
            self.engine.remove_keyframe(position)
            self.count("keyframes_dropped_at_cap")
        if kept.depth is None:
            # No depth camera: every TRIANGULATE_EVERY new keyframes, triangulate the latest ones with their poses
            # (sparse geometry; pycolmap runs without the engine lock, so training goes on meanwhile).
            self._without_depth_since += 1
            if self._without_depth_since >= TRIANGULATE_EVERY:
                self._without_depth_since = 0
                self.engine.triangulate_keyframes()

    def _triangulate_when_idle(self) -> None:
        """Triangulate the keyframes without depth that came since the last triangulation once none came for
        TRIANGULATE_IDLE_S."""
        if self._without_depth_since and time.monotonic() - self._last_keyframe_t >= TRIANGULATE_IDLE_S:
            self._without_depth_since = 0
            self.engine.triangulate_keyframes()

    def can_train(self) -> bool:
        p = self._params
        limit = p["max_train_steps"]
        return (p["training_enabled"] and len(self.engine.store) >= p["min_keyframes"]
                and (limit == 0 or self.engine.step_count < limit))

    def _training_worker(self) -> None:
        self._lower_priority()
        if self.engine.device.type == "cpu":
            warm_up()  # compile the grid reads while the first keyframes arrive, not in the first step (~6-30 s)
        while not self._stop.is_set():
            if not self.can_train():
                self._stop.wait(0.05)
                continue
            try:
                self.engine.train_step()
                self.heap.trim_every(self._params["heap_trim_period_s"])
            except (ValueError, RuntimeError) as exc:
                self.reject("training", f"training step {self.engine.step_count}: {exc}")
                self._stop.wait(ERROR_PAUSE_S)
            except Exception as exc:  # noqa: BLE001 - reported with its traceback; the worker goes on
                self.internal_error("training worker", exc)
                self._stop.wait(ERROR_PAUSE_S)

    def stop_workers(self, timeout_s: float = 30.0) -> None:
        """Stop the workers (a 2D stage or training step in progress finishes first)."""
        self._stop.set()
        for w in self._workers:
            w.join(timeout=timeout_s)
