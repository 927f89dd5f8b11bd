"""The parameter-server learner: a Zenoh router that applies actors' updates Hogwild-style.

Threads, and what each may do:
- Zenoh callbacks only hand payloads to queues bounded in messages and in bytes (a full queue drops and
  counts; the size is checked before the payload is copied). A slow callback would stall every subscriber
  on the connection and, past the lease, drop the link.
- `appliers` threads decode and check each update, drop it when its policy is too old, and apply it with
  the shared RMSProp without a lock. Gradients of up to `learner_batch` actors are summed into one step,
  the first waiting briefly for the others (`_gather`): each actor waits for the weights holding its last
  gradient, so the actors compute on the same weights and no gradient is stale. Rollouts are turned into
  gradients here, batched, by the same learning step the in-process trainer takes (`TrainingState.learn`),
  every applier on the shared weights themselves: no thread copies the parameters.
- One publisher thread encodes the weights when the version moved on: at once after a step on gradients
  (their actors wait for it), else every `weights_seconds`; it keeps the encoded blob for weight queries.
- One bookkeeper thread applies stats (finished episodes, frames/s) and actor joins and leaves.
- The main thread prints status lines, writes checkpoints and applies the stopping rules.

The fleet's records, admission and lag are in `learner/fleet.py`.

No message can end the learner or move the model by more than one bounded, finite step: everything done
with a message runs under `guarded`, which turns any error into a counted rejection with a bounded reason,
and every update is checked before it is applied (`checked_update`). docs/reliability.md has the faults
and hostile inputs this was tried against.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import os
import queue
import secrets
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import zenoh

from common.addresses import encrypted, endpoint_interface, plaintext_beyond_loopback
from common.dashboard.trace import view_entity
from common.env.rules import REWARD_SCHEMES
from common.env.vector import VectorNavigationEnv
from common.logs import configure_logging, console_log, reason, shown
from common.run_folder import RunFolder, write_json_atomically
from common.scenes.format import load_scene, scene_paths
from common.signals import print_stacks_on_signal, stop_on_sigterm_and_sigint
from common.training.config import GRADIENTS, ROLLOUTS, LearnerSpec, training_tasks
from common.training.precision import WIRE_DTYPES
from common.training.rollout import Rollout, Update, input_table
from common.training.state import TrainingState
from common.wire.identity import IdentityError, Nonces, RevocationList, is_nonce_request, load_ca, verify
from common.wire.keys import Keys
from common.wire.messages import (
    MAX_HELLO_BYTES,
    MAX_ROLLOUT_BYTES,
    MAX_STATS_BYTES,
    DashboardRef,
    Finished,
    Hello,
    ModelSpec,
    ProtocolError,
    SceneRef,
    Status,
    Weights,
    Welcome,
    decode_gradient,
    decode_hello,
    decode_rollout,
    decode_stats,
    encode_challenge,
    encode_finished,
    encode_status,
    encode_weights,
    encode_welcome,
)
from common.wire.session import zenoh_config
from learner.fleet import UNREGISTERED, Fleet
from learner.gradient_sum import GradientSum

STATS_QUEUE_BYTES = 64 * 1024 * 1024
EXPIRY_CHECK_SECONDS = 10.0
REVOCATION_CHECK_SECONDS = 2.0  # how soon a certificate revoked while the learner runs stops its actor's updates
# Versions are reserved in blocks, persisted before they are used: a learner resumed after a kill -9 starts
# above every version the killed one can have published, so no version ever names two different weights.
VERSION_BLOCK = 10_000
# How long the first gradient of a step waits for the other actors' (`_gather`): about one actor's rollout
# and gradient; a dead or slow actor delays the others' steps by at most this
GATHER_SECONDS = 0.5
TRAINING_REWARD_BOUND = max(abs(v) for v in dataclasses.astuple(REWARD_SCHEMES["training"]))


class HandOff:
    """A queue bounded in messages and in bytes, between the Zenoh callbacks and the threads that decode.
    `reserve` comes before the payload is copied, so an oversized burst is refused without a copy."""

    def __init__(self, max_items: int, max_bytes: int):
        self.queue: queue.Queue = queue.Queue(max_items)
        self.max_bytes = max_bytes
        self.bytes = 0
        self.lock = threading.Lock()

    def reserve(self, size: int) -> bool:
        with self.lock:
            if self.bytes + size > self.max_bytes or self.queue.full():
                return False
            self.bytes += size
            return True

    def put(self, item: tuple, size: int) -> bool:
        """After a `reserve(size)` that returned True (a zero-size item needs none)."""
        try:
            self.queue.put_nowait((item, size))
            return True
        except queue.Full:
            self.release(size)
            return False

    def release(self, size: int) -> None:
        with self.lock:
            self.bytes -= size

    def get(self, timeout: float | None = None) -> tuple:
        """The next item; queue.Empty when none comes within `timeout` (0: none waiting now)."""
        item, size = self.queue.get(timeout=timeout) if timeout else self.queue.get_nowait()
        self.release(size)
        return item

    def qsize(self) -> int:
        return self.queue.qsize()

    def half_empty(self) -> bool:
        with self.lock:
            return self.bytes <= self.max_bytes // 2 and self.queue.qsize() <= self.queue.maxsize // 2

    def empty(self) -> bool:
        return self.queue.empty()


def checked_update(update: Update, max_norm: float) -> Update:
    """The update as the learner applies it: finite loss and gradients, each tensor clipped to `max_norm`
    here too, whatever the actor says it clipped. Then every gradient value is at most `max_norm`, so
    RMSProp's statistics stay finite and no step moves a weight by more than lr * max_norm / sqrt(eps)."""
    loss = update.losses.get("loss") if update.losses else None
    if loss is not None and not math.isfinite(loss):
        raise ProtocolError(f"the update's loss is {loss}")
    grads = [g for g in update.grads if g is not None]
    norms = torch.stack([torch.linalg.vector_norm(g) for g in grads]) if grads else torch.zeros(0)
    if not torch.isfinite(norms).all():  # NaN, infinity, or values whose norm overflows
        raise ProtocolError("a gradient holds NaN or infinity, or values whose norm overflows float32")
    scales = iter((max_norm / norms).clamp(max=1.0).tolist())  # one norm per tensor serves both checks
    clipped = [None if g is None else (g if (scale := next(scales)) >= 1.0 else g * scale) for g in update.grads]
    return dataclasses.replace(update, grads=clipped)


