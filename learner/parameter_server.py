"""The parameter-server learner: a Zenoh router that applies actors' updates Hogwild-style.

Threads, and what each may do:
- Zenoh callbacks only hand payloads to bounded queues (`put_nowait`; a full queue drops and counts).
  A slow callback would stall every subscriber on the connection and, past the lease, drop the link.
- `appliers` threads decode and check each update, drop it when its policy is too old, and apply it with
  the shared RMSProp without a lock. Rollouts are turned into gradients here, batched, by the same
  `rollout_gradients` the in-process trainer uses.
- One publisher thread encodes the weights every `weights_seconds` when the version moved on, and keeps
  the encoded blob for weight queries.
- One bookkeeper thread applies stats (finished episodes, frames/s) and actor joins and leaves.
- The main thread prints status lines, writes checkpoints and applies the stopping rules.
"""

from __future__ import annotations

import collections
import copy
import json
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

from common.dashboard.trace import view_entity
from common.env.vector import VectorNavigationEnv
from common.scenes.format import load_scene, scene_paths
from common.training.config import TrainConfig, training_tasks
from common.training.rollout import Rollout, rollout_gradients
from common.training.state import TrainingState
from common.wire.keys import Keys, default_run_name
from common.wire.messages import (
    ModelSpec,
    ProtocolError,
    decode_gradient,
    decode_hello,
    decode_rollout,
    decode_stats,
    pack,
)
from common.wire.session import DEFAULT_ENDPOINT, check_endpoint, endpoint_host, zenoh_config

LAG_WINDOW = 1000
REJECTIONS_LOGGED_PER_SENDER = 5


class ActorRecord:
    def __init__(self, index: int, hello: dict):
        self.index, self.host, self.pid, self.mode, self.envs = (
            index,
            hello["host"],
            hello["pid"],
            hello["mode"],
            hello["envs"],
        )
        self.joined = self.last_seen = time.time()
        self.alive = True
        self.frames = 0
        self.frames_per_second = 0.0
        self.lags: collections.deque[int] = collections.deque(maxlen=LAG_WINDOW)

    def describe(self) -> dict:
        lags = list(self.lags)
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
            "lag": _spread(lags),
        }


def _spread(values) -> dict:
    values = list(values)
    if not values:
        return {"min": None, "mean": None, "max": None}
    return {"min": float(np.min(values)), "mean": float(np.mean(values)), "max": float(np.max(values))}


