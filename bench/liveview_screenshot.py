"""Pictures of the live view and of a recording in a real viewer: a built Lichtblick web app in
headless Chromium, screenshotted while the demo's swarm passes the cross.

    PYTHONPATH=$PWD python bench/liveview_screenshot.py --viewer /path/to/lichtblick/web/.webpack
    PYTHONPATH=$PWD python bench/liveview_screenshot.py --source recording   # flight.mcap
    # or give the viewer as SKYFLOCK_VIEWER_DIR=/path/to/lichtblick/web/.webpack

What it needs, and skips (exit 0, with the reason) without:
- a built Lichtblick web app: the folder `yarn web:build:prod` writes (`web/.webpack`, with its
  index.html), given by `--viewer DIR` or `SKYFLOCK_VIEWER_DIR` (docs/results.md, "The live
  view in Lichtblick", says how it was built; nothing of it is part of this repository);
- Chromium (`--chromium PATH` or `SKYFLOCK_CHROMIUM`, default /usr/bin/chromium; Debian's
  `chromium` package), driven over the DevTools protocol with `websockets`.

What it does, all on 127.0.0.1, every process stopped by its PID at the end:
- `--source live` (default): flies SCENARIO (default demo) as processes on the wall clock
  (deploy.launcher, `--clock realtime`: a router, the world, one process per agent), starts
  `skyflock monitor --foxglove --connect ROUTER --swarm NAME --scenario SCENARIO --port PORT`,
  the command a user runs, and opens the viewer at
  `/?ds=foxglove-websocket&ds.url=ws://127.0.0.1:PORT`; it watches the swarm on the bus
  (deploy.foxglove_live.LiveSwarm) and shoots `--settle-s` after the agents' mean east position
  passes `--at-x`;
- `--source recording`: flies SCENARIO with `skyflock run --backend inproc`, serves its
  flight.mcap over HTTP with ranges and opens it as Lichtblick's remote file
  (`/?ds=remote-file&ds.url=.../flight.mcap&time=...`, at `--at-s` of flight), and shoots
  `--settle-s` later.
The viewer's files are served with deploy/foxglove_layout.json put in its index.html as the
default layout (what Lichtblick's own web image does with a mounted default-layout.json): a 3D
panel with the scene's topics on, the camera on the cross, and the agents' status (a recording:
their state) beside it. The left sidebar starts closed (as a user who closed it before). It
prints the page's uncaught exceptions and console errors.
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
from contextlib import ExitStack, suppress
from datetime import UTC, datetime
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
    """The built viewer's files, its index.html with `layout_json` as the default layout, and
    `recording` (if given) at /flight.mcap with HTTP ranges (Lichtblick's remote-file source
    reads an MCAP file by ranges and wants `Accept-Ranges: bytes`)."""

    def __init__(
        self, *args: Any, layout_json: str, recording: Path | None = None, **kwargs: Any
    ) -> None:
        self.layout_json = layout_json
        self.recording = recording
        super().__init__(*args, **kwargs)

    def do_GET(self) -> None:
        path = urlsplit(self.path).path
        if path == "/flight.mcap" and self.recording is not None:
            self._send_ranges(self.recording)
        elif path in ("/", "/index.html"):
            index = Path(self.directory) / "index.html"
            body = index.read_text().replace(LAYOUT_PLACEHOLDER, self.layout_json).encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
        else:
            super().do_GET()

    def _send_ranges(self, path: Path) -> None:
        size = path.stat().st_size
        first, last, status = 0, size - 1, 200
        asked = self.headers.get("Range", "")
        if asked.startswith("bytes="):
            a, _, b = asked.removeprefix("bytes=").partition("-")
            if a:  # bytes=A-B or bytes=A-
                first, last = int(a), min(int(b) if b else size - 1, size - 1)
            else:  # bytes=-N: the last N
                first = size - int(b)
            status = 206
        self.send_response(status)
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Content-Length", str(last - first + 1))
        if status == 206:
            self.send_header("Content-Range", f"bytes {first}-{last}/{size}")
        self.end_headers()
        with suppress(ConnectionError), path.open("rb") as f:  # the viewer aborts its probe
            f.seek(first)
            left = last - first + 1
            while left > 0 and (chunk := f.read(min(1 << 16, left))):
                self.wfile.write(chunk)
                left -= len(chunk)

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
                out.append(f"console error: {' '.join(map(_console_arg, e['params']['args']))}")
        return out


def _console_arg(arg: dict[str, Any]) -> str:
    """A console argument as text: a value, or an object's previewed properties."""
    if "value" in arg:
        return str(arg["value"])
    props = arg.get("preview", {}).get("properties", [])
    if props:
        return "{" + ", ".join(f"{q['name']}: {q.get('value', '')}" for q in props) + "}"
    return str(arg.get("description", ""))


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


