"""The node's services: ``~/query`` (opennerf_interfaces/srv/Query) and ``~/save_checkpoint`` (std_srvs/Trigger).

Queries run in a reentrant callback group, so several are answered at once; each reads an ``Engine.snapshot()``
(copied under the engine lock in milliseconds, reused while training advanced fewer than
``snapshot_max_age_steps``), never the live field, and the text embeddings come from the engine's LRU cache.
A request is checked field by field first (:func:`parse_request`); a bad one gets ``success = False`` with the
field and what was expected, counted under ``rejected["query"]``."""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import msg_adapters
from opennerf_core.sfm.tum import write_tum

MAX_TEXT = 500
"""Longest query text (characters)."""
MAX_VIEW_PIXELS = 4096 * 4096
"""Largest view a query may ask to render."""


class QueryRejected(ValueError):
    """A request the node refuses; the message names the field and what was expected."""


@dataclass
class QueryRequest:
    """A checked Query request."""

    text: str
    level: str
    threshold: float
    negatives: list[str]
    max_points: int
    view: tuple[np.ndarray, np.ndarray, int, int] | None
    render_image: bool


def view_from_request(camera: Any, view_pose: Any) -> tuple[np.ndarray, np.ndarray, int, int] | None:
    """(K [3, 3], c2w [4, 4], width, height) from a request's camera and pose; None for an empty camera."""
    if int(camera.width) == 0:
        return None
    w, h = int(camera.width), int(camera.height)
    if h <= 0 or w * h > MAX_VIEW_PIXELS or w > 16384 or h > 16384:
        raise QueryRejected(f"camera: size {w}x{h}: expected width and height in 1..4096 (width 0 = latest view)")
    K = np.asarray(camera.k, dtype=np.float64)
    if K.size != 9:
        raise QueryRejected(f"camera.k: {K.size} values; expected 9")
    K = K.reshape(3, 3)
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise QueryRejected(f"camera.k: fx = {K[0, 0]}, fy = {K[1, 1]}: expected finite focal lengths > 0")
    try:
        c2w = msg_adapters.pose_to_matrix(view_pose)
    except ValueError as exc:
        raise QueryRejected(f"view_pose: {exc}; expected a finite unit quaternion") from None
    if not np.all(np.isfinite(c2w)):
        raise QueryRejected("view_pose: position is not finite")
    return K, c2w, w, h


def parse_request(request: Any, levels: tuple[str, ...]) -> QueryRequest:
    """Check every field of a Query request; QueryRejected names the first bad one."""
    text = str(request.text or "").strip()
    if not text:
        raise QueryRejected("text is empty: expected a phrase such as 'mug'")
    if len(text) > MAX_TEXT:
        raise QueryRejected(f"text is {len(text)} characters long: expected at most {MAX_TEXT}")
    level = str(request.level or "").strip() or "auto"
    if level not in ("auto", *levels):
        raise QueryRejected(f"level {level[:40]!r}: expected one of auto, {', '.join(levels)}")
    threshold = float(request.threshold)
    if not math.isfinite(threshold):
        raise QueryRejected(f"threshold {threshold}: expected a finite number (<= 0: the configured default)")
    negatives = [str(n).strip() for n in request.negatives]
    if any(not n for n in negatives):
        raise QueryRejected("negatives: an empty phrase; expected non-empty phrases (or no negatives)")
    if any(len(n) > MAX_TEXT for n in negatives) or len(negatives) > 64:
        raise QueryRejected(f"negatives: expected at most 64 phrases of at most {MAX_TEXT} characters")
    view = view_from_request(request.camera, request.view_pose)
    return QueryRequest(text, level, max(threshold, 0.0), negatives, int(request.max_points), view,
                        bool(request.render_image))


