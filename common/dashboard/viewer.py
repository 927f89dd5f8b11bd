"""The rerun viewer and the recording saver: processes running the rerun binary that rerun-sdk ships.

The learner's gRPC server receives the actors' streams, but an in-process file sink only records the
learner's own stream. So the learner runs `rerun URL --save FILE` beside it: a client of its own server
that writes everything the server receives, learner and actors alike, into the run folder. It exits with
the server (so also when the learner is killed); at the end of a run the learner stops it and compacts
the file, which also writes the footer.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import time
from pathlib import Path

import rerun_cli

from common.addresses import port_or_free, reachable, url_address
from common.run_folder import RunFolder, atomic_write

SETTLE_SECONDS = 0.5
LOG = logging.getLogger("usfnav.dashboard")


def rerun_binary() -> str:
    """The native rerun binary itself: the `rerun` console script is a Python wrapper whose child
    survives a signal sent to the wrapper."""
    path = Path(rerun_cli.__file__).parent / "rerun"
    if not path.is_file():
        raise RuntimeError(f"rerun-sdk's viewer binary is missing ({path}); reinstall rerun-sdk")
    return str(path)


def stop_process(process: subprocess.Popen, first: signal.Signals = signal.SIGTERM, seconds: float = 5.0) -> None:
    """Signal a rerun process, and SIGKILL it if it has not exited within `seconds` (a busy viewer can be
    slow to react), so that it is always reaped and never outlives the process that started it."""
    if process.poll() is None:
        process.send_signal(first)
        try:
            process.wait(seconds)
        except subprocess.TimeoutExpired:
            process.kill()
    process.wait()


class RecordingSaver:
    def __init__(self, url: str, path: Path):
        self.path = path
        self.process = subprocess.Popen(
            [
                rerun_binary(),
                url,
                "--save",
                str(path),
                "--bind",
                "127.0.0.1",
                "--port",
                str(port_or_free("127.0.0.1", 0)),
                "--hide-welcome-screen",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # a Ctrl-C in the terminal must not cut the file before the learner's last flush
        )

    def finish(self, seconds: float = 5.0) -> None:
        """Wait until the file stops growing (at most `seconds`), stop the saver, and compact the file."""
        deadline = time.monotonic() + seconds
        size, stable_since = -1, time.monotonic()
        while time.monotonic() < deadline and self.process.poll() is None:
            now_size = self.path.stat().st_size if self.path.exists() else 0
            if now_size != size:
                size, stable_since = now_size, time.monotonic()
            elif time.monotonic() - stable_since >= SETTLE_SECONDS:
                break
            time.sleep(0.1)
        stop_process(self.process, signal.SIGINT)
        if self.path.exists():
            try:
                atomic_write(self.path, self._compact)
            except (RuntimeError, subprocess.TimeoutExpired):
                pass  # the uncompacted file is still complete, only footer-less

    def _compact(self, into: Path) -> None:
        done = subprocess.run(
            [rerun_binary(), "rrd", "optimize", str(self.path), "-o", str(into)], capture_output=True, timeout=300
        )
        if done.returncode != 0 or not into.exists():
            raise RuntimeError(f"rerun rrd optimize: {done.stderr.decode(errors='replace')[-500:]}")


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def live_url(run: Path) -> str | None:
    """The run's rerun server, when dashboard.json names one that answers."""
    info_path = RunFolder(run).dashboard_server
    if not info_path.is_file():
        return None
    url = json.loads(info_path.read_text()).get("url")
    return url if url and reachable(*url_address(url), seconds=0.5) else None


def dashboard_sources(run: Path | None, connect: str | None) -> list[str]:
    """What the viewer opens: a live server, or the run's saved recordings."""
    if connect:
        url = connect if "://" in connect else f"rerun+http://{connect}/proxy"
        url_address(url)
        return [url]
    if run is None:
        raise ValueError("give a run folder (RUN_DIR) or --connect HOST:PORT")
    if not run.is_dir():
        raise ValueError(f"{run}: no such run folder")
    url = live_url(run)
    if url:
        return [url]
    files = RunFolder(run).recordings()
    if not files:
        raise ValueError(
            f"{run}: no live rerun server and no dashboard*.rrd in the folder (was it run with dashboard = false?)"
        )
    return [str(f) for f in files]


def viewer_command(sources: list[str], web: bool, web_port: int) -> list[str]:
    if not web:
        return [rerun_binary(), *sources]
    return [
        rerun_binary(),
        "--web-viewer",
        "--bind",
        "127.0.0.1",
        "--web-viewer-port",
        str(web_port),
        "--port",
        str(port_or_free("127.0.0.1", 0)),
        "--hide-welcome-screen",
        *sources,
    ]


def web_address(sources: list[str], web_port: int) -> str:
    from urllib.parse import quote

    live = [s for s in sources if "://" in s]
    return f"http://127.0.0.1:{web_port}/" + (f"?url={quote(live[0], safe='')}" if live else "")


def start_viewer(run: Path | None, connect: str | None, web: bool | None, web_port: int = 9090) -> subprocess.Popen:
    """Open the viewer: native where there is a display (unless `web`), else the web viewer on loopback."""
    sources = dashboard_sources(run, connect)
    web = (not has_display()) if web is None else web
    if web:
        web_port = port_or_free("127.0.0.1", web_port)
    command = viewer_command(sources, web, web_port)
    LOG.info(
        f"dashboard: {'web viewer at ' + web_address(sources, web_port) if web else 'native viewer'} showing "
        f"{', '.join(sources)}"
    )
    return subprocess.Popen(
        command,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL if web else None,
        stderr=subprocess.DEVNULL if web else None,
    )
