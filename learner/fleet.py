"""The learner's view of its actors: who registered, which of their updates are admitted, the policy lag,
and what was dropped or rejected, and why.

Every method may be called from any of the learner's threads (Zenoh callbacks, appliers, the bookkeeper,
the main thread's status lines); one lock guards the records.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Iterable

import numpy as np

from common.wire.messages import Gradient, Hello, ProtocolError, RolloutMessage, Stats

LAG_WINDOW = 1000  # an actor's latest policy lags kept for min/mean/max
REJECTIONS_KEPT = 50
REJECTIONS_LOGGED_PER_SENDER = 5


def spread(values: Iterable[float]) -> dict[str, float | None]:
    values = list(values)
    if not values:
        return {"min": None, "mean": None, "max": None}
    return {"min": float(np.min(values)), "mean": float(np.mean(values)), "max": float(np.max(values))}


class ActorRecord:
    def __init__(self, index: int, hello: Hello):
        self.index, self.host, self.pid, self.mode, self.envs = index, hello.host, hello.pid, hello.mode, hello.envs
        self.joined = self.last_seen = time.time()
        self.alive = True
        self.frames = 0
        self.frames_per_second = 0.0
        self.lags: collections.deque[int] = collections.deque(maxlen=LAG_WINDOW)

    def describe(self) -> dict:
        return {
            "index": self.index,
            "host": self.host,
            "pid": self.pid,
            "mode": self.mode,
            "envs": self.envs,
            "alive": self.alive,
            "joined": self.joined,
            "last_seen": self.last_seen,
            "frames": self.frames,
            "frames_per_second": self.frames_per_second,
            "lag": spread(self.lags),
        }


class Fleet:
    def __init__(self, max_policy_lag: int):
        self.max_policy_lag = max_policy_lag
        self.lock = threading.Lock()
        self.actors: dict[str, ActorRecord] = {}
        self.rejected: collections.Counter = collections.Counter()  # by message kind
        self.rejections: collections.deque[dict] = collections.deque(maxlen=REJECTIONS_KEPT)
        self.dropped: collections.Counter = collections.Counter()  # by reason: stale, previous learner, queue full
        self.frames_dropped = 0
        self.consumed: collections.Counter = collections.Counter()  # per actor: updates taken off the queue

    # --- joining and leaving ---------------------------------------------------------------------
    def register(self, hello: Hello) -> int:
        """The actor's index (kept when it registers again, so it keeps its share of the tasks)."""
        with self.lock:
            record = self.actors.get(hello.actor)
            if record is None:
                record = self.actors[hello.actor] = ActorRecord(len(self.actors), hello)
            record.alive = True
            return record.index

    def seen(self, actor: str, alive: bool) -> None:
        """Its liveliness token came or went."""
        with self.lock:
            record = self.actors.get(actor)
            if record is not None:
                record.alive = alive
                record.last_seen = time.time()

    def record_stats(self, stats: Stats) -> None:
        with self.lock:
            record = self.actors.get(stats.actor)
            if record is None:
                raise ProtocolError(f"actor {stats.actor!r} never registered with this learner")
            record.frames, record.frames_per_second, record.last_seen = (
                stats.frames,
                stats.frames_per_second,
                time.time(),
            )

    # --- admission ------------------------------------------------------------------------------------
    def admit(self, update: Gradient | RolloutMessage, incarnation: str, learner_version: int) -> bool:
        """Whether an update's policy is recent enough to apply; records its lag. An update from another
        incarnation of the learner, or a stale one, is dropped and counted; one claiming a version the
        learner has not reached, or from an actor that never registered, is a ProtocolError."""
        if update.incarnation != incarnation:
            self.drop("previous learner")
            return False
        lag = learner_version - update.version
        if lag < 0:
            raise ProtocolError(f"version {update.version} is ahead of the learner's {learner_version}")
        with self.lock:
            record = self.actors.get(update.actor)
            if record is None:
                raise ProtocolError(f"actor {update.actor!r} never registered with this learner")
            record.lags.append(lag)
        if lag > self.max_policy_lag:
            self.drop("stale", update.frames)
            return False
        return True

    def drop(self, reason: str, frames: int = 0) -> None:
        self.dropped[reason] += 1
        self.frames_dropped += frames

    def reject(self, kind: str, sender: str, error: Exception) -> bool:
        """Count a message that failed its checks; True while its sender's rejections are few enough to log."""
        with self.lock:
            self.rejected[kind] += 1
            self.rejections.append({"sender": sender, "kind": kind, "reason": str(error), "time": time.time()})
            return sum(1 for r in self.rejections if r["sender"] == sender) <= REJECTIONS_LOGGED_PER_SENDER

    # --- reporting ---------------------------------------------------------------------------------
    def alive(self) -> int:
        with self.lock:
            return sum(r.alive for r in self.actors.values())

    def policy_lag(self) -> dict[str, float | None]:
        with self.lock:
            return spread(lag for r in self.actors.values() for lag in r.lags)

    def describe(self) -> dict[str, dict]:
        with self.lock:
            return {name: r.describe() for name, r in self.actors.items()}

    def liveness(self) -> dict[str, dict]:
        """Per actor, what the dashboard's fleet panel draws."""
        now = time.time()
        with self.lock:
            return {
                name: {
                    "frames_per_second": r.frames_per_second if r.alive else 0.0,
                    "last_seen_seconds": now - r.last_seen,
                    "alive": r.alive,
                    "frames": r.frames,
                }
                for name, r in self.actors.items()
            }
