"""A screenshot of `opennerf view` taken through headless Chromium, with queries typed into its panel:

    python -m ros2_opennerf.viewer.screenshot CHECKPOINT --query mug --query "toy car" --out docs/viewer.png
"""

from __future__ import annotations

import argparse
import time

from ros2_opennerf.viewer.app import ViewerApp
from ros2_opennerf.viewer.browser import Chromium, ask_through_page, dismiss_notifications
from ros2_opennerf.viewer.sources import CheckpointSource


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--query", action="append", default=[], help="typed into the page, in order (repeatable)")
    p.add_argument("--out", default="docs/viewer.png")
    p.add_argument("--size", default="1280x800", help="WIDTHxHEIGHT of the page")
    p.add_argument("--settle", type=float, default=4.0, help="seconds to let the page draw before the screenshot")
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))
    app = ViewerApp(CheckpointSource.from_checkpoint(args.checkpoint), port=0)
    try:
        with Chromium(width=width, height=height, timeout_s=120) as browser:
            browser.open(app.url, timeout_s=120)
            browser.wait_for("document.body.innerText.includes('Ask')", 120, "the panel")
            for text in args.query:
                seconds = ask_through_page(browser, text, lambda: app.query_text.value, timeout_s=120)
                print(f"{text!r}: answered in the page {seconds * 1000:.0f} ms after the click")
            dismiss_notifications(browser)
            time.sleep(args.settle)
            browser.screenshot(args.out)
            print(f"wrote {args.out}")
    finally:
        app.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
