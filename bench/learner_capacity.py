"""Learner capacity: how many actors one learner can feed, measured against synthetic actors.

    python bench/learner_capacity.py [--actors 1,4,16,64] [--modes gradients,rollouts] [--seconds 20]
        [--warmup 3] [--no-credit] [--helpers 2] [--envs N] [--set KEY=VALUE ...] [--no-real-actor] [--no-train]
        [--scenes scenes/tiny] [--logs DIR]

For each mode and each actor count it starts one real learner (`usfnav learner` on a free loopback port,
the scenes of `--scenes`, `dashboard = false`) and one or two helper processes that simulate the actors.
Each helper holds one Zenoh client session. For every simulated actor it does what a real actor does
before acting: a `hello` query (with its envs and mode), the welcome, the weights, a liveliness token,
stats once a second. It then builds one real update (a rollout of envs x t_max frames collected with the
learner's weights in the vector env, and in gradient mode the gradient of that rollout) and replays it at
full rate on that actor's key, re-encoded with the newest weights version and the learner's incarnation so
that nothing is dropped as stale. On one host its messages go from Zenoh's shared memory, written once per
weights version, so that a send costs the helper a reference rather than a 12.6 MB copy. Like a real actor
it keeps at most `max_updates_in_flight` updates unconsumed, counts credit back from the weights' `consumed`
map and never waits more than 2 s for it.
`--no-credit` ignores credit, to show how the learner degrades when it is flooded: what it drops is
counted, and its memory stays bounded by its queue limits.

It prints one markdown row per (mode, actors), measured over `--seconds` after `--warmup`:
- sent/s: updates the synthetic actors pushed; applied/s: updates the learner applied (its frames over
  the frames of one update); learner steps/s: its version's rate (in rollout mode one step learns from up
  to `learner_batch` rollouts); frames/s: the frames the learner applied;
- queue max: the deepest hand-off queue seen in status samples every 0.5 s, against `queue_size`;
- dropped and rejected: the learner's counts over the window (reasons below the table);
- lag mean / max: the learner's policy lag; weights p50 / p99: from the learner's `published` time to a
  synthetic actor reading the broadcast (a real actor also decodes and loads it: add that);
- learner RSS: its resident memory before the load, and its peak (VmHWM) with, in brackets, the largest
  part of it that was shared memory (RssShmem: Zenoh's pools, the learner's own and those of same-host
  senders it maps, which remote actors would not add);
- learner CPU: the cores' worth of CPU time the learner used in the window (2.00: two cores busy); helpers'
  CPU: the same for the synthetic actors' processes, which on one machine take it from the learner;
- credit waits: times a synthetic actor waited the full 2 s for credit and pushed anyway, in the window
  (those since the load began, start-up included, are in the notes below the table).
Below the table: drop and rejection reasons, the credit that never came back once the learner's queue had
drained (it should be none), the machine's load average at each point's end, and the size of one update.

First, `usfnav train` alone runs on the same scenes with its defaults and the dashboard off (skip it with
`--no-train`): the notes give each point's frames/s as a multiple of its frames/s, the figure that says
whether a fleet outruns one machine.

Then, per mode, one real `usfnav actor` with the same envs runs against a fresh learner (skip it with
`--no-real-actor`): the table's frames/s divided by its frames/s is the number of such actors one learner
can feed. On one machine the helpers, and that actor, share the cores with the learner: the learner would
absorb more with the actors elsewhere, and an actor with cores of its own acts faster. The helpers' one
session each also means the learner sends each weights broadcast to one or two sessions, not to one per
actor machine.

Every process it starts (learners, helpers, the real actor) is killed by PID and reaped when its point
ends, also on Ctrl-C or an error. A helper is this same file run as `learner_capacity.py _helper JOB`.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import queue
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SCENES = ROOT / "scenes" / "tiny"
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import zenoh  # noqa: E402
from zenoh.handlers import RingChannel  # noqa: E402

from common.addresses import free_endpoint  # noqa: E402
from common.env.vector import VectorNavigationEnv  # noqa: E402
from common.scenes.format import load_scene  # noqa: E402
from common.training.config import (  # noqa: E402
    ACTOR_MODES,
    GRADIENTS,
    ROLLOUTS,
    deal_tasks,
    load_config,
    parse_overrides,
)
from common.training.precision import WIRE_DTYPES  # noqa: E402
from common.training.rollout import RolloutCollector, compute_update  # noqa: E402
from common.training.state import build_agent  # noqa: E402
from common.wire.keys import Keys  # noqa: E402
from common.wire.messages import (  # noqa: E402
    Gradient,
    Hello,
    ModelSpec,
    RolloutMessage,
    Stats,
    Status,
    Welcome,
    count,
    decode_weights,
    decode_welcome,
    encode_gradient,
    encode_hello,
    encode_rollout,
    encode_stats,
    field,
    unpack_header,
)
from common.wire.session import zenoh_config  # noqa: E402
from tests.service import Processes, connect_observer, usfnav, wait_for  # noqa: E402

RUN = "capacity"
HELPER = "_helper"  # argv[1] of the synthetic-actor processes this file starts
MAX_WAIT_FOR_CREDIT_SECONDS = 2.0  # as actor/worker.py: a DROP broadcast can be lost, so never wait forever
STATS_SECONDS = 1.0  # real actors send stats once a second; the learner's bookkeeper handles them
STATUS_SAMPLE_SECONDS = 0.5


# --- the synthetic actors (one helper process simulates several) ---------------------------------------------
@dataclasses.dataclass
class SimulatedActor:
    name: str
    token: str  # its welcome's: every update and stats carries it
    publisher: zenoh.Publisher
    stats_publisher: zenoh.Publisher
    pushed: int = 0  # updates sent to this learner
    consumed: int = 0  # of those, how many the learner took off its queue (from the weights' `consumed`)
    waiting_since: float = 0.0
    credit_waits: int = 0
    payload: zenoh.ZBytes | bytes = b""
    payload_version: int = -1  # the weights version `payload` was encoded with
    frames_at_last_stats: int = 0


def register(session: zenoh.Session, keys: Keys, hello: Hello) -> Welcome:
    """The welcome for one simulated actor (its `hello` query, as actor/worker.py sends it)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        for reply in session.get(keys.hello, payload=encode_hello(keys.run, hello), timeout=5.0):
            if reply.ok is not None:
                return decode_welcome(reply.ok.payload.to_bytes(), keys.run)
            reason = reply.err.payload.to_string()
            if reason != "Timeout":
                raise RuntimeError(f"the learner refused {hello.actor}: {reason}")
        time.sleep(0.5)
    raise RuntimeError(f"no welcome for {hello.actor} within 60 s")


