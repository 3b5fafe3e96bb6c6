"""A picture of the live view in a real viewer: a processes flight, `skyflock monitor --foxglove`,
and a built Lichtblick web app in headless Chromium, screenshotted while the swarm passes the
demo's cross.

    PYTHONPATH=$PWD python bench/liveview_screenshot.py --viewer /path/to/lichtblick/web/.webpack
    # or: SKYFLOCK_VIEWER_DIR=/path/to/lichtblick/web/.webpack python bench/liveview_screenshot.py

What it needs, and skips (exit 0, with the reason) without:
- a built Lichtblick web app: the folder `yarn web:build:prod` writes (`web/.webpack`, with its
  index.html), given by `--viewer DIR` or `SKYFLOCK_VIEWER_DIR` (docs/results.md, "Live view in
  Lichtblick", says how it was built; nothing of it is part of this repository);
- Chromium (`--chromium PATH` or `SKYFLOCK_CHROMIUM`, default /usr/bin/chromium; Debian's
  `chromium` package), driven over the DevTools protocol with `websockets`.

What it does, all on 127.0.0.1, every process stopped by its PID at the end:
1. flies SCENARIO (default demo) as processes on the wall clock (deploy.launcher, `--clock
   realtime`: a router, the world, one process per agent);
2. starts `skyflock monitor --foxglove --connect ROUTER --swarm NAME --scenario SCENARIO
   --port PORT`, the command a user runs;
3. serves the built viewer over HTTP and opens it in headless Chromium at
   `/?ds=foxglove-websocket&ds.url=ws://127.0.0.1:PORT`, with deploy/foxglove_layout.json as the
   default layout (a 3D panel with the scene's topics on, the camera on the cross, and the agents'
   status beside it): Lichtblick reads a default layout from `LICHTBLICK_SUITE_DEFAULT_LAYOUT`,
   set here before the page's own scripts run;
4. watches the swarm on the bus (deploy.foxglove_live.LiveSwarm) and, once the agents' mean east
   position passes `--at-x`, waits `--settle-s` and writes the screenshot (`--out`, PNG).
It prints how many WebSocket errors and console errors the page reported.
"""

from __future__ import annotations

import argparse
import base64
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from contextlib import ExitStack
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from websockets.sync.client import ClientConnection, connect

from deploy.foxglove_live import LiveSwarm
from deploy.launcher import Launcher
from deploy.ports import free_port
from protocol.keys import Keys
from protocol.scenario_file import load_scenario, scenario_to_dict
from protocol.zenoh_bus import ZenohBus

ROOT = Path(__file__).resolve().parents[1]

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",  # WebGL in software: the 3D panel needs it, there is no GPU
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--remote-debugging-address=127.0.0.1",
    "--remote-debugging-port=0",
]


# Lichtblick's web build leaves this in its index.html for a default layout; its own web image
# puts a mounted default-layout.json there (the repository's Dockerfile). So does ViewerFiles.
LAYOUT_PLACEHOLDER = "/*LICHTBLICK_SUITE_DEFAULT_LAYOUT_PLACEHOLDER*/"


CLOSED_SIDEBAR = """try {
  localStorage.setItem("fox.workspace", JSON.stringify({version: 1, state: {sidebars: {
    left: {item: "panel-settings", open: false}, right: {item: undefined, open: false}}}}));
} catch (e) {}"""


class ViewerFiles(SimpleHTTPRequestHandler):
    """The built viewer's files, its index.html with `layout_json` as the default layout."""

    def __init__(self, *args: Any, layout_json: str, **kwargs: Any) -> None:
        self.layout_json = layout_json
        super().__init__(*args, **kwargs)

    def do_GET(self) -> None:
        if urlsplit(self.path).path not in ("/", "/index.html"):
            super().do_GET()
            return
        index = Path(self.directory) / "index.html"
        body = index.read_text().replace(LAYOUT_PLACEHOLDER, self.layout_json).encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/html; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        pass


