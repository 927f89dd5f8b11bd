"""Fault-injection soak of the distributed service: a learner and actors on the `tiny` preset, real processes,
real faults, and the figures a user would notice.

    python bench/soak.py [--minutes 15] [--only kills,stop,learner,link,disk] [--kills 10] [--actors 2]
        [--stop-seconds 15] [--cut-seconds 10] [--disk-mb 96] [--checkpoint-seconds 2] [--seed 0]
        [--scenes DIR] [--out DIR]

What it injects, each with what it measures (docs/reliability.md, "Soak"):
- kills: `kill -9` of a random actor, N times, each restarted under the same --name: rejoin time, from the
  restart to that actor's frames moving again in the learner's status;
- stop: SIGSTOP of an actor for longer than Zenoh's lease (10 s by default), then SIGCONT: the time until
  it trains again; the learner must stay up;
- learner: `kill -9` of the learner, restarted with --resume (same run folder, same --listen): the time until
  the actors train again, the updates lost (updates at the kill, from the last status before it, minus the
  checkpoint's), and whether versions stay monotonic (the resumed learner's first version above every
  version the killed one published, in its status or its weights);
- link: the learner and actors in two network namespaces (tests/service.py two_namespaces()) with
  deploy/zenoh/multi-host.json5; the veth link is set down for --cut-seconds, then up: the time from link up
  to the actors' frames moving again (target: 5 s);
- disk: the learner's run folder on a small tmpfs, filled by a file while checkpoints are due: training
  must go on, the previous checkpoint stay valid (`torch.load(weights_only=True)`, the same updates), the
  error be logged once per checkpoint interval; then the file is removed and the next checkpoint must land.
The kills, stop and learner injections share one loopback run; link and disk get a run each. Every run
ends with SIGTERM to its learner: the final checkpoint must load with `torch.load(weights_only=True)` and
every process must exit. At the end no process the soak started (nor any child of one) may be left.

Every process runs in its own session and is killed by PID and reaped in try/finally; namespaces and the
tmpfs are removed afterwards, on Ctrl-C too. The exit status is 1 when any check fails. The logs of every
process stay in --out (a new temporary folder by default).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import json
import math
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # tests.service, when run as `python bench/soak.py`

import msgpack  # noqa: E402
import torch  # noqa: E402
import zenoh  # noqa: E402

from common.addresses import free_endpoint  # noqa: E402
from tests.service import (  # noqa: E402
    NamespacesUnavailable,
    Observer,
    Processes,
    child_pids,
    ip,
    two_namespaces,
)

PHASES = ("kills", "stop", "learner", "link", "disk")
# history 1 and 8 envs per actor keep the tiny preset quick on 2 cores (as tests/test_distributed.py FAST)
FAST = ("--set", "history=1", "--set", "status_seconds=1", "--set", "actor_envs=8")
MULTI_HOST = REPO / "deploy" / "zenoh" / "multi-host.json5"
RUN = "soak"
# a failed checkpoint's log line: it names the checkpoint and the failure (traceback frames are not counted)
CHECKPOINT_ERROR = re.compile(r"checkpoint", re.I)
FAILURE = re.compile(r"no space|errno 28|enospc|fail|error|could not|not written", re.I)


class Timeout(Exception):
    """A wait ran out: what it waited for did not happen."""


# --- what the learner's status says ---------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Sample:
    """One status reply of the learner, as the soak reads it; `t` is time.monotonic() when it arrived."""

    t: float
    incarnation: str
    version: int
    updates: int
    frames: int
    actors: dict  # name -> {"alive": bool, "frames": int}

    def actor_frames(self, name: str) -> int | None:
        return self.actors.get(name, {}).get("frames")

    def actor_alive(self, name: str) -> bool:
        return bool(self.actors.get(name, {}).get("alive"))

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))


def sample_of(status, t: float) -> Sample:
    actors = {n: {"alive": bool(a.get("alive")), "frames": int(a.get("frames", 0))} for n, a in status.actors.items()}
    return Sample(t, status.incarnation, int(status.version), int(status.updates), int(status.frames), actors)


def weights_header(payload: bytes) -> tuple[str, int] | None:
    """(incarnation, version) of a weights broadcast, without checking its tensors."""
    try:
        message = msgpack.unpackb(payload, raw=False)
        return str(message["incarnation"]), int(message["version"])
    except Exception:
        return None


def sample_learner(
    endpoint: str,
    run: str,
    stop: threading.Event,
    on_sample: Callable,
    on_weights: Callable,
    on_event: Callable,
    interval: float = 0.25,
) -> None:
    """Query the learner's status every `interval` s and hand each reply on; every weights broadcast's
    (incarnation, version) too, and each actor's liveliness token coming or going (time, name, present).
    Survives the learner going away and coming back."""
    observer = None
    subscriptions = []
    try:
        while not stop.is_set():
            if observer is None:
                try:
                    observer = Observer(endpoint, run)
                except zenoh.ZError:
                    stop.wait(0.5)
                    continue

                def weights(sample: zenoh.Sample) -> None:
                    header = weights_header(sample.payload.to_bytes())
                    if header is not None:
                        on_weights(*header)

                def liveliness(sample: zenoh.Sample) -> None:
                    name = str(sample.key_expr).rsplit("/", 1)[-1]
                    on_event(time.monotonic(), name, sample.kind == zenoh.SampleKind.PUT)

                session, keys = observer.session, observer.keys
                subscriptions = [
                    session.declare_subscriber(keys.weights, weights),
                    session.liveliness().declare_subscriber(keys.actors_alive, liveliness),
                ]
            try:
                status = observer.status_reply(timeout=1.0)
            except Exception:  # a reply that does not decode: keep sampling
                status = None
            if status is not None:
                on_sample(sample_of(status, time.monotonic()))
            stop.wait(interval)
    finally:
        for subscription in subscriptions:
            subscription.undeclare()
        if observer is not None:
            observer.close()


class Watch:
    """The learner's status over time (about 4 samples a second) and the highest weights version each
    learner incarnation broadcast. `wait` finds the first sample after a moment that satisfies a test."""

    def __init__(self):
        self.samples: list[Sample] = []
        self.published: dict[str, int] = {}  # incarnation -> highest weights version seen
        self.events: list[tuple[float, str, bool]] = []  # (time, actor, its liveliness token present)
        self.changed = threading.Condition()
        self.stop = threading.Event()

    def add(self, sample: Sample) -> None:
        with self.changed:
            self.samples.append(sample)
            self.changed.notify_all()

    def add_weights(self, incarnation: str, version: int) -> None:
        with self.changed:
            self.published[incarnation] = max(version, self.published.get(incarnation, version))

    def add_event(self, t: float, actor: str, present: bool) -> None:
        with self.changed:
            self.events.append((t, actor, present))

    def events_between(self, start: float, end: float) -> list[tuple[float, str, bool]]:
        with self.changed:
            return [e for e in self.events if start <= e[0] <= end]

    def latest(self) -> Sample | None:
        with self.changed:
            return self.samples[-1] if self.samples else None

    def since(self, t: float) -> list[Sample]:
        with self.changed:
            return [s for s in self.samples if s.t >= t]

    def wait(self, test: Callable[[Sample], bool], timeout: float, what: str, since: float | None = None) -> Sample:
        since = time.monotonic() if since is None else since
        deadline, seen = time.monotonic() + max(timeout, 0.0), 0
        with self.changed:
            while True:
                for sample in self.samples[seen:]:
                    if sample.t >= since and test(sample):
                        return sample
                seen = len(self.samples)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise Timeout(f"timed out after {timeout:.0f} s waiting for {what}")
                self.changed.wait(min(left, 0.5))

    def close(self) -> None:
        self.stop.set()


class LocalWatch(Watch):
    """Samples from this process, for a learner this process can reach; each also a line of `record`."""

    def __init__(self, endpoint: str, run: str, record: Path):
        super().__init__()
        self.record = open(record, "a")
        self.thread = threading.Thread(
            target=sample_learner,
            args=(endpoint, run, self.stop, self.add, self.add_weights, self.add_event),
            name="soak-watch",
            daemon=True,
        )
        self.thread.start()

    def add(self, sample: Sample) -> None:
        with self.changed:  # a re-entrant lock: the line goes out in the order of the samples
            super().add(sample)
            self._write(sample.to_json())

    def add_event(self, t: float, actor: str, present: bool) -> None:
        with self.changed:
            super().add_event(t, actor, present)
            self._write(json.dumps({"event": [t, actor, present]}))

    def _write(self, line: str) -> None:
        if not self.record.closed:  # a Zenoh callback may come after close()
            self.record.write(line + "\n")

    def close(self) -> None:
        super().close()
        self.thread.join(timeout=10)
        with self.changed:
            self.record.close()


class RemoteWatch(Watch):
    """Samples from a probe process (`soak.py _probe`), for a learner in a network namespace: its JSON lines."""

    def __init__(self, log: Path):
        super().__init__()
        self.log = log
        self.thread = threading.Thread(target=self._follow, name="soak-follow", daemon=True)
        self.thread.start()

    def _follow(self) -> None:
        while not self.log.exists() and not self.stop.is_set():
            self.stop.wait(0.1)
        with open(self.log) as lines:
            pending = ""
            while not self.stop.is_set():
                chunk = lines.readline()
                if not chunk:
                    self.stop.wait(0.05)
                    continue
                pending += chunk
                if not pending.endswith("\n"):
                    continue
                line, pending = pending, ""
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue  # Zenoh's own warnings, say
                if "weights" in record:
                    self.add_weights(*record["weights"])
                elif "event" in record:
                    self.add_event(*record["event"])
                elif "incarnation" in record:
                    self.add(Sample(**record))

    def close(self) -> None:
        super().close()
        self.thread.join(timeout=10)


def probe(endpoint: str, run: str) -> int:
    """The probe process: status samples and weights versions as JSON lines on stdout, until killed."""
    last: dict[str, int] = {}

    def weights(incarnation: str, version: int) -> None:
        if version > last.get(incarnation, -1):
            last[incarnation] = version
            print(json.dumps({"weights": [incarnation, version]}), flush=True)

    def event(t: float, actor: str, present: bool) -> None:
        print(json.dumps({"event": [t, actor, present]}), flush=True)

    sample_learner(endpoint, run, threading.Event(), lambda s: print(s.to_json(), flush=True), weights, event)
    return 0


# --- processes ------------------------------------------------------------------------------------------
def start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot: a PID and this name one process, even if the PID is
    used again later."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1].split()[19]
    except (FileNotFoundError, IndexError):
        return None


def described(pids: list[int]) -> str:
    """Each PID with its command line, as a failed check shows it."""
    lines = []
    for pid in pids:
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except FileNotFoundError:
            argv = [b"(gone)"]
        lines.append(f"{pid} ({b' '.join(argv).decode(errors='replace').strip()[:200]})")
    return ", ".join(lines)


def running(pid: int, started: str) -> bool:
    """The process (pid, start time) exists and is not a zombie."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1].split()
    except FileNotFoundError:
        return False
    return fields[19] == started and fields[0] != "Z"


