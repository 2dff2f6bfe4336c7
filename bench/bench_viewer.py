"""How fast `opennerf view` answers, and whether its page stays responsive while training runs.

    python bench/bench_viewer.py --checkpoint runs/demo/with_integration/checkpoint.safetensors [--points 200000]

1. The map is densified to ``--points`` surface points (each point copied with a jitter inside its voxel; the
   embedding features are then read from the field at every new point, as for a real map of that size).
2. Viewer answer time: ``ViewerApp.ask`` (the worker's job: the engine's query on the snapshot, the text embedding
   of a new text by the checkpoint's own text encoder, and the scene edits sent to the page), over ``--queries``
   different texts; split into the query and the drawing.
3. In headless Chromium (when installed): load time, the time from the click on Ask to the answer in the panel, and
   the page's animation-frame intervals (its responsiveness) - idle, and again while a training run (``opennerf
   replay`` on a generated bag, another process at the node's ``worker_nice``, as the node's training would be)
   competes for the CPU, together with the answer times under that load.

Prints one table; nothing is asserted (tests assert behaviour, benches measure).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TEXTS = ["mug", "toy car", "bowl", "soccer ball", "book", "traffic cone", "water bottle", "donut", "apple", "table",
         "floor", "coffee cup", "doughnut", "road cone", "football", "wheel", "mug handle", "red thing", "chair",
         "something to drink from", "a round fruit", "a vehicle", "reading material", "a container"]


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q)) if values else float("nan")


def densify(engine, target: int, seed: int = 0) -> int:
    """Grow the engine's surface cloud to ``target`` points (jittered copies inside a voxel); its point count."""
    points, colors = engine.cloud.arrays()
    n = len(points)
    if n >= target:
        return n
    rng = np.random.default_rng(seed)
    extra = target - n
    pick = rng.integers(0, n, extra)
    voxel = engine.cloud_voxel
    voxel = float(voxel() if callable(voxel) else voxel)
    new_points = points[pick] + rng.uniform(-0.5, 0.5, (extra, 3)).astype(points.dtype) * voxel
    engine.cloud.set(np.concatenate([points, new_points]), np.concatenate([colors, colors[pick]]))
    engine._snapshot = None  # the next snapshot reads the features at every point
    return target


def time_answers(app, texts: list[str]) -> list[float]:
    """ask() each text and remove its answer again; wall time of each ask (the whole job), in ms."""
    total = []
    for text in texts:
        t0 = time.perf_counter()
        shown = app.ask(text, "auto", 0.0)
        total.append((time.perf_counter() - t0) * 1000)
        if shown is not None:
            app._remove(shown.answer_id)
    return total


def time_source(source, texts: list[str]) -> list[float]:
    out = []
    for text in texts:
        t0 = time.perf_counter()
        source.query(text, "auto", 0.0)
        out.append((time.perf_counter() - t0) * 1000)
    return out


def browser_round_trips(browser, app, texts: list[str]) -> list[float]:
    """Click-to-panel times (ms): type a text, click Ask, wait until the panel shows its answer."""
    from ros2_opennerf.viewer.browser import ask_through_page

    return [ask_through_page(browser, text, lambda: app.query_text.value) * 1000 for text in texts]


def start_training_load(workdir: Path, bag: str | None, nice: int) -> subprocess.Popen:
    """`opennerf replay` on a generated bag in another process: the 2D stage, then training, as the node runs them
    (at ``nice``: the node's workers run at its ``worker_nice``, so that callbacks and queries get the CPU first)."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    if bag is None:
        bag = str(workdir / "load.mcap")
        subprocess.run([sys.executable, "-m", "ros2_opennerf.cli", "make-scene", bag, "--frames", "24", "--size",
                        "160x120", "--quiet"], check=True, env=env, capture_output=True)
    return subprocess.Popen([sys.executable, "-m", "ros2_opennerf.cli", "replay", bag, "--iters", "100000",
                             "--time-budget", "600", "--query", "mug", "--out", str(workdir / "load_run"),
                             "--quiet"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            preexec_fn=(lambda: os.nice(nice)) if nice > 0 else None)


class Rows(list):
    """The table's rows, each also printed as soon as it is measured (a later failure keeps the earlier ones)."""

    def append(self, row: tuple[str, str]) -> None:
        super().append(row)
        print(f"  {row[0]}: {row[1]}", flush=True)

    def measure(self, key: str, fn) -> None:
        """A browser measurement: a browser that stops answering is reported in the row, not a crash."""
        from ros2_opennerf.viewer.browser import BrowserError

        try:
            self.append((key, fn()))
        except (BrowserError, TimeoutError) as exc:
            self.append((key, f"failed: {exc}"))

    def print_all(self) -> None:
        width = max(len(k) for k, _ in self)
        for key, value in self:
            print(f"  {key:<{width}}  {value}")