class DevTools:
    """One page of a Chromium over the DevTools protocol (an open `websockets` connection):
    commands, and the events seen meanwhile."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.ids = itertools.count(1)
        self.events: list[dict[str, Any]] = []

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        n = next(self.ids)
        self.ws.send(json.dumps({"id": n, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=120))
            if msg.get("id") == n:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return dict(msg.get("result", {}))
            self.events.append(msg)

    def problems(self) -> list[str]:
        """The page's uncaught exceptions and console errors so far."""
        out = []
        for e in self.events:
            if e.get("method") == "Runtime.exceptionThrown":
                d = e["params"]["exceptionDetails"]
                out.append(f"exception: {d.get('exception', {}).get('description', d['text'])}")
            elif e.get("method") == "Runtime.consoleAPICalled" and e["params"]["type"] == "error":
                words = (str(a.get("value", a.get("description", ""))) for a in e["params"]["args"])
                out.append(f"console error: {' '.join(words)}")
        return out


def _page_ws(user_data: Path, chromium: subprocess.Popen[bytes], timeout_s: float) -> str:
    """The DevTools WebSocket URL of Chromium's first page (its port from DevToolsActivePort)."""
    deadline = time.monotonic() + timeout_s
    active = user_data / "DevToolsActivePort"
    while not active.exists():
        if chromium.poll() is not None:
            raise RuntimeError(f"chromium exited with {chromium.returncode}")
        if time.monotonic() > deadline:
            raise TimeoutError("chromium did not open its DevTools port")
        time.sleep(0.1)
    port = int(active.read_text().split()[0])
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
        pages = [t for t in json.load(r) if t["type"] == "page"]
    return str(pages[0]["webSocketDebuggerUrl"])


def _stop(p: subprocess.Popen[bytes] | None, sig: int = signal.SIGTERM) -> None:
    if p is None or p.poll() is not None:
        return
    p.send_signal(sig)
    try:
        p.wait(15.0)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


def _wait_for_line(log: Path, text: str, p: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in log.read_text(errors="replace"):
        if p.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"no {text!r} in {log}: {log.read_text(errors='replace')[-2000:]}")
        time.sleep(0.1)


def _wait_for_x(view: LiveSwarm, at_x_m: float, timeout_s: float) -> float:
    """Poll the swarm on the bus until its agents' mean east position passes `at_x_m`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        now = time.time()
        view.poll(now)
        snap = view.snapshot(now)
        if snap.ids and float(snap.pos_m[:, 0].mean()) >= at_x_m:
            return float(snap.pos_m[:, 0].mean())
        time.sleep(0.2)
    raise TimeoutError(f"the swarm did not pass x = {at_x_m} m within {timeout_s:.0f} s")


def _chromium(
    exe: str, user_data: Path, args: argparse.Namespace, log: Path
) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            exe,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={user_data}",
            f"--window-size={args.width},{args.height}",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=log.open("wb"),
    )


def _monitor(launcher: Launcher, scenario: Path, port: int, log: Path) -> subprocess.Popen[bytes]:
    """`skyflock monitor --foxglove` on the launcher's swarm, as a user starts it."""
    argv = ["monitor", "--foxglove", "--connect", launcher.endpoint, "--swarm", launcher.swarm]
    argv += ["--scenario", str(scenario), "--port", str(port)]
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *argv],
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def _open_viewer(page: DevTools, url: str, args: argparse.Namespace) -> None:
    page.call("Page.enable")
    page.call("Runtime.enable")
    page.call(
        "Emulation.setDeviceMetricsOverride",
        width=args.width,
        height=args.height,
        deviceScaleFactor=1,
        mobile=False,
    )
    # As a user who closed the left sidebar before (Lichtblick keeps that in localStorage):
    # the 3D panel gets the width.
    page.call("Page.addScriptToEvaluateOnNewDocument", source=CLOSED_SIDEBAR)
    print(f"opening {url}", flush=True)
    page.call("Page.navigate", url=url)