def session_members(sessions: dict[int, str | None]) -> set[tuple[int, str]]:
    """Every live process whose session is one of `sessions` (each started process leads its own: its PID,
    with the leader's start time). Linux gives a session's number to no new process while the session has a
    member, so where that PID now names a newer process, the session is empty and its number is another's."""
    sessions = {sid: started for sid, started in sessions.items() if start_time(sid) in (None, started)}
    found = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(") ", 1)[1].split()
            except (FileNotFoundError, IndexError, ProcessLookupError):
                continue
            if int(fields[3]) in sessions and fields[0] != "Z":
                found.add((int(entry.name), fields[19]))
    return found


class Tracked(Processes):
    """tests.service.Processes, plus any command (the probe), and a record of every process started and every
    child seen of one, by (pid, start time), to look for in /proc at the end."""

    def __init__(self, folder: Path):
        super().__init__(folder)
        self.seen: set[tuple[int, str]] = set()
        self.sessions: dict[int, str | None] = {}  # leader PID: its start time
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._children, name="soak-children", daemon=True)
        self.thread.start()

    def _record(self, process) -> None:
        started = start_time(process.pid)
        if started is not None:
            self.seen.add((process.pid, started))
        self.sessions[process.pid] = started

    def start(self, name: str, *args: str, prefix: tuple[str, ...] = ()):
        process = super().start(name, *args, prefix=prefix)
        self._record(process)
        return process

    def command(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "a")
        process = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        process.log_path = self.folder / f"{name}.log"
        self.running.append(process)
        self._record(process)
        return process

    def _children(self) -> None:
        while not self.stop.wait(0.5):
            self.scan()

    def scan(self) -> None:
        frontier = [p.pid for p in list(self.running) if p.poll() is None]
        while frontier:
            pid = frontier.pop()
            try:
                children = child_pids(pid)
            except (FileNotFoundError, ProcessLookupError, OSError):
                continue
            for child in children:
                started = start_time(child)
                if started is not None and (child, started) not in self.seen:
                    self.seen.add((child, started))
                    frontier.append(child)

    def left_behind(self) -> list[int]:
        """PIDs of started processes, or of children seen of them, or of members of their sessions, still
        running."""
        self.scan()
        live = {p for p in self.seen if running(*p)} | session_members(self.sessions)
        return sorted(pid for pid, _ in live)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.scan()
        super().close()


