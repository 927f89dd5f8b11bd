"""The learner's view of its actors: who registered, which of their updates are admitted, the policy lag,
and what was dropped or rejected, and why.

Nothing a client sends may grow these records without bound: actor names are checked at the hello, there
are at most MAX_ACTORS records (an actor that left is forgotten after RECORD_EXPIRY_SECONDS, or sooner
when the table is full), and counters exist only for registered actors. What an actor claims and the
learner cannot check (frames in a gradient, episodes in stats) is bounded by what that actor could have
done: its envs, t_max and the time since it last claimed anything.

Every method may be called from any of the learner's threads (Zenoh callbacks, appliers, the bookkeeper,
the main thread's status lines); one lock guards the records.
"""

from __future__ import annotations

import collections
import hmac
import math
import secrets
import threading
import time
from collections.abc import Iterable

import numpy as np

from common.logs import shown
from common.training.config import deal_tasks
from common.wire.keys import NAME
from common.wire.messages import Gradient, Hello, ProtocolError, RolloutMessage, Stats

LAG_WINDOW = 1000  # an actor's latest policy lags kept for min/mean/max
REJECTIONS_KEPT = 50
REJECTIONS_LOGGED_PER_SENDER = 5
MAX_ACTORS = 1024
RECORD_EXPIRY_SECONDS = 600.0  # an actor that comes back within this keeps its index, and so its tasks
MAX_LIVE_TOKENS = 4 * MAX_ACTORS
LIVENESS_SHOWN_SECONDS = 60.0
# Far above what an env steps with a network in the loop (the vector env alone: docs/benchmarks.md), so only
# a false claim reaches it.
MAX_ENV_STEPS_PER_SECOND = 10_000
UNREGISTERED = "(unregistered)"  # the one log budget that senders without a record share


def spread(values: Iterable[float]) -> dict[str, float | None]:
    values = list(values)
    if not values:
        return {"min": None, "mean": None, "max": None}
    return {"min": float(np.min(values)), "mean": float(np.mean(values)), "max": float(np.max(values))}


