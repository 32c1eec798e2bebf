"""Headless Chromium over the DevTools protocol pipe: open a page, read its state, click, take screenshots.

Used by the tests, the benchmark and the README screenshot of the review
page. ``--remote-debugging-pipe`` speaks the protocol (NUL-terminated JSON)
on file descriptors 3 (in) and 4 (out): no port, no websocket library.
Without a GPU, WebGL runs on SwiftShader (software).
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

#: Executable names tried in order (Debian's package installs ``chromium``).
NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu-sandbox", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--no-first-run", "--no-default-browser-check",
         "--disable-extensions", "--disable-background-networking", "--disable-dev-shm-usage",
         "--hide-scrollbars", "--mute-audio", "--force-device-scale-factor=1")


class BrowserError(RuntimeError):
    """Chromium failed, timed out, or the page raised."""


def find_chromium() -> str | None:
    """The Chromium executable (``MOCAPTOOLS_CHROMIUM`` or on PATH), or None."""
    env = os.environ.get("MOCAPTOOLS_CHROMIUM")
    if env:
        return env if Path(env).exists() or shutil.which(env) else None
    for name in NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Chromium:
    """One headless Chromium with one page; use as a context manager.

    >>> with Chromium(width=1280, height=800) as b:  # doctest: +SKIP
    ...     b.open("file:///tmp/review.html", ready="window.review && window.review.ready")
    ...     png = b.screenshot()
    """

    def __init__(self, *, width: int = 1280, height: int = 800, executable: str | None = None,
                 timeout: float = 60.0) -> None:
        exe = executable or find_chromium()
        if exe is None:
            raise BrowserError("no Chromium found (install Debian's chromium package or set MOCAPTOOLS_CHROMIUM)")
        self.timeout = timeout
        self.width, self.height = width, height
        self._profile = tempfile.mkdtemp(prefix="mocaptools-chromium-")
        to_child, self._w = os.pipe()
        self._r, from_child = os.pipe()
        # the child's fds 3 and 4 must be these pipe ends; park them above 4 first so dup2 cannot clobber them
        hi_in, hi_out = fcntl.fcntl(to_child, fcntl.F_DUPFD, 5), fcntl.fcntl(from_child, fcntl.F_DUPFD, 5)
        os.close(to_child)
        os.close(from_child)

        def fds() -> None:
            os.dup2(hi_in, 3)
            os.dup2(hi_out, 4)

        args = [exe, *FLAGS, "--remote-debugging-pipe", f"--user-data-dir={self._profile}",
                f"--window-size={width},{height}", "about:blank"]
        self._log = open(Path(self._profile) / "stderr.log", "wb")  # a pipe would fill up and stall Chromium
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self._log, preexec_fn=fds, close_fds=False)
        os.close(hi_in)
        os.close(hi_out)
        self._buf = b""
        self._id = 0
        self.events: list[dict[str, Any]] = []
        self.errors: list[str] = []
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, page=True)
        self.call("Runtime.enable", page=True)
        self.call("Page.enable", page=True)

    # -- protocol -------------------------------------------------------------------------
    def _read_message(self, deadline: float) -> dict[str, Any]:
        import select

        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError("Chromium did not answer in time")
            ready, _, _ = select.select([self._r], [], [], left)
            if not ready:
                continue
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                err = (Path(self._profile) / "stderr.log").read_bytes().decode("utf-8", "replace")[-2000:]
                raise BrowserError(f"Chromium exited: {err.strip()}")
            self._buf += chunk
        raw, _, self._buf = self._buf.partition(b"\0")
        return json.loads(raw)

    def _note(self, msg: dict[str, Any]) -> None:
        method = msg.get("method", "")
        if method == "Runtime.exceptionThrown":
            d = msg["params"]["exceptionDetails"]
            self.errors.append(str(d.get("exception", {}).get("description") or d.get("text")))
        elif method == "Runtime.consoleAPICalled" and msg["params"].get("type") == "error":
            self.errors.append(" ".join(str(a.get("value", a.get("description", ""))) for a in msg["params"]["args"]))
        self.events.append(msg)

    def call(self, method: str, params: dict[str, Any] | None = None, *, page: bool = False) -> dict[str, Any]:
        """Send one command (to the page's session when ``page``) and wait for its answer."""
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if page:
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode("utf-8") + b"\0")
        deadline = time.monotonic() + self.timeout
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})
            self._note(reply)

    # -- page -----------------------------------------------------------------------------
    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (promises awaited)."""
        out = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True},
                        page=True)
        if "exceptionDetails" in out:
            d = out["exceptionDetails"]
            raise BrowserError(f"{expression}: {d.get('exception', {}).get('description') or d.get('text')}")
        return out.get("result", {}).get("value")

    def open(self, url: str, *, ready: str | None = None, timeout: float | None = None) -> float:
        """Navigate and wait until ``ready`` (a JavaScript expression) is true; returns the seconds it took."""
        self.call("Page.navigate", {"url": "about:blank"}, page=True)  # a new document even if only the #fragment differs
        self.wait("location.href === 'about:blank'")
        start = time.monotonic()
        self.errors.clear()
        self.call("Page.navigate", {"url": url}, page=True)
        if ready:
            self.wait(ready, timeout=timeout)
        return time.monotonic() - start

    def wait(self, expression: str, *, timeout: float | None = None) -> None:
        """Poll until ``expression`` is true; a page error stops the wait."""
        deadline = time.monotonic() + (timeout or self.timeout)
        while time.monotonic() < deadline:
            if self.evaluate(f"Boolean({expression})"):
                return
            if self.errors:
                raise BrowserError(f"the page raised: {self.errors[0]}")
            time.sleep(0.02)
        raise BrowserError(f"timed out waiting for {expression}" + (f" (page errors: {self.errors})" if self.errors else ""))

    def click(self, x: float, y: float) -> None:
        """A left click at CSS pixel (x, y) of the viewport, as a user's mouse sends it."""
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left" if kind != "mouseMoved" else "none",
                                                   "clickCount": 1 if kind != "mouseMoved" else 0}, page=True)

    def hover(self, x: float, y: float) -> None:
        self.call("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x, "y": y}, page=True)

    def screenshot(self, path: str | Path | None = None) -> bytes:
        """The viewport as PNG bytes (also written to ``path`` when given)."""
        data = base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"}, page=True)["data"])
        if path is not None:
            Path(path).write_bytes(data)
        return data

    # -- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.call("Browser.close")
            except (BrowserError, OSError):
                pass
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for fd in (self._w, self._r):
            try:
                os.close(fd)
            except OSError:
                pass
        self._log.close()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> "Chromium":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
