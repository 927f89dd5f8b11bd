"""A standalone actor: it steps N tasks in the vector env with batched inference and pushes gradients
(distributed A3C) or rollouts to the learner over Zenoh.

Its life, in a loop that survives learner restarts without being restarted itself:
connect (retrying with backoff) -> find the run -> register (the welcome gives config, scenes and tasks)
-> fetch the latest weights -> act, applying new weights as they arrive, until the learner goes away or
announces the end of the run. A learner that comes back is a new incarnation: the actor registers again,
takes its weights, and carries on from the episodes it was in.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import torch
import zenoh
from zenoh.handlers import RingChannel

from common.agents.losses import LossWeights
from common.dashboard.recorder import Recorder
from common.dashboard.telemetry import actor_recorder
from common.dashboard.trace import EnvTracer
from common.env.vector import VectorNavigationEnv
from common.scenes.format import Scene, load_scene, scene_paths
from common.training.config import load_config
from common.training.rollout import RolloutCollector, rollout_gradients
from common.training.state import build_agent, pick_device
from common.wire.keys import Keys, check_name
from common.wire.messages import ACTOR_MODES, ModelSpec, ProtocolError, decode_weights, encode_rollout, pack, unpack
from common.wire.session import check_endpoint, zenoh_config

STATS_SECONDS = 1.0
MAX_WAIT_FOR_WEIGHTS_SECONDS = 2.0
BACKOFF_SECONDS = (0.2, 0.5, 1.0, 2.0, 5.0)


class LearnerGone(Exception):
    """The learner left (crash, restart or end of run): register again."""


class Stopped(Exception):
    """SIGTERM or Ctrl-C while the actor was still waiting for its learner."""


class Actor:
    def __init__(
        self,
        connect: list[str],
        envs: int | None = None,
        mode: str | None = None,
        run: str | None = None,
        name: str | None = None,
        scene_dirs: list[str] = (),
        by_value: bool = False,
        zenoh_base: str | None = None,
        log: Callable[[str], None] = print,
    ):
        self.connect, self.envs, self.mode, self.run_name = connect, envs, mode, run
        self.name = check_name("actor", name or f"{socket.gethostname()}-{os.getpid()}")
        self.scene_dirs, self.by_value, self.zenoh_base, self.log = list(scene_dirs), by_value, zenoh_base, log
        self.stop = threading.Event()
        self.learner_present = threading.Event()
        self.finished = threading.Event()
        self.frames = 0
        self.bytes_sent = 0
        self.pending_episodes: list[list] = []
        self.pending_latencies: list[float] = []
        self.version = -1
        self.incarnation = ""
        self.beta = 0.0
        self.weights_published = 0.0
        self.pushed = 0  # updates sent to the current learner incarnation
        self.consumed = 0  # of those, how many the learner has taken off its queue (from the weights)
        self.welcome: dict | None = None
        self.recorder: Recorder | None = None
        self.dashboard_url: str | None = None

    # --- connection ----------------------------------------------------------------------------
    def _backoff(self, attempt: int, what: str) -> None:
        delay = BACKOFF_SECONDS[min(attempt, len(BACKOFF_SECONDS) - 1)]
        if attempt in (0, 3) or attempt % 20 == 19:
            self.log(f"actor {self.name}: {what}; retrying every {delay:g} s")
        self.stop.wait(delay)

    def open_session(self) -> zenoh.Session:
        attempt = 0
        while not self.stop.is_set():
            try:
                return zenoh.open(zenoh_config("client", connect=self.connect, base=self.zenoh_base))
            except zenoh.ZError:
                self._backoff(attempt, f"no learner at {', '.join(self.connect)}")
                attempt += 1
        raise Stopped

    def find_run(self, session: zenoh.Session) -> str:
        attempt = 0
        while not self.stop.is_set():
            runs = Keys.runs_from_learner_tokens(
                [
                    str(r.ok.key_expr)
                    for r in session.liveliness().get(Keys.any_learner(), timeout=2.0)
                    if r.ok is not None
                ]
            )
            if len(runs) == 1:
                return runs[0]
            if len(runs) > 1:
                raise ValueError(f"several runs share this router ({', '.join(runs)}): pick one with --run")
            self._backoff(attempt, "connected, but no learner has announced a run yet")
            attempt += 1
        raise Stopped

    def register(self, session: zenoh.Session, keys: Keys) -> dict:
        attempt = 0
        while not self.stop.is_set():
            hello = pack(
                "hello",
                keys.run,
                actor=self.name,
                mode=self.mode or "gradients",
                envs=self.envs or 1,
                host=socket.gethostname(),
                pid=os.getpid(),
            )
            for reply in session.get(keys.hello, payload=hello, timeout=5.0):
                if reply.ok is not None:
                    return unpack(reply.ok.payload.to_bytes(), "welcome", keys.run, 16 * 1024 * 1024)
                reason = reply.err.payload.to_string()
                if reason != "Timeout":
                    raise ValueError(f"the learner refused this actor: {reason}")
            self._backoff(attempt, f"learner of run {keys.run} is not answering")
            attempt += 1
        raise Stopped

    # --- setting up from the welcome ------------------------------------------------------------
    def locate_scenes(self, listed: list[dict]) -> list[Scene]:
        """The learner's scenes, by content hash: at the learner's paths, or in --scenes directories."""
        found: dict[str, Scene] = {}
        wanted = {s["content_hash"] for s in listed}
        for entry in listed:
            if Path(entry["path"]).is_file():
                scene = load_scene(entry["path"])
                found.setdefault(scene.content_hash, scene)
        for directory in self.scene_dirs:
            if wanted <= set(found):
                break
            for path in scene_paths(directory):
                scene = load_scene(path)
                found.setdefault(scene.content_hash, scene)
        missing = [s["name"] for s in listed if s["content_hash"] not in found]
        if missing:
            raise ValueError(
                f"this host lacks the learner's scenes {', '.join(missing)} (same content); pass the folder that "
                "holds them with --scenes"
            )
        return [found[s["content_hash"]] for s in listed]

    def setup(self, welcome: dict) -> None:
        if self.welcome is not None:
            same = welcome["config"]["agent"] == self.welcome["config"]["agent"] and [
                s["content_hash"] for s in welcome["scenes"]
            ] == [s["content_hash"] for s in self.welcome["scenes"]]
            if not same:
                raise ValueError(
                    "the learner came back with another agent or other scenes; start a new actor for the new run"
                )
            self.welcome = welcome
            self.join_dashboard(welcome.get("dashboard"))
            return
        self.welcome = welcome
        config = load_config(None, welcome["config"])
        self.config = config
        self.mode = self.mode or config.mode
        self.envs = self.envs or config.actor_envs
        self.scenes = self.locate_scenes(welcome["scenes"])
        tasks = [tuple(t) for t in welcome["tasks"]]
        first = welcome["actor_index"] * self.envs
        mine = [tasks[(first + k) % len(tasks)] for k in range(self.envs)]
        self.device = pick_device(config.device)
        self.net, tables = build_agent(config, self.scenes, self.device)
        self.spec = ModelSpec(self.net)
        self.env = VectorNavigationEnv(
            self.scenes,
            mine,
            history=config.history,
            max_episode_steps=config.max_episode_steps,
            time_limit_terminal=config.time_limit_terminal,
            input_tables=tables,
        )
        self.collector = RolloutCollector(
            self.env, self.net, config, self.device, seed=config.seed * 1000 + 100 + first, on_episode=self._on_episode
        )
        self.loss_weights = LossWeights(config.entropy, config.value_weight, config.successor_coef, config.info_budget)
        self.join_dashboard(welcome.get("dashboard"))
        self.log(
            f"actor {self.name}: run {self.run_name}, {config.agent}, {self.envs} envs in {self.mode} "
            f"mode{' (observations by value)' if self.by_value and self.mode == 'rollouts' else ''}"
        )

    def join_dashboard(self, dashboard: dict | None) -> None:
        """Stream the traced environments to the learner's rerun server (again, if it moved)."""
        url = dashboard["url"] if dashboard and self.config.trace_envs else None
        if url == self.dashboard_url:
            return
        if self.recorder is not None:
            self.collector.on_step = None
            threading.Thread(
                target=self.recorder.close, daemon=True
            ).start()  # a gone server's sink takes seconds to give up
            self.recorder = None
        self.dashboard_url = url
        if url is not None:
            self.recorder = actor_recorder(url, dashboard["recording_id"], self.connect, self.log)
            if self.recorder is not None:
                self.collector.on_step = EnvTracer(
                    self.recorder, self.env, self.scenes, self.name, self.config.trace_envs, self.config.image_every
                ).step

    def _on_episode(self, scene: int, goal: int, length: int, shortest: int, reward: float, max_value: float) -> None:
        self.pending_episodes.append([scene, goal, length, shortest, reward, max_value])

    # --- weights -------------------------------------------------------------------------------------
    def load_weights(self, payload: bytes, keys: Keys) -> bool:
        try:
            weights = decode_weights(payload, keys.run, self.spec)
        except ProtocolError as exc:
            self.log(f"actor {self.name}: ignored weights: {exc}")
            return False
        if weights["incarnation"] != self.welcome["incarnation"]:
            return False  # from a learner that has since been replaced
        if weights["incarnation"] != self.incarnation:
            self.pushed = 0
        elif weights["version"] <= self.version:
            self.consumed = weights["consumed"].get(self.name, 0)  # nothing new to load, but credit returned
            return False
        self.net.load_state_dict(weights["state"])
        self.consumed = weights["consumed"].get(self.name, 0)
        self.version, self.incarnation, self.beta, self.weights_published = (
            weights["version"],
            weights["incarnation"],
            weights["beta"],
            weights["published"],
        )
        return True

    def fetch_weights(self, session: zenoh.Session, keys: Keys) -> None:
        attempt = 0
        while not self.stop.is_set():
            for reply in session.get(keys.weights_query, timeout=10.0):
                if reply.ok is not None:
                    self.load_weights(reply.ok.payload.to_bytes(), keys)
            if self.incarnation == self.welcome["incarnation"]:
                return
            self._backoff(attempt, "waiting for the learner's weights")
            attempt += 1

    # --- acting --------------------------------------------------------------------------------------
    def act(self, session: zenoh.Session, keys: Keys, weights_sub: zenoh.Subscriber) -> None:
        update_key = keys.gradients(self.name) if self.mode == "gradients" else keys.rollouts(self.name)
        publisher = session.declare_publisher(update_key, congestion_control=zenoh.CongestionControl.BLOCK)
        stats_publisher = session.declare_publisher(keys.stats(self.name))
        last_stats, last_frames = time.perf_counter(), self.frames
        waiting_since = 0.0
        try:
            while not self.stop.is_set():
                if not self.learner_present.is_set():
                    raise LearnerGone
                in_flight = self.pushed - self.consumed
                self.take_new_weights(weights_sub, keys, wait=in_flight >= self.config.max_updates_in_flight)
                if self.pushed - self.consumed >= self.config.max_updates_in_flight:
                    # credit-based flow control: the learner is behind, so wait rather than grow the policy
                    # lag, but never forever (a broadcast can be dropped, and an idle learner publishes nothing)
                    waiting_since = waiting_since or time.perf_counter()
                    if time.perf_counter() - waiting_since < MAX_WAIT_FOR_WEIGHTS_SECONDS:
                        continue
                waiting_since = 0.0
                rollout = self.collector.collect(self.version)
                if self.mode == "gradients":
                    grads, loss = rollout_gradients(
                        self.net, rollout, self.env.feature_table, self.config, self.loss_weights, self.beta
                    )
                    named = {name: g for (name, _), g in zip(self.net.named_parameters(), grads) if g is not None}
                    kl = loss.kl.item() if loss.kl is not None else None
                    payload = pack(
                        "gradient",
                        keys.run,
                        actor=self.name,
                        incarnation=self.incarnation,
                        version=self.version,
                        frames=rollout.frames,
                        kl=kl,
                        losses=loss.scalars(),
                        grads=named,
                    )
                else:
                    if self.by_value:
                        rollout = rollout.by_value(self.env.feature_table)
                    payload = encode_rollout(rollout, keys.run, self.name, self.incarnation)
                publisher.put(payload)
                self.pushed += 1
                self.bytes_sent += len(payload)
                self.frames += rollout.frames
                now = time.perf_counter()
                if now - last_stats >= STATS_SECONDS:
                    self.send_stats(stats_publisher, keys, (self.frames - last_frames) / (now - last_stats))
                    last_stats, last_frames = now, self.frames
        finally:
            publisher.undeclare()
            stats_publisher.undeclare()

    def take_new_weights(self, weights_sub: zenoh.Subscriber, keys: Keys, wait: bool) -> None:
        """Apply the newest broadcast weights, if any; with `wait`, block up to 0.1 s for them."""
        sample = weights_sub.try_recv()
        if sample is None and wait:
            deadline = time.perf_counter() + 0.1
            while sample is None and time.perf_counter() < deadline and not self.stop.is_set():
                time.sleep(0.002)
                sample = weights_sub.try_recv()
        if sample is not None and self.load_weights(sample.payload.to_bytes(), keys):
            self.pending_latencies.append(time.time() - self.weights_published)

    def send_stats(self, publisher: zenoh.Publisher, keys: Keys, fps: float) -> None:
        episodes, self.pending_episodes = self.pending_episodes, []
        latencies, self.pending_latencies = self.pending_latencies, []
        publisher.put(
            pack(
                "stats",
                keys.run,
                actor=self.name,
                frames=self.frames,
                frames_per_second=float(fps),
                bytes_sent=self.bytes_sent,
                version=max(self.version, 0),
                episodes=episodes,
                weight_latencies=latencies,
            )
        )

    # --- the whole life -------------------------------------------------------------------------------
    def run(self) -> int:
        """Act until the learner ends the run, or SIGTERM / Ctrl-C; returns frames acted."""
        session = self.open_session()
        try:
            self.run_name = self.run_name or self.find_run(session)
            keys = Keys(self.run_name)

            def on_learner(sample: zenoh.Sample) -> None:
                (self.learner_present.set if sample.kind == zenoh.SampleKind.PUT else self.learner_present.clear)()

            def on_control(sample: zenoh.Sample) -> None:
                self.finished.set()
                self.stop.set()

            declared = [  # noqa: F841  (kept: a dropped declaration is undeclared)
                session.liveliness().declare_subscriber(keys.learner_alive, on_learner, history=True),
                session.declare_subscriber(keys.control, on_control),
            ]
            weights_sub = session.declare_subscriber(keys.weights, RingChannel(1))
            token = None
            while not self.stop.is_set():
                self.setup(self.register(session, keys))
                self.fetch_weights(session, keys)
                if token is None:
                    token = session.liveliness().declare_token(keys.actor_alive(self.name))
                self.learner_present.wait(5.0)
                try:
                    self.act(session, keys, weights_sub)
                except LearnerGone:
                    self.log(
                        f"actor {self.name}: the learner left at version {self.version}; waiting for it to come back"
                    )
            if self.finished.is_set():
                self.log(f"actor {self.name}: the learner ended the run; {self.frames:,} frames acted")
            return self.frames
        finally:
            self.stop.set()
            session.close()
            if self.recorder is not None:
                self.recorder.close(seconds=1.0)


def run_actor(
    connect: list[str],
    envs: int | None = None,
    mode: str | None = None,
    run: str | None = None,
    name: str | None = None,
    scene_dirs: list[str] = (),
    by_value: bool = False,
    zenoh_base: str | None = None,
    threads: int = 1,
    log: Callable[[str], None] = print,
) -> int:
    """Run one actor until the learner ends the run, SIGTERM or Ctrl-C; returns the frames it acted."""
    for endpoint in connect:
        check_endpoint(endpoint)
    if mode is not None and mode not in ACTOR_MODES:
        raise ValueError(f"--mode: expected one of {', '.join(ACTOR_MODES)}, got {mode!r}")
    torch.set_num_threads(max(1, threads))
    actor = Actor(connect, envs, mode, run, name, scene_dirs, by_value, zenoh_base, log)

    def on_signal(signum, frame):
        actor.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        return actor.run()
    except Stopped:
        return actor.frames
