"""Take docs/dashboard.png: the web viewer showing the dashboard of a live run, in headless Chromium.

    apt-get install chromium && pip install websockets
    python docs/screenshot_dashboard.py --scenes scenes/thesis [--into-run 90] [--out docs/dashboard.png]

It starts `usfnav launch` with the given scenes, waits until the run is `--into-run` seconds old, opens
`usfnav dashboard RUN --web` on loopback, and captures the page through Chromium's DevTools
protocol once two screenshots in a row are identical (the viewer has finished loading and drawing; a
one-shot `chromium --screenshot` fires before the wasm viewer paints). Then it stops the viewer, the
browser and the run, each by the PID it started. Headless Chromium has no WebGPU here; the viewer falls
back to WebGL2 on the SwiftShader software rasteriser by itself.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from common.addresses import port_or_free
from common.run_folder import RunFolder

SIZE = (1600, 1000)


def usfnav(*args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        stdout=open(log, "w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def wait_until(condition, seconds: float, what: str):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.5)
    raise SystemExit(f"timed out waiting for {what}")


def answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2):
            return True
    except OSError:
        return False


async def capture(debugger: str, page: str, out: Path, settle: float, limit: float) -> None:
    import websockets

    async with websockets.connect(debugger, max_size=1 << 28) as ws:
        counter = 0

        async def call(method: str, **params) -> dict:
            nonlocal counter
            counter += 1
            await ws.send(json.dumps({"id": counter, "method": method, "params": params}))
            while True:
                message = json.loads(await ws.recv())
                if message.get("id") == counter:
                    return message.get("result", {})

        await call(
            "Emulation.setDeviceMetricsOverride", width=SIZE[0], height=SIZE[1], deviceScaleFactor=1, mobile=False
        )
        await call("Page.navigate", url=page)
        started = time.monotonic()
        await asyncio.sleep(settle)
        previous = None
        while True:
            shot = base64.b64decode((await call("Page.captureScreenshot", format="png"))["data"])
            if shot == previous or time.monotonic() - started > limit:
                break
            previous = shot
            await asyncio.sleep(3)
        out.write_bytes(shot)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", required=True)
    parser.add_argument("--out", default="docs/dashboard.png")
    parser.add_argument("--into-run", type=float, default=90.0, help="seconds of training before the screenshot")
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--chromium", default="/usr/bin/chromium")
    args = parser.parse_args()
    started: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        run = folder / "run"
        try:
            launch = usfnav(
                "launch",
                "--scenes",
                args.scenes,
                "--out",
                str(run),
                "--actors",
                str(args.actors),
                "--minutes",
                "30",
                "--set",
                "dashboard_port=0",
                log=folder / "launch.log",
            )
            started.append(launch)
            wait_until(lambda: RunFolder(run).dashboard_server.is_file(), 120, "the run's dashboard")
            time.sleep(args.into_run)
            web_port, debug_port = port_or_free("127.0.0.1", 0), port_or_free("127.0.0.1", 0)
            viewer = usfnav("dashboard", str(run), "--web", "--web-port", str(web_port), log=folder / "dashboard.log")
            started.append(viewer)
            page = wait_until(
                lambda: (
                    "web viewer at " in (text := (folder / "dashboard.log").read_text())
                    and text.split("web viewer at ")[1].split()[0]
                ),
                60,
                "the viewer's address",
            )
            wait_until(lambda: answers(page), 60, "the web viewer")
            browser = subprocess.Popen(
                [
                    args.chromium,
                    "--headless=new",
                    "--no-sandbox",
                    f"--remote-debugging-port={debug_port}",
                    "--remote-debugging-address=127.0.0.1",
                    f"--user-data-dir={folder / 'chromium'}",
                    f"--window-size={SIZE[0]},{SIZE[1]}",
                    "--no-first-run",
                    "--no-default-browser-check",
                    "--disable-dev-shm-usage",
                    "about:blank",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
            started.append(browser)
            tabs = wait_until(
                lambda: (
                    answers(f"http://127.0.0.1:{debug_port}/json")
                    and json.load(urllib.request.urlopen(f"http://127.0.0.1:{debug_port}/json"))
                ),
                60,
                "Chromium's DevTools",
            )
            debugger = next(t["webSocketDebuggerUrl"] for t in tabs if t["type"] == "page")
            asyncio.run(capture(debugger, page, Path(args.out), settle=20, limit=150))
            print(
                f"wrote {args.out} ({Path(args.out).stat().st_size:,} bytes) at {args.into_run:.0f} s into a run on "
                f"{args.scenes}"
            )
        finally:
            for process in reversed(started):
                if process.poll() is None:
                    os.killpg(process.pid, signal.SIGINT if process is started[0] else signal.SIGTERM)
                try:
                    process.wait(60)
                except subprocess.TimeoutExpired:
                    os.killpg(process.pid, signal.SIGKILL)
                    process.wait()


if __name__ == "__main__":
    main()
