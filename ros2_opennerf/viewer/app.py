"""The viewer: one viser server with the map, the keyframes' frustums, a query panel and the answers.

viser's GUI callbacks only put a job on a queue; one worker thread answers queries and edits the scene (handles are
kept and updated in place or removed), so the page never waits for a query and answers are drawn in order. A second
thread redraws the map when the source's map version changes (the live node's map grows).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ros2_opennerf.viewer.model import CameraView, MapState, ViewerAnswer, highlight_colors, point_spacing
from ros2_opennerf.visualization import box_edges, query_color

LOG = logging.getLogger("opennerf.viewer")

MAP_POLL_S = 0.5
"""How often the map thread looks at the source's map version."""


@dataclass
class ShownAnswer:
    """An answer on screen: its colour and the scene and GUI handles to remove it with."""

    answer_id: int
    answer: ViewerAnswer
    color: tuple[int, int, int]
    handles: list[Any] = field(default_factory=list)
    gui: list[Any] = field(default_factory=list)
    shown_at: float = 0.0
    """time.perf_counter() when its scene nodes were sent"""


def quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> [4] quaternion (w, x, y, z), viser's order."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat()
    return np.array([w, x, y, z])


class ViewerApp:
    """Serve ``source`` (see :mod:`ros2_opennerf.viewer.sources`) on ``http://host:port``."""

    def __init__(self, source: Any, host: str = "127.0.0.1", port: int = 8080, max_map_points: int = 400_000) -> None:
        import viser

        self.source = source
        self.max_map_points = int(max_map_points)
        self.server = viser.ViserServer(host=host, port=port, label="ros2-opennerf", verbose=False)
        self.port = self.server.get_port()
        self.shown: dict[int, ShownAnswer] = {}
        """answer id -> what is on screen (the worker thread edits it; read it under ``lock``)"""
        self.lock = threading.Lock()
        self.errors: list[str] = []
        """query errors shown to the user, newest last"""
        self.answered = threading.Event()
        """set each time an answer (or an error) has been drawn"""
        self._jobs: queue.Queue = queue.Queue()
        self._next_id = 1
        self._colors_used = 0
        self._stop = threading.Event()
        self._map_handle: Any = None
        self._map_version: int | None = None
        self.point_size = 0.01
        self._build_gui()
        self.server.scene.set_up_direction("+z")  # the fixed frame is gravity-aligned (REP 103)
        state, views = source.map_state(), source.views()
        self._draw_map(state)
        self._place_camera(state, views)
        self._draw_views(views)
        self._threads = [threading.Thread(target=self._work, name="opennerf-viewer-worker", daemon=True),
                         threading.Thread(target=self._watch_map, name="opennerf-viewer-map", daemon=True)]
        for t in self._threads:
            t.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    # --- GUI ---
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", show_logo=False)
        gui.add_markdown("**ros2-opennerf**: ask the map")
        self.query_text = gui.add_text("Query", "", hint="a phrase such as 'mug'; Enter or Ask")
        self.level = gui.add_dropdown("Level", tuple(self.source.levels), initial_value="auto")
        self.threshold = gui.add_slider("Threshold", min=0.0, max=1.0, step=0.01, initial_value=0.0,
                                        hint="relevancy threshold of the segmented points; 0 = the default "
                                             "(relative to the map's relevancy)")
        self.ask_button = gui.add_button("Ask")
        self.clear_button = gui.add_button("Clear all")
        self.status = gui.add_markdown("No query yet.")
        self.answers_folder = gui.add_folder("Answers")
        self.ask_button.on_click(lambda _: self.submit(self.query_text.value))
        self.clear_button.on_click(lambda _: self._jobs.put(("clear",)))

    def submit(self, text: str, level: str | None = None, threshold: float | None = None) -> None:
        """Queue a query (the GUI's Ask; tests and the bench call it too)."""
        self._jobs.put(("query", str(text), level or self.level.value,
                        float(self.threshold.value if threshold is None else threshold)))

    def remove(self, answer_id: int) -> None:
        """Queue the removal of one answer."""
        self._jobs.put(("remove", int(answer_id)))

    # --- the worker: answers and scene edits, in order ---
    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                job = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                if job[0] == "query":
                    self.ask(job[1], job[2], job[3])
                elif job[0] == "remove":
                    self._remove(job[1])
                elif job[0] == "clear":
                    for answer_id in list(self.shown):
                        self._remove(answer_id)
                    self.status.content = "Cleared."
            except Exception as exc:  # noqa: BLE001 - shown to the user; the worker must keep serving
                LOG.exception("viewer job %s failed", job[0])
                self._error(f"{job[0]} failed: {exc}")

    def ask(self, text: str, level: str = "auto", threshold: float = 0.0) -> ShownAnswer | None:
        """Answer ``text`` and draw it (runs on the worker thread; also callable directly, e.g. by the bench).
        Returns what is shown, or None when the query was refused (the reason is in the status line)."""
        text = text.strip()
        if not text:
            self._error("The query is empty: type a phrase such as 'mug'.")
            return None
        t0 = time.perf_counter()
        try:
            answer = self.source.query(text, level=level, threshold=threshold)
        except ValueError as exc:
            self._error(f"'{text}' refused: {exc}")
            return None
        color = query_color(self._colors_used)
        self._colors_used += 1
        shown = self._draw_answer(answer, color)
        shown.answer.seconds = time.perf_counter() - t0
        self.status.content = f"**{text}**: {answer.summary()}"
        self._describe(shown)
        self.answered.set()
        return shown

    def _error(self, message: str) -> None:
        self.errors.append(message)
        self.status.content = message
        self.answered.set()

    def _draw_answer(self, answer: ViewerAnswer, color: tuple[int, int, int]) -> ShownAnswer:
        scene = self.server.scene
        answer_id = self._next_id
        self._next_id += 1
        shown = ShownAnswer(answer_id, answer, color)
        base = f"/answers/{answer_id}"
        if len(answer.points):
            shown.handles.append(scene.add_point_cloud(
                f"{base}/points", points=answer.points, colors=highlight_colors(answer.relevancy, color),
                point_size=self.point_size * 1.6, point_shape="circle", precision="float32"))
        if answer.box is not None:
            box = answer.box
            size = np.maximum(np.asarray(box.size, np.float64), 1e-4)
            shown.handles.append(scene.add_line_segments(
                f"{base}/box", points=box_edges(box.center, box.rotation, size).astype(np.float32), colors=color,
                thickness=2.5, thickness_units="screen"))
            top = np.asarray(box.center) + np.asarray(box.rotation)[:, 2] * size[2] / 2.0
            label_at = top
        else:
            label_at = np.asarray(answer.centroid, np.float64)
        label = f"{answer.text}: {answer.summary().split(',')[0]}"
        shown.handles.append(scene.add_label(f"{base}/label", label, position=tuple(float(v) for v in label_at),
                                             anchor="bottom-center"))
        shown.shown_at = time.perf_counter()
        with self.lock:
            self.shown[answer_id] = shown
        return shown

    def _describe(self, shown: ShownAnswer) -> None:
        r, g, b = shown.color
        with self.answers_folder:
            folder = self.server.gui.add_folder(f"{shown.answer_id}. {shown.answer.text}")
        with folder:
            text = self.server.gui.add_markdown(
                f"<span style='color: rgb({r},{g},{b})'>&#9632;</span> {shown.answer.summary()}")
            button = self.server.gui.add_button("Remove")
        button.on_click(lambda _, answer_id=shown.answer_id: self.remove(answer_id))
        shown.gui = [button, text, folder]

    def _remove(self, answer_id: int) -> None:
        with self.lock:
            shown = self.shown.pop(answer_id, None)
        if shown is None:
            return
        for handle in [*shown.handles, *shown.gui]:
            handle.remove()

    # --- the map and the keyframes ---
    def _draw_map(self, state: MapState) -> None:
        points, colors = state.points, state.colors
        if len(points) > self.max_map_points:  # keep what a browser draws bounded; a fixed subsample per map
            keep = np.random.default_rng(0).choice(len(points), self.max_map_points, replace=False)
            points, colors = points[keep], colors[keep]
        if len(points):
            self.point_size = point_spacing(points) * 1.2
        if self._map_handle is not None and len(points):
            self._map_handle.points = np.asarray(points, np.float32)
            self._map_handle.colors = np.asarray(colors, np.uint8)
            self._map_handle.point_size = self.point_size
        elif len(points):
            self._map_handle = self.server.scene.add_point_cloud(
                "/map", points=np.asarray(points, np.float32), colors=np.asarray(colors, np.uint8),
                point_size=self.point_size, point_shape="square")
        self._map_version = state.version
        self.map_points = len(state.points)

    def _place_camera(self, state: MapState, views: list[CameraView]) -> None:
        """Where a new page looks from: above the map, from between the keyframes, towards the map's centre."""
        if not len(state.points):
            return
        center = np.median(state.points, axis=0).astype(np.float64)
        radius = float(np.percentile(np.linalg.norm(state.points - center, axis=1), 90)) or 1.0
        self._scale = radius
        # From the side where no keyframe's frustum stands in the way: of 24 azimuths 30 degrees up, the one
        # farthest in angle from every keyframe's direction (the keyframes look at the map from around it).
        azimuths = np.radians(np.arange(0, 360, 15))
        candidates = np.stack([np.cos(azimuths), np.sin(azimuths), np.full_like(azimuths, math.tan(math.radians(30)))],
                              axis=1)
        candidates /= np.linalg.norm(candidates, axis=1, keepdims=True)
        direction = candidates[3]
        if views:
            towards = np.stack([np.asarray(v.c2w[:3, 3], np.float64) - center for v in views])
            towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-9)
            direction = candidates[int(np.argmin((candidates @ towards.T).max(axis=1)))]
        direction /= max(np.linalg.norm(direction), 1e-9)
        self.server.initial_camera.look_at = center
        self.server.initial_camera.position = center + direction * 2.0 * radius
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def _draw_views(self, views: list[CameraView]) -> None:
        scale = 0.12 * getattr(self, "_scale", 1.0)
        for i, view in enumerate(views):
            fy = float(view.K[1, 1])
            fov = 2.0 * math.atan2(view.height / 2.0, fy)
            image = None
            if view.rgb is not None:
                image = np.asarray(view.rgb, np.uint8)[::4, ::4]  # a thumbnail: frustums are small on screen
            self.server.scene.add_camera_frustum(
                f"/keyframes/{i}", fov=fov, aspect=view.width / max(view.height, 1), scale=scale, image=image,
                color=(90, 90, 90), wxyz=quaternion_wxyz(view.c2w[:3, :3]), position=tuple(view.c2w[:3, 3]),
                thickness=1.5, thickness_units="screen")
        self.num_views = len(views)

    def _watch_map(self) -> None:
        while not self._stop.wait(MAP_POLL_S):
            try:
                state = self.source.map_state()
                if state.version != self._map_version:
                    self._draw_map(state)
            except Exception:  # noqa: BLE001 - a bad map message must not stop the viewer
                LOG.exception("map refresh failed")

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self.server.stop()
        self.source.close()