class ParameterServer(TrainingState):
    log = logging.getLogger("usfnav.learner")

    def __init__(self, spec: LearnerSpec, scenes: list, tasks: list[tuple[int, int]], scene_files: list[str]):
        super().__init__(spec.config, scenes, tasks, spec.out, resume=spec.resume)
        self.keys = Keys(spec.run_name)
        self.listen = list(spec.listen)
        self.zenoh_base = spec.zenoh_config
        self.scene_files = scene_files
        # the secure profile: a hello must prove its name with a certificate this CA signed and did not revoke,
        # signing a nonce from this learner
        self.identity_ca = load_ca(spec.identity_ca) if spec.identity_ca else None
        self.revocations = RevocationList(self.identity_ca, spec.identity_ca) if self.identity_ca else None
        self.nonces = Nonces()
        self.incarnation = secrets.token_hex(6)  # a restarted learner is a new incarnation: older updates are stale
        self.model = ModelSpec(self.net)
        table_env = VectorNavigationEnv(
            self.scenes, self.tasks[:1], history=self.config.history, input_tables=self.input_tables
        )
        self.num_states = int(table_env.offsets[-1])
        self.input_table = input_table(table_env.feature_table, self.config.precision, self.device)
        cfg = self.config
        self.fleet = Fleet(
            cfg.max_policy_lag,
            cfg.t_max,
            cfg.updates_in_flight(cfg.mode),
            cfg.max_episode_steps,
            cfg.mode,
            cfg.actor_envs,
        )
        self.task_set = set(self.tasks)
        self.size_limits = {
            GRADIENTS: self.model.max_gradient_bytes,
            ROLLOUTS: MAX_ROLLOUT_BYTES,
            "stats": MAX_STATS_BYTES,
            "hello": MAX_HELLO_BYTES,
        }
        self.gathering = threading.Lock()
        self.stepped = threading.Event()  # a step on gradients was taken: their actors wait for its weights
        self.update_queue = HandOff(cfg.queue_size, cfg.queue_megabytes * 1024 * 1024)
        # a gradient on the wire, the largest update: the queue must hold one, and should hold all that the
        # live gradient actors may have in flight
        self.gradient_bytes = self.model.parameter_bytes * WIRE_DTYPES[cfg.wire_precision].itemsize // 4
        if cfg.mode == GRADIENTS and self.gradient_bytes > self.update_queue.max_bytes:
            raise ValueError(
                f"queue_megabytes = {cfg.queue_megabytes} cannot hold one of this model's gradients "
                f"({self.gradient_bytes / 2**20:,.1f} MB), so every gradient would be dropped: set it to at least "
                f"{math.ceil(self.gradient_bytes / 2**20)}"
            )
        self.queue_short_for = 0  # the live gradient actors when the queue was last said to be too small for them
        self.book_queue = HandOff(4096, STATS_QUEUE_BYTES)
        self.bytes_received = collections.Counter()
        self.weight_latencies: collections.deque[float] = collections.deque(maxlen=10_000)
        self.bytes_at_last_metrics = 0
        self.weights_blob = b""
        self.weights_version = -1
        self.versions_reserved = 0
        if spec.resume:
            self.version_base = max(self.version_base, self.folder_reserved_versions() - self.updates)
        self.errors: list[BaseException] = []
        self.closing = False
        self.goals_without_envs_said = 0

    # --- Zenoh callbacks: hand off, never block ------------------------------------------------
    def _hand_off(self, handoff: HandOff, kind: str, sample: zenoh.Sample, full: str) -> None:
        size, key = len(sample.payload), str(sample.key_expr)
        self.bytes_received[kind] += size
        if size > self.size_limits[kind]:  # refused before the copy
            self.reject(kind, key, ProtocolError(f"oversized: {size:,} bytes"))
        elif handoff.reserve(size):
            if handoff.put((kind, key, sample.payload.to_bytes()), size):
                return
            self.fleet.drop(full)
        else:
            self.fleet.drop(full)
        if handoff is self.update_queue:
            # its credit comes back once the queue has room again (`_publisher`): returned at once, the actor
            # would resend into a full queue; never returned, two drops would hold it to one update per 2 s
            self.fleet.owe(Keys.last_chunk(key))

    def _on_update(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def handler(sample: zenoh.Sample) -> None:
            if not self.closing:
                self._hand_off(self.update_queue, kind, sample, "queue full")

        return handler

    def _on_stats(self, sample: zenoh.Sample) -> None:
        if not self.closing:
            self._hand_off(self.book_queue, "stats", sample, "stats queue full")

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        if not self.closing:
            joined = sample.kind == zenoh.SampleKind.PUT
            self.book_queue.put(("join" if joined else "leave", str(sample.key_expr), b""), 0)  # no bytes to reserve

    def _on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            if key == self.keys.weights_query:
                query.reply(key, self.weights_blob)
            elif key == self.keys.status:
                query.reply(key, encode_status(self.keys.run, self.status()))
            elif key == self.keys.hello:
                self._on_hello(query, key)
        except Exception as exc:  # a query must never take a Zenoh thread down, nor go unanswered
            self.reject("hello" if key == self.keys.hello else "query", key, exc)
            query.reply_err(reason(exc).encode())

    def _on_hello(self, query: zenoh.Query, key: str) -> None:
        size = len(query.payload) if query.payload is not None else 0
        if size > self.size_limits["hello"]:
            raise ProtocolError(f"oversized: {size:,} bytes, the limit for hello is {self.size_limits['hello']:,}")
        hello = decode_hello(query.payload.to_bytes() if query.payload is not None else b"", self.keys.run)
        if is_nonce_request(hello.proof):  # the first of a secure actor's two hellos
            query.reply(key, encode_challenge(self.keys.run, self.nonces.issue()))
            return
        try:
            welcome = self.welcome(hello)
        except IdentityError as exc:  # logged under the name it claims: a revoked actor's refusal shows as its own
            self.reject("hello", key, exc, sender=hello.actor)
            query.reply_err(reason(exc).encode())
            return
        query.reply(key, encode_welcome(self.keys.run, welcome))

    # --- registration ----------------------------------------------------------------------------
    def welcome(self, hello: Hello) -> Welcome:
        serial = None
        if self.identity_ca is not None:
            self.check_revocations()  # at each hello too: a certificate revoked a moment ago is refused at once
            serial = verify(
                hello.proof, self.identity_ca, self.keys.run, hello.actor, self.nonces, self.revocations.serials
            )
        index, hello, token = self.fleet.register(hello, serial)
        telemetry = self.telemetry
        dashboard = None
        if telemetry is not None and telemetry.url:
            dashboard = DashboardRef(telemetry.url, telemetry.recording_id)
            telemetry.add_views([view_entity(hello.actor, i) for i in range(min(self.config.trace_envs, hello.envs))])
        return Welcome(
            incarnation=self.incarnation,
            actor_index=index,
            config=self.config,
            scenes=tuple(
                SceneRef(s.name, s.content_hash, s.num_states, path) for s, path in zip(self.scenes, self.scene_files)
            ),
            tasks=tuple(self.tasks),
            version=self.version,
            dashboard=dashboard,
            token=token,
        )

    def check_revocations(self) -> None:
        """Read the CA's revocation list again if it changed; the actors registered with a certificate it now
        revokes are logged once, and refused from then on."""
        try:
            if not self.revocations.refresh():
                return
        except ValueError as exc:
            self.log.warning(f"learner: {exc}")
            return
        for name in self.fleet.revoke(self.revocations.serials):
            line = f"actor {name}'s certificate is revoked: its updates and stats are refused from now on"
            self.log.warning(f"learner: {line}")
            if self.telemetry is not None:
                self.telemetry.event(line, self.times(), level="WARN")

    def reject(self, kind: str, key: str, error: BaseException, sender: str | None = None) -> None:
        sender = sender or Keys.last_chunk(key)
        why = reason(error)
        logged_as = self.fleet.reject(kind, sender, why)
        if logged_as is not None:
            shown_sender = "an unregistered sender" if logged_as == UNREGISTERED else logged_as
            self.log.warning(f"learner: rejected a {kind} message from {shown_sender}: {why}")
            if self.telemetry is not None:
                self.telemetry.event(
                    f"rejected a {kind} message from {shown_sender}: {why}", self.times(), level="WARN"
                )

    def guarded(self, kind: str, key: str, work: Callable, *args):
        """`work(*args)`, or None with the message counted as rejected, whatever goes wrong: no message can
        end a thread of the learner (a list nested a thousand deep once did, through repr())."""
        try:
            return work(*args)
        except Exception as exc:
            self.reject(kind, key, exc)
            return None

    # --- appliers ----------------------------------------------------------------------------------
    def _applier(self, index: int) -> None:
        gradient_sum = GradientSum(dict(self.net.named_parameters()), self.config.grad_clip)
        while not self.stop.is_set():
            with self.gathering:  # one applier gathers at a time, so two never split one step's gradients
                batch = self._gather()
            gradient_keys, rollouts = [], []
            for kind, key, payload in batch:
                if kind == GRADIENTS:
                    gradient_keys.append(key)
                    self.guarded(kind, key, self._admit_gradient, key, payload, gradient_sum)
                else:
                    self.fleet.take(Keys.last_chunk(key))
                    admitted = self.guarded(kind, key, self._admit_rollout, key, payload)
                    if admitted is not None:
                        rollouts.append((key, admitted))
            if gradient_keys:
                if gradient_sum.count:
                    self.guarded(GRADIENTS, gradient_keys[0], self._apply_gradients, gradient_sum.update())
                    gradient_sum.clear()
                for key in gradient_keys:
                    # credit only once the step is taken: the weights that return it hold this gradient, so
                    # an actor with one update in flight never computes a gradient that misses its last one
                    self.fleet.take(Keys.last_chunk(key))
                self.stepped.set()  # those actors wait for the new weights: publish them now
            if rollouts:
                self.guarded(ROLLOUTS, rollouts[0][0], self._learn, [r for _, r in rollouts])

    def _gather(self) -> list[tuple[str, str, bytes]]:
        """The updates of the next step: the rollouts queued now (up to `learner_batch`), or gradients from
        up to `learner_batch` actors, waiting up to GATHER_SECONDS for one from each actor alive."""
        try:
            batch = [self.update_queue.get(timeout=0.2)]
        except queue.Empty:
            return []
        wanted, deadline = self.config.learner_batch, time.monotonic()
        if batch[0][0] == GRADIENTS:
            wanted, deadline = min(wanted, self.fleet.alive()), deadline + GATHER_SECONDS
        while len(batch) < wanted and not self.stop.is_set():
            try:
                batch.append(self.update_queue.get(timeout=max(deadline - time.monotonic(), 0)))
            except queue.Empty:
                break
        return batch

    def _admit_gradient(self, key: str, payload: bytes, gradient_sum: GradientSum) -> None:
        """Into this step's sum, if it is well formed, from its registered sender, fresh enough and finite."""
        gradient = decode_gradient(payload, self.keys.run, self.model)
        self._check_sender(gradient.actor, key)
        if self.fleet.admit(gradient, self.incarnation, self.version):
            gradient_sum.add(gradient.grads, gradient.frames, gradient.kl, gradient.losses)

    def _apply_gradients(self, update: Update) -> None:
        """One step on the sum of gradients computed on the same weights: a gradient of all their frames,
        as one worker stepping all their envs would take it, and none of them stale to the others."""
        self.apply_update(update)
        self.fleet.count_applied(update.frames, verified=False)

    def _admit_rollout(self, key: str, payload: bytes) -> Rollout | None:
        message = decode_rollout(
            payload, self.keys.run, self.num_states, len(self.scenes), self.config.history, self.input_table.shape[1]
        )
        self._check_sender(message.actor, key)
        if message.rollout.rewards.size and np.abs(message.rollout.rewards).max() > TRAINING_REWARD_BOUND:
            raise ProtocolError(f"rewards outside [-{TRAINING_REWARD_BOUND:g}, {TRAINING_REWARD_BOUND:g}]")
        return message.rollout if self.fleet.admit(message, self.incarnation, self.version) else None

    @staticmethod
    def _check_sender(actor: str, key: str) -> None:
        if actor != Keys.last_chunk(key):
            raise ProtocolError(f"an update of actor {shown(actor)} on another actor's key")

    def apply_update(self, update: Update) -> int:
        return super().apply_update(checked_update(update, self.config.grad_clip))

    def _learn(self, rollouts: list[Rollout]) -> None:
        """Rollouts of equal length (and kind) are joined into one wider batch: one learning step each, on the
        shared weights themselves while the other appliers take theirs (Hogwild: no copy of the parameters)."""
        by_length = collections.defaultdict(list)
        for r in rollouts:
            by_length[(r.actions.shape[0], r.by_reference)].append(r)
        for group in by_length.values():
            joined = Rollout.concatenate(group)
            self.learn(self.net, joined, self.input_table, self.config.vtrace)
            self.fleet.count_applied(joined.frames, verified=True)

    # --- weights -------------------------------------------------------------------------------------
    def encode_weights(self) -> bytes:
        consumed = self.fleet.consumed()  # before the state is read: the state holds every update it credits
        version = self.version
        self.weights_version = version
        weights = Weights(self.incarnation, version, float(self.beta), time.time(), consumed, self.net.state_dict())
        return encode_weights(self.keys.run, weights, self.config.wire_precision)

    def _publisher(self, publisher: zenoh.Publisher) -> None:
        consumed: dict[str, int] = {}
        while not self.stop.is_set():
            self.stepped.wait(self.config.weights_seconds)
            self.stepped.clear()
            if self.update_queue.half_empty():
                self.fleet.repay()
            # by actor, not the total: a registration resets one actor's credit and an eviction forgets it, and
            # neither may leave a blob that tells the actor (or a newcomer of the same name) an old count
            credit = self.fleet.consumed()
            if self.version != self.weights_version or credit != consumed:  # new weights, or credit to return
                consumed = credit
                self.weights_blob = self.encode_weights()
                publisher.put(self.weights_blob)

    # --- bookkeeping --------------------------------------------------------------------------------
    def _bookkeeper(self) -> None:
        next_expiry = time.monotonic() + EXPIRY_CHECK_SECONDS
        next_revocation_check = time.monotonic() + REVOCATION_CHECK_SECONDS
        while not self.stop.is_set() or not self.book_queue.empty():
            if time.monotonic() > next_expiry:
                self.fleet.expire()
                self.warn_of_goals_without_envs()
                self.warn_of_a_queue_short_of_the_credit()
                next_expiry = time.monotonic() + EXPIRY_CHECK_SECONDS
            if self.revocations is not None and time.monotonic() > next_revocation_check:
                self.check_revocations()
                next_revocation_check = time.monotonic() + REVOCATION_CHECK_SECONDS
            try:
                kind, key, payload = self.book_queue.get(timeout=0.2)
            except queue.Empty:
                continue
            if kind == "stats":
                self.guarded("stats", key, self._take_stats, key, payload)
            else:
                self.guarded("liveliness", key, self._actor_came_or_went, Keys.last_chunk(key), kind == "join")

    def warn_of_goals_without_envs(self) -> None:
        """One warning line when the live actors' envs leave some of the run's goals untrained, and again each
        time that number changes (a line when every goal has an env again)."""
        untrained, actors, envs = self.fleet.goals_without_envs(self.tasks)
        if actors == 0 or untrained == self.goals_without_envs_said:
            return
        if untrained:
            self.log.warning(
                f"warning: {untrained} of the run's {len(self.task_set)} goals get no env of the {actors} live actors "
                f"({envs} envs in all), so they are never trained on; add actors or raise actor_envs"
            )
        else:
            self.log.info(f"learner: every one of the run's {len(self.task_set)} goals has an env again")
        self.goals_without_envs_said = untrained

    def warn_of_a_queue_short_of_the_credit(self) -> None:
        """One warning line when the live gradient actors may together have more gradients in flight than the
        update queue holds, and again each time their number doubles: credit then no longer keeps the queue
        from filling, and a learner that falls behind drops gradients ("queue full")."""
        actors = self.fleet.alive(GRADIENTS)
        in_flight = actors * self.config.updates_in_flight(GRADIENTS)
        needed = in_flight * self.gradient_bytes
        raise_to = []
        if needed > self.update_queue.max_bytes:
            raise_to.append(f"queue_megabytes to at least {math.ceil(needed / 2**20):,}")
        if in_flight > self.config.queue_size:
            raise_to.append(f"queue_size to at least {in_flight:,}")
        if not raise_to or actors < 2 * self.queue_short_for:
            return
        self.log.warning(
            f"warning: the {actors} live gradient actors may have {in_flight:,} gradients of "
            f"{self.gradient_bytes / 2**20:,.1f} MB in flight, more than the learner's queue holds "
            f"(queue_megabytes = {self.config.queue_megabytes:,}, queue_size = {self.config.queue_size:,}): when the "
            f"learner falls behind it drops some and their actors wait out their credit; raise {' and '.join(raise_to)}"
        )
        self.queue_short_for = actors

    def _take_stats(self, key: str, payload: bytes) -> None:
        stats = decode_stats(payload, self.keys.run, len(self.scenes))
        self._check_sender(stats.actor, key)
        self.fleet.record_stats(stats, self.task_set)
        for episode in stats.episodes:
            self.record_episode(episode)
        self.weight_latencies.extend(stats.weight_latencies)

    def _actor_came_or_went(self, name: str, joined: bool) -> None:
        if not self.fleet.seen(name, alive=joined):
            return
        line = f"actor {name} {'joined' if joined else 'left'} ({self.fleet.alive()} alive)"
        self.log.info(f"learner: {line}")
        if self.telemetry is not None:
            self.telemetry.event(line, self.times(), level="INFO" if joined else "WARN")

    # --- reporting ----------------------------------------------------------------------------------
    def status(self) -> Status:
        fleet = self.fleet
        return Status(
            incarnation=self.incarnation,
            version=self.version,
            frames=self.frames,
            updates=self.updates,
            beta=float(self.beta),
            actors=fleet.describe(),
            policy_lag=fleet.policy_lag(),
            rejected=dict(fleet.rejected),
            rejections=list(fleet.rejections),
            dropped=dict(fleet.dropped),
            frames_dropped=fleet.frames_dropped,
            frames_verified=fleet.frames_verified,
            frames_claimed=fleet.frames_claimed,
            bytes_received=dict(self.bytes_received),
            queue_depth=self.update_queue.qsize(),
            losses=dict(self.latest_losses),
        )

    def metrics(self, fps: float, ups: float, seconds: float) -> dict[str, float | None]:
        values = super().metrics(fps, ups, seconds)
        received = sum(self.bytes_received.values())
        lag, dropped = self.fleet.policy_lag(), self.fleet.dropped
        values.update(
            {
                "throughput/bytes_per_second": (received - self.bytes_at_last_metrics) / seconds,
                "policy_lag/min": lag["min"],
                "policy_lag/mean": lag["mean"],
                "policy_lag/max": lag["max"],
                "dropped/stale": dropped["stale"],
                "dropped/queue_full": dropped["queue full"],
                "dropped/previous_learner": dropped["previous learner"],
                "dropped/rejected": sum(self.fleet.rejected.values()),
            }
        )
        self.bytes_at_last_metrics = received
        return values

    def log_metrics(self, fps: float, ups: float, seconds: float) -> None:
        super().log_metrics(fps, ups, seconds)
        actors = self.fleet.liveness()
        self.telemetry.fleet(sum(a["alive"] for a in actors.values()), actors, self.times())

    def status_parts(self) -> list[str]:
        lag = self.fleet.policy_lag()
        parts = [f"actors {self.fleet.alive()}"]
        if lag["mean"] is not None:
            parts.append(f"lag {lag['min']:.0f}/{lag['mean']:.1f}/{lag['max']:.0f}")
        dropped, rejected = sum(self.fleet.dropped.values()), sum(self.fleet.rejected.values())
        if dropped or rejected:
            parts.append(f"dropped {dropped} rejected {rejected}")
        return parts

    def summary(self, wall: float, fps: float, checkpoint: Path) -> dict:
        summary = super().summary(wall, fps, checkpoint)
        received = sum(self.bytes_received.values())
        latencies = np.array(self.weight_latencies) * 1000 if self.weight_latencies else None
        fleet = self.fleet
        summary.update(
            {
                "mode": self.config.mode,
                "run": self.keys.run,
                "version": self.version,
                "updates_per_second": summary["updates"] / wall if wall else 0.0,
                "policy_lag": fleet.policy_lag(),
                "dropped": dict(fleet.dropped),
                "frames_dropped": fleet.frames_dropped,
                "frames_verified": fleet.frames_verified,
                "frames_claimed": fleet.frames_claimed,
                "rejected": dict(fleet.rejected),
                "bytes_received": dict(self.bytes_received),
                "bytes_per_frame": received / max(self.frames + fleet.frames_dropped, 1),
                "weight_latency_ms": None
                if latencies is None
                else {
                    "p50": float(np.percentile(latencies, 50)),
                    "p99": float(np.percentile(latencies, 99)),
                    "samples": int(latencies.size),
                },
                "actors": fleet.describe(),
            }
        )
        return summary

    # --- versions -------------------------------------------------------------------------------------
    def folder_reserved_versions(self) -> int:
        """The end of the block of versions the run folder's last learner reserved (0: none)."""
        try:
            reserved = json.loads(self.folder.versions.read_text())["reserved"]
        except FileNotFoundError:
            return 0
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{self.folder.versions} is damaged ({reason(exc)}); remove it to resume") from None
        if type(reserved) is not int or reserved < 0:
            raise ValueError(f"{self.folder.versions} is damaged (reserved {shown(reserved)}); remove it to resume")
        return reserved

    def reserve_versions(self) -> None:
        """Keep half a block of versions reserved ahead of the current one, written before it is used."""
        if self.version + VERSION_BLOCK // 2 < self.versions_reserved:
            return
        reserved = self.version + VERSION_BLOCK
        write_json_atomically(self.folder.versions, {"reserved": reserved, "incarnation": self.incarnation})
        self.versions_reserved = reserved

    def tick(self) -> None:
        attempted_at = time.perf_counter()
        try:
            self.reserve_versions()
        except OSError as exc:
            self.report_write_failure("version reservation", exc, attempted_at)

    # --- the run --------------------------------------------------------------------------------------
    def serve(self) -> dict:
        """Serve until the frame budget, the time limit, the target, SIGTERM or Ctrl-C; returns the summary."""
        cfg = self.config
        torch.set_num_threads(max(1, (torch.get_num_threads() or 1) // cfg.appliers))
        self.folder.path.mkdir(parents=True, exist_ok=True)
        self.reserve_versions()  # before any version is published
        self.weights_blob = self.encode_weights()
        session = zenoh.open(zenoh_config("router", listen=self.listen, base=self.zenoh_base))
        threads: list[threading.Thread] = []
        try:
            # the rerun server is plain TCP: over TLS it stays on loopback (watch through an SSH tunnel)
            serve_on = "127.0.0.1" if encrypted(self.listen[0]) else endpoint_interface(self.listen[0])
            self.begin(self.keys.run, serve_on, save_remote=True)
            # kept: a dropped declaration is undeclared
            declared = [session.liveliness().declare_token(self.keys.learner_alive)]
            for key, kind in ((self.keys.gradients_all, GRADIENTS), (self.keys.rollouts_all, ROLLOUTS)):
                declared.append(session.declare_subscriber(key, self._on_update(kind)))
            declared.append(session.declare_subscriber(self.keys.stats_all, self._on_stats))
            declared.append(
                session.liveliness().declare_subscriber(self.keys.actors_alive, self._on_liveliness, history=True)
            )
            for key in (self.keys.hello, self.keys.weights_query, self.keys.status):
                declared.append(session.declare_queryable(key, self._on_query))
            publisher = session.declare_publisher(self.keys.weights, congestion_control=zenoh.CongestionControl.DROP)
            threads = [
                threading.Thread(target=self._guard, args=(self._applier, i), name=f"applier-{i}", daemon=True)
                for i in range(cfg.appliers)
            ]
            threads += [
                threading.Thread(target=self._guard, args=(self._publisher, publisher), name="publisher", daemon=True),
                threading.Thread(target=self._guard, args=(self._bookkeeper,), name="bookkeeper", daemon=True),
            ]
            for t in threads:
                t.start()
            self._write_ready_file()
            self.log.info(
                f"learner: run {self.keys.run} ({cfg.agent}, {len(self.tasks)} tasks, {cfg.mode}, lr "
                f"{cfg.lr:g}) listening on {', '.join(self.listen)}, version {self.version}, incarnation "
                f"{self.incarnation}"
            )
            start_frames, start = self.start_clock()
            self.monitor(start)  # until stop: SIGTERM and Ctrl-C set it (run_learner), never raise here
            self.stop.set()
            for t in threads:
                t.join(timeout=30)
            session.put(self.keys.control, encode_finished(self.keys.run, Finished(self.incarnation, self.version)))
            if self.errors:
                self.fail(start_frames, start)
                raise self.errors[0]
            return self.finish(start_frames, start)
        finally:
            self.stop.set()
            self.closing = True
            session.close()
            if self.telemetry is not None:
                self.telemetry.close()  # already closed by finish() unless the run failed

    def _guard(self, target: Callable, *args) -> None:
        try:
            target(*args)
        except BaseException as exc:  # a crashed thread ends the run instead of hanging it
            self.errors.append(exc)
            self.end(f"error: {reason(exc)}")

    def _write_ready_file(self) -> None:
        ready = {
            "run": self.keys.run,
            "endpoints": self.listen,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "incarnation": self.incarnation,
            "version": self.version,
        }
        write_json_atomically(self.folder.learner_ready, ready)


def run_learner(spec: LearnerSpec) -> dict:
    """Load the scenes, restore the checkpoint with --resume, and serve until the run ends. SIGTERM and
    SIGINT end it cleanly: the appliers stop, a checkpoint and summary.json are written. The entry point
    of a learner process, in `usfnav learner` and in the process `usfnav launch` spawns."""
    configure_logging()
    print_stacks_on_signal()
    if not spec.listen:
        raise ValueError("the learner needs at least one endpoint to listen on (--listen)")
    paths = scene_paths(spec.scenes)
    scenes = [load_scene(p) for p in paths]
    tasks = training_tasks(spec.goals, scenes, spec.config.goal_split, spec.config.training_goals_per_scene)
    with console_log(RunFolder(spec.out).console_log):
        for endpoint in plaintext_beyond_loopback(spec.listen):
            ParameterServer.log.warning(
                f"learner: {endpoint} is plaintext beyond this machine: anyone who can reach the port can stop or "
                "poison the run (use --secure; deploy/README.md)"
            )
        server = ParameterServer(spec, scenes, tasks, [str(Path(p).resolve()) for p in paths])

        def on_signal(name: str) -> None:
            if not server.stop.is_set():
                server.log.info(f"learner: {name}: finishing (checkpoint and summary)")
            server.end(f"signal {name}")

        stop_on_sigterm_and_sigint(on_signal)
        return server.serve()