def fetch_weights(session: zenoh.Session, keys: Keys) -> bytes:
    for _ in range(30):
        for reply in session.get(keys.weights_query, timeout=10.0):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        time.sleep(0.5)
    raise RuntimeError("the learner did not answer the weights query")


def build_update(
    welcome: Welcome, weights_payload: bytes, keys: Keys, mode: str, envs: int
) -> tuple[Callable[[str, str, str, int], bytes], bytes, int]:
    """One real update, as a real actor with `envs` envs makes it: a rollout of t_max steps collected with
    the learner's weights (and in gradient mode its gradient). Returns an encoder for (actor, token,
    incarnation, version), the bytes that follow what it encodes, and the update's frames. A gradient's
    tensors are the same whoever sends it, so its encoder makes only the frame's header, and the tensors
    follow it; a rollout's encoder makes the whole message."""
    config = welcome.config
    scenes = [load_scene(s.path) for s in welcome.scenes]  # the learner's own files: same host
    device = torch.device("cpu")  # a load generator: leave any accelerator to the learner
    net, tables = build_agent(config, scenes, device)
    weights = decode_weights(weights_payload, keys.run, ModelSpec(net))  # fully checked, as an actor does
    net.load_state_dict(weights.state)
    tasks = deal_tasks(list(welcome.tasks), welcome.actor_index, envs)  # the actor's share, as actor/worker.py's
    env = VectorNavigationEnv(
        scenes,
        tasks,
        history=config.history,
        max_episode_steps=config.max_episode_steps,
        time_limit_terminal=config.time_limit_terminal,
        input_tables=tables,
    )
    collector = RolloutCollector(env, net, config, device, seed=config.seed, on_episode=lambda episode: None)
    rollout = collector.collect(weights.version)
    if mode == GRADIENTS:
        update = compute_update(net, rollout, collector.table, config, weights.beta)
        wire = WIRE_DTYPES[config.wire_precision]
        grads = {name: g.to(wire) for (name, _), g in zip(net.named_parameters(), update.grads) if g is not None}
        # a framed message's header names its tensors, never their sizes: with no values it is the whole header
        no_values = {name: g.new_empty(0) for name, g in grads.items()}

        def encode(actor: str, token: str, incarnation: str, version: int) -> bytes:
            gradient = Gradient(actor, incarnation, version, update.frames, update.kl, update.losses, no_values, token)
            return encode_gradient(keys.run, gradient, config.wire_precision)

        whole = encode_gradient(
            keys.run,
            Gradient("a", "i", 0, update.frames, update.kl, update.losses, grads, "t"),
            config.wire_precision,
        )
        header = encode("a", "t", "i", 0)
        if not whole.startswith(header):
            raise RuntimeError("a gradient's frame header is not what the wire format sends before its tensors")
        return encode, whole[len(header) :], update.frames

    def encode(actor: str, token: str, incarnation: str, version: int) -> bytes:
        return encode_rollout(
            keys.run, RolloutMessage(actor, incarnation, dataclasses.replace(rollout, version=version), token)
        )

    return encode, b"", rollout.frames


