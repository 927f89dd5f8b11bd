"""The parameter-server learner: a Zenoh router that applies actors' updates Hogwild-style.

Threads, and what each may do:
- Zenoh callbacks only hand payloads to bounded queues (`put_nowait`; a full queue drops and counts).
  A slow callback would stall every subscriber on the connection and, past the lease, drop the link.
- `appliers` threads decode and check each update, drop it when its policy is too old, and apply it with
  the shared RMSProp without a lock. Rollouts are turned into gradients here, batched, by the same
  learning step the in-process trainer takes (`TrainingState.learn`).
- One publisher thread encodes the weights every `weights_seconds` when the version moved on, and keeps
  the encoded blob for weight queries.
- One bookkeeper thread applies stats (finished episodes, frames/s) and actor joins and leaves.
- The main thread prints status lines, writes checkpoints and applies the stopping rules.

The fleet's records, admission and lag are in `learner/fleet.py`.
"""

from __future__ import annotations

import collections
import copy
import logging
import os
import queue
import secrets
import signal
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import zenoh

from common.addresses import endpoint_interface
from common.dashboard.trace import view_entity
from common.env.vector import VectorNavigationEnv
from common.logs import configure_logging
from common.run_folder import write_json_atomically
from common.scenes.format import load_scene, scene_paths
from common.training.config import GRADIENTS, ROLLOUTS, LearnerSpec, training_tasks
from common.training.precision import for_the_wire
from common.training.rollout import Rollout, Update
from common.training.state import TrainingState
from common.wire.keys import Keys
from common.wire.messages import (
    DashboardRef,
    Finished,
    Gradient,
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
    encode_finished,
    encode_status,
    encode_weights,
    encode_welcome,
)
from common.wire.session import zenoh_config
from learner.fleet import Fleet


