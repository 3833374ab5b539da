"""A headless Chromium driven through the DevTools protocol, for the tests of ``racon play --web``.

Debian's ``chromium`` package, started with the flags a container needs; the protocol is spoken
over one websocket (``websockets``, which viser depends on), synchronously. Only what the tests
use: open a page, run JavaScript, press keys, take screenshots.
"""

from __future__ import annotations

import base64
import itertools
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run")
"""Chromium in a container without a display or a GPU (WebGL runs in software)."""
KEY_CODES = {"ArrowUp": 38, "ArrowDown": 40, "ArrowLeft": 37, "ArrowRight": 39, "PageUp": 33, "PageDown": 34}
"""Windows virtual key codes of the non-character keys the tests press (digits are their ASCII code)."""


def chromium_executable() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class Browser:
    """One headless Chromium with one page; a context manager that ends the browser."""

    def __init__(self, width: int = 960, height: int = 540, start_timeout_s: float = 30.0):
        from websockets.sync.client import connect

        self._profile = Path(tempfile.mkdtemp(prefix="racon-chromium-"))
        self._process = subprocess.Popen(
            [chromium_executable(), *FLAGS, "--remote-debugging-port=0", f"--user-data-dir={self._profile}", f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        port_file = self._profile / "DevToolsActivePort"  # Chromium writes the port it chose here
        deadline = time.monotonic() + start_timeout_s
        while not (port_file.is_file() and port_file.read_text().strip()):
            if time.monotonic() > deadline or self._process.poll() is not None:
                self.close()
                raise RuntimeError(f"chromium did not start (exit status {self._process.poll()})")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        pages = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10))
        self._socket = connect(next(p for p in pages if p["type"] == "page")["webSocketDebuggerUrl"], max_size=1 << 27)
        self._ids = itertools.count(1)
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def call(self, method: str, timeout_s: float = 30.0, **params) -> dict:
        """One protocol command; its result (events arriving meanwhile are dropped)."""
        my = next(self._ids)
        self._socket.send(json.dumps({"id": my, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            message = json.loads(self._socket.recv(timeout=max(deadline - time.monotonic(), 0.01)))
            if message.get("id") == my:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})

    def open(self, url: str, timeout_s: float = 60.0) -> None:
        """Load ``url`` and wait until its document is complete."""
        self.call("Page.navigate", url=url)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if self.evaluate("document.readyState") == "complete" and self.evaluate("location.href").startswith(
                    url.rstrip("/")
                ):
                    return
            except RuntimeError:  # between documents
                pass
            time.sleep(0.2)
        raise RuntimeError(f"{url} did not load in {timeout_s:.0f} s")

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page."""
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")

    def press(self, key: str) -> None:
        """Press and release ``key`` (``ArrowLeft``, ``PageUp``, a digit)."""
        code = KEY_CODES.get(key, ord(key) if len(key) == 1 else 0)
        name = f"Digit{key}" if key.isdigit() else key
        for kind in ("keyDown", "keyUp"):
            self.call(
                "Input.dispatchKeyEvent",
                type=kind,
                key=key,
                code=name,
                windowsVirtualKeyCode=code,
                nativeVirtualKeyCode=code,
            )

    def screenshot(self) -> bytes:
        """The page as PNG bytes."""
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        socket = getattr(self, "_socket", None)
        if socket is not None:
            socket.close()
        if self._process.poll() is None:
            self._process.terminate()
            try:
                self._process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