def _shoot(page: DevTools, out: Path) -> None:
    shot = page.call("Page.captureScreenshot", format="png")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(base64.b64decode(shot["data"]))
    problems = page.problems()
    for p in problems[:10]:
        print(f"  {p[:300]}")
    print(f"wrote {out} ({len(problems)} exceptions and console errors on the page)")


def screenshot(args: argparse.Namespace, viewer: Path, chromium_exe: str) -> int:
    scenario = load_scenario(args.scenario)
    work = Path(tempfile.mkdtemp(prefix="skyflock-liveview-"))
    path = work / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(scenario), indent=2))
    layout = json.loads(Path(args.layout).read_text())
    if args.source == "recording":  # a run's file has each agent's state, not its status
        for key, config in layout["configById"].items():
            if key.startswith("RawMessages!"):
                config["topicPath"] = "/agents/state"
    layout_json = json.dumps(layout)
    if LAYOUT_PLACEHOLDER not in (viewer / "index.html").read_text():
        print(f"warning: {viewer}/index.html has no default-layout placeholder: layout not applied")
    recording = work / "run" / "flight.mcap" if args.source == "recording" else None
    with ExitStack() as stack:
        stack.callback(
            lambda: print(f"kept {work}") if args.keep else shutil.rmtree(work, ignore_errors=True)
        )
        if recording is not None:  # `skyflock run`, as a user flies it: the file to open
            cmd = ["run", str(path), "--backend", "inproc", "--out", str(work / "run")]
            subprocess.run(
                [sys.executable, "-m", "deploy.cli", *cmd, "--no-plots", "--quiet"],
                check=True,
                env={**os.environ, "PYTHONPATH": str(ROOT)},
                timeout=args.timeout_s,
            )
        files = partial(
            ViewerFiles, directory=str(viewer), layout_json=layout_json, recording=recording
        )
        httpd = ThreadingHTTPServer(("127.0.0.1", 0), files)
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        stack.callback(httpd.server_close)
        stack.callback(httpd.shutdown)
        url = f"http://127.0.0.1:{httpd.server_address[1]}/"
        launcher: Launcher | None = None
        if recording is None:
            launcher = stack.enter_context(
                Launcher(path, scenario.agents.count, work / "run", clock="realtime")
            )
            stack.callback(launcher.stop, at_once=True)
            ws_port = free_port()
            monitor = _monitor(launcher, path, ws_port, work / "monitor.log")
            stack.callback(_stop, monitor)
            _wait_for_line(work / "monitor.log", "serving swarm", monitor, 60.0)
            url += f"?ds=foxglove-websocket&ds.url=ws://127.0.0.1:{ws_port}"
        else:
            at = datetime.fromtimestamp(args.at_s, UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
            url += f"?ds=remote-file&ds.url={url}flight.mcap&time={at}"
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
        _open_viewer(page, url, args)
        if launcher is not None:
            bus = ZenohBus([launcher.endpoint])
            view = LiveSwarm(bus, Keys(launcher.swarm))
            try:
                x = _wait_for_x(view, args.at_x, args.timeout_s)
            finally:
                view.close()
                bus.close()
            print(f"the swarm's mean east position is {x:.1f} m", flush=True)
        time.sleep(args.settle_s)
        _shoot(page, Path(args.out))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--viewer", default=os.environ.get("SKYFLOCK_VIEWER_DIR"))
    p.add_argument("--chromium", default=os.environ.get("SKYFLOCK_CHROMIUM", "/usr/bin/chromium"))
    p.add_argument("--scenario", default="demo")
    p.add_argument("--layout", default=str(ROOT / "deploy/foxglove_layout.json"))
    p.add_argument(
        "--source",
        choices=("live", "recording"),
        default="live",
        help="live: a processes flight through skyflock monitor --foxglove; recording: the "
        "flight.mcap of an in-process `skyflock run`, opened as a remote file",
    )
    p.add_argument(
        "--out",
        help="PNG (default docs/figures/liveview_lichtblick.png, or "
        "flight_mcap_lichtblick.png for --source recording)",
    )
    p.add_argument("--at-x", type=float, default=98.0, help="live: east position (m) to shoot at")
    p.add_argument("--at-s", type=float, default=31.0, help="recording: flight time (s) to show")
    p.add_argument("--settle-s", type=float, help="seconds before the shot (live 1, recording 30)")
    p.add_argument("--timeout-s", type=float, default=240.0)
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=720)
    p.add_argument("--keep", action="store_true", help="keep the run's folder and the logs")
    args = p.parse_args(argv)
    live = args.source == "live"
    if args.out is None:
        name = "liveview_lichtblick.png" if live else "flight_mcap_lichtblick.png"
        args.out = str(ROOT / "docs/figures" / name)
    if args.settle_s is None:
        args.settle_s = 1.0 if live else 30.0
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
