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

import msgpack
import numpy as np
import torch
import zenoh

from common.agents.registry import build_network
from common.scenes.format import load_scene
from common.wire.identity import prove
from common.wire.keys import Keys
from common.wire.messages import (
    FRAME,
    Gradient,
    Hello,
    ModelSpec,
    Status,
    decode_challenge,
    decode_status,
    decode_weights,
    decode_welcome,
    encode_gradient,
    encode_hello,
)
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
            process.wait(timeout=safety(1))  # a killed process is reaped at once


USFNAV = (sys.executable, "-m", "deploy.cli")  # the `usfnav` command, as this interpreter runs it


def usfnav(*args: str, expected: float = 60) -> subprocess.CompletedProcess:
    """Run one `usfnav` command to its end (about `expected` seconds, safety(expected) at most), capturing its
    output."""
    timeout = safety(expected)  # `expected`: what the caller says the command takes
    return subprocess.run([*USFNAV, *args], capture_output=True, text=True, timeout=timeout)


def usfnav_at_once(commands: dict[str, list[str]], expected: float = 60) -> dict[str, subprocess.CompletedProcess]:
    """`usfnav` commands started together, so that their start-ups overlap, each then waited for as `usfnav`
    waits for one; every one is reaped, also when another fails or times out."""
    started = {
        name: subprocess.Popen([*USFNAV, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for name, args in commands.items()
    }
    done = {}
    try:
        for name, process in started.items():
            stdout, stderr = process.communicate(timeout=safety(expected))
            done[name] = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    finally:
        for process in started.values():
            process.kill()
            process.wait()
    return done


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


# A test waits for a condition (a status reply, a file, a process exit), never for a clock: each wait names
# what it takes on the development machine with the suite around it (`expected`, seconds), and its timeout is
# a safety net SLOWEST times that. A CPU without bfloat16 units runs the networks 5 to 15 times slower, and
# the learning tests share it; how fast a thing is belongs in bench/, not in a test (docs/testing.md).
SLOWEST = 20


def safety(expected: float) -> float:
    """The safety timeout of a wait that takes about `expected` seconds on the development machine."""
    return max(120.0, SLOWEST * expected)


def wait_for(condition, expected: float, what: str, interval: float = 0.25):
    """The first true value of `condition()`, asked every `interval` seconds for up to safety(expected)."""
    timeout = safety(expected)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s (about {expected:g} s expected) waiting for {what}")


class Observer:
    """A Zenoh client of the run, as a user's script would be: queries the learner's status and weights."""

    def __init__(self, endpoint: str, run: str, base: str | Path | None = None):
        self.keys = Keys(run)
        self.session = zenoh.open(zenoh_config("client", connect=[endpoint], base=base))

    def status_reply(self, timeout: float = 3.0) -> Status | None:
        """One status query: the reply, or None where none came within `timeout` (a query's window)."""
        for reply in self.session.get(self.keys.status, timeout=timeout):  # one query's window (3 s)
            if reply.ok is not None:
                return decode_status(reply.ok.payload.to_bytes(), self.keys.run)
        return None

    def wait_for_reply(self, key: str) -> bytes:
        """The payload of the first good reply to a query of `key`, asked again until one comes."""

        def ask() -> bytes | None:
            replies = self.session.get(key, timeout=3)  # one query's window; a busy learner is asked again
            return next((r.ok.payload.to_bytes() for r in replies if r.ok is not None), None)

        return wait_for(ask, 1, f"a reply on {key}")

    def status(self) -> Status:
        """The learner's status, asked again until it answers: a learner busy on a slow CPU can miss a query."""
        return wait_for(self.status_reply, 1, "the learner's status")

    def close(self) -> None:
        self.session.close()


def connect_observer(endpoint: str, run: str, expected: float = 3.0, base: str | Path | None = None) -> Observer:
    def attempt():
        try:
            return Observer(endpoint, run, base)
        except zenoh.ZError:
            return None

    return wait_for(attempt, expected, f"a learner at {endpoint}")


# what a ProtocolClient claims by default: the envs and t_max of the runs it joins
ENVS, T_MAX = 8, 5


def split_frame(payload: bytes) -> tuple[dict, bytes]:
    """A framed message's header map and its tensors' bytes, to damage one of them and frame them again."""
    (length,) = FRAME.unpack_from(payload)
    return msgpack.unpackb(payload[FRAME.size : FRAME.size + length]), payload[FRAME.size + length :]


def frame(header: dict | bytes, data: bytes) -> bytes:
    packed = header if isinstance(header, bytes) else msgpack.packb(header)
    return FRAME.pack(len(packed)) + packed + data


class ProtocolClient:
    """A Zenoh client of the run that speaks the protocol as a hostile or buggy actor would. `base`: the Zenoh
    config to connect with (an identity folder's zenoh.json5 in the secure profile)."""

    def __init__(self, endpoint: str, scenes_dir: Path, run: str, base: str | Path | None = None):
        self.observer = connect_observer(endpoint, run, base=base)
        self.run, self.session, self.keys = run, self.observer.session, Keys(run)
        self.scenes = [load_scene(p) for p in sorted(scenes_dir.glob("*.h5"))]
        self.net = build_network("zhu", self.scenes[0].feature_dim, 1, len(self.scenes))
        self.spec = ModelSpec(self.net)
        self.status()  # the learner's queryables are declared
        self.tokens: dict[str, str] = {}

    def weights(self):
        return decode_weights(self.observer.wait_for_reply(self.keys.weights_query), self.run, self.spec)

    def status(self):
        return self.observer.status()

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def hello(self, name: str, envs: int = ENVS, identity: str | Path | None = None) -> list:
        """Register `name` (proven with the certificate in `identity`, if given); its welcome's token then goes
        into every update and stats this client builds."""
        proof = prove(identity, self.run, name, self.nonce(name)) if identity else None
        payload = encode_hello(self.run, Hello(name, "gradients", envs, "test", os.getpid(), proof))
        replies = self.hello_raw(payload)
        for reply in replies:
            if reply.ok is not None:
                self.tokens[name] = decode_welcome(reply.ok.payload.to_bytes(), self.run).token
        return replies

    def nonce(self, name: str) -> bytes:
        """A nonce of the learner's for a proof to sign: the first of a secure hello's two rounds."""
        replies = self.hello_raw(encode_hello(self.run, Hello(name, "gradients", ENVS, "test", os.getpid(), {})))
        return decode_challenge(next(r.ok for r in replies if r.ok is not None).payload.to_bytes(), self.run)

    def hello_raw(self, payload: bytes) -> list:
        return list(self.session.get(self.keys.hello, payload=payload, timeout=safety(0.1)))  # answered at once

    def gradient(self, actor: str, value: float = 0.01, frames: int = ENVS * T_MAX, **fields) -> bytes:
        w = self.weights()
        grads = {n: torch.full_like(p, value) for n, p in self.net.named_parameters() if n.endswith("bias")}
        base = dict(actor=actor, incarnation=w.incarnation, version=w.version, frames=frames, kl=None)
        base.update(token=self.tokens.get(actor, ""))
        base.update(losses={"loss": 0.1, "entropy": 1.0, "policy_loss": 0.0, "value_loss": 0.0, "sf_loss": 0.0})
        base.update(fields)
        return encode_gradient(self.run, Gradient(grads=grads, **base), "bf16")

    def rollout_fields(self, actor: str, steps: int = T_MAX, envs: int = ENVS) -> dict:
        w = self.weights()
        rng = np.random.default_rng(0)
        states = self.scenes[0].num_states
        ids = lambda *shape: rng.integers(0, states, size=shape).astype(np.int32)  # noqa: E731
        return dict(
            actor=actor,
            incarnation=w.incarnation,
            token=self.tokens.get(actor, ""),
            version=w.version,
            states=ids(steps, envs, 1),
            next_states=ids(steps, envs, 1),
            last_states=ids(envs, 1),
            goals=ids(envs, 1),
            scene_index=np.zeros(envs, np.int32),
            actions=rng.integers(0, 4, size=(steps, envs)).astype(np.uint8),
            rewards=np.full((steps, envs), -0.01, np.float32),
            terminated=np.zeros((steps, envs), bool),
            truncated=np.zeros((steps, envs), bool),
            behaviour_logits=np.zeros((steps, envs, 4), np.float32),
        )

    def stats_fields(self, actor: str, episodes: list) -> dict:
        return dict(
            actor=actor,
            token=self.tokens.get(actor, ""),
            frames=40,
            frames_per_second=40.0,
            bytes_sent=1,
            version=0,
            episodes=episodes,
            weight_latencies=[],
        )

    def close(self) -> None:
        self.observer.close()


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
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=safety(0.1))  # ip takes ms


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