def text(process) -> str:
    try:
        return Path(process.log_path).read_text(errors="replace")
    except FileNotFoundError:
        return ""


def tail(process, lines: int = 12) -> str:
    return "\n".join(text(process).splitlines()[-lines:])


# --- the report -----------------------------------------------------------------------------------------
@dataclasses.dataclass
class Check:
    name: str
    ok: bool
    detail: str = ""


@dataclasses.dataclass(repr=False)
class Report:
    checks: list[Check] = dataclasses.field(default_factory=list)
    figures: dict[str, str] = dataclasses.field(default_factory=dict)  # what the table prints, in order
    values: dict[str, object] = dataclasses.field(default_factory=dict)  # the same, as numbers, for tests
    say: Callable[[str], None] = print

    def __repr__(self) -> str:
        return f"Report({len(self.checks)} checks, {len(self.failed())} failed)"

    def check(self, name: str, ok: bool, detail: str = "") -> bool:
        self.checks.append(Check(name, bool(ok), detail))
        self.say(f"  {'ok  ' if ok else 'FAIL'} {name}" + (f": {detail}" if detail else ""))
        return bool(ok)

    def figure(self, name: str, shown: str, value: object = None) -> None:
        self.figures[name] = shown
        self.values[name] = value if value is not None else shown

    def failed(self, prefix: str = "") -> list[Check]:
        return [c for c in self.checks if not c.ok and c.name.startswith(prefix)]

    def find(self, name: str) -> Check | None:
        return next((c for c in self.checks if c.name == name), None)

    def passed(self, name: str) -> bool:
        """Whether the check of this name (or every check starting with it) ran and passed."""
        found = [c for c in self.checks if c.name == name or c.name.startswith(name)]
        return bool(found) and all(c.ok for c in found)

    def explain(self, prefix: str = "") -> str:
        return "\n".join(f"{c.name}: {c.detail}" for c in self.failed(prefix)) or "(no failed checks)"

    def table(self) -> str:
        width = max((len(k) for k in self.figures), default=10)
        rows = [f"| {'figure'.ljust(width)} | value |", f"|{'-' * (width + 2)}|-------|"]
        rows += [f"| {k.ljust(width)} | {v} |" for k, v in self.figures.items()]
        failed = self.failed()
        rows.append("")
        rows.append(
            f"checks: {len(self.checks) - len(failed)} of {len(self.checks)} passed"
            + "".join(f"\n  FAILED {c.name}: {c.detail}" for c in failed)
        )
        return "\n".join(rows)


def seconds(values: list[float]) -> str:
    if not values:
        return "none"
    return f"{min(values):.1f} / {statistics.median(values):.1f} / {max(values):.1f} s"