class Payloads:
    """Each simulated actor's message for one weights version. Where the helper's session uses shared memory
    (the default on one host) it is written once into a shared-memory buffer of Zenoh's, and every send of it
    passes only a reference: the learner receives what a same-host sender's session would hand it anyway,
    while the load generator stops copying 12.6 MB per send on the cores it shares with the learner. Elsewhere
    (a session with shared memory off, as across bench/multi_host.py's links, or a /dev/shm too small for the
    pool, as a container's 64 MB default) it is plain bytes. zenoh-python calls this API unstable."""

    def __init__(self, shared_memory: bool, message_bytes: int, actors: int):
        self.provider = None
        # a buffer for each actor's current message and one it may still be replacing, and a few spare
        pool = (2 * actors + 4) * message_bytes
        if shared_memory and (not Path("/dev/shm").is_dir() or shutil.disk_usage("/dev/shm").free < pool):
            # tmpfs takes a pool larger than its free space, then a write past it kills the process with SIGBUS
            print(f"/dev/shm has less than {pool:,} bytes free: sending plain bytes", file=sys.stderr)
        elif shared_memory:
            self.provider = zenoh.shm.ShmProvider.default_backend(pool)
            self.policy = zenoh.shm.BlockOn(zenoh.shm.GarbageCollect())  # the learner frees each once it copied it

    def make(self, header: bytes, tail: bytes) -> zenoh.ZBytes | bytes:
        if self.provider is None:
            return header + tail
        buffer = self.provider.alloc(len(header) + len(tail), self.policy)
        buffer[0 : len(header)] = header
        buffer[len(header) : len(header) + len(tail)] = tail
        return zenoh.ZBytes(buffer)


def weights_header(payload: bytes, keys: Keys) -> tuple[str, int, float, dict]:
    """(incarnation, version, published, consumed) of a weights broadcast. The first weights were decoded
    in full (`decode_weights`); later ones are only read for these fields, because widening millions of
    bfloat16 values 20 times a second would make the load generator, not the learner, the bottleneck."""
    message, _ = unpack_header(payload, "weights", keys.run, len(payload))
    return (
        field(message, "incarnation", str),
        count(message, "version"),
        field(message, "published", float),
        field(message, "consumed", dict),
    )


