"""A minimal headless-Chromium driver over the DevTools protocol (no Playwright): open a page, press keys, screenshot.

Chromium comes from Debian's ``chromium`` package (installed by ``.ci/setup.sh --test``); WebGL renders with
SwiftShader. Tests that need it skip when it is absent.
"""

from __future__ import annotations

import base64
import io
import json
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request

import numpy as np

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

_KEYS = {  # key name -> (key, code, windowsVirtualKeyCode)
    "space": (" ", "Space", 32),
    "enter": ("Enter", "Enter", 13),
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Browser:
    def __init__(self, width: int = 1280, height: int = 800) -> None:
        from websockets.sync.client import connect

        self.port = _free_port()
        self.profile = tempfile.mkdtemp(prefix="dp3-chromium-")
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=angle", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
             f"--window-size={width},{height}", f"--user-data-dir={self.profile}",
             f"--remote-debugging-port={self.port}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        deadline = time.time() + 30
        targets = None
        while time.time() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json") as r:
                    targets = json.load(r)
                if any(t["type"] == "page" for t in targets):
                    break
            except OSError:
                time.sleep(0.2)
        if not targets:
            self.close()
            raise RuntimeError("chromium did not start")
        page = next(t for t in targets if t["type"] == "page")
        self.ws = connect(page["webSocketDebuggerUrl"], max_size=64 * 1024 * 1024, open_timeout=20)
        self._id = 0
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                  mobile=False)

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=60))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def open(self, url: str, wait: float = 8.0, until: str | None = None) -> None:
        """Navigate to ``url``; then wait ``wait`` s, or with ``until`` until that text is on the page (the app has
        connected and drawn its panel; at most ``wait`` s, then an error) and half a second more for the rest of
        the app's first messages (its hotkeys)."""
        self.call("Page.navigate", url=url)
        if until is None:
            time.sleep(wait)
            return
        deadline = time.monotonic() + wait
        while not self.evaluate(f"!!document.body && document.body.innerText.includes({json.dumps(until)})"):
            if time.monotonic() > deadline:
                raise TimeoutError(f"{url} did not show {until!r} within {wait:.0f} s")
            time.sleep(0.2)
        time.sleep(0.5)

    def key(self, name: str) -> None:
        """Press and release one key: a letter, a digit, 'space' or 'enter'."""
        if name in _KEYS:
            key, code, vk = _KEYS[name]
        else:
            key, code, vk = name.lower(), f"Key{name.upper()}" if name.isalpha() else f"Digit{name}", ord(name.upper())
        base = {"key": key, "code": code, "windowsVirtualKeyCode": vk, "nativeVirtualKeyCode": vk}
        self.call("Input.dispatchKeyEvent", type="keyDown", text=key if len(key) == 1 else "", **base)
        self.call("Input.dispatchKeyEvent", type="keyUp", **base)

    def click(self, x: int, y: int) -> None:
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True).get("result", {}).get("value")

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except Exception:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        shutil.rmtree(self.profile, ignore_errors=True)
