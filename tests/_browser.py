"""A headless chromium for the tests, driven over the Chrome DevTools Protocol.

:func:`headless_chromium` returns ``(Browser, None)`` or ``(None, why-not)`` when no chromium (or
the ``websockets`` package) is installed; the tests then skip and say so. The browser is offline:
every request outside localhost goes to a dead proxy, and :attr:`Browser.requests` lists each
URL the page asked for, so a test can assert that nothing was fetched.
"""
from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.request


def _executable():
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


def headless_chromium():
    exe = _executable()
    if exe is None:
        return None, "no chromium installed (Debian: apt-get install -y chromium; .ci/run installs it)"
    try:
        import websockets.sync.client  # noqa: F401
    except ImportError:
        return None, "the websockets package is not installed (pip install -e '.[test]')"
    return (lambda **kw: Browser(exe, **kw)), None


class Browser:
    def __init__(self, exe: str, width: int = 1000, height: int = 700):
        from websockets.sync.client import connect

        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        self.profile = tempfile.mkdtemp(prefix="animateme-chromium-")
        args = [exe, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--proxy-server=127.0.0.1:9", f"--remote-debugging-port={port}", f"--user-data-dir={self.profile}",
                f"--window-size={width},{height}", "--no-first-run", "--no-default-browser-check",
                "--disable-extensions", "--disable-background-networking", "about:blank"]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self.requests: list[str] = []
        self.errors: list[str] = []
        self._n = 0
        deadline = time.time() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2) as r:
                    page = next(t for t in json.load(r) if t["type"] == "page")
                break
            except Exception:  # noqa: BLE001 - not up yet
                if time.time() > deadline or self.proc.poll() is not None:
                    self.close()
                    raise RuntimeError("chromium did not start")
                time.sleep(0.2)
        import inspect

        kw = {"proxy": None} if "proxy" in inspect.signature(connect).parameters else {}   # never via a proxy
        self._conn = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30, **kw)
        self.ws = self._conn.__enter__() if hasattr(self._conn, "__enter__") else self._conn
        for method in ("Runtime.enable", "Page.enable", "Network.enable"):
            self.call(method)
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                  mobile=False)

    def _event(self, msg: dict) -> None:
        m, p = msg.get("method"), msg.get("params", {})
        if m == "Network.requestWillBeSent":
            self.requests.append(p["request"]["url"])
        elif m == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            self.errors.append(str(d.get("exception", {}).get("description") or d.get("text")))
        elif m == "Runtime.consoleAPICalled" and p.get("type") == "error":
            self.errors.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))

    def call(self, method: str, **params):
        self._n += 1
        i = self._n
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=120))
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self._event(msg)

    def pump(self, seconds: float) -> None:
        end = time.time() + seconds
        while time.time() < end:
            try:
                self._event(json.loads(self.ws.recv(timeout=max(0.01, end - time.time()))))
            except TimeoutError:
                break

    def settle(self, frames: int = 3) -> None:
        """Wait until the page has painted ``frames`` more animation frames (a render after a change)."""
        self.eval("new Promise(r => { let n = %d; const f = () => (--n > 0 ? requestAnimationFrame(f) : r(1)); "
                  "requestAnimationFrame(f); })" % int(frames))

    def goto(self, url: str, ready: str | None = None, timeout: float = 60) -> None:
        """Load ``url``; with ``ready`` (a JS expression), wait until it is true."""
        self.call("Page.navigate", url=url)
        end = time.time() + timeout
        while ready is not None and not self.eval(ready):
            if time.time() > end:
                raise TimeoutError(f"{url}: {ready} never became true; errors: {self.errors[:3]}")
            self.pump(0.25)

    def eval(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(str(r["exceptionDetails"])[:500])
        return r.get("result", {}).get("value")

    def screenshot(self):
        """The page as uint8 [H, W, 3]."""
        import numpy as np
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def close(self) -> None:
        try:
            if getattr(self, "_conn", None) is not None:
                self._conn.__exit__(None, None, None) if hasattr(self._conn, "__exit__") else self._conn.close()
        finally:
            try:  # SIGKILL: a WebGL page makes chromium's orderly shutdown take seconds, and nothing is kept
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(10)
            shutil.rmtree(self.profile, ignore_errors=True)