def helper_main(job: dict) -> None:
    """A synthetic-actor process: registers `job["names"]`, builds one update, then on "go" (a line on
    stdin) replays it for every name until "stop"; "mark" records the time and the updates sent so far.
    Replies are JSON lines on the original stdout; everything else goes to stderr (its log)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it kills us by PID
    replies = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # a stray print, or a native library's, must not corrupt the replies
    torch.set_num_threads(1)

    def reply(**message) -> None:
        replies.write(json.dumps(message) + "\n")

    session = None
    try:
        keys = Keys(job["run"])
        mode, envs, credit = job["mode"], job["envs"], job["credit"]
        # a host's offered load (bench/multi_host.py): updates per second for all of this helper's actors together
        pace = job.get("frames_per_second")
        session = zenoh.open(zenoh_config("client", connect=[job["endpoint"]], base=job.get("zenoh_config")))
        weights_sub = session.declare_subscriber(keys.weights, RingChannel(1))  # keeps only the newest
        welcomes = {
            name: register(session, keys, Hello(name, mode, envs, socket.gethostname(), os.getpid()))
            for name in job["names"]
        }
        first = welcomes[job["names"][0]]
        encode, tail, frames_per_update = build_update(first, fetch_weights(session, keys), keys, mode, envs)
        incarnation, max_in_flight = first.incarnation, first.config.updates_in_flight(mode)
        version = first.version
        update_key = keys.gradients if mode == GRADIENTS else keys.rollouts
        actors = [
            SimulatedActor(
                name,
                welcomes[name].token,
                session.declare_publisher(update_key(name), congestion_control=zenoh.CongestionControl.BLOCK),
                session.declare_publisher(keys.stats(name)),
            )
            for name in job["names"]
        ]
        tokens = [session.liveliness().declare_token(keys.actor_alive(a.name)) for a in actors]  # noqa: F841
        message_bytes = len(encode(actors[0].name, actors[0].token, incarnation, version)) + len(tail)
        # a later header may be a few bytes longer (a version of more digits, a longer name): room for it
        payloads = Payloads(job.get("zenoh_config") is None, message_bytes + 64, len(actors))
        reply(ready=True, frames_per_update=frames_per_update, bytes_per_update=message_bytes)

        go, stop = threading.Event(), threading.Event()
        marks: list[tuple[float, int]] = []
        totals = {"sent": 0}

        def commands() -> None:
            for line in sys.stdin:
                command = line.strip()
                if command == "go":
                    go.set()
                elif command == "mark":
                    waits = sum(a.credit_waits for a in actors)
                    marks.append((time.time(), totals["sent"], time.process_time(), waits))
                elif command == "stop":
                    break
            stop.set()  # "stop", or the parent went away (end of stdin)
            go.set()

        threading.Thread(target=commands, daemon=True).start()
        go.wait()
        began = time.perf_counter()
        latencies: list[tuple[float, float]] = []  # (when read, seconds since the learner published)
        pending_latencies: list[float] = []
        next_stats = time.perf_counter() + STATS_SECONDS
        while not stop.is_set():
            sample = weights_sub.try_recv()
            if sample is not None:
                their_incarnation, their_version, published, consumed = weights_header(sample.payload.to_bytes(), keys)
                if their_incarnation == incarnation:
                    now = time.time()
                    latencies.append((now, now - published))
                    pending_latencies.append(now - published)
                    version = max(version, their_version)
                    for a in actors:
                        a.consumed = consumed.get(a.name, a.consumed)
            now = time.perf_counter()
            progressed = False
            if pace:  # an actor bound by its CPU cannot act for the time it waited: at most one update each owed
                owed = (now - began) * pace - totals["sent"] * frames_per_update
                began += max(owed - len(actors) * frames_per_update, 0) / pace
            for a in actors:
                if pace and totals["sent"] * frames_per_update >= (now - began) * pace:
                    break  # this host's actors act no faster than `pace` frames/s
                if credit and a.pushed - a.consumed >= max_in_flight:
                    # credit-based flow control, as actor/worker.py: wait for the learner, at most 2 s
                    a.waiting_since = a.waiting_since or now
                    if now - a.waiting_since < MAX_WAIT_FOR_CREDIT_SECONDS:
                        continue
                    a.credit_waits += 1
                a.waiting_since = 0.0
                if a.payload_version != version:  # a real actor computes each update from its newest weights
                    a.payload = payloads.make(encode(a.name, a.token, incarnation, version), tail)
                    a.payload_version = version
                a.publisher.put(a.payload)
                a.pushed += 1
                totals["sent"] += 1
                progressed = True
            if now >= next_stats:
                for i, a in enumerate(actors):
                    frames = a.pushed * frames_per_update
                    fps = (frames - a.frames_at_last_stats) / STATS_SECONDS
                    mine = tuple(pending_latencies) if i == 0 else ()  # each broadcast's latency once per helper
                    sent = a.pushed * len(a.payload)
                    stats = Stats(a.name, frames, fps, sent, max(version, 0), (), mine, a.token)
                    a.stats_publisher.put(encode_stats(keys.run, stats))
                    a.frames_at_last_stats = frames
                pending_latencies = []
                next_stats += STATS_SECONDS
            if not progressed:
                time.sleep(0.001)  # every actor is waiting for credit
        # Pushing has stopped: once the learner has emptied its queue, every update it took counts in the
        # weights' `consumed`, so what is still missing is credit that never comes back (dropped updates).
        settled = time.monotonic()
        deadline = settled + 8.0
        while time.monotonic() < deadline and time.monotonic() - settled < 1.5:
            sample = weights_sub.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            consumed = weights_header(sample.payload.to_bytes(), keys)[3]
            for a in actors:
                if consumed.get(a.name, a.consumed) != a.consumed:
                    a.consumed, settled = consumed[a.name], time.monotonic()
        reply(
            done=True,
            sent=totals["sent"],
            marks=marks,
            latencies=latencies,
            credit_waits=sum(a.credit_waits for a in actors),
            unreturned=sum(a.pushed - a.consumed for a in actors),
            pushed=sum(a.pushed for a in actors),
        )
    except Exception as exc:
        traceback.print_exc()
        reply(error=f"{type(exc).__name__}: {exc}")
    finally:
        if session is not None:
            session.close()


# --- the parent: one learner and its helpers per point -----------------------------------------------------
class Helper:
    """A synthetic-actor process; `receive` reads its JSON replies, failing with its log when it died."""

    def __init__(self, job: dict, log: Path, prefix: tuple[str, ...] = ()):
        """`prefix`: a command that runs it elsewhere, as `ip netns exec HOST` (bench/multi_host.py)."""
        self.log = log
        with open(log, "w") as err:
            self.process = subprocess.Popen(
                [*prefix, sys.executable, str(Path(__file__).resolve()), HELPER, json.dumps(job)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=err,
                text=True,
                start_new_session=True,  # the terminal's Ctrl-C goes to the parent, which kills us by PID
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        self.replies: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self.replies.put(json.loads(line))
        self.replies.put(None)

    def send(self, command: str) -> None:
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()

    def receive(self, timeout: float, what: str) -> dict:
        try:
            message = self.replies.get(timeout=timeout)
        except queue.Empty:
            message = {"error": f"no reply within {timeout:.0f} s"}
        if message is None or "error" in message:
            reason = "it exited" if message is None else message["error"]
            raise RuntimeError(f"a synthetic-actor process failed while {what}: {reason}\n{tail(self.log)}")
        return message

    def kill(self) -> None:
        try:
            os.kill(self.process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.process.wait(timeout=30)


def tail(path: Path, lines: int = 30) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except FileNotFoundError:
        return ""


def memory_mib(pid: int, key: str) -> float:
    """VmRSS (resident now) or VmHWM (peak resident) of a process, in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(key)