class ActorRecord:
    def __init__(self, index: int, hello: Hello, alive: bool):
        self.index, self.host, self.pid, self.mode, self.envs = index, hello.host, hello.pid, hello.mode, hello.envs
        self.joined = self.last_seen = time.time()
        self.alive = alive
        self.frames = 0
        self.frames_per_second = 0.0
        self.lags: collections.deque[int] = collections.deque(maxlen=LAG_WINDOW)
        self.token = ""  # the secret of its latest registration, which its updates and stats must carry
        self.serial: int | None = None  # the secure profile: the certificate its latest registration proved
        self.revoked = False  # that certificate was revoked since: its token no longer admits anything
        self.consumed = 0  # updates the learner took off its queue since this registration (credit)
        self.owed = 0  # updates dropped at a full queue, whose credit comes back when the queue has room
        self.logged = 0  # rejections logged
        # a token bucket of frames: it refills at the actor's greatest possible rate, up to burst_frames
        self.burst_frames = 0  # set at each registration, from its envs
        self.allowance, self.allowance_time = math.inf, time.monotonic()  # full: capped at the first claim
        self.stats_time = time.monotonic()
        self.stats_frames: int | None = None  # the frames its last stats reported; None until its first
        self.acted = 0  # frames its stats reported since it registered, summed over its processes
        self.episode_steps = 0  # steps of the episodes its stats reported

    def claim(self, frames: int) -> bool:
        now = time.monotonic()
        rate = self.envs * MAX_ENV_STEPS_PER_SECOND
        self.allowance = min(self.burst_frames, self.allowance + (now - self.allowance_time) * rate)
        self.allowance_time = now
        if frames > self.allowance:
            return False
        self.allowance -= frames
        return True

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
    def __init__(
        self, max_policy_lag: int, t_max: int, max_updates_in_flight: int, max_episode_steps: int, mode: str, envs: int
    ):
        self.max_policy_lag, self.t_max, self.in_flight = max_policy_lag, t_max, max_updates_in_flight
        self.max_episode_steps = max_episode_steps
        self.default_mode, self.default_envs = mode, envs  # for a hello that leaves them to the run
        self.lock = threading.Lock()
        self.actors: dict[str, ActorRecord] = {}
        self.live_tokens: set[str] = set()  # names whose liveliness token is up, registered or not yet
        self.next_index = 0
        self.rejected: collections.Counter = collections.Counter()  # by message kind
        self.rejections: collections.deque[dict] = collections.deque(maxlen=REJECTIONS_KEPT)
        self.unregistered_logged = 0
        self.dropped: collections.Counter = collections.Counter()  # by reason: stale, previous learner, queue full
        self.frames_dropped = 0
        # frames of applied updates: rollouts carry theirs (verified); a gradient only says how many it covers
        self.frames_verified = 0
        self.frames_claimed = 0

    # --- joining and leaving ---------------------------------------------------------------------
    def register(self, hello: Hello, serial: int | None = None) -> tuple[int, Hello, str]:
        """The actor's index (kept when it registers again within RECORD_EXPIRY_SECONDS, so it keeps its
        share of the tasks), its hello with the run's mode and envs filled in, and this registration's
        token: only the querier receives the welcome, so only it can send updates under the name from now
        on. Credit counts afresh from each registration. `serial`: the certificate the hello proved (the
        secure profile), for `revoke`. A ProtocolError when MAX_ACTORS actors are alive."""
        hello = Hello(
            hello.actor, hello.mode or self.default_mode, hello.envs or self.default_envs, hello.host, hello.pid
        )
        with self.lock:
            record = self.actors.get(hello.actor)
            if record is None:
                if len(self.actors) >= MAX_ACTORS and not self._evict_one():
                    raise ProtocolError(f"the learner already serves {MAX_ACTORS} live actors")
                record = self.actors[hello.actor] = ActorRecord(self.next_index, hello, hello.actor in self.live_tokens)
                self.next_index += 1
            record.host, record.pid, record.mode, record.envs = hello.host, hello.pid, hello.mode, hello.envs
            record.burst_frames = hello.envs * self.t_max * (self.in_flight + 1)  # a few updates' worth
            record.consumed, record.owed, record.last_seen, record.stats_frames = 0, 0, time.time(), None
            record.token = secrets.token_hex(16)
            record.serial, record.revoked = serial, False
            return record.index, hello, record.token

    def revoke(self, serials: frozenset[int]) -> list[str]:
        """The actors whose registration proved a certificate among `serials`, newly revoked: from now on
        their updates and stats are refused, whatever token they carry, until they register again (which a
        revoked certificate cannot)."""
        with self.lock:
            revoked = [name for name, r in self.actors.items() if not r.revoked and r.serial in serials]
            for name in revoked:
                self.actors[name].revoked = True
            return revoked

    def _evict_one(self) -> bool:
        """Forget the actor that left longest ago, if any has left."""
        gone = [(r.last_seen, name) for name, r in self.actors.items() if not r.alive]
        if not gone:
            return False
        del self.actors[min(gone)[1]]
        return True

    def expire(self) -> int:
        """Forget actors that left more than RECORD_EXPIRY_SECONDS ago; returns how many."""
        cutoff = time.time() - RECORD_EXPIRY_SECONDS
        with self.lock:
            expired = [name for name, r in self.actors.items() if not r.alive and r.last_seen < cutoff]
            for name in expired:
                del self.actors[name]
            return len(expired)

    def seen(self, actor: str, alive: bool) -> bool:
        """Its liveliness token came or went; False for a name that is not one the protocol allows."""
        if not NAME.match(actor):
            return False
        with self.lock:
            if alive and len(self.live_tokens) < MAX_LIVE_TOKENS:
                self.live_tokens.add(actor)
            elif not alive:
                self.live_tokens.discard(actor)
            record = self.actors.get(actor)
            if record is not None:
                record.alive = alive
                record.last_seen = time.time()
            return True

    def record_stats(self, stats: Stats, tasks: set[tuple[int, int]]) -> None:
        """Take an actor's stats, once its claims are plausible: frames at most its envs' greatest rate
        since its last stats, episodes only of the run's tasks, no shorter than their shortest path, and in
        all no more steps than it acted (plus the episodes it was in at its first stats)."""
        with self.lock:
            record = self._registered(stats.actor, stats.token)
            now = time.monotonic()
            if record.stats_frames is None:  # an actor may have acted long before it registered with this learner
                acted = 0
            elif stats.frames >= record.stats_frames:
                acted = stats.frames - record.stats_frames
            else:  # its process restarted under the same name
                acted = stats.frames
            possible = record.envs * MAX_ENV_STEPS_PER_SECOND * max(now - record.stats_time, 1.0)
            if acted > possible:
                raise ProtocolError(f"stats claim {acted:,} frames, more than {record.envs} envs can step since")
            for e in stats.episodes:
                if (e.scene, e.goal) not in tasks:
                    raise ProtocolError(f"stats: scene {e.scene} goal {e.goal} is not one of the run's tasks")
                if not 1 <= e.shortest <= e.length <= self.max_episode_steps:
                    raise ProtocolError(
                        f"stats: an episode of {e.length} steps with a shortest path of {e.shortest} "
                        f"(at most {self.max_episode_steps} steps, never shorter than the shortest path)"
                    )
            steps = sum(e.length for e in stats.episodes)
            if record.episode_steps + steps > record.acted + acted + record.envs * self.max_episode_steps:
                raise ProtocolError(f"stats: {len(stats.episodes)} episodes of more steps than the actor acted")
            record.acted += acted
            record.episode_steps += steps
            record.stats_time, record.stats_frames = now, stats.frames
            record.frames, record.frames_per_second, record.last_seen = (
                stats.frames,
                min(stats.frames_per_second, possible),
                time.time(),
            )

    def _registered(self, actor: str, token: str) -> ActorRecord:
        record = self.actors.get(actor)
        if record is None:
            raise ProtocolError(f"actor {shown(actor)} never registered with this learner")
        if record.revoked:
            raise ProtocolError(f"actor {actor}'s certificate is revoked (usfnav secure revoke)")
        if not hmac.compare_digest(token.encode(), record.token.encode()):
            raise ProtocolError(f"not the token of actor {actor}'s registration (another sender, or an older one)")
        return record

    # --- admission ------------------------------------------------------------------------------------
    def admit(self, update: Gradient | RolloutMessage, incarnation: str, learner_version: int) -> bool:
        """Whether an update's policy is recent enough to apply; records its lag. An update from another
        incarnation of the learner, or a stale one, is dropped and counted. A ProtocolError for one claiming
        a version the learner has not reached, from an actor that never registered, or covering more frames
        than that actor's envs could have stepped (t_max per env per update, at most its greatest rate)."""
        if update.incarnation != incarnation:
            self.drop("previous learner")
            return False
        lag = learner_version - update.version
        if lag < 0:
            raise ProtocolError(f"version {update.version} is ahead of the learner's {learner_version}")
        with self.lock:
            record = self._registered(update.actor, update.token)
            most = record.envs * self.t_max
            if update.frames > most:
                raise ProtocolError(
                    f"{update.frames:,} frames in one update from {record.envs} envs x t_max {self.t_max}"
                )
            if not record.claim(update.frames):
                raise ProtocolError(f"{update.frames:,} frames, more than {record.envs} envs can have stepped since")
            record.lags.append(lag)
        if lag > self.max_policy_lag:
            self.drop("stale", update.frames)
            return False
        return True

    def count_applied(self, frames: int, verified: bool) -> None:
        with self.lock:
            if verified:
                self.frames_verified += frames
            else:
                self.frames_claimed += frames

    def take(self, actor: str) -> None:
        """One of the actor's updates left the queue: credit to return in the next weights."""
        with self.lock:
            record = self.actors.get(actor)
            if record is not None:
                record.consumed += 1

    def owe(self, actor: str) -> None:
        """One of the actor's updates was dropped at a full queue: its credit is owed until `repay`."""
        with self.lock:
            record = self.actors.get(actor)
            if record is not None:
                record.owed += 1

    def repay(self) -> None:
        with self.lock:
            for record in self.actors.values():
                record.consumed, record.owed = record.consumed + record.owed, 0

    def consumed(self) -> dict[str, int]:
        """The credit to return, by actor; an actor left out has none (a hello or an eviction of an actor without
        credit changes nothing here, so a flood of hellos never makes the learner re-send its weights)."""
        with self.lock:
            return {name: r.consumed for name, r in self.actors.items() if r.consumed}

    def drop(self, reason: str, frames: int = 0) -> None:
        with self.lock:
            self.dropped[reason] += 1
            self.frames_dropped += frames

    def reject(self, kind: str, sender: str, why: str) -> str | None:
        """Count a message that failed its checks (`why`, one bounded line). Returns the sender to log it
        under while its rejections are few enough to log, else None. A sender is a registered actor's name,
        or UNREGISTERED: every unregistered sender shares one log budget, so made-up names cannot flood the log."""
        with self.lock:
            record = self.actors.get(sender) if NAME.match(sender) else None
            if record is None:
                sender = UNREGISTERED
            self.rejected[kind] += 1
            self.rejections.append({"sender": sender, "kind": kind, "reason": why, "time": time.time()})
            if record is not None:
                if record.revoked and kind != "hello":
                    return None  # its revocation was logged once: what it sends after is counted only
                record.logged += 1
                return sender if record.logged <= REJECTIONS_LOGGED_PER_SENDER else None
            self.unregistered_logged += 1
            return sender if self.unregistered_logged <= REJECTIONS_LOGGED_PER_SENDER else None

    # --- reporting ---------------------------------------------------------------------------------
    def alive(self, mode: str | None = None) -> int:
        """The live actors (pushing `mode`, if given)."""
        with self.lock:
            return sum(r.alive and mode in (None, r.mode) for r in self.actors.values())

    def goals_without_envs(self, tasks: list[tuple[int, int]]) -> tuple[int, int, int]:
        """How many of the run's goals (`tasks`, as the welcome lists them) no live actor's env steps, as
        actors deal them (`deal_tasks`); with the live actors and their envs in all."""
        with self.lock:
            live = [(r.index, r.envs) for r in self.actors.values() if r.alive]
        dealt = {task for index, envs in live for task in deal_tasks(tasks, index, envs)}
        return len(set(tasks)) - len(dealt), len(live), sum(envs for _, envs in live)

    def policy_lag(self) -> dict[str, float | None]:
        with self.lock:
            return spread(lag for r in self.actors.values() for lag in r.lags)

    def describe(self) -> dict[str, dict]:
        with self.lock:
            return {name: r.describe() for name, r in self.actors.items()}

    def liveness(self) -> dict[str, dict]:
        """Per actor that is alive or left in the last LIVENESS_SHOWN_SECONDS, what the dashboard's fleet panel
        draws (and metrics.jsonl keeps once a second): long-gone records would only grow every row."""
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
                if r.alive or now - r.last_seen < LIVENESS_SHOWN_SECONDS
            }