def fmt(values: list[float]) -> str:
    if not values:
        return "-"
    return (f"p50 {percentile(values, 50):7.1f}  p95 {percentile(values, 95):7.1f}  max {max(values):7.1f}"
            f"  (n={len(values)})")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a checkpoint (replay's or the node's)")
    p.add_argument("--points", type=int, default=200_000, help="map size to densify to")
    p.add_argument("--queries", type=int, default=len(TEXTS), help="queries per measurement")
    p.add_argument("--no-browser", action="store_true", help="skip the Chromium measurements")
    p.add_argument("--no-load", action="store_true", help="skip the measurements under a training load")
    p.add_argument("--bag", default=None, help="bag for the training load (default: a generated 24-frame scene)")
    p.add_argument("--load-nice", type=int, default=None,
                   help="niceness of the training load (default: the node's worker_nice default; 0: none)")
    p.add_argument("--load-warmup", type=float, default=60.0,
                   help="seconds to let the training process get past its 2D stage before measuring")
    args = p.parse_args()
    if args.load_nice is None:
        from ros2_opennerf.node.parameters import parameter_defaults

        args.load_nice = int(parameter_defaults()["worker_nice"])

    import torch

    from opennerf_core.engine import Engine
    from ros2_opennerf.viewer.app import ViewerApp
    from ros2_opennerf.viewer.browser import Chromium, find_chromium
    from ros2_opennerf.viewer.sources import CheckpointSource

    torch.set_num_threads(1)
    engine = Engine.load_checkpoint(args.checkpoint, config_overrides={"device": "cpu"})
    original = len(engine.cloud)
    t0 = time.perf_counter()
    n = densify(engine, args.points)
    source = CheckpointSource(engine)  # takes the snapshot: features at every point
    t_snapshot = time.perf_counter() - t0
    texts = (TEXTS * (1 + args.queries // len(TEXTS)))[: args.queries]
    engine.text_embedding("warm-up")  # the text encoder's first call loads it; not a query's cost
    t0 = time.perf_counter()
    app = ViewerApp(source, port=0)
    t_start = time.perf_counter() - t0
    rows = Rows()
    rows.append(("map", f"{n} points ({original} in the checkpoint, densified); snapshot {t_snapshot:.1f} s; "
                        f"viewer start {t_start:.1f} s"))
    browser = None
    try:
        fresh = [f"{t} {i}" for i, t in enumerate(texts)]  # new texts: the text embedding is computed each time
        rows.append(("engine query, new texts (ms)", fmt(time_source(source, fresh))))
        answers = time_answers(app, [f"{t}!" for t in fresh])
        rows.append(("viewer answer, new texts (ms)", fmt(answers)))
        rows.append(("viewer answer, repeated texts (ms)", fmt(time_answers(app, texts))))
        if not args.no_browser and find_chromium():
            browser = Chromium(width=1280, height=800, timeout_s=180)
            browser.start()
            t0 = time.perf_counter()
            browser.open(app.url)
            browser.wait_for("document.body.innerText.includes('Ask')", 120, "the panel")
            rows.append(("page load to panel (s)", f"{time.perf_counter() - t0:.1f}"))
            time.sleep(3.0)
            rows.measure("page frame interval, idle (ms)", lambda: fmt(browser.frame_intervals(5.0)))
            rows.measure("click Ask -> answer in panel, idle (ms)", lambda: fmt(browser_round_trips(browser, app,
                                                                                                  texts[:8])))
        if not args.no_load:
            with tempfile.TemporaryDirectory(prefix="bench_viewer_") as tmp:
                load = start_training_load(Path(tmp), args.bag, args.load_nice)
                try:
                    time.sleep(args.load_warmup)
                    if load.poll() is not None:
                        rows.append(("training load", f"exited early with {load.returncode}"))
                    else:
                        rows.append(("training load", "opennerf replay (2D stage, then training) in another "
                                                      f"process at nice {args.load_nice}, measured from "
                                                      f"{args.load_warmup:.0f} s on"))
                    rows.append(("viewer answer while training (ms)",
                                 fmt(time_answers(app, [f"{t}?" for t in texts]))))
                    if browser is not None:
                        rows.measure("page frame interval while training (ms)",
                                     lambda: fmt(browser.frame_intervals(5.0)))
                        rows.measure("click Ask -> answer in panel while training (ms)",
                                     lambda: fmt(browser_round_trips(browser, app, [f"{t} ?" for t in texts[:8]])))
                finally:
                    load.terminate()
                    load.wait(timeout=30)
    finally:
        if browser is not None:
            browser.close()  # also when a measurement failed: no Chromium left behind
        app.close()
    print(f"\nbench_viewer: {args.checkpoint} ({os.cpu_count()} CPUs; other processes may share them)")
    rows.print_all()
    verdict = "met" if percentile(answers, 95) <= 300 else "NOT met"
    print(f"  target: a viewer answer in <= 300 ms at {n} points (new texts, no training run of ours): p95 "
          f"{percentile(answers, 95):.0f} ms, {verdict}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