def cpu_seconds(pid: int) -> float:
    """User and system CPU time a process has used, all its threads together."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


class Learner:
    """One `usfnav learner` process on a free loopback port (or `endpoint`, with a Zenoh config file), and a
    Zenoh client that queries its status."""

    def __init__(
        self,
        mode: str,
        args: argparse.Namespace,
        folder: Path,
        processes: Processes,
        endpoint: str | None = None,
        zenoh_config_file: str | None = None,
    ):
        self.folder = folder
        self.endpoint = endpoint or free_endpoint()
        minutes = (args.warmup + args.seconds + 180) / 60  # a safety limit: the learner stops itself
        self.process = processes.start(
            "learner",
            "learner",
            "--scenes",
            str(args.scenes),
            "--out",
            str(folder / "run"),
            "--listen",
            self.endpoint,
            "--run",
            RUN,
            "--minutes",
            f"{minutes:.2f}",
            *(("--zenoh-config", zenoh_config_file) if zenoh_config_file else ()),
            *("--set", f"mode={mode}", "--set", "status_seconds=1", "--set", "dashboard=false"),
            *(item for setting in args.set for item in ("--set", setting)),  # the user's, last: they win
        )
        self.pid = self.process.pid
        self.observer = connect_observer(self.endpoint, RUN, expected=6, base=zenoh_config_file)
        try:
            wait_for(lambda: self.check() and self.observer.status_reply(), 6, "the learner to answer status queries")
        except BaseException:
            self.observer.close()  # the caller never gets this object to close
            raise

    def check(self) -> bool:
        """True while the learner runs; its exit is an error, with the end of its log."""
        if self.process.poll() is not None:
            raise RuntimeError(
                f"the learner exited with {self.process.returncode}:\n{tail(self.folder / 'learner.log')}"
            )
        return True

    def status(self, timeout: float = 5.0, retries: int = 5) -> Status | None:
        for _ in range(retries):  # a reply can time out under load
            self.check()
            found = self.observer.status_reply(timeout=timeout)
            if found is not None:
                return found
        if retries > 1:
            raise RuntimeError("the learner stopped answering status queries")
        return None

    def wait(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.check()
            time.sleep(0.2)

    def close(self) -> None:
        self.observer.close()


def measure(mode: str, actors: int, args: argparse.Namespace, folder: Path) -> dict:
    """One point: a fresh learner (so its peak RSS is this point's), the helpers, the window, the figures."""
    processes = Processes(folder)
    helpers: list[Helper] = []
    learner = None
    try:
        learner = Learner(mode, args, folder, processes)
        idle_rss = memory_mib(learner.pid, "VmRSS")
        names = [f"sim-{i:03d}" for i in range(actors)]
        groups = [names[h :: args.helpers] for h in range(min(args.helpers, actors))]
        job = {"endpoint": learner.endpoint, "run": RUN, "mode": mode, "envs": args.envs, "credit": not args.no_credit}
        helpers = [Helper({**job, "names": group}, folder / f"helper-{i}.log") for i, group in enumerate(groups)]
        ready = [h.receive(180, "registering and building its update") for h in helpers]
        frames_per_update = ready[0]["frames_per_update"]
        for h in helpers:
            h.send("go")
        learner.wait(args.warmup)
        start = learner.status()
        for h in helpers:
            h.send("mark")
        t0, cpu0 = time.time(), cpu_seconds(learner.pid)
        queue_max, end_at = start.queue_depth, time.monotonic() + args.seconds
        memory = []  # (seconds into the window, anonymous, file-backed, shared-memory MiB): is it bounded?
        while time.monotonic() < end_at:
            time.sleep(STATUS_SAMPLE_SECONDS)
            sample = learner.status(timeout=2.0, retries=1)
            if sample is not None:
                queue_max = max(queue_max, sample.queue_depth)
            memory.append(
                (
                    round(time.time() - t0, 2),
                    *(round(memory_mib(learner.pid, k)) for k in ("RssAnon", "RssFile", "RssShmem")),
                )
            )
        for h in helpers:
            h.send("mark")
        end = learner.status()
        t1, cpu1 = time.time(), cpu_seconds(learner.pid)
        queue_max = max(queue_max, end.queue_depth)
        peak_rss = memory_mib(learner.pid, "VmHWM")
        for h in helpers:
            h.send("stop")
        done = [h.receive(30, "reporting its counts") for h in helpers]
        after = learner.status()  # every drop since the load began, to hold against the credit never returned
        seconds = t1 - t0
        sent = sum(d["marks"][1][1] - d["marks"][0][1] for d in done if len(d["marks"]) == 2)
        latencies = [1000 * lat for d in done for when, lat in d["latencies"] if t0 <= when <= t1]
        dropped = {k: v - start.dropped.get(k, 0) for k, v in end.dropped.items() if v - start.dropped.get(k, 0)}
        rejected = {k: v - start.rejected.get(k, 0) for k, v in end.rejected.items() if v - start.rejected.get(k, 0)}
        frames = end.frames - start.frames
        return {
            "mode": mode,
            "actors": actors,
            "credit": not args.no_credit,
            "seconds": seconds,
            "bytes_per_update": ready[0]["bytes_per_update"],
            "frames_per_update": frames_per_update,
            "sent_per_second": sent / seconds,
            "applied_per_second": frames / frames_per_update / seconds,
            "steps_per_second": (end.updates - start.updates) / seconds,
            "frames_per_second": frames / seconds,
            "queue_max": queue_max,
            "queue_size": load_config(None, parse_overrides(args.set)).queue_size,
            "dropped": dropped,
            "rejected": rejected,
            "rejections": sorted({r.get("reason", "?") for r in end.rejections if r.get("time", 0) >= t0 - 1}),
            "lag": end.policy_lag,
            "latency_p50": percentile(latencies, 50),
            "latency_p99": percentile(latencies, 99),
            "idle_rss": idle_rss,
            "peak_rss": peak_rss,
            "credit_waits": sum(d["marks"][1][3] - d["marks"][0][3] for d in done if len(d["marks"]) == 2),
            "credit_waits_total": sum(d["credit_waits"] for d in done),
            "unreturned": sum(d["unreturned"] for d in done),
            "pushed": sum(d["pushed"] for d in done),
            "dropped_total": sum(after.dropped.values()),
            "learner_cores": (cpu1 - cpu0) / seconds,
            "helper_cores": sum(d["marks"][1][2] - d["marks"][0][2] for d in done if len(d["marks"]) == 2) / seconds,
            "load_average": os.getloadavg()[0],
            "shm_rss": max((m[3] for m in memory), default=0),
            "memory": memory,
        }
    finally:
        for h in helpers:
            h.kill()
        if learner is not None:
            learner.close()
        processes.close()  # SIGKILL by PID (its session), then reaped


def measure_real_actor(mode: str, args: argparse.Namespace, folder: Path) -> dict:
    """The other half of "how many actors": what one real `usfnav actor` (same envs, same mode) acts per
    second against a learner on this machine, from the frames/s its stats report."""
    processes = Processes(folder)
    learner = None
    try:
        learner = Learner(mode, args, folder, processes)
        name = "real-0"
        processes.start(
            "actor", "actor", "--connect", learner.endpoint, "--name", name, "--mode", mode, "--envs", str(args.envs)
        )

        def acted() -> int:
            return learner.status().actors.get(name, {}).get("frames", 0)

        wait_for(lambda: acted() > 0, 9, "the real actor to report frames")
        learner.wait(args.warmup)
        first, t0 = acted(), time.monotonic()
        learner.wait(min(args.seconds, 10.0))
        return {"mode": mode, "frames_per_second": (acted() - first) / (time.monotonic() - t0)}
    finally:
        if learner is not None:
            learner.close()
        processes.close()


def measure_train(args: argparse.Namespace, folder: Path) -> dict:
    """What one machine does alone: `usfnav train` with its defaults on the same scenes (and the same --set, with
    the dashboard off as the learner has it), its frames/s over the measured window read from its
    metrics.jsonl, after the same warm-up."""
    processes = Processes(folder)
    try:
        agent = load_config(None, parse_overrides(args.set)).agent
        overrides = [f"--set={item}" for item in ("dashboard=false", "metrics_seconds=0.5", *args.set)]
        minutes = (args.warmup + args.seconds + 60) / 60  # its start (the scenes, the network) comes first
        run = folder / "train"
        train = processes.start(
            "train",
            "train",
            "--agent",
            agent,
            "--scenes",
            str(args.scenes),
            "--out",
            str(run),
            "--minutes",
            f"{minutes:g}",
            *overrides,
        )

        def latest() -> tuple[float, int] | None:
            if train.poll() is not None:
                raise RuntimeError(f"usfnav train ended early; see {folder / 'train.log'}")
            try:
                lines = (run / "metrics.jsonl").read_text().splitlines()
            except OSError:
                return None
            rows = [json.loads(line) for line in lines if line.endswith("}")]
            rows = [(r["wall"], r["frames"]) for r in rows if r.get("kind") == "learner"]
            return rows[-1] if rows and rows[-1][1] > 0 else None

        wait_for(latest, 60, "usfnav train to learn")
        time.sleep(args.warmup)
        start = latest()
        time.sleep(args.seconds)
        end = latest()
        return {"frames_per_second": (end[1] - start[1]) / (end[0] - start[0])}
    finally:
        processes.close()


# --- the report -------------------------------------------------------------------------------------------
HEADER = (
    "| mode | actors | sent/s | applied/s | learner steps/s | frames/s | queue max | dropped | rejected "
    "| lag mean / max | weights p50 / p99 ms | learner RSS MiB: idle / peak (shm) | learner CPU | helpers' CPU "
    "| credit waits |"
)


def lag_cell(lag: dict) -> str:
    """A status's policy lag as a table cell: mean / max, or - before any update."""
    return "-" if lag.get("mean") is None else f"{lag['mean']:.1f} / {lag['max']:.0f}"


def row(r: dict) -> str:
    p50, p99 = r["latency_p50"], r["latency_p99"]
    latency = "-" if p50 is None else f"{p50:.0f} / {p99:.0f}"
    mode = r["mode"] + ("" if r["credit"] else ", no credit")
    return (
        f"| {mode} | {r['actors']} | {r['sent_per_second']:,.1f} | {r['applied_per_second']:,.1f} "
        f"| {r['steps_per_second']:,.1f} | {r['frames_per_second']:,.0f} | {r['queue_max']} / {r['queue_size']} "
        f"| {sum(r['dropped'].values()):,} | {sum(r['rejected'].values()):,} | {lag_cell(r['lag'])} | {latency} "
        f"| {r['idle_rss']:,.0f} / {r['peak_rss']:,.0f} ({r['shm_rss']:,.0f}) | {r['learner_cores']:.2f} "
        f"| {r['helper_cores']:.2f} | {r['credit_waits']:,} |"
    )


def machine() -> str:
    model = "unknown CPU"
    memory = ""
    try:
        model = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
        kib = next(
            int(x.split()[1]) for x in Path("/proc/meminfo").read_text().splitlines() if x.startswith("MemTotal")
        )
        memory = f", {kib / 1024**2:.0f} GiB"
    except (OSError, StopIteration):
        pass
    return (
        f"{model}, {os.cpu_count()} cores{memory}; Python {platform.python_version()}, torch {torch.__version__}, "
        f"{platform.system()} {platform.release()}"
    )


def memory_bandwidth() -> float:
    """GB/s that a torch copy of 512 MiB moves on all of this machine's threads (read and write counted), the
    bound on any pass over gradients: the learner's capacity is set against it."""
    source, target = torch.ones(2**27), torch.empty(2**27)
    target.copy_(source)
    best = math.inf
    for _ in range(5):
        start = time.perf_counter()
        target.copy_(source)
        best = min(best, time.perf_counter() - start)
    return 2 * source.numel() * 4 / best / 1e9


def print_report(results: list[dict], real: dict[str, float], train: float | None) -> None:
    print()
    if not results:
        print("(no point finished)")
        return
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    for r in results:
        print(row(r))
    notes = []
    for r in results:
        what = f"{r['mode']}, {r['actors']} actors" + ("" if r["credit"] else ", no credit")
        if r["dropped"]:
            notes.append(f"- {what}: dropped " + ", ".join(f"{n:,} {k}" for k, n in sorted(r["dropped"].items())))
        if r["dropped_total"] != sum(r["dropped"].values()):
            notes.append(f"- {what}: the learner dropped {r['dropped_total']:,} since the load began, start-up counted")
        if r["credit_waits_total"] != r["credit_waits"]:
            notes.append(
                f"- {what}: {r['credit_waits_total']:,} credit waits since the load began, "
                f"{r['credit_waits']:,} of them in the window"
            )
        if r["unreturned"]:
            notes.append(
                f"- {what}: of {r['pushed']:,} updates pushed, {r['unreturned']:,} never had their credit returned "
                f"once the learner's queue had drained; the learner dropped {r['dropped_total']:,} in all"
            )
        if r["rejected"]:
            reasons = "; ".join(r["rejections"][:5])
            notes.append(f"- {what}: rejected {dict(r['rejected'])}: {reasons}")
    loads = ", ".join(f"{r['load_average']:.1f}" for r in results)
    notes.append(f"- load average (1 min) at the end of each point, in table order: {loads}")
    if results:
        first = {r["mode"]: r for r in results}
        for mode, r in first.items():
            notes.append(
                f"- one {mode} update: {r['frames_per_update']} frames, {r['bytes_per_update']:,} bytes on the wire"
            )
    if train:
        notes.append(
            f"- `usfnav train` alone (its defaults, dashboard off) trained {train:,.0f} frames/s here; the learner's "
            "frames/s over it, in table order: " + ", ".join(f"{r['frames_per_second'] / train:.1f}x" for r in results)
        )
    for mode, fps in real.items():
        best = max((r["frames_per_second"] for r in results if r["mode"] == mode and r["credit"]), default=None)
        line = f"- one real `usfnav actor` ({mode}, same envs) acted {fps:,.0f} frames/s beside a learner here"
        if best and fps > 0:
            line += f": the learner's best {best:,.0f} frames/s above would take about {best / fps:.1f} such actors"
        notes.append(line)
    if notes:
        print()
        print("\n".join(notes))


def parse_list(text: str, convert: Callable[[str], object], name: str) -> list:
    try:
        return [convert(item.strip()) for item in text.split(",") if item.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: expected a comma-separated list, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, prog="learner_capacity.py"
    )
    parser.add_argument(
        "--actors",
        default="1,4,16,64",
        help="comma-separated numbers of simulated actors; one point (a fresh learner) per number and mode "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--modes",
        default="gradients,rollouts",
        help="comma-separated actor modes to measure: gradients (actors push A3C gradients) and/or rollouts "
        "(actors push rollouts by reference, the learner computes the gradients) (default: %(default)s)",
    )
    parser.add_argument(
        "--seconds", type=float, default=20.0, help="measured window of each point, in seconds (default: %(default)s)"
    )
    parser.add_argument(
        "--warmup",
        type=float,
        default=3.0,
        help="seconds of load before the window opens, so that the queue reaches its steady state (default: "
        "%(default)s)",
    )
    parser.add_argument(
        "--no-credit",
        action="store_true",
        help="ignore the protocol's credit (max_updates_in_flight): push as fast as Zenoh takes the updates, to "
        "show the learner's degradation under a flood (counted drops, memory bounded by queue_size)",
    )
    parser.add_argument(
        "--helpers",
        type=int,
        default=2,
        help="synthetic-actor processes, each one Zenoh client session; the simulated actors are dealt out "
        "among them (default: %(default)s)",
    )
    parser.add_argument(
        "--envs",
        type=int,
        help="envs of each simulated actor: its hello says so, and one update covers envs x t_max frames "
        "(default: the run's actor_envs)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a config override for the learner, as `usfnav learner --set` (repeatable), e.g. --set history=1, "
        "--set queue_size=256, --set appliers=1, --set agent=sfdp; the bench sets mode, status_seconds=1 and "
        "dashboard=false, which these override",
    )
    parser.add_argument(
        "--no-real-actor",
        action="store_true",
        help="skip the reference point per mode: one real `usfnav actor` with the same envs against a fresh "
        "learner, whose frames/s turn the table's frames/s into a number of actors",
    )
    parser.add_argument(
        "--no-train",
        action="store_true",
        help="skip the reference point of `usfnav train` alone on the same scenes (its defaults, dashboard off), "
        "whose frames/s the learner's are compared with",
    )
    parser.add_argument(
        "--scenes",
        type=Path,
        default=DEFAULT_SCENES,
        help="scene folder of the learner (default: scenes/tiny in the repository, built with `usfnav scenes build "
        "--preset tiny` when it does not exist; any other folder must exist)",
    )
    parser.add_argument(
        "--logs",
        type=Path,
        help="keep each point's learner and helper logs under this folder (default: a temporary folder, removed)",
    )
    return parser


def main() -> int:
    parser = build_parser()
    args = parser.parse_args()
    try:
        actor_counts = parse_list(args.actors, int, "--actors")
        modes = parse_list(args.modes, str, "--modes")
        config = load_config(None, parse_overrides(args.set))  # the learner's config, to check it early
    except (argparse.ArgumentTypeError, ValueError) as exc:
        parser.error(str(exc))
    if not actor_counts or min(actor_counts) < 1:
        parser.error("--actors: expected positive numbers")
    if not modes or not set(modes) <= set(ACTOR_MODES):
        parser.error(f"--modes: expected some of {', '.join(ACTOR_MODES)}, got {args.modes!r}")
    if args.helpers < 1 or args.seconds <= 0 or args.warmup < 0:
        parser.error("--helpers must be at least 1, --seconds positive and --warmup not negative")
    args.envs = args.envs or config.actor_envs
    if not args.scenes.exists():
        if args.scenes.resolve() != DEFAULT_SCENES:  # a tiny preset under another name would mislabel every figure
            build = f"usfnav scenes build --preset thesis --out {args.scenes}"
            parser.error(f"--scenes: {args.scenes} does not exist ({build})")
        print(f"building the tiny scene preset in {args.scenes}", flush=True)
        built = usfnav("scenes", "build", "--preset", "tiny", "--out", str(args.scenes))
        if built.returncode != 0:
            sys.exit(f"could not build the scenes:\n{built.stdout}{built.stderr}")

    print("# Learner capacity")
    print(f"- machine: {machine()}")
    print(f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}")
    print(f"- load average at the start (1, 5, 15 min): {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"- command: {shlex.join(['python', *sys.argv])}")
    print(
        f"- memory bandwidth: {memory_bandwidth():.1f} GB/s (a torch copy of 512 MiB, "
        f"{torch.get_num_threads()} threads)"
    )
    print(
        f"- learner: {config.agent}, history {config.history}, {config.appliers} appliers, queue_size "
        f"{config.queue_size}, updates in flight {config.updates_in_flight(GRADIENTS)} (gradients) and "
        f"{config.updates_in_flight(ROLLOUTS)} (rollouts), weights every "
        f"{config.weights_seconds:g} s, {config.wire_precision} wire; scenes {args.scenes}"
    )
    print(
        f"- synthetic actors: {args.envs} envs x t_max {config.t_max} per update, "
        f"{'credit ignored' if args.no_credit else 'credit-based flow control'}, in up to {args.helpers} "
        f"helper processes; {args.warmup:g} s warm-up, then {args.seconds:g} s measured per point",
        flush=True,
    )
    results: list[dict] = []
    real: dict[str, float] = {}
    points = [(mode, n) for mode in modes for n in actor_counts]
    steps = len(points) + (0 if args.no_real_actor else len(modes)) + (0 if args.no_train else 1)
    train: float | None = None
    began = time.monotonic()

    def run_point(name: str, measure_it: Callable[..., dict], *arguments: object) -> dict:
        """`measure_it(*arguments, folder)` in a folder of its own: under --logs, kept with its result; else
        temporary."""
        if args.logs:
            folder = args.logs / name
            folder.mkdir(parents=True, exist_ok=True)
            result = measure_it(*arguments, folder)
            (folder / "result.json").write_text(json.dumps(result, indent=1))
            return result
        folder = Path(tempfile.mkdtemp(prefix="learner-capacity-"))
        try:
            return measure_it(*arguments, folder)
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    try:
        step = 0
        if not args.no_train:
            step += 1
            print(f"[{step}/{steps}] usfnav train alone, for reference: starting", flush=True)
            train = run_point("train", measure_train, args)["frames_per_second"]
            print(f"[{step}/{steps}] usfnav train: {train:,.0f} frames/s", flush=True)
        for mode in modes:
            for n in actor_counts:
                step += 1
                print(f"[{step}/{steps}] {mode}, {n} simulated actors: starting", flush=True)
                name = f"{mode}-{n}{'-no-credit' if args.no_credit else ''}"
                results.append(run_point(name, measure, mode, n, args))
                print(f"[{step}/{steps}] {row(results[-1])}", flush=True)
            if not args.no_real_actor:
                step += 1
                print(f"[{step}/{steps}] {mode}, one real actor for reference: starting", flush=True)
                reference = run_point(f"{mode}-real-actor", measure_real_actor, mode, args)
                real[mode] = reference["frames_per_second"]
                print(f"[{step}/{steps}] one real actor: {real[mode]:,.0f} frames/s", flush=True)
    except KeyboardInterrupt:
        print("interrupted: every process this bench started was killed; the points measured so far:")
        print_report(results, real, train)
        return 130
    print_report(results, real, train)
    print(f"\n{steps} points in {time.monotonic() - began:.0f} s")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == HELPER:
        helper_main(json.loads(sys.argv[2]))
    else:
        sys.exit(main())