# --- one run: a learner, its actors and a watch on its status ---------------------------------------------
class Run:
    def __init__(
        self,
        soak: Soak,
        name: str,
        out: Path,
        listen: list[str],
        connect: str,
        learner_prefix: tuple[str, ...] = (),
        actor_prefix: tuple[str, ...] = (),
        zenoh_config: Path | None = None,
    ):
        self.soak, self.name, self.out = soak, name, out
        self.listen, self.connect = listen, connect
        self.learner_prefix, self.actor_prefix = learner_prefix, actor_prefix
        self.zenoh = ("--zenoh-config", str(zenoh_config)) if zenoh_config else ()
        self.learner: subprocess.Popen | None = None
        self.learners: list[subprocess.Popen] = []
        self.actors: dict[str, subprocess.Popen] = {}
        self.starts = 0
        self.watch: Watch | None = None

    @property
    def checkpoint(self) -> Path:
        return self.out / "checkpoint.pt"

    def start_learner(self, resume: bool = False) -> subprocess.Popen:
        listen = [a for endpoint in self.listen for a in ("--listen", endpoint)]
        minutes = f"{max(self.soak.remaining() / 60 + 2, 1):.1f}"  # it outlives the soak's own deadline
        args = ["learner", "--scenes", str(self.soak.scenes), "--out", str(self.out), "--run", RUN, *listen]
        every = f"checkpoint_seconds={self.soak.checkpoint_seconds:g}"
        args += [*self.zenoh, *FAST, "--set", every, "--minutes", minutes, *(["--resume"] if resume else [])]
        self.learner = self.soak.processes.start(
            f"{self.name}-learner-{len(self.learners)}", *args, prefix=self.learner_prefix
        )
        self.learners.append(self.learner)
        return self.learner

    def start_actor(self, name: str) -> subprocess.Popen:
        self.starts += 1
        args = ["actor", "--connect", self.connect, "--name", name, *self.zenoh]
        process = self.soak.processes.start(f"{self.name}-{name}-{self.starts}", *args, prefix=self.actor_prefix)
        self.actors[name] = process
        return process

    def wait_training(self, names: list[str], timeout: float = 120) -> Sample:
        return self.watch.wait(
            lambda s: all((s.actor_frames(n) or 0) > 0 and s.actor_alive(n) for n in names) and s.updates > 0,
            self.soak.timeout(timeout),
            f"actors {', '.join(names)} to train",
        )

    def learner_up(self) -> bool:
        return self.learner is not None and self.learner.poll() is None

    def finish(self, report: Report, label: str) -> None:
        """SIGTERM to the learner: it must exit 0 with a final checkpoint that loads, and its actors exit."""
        if not self.learner_up():
            report.check(f"{label}: learner ends cleanly", False, "the learner was not running at the end")
            return
        last = self.watch.latest() if self.watch else None
        self.learner.send_signal(signal.SIGTERM)
        try:
            code = self.learner.wait(timeout=self.soak.timeout(90))
        except subprocess.TimeoutExpired:
            code = None
        report.check(f"{label}: learner ends cleanly on SIGTERM", code == 0, f"exit status {code}")
        ok, detail = read_checkpoint(self.checkpoint)
        if ok and last is not None:
            ok = detail["updates"] >= last.updates
            detail = f"updates {detail['updates']} (last status {last.updates})"
        report.check(f"{label}: final checkpoint loads with weights_only=True", ok, str(detail))
        deadline = time.monotonic() + self.soak.timeout(60)
        for process in self.actors.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=max(deadline - time.monotonic(), 0.1))
        codes = {n: p.poll() for n, p in self.actors.items()}
        report.check(f"{label}: actors exit when the run ends", all(c == 0 for c in codes.values()), f"exit {codes}")