class ParameterServer(TrainingState):
    def __init__(
        self,
        *args,
        run: str,
        listen: list[str],
        zenoh_base: str | None = None,
        scene_paths: list[str] | None = None,
        **kwargs,
    ):
        super().__init__(*args, **kwargs)
        self.keys = Keys(run)
        self.listen = listen
        self.zenoh_base = zenoh_base
        self.scene_paths = scene_paths or [str(s.path) for s in self.scenes]
        self.incarnation = secrets.token_hex(6)  # a restarted learner is a new incarnation: older updates are stale
        self.spec = ModelSpec(self.net)
        self.parameter_names = [name for name, _ in self.net.named_parameters()]
        table_env = VectorNavigationEnv(
            self.scenes, self.tasks[:1], history=self.config.history, input_tables=self.input_tables
        )
        self.feature_table, self.num_states = table_env.feature_table, int(table_env.offsets[-1])
        self.update_queue: queue.Queue = queue.Queue(self.config.queue_size)
        self.book_queue: queue.Queue = queue.Queue(4096)
        self.lock = threading.Lock()
        self.actors: dict[str, ActorRecord] = {}
        self.rejected: collections.Counter = collections.Counter()
        self.rejections: collections.deque = collections.deque(maxlen=50)
        self.dropped = collections.Counter()  # stale, previous incarnation, queue full
        self.frames_dropped = 0
        self.bytes_received = collections.Counter()
        self.consumed = collections.Counter()  # per actor: updates taken off the queue, the actors' flow-control credit
        self.weight_latencies: collections.deque[float] = collections.deque(maxlen=10_000)
        self.bytes_at_last_metrics = 0
        self.weights_blob = b""
        self.weights_version = -1
        self.errors: list[BaseException] = []
        self.closing = False
        self.log: Callable[[str], None] = print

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
                self.dropped["queue full"] += 1

        return handler

    def _on_stats(self, sample: zenoh.Sample) -> None:
        if not self.closing:
            payload = sample.payload.to_bytes()
            self.bytes_received["stats"] += len(payload)
            try:
                self.book_queue.put_nowait(("stats", str(sample.key_expr), payload))
            except queue.Full:
                self.dropped["stats queue full"] += 1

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
            query.reply(key, pack("status", self.keys.run, **self.status()))
        elif key == self.keys.hello:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                hello = decode_hello(payload, self.keys.run)
            except ProtocolError as exc:
                self.reject("hello", key, exc)
                query.reply_err(str(exc).encode())
                return
            query.reply(key, self.welcome(hello))

    # --- registration ----------------------------------------------------------------------------
    def welcome(self, hello: dict) -> bytes:
        with self.lock:
            record = self.actors.get(hello["actor"])
            index = record.index if record else len(self.actors)
            self.actors[hello["actor"]] = ActorRecord(index, hello) if record is None else record
            self.actors[hello["actor"]].alive = True
        scenes = [
            {"name": s.name, "content_hash": s.content_hash, "states": s.num_states, "path": path}
            for s, path in zip(self.scenes, self.scene_paths)
        ]
        telemetry = self.telemetry
        dashboard = None
        if telemetry is not None and telemetry.url:
            dashboard = {"url": telemetry.url, "recording_id": telemetry.recording_id}
            telemetry.add_views(
                [view_entity(hello["actor"], i) for i in range(min(self.config.trace_envs, hello["envs"]))]
            )
        return pack(
            "welcome",
            self.keys.run,
            incarnation=self.incarnation,
            actor_index=index,
            config=self.config.to_dict(),
            scenes=scenes,
            tasks=[list(t) for t in self.tasks],
            version=self.updates,
            dashboard=dashboard,
        )

    # --- rejecting and dropping -----------------------------------------------------------------
    def reject(self, kind: str, key: str, error: Exception) -> None:
        sender = Keys.last_chunk(key)
        with self.lock:
            self.rejected[kind] += 1
            self.rejections.append({"sender": sender, "kind": kind, "reason": str(error), "time": time.time()})
            logged = sum(1 for r in self.rejections if r["sender"] == sender)
        if logged <= REJECTIONS_LOGGED_PER_SENDER:
            self.log(f"learner: rejected a {kind} message from {sender}: {error}")
            if self.telemetry is not None:
                self.telemetry.event(f"rejected a {kind} message from {sender}: {error}", self.times(), level="WARN")

    def admit(self, update: dict) -> bool:
        """Whether an update's policy is recent enough; records its lag."""
        if update["incarnation"] != self.incarnation:
            self.dropped["previous learner"] += 1
            return False
        lag = self.updates - update["version"]
        if lag < 0:
            raise ProtocolError(f"version {update['version']} is ahead of the learner's {self.updates}")
        with self.lock:
            record = self.actors.get(update["actor"])
            if record is None:
                raise ProtocolError(f"actor {update['actor']!r} never registered with this learner")
            record.lags.append(lag)
        if lag > self.config.max_policy_lag:
            self.dropped["stale"] += 1
            self.frames_dropped += update["frames"]
            return False
        return True

    # --- appliers ----------------------------------------------------------------------------------
    def _applier(self, index: int) -> None:
        local = None
        while not self.stop.is_set():
            try:
                batch = [self.update_queue.get(timeout=0.2)]
            except queue.Empty:
                continue
            if batch[0][0] == "rollouts":
                while len(batch) < self.config.learner_batch:
                    try:
                        batch.append(self.update_queue.get_nowait())
                    except queue.Empty:
                        break
            rollouts = []
            for kind, key, payload in batch:
                self.consumed[Keys.last_chunk(key)] += 1
                try:
                    if kind == "gradients":
                        self._apply_gradient(decode_gradient(payload, self.keys.run, self.spec))
                    else:
                        decoded = decode_rollout(
                            payload,
                            self.keys.run,
                            self.num_states,
                            len(self.scenes),
                            self.config.history,
                            self.feature_table.shape[1],
                        )
                        if self.admit(decoded):
                            rollouts.append(decoded["rollout"])
                except ProtocolError as exc:
                    self.reject(kind, key, exc)
            if rollouts:
                if local is None:
                    local = copy.deepcopy(self.net)
                self._learn(local, rollouts)

    def _apply_gradient(self, update: dict) -> None:
        if not self.admit(update):
            return
        grads = [update["grads"].get(name) for name in self.parameter_names]
        self.apply_update([g.to(self.device) if g is not None else None for g in grads], update["frames"], update["kl"])
        self.latest_losses = update["losses"] or self.latest_losses

    def _learn(self, local: torch.nn.Module, rollouts: list[Rollout]) -> None:
        with torch.no_grad():
            for lp, gp in zip(local.parameters(), self.net.parameters()):
                lp.copy_(gp)
        by_length = collections.defaultdict(list)
        for r in rollouts:
            by_length[(r.actions.shape[0], r.by_reference)].append(r)
        for group in by_length.values():
            rollout = Rollout.concatenate(group)
            grads, loss = rollout_gradients(
                local, rollout, self.feature_table, self.config, self.weights, self.beta, self.config.vtrace
            )
            self.apply_update(grads, rollout.frames, loss.kl.item() if loss.kl is not None else None)
            self.latest_losses = loss.scalars()

    # --- weights -------------------------------------------------------------------------------------
    def encode_weights(self) -> bytes:
        version = self.updates
        state = {k: v.detach().float().cpu() for k, v in self.net.state_dict().items()}
        self.weights_version = version
        return pack(
            "weights",
            self.keys.run,
            incarnation=self.incarnation,
            version=version,
            beta=float(self.beta),
            published=time.time(),
            consumed=dict(self.consumed),
            state=state,
        )

    def _publisher(self, publisher: zenoh.Publisher) -> None:
        consumed = 0
        while not self.stop.wait(self.config.weights_seconds):
            if (
                self.updates != self.weights_version or sum(self.consumed.values()) != consumed
            ):  # new weights, or credit to return
                consumed = sum(self.consumed.values())
                self.weights_blob = self.encode_weights()
                publisher.put(self.weights_blob)

    # --- bookkeeping --------------------------------------------------------------------------------
    def _bookkeeper(self) -> None:
        while not self.stop.is_set() or not self.book_queue.empty():
            try:
                kind, key, payload = self.book_queue.get(timeout=0.2)
            except queue.Empty:
                continue
            name = Keys.last_chunk(key)
            if kind == "stats":
                try:
                    stats = decode_stats(payload, self.keys.run, len(self.scenes))
                except ProtocolError as exc:
                    self.reject("stats", key, exc)
                    continue
                with self.lock:
                    record = self.actors.get(stats["actor"])
                    if record is not None:
                        record.frames, record.frames_per_second, record.last_seen = (
                            stats["frames"],
                            stats["frames_per_second"],
                            time.time(),
                        )
                if record is None:
                    self.reject(
                        "stats", key, ProtocolError(f"actor {stats['actor']!r} never registered with this learner")
                    )
                    continue
                for episode in stats["episodes"]:
                    self.record_episode(*episode)
                self.weight_latencies.extend(stats["weight_latencies"])
            else:
                with self.lock:
                    record = self.actors.get(name)
                    if record is not None:
                        record.alive = kind == "join"
                        record.last_seen = time.time()
                line = f"actor {name} {'joined' if kind == 'join' else 'left'} ({self.actors_alive()} alive)"
                self.log(f"learner: {line}")
                if self.telemetry is not None:
                    self.telemetry.event(line, self.times(), level="INFO" if kind == "join" else "WARN")

    def actors_alive(self) -> int:
        with self.lock:
            return sum(r.alive for r in self.actors.values())

    # --- reporting ----------------------------------------------------------------------------------
    def policy_lag(self) -> dict:
        with self.lock:
            return _spread([lag for r in self.actors.values() for lag in r.lags])

    def status(self) -> dict:
        with self.lock:
            actors = {name: r.describe() for name, r in self.actors.items()}
        return {
            "incarnation": self.incarnation,
            "version": self.updates,
            "frames": self.frames,
            "updates": self.updates,
            "beta": float(self.beta),
            "actors": actors,
            "policy_lag": self.policy_lag(),
            "rejected": dict(self.rejected),
            "rejections": list(self.rejections),
            "dropped": dict(self.dropped),
            "frames_dropped": self.frames_dropped,
            "bytes_received": dict(self.bytes_received),
            "queue_depth": self.update_queue.qsize(),
            "losses": dict(self.latest_losses),
        }

    def metrics(self, fps: float, ups: float, seconds: float) -> dict[str, float | None]:
        values = super().metrics(fps, ups, seconds)
        received = sum(self.bytes_received.values())
        lag = self.policy_lag()
        values.update(
            {
                "throughput/bytes_per_second": (received - self.bytes_at_last_metrics) / seconds,
                "policy_lag/min": lag["min"],
                "policy_lag/mean": lag["mean"],
                "policy_lag/max": lag["max"],
                "dropped/stale": self.dropped["stale"],
                "dropped/queue_full": self.dropped["queue full"],
                "dropped/previous_learner": self.dropped["previous learner"],
                "dropped/rejected": sum(self.rejected.values()),
            }
        )
        self.bytes_at_last_metrics = received
        return values

    def log_metrics(self, fps: float, ups: float, seconds: float) -> None:
        super().log_metrics(fps, ups, seconds)
        now = time.time()
        with self.lock:
            actors = {
                name: {
                    "frames_per_second": r.frames_per_second if r.alive else 0.0,
                    "last_seen_seconds": now - r.last_seen,
                    "alive": r.alive,
                    "frames": r.frames,
                }
                for name, r in self.actors.items()
            }
        self.telemetry.fleet(sum(a["alive"] for a in actors.values()), actors, self.times())

    def status_parts(self) -> list[str]:
        lag = self.policy_lag()
        parts = [f"actors {self.actors_alive()}"]
        if lag["mean"] is not None:
            parts.append(f"lag {lag['min']:.0f}/{lag['mean']:.1f}/{lag['max']:.0f}")
        dropped, rejected = sum(self.dropped.values()), sum(self.rejected.values())
        if dropped or rejected:
            parts.append(f"dropped {dropped} rejected {rejected}")
        return parts

    def summary(self, wall: float, fps: float, checkpoint: Path) -> dict:
        summary = super().summary(wall, fps, checkpoint)
        received = sum(self.bytes_received.values())
        latencies = np.array(self.weight_latencies) * 1000 if self.weight_latencies else None
        summary.update(
            {
                "mode": self.config.mode,
                "run": self.keys.run,
                "version": self.updates,
                "updates_per_second": summary["updates"] / wall if wall else 0.0,
                "policy_lag": self.policy_lag(),
                "dropped": dict(self.dropped),
                "frames_dropped": self.frames_dropped,
                "rejected": dict(self.rejected),
                "bytes_received": dict(self.bytes_received),
                "bytes_per_frame": received / max(self.frames + self.frames_dropped, 1),
                "weight_latency_ms": None
                if latencies is None
                else {
                    "p50": float(np.percentile(latencies, 50)),
                    "p99": float(np.percentile(latencies, 99)),
                    "samples": int(latencies.size),
                },
                "actors": {name: r.describe() for name, r in self.actors.items()},
            }
        )
        return summary

    # --- the run --------------------------------------------------------------------------------------
    def serve(self, log: Callable[[str], None] = print) -> dict:
        """Serve until the frame budget, the time limit, the target, SIGTERM or Ctrl-C; returns the summary."""
        lock = threading.Lock()

        def serialised(line: str) -> None:  # appliers and the bookkeeper log concurrently
            with lock:
                log(line)

        self.log = serialised
        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.toml").write_text(cfg.to_toml())
        torch.set_num_threads(max(1, (torch.get_num_threads() or 1) // cfg.appliers))
        self.weights_blob = self.encode_weights()
        session = zenoh.open(zenoh_config("router", listen=self.listen, base=self.zenoh_base))
        threads: list[threading.Thread] = []
        try:
            self.open_telemetry(self.keys.run, endpoint_interface(self.listen[0]), save_remote=True, log=self.log)
            declared = [
                session.liveliness().declare_token(self.keys.learner_alive)
            ]  # kept: a dropped declaration is undeclared
            for key, kind in ((self.keys.gradients_all, "gradients"), (self.keys.rollouts_all, "rollouts")):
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
            self.log(
                f"learner: run {self.keys.run} ({cfg.agent}, {len(self.tasks)} tasks) listening on "
                f"{', '.join(self.listen)}, version {self.updates}, incarnation {self.incarnation}"
            )
            start_frames, start = self.frames, time.perf_counter()
            try:
                self.monitor(self.log, start)
            except KeyboardInterrupt:
                self.log("learner: interrupted: saving a checkpoint")
            self.stop.set()
            for t in threads:
                t.join(timeout=30)
            session.put(self.keys.control, pack("finished", self.keys.run, version=self.updates))
            if self.errors:
                raise self.errors[0]
            return self.finish(start_frames, start, self.log)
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
        partial = self.out / "learner.json.partial"
        partial.write_text(json.dumps(ready, indent=2))
        os.replace(partial, self.out / "learner.json")


def endpoint_interface(endpoint: str) -> str:
    """The IP address a Zenoh endpoint such as tcp/127.0.0.1:7447 listens on: the dashboard's too."""
    host = endpoint_host(endpoint)
    return socket.gethostbyname(host) if host and ":" not in host and not host.replace(".", "").isdigit() else host


def run_learner(
    config: TrainConfig,
    scene_dir: str,
    out: str | Path,
    goals: str | None = None,
    run: str | None = None,
    listen: list[str] = (DEFAULT_ENDPOINT,),
    resume: bool = False,
    zenoh_base: str | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    """Load the scenes, restore the checkpoint with --resume, and serve until the run ends. SIGTERM and
    SIGINT end it cleanly: the appliers stop, a checkpoint and summary.json are written."""
    paths = scene_paths(scene_dir)
    scenes = [load_scene(p) for p in paths]
    tasks = training_tasks(goals, scenes)
    if resume and not (Path(out) / "checkpoint.pt").is_file():
        raise ValueError(f"--resume: no checkpoint at {Path(out) / 'checkpoint.pt'}")
    for endpoint in listen:
        check_endpoint(endpoint)
    server = ParameterServer(
        config,
        scenes,
        tasks,
        out,
        resume=resume,
        run=run or default_run_name(out),
        listen=list(listen),
        zenoh_base=zenoh_base,
        scene_paths=[str(Path(p).resolve()) for p in paths],
    )

    def on_signal(signum, frame):
        if not server.stop.is_set():
            log(f"learner: {signal.Signals(signum).name}: finishing (checkpoint and summary)")
        server.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return server.serve(log)
