"""The viewer in a real browser: headless Chromium (Debian's package, over the DevTools protocol) loads the page,
types a query into the Query box, clicks Ask, and the highlighted points must appear, in the screenshot and in the
page's and the server's state. Skipped, with the reason, only where no Chromium is installed (scripts/test.sh runs
scripts/install_chromium.sh first where apt-get is permitted)."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

from tests.helpers_viewer import found_and_missing, small_checkpoint_engine

pytestmark = pytest.mark.usefixtures("torch_one_thread")

def colour_mask(png: bytes, color: tuple[int, int, int]) -> np.ndarray:
    """[H, W] bool: pixels whose colour is ``color`` scaled by a shade (how the viewer highlights by relevancy)."""
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float32)
    c = np.asarray(color, np.float32)
    k = int(np.argmax(c))
    scale = rgb[..., k:k + 1] / c[k]
    return (rgb[..., k] > 0.3 * c[k]) & (np.abs(rgb - scale * c).max(axis=-1) < 18)


@pytest.fixture(scope="module")
def browser():
    from ros2_opennerf.viewer.browser import BrowserError, Chromium, find_chromium

    if find_chromium() is None:
        pytest.skip("no Chromium installed (apt-get install -y chromium; scripts/install_chromium.sh does it where "
                    "permitted)")
    try:
        with Chromium(width=1280, height=800) as b:
            yield b
    except BrowserError as exc:
        pytest.skip(f"Chromium is installed but cannot start here: {exc}")


def test_a_typed_query_highlights_its_points_in_the_browser(browser, small_scene, tmp_path):
    from ros2_opennerf.viewer.app import ViewerApp
    from ros2_opennerf.viewer.browser import ask_through_page, labelled_input_js
    from ros2_opennerf.viewer.sources import CheckpointSource

    engine, _ = small_checkpoint_engine(small_scene, tmp_path)
    (text,), _ = found_and_missing(engine)
    app = ViewerApp(CheckpointSource(engine), port=0)
    try:
        browser.open(app.url)
        browser.wait_for(f"!!({labelled_input_js('Query')})", 60, "the query box")
        time.sleep(2.0)  # the map's first frames (software WebGL)
        before = browser.screenshot(tmp_path / "before.png")
        app.answered.clear()
        # Click the Query box, type, click Ask, wait for the answer's line in the panel (the page's state).
        ask_through_page(browser, text, lambda: app.query_text.value, timeout_s=60)
        assert app.answered.is_set()
        page = browser.text()
        assert f"1. {text}" in page and f"{text}: found" in page and "points" in page
        # The server's scene state: the highlighted points, box and label of that answer.
        (shown,) = app.shown.values()
        expected = engine.query(text, render_image=False)
        assert shown.answer.found and len(shown.handles[0].points) == len(expected.points) > 0
        lit_before = colour_mask(before, shown.color)
        deadline = time.monotonic() + 45  # software WebGL on a busy CPU may take a while to draw them
        while True:
            after = browser.screenshot(tmp_path / "after.png")
            lit_after = colour_mask(after, shown.color)
            if lit_after.sum() > 200 + lit_before.sum() or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert lit_after.sum() > 200 + lit_before.sum(), (lit_before.sum(), lit_after.sum())
        # The highlight is in the 3D view, not in the panel (the panel's swatch is a few pixels).
        ys, xs = np.nonzero(lit_after & ~lit_before)
        assert np.median(xs) < 0.7 * lit_after.shape[1]
    finally:
        app.close()