def read_checkpoint(path: Path) -> tuple[bool, dict | str]:
    """(True, its updates and mtime) when `torch.load(path, weights_only=True)` reads it, else (False, why)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        return True, {"updates": int(state["updates"]), "mtime": path.stat().st_mtime_ns}
    except Exception as exc:
        return False, f"{type(exc).__name__}: {exc}"


# --- the soak ---------------------------------------------------------------------------------------------
class Soak:
    def __init__(
        self,
        scenes: Path,
        folder: Path,
        minutes: float,
        seed: int = 0,
        actors: int = 2,
        checkpoint_seconds: float = 2.0,
        kill_gap: tuple[float, float] = (1.0, 4.0),
        say=print,
        patience: float = 1.0,
    ):
        self.scenes, self.folder = Path(scenes), Path(folder)
        self.patience = patience
        self.checkpoint_seconds, self.kill_gap = checkpoint_seconds, kill_gap
        self.folder.mkdir(parents=True, exist_ok=True)
        self.deadline = time.monotonic() + minutes * 60
        self.rng = random.Random(seed)
        self.actor_count = actors
        self.begun = time.monotonic()
        self.say = lambda line: say(f"[{time.monotonic() - self.begun:6.1f} s] {line}")
        self.report = Report(say=self.say)
        self.processes = Tracked(self.folder)
        self.stack = contextlib.ExitStack()
        self.stack.callback(self.processes.close)  # the last thing undone: nothing may outlive the soak

    def remaining(self) -> float:
        return self.deadline - time.monotonic()

    def timeout(self, seconds: float) -> float:
        """How long a wait for something that takes up to `seconds` here may last: `patience` times that (a
        slower machine's safety net), within the soak's deadline."""
        return max(min(seconds * self.patience, self.remaining()), 1.0)

    def close(self) -> None:
        self.stack.close()

    # --- runs --------------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def loopback_run(self, name: str, out: Path) -> Iterator[Run]:
        endpoint = free_endpoint()
        run = Run(self, name, out, [endpoint], endpoint)
        with self.run_processes(run):
            run.start_learner()
            run.watch = LocalWatch(endpoint, RUN, self.folder / f"{name}-status.jsonl")
            for i in range(self.actor_count):
                run.start_actor(f"a{i}")
            yield run

    @contextlib.contextmanager
    def run_processes(self, run: Run) -> Iterator[None]:
        """The run's watch closed, and every process it started killed, when the block ends."""
        before = len(self.processes.running)
        try:
            yield
        finally:
            if run.watch is not None:
                run.watch.close()
            for process in self.processes.running[before:]:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGKILL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    process.wait(timeout=30)

    def run_all(self, phases: set[str], kills: int, stop_seconds: float, cut_seconds: float, disk_mb: int) -> Report:
        report = self.report
        try:
            if phases & {"kills", "stop", "learner"}:
                self.guarded("loopback", lambda: self.loopback(phases, kills, stop_seconds))
            if "link" in phases:
                self.guarded("link", lambda: self.link(cut_seconds))
            if "disk" in phases:
                self.guarded("disk", lambda: self.disk(disk_mb))
        finally:
            self.close()
            left = self.processes.left_behind()
            report.check("no process left behind", not left, f"still running: {described(left)}" if left else "")
            report.figure("processes left behind", str(len(left)), len(left))
            report.figure("wall time", f"{time.monotonic() - self.begun:.0f} s")
        return report

    def guarded(self, label: str, phase: Callable[[], None]) -> None:
        """A phase whose harness fails (an exception that is not a failed check) is a failed check; the soak
        goes on with the next phase."""
        try:
            phase()
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:
            self.report.check(f"{label}: phase ran to its end", False, f"{type(exc).__name__}: {exc}")

    # --- kills, SIGSTOP and the learner's kill on one loopback run ----------------------------------------
    def loopback(self, phases: set[str], kills: int, stop_seconds: float) -> None:
        report = self.report
        self.say(f"loopback run: a learner and {self.actor_count} actors")
        with self.loopback_run("loop", self.folder / "loop" / "run") as run:
            names = list(run.actors)
            try:
                first = run.wait_training(names)
            except Timeout as exc:
                report.check("loopback: actors train", False, f"{exc}\n{tail(run.learner)}")
                return
            self.say(f"training: version {first.version}, {first.frames} frames")
            if "kills" in phases:
                self.actor_kills(run, kills)
            if "stop" in phases:
                self.actor_stop(run, stop_seconds)
            if "learner" in phases:
                self.learner_kill(run)
            run.finish(report, "loopback")
            early = self.processes.left_behind()
            detail = f"still running: {described(early)}" if early else ""
            report.check("loopback: no process outlives the run", not early, detail)

    def actor_kills(self, run: Run, kills: int) -> None:
        report, watch = self.report, run.watch
        rejoins, leaves, survived = [], [], 0
        for k in range(kills):
            if self.remaining() < 30:
                report.check("kills: all injected within --minutes", False, f"{k} of {kills} before the deadline")
                break
            time.sleep(self.rng.uniform(*self.kill_gap))
            name = self.rng.choice(sorted(run.actors))
            process = run.actors[name]
            at_kill = watch.latest()
            frames = at_kill.actor_frames(name) if at_kill else None
            killed = time.monotonic()
            os.kill(process.pid, signal.SIGKILL)
            process.wait(timeout=10)
            try:
                left = watch.wait(
                    lambda s, name=name: not s.actor_alive(name), self.timeout(20), f"{name} to leave", killed
                )
                leaves.append(left.t - killed)
            except Timeout as exc:
                report.check(f"kills: learner sees killed actor {name} leave (kill {k + 1})", False, str(exc))
            restarted = time.monotonic()
            run.start_actor(name)
            try:
                back = watch.wait(
                    lambda s, name=name, frames=frames: s.actor_alive(name) and s.actor_frames(name) != frames,
                    self.timeout(60),
                    f"{name} to rejoin",
                    restarted,
                )
            except Timeout as exc:
                report.check(f"kills: {name} rejoins (kill {k + 1})", False, f"{exc}\n{tail(run.actors[name])}")
                continue
            rejoins.append(back.t - restarted)
            survived += run.learner_up()
            self.say(f"kill {k + 1}/{kills}: {name} rejoined {rejoins[-1]:.1f} s after its restart")
        up = run.learner_up()
        report.check("kills: learner survives every actor kill", up, "" if up else tail(run.learner))
        report.check("kills: every killed actor rejoins", len(rejoins) == kills, f"{len(rejoins)} of {kills}")
        report.figure("kills survived", f"{survived}/{kills}", survived)
        report.figure("rejoin time min / median / max", seconds(rejoins), rejoins)
        report.figure(
            "kill -> learner sees the actor leave (median)",
            f"{statistics.median(leaves):.1f} s" if leaves else "never",
            leaves,
        )

    def actor_stop(self, run: Run, stop_seconds: float) -> None:
        report, watch = self.report, run.watch
        name = self.rng.choice(sorted(run.actors))
        process = run.actors[name]
        try:
            watch.wait(lambda s: s.actor_alive(name) and (s.actor_frames(name) or 0) > 0, self.timeout(60), name)
        except Timeout as exc:
            report.check("stop: actor trains before SIGSTOP", False, str(exc))
            return
        before = watch.latest()
        stopped = time.monotonic()
        os.kill(process.pid, signal.SIGSTOP)
        self.say(f"SIGSTOP {name} for {stop_seconds:g} s")
        try:
            time.sleep(stop_seconds)
        finally:
            at_cont = watch.latest()
            os.kill(process.pid, signal.SIGCONT)
        resumed = time.monotonic()
        during = watch.since(stopped)
        gone = next((s for s in during if not s.actor_alive(name)), None)
        others = [n for n in run.actors if n != name]
        if others:
            report.check(
                "stop: the other actors train while one is stopped",
                at_cont.updates > before.updates,
                f"updates {before.updates} -> {at_cont.updates}",
            )
        frames = at_cont.actor_frames(name)
        try:
            back = watch.wait(
                lambda s: (s.actor_frames(name) or 0) > (frames or 0), self.timeout(60), f"{name} trains", resumed
            )
            recovery = back.t - resumed
            report.check("stop: stopped actor trains again after SIGCONT", True, f"{recovery:.1f} s")
        except Timeout as exc:
            recovery = None
            report.check("stop: stopped actor trains again after SIGCONT", False, f"{exc}\n{tail(process)}")
        try:
            alive_again = watch.wait(lambda s: s.actor_alive(name), self.timeout(30), f"{name} alive", resumed)
            report.check("stop: the learner lists it alive again", True, f"{alive_again.t - resumed:.1f} s")
        except Timeout as exc:
            report.check("stop: the learner lists it alive again", False, str(exc))
        if recovery is not None:  # and it goes on training: its frames move on again after that first report
            try:
                watch.wait(
                    lambda s: (s.actor_frames(name) or 0) > (back.actor_frames(name) or 0),
                    self.timeout(30),
                    f"{name} to go on training",
                    back.t,
                )
                report.check("stop: it goes on training", True)
            except Timeout as exc:
                report.check("stop: it goes on training", False, str(exc))
        up = run.learner_up() and process.poll() is None
        report.check("stop: learner and actor still running", up, "" if up else tail(run.learner))
        report.figure(
            f"SIGSTOP {stop_seconds:g} s: learner drops the actor",
            (f"after {gone.t - stopped:.1f} s" if gone else "no (kept it)")
            + f" (liveliness from SIGSTOP: {timeline(watch.events_between(stopped, time.monotonic()), stopped)})",
            None if gone is None else gone.t - stopped,
        )
        report.figure(
            "SIGSTOP recovery (SIGCONT -> trains)", "never" if recovery is None else f"{recovery:.1f} s", recovery
        )

    def learner_kill(self, run: Run) -> None:
        report, watch = self.report, run.watch
        try:
            last_saved = wait_until(
                lambda: (ok := read_checkpoint(run.checkpoint))[0] and ok[1]["updates"] > 0 and ok[1],
                self.timeout(30),
                "a checkpoint with updates",
            )
        except Timeout as exc:
            report.check("learner: a checkpoint before the kill", False, str(exc))
            return
        time.sleep(self.rng.uniform(0.0, self.checkpoint_seconds))  # anywhere within a checkpoint interval
        before = watch.latest()
        old = before.incarnation
        killed = time.monotonic()
        run.learner.send_signal(signal.SIGKILL)
        run.learner.wait(timeout=10)
        seen = [s.version for s in watch.since(0.0) if s.incarnation == old and s.t <= killed]
        published = max([*seen, watch.published.get(old, -1)])
        ok, checkpoint = read_checkpoint(run.checkpoint)
        report.check(
            "learner: checkpoint valid after the kill", ok, f"updates {checkpoint['updates']}" if ok else checkpoint
        )
        if not ok:
            return
        report.check(
            "learner: the kill loses only the updates since the last checkpoint",
            checkpoint["updates"] >= last_saved["updates"],
            f"the checkpoint after the kill holds {checkpoint['updates']} updates, one before it "
            f"{last_saved['updates']}",
        )
        lost = before.updates - checkpoint["updates"]
        report.figure(
            "updates lost (learner kill)",
            f"{lost} (last status {before.updates}, checkpoint {checkpoint['updates']}, "
            f"every {self.checkpoint_seconds:g} s)",
            lost,
        )
        at_kill = {n: before.actor_frames(n) or 0 for n in run.actors}
        self.say(f"kill -9 learner at version {before.version}; restarting with --resume")
        restarted = time.monotonic()
        run.start_learner(resume=True)
        try:
            first = watch.wait(lambda s: s.incarnation != old, self.timeout(90), "the resumed learner", restarted)
        except Timeout as exc:
            report.check("learner: resumed learner answers", False, f"{exc}\n{tail(run.learner)}")
            return
        new = first.incarnation
        firsts: dict[str, int] = {}

        def training(s: Sample) -> bool:
            if s.incarnation != new:
                return False
            for n in run.actors:
                if s.actor_alive(n) and n not in firsts:
                    firsts[n] = s.actor_frames(n) or 0
            return s.updates > first.updates and all(
                n in firsts and (s.actor_frames(n) or 0) > max(firsts[n], at_kill[n]) for n in run.actors
            )

        try:
            back = watch.wait(training, self.timeout(90), "the actors to train the resumed learner", restarted)
            recovery = back.t - restarted
            report.check("learner: actors train the resumed learner", True, f"{recovery:.1f} s after the restart")
        except Timeout as exc:
            recovery = None
            report.check("learner: actors train the resumed learner", False, f"{exc}\n{tail(run.learner)}")
        report.check(
            "learner: actors were never restarted",
            all(p.poll() is None for p in run.actors.values()),
            str({n: p.poll() for n, p in run.actors.items()}),
        )
        later = [s.version for s in watch.since(restarted) if s.incarnation == new]
        monotonic = first.version > published and all(b >= a for a, b in zip(later, later[1:]))
        detail = (
            f"the killed learner published up to version {published}; the resumed one started at {first.version} "
            f"(checkpoint updates {checkpoint['updates']})"
        )
        report.check("learner: versions monotonic across the restart", monotonic, detail)
        registered = next(
            (s.t for s in watch.since(restarted) if s.incarnation == new and all(map(s.actor_alive, run.actors))), None
        )
        steps = f"its status answers after {first.t - restarted:.1f} s" + (
            f", every actor registered after {registered - restarted:.1f} s" if registered else ""
        )
        report.figure(
            "learner kill -> actors training again",
            ("never" if recovery is None else f"{recovery:.1f} s") + f" ({steps})",
            recovery,
        )
        report.figure("versions monotonic", ("yes" if monotonic else "no") + f" ({detail})", monotonic)

    # --- a link cut between two network namespaces ---------------------------------------------------------
    def link(self, cut_seconds: float) -> None:
        report = self.report
        with contextlib.ExitStack() as namespaces:  # removed when the phase ends, after its processes
            try:
                hosts = namespaces.enter_context(two_namespaces())
            except NamespacesUnavailable as exc:
                report.check("link: network namespaces", False, str(exc))
                report.figure(f"link cut {cut_seconds:g} s: recovery", f"not run ({exc})")
                return
            self.cut(hosts, cut_seconds)

    def cut(self, hosts, cut_seconds: float) -> None:
        report = self.report
        self.say(f"link run: learner in {hosts.learner_ns}, actors in {hosts.actor_ns}")
        port = free_endpoint().rsplit(":", 1)[1]
        across = f"tcp/{hosts.learner_address}:{port}"
        local = f"tcp/127.0.0.1:{port}"  # inside the learner's namespace: how the probe sees the learner
        in_learner_ns = ("ip", "netns", "exec", hosts.learner_ns)
        run = Run(
            self,
            "link",
            self.folder / "link" / "run",
            [across, local],
            across,
            learner_prefix=in_learner_ns,
            actor_prefix=("ip", "netns", "exec", hosts.actor_ns),
            zenoh_config=MULTI_HOST,
        )
        with self.run_processes(run):
            run.start_learner()
            prober = self.processes.command(
                "link-probe", [*in_learner_ns, sys.executable, str(Path(__file__).resolve()), "_probe", local, RUN]
            )
            run.watch = RemoteWatch(Path(prober.log_path))
            for i in range(self.actor_count):
                run.start_actor(f"r{i}")
            names = list(run.actors)
            try:
                ready = run.wait_training(names)
                run.watch.wait(lambda s: s.updates > ready.updates + 20, self.timeout(60), "some updates")
            except Timeout as exc:
                report.check("link: actors train across the link", False, f"{exc}\n{tail(run.learner)}")
                return
            down = time.monotonic()
            cut = ip("-n", hosts.learner_ns, "link", "set", hosts.learner_link, "down")
            if cut.returncode != 0:
                report.check("link: link set down", False, cut.stderr)
                return
            self.say(f"link {hosts.learner_link} down for {cut_seconds:g} s")
            try:
                time.sleep(cut_seconds)
            finally:
                at_up = run.watch.latest()
                ip("-n", hosts.learner_ns, "link", "set", hosts.learner_link, "up")
            up = time.monotonic()
            times = {}
            for n in names:
                frames = at_up.actor_frames(n) or 0
                try:
                    back = run.watch.wait(
                        lambda s, n=n, frames=frames: (s.actor_frames(n) or 0) > frames,
                        self.timeout(60),
                        f"{n}'s frames to rise after the cut",
                        up,
                    )
                    times[n] = back.t - up
                except Timeout:
                    times[n] = None
            try:
                applied = run.watch.wait(lambda s: s.updates > at_up.updates, self.timeout(60), "updates", up).t - up
            except Timeout:
                applied = None
            worst = None if None in times.values() else max(times.values())
            events = timeline(run.watch.events_between(down, time.monotonic()), down)
            report.check(
                "link: actors train again after the cut",
                worst is not None,
                ", ".join(f"{n} {'never' if t is None else f'{t:.1f} s'}" for n, t in times.items()),
            )
            report.check(
                "link: recovery within 5 s of link up",
                worst is not None and worst <= 5.0,
                "never" if worst is None else f"{worst:.1f} s",
            )
            report.check(
                "link: learner and actors survive the cut",
                run.learner_up() and all(p.poll() is None for p in run.actors.values()),
                tail(run.learner) if not run.learner_up() else "",
            )
            report.figure(
                f"link cut {cut_seconds:g} s: recovery (link up -> frames rise)",
                ("never" if worst is None else f"{worst:.1f} s")
                + f" (target 5 s; updates applied again after {'never' if applied is None else f'{applied:.1f} s'};"
                f" liveliness from link down: {events})",
                worst,
            )
            run.finish(report, "link")

    # --- the run folder's disk fills up -------------------------------------------------------------------
    def disk(self, size_mb: int) -> None:
        report = self.report
        mount = self.folder / "disk" / "tmpfs"
        mount.mkdir(parents=True, exist_ok=True)
        made = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size_mb}M", "tmpfs", str(mount)], capture_output=True, text=True
        )
        if made.returncode != 0:
            report.check("disk: tmpfs mount", False, made.stderr.strip())
            report.figure("disk full during a checkpoint", f"not run ({made.stderr.strip()})")
            return
        try:
            self.fill_disk(mount, size_mb)
        finally:
            unmount(mount)  # after the run's processes are gone

    def fill_disk(self, mount: Path, size_mb: int) -> None:
        report = self.report
        filler = mount / "filler"
        self.say(f"disk run: run folder on a {size_mb} MB tmpfs")
        with self.loopback_run("disk", mount / "run") as run:
            figures = []
            try:
                run.wait_training(list(run.actors))
                first = wait_until(
                    lambda: (ok := read_checkpoint(run.checkpoint))[0] and ok[1]["updates"] > 0 and ok[1],
                    self.timeout(30),
                    "a first checkpoint",
                )
            except Timeout as exc:
                report.check("disk: a first checkpoint", False, f"{exc}\n{tail(run.learner)}")
                return
            filled = fill(filler)
            full_at = time.monotonic()
            lines_before = len(text(run.learner).splitlines())
            self.say(f"filled the tmpfs ({filled / 2**20:.0f} MB); checkpoint at updates {first['updates']}")
            time.sleep(self.checkpoint_seconds + 1.0)  # a checkpoint being written while it filled is done by now
            ok, previous = read_checkpoint(run.checkpoint)
            if not ok:
                report.check("disk: the previous checkpoint stays valid", False, f"already unreadable: {previous}")
                return
            at_start = run.watch.latest()
            window = 3 * self.checkpoint_seconds + 1.0
            time.sleep(window)
            at_end = run.watch.latest()
            lines = text(run.learner).splitlines()[lines_before:]
            errors = [line for line in lines if is_checkpoint_error(line)]
            intervals = (time.monotonic() - full_at) / self.checkpoint_seconds
            still = run.learner_up()
            trained = still and at_end is not None and at_end.updates > at_start.updates
            report.check(
                "disk: training goes on while the disk is full",
                trained,
                f"updates {at_start.updates} -> {at_end.updates}"
                if still
                else f"the learner exited with status {run.learner.poll()}; it raised: "
                + " | ".join(raised(text(run.learner))),
            )
            ok_after, after = read_checkpoint(run.checkpoint)
            unchanged = ok_after and after == previous
            report.check(
                "disk: the previous checkpoint stays valid",
                unchanged,
                f"updates {previous['updates']} -> {after['updates'] if ok_after else after}",
            )
            reported = max(1, math.floor(intervals) - 1) <= len(errors) <= math.ceil(intervals) + 1
            report.check(
                "disk: the error is logged once per checkpoint interval",
                reported,
                f"{len(errors)} lines in {intervals:.1f} intervals" + "".join(f"\n    {e}" for e in errors[:3]),
            )
            figures.append(
                f"{'training went on' if trained else 'learner died' if not still else 'training stalled'}, "
                f"checkpoint {'kept' if unchanged else 'NOT kept'} (updates {previous['updates']}), "
                f"{len(errors)} error lines in {intervals:.1f} intervals"
            )
            filler.unlink()
            freed = time.monotonic()
            if still:
                try:
                    landed = wait_until(
                        lambda: (
                            (ok := read_checkpoint(run.checkpoint))[0]
                            and ok[1]["updates"] > previous["updates"]
                            and ok[1]
                        ),
                        self.timeout(3 * self.checkpoint_seconds + 10),
                        "a checkpoint once the space is free",
                    )
                    report.check(
                        "disk: the next checkpoint succeeds once space is free",
                        True,
                        f"updates {landed['updates']}, {time.monotonic() - freed:.1f} s after freeing",
                    )
                    figures.append(f"next checkpoint {time.monotonic() - freed:.1f} s after freeing")
                except Timeout as exc:
                    report.check("disk: the next checkpoint succeeds once space is free", False, str(exc))
                    figures.append("no checkpoint after freeing")
                run.finish(report, "disk")
            else:
                report.check("disk: the next checkpoint succeeds once space is free", False, "the learner is gone")
            report.figure("disk full during a checkpoint", "; ".join(figures), trained and unchanged and reported)


