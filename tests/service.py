"""Helpers for tests that run the learner and actors as real processes on loopback.

Every process is started in its own session and killed by PID when the test ends, pass or fail.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import zenoh

from common.wire.keys import Keys
from common.wire.messages import Status, decode_status
from common.wire.session import zenoh_config


class Processes:
    """Starts `usfnav` commands, logging each to a file; `close()` kills whatever is still running."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.running: list[subprocess.Popen] = []

    def start(self, name: str, *args: str, prefix: tuple[str, ...] = ()) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "a")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        process = subprocess.Popen(
            [*prefix, *USFNAV, *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
        )
        process.log_path = self.folder / f"{name}.log"
        self.running.append(process)
        return process

    def close(self) -> None:
        """SIGKILL each started process's whole session (a viewer's rerun child too), then reap it."""
        for process in self.running:
            try:
                os.killpg(process.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            process.wait(timeout=30)


USFNAV = (sys.executable, "-m", "deploy.cli")  # the `usfnav` command, as this interpreter runs it


def usfnav(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run one `usfnav` command to its end, capturing its output."""
    return subprocess.run([*USFNAV, *args], capture_output=True, text=True, timeout=timeout)


def child_pids(pid: int) -> set[int]:
    return {int(c) for task in Path(f"/proc/{pid}/task").iterdir() for c in (task / "children").read_text().split()}


def alive(pid: int) -> bool:
    """The process exists and has not exited (a zombie waiting to be reaped has)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False


def output(process: subprocess.Popen) -> str:
    return Path(process.log_path).read_text()


def wait_for(condition, timeout: float, what: str, interval: float = 0.25):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


class Observer:
    """A Zenoh client of the run, as a user's script would be: queries the learner's status and weights."""

    def __init__(self, endpoint: str, run: str):
        self.keys = Keys(run)
        self.session = zenoh.open(zenoh_config("client", connect=[endpoint]))

    def status(self, timeout: float = 3.0) -> Status | None:
        for reply in self.session.get(self.keys.status, timeout=timeout):
            if reply.ok is not None:
                return decode_status(reply.ok.payload.to_bytes(), self.keys.run)
        return None

    def close(self) -> None:
        self.session.close()


def connect_observer(endpoint: str, run: str, timeout: float = 60.0) -> Observer:
    def attempt():
        try:
            return Observer(endpoint, run)
        except zenoh.ZError:
            return None

    return wait_for(attempt, timeout, f"a learner at {endpoint}")


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


# --- two "hosts" on one machine: network namespaces joined by a veth pair ---------------------------------
LEARNER_ADDRESS, ACTOR_ADDRESS = "10.231.7.1", "10.231.7.2"


class NamespacesUnavailable(RuntimeError):
    """`ip netns` is missing or not permitted here; the message says why."""


@dataclasses.dataclass(frozen=True)
class TwoHosts:
    learner_ns: str
    actor_ns: str
    learner_link: str  # the veth end in learner_ns (`ip -n LEARNER_NS link set LEARNER_LINK down` cuts the link)
    actor_link: str
    learner_address: str = LEARNER_ADDRESS
    actor_address: str = ACTOR_ADDRESS


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


@contextlib.contextmanager
def two_namespaces() -> Iterator[TwoHosts]:
    """Two network namespaces, learner side and actor side, with one veth link between them (LEARNER_ADDRESS
    and ACTOR_ADDRESS, a /30), removed when the block ends, on an error or Ctrl-C too. Raises
    NamespacesUnavailable where they cannot be made. Processes run in one with `ip netns exec NS ...`."""
    if shutil.which("ip") is None:
        raise NamespacesUnavailable("the ip command (iproute2) is not installed")
    tag = secrets.token_hex(3)
    hosts = TwoHosts(f"usfnav-l-{tag}", f"usfnav-a-{tag}", f"veth-l-{tag}", f"veth-a-{tag}")
    made = ip("netns", "add", hosts.learner_ns)
    if made.returncode != 0:
        raise NamespacesUnavailable(f"ip netns is not permitted here: {made.stderr.strip()}")
    try:
        steps = [
            ("netns", "add", hosts.actor_ns),
            ("link", "add", hosts.learner_link, "type", "veth", "peer", "name", hosts.actor_link),
            ("link", "set", hosts.learner_link, "netns", hosts.learner_ns),
            ("link", "set", hosts.actor_link, "netns", hosts.actor_ns),
            ("-n", hosts.learner_ns, "addr", "add", f"{hosts.learner_address}/30", "dev", hosts.learner_link),
            ("-n", hosts.actor_ns, "addr", "add", f"{hosts.actor_address}/30", "dev", hosts.actor_link),
            ("-n", hosts.learner_ns, "link", "set", hosts.learner_link, "up"),
            ("-n", hosts.actor_ns, "link", "set", hosts.actor_link, "up"),
            ("-n", hosts.learner_ns, "link", "set", "lo", "up"),
            ("-n", hosts.actor_ns, "link", "set", "lo", "up"),
        ]
        for step in steps:
            done = ip(*step)
            if done.returncode != 0:
                command = " ".join(step)
                raise NamespacesUnavailable(f"could not build the namespaces (ip {command}): {done.stderr.strip()}")
        yield hosts
    finally:
        for ns in (hosts.learner_ns, hosts.actor_ns):
            ip("netns", "del", ns)  # deleting a namespace removes its end of the veth pair, and so the pair
