"""The recording as a person sees it: Rerun's web viewer on loopback, screenshotted by headless
Chromium (Debian's package) through the DevTools protocol."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

CHROMIUM = shutil.which("chromium")


def _wait_http(url: str, timeout: float) -> bytes:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return urllib.request.urlopen(url, timeout=2).read()
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


class Browser:
    """Headless Chromium on a DevTools port of 127.0.0.1, one page, for as many recordings as
    a test module shows it (`with Browser(port) as browser: browser.screenshots(...)`)."""

    def __init__(self, devtools: int):
        self.devtools, self.process, self.ws = devtools, None, None
        self._ids = iter(range(1, 10**6))
        self._profile = None

    def __enter__(self) -> "Browser":
        import websocket

        # its profile and temporary files in a directory of its own, removed at the end (by default
        # Chromium leaves a profile directory and a socket directory in /tmp at every start)
        self._profile = tempfile.TemporaryDirectory(prefix="fleet-chromium-")
        self.process = subprocess.Popen([CHROMIUM, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                                         "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--window-size=1600,1000",
                                         f"--user-data-dir={self._profile.name}",
                                         f"--remote-debugging-port={self.devtools}", "--remote-debugging-address=127.0.0.1",
                                         f"--remote-allow-origins=http://127.0.0.1:{self.devtools}", "about:blank"],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                        env={**os.environ, "TMPDIR": self._profile.name})
        try:
            tabs = json.loads(_wait_http(f"http://127.0.0.1:{self.devtools}/json", 30))
            page = next(t for t in tabs if t["type"] == "page")
            self.ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=60, suppress_origin=True)
            self.call("Emulation.setDeviceMetricsOverride", width=1600, height=1000, deviceScaleFactor=1, mobile=False)
        except BaseException:
            self.__exit__()
            raise
        return self

    def call(self, method, **params):
        n = next(self._ids)
        self.ws.send(json.dumps({"id": n, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv())
            if message.get("id") == n:
                return message

    def __exit__(self, *exc) -> None:
        if self.ws is not None:
            self.ws.close()
        _stop(self.process)
        if self._profile is not None:
            self._profile.cleanup()

    def screenshots(self, rrd: Path, out: Path, ports: tuple[int, int], *, ready, timeout: float = 90.0,
                    times: tuple[float, ...] = ()) -> list[Path]:
        """Open rrd in the web viewer (gRPC and web ports on 127.0.0.1) and screenshot it until
        ready(png bytes) or timeout, once loaded (the viewer puts its time cursor at the end:
        `out`) and then with its cursor at each of `times` (s of sim_time: out's stem with the
        time added); returns their paths. Every screenshot costs a frame of the software
        rasterizer (2.5-5 s here), so there are few. Stops the viewer by PID."""
        import rerun_cli

        grpc, web = ports
        # the viewer binary itself: `.venv/bin/rerun` is a Python wrapper that runs it as a child, and stopping the
        # wrapper by its PID left the viewer running (found: a dozen orphaned viewers, each taking 15-35% of a core)
        rerun = Path(rerun_cli.__file__).resolve().parent / "rerun"
        viewer = subprocess.Popen([str(rerun), str(rrd), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc),
                                   "--web-viewer-port", str(web)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            _wait_http(f"http://127.0.0.1:{web}/", 30)
            source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
            self.call("Page.navigate", url=f"http://127.0.0.1:{web}/?url={source}")

            def shoot(path: Path, at: float | None, deadline: float) -> None:
                while True:
                    if at is None:
                        time.sleep(6.0)  # loading (measured 9-15 s from the start): a screenshot before it is drawn costs a frame for nothing
                    else:
                        _set_time(self.call, at)  # (and waits for the viewer to draw)
                    png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["result"]["data"])
                    path.write_bytes(png)
                    if ready(png) or time.monotonic() > deadline:
                        return

            shoot(out, None, time.monotonic() + timeout)  # loaded, the cursor where the viewer puts it: at the end
            shots = [out]
            for at in times:
                shots.append(out.with_name(f"{out.stem}-{at:g}s{out.suffix}"))
                shoot(shots[-1], at, time.monotonic() + timeout)
            return shots
        finally:
            self.call("Page.navigate", url="about:blank")
            _stop(viewer)
            left = _serving(grpc)
            assert not left, f"viewer processes left on port {grpc}: {left}"


def _stop(process) -> None:
    if process is not None:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)


TIME_FIELD = (1490, 986)  # where the collapsed time panel has its current-time field, at 1600 x 1000


def _set_time(call, at: float) -> None:
    """Move the time cursor to `at` s of sim_time as a person does: type it into the time panel's
    field. (A viewer URL's #when= fragment is not honoured for a proxied recording.)"""
    def click(count: int) -> None:
        for kind in ("mousePressed", "mouseReleased"):
            call("Input.dispatchMouseEvent", type=kind, x=TIME_FIELD[0], y=TIME_FIELD[1], button="left", clickCount=count)

    def key(name: str, code: str, vk: int, modifiers: int = 0) -> None:
        for kind in ("keyDown", "keyUp"):
            call("Input.dispatchKeyEvent", type=kind, key=name, code=code, modifiers=modifiers, windowsVirtualKeyCode=vk)

    click(1)
    click(2)
    key("a", "KeyA", 65, modifiers=2)  # Ctrl+A: replace what the field holds
    call("Input.insertText", text=f"+{at:g}s")
    key("Enter", "Enter", 13)
    time.sleep(0.3)


def _serving(port: int) -> list[int]:
    """PIDs of processes whose command line serves the web viewer on `port` (there should be none)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"--serve-web" in argv and str(port).encode() in argv:
                found.append(int(entry.name))
    return found