def timeline(events: list[tuple[float, str, bool]], origin: float) -> str:
    """Liveliness changes as the learner's side saw them, in seconds from `origin`."""
    shown = [f"{name} {'joined' if present else 'left'} {t - origin:+.1f} s" for t, name, present in events]
    return ", ".join(shown) or "no change"


def raised(log: str) -> list[str]:
    """The exception lines of a log's tracebacks ("OSError: [Errno 28] ..."), each once, in order."""
    found = re.findall(
        r"^(?:Exception in thread .*|usfnav: error: .*|[A-Za-z_.]*(?:Error|Exception)(?::.*)?)$", log, re.M
    )
    return list(dict.fromkeys(found))


def is_checkpoint_error(line: str) -> bool:
    stripped = line.strip()
    return (
        bool(CHECKPOINT_ERROR.search(line) and FAILURE.search(line))
        and not stripped.startswith("File ")
        and not stripped.startswith("^")
    )


def wait_until(condition: Callable[[], object], timeout: float, what: str, interval: float = 0.25):
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise Timeout(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


def fill(path: Path) -> int:
    """Write zeros to `path` until the file system is full; the bytes written."""
    written = 0
    with open(path, "wb", buffering=0) as f:
        for size in (1 << 20, 1 << 12, 1):
            block = b"\0" * size
            while True:
                try:
                    n = f.write(block)
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    break
                written += n or 0
                if not n:
                    break
    return written


def unmount(mount: Path) -> None:
    for attempt in (["umount", str(mount)], ["umount", "-l", str(mount)]):
        if subprocess.run(attempt, capture_output=True).returncode == 0:
            break
    with contextlib.suppress(OSError):
        mount.rmdir()


def tiny_scenes(folder: Path) -> Path:
    """The repository's scenes/tiny, else the preset generated into `folder` (as tests/conftest.py does)."""
    stored = REPO / "scenes" / "tiny"
    if any(stored.glob("*.h5")):
        return stored
    from common.scenes.build import build_preset

    build_preset("tiny", folder, seed=0, quiet=True)
    return folder


def soak(
    scenes: Path,
    folder: Path,
    phases: Iterable[str] = PHASES,
    minutes: float = 15,
    kills: int = 10,
    actors: int = 2,
    stop_seconds: float = 15,
    cut_seconds: float = 10,
    disk_mb: int = 96,
    seed: int = 0,
    checkpoint_seconds: float = 2.0,
    kill_gap: tuple[float, float] = (1.0, 4.0),
    say: Callable[[str], None] = print,
    patience: float = 1.0,
) -> Report:
    """Run the injections in `phases`; the report's checks and figures. Every process it started is gone
    when it returns (or raises), the namespaces and the tmpfs too. `patience`: each wait may take that many
    times its time on the development machine before it counts as a failure (the tests give a slow machine 5)."""
    runner = Soak(scenes, folder, minutes, seed, actors, checkpoint_seconds, kill_gap, say, patience)
    return runner.run_all(set(phases), kills, stop_seconds, cut_seconds, disk_mb)


def parse_phases(value: str) -> set[str]:
    phases = {p.strip() for p in value.split(",") if p.strip()}
    unknown = phases - set(PHASES)
    if unknown or not phases:
        raise argparse.ArgumentTypeError(f"expected some of {','.join(PHASES)}, got {value!r}")
    return phases


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_probe"]:  # the status probe inside a network namespace (RemoteWatch)
        return probe(argv[1], argv[2])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=15, help="upper bound on the whole soak's wall time")
    parser.add_argument(
        "--only", type=parse_phases, default=set(PHASES), help=f"injections to run, comma-separated: {','.join(PHASES)}"
    )
    parser.add_argument("--kills", type=int, default=10, help="kill -9 of random actors, each restarted")
    parser.add_argument("--actors", type=int, default=2, help="actor processes per run")
    parser.add_argument("--stop-seconds", type=float, default=15, help="SIGSTOP length (Zenoh's lease is 10 s)")
    parser.add_argument("--cut-seconds", type=float, default=10, help="how long the link between namespaces is down")
    parser.add_argument("--disk-mb", type=int, default=96, help="size of the tmpfs that holds the disk run's folder")
    parser.add_argument("--seed", type=int, default=0, help="which actor is killed, and when")
    parser.add_argument(
        "--checkpoint-seconds", type=float, default=2.0, help="the learners' checkpoint_seconds (the updates lost)"
    )
    parser.add_argument("--scenes", help="scene folder (default: scenes/tiny, else the tiny preset generated)")
    parser.add_argument("--out", help="folder for the runs and every process's log (default: a new temporary one)")
    args = parser.parse_args(argv)
    if args.actors < 1 or args.kills < 0:
        parser.error("--actors must be at least 1 and --kills at least 0")
    folder = Path(args.out or tempfile.mkdtemp(prefix="usfnav-soak-")).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    scenes = Path(args.scenes).resolve() if args.scenes else tiny_scenes(folder / "scenes")

    def interrupted(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupted)
    signal.signal(signal.SIGHUP, interrupted)
    print(f"soak: {', '.join(p for p in PHASES if p in args.only)} on {scenes}; logs in {folder}", flush=True)
    try:
        report = soak(
            scenes,
            folder,
            args.only,
            args.minutes,
            args.kills,
            args.actors,
            args.stop_seconds,
            args.cut_seconds,
            args.disk_mb,
            args.seed,
            args.checkpoint_seconds,
            say=lambda line: print(line, flush=True),
        )
    except KeyboardInterrupt:
        print("soak: interrupted; every process it started is killed, namespaces and mounts removed", flush=True)
        return 130
    print()
    print(report.table())
    print(f"\nlogs: {folder}")
    return 1 if report.failed() else 0


if __name__ == "__main__":
    sys.exit(main())