def screenshot(args: argparse.Namespace, viewer: Path, chromium_exe: str) -> int:
    scenario = load_scenario(args.scenario)
    work = Path(tempfile.mkdtemp(prefix="skyflock-liveview-"))
    path = work / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(scenario), indent=2))
    layout_json = json.dumps(json.loads(Path(args.layout).read_text()))
    if LAYOUT_PLACEHOLDER not in (viewer / "index.html").read_text():
        print(f"warning: {viewer}/index.html has no default-layout placeholder: layout not applied")
    ws_port = free_port()
    out = Path(args.out)
    with ExitStack() as stack:
        stack.callback(
            lambda: print(f"kept {work}") if args.keep else shutil.rmtree(work, ignore_errors=True)
        )
        httpd = ThreadingHTTPServer(
            ("127.0.0.1", 0), partial(ViewerFiles, directory=str(viewer), layout_json=layout_json)
        )
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        stack.callback(httpd.server_close)
        stack.callback(httpd.shutdown)
        launcher = stack.enter_context(
            Launcher(path, scenario.agents.count, work / "run", clock="realtime")
        )
        stack.callback(launcher.stop, at_once=True)
        monitor = _monitor(launcher, path, ws_port, work / "monitor.log")
        stack.callback(_stop, monitor)
        user_data = work / "chromium"
        chromium = _chromium(chromium_exe, user_data, args, work / "chromium.log")
        stack.callback(_stop, chromium)
        ws = stack.enter_context(
            connect(
                _page_ws(user_data, chromium, 60.0),
                max_size=None,
                open_timeout=30,
                ping_interval=None,  # a busy page answers late; nothing here needs keepalive
            )
        )
        page = DevTools(ws)
        url = f"http://127.0.0.1:{httpd.server_address[1]}/"
        _wait_for_line(work / "monitor.log", "serving swarm", monitor, 60.0)
        _open_viewer(page, url + f"?ds=foxglove-websocket&ds.url=ws://127.0.0.1:{ws_port}", args)
        bus = ZenohBus([launcher.endpoint])
        view = LiveSwarm(bus, Keys(launcher.swarm))
        try:
            x = _wait_for_x(view, args.at_x, args.timeout_s)
        finally:
            view.close()
            bus.close()
        print(f"the swarm's mean east position is {x:.1f} m", flush=True)
        time.sleep(args.settle_s)
        shot = page.call("Page.captureScreenshot", format="png")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(base64.b64decode(shot["data"]))
        problems = page.problems()
        for p in problems[:10]:
            print(f"  {p[:300]}")
        print(f"wrote {out} ({len(problems)} exceptions and console errors on the page)")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--viewer", default=os.environ.get("SKYFLOCK_VIEWER_DIR"))
    p.add_argument("--chromium", default=os.environ.get("SKYFLOCK_CHROMIUM", "/usr/bin/chromium"))
    p.add_argument("--scenario", default="demo")
    p.add_argument("--layout", default=str(ROOT / "deploy/foxglove_layout.json"))
    p.add_argument("--out", default=str(ROOT / "docs/figures/liveview_lichtblick.png"))
    p.add_argument("--at-x", type=float, default=98.0, help="east position (m) to shoot at")
    p.add_argument("--settle-s", type=float, default=1.0)
    p.add_argument("--timeout-s", type=float, default=240.0)
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=720)
    p.add_argument("--keep", action="store_true", help="keep the run's folder and the logs")
    args = p.parse_args(argv)
    if args.viewer is None or not (Path(args.viewer) / "index.html").is_file():
        print(
            "skipped: no built viewer; pass --viewer DIR or set SKYFLOCK_VIEWER_DIR to a built "
            "Lichtblick web app (the web/.webpack folder of `yarn web:build:prod`, with index.html)"
        )
        return 0
    chromium = shutil.which(args.chromium)
    if chromium is None:
        print(f"skipped: no Chromium at {args.chromium!r} (--chromium PATH or SKYFLOCK_CHROMIUM)")
        return 0
    return screenshot(args, Path(args.viewer), chromium)


if __name__ == "__main__":
    sys.exit(main())