class ParameterServer(TrainingState):
    log = logging.getLogger("usfnav.learner")

    def __init__(self, spec: LearnerSpec, scenes: list, tasks: list[tuple[int, int]], scene_files: list[str]):
        super().__init__(spec.config, scenes, tasks, spec.out, resume=spec.resume)
        self.keys = Keys(spec.run_name)
        self.listen = list(spec.listen)
        self.zenoh_base = spec.zenoh_config
        self.scene_files = scene_files
        self.incarnation = secrets.token_hex(6)  # a restarted learner is a new incarnation: older updates are stale
        self.model = ModelSpec(self.net)
        self.parameter_names = [name for name, _ in self.net.named_parameters()]
        table_env = VectorNavigationEnv(
            self.scenes, self.tasks[:1], history=self.config.history, input_tables=self.input_tables
        )
        self.feature_table, self.num_states = table_env.feature_table, int(table_env.offsets[-1])
        self.fleet = Fleet(self.config.max_policy_lag)
        self.update_queue: queue.Queue = queue.Queue(self.config.queue_size)
        self.book_queue: queue.Queue = queue.Queue(4096)
        self.bytes_received = collections.Counter()
        self.weight_latencies: collections.deque[float] = collections.deque(maxlen=10_000)
        self.bytes_at_last_metrics = 0
        self.weights_blob = b""
        self.weights_version = -1
        self.errors: list[BaseException] = []
        self.closing = False

    # --- Zenoh callbacks: hand off, never block ------------------------------------------------
    def _on_update(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def handler(sample: zenoh.Sample) -> None:
            if self.closing:
                return
            payload = sample.payload.to_bytes()
            self.bytes_received[kind] += len(payload)
            try:
                self.update_queue.put_nowait((kind, str(sample.key_expr), payload))
            except queue.Full:
                self.fleet.drop("queue full")

        return handler

    def _on_stats(self, sample: zenoh.Sample) -> None:
        if not self.closing:
            payload = sample.payload.to_bytes()
            self.bytes_received["stats"] += len(payload)
            try:
                self.book_queue.put_nowait(("stats", str(sample.key_expr), payload))
            except queue.Full:
                self.fleet.drop("stats queue full")

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        if not self.closing:
            joined = sample.kind == zenoh.SampleKind.PUT
            try:
                self.book_queue.put_nowait(("join" if joined else "leave", str(sample.key_expr), b""))
            except queue.Full:
                pass

    def _on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if key == self.keys.weights_query:
            query.reply(key, self.weights_blob)
        elif key == self.keys.status:
            query.reply(key, encode_status(self.keys.run, self.status()))
        elif key == self.keys.hello:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                hello = decode_hello(payload, self.keys.run)
            except ProtocolError as exc:
                self.reject("hello", key, exc)
                query.reply_err(str(exc).encode())
                return
            query.reply(key, encode_welcome(self.keys.run, self.welcome(hello)))

    # --- registration ----------------------------------------------------------------------------
    def welcome(self, hello: Hello) -> Welcome:
        index = self.fleet.register(hello)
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
            version=self.updates,
            dashboard=dashboard,
        )

    def reject(self, kind: str, key: str, error: Exception) -> None:
        sender = Keys.last_chunk(key)
        if self.fleet.reject(kind, sender, error):
            self.log.warning(f"learner: rejected a {kind} message from {sender}: {error}")
            if self.telemetry is not None:
                self.telemetry.event(f"rejected a {kind} message from {sender}: {error}", self.times(), level="WARN")

    # --- appliers ----------------------------------------------------------------------------------
    def _applier(self, index: int) -> None:
        local = None
        while not self.stop.is_set():
            try:
                batch = [self.update_queue.get(timeout=0.2)]
            except queue.Empty:
                continue
            if batch[0][0] == ROLLOUTS:
                while len(batch) < self.config.learner_batch:
                    try:
                        batch.append(self.update_queue.get_nowait())
                    except queue.Empty:
                        break
            rollouts = []
            for kind, key, payload in batch:
                self.fleet.consumed[Keys.last_chunk(key)] += 1
                try:
                    if kind == GRADIENTS:
                        self._apply_gradient(decode_gradient(payload, self.keys.run, self.model))
                    else:
                        message = decode_rollout(
                            payload,
                            self.keys.run,
                            self.num_states,
                            len(self.scenes),
                            self.config.history,
                            self.feature_table.shape[1],
                        )
                        if self.fleet.admit(message, self.incarnation, self.updates):
                            rollouts.append(message.rollout)
                except ProtocolError as exc:
                    self.reject(kind, key, exc)
            if rollouts:
                if local is None:
                    local = copy.deepcopy(self.net)
                self._learn(local, rollouts)

    def _apply_gradient(self, gradient: Gradient) -> None:
        if not self.fleet.admit(gradient, self.incarnation, self.updates):
            return
        grads = [gradient.grads.get(name) for name in self.parameter_names]
        grads = [g.to(self.device) if g is not None else None for g in grads]
        self.apply_update(Update(grads, gradient.frames, gradient.kl, gradient.losses))

    def _learn(self, local: torch.nn.Module, rollouts: list[Rollout]) -> None:
        """Rollouts of equal length (and kind) are joined into one wider batch: one learning step each."""
        self.sync(local)
        by_length = collections.defaultdict(list)
        for r in rollouts:
            by_length[(r.actions.shape[0], r.by_reference)].append(r)
        for group in by_length.values():
            self.learn(local, Rollout.concatenate(group), self.feature_table, self.config.vtrace)

    # --- weights -------------------------------------------------------------------------------------
    def encode_weights(self) -> bytes:
        version = self.updates
        state = {k: for_the_wire(v, self.config.wire_precision) for k, v in self.net.state_dict().items()}
        self.weights_version = version
        weights = Weights(self.incarnation, version, float(self.beta), time.time(), dict(self.fleet.consumed), state)
        return encode_weights(self.keys.run, weights)

    def _publisher(self, publisher: zenoh.Publisher) -> None:
        consumed = 0
        while not self.stop.wait(self.config.weights_seconds):
            credit = sum(self.fleet.consumed.values())
            if self.updates != self.weights_version or credit != consumed:  # new weights, or credit to return
                consumed = credit
                self.weights_blob = self.encode_weights()
                publisher.put(self.weights_blob)

    # --- bookkeeping --------------------------------------------------------------------------------
    def _bookkeeper(self) -> None:
        while not self.stop.is_set() or not self.book_queue.empty():
            try:
                kind, key, payload = self.book_queue.get(timeout=0.2)
            except queue.Empty:
                continue
            if kind == "stats":
                try:
                    stats = decode_stats(payload, self.keys.run, len(self.scenes))
                    self.fleet.record_stats(stats)
                except ProtocolError as exc:
                    self.reject("stats", key, exc)
                    continue
                for episode in stats.episodes:
                    self.record_episode(episode)
                self.weight_latencies.extend(stats.weight_latencies)
            else:
                name = Keys.last_chunk(key)
                self.fleet.seen(name, alive=kind == "join")
                line = f"actor {name} {'joined' if kind == 'join' else 'left'} ({self.fleet.alive()} alive)"
                self.log.info(f"learner: {line}")
                if self.telemetry is not None:
                    self.telemetry.event(line, self.times(), level="INFO" if kind == "join" else "WARN")

    # --- reporting ----------------------------------------------------------------------------------
    def status(self) -> Status:
        fleet = self.fleet
        return Status(
            incarnation=self.incarnation,
            version=self.updates,
            frames=self.frames,
            updates=self.updates,
            beta=float(self.beta),
            actors=fleet.describe(),
            policy_lag=fleet.policy_lag(),
            rejected=dict(fleet.rejected),
            rejections=list(fleet.rejections),
            dropped=dict(fleet.dropped),
            frames_dropped=fleet.frames_dropped,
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
                "version": self.updates,
                "updates_per_second": summary["updates"] / wall if wall else 0.0,
                "policy_lag": fleet.policy_lag(),
                "dropped": dict(fleet.dropped),
                "frames_dropped": fleet.frames_dropped,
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

    # --- the run --------------------------------------------------------------------------------------
    def serve(self) -> dict:
        """Serve until the frame budget, the time limit, the target, SIGTERM or Ctrl-C; returns the summary."""
        cfg = self.config
        torch.set_num_threads(max(1, (torch.get_num_threads() or 1) // cfg.appliers))
        self.weights_blob = self.encode_weights()
        session = zenoh.open(zenoh_config("router", listen=self.listen, base=self.zenoh_base))
        threads: list[threading.Thread] = []
        try:
            self.begin(self.keys.run, endpoint_interface(self.listen[0]), save_remote=True)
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
                f"learner: run {self.keys.run} ({cfg.agent}, {len(self.tasks)} tasks) listening on "
                f"{', '.join(self.listen)}, version {self.updates}, incarnation {self.incarnation}"
            )
            start_frames, start = self.frames, time.perf_counter()
            try:
                self.monitor(start)
            except KeyboardInterrupt:
                self.log.info("learner: interrupted: saving a checkpoint")
            self.stop.set()
            for t in threads:
                t.join(timeout=30)
            session.put(self.keys.control, encode_finished(self.keys.run, Finished(self.updates)))
            if self.errors:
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
            self.stop.set()

    def _write_ready_file(self) -> None:
        ready = {
            "run": self.keys.run,
            "endpoints": self.listen,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "incarnation": self.incarnation,
            "version": self.updates,
        }
        write_json_atomically(self.folder.learner_ready, ready)


def run_learner(spec: LearnerSpec) -> dict:
    """Load the scenes, restore the checkpoint with --resume, and serve until the run ends. SIGTERM and
    SIGINT end it cleanly: the appliers stop, a checkpoint and summary.json are written. The entry point
    of a learner process, in `usfnav learner` and in the process `usfnav launch` spawns."""
    configure_logging()
    if not spec.listen:
        raise ValueError("the learner needs at least one endpoint to listen on (--listen)")
    paths = scene_paths(spec.scenes)
    scenes = [load_scene(p) for p in paths]
    tasks = training_tasks(spec.goals, scenes)
    server = ParameterServer(spec, scenes, tasks, [str(Path(p).resolve()) for p in paths])

    def on_signal(signum, frame):
        if not server.stop.is_set():
            server.log.info(f"learner: {signal.Signals(signum).name}: finishing (checkpoint and summary)")
        server.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return server.serve()