def fill_response(response: Any, result: Any, frame_id: str, stamp_ns: int) -> None:
    """QueryResult -> Query response fields (cloud, images, box, centroid, found, score, candidates)."""
    from geometry_msgs.msg import Point

    from opennerf_core.outputs import overlay

    response.success = True
    response.cloud = msg_adapters.pointcloud2_from_arrays(
        np.asarray(result.points, np.float32).reshape(-1, 3), result.colors, result.relevancy, frame_id=frame_id,
        stamp_ns=stamp_ns)
    response.num_points = int(len(result.points))
    response.max_relevancy = float(result.max_relevancy) if math.isfinite(result.max_relevancy) else 0.0
    response.level_used = result.level_used
    c = np.asarray(result.centroid, np.float64).reshape(-1)
    response.centroid.x, response.centroid.y, response.centroid.z = (float(v) for v in c[:3])
    T = np.eye(4)
    if result.box is not None:
        T[:3, :3], T[:3, 3] = result.box.rotation, result.box.center
        response.box_size.x, response.box_size.y, response.box_size.z = (float(v) for v in result.box.size)
    else:  # not found: an empty box (zero size, identity orientation)
        response.box_size.x = response.box_size.y = response.box_size.z = 0.0
    response.box_pose = msg_adapters.matrix_to_pose(T)
    response.found = bool(getattr(result, "found", True))
    score = float(getattr(result, "score", float("nan")))
    response.score = score if math.isfinite(score) else 0.0
    centroids = np.asarray(getattr(result, "candidate_centroids", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    scores = np.asarray(getattr(result, "candidate_scores", np.zeros(0)), np.float32).reshape(-1)
    response.candidate_centroids = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in centroids]
    response.candidate_scores = [float(s) if math.isfinite(s) else 0.0 for s in scores[: len(centroids)]]
    if result.image is not None:
        image = np.ascontiguousarray(result.image, dtype=np.float32)
        response.relevancy = msg_adapters.numpy_to_image(image, "32FC1", stamp_ns, frame_id)
        if result.view_rgb is not None:
            blended = overlay(result.view_rgb, image, threshold=result.threshold)
            response.overlay = msg_adapters.numpy_to_image(blended, "rgb8", stamp_ns, frame_id)


class ServicesMixin:
    """The Query and save_checkpoint services of the node."""

    def answer(self, request: Any):
        """Run one query request -> (QueryResult, snapshot step); raises QueryRejected / ValueError naming the field."""
        q = parse_request(request, tuple(self.engine.config.field.levels))
        if self.engine.model is None:
            raise QueryRejected(
                f"not ready: {len(self.engine.store)} of min_keyframes {self._params['min_keyframes']} keyframes, "
                "training has not started; retry when ~/status reports ready")
        snap = self.engine.snapshot(max_age_steps=self._params["snapshot_max_age_steps"])
        result = self.engine.query(q.text, level=q.level, threshold=q.threshold, negatives=q.negatives or None,
                                   max_points=q.max_points, view=q.view, render_image=q.render_image, snapshot=snap)
        return result, snap.step

    def _on_query(self, request: Any, response: Any) -> Any:
        self.count("queries")
        t0 = time.perf_counter()
        try:
            result, step = self.answer(request)
            t_answer = time.perf_counter() - t0
            fill_response(response, result, self.fixed_frame, self.get_clock().now().nanoseconds)
        except ValueError as exc:
            response.success, response.message = False, str(exc)
            self.reject("query", f"~/query {str(request.text)[:60]!r} refused: {exc}")
            if not str(request.text).strip():
                self.guarded("~/markers", self.visualization.clear)()  # an empty query clears ~/markers
            return response
        except Exception as exc:  # noqa: BLE001 - a failed response, not a dead node
            self.internal_error("~/query", exc)
            response.success, response.message = False, f"internal error: {type(exc).__name__}: {exc}"
            return response
        response.message = (f"{response.num_points} points at level {result.level_used} (threshold "
                            f"{result.threshold:.3f}, training step {step})")
        if self._params["publish_results"]:
            # The answer stands even if publishing its topics fails (reported like any callback's error).
            self.guarded("~/query results", self._publish_results)(request, result, response)
        self.query_seconds.append((t_answer, time.perf_counter() - t0))
        return response

    def _publish_results(self, request: Any, result: Any, response: Any) -> None:
        with self._publish_lock:  # the ~/ topics show one query's cloud, relevancy and overlay together
            self.cloud_pub.publish(response.cloud)
            if result.image is not None:
                self.relevancy_pub.publish(response.relevancy)
                self.overlay_pub.publish(response.overlay)
            self.visualization.publish_answer(request, result, response)

    def save_checkpoint_now(self) -> Path:
        """Write the checkpoint to ``checkpoint_path`` and ``trajectory.tum`` beside it (the poses of every keyframe
        the node has trained on, those dropped at ``max_keyframes`` included); ValueError when training has not
        started, OSError when the file cannot be written."""
        if self.engine.model is None:
            raise ValueError("nothing to save: training has not started")
        path = Path(os.path.expanduser(self._params["checkpoint_path"]))
        path.parent.mkdir(parents=True, exist_ok=True)
        with self._save_lock:  # ~/save_checkpoint and the exit save never write the same file at once
            # Held for the whole write: on CPU the state dict aliases the live weights that training updates.
            with self.engine.lock:
                self.engine.save_checkpoint(str(path))
                stamps, poses = self.engine.store.trajectory()
            # The trajectory of the keyframes the field was trained on (TUM, optical frame in the fixed frame).
            write_tum(path.parent / "trajectory.tum", [s * 1e-9 for s in stamps], poses)
        return path

    def _on_save(self, request: Any, response: Any) -> Any:
        try:
            path = self.save_checkpoint_now()
        except OSError as exc:
            response.success, response.message = False, f"checkpoint_path {self._params['checkpoint_path']}: {exc}"
            self.reject("save_checkpoint", response.message)
            return response
        except ValueError as exc:
            response.success, response.message = False, str(exc)
            return response
        except Exception as exc:  # noqa: BLE001 - a failed response, not a dead node
            self.internal_error("~/save_checkpoint", exc)
            response.success, response.message = False, f"internal error: {type(exc).__name__}: {exc}"
            return response
        response.success, response.message = True, str(path)
        return response

