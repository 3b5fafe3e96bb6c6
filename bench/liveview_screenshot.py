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
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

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


class Quiet(SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:
        pass


class DevTools:
    """One page of a Chromium, over the DevTools protocol: commands, and the events seen."""

    def __init__(self, ws_url: str) -> None:
        self.ws: ClientConnection = connect(ws_url, max_size=None, open_timeout=30)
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

    def pump(self) -> None:
        """Take in the events that came meanwhile."""
        while True:
            try:
                self.events.append(json.loads(self.ws.recv(timeout=0.01)))
            except TimeoutError:
                return

    def close(self) -> None:
        self.ws.close()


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


def screenshot(args: argparse.Namespace, viewer: Path, chromium_exe: str) -> int:
    scenario = load_scenario(args.scenario)
    work = Path(tempfile.mkdtemp(prefix="skyflock-liveview-"))
    path = work / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(scenario), indent=2))
    layout = json.loads(Path(args.layout).read_text())
    ws_port = free_port()
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(Quiet, directory=str(viewer)))
    http_thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    http_thread.start()
    monitor: subprocess.Popen[bytes] | None = None
    chromium: subprocess.Popen[bytes] | None = None
    devtools: DevTools | None = None
    launcher = Launcher(path, scenario.agents.count, work / "run", clock="realtime")
    try:
        with launcher:
            argv = ["monitor", "--foxglove", "--connect", launcher.endpoint]
            argv += ["--swarm", launcher.swarm, "--scenario", str(path), "--port", str(ws_port)]
            monitor = subprocess.Popen(
                [sys.executable, "-m", "deploy.cli", *argv],
                stdout=open(work / "monitor.log", "wb"),  # noqa: SIM115
                stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONPATH": str(ROOT)},
            )
            user_data = work / "chromium"
            chromium = subprocess.Popen(
                [
                    chromium_exe,
                    *CHROMIUM_FLAGS,
                    f"--user-data-dir={user_data}",
                    f"--window-size={args.width},{args.height}",
                    "about:blank",
                ],
                stdout=subprocess.DEVNULL,
                stderr=open(work / "chromium.log", "wb"),  # noqa: SIM115
            )
            devtools = DevTools(_page_ws(user_data, chromium, 60.0))
            devtools.call("Page.enable")
            devtools.call("Runtime.enable")
            devtools.call(
                "Emulation.setDeviceMetricsOverride",
                width=args.width,
                height=args.height,
                deviceScaleFactor=1,
                mobile=False,
            )
            devtools.call(
                "Page.addScriptToEvaluateOnNewDocument",
                source=f"globalThis.LICHTBLICK_SUITE_DEFAULT_LAYOUT = {json.dumps(layout)};",
            )
            url = f"http://127.0.0.1:{httpd.server_address[1]}/"
            url += f"?ds=foxglove-websocket&ds.url=ws://127.0.0.1:{ws_port}"
            print(f"opening {url}", flush=True)
            devtools.call("Page.navigate", url=url)
            bus = ZenohBus([launcher.endpoint])
            view = LiveSwarm(bus, Keys(launcher.swarm))
            try:
                x = _wait_for_x(view, args.at_x, args.timeout_s)
            finally:
                view.close()
                bus.close()
            print(f"the swarm's mean east position is {x:.1f} m", flush=True)
            time.sleep(args.settle_s)
            devtools.pump()
            shot = devtools.call("Page.captureScreenshot", format="png")
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_bytes(base64.b64decode(shot["data"]))
            errors = [
                e
                for e in devtools.events
                if e.get("method") == "Runtime.consoleAPICalled"
                and e["params"].get("type") == "error"
            ]
            for e in errors[:5]:
                args_text = " ".join(
                    str(a.get("value", a.get("description", ""))) for a in e["params"]["args"]
                )
                print(f"  console error: {args_text[:200]}")
            print(f"wrote {args.out} ({len(errors)} console errors)")
            launcher.stop(at_once=True)
    finally:
        if devtools is not None:
            devtools.close()
        _stop(chromium)
        _stop(monitor)
        httpd.shutdown()
        httpd.server_close()
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"kept {work}")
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
