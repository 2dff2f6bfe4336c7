"""A headless Chromium driven over the Chrome DevTools protocol (a websocket, no extra package): load a page, type,
click, read the page's text and take screenshots. Used by the viewer's browser test, its bench and the README's
screenshot.

Chromium runs with the flags this project's machines need (headless, no sandbox, no GPU: WebGL through SwiftShader,
no network services of its own) and a fresh, empty profile that is deleted afterwards.
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # WebGL without a GPU: SwiftShader (Chromium refuses the software fallback unless told it may use it).
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-extensions", "--disable-default-apps", "--mute-audio", "--hide-scrollbars",
)
"""Every Chromium started here gets these."""


class BrowserError(RuntimeError):
    """Chromium could not be found, started or driven."""


def find_chromium() -> str | None:
    """The Chromium executable (``$CHROMIUM``, then Debian's ``chromium``, then the usual names) or None."""
    candidates = [os.environ.get("CHROMIUM", ""), "chromium", "chromium-browser", "google-chrome", "chrome"]
    for name in candidates:
        if name and shutil.which(name):
            return shutil.which(name)
    return None


class Chromium:
    """One headless Chromium with one page, driven over CDP. Use as a context manager."""

    def __init__(self, width: int = 1280, height: int = 800, executable: str | None = None,
                 timeout_s: float = 30.0) -> None:
        self.executable = executable or find_chromium()
        if self.executable is None:
            raise BrowserError("no Chromium found (install Debian's chromium: apt-get install -y chromium)")
        self.width, self.height, self.timeout_s = int(width), int(height), float(timeout_s)
        self._profile = Path(tempfile.mkdtemp(prefix="opennerf-chromium-"))
        self._ids = itertools.count(1)
        self._events: list[dict] = []
        self._proc: subprocess.Popen | None = None
        self._ws: Any = None

    def __enter__(self) -> Chromium:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        from websockets.sync.client import connect

        args = [self.executable, *CHROMIUM_FLAGS, f"--user-data-dir={self._profile}", "--remote-debugging-port=0",
                f"--window-size={self.width},{self.height}", "about:blank"]
        self._proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        port_file = self._profile / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout_s
        while not (port_file.is_file() and port_file.read_text().strip()):
            if self._proc.poll() is not None:
                err = self._proc.stderr.read().decode(errors="replace")[-2000:] if self._proc.stderr else ""
                raise BrowserError(f"{self.executable} exited with {self._proc.returncode}: {err}")
            if time.monotonic() > deadline:
                raise BrowserError(f"{self.executable} did not open its DevTools port in {self.timeout_s:g} s")
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=self.timeout_s) as r:
            pages = [t for t in json.loads(r.read()) if t.get("type") == "page"]
        if not pages:
            raise BrowserError("Chromium started without a page")
        self._ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=self.timeout_s)
        self.send("Page.enable")
        self.send("Runtime.enable")
        self.send("Emulation.setDeviceMetricsOverride", width=self.width, height=self.height, deviceScaleFactor=1,
                  mobile=False)

    def close(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # noqa: BLE001 - Chromium may already be gone
                pass
            self._ws = None
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=10)
            if self._proc.stderr:
                self._proc.stderr.close()
            self._proc = None
        shutil.rmtree(self._profile, ignore_errors=True)

    # --- the protocol ---
    def send(self, method: str, **params: Any) -> dict:
        """Send one CDP command and wait for its result (events that arrive meanwhile are kept)."""
        message_id = next(self._ids)
        self._ws.send(json.dumps({"id": message_id, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BrowserError(f"CDP {method}: no answer in {self.timeout_s:g} s")
            reply = json.loads(self._ws.recv(timeout=remaining))
            if reply.get("id") == message_id:
                if "error" in reply:
                    raise BrowserError(f"CDP {method}: {reply['error']}")
                return reply.get("result", {})
            self._events.append(reply)

    def evaluate(self, expression: str) -> Any:
        """Run JavaScript in the page; its (JSON-able) value, promises awaited."""
        result = self.send("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise BrowserError(f"JavaScript error in {expression[:80]!r}: {result['exceptionDetails']}")
        return result.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float = 30.0, what: str = "") -> Any:
        """Poll a JavaScript expression until it is truthy; its value."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"timed out after {timeout_s:g} s waiting for {what or expression[:80]}")
            time.sleep(0.1)

    # --- what a user does ---
    def open(self, url: str, timeout_s: float = 30.0) -> None:
        self.send("Page.navigate", url=url)
        self.wait_for("document.readyState === 'complete'", timeout_s, f"{url} to load")

    def click_at(self, x: float, y: float) -> None:
        for kind in ("mousePressed", "mouseReleased"):
            self.send("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

    def element_center(self, js_element: str) -> tuple[float, float]:
        """Centre (CSS pixels) of the element a JavaScript expression returns."""
        rect = self.evaluate(f"(() => {{ const e = {js_element}; if (!e) return null; e.scrollIntoView({{block: "
                             "'center'}); const r = e.getBoundingClientRect(); return [r.x + r.width / 2, "
                             "r.y + r.height / 2]; })()")
        if not rect:
            raise BrowserError(f"no element for {js_element[:80]!r}")
        return float(rect[0]), float(rect[1])

    def type_text(self, text: str) -> None:
        """Type into the focused element (key events per character, like a user)."""
        for ch in text:
            self.send("Input.dispatchKeyEvent", type="keyDown", text=ch, key=ch, unmodifiedText=ch)
            self.send("Input.dispatchKeyEvent", type="keyUp", key=ch)

    def text(self) -> str:
        return str(self.evaluate("document.body ? document.body.innerText : ''") or "")

    def screenshot(self, path: str | os.PathLike | None = None) -> bytes:
        """A PNG of the page (written to ``path`` when given)."""
        data = base64.b64decode(self.send("Page.captureScreenshot", format="png")["data"])
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_bytes(data)
        return data

    def frame_intervals(self, seconds: float = 2.0) -> list[float]:
        """Milliseconds between the page's animation frames over ``seconds`` (how responsive it is)."""
        return list(self.evaluate(
            f"new Promise(done => {{ const t = []; const end = performance.now() + {seconds * 1000.0};"
            " function f(now) { t.push(now); if (now < end) requestAnimationFrame(f); else done(t.slice(1).map("
            "(v, i) => v - t[i])); } requestAnimationFrame(f); })") or [])


def labelled_input_js(label: str) -> str:
    """JavaScript for the input next to a viser GUI label (viser gives the label's ``for`` to a wrapper)."""
    return ("(() => { let e = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === "
            f"{json.dumps(label)}); while (e && !e.querySelector('input')) e = e.parentElement; "
            "return e && e.querySelector('input'); })()")


def button_js(text: str) -> str:
    """JavaScript for the viser button showing ``text``."""
    return f"[...document.querySelectorAll('button')].find(b => b.textContent.trim() === {json.dumps(text)})"


def ask_through_page(browser: Chromium, text: str, typed: Any, timeout_s: float = 60.0) -> float:
    """As a user: click the Query box, replace its text by typing ``text``, click Ask, and wait until the panel
    lists the answer. ``typed()`` returns the server's value of the box (the click must not race the typing).
    Returns the seconds from the click on Ask to the answer in the panel."""
    box = labelled_input_js("Query")
    browser.click_at(*browser.element_center(box))
    browser.evaluate(f"{box}.select()")
    browser.type_text(text)
    deadline = time.monotonic() + timeout_s
    while typed() != text:
        if time.monotonic() > deadline:
            raise BrowserError(f"the typed query {text!r} did not reach the server in {timeout_s:g} s")
        time.sleep(0.01)
    t0 = time.perf_counter()
    browser.click_at(*browser.element_center(button_js("Ask")))
    browser.wait_for(f"document.body.innerText.includes('. ' + {json.dumps(text)} + '\\n')", timeout_s,
                     f"the answer to {text!r} in the panel")
    return time.perf_counter() - t0


def dismiss_notifications(browser: Chromium) -> None:
    """Close viser's toasts (the software-WebGL notice) so that screenshots show the scene."""
    browser.evaluate("[...document.querySelectorAll('.mantine-Notification-closeButton, "
                     "button.mantine-CloseButton-root')].forEach(b => b.click())")
