"""A standalone actor: it steps N tasks in the vector env with batched inference and pushes gradients
(distributed A3C) or rollouts to the learner over Zenoh.

Its life, in a loop that survives learner restarts without being restarted itself:
connect (retrying with backoff) -> find the run -> register (the welcome gives config, scenes and tasks)
-> fetch the latest weights -> act, applying new weights as they arrive, until the learner goes away or
announces the end of the run. A learner that comes back is a new incarnation: the actor registers again,
takes its weights, and carries on from the episodes it was in.
"""

from __future__ import annotations

import collections
import itertools
import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import torch
import zenoh
from zenoh.handlers import RingChannel

from common.addresses import endpoint_host, endpoint_port, reachable
from common.dashboard.recorder import Recorder
from common.dashboard.telemetry import actor_recorder
from common.dashboard.trace import EnvTracer
from common.env.episodes import Episode
from common.env.vector import VectorNavigationEnv
from common.logs import configure_logging, one_line, reason, shown
from common.scenes.format import Scene, load_scene, scene_paths
from common.signals import print_stacks_on_signal, stop_on_sigterm_and_sigint
from common.training.config import GRADIENTS, ROLLOUTS, ActorSpec, deal_tasks
from common.training.hindsight import hindsight_goals
from common.training.rollout import RolloutCollector, compute_update
from common.training.state import build_agent, pick_device
from common.wire.identity import prove
from common.wire.keys import Keys, check_name
from common.wire.messages import (
    DashboardRef,
    Finished,
    Gradient,
    Hello,
    ModelSpec,
    ProtocolError,
    RolloutMessage,
    SceneRef,
    Stats,
    Weights,
    Welcome,
    decode_challenge,
    decode_finished,
    decode_weights,
    decode_welcome,
    encode_gradient,
    encode_hello,
    encode_rollout,
    encode_stats,
)
from common.wire.session import zenoh_config

STATS_SECONDS = 1.0
MAX_WAIT_FOR_WEIGHTS_SECONDS = 2.0
# Weights further ahead of the welcome's version than a learner could apply updates since are refused:
# adopted, a spoofed far-ahead version would make the actor ignore every real broadcast after it.
MAX_UPDATES_PER_SECOND = 10_000
IGNORED_LOGGED = 5  # of each kind; then every 1000th
BACKOFF_SECONDS = (0.2, 0.5, 1.0, 2.0, 5.0)
# failed handshakes in a row, each on a port that accepts TCP, before the actor names a cause: a learner
# still starting up on a busy machine has failed the first
HANDSHAKE_TRIES_BEFORE_A_CAUSE = 3
LOG = logging.getLogger("usfnav.actor")
T = TypeVar("T")


class LearnerGone(Exception):
    """The learner left (crash, restart or end of run): register again."""


class Stopped(Exception):
    """SIGTERM or Ctrl-C while the actor was still waiting for its learner."""


class Actor:
    def __init__(self, spec: ActorSpec):
        self.spec = spec
        self.name = check_name("actor", spec.name or f"{socket.gethostname()}-{os.getpid()}")
        self.run_name, self.mode, self.envs = spec.run, spec.mode, spec.envs
        self.stop = threading.Event()
        self.learner_present = threading.Event()
        self.finished = threading.Event()
        self.frames = 0
        self.bytes_sent = 0
        self.pending_episodes: list[Episode] = []
        self.pending_latencies: list[float] = []
        self.version = -1
        self.incarnation = ""
        self.beta = 0.0
        self.weights_published = 0.0
        self.pushed = 0  # updates sent to the current learner incarnation
        self.consumed = 0  # of those, how many the learner has taken off its queue (from the weights)
        self.welcome: Welcome | None = None
        self.welcomed_at = 0.0
        self.ignored: collections.Counter = collections.Counter()  # by kind: failed their checks, never fatal
        self.recorder: Recorder | None = None
        self.dashboard_url: str | None = None

    # --- connection ----------------------------------------------------------------------------
    def retry(self, attempt: Callable[[], T | None], waiting_for: str | Callable[[], str]) -> T:
        """`attempt()` until it returns something, backing off between tries and saying what it waits for
        (after the latest try, when a callable) now and then; Stopped on SIGTERM or Ctrl-C."""
        for tries in itertools.count():
            if self.stop.is_set():
                raise Stopped
            result = attempt()
            if result is not None:
                return result
            delay = BACKOFF_SECONDS[min(tries, len(BACKOFF_SECONDS) - 1)]
            if tries in (0, 3) or tries % 20 == 19:
                waiting = waiting_for() if callable(waiting_for) else waiting_for
                LOG.info(f"actor {self.name}: {waiting}; retrying every {delay:g} s")
            self.stop.wait(delay)
        raise AssertionError("unreachable")

    def open_session(self) -> zenoh.Session:
        listening: list[str] = []  # endpoints whose port accepts TCP, though Zenoh's handshake failed there
        refused = 0  # tries in a row that failed so on a port that accepts TCP

        def attempt() -> zenoh.Session | None:
            nonlocal refused
            try:
                return zenoh.open(zenoh_config("client", connect=self.spec.connect, base=self.spec.zenoh_config))
            except zenoh.ZError:
                ports = {e: endpoint_port(e) for e in self.spec.connect}
                listening[:] = [e for e, port in ports.items() if port and reachable(endpoint_host(e), port)]
                refused = refused + 1 if listening else 0
                return None

        def waiting_for() -> str:
            # Zenoh says "Timeout" alike for a refused certificate and for nobody there: a port that accepts
            # TCP tells the two apart. A learner still starting up (loading its scenes on a busy machine)
            # may accept TCP and complete no handshake within a try, so only failures that persist get a cause.
            if not listening:
                return f"no learner at {', '.join(self.spec.connect)}"
            if refused < HANDSHAKE_TRIES_BEFORE_A_CAUSE:
                return f"{', '.join(listening)} accepts connections; waiting for its Zenoh handshake"
            why = (
                "the learner refused this actor's certificate (one its CA did not sign?), or the learner's own "
                "does not name the host dialled (usfnav secure init --learner-host), or it does not speak TLS"
                if self.spec.identity
                else "a secure learner speaks tls/ only and admits only actors with a certificate its CA signed "
                "(usfnav actor --secure)"
            )
            return f"{', '.join(listening)} accepts connections, but the Zenoh handshake failed: {why}"

        return self.retry(attempt, waiting_for)

    def find_run(self, session: zenoh.Session) -> str:
        def attempt() -> str | None:
            replies = session.liveliness().get(Keys.any_learner(), timeout=2.0)
            runs = Keys.runs_from_learner_tokens([str(r.ok.key_expr) for r in replies if r.ok is not None])
            if len(runs) > 1:
                raise ValueError(f"several runs share this router ({', '.join(runs)}): pick one with --run")
            return runs[0] if runs else None

        hidden = ", or the learner's access control hides it from this certificate" if self.spec.identity else ""
        return self.retry(attempt, f"connected, but no learner has announced a run yet{hidden}")

    def register(self, session: zenoh.Session, keys: Keys) -> Welcome:
        """The learner's welcome. Mode and envs not given are the run's, which the learner fills in. With
        an identity, two hellos: the first asks for a nonce, the second proves the name by signing it. A
        reply that fails its checks is ignored (another learner version, or a stranger's reply); an error
        reply from the learner ends the actor with its reason."""

        def hello(proof: dict | None) -> Hello:
            return Hello(self.name, self.mode or "", self.envs or 0, socket.gethostname(), os.getpid(), proof)

        def ask(proof: dict | None, kind: str, decode: Callable[[bytes, str], T]) -> T | None:
            for reply in session.get(keys.hello, payload=encode_hello(keys.run, hello(proof)), timeout=5.0):
                if reply.ok is not None:
                    answer = self.received(kind, decode, reply.ok.payload.to_bytes(), keys.run)
                    if answer is not None:
                        return answer
                    continue
                why = one_line(reply.err.payload.to_bytes().decode(errors="replace"))
                if why != "Timeout":
                    raise ValueError(f"the learner refused this actor: {why}")
            return None

        def attempt() -> Welcome | None:
            if not self.spec.identity:
                return ask(None, "welcome", decode_welcome)
            nonce = ask({}, "challenge", decode_challenge)
            if nonce is None:
                return None
            return ask(prove(self.spec.identity, keys.run, self.name, nonce), "welcome", decode_welcome)

        welcome = self.retry(attempt, f"learner of run {keys.run} is not answering with a welcome it can use")
        self.welcomed_at = time.monotonic()
        self.pushed = 0  # the learner counts credit afresh from each registration
        return welcome

    def received(self, kind: str, decode: Callable[..., T], *args) -> T | None:
        """`decode(*args)`, or None once the message is counted and (at first) logged: nothing an actor
        receives can end it."""
        try:
            return decode(*args)
        except Exception as exc:
            self.ignored[kind] += 1
            ignored = self.ignored[kind]
            if ignored <= IGNORED_LOGGED or ignored % 1000 == 0:
                LOG.warning(f"actor {self.name}: ignored a {kind} message ({ignored} so far): {reason(exc)}")
            return None

    def fetch_weights(self, session: zenoh.Session, keys: Keys) -> None:
        def attempt() -> bool | None:
            for reply in session.get(keys.weights_query, timeout=10.0):
                if reply.ok is not None:
                    self.load_weights(reply.ok.payload.to_bytes(), keys)
            return True if self.incarnation == self.welcome.incarnation else None

        self.retry(attempt, "waiting for the learner's weights")

    # --- setting up from the welcome ------------------------------------------------------------
    def locate_scenes(self, listed: tuple[SceneRef, ...]) -> list[Scene]:
        """The learner's scenes, by content hash: at the learner's paths, or in --scenes directories."""
        found: dict[str, Scene] = {}
        wanted = {s.content_hash for s in listed}
        for entry in listed:
            if Path(entry.path).is_file():
                scene = load_scene(entry.path)
                found.setdefault(scene.content_hash, scene)
        for directory in self.spec.scene_dirs:
            if wanted <= set(found):
                break
            for path in scene_paths(directory):
                scene = load_scene(path)
                found.setdefault(scene.content_hash, scene)
        missing = [s.name for s in listed if s.content_hash not in found]
        if missing:
            raise ValueError(
                f"this host lacks the learner's scenes {', '.join(missing)} (same content); pass the folder that "
                "holds them with --scenes"
            )
        return [found[s.content_hash] for s in listed]

    def setup(self, welcome: Welcome) -> None:
        if self.welcome is not None:
            same_scenes = [s.content_hash for s in welcome.scenes] == [s.content_hash for s in self.welcome.scenes]
            if welcome.config.agent != self.welcome.config.agent or not same_scenes:
                raise ValueError(
                    "the learner came back with another agent or other scenes; start a new actor for the new run"
                )
            self.welcome = welcome
            self.join_dashboard(welcome.dashboard)
            return
        self.welcome = welcome
        self.config = config = welcome.config
        self.mode = self.mode or config.mode
        self.envs = self.envs or config.actor_envs
        self.scenes = self.locate_scenes(welcome.scenes)
        first = welcome.actor_index * self.envs  # its first task's place in the run's, which seeds its envs
        mine = deal_tasks(list(welcome.tasks), welcome.actor_index, self.envs)
        self.device = pick_device(config.device)
        self.net, tables = build_agent(config, self.scenes, self.device)
        self.model = ModelSpec(self.net)
        self.hindsight = hindsight_goals(self.scenes, config)
        if self.hindsight is not None and self.spec.by_value and self.mode == ROLLOUTS:
            raise ValueError("--by-value: the run relabels goals (goal_relabelling = true), which needs state ids")
        self.env = VectorNavigationEnv(
            self.scenes,
            mine,
            history=config.history,
            max_episode_steps=config.max_episode_steps,
            time_limit_terminal=config.time_limit_terminal,
            input_tables=tables,
            start_curriculum=config.start_curriculum,
        )
        self.collector = RolloutCollector(
            self.env,
            self.net,
            config,
            self.device,
            seed=config.seed * 1000 + 100 + first,
            on_episode=self._on_episode,
        )
        self.join_dashboard(welcome.dashboard)
        by_value = " (observations by value)" if self.spec.by_value and self.mode == ROLLOUTS else ""
        LOG.info(
            f"actor {self.name}: run {self.run_name}, {config.agent}, {self.envs} envs in {self.mode} mode{by_value}"
        )

    def join_dashboard(self, dashboard: DashboardRef | None) -> None:
        """Stream the traced environments to the learner's rerun server (again, if it moved)."""
        url = dashboard.url if dashboard and self.config.trace_envs else None
        if url == self.dashboard_url:
            return
        if self.recorder is not None:
            self.collector.on_step = None
            # a gone server's sink takes seconds to give up
            threading.Thread(target=self.recorder.close, daemon=True).start()
            self.recorder = None
        self.dashboard_url = url
        if url is not None:
            self.recorder = actor_recorder(url, dashboard.recording_id, self.spec.connect)
            if self.recorder is not None:
                self.collector.on_step = EnvTracer(
                    self.recorder, self.env, self.scenes, self.name, self.config.trace_envs, self.config.image_every
                ).step

    def _on_episode(self, episode: Episode) -> None:
        self.pending_episodes.append(episode)

    # --- weights -------------------------------------------------------------------------------------
    def load_weights(self, payload: bytes, keys: Keys) -> bool:
        weights = self.received("weights", self.checked_weights, payload, keys)
        if weights is None or weights.incarnation != self.welcome.incarnation:
            return False  # damaged, or from a learner that has since been replaced
        if weights.incarnation != self.incarnation:
            self.pushed = 0
        elif weights.version <= self.version:
            self.consumed = weights.consumed.get(self.name, 0)  # nothing new to load, but credit returned
            return False
        self.net.load_state_dict(weights.state)
        self.consumed = weights.consumed.get(self.name, 0)
        self.version, self.incarnation, self.beta = weights.version, weights.incarnation, weights.beta
        self.weights_published = weights.published
        return True

    def checked_weights(self, payload: bytes, keys: Keys) -> Weights:
        weights = decode_weights(payload, keys.run, self.model)
        if weights.incarnation == self.welcome.incarnation:
            self.check_plausible(weights.version)
        return weights

    def checked_finished(self, payload: bytes, keys: Keys) -> Finished:
        """The end of the run, from the learner this actor registered with, at a version it can have got to."""
        finished = decode_finished(payload, keys.run)
        welcome = self.welcome
        if welcome is None or finished.incarnation != welcome.incarnation:
            registered = welcome.incarnation if welcome else "none yet"
            raise ProtocolError(f"learner {shown(finished.incarnation)} is not the one registered with ({registered})")
        self.check_plausible(finished.version)
        return finished

    def check_plausible(self, version: int) -> None:
        """A version of the registered learner no further ahead of its welcome than it can have got since."""
        most = self.welcome.version + MAX_UPDATES_PER_SECOND * (time.monotonic() - self.welcomed_at + 1.0)
        if version > most:
            raise ProtocolError(f"version {version:,} is further ahead than the learner can have got")

    # --- acting --------------------------------------------------------------------------------------
    def act(self, session: zenoh.Session, keys: Keys, weights_sub: zenoh.Subscriber) -> None:
        update_key = keys.gradients(self.name) if self.mode == GRADIENTS else keys.rollouts(self.name)
        publisher = session.declare_publisher(update_key, congestion_control=zenoh.CongestionControl.BLOCK)
        stats_publisher = session.declare_publisher(keys.stats(self.name))
        last_stats, last_frames = time.perf_counter(), self.frames
        waiting_since = 0.0
        most = self.config.updates_in_flight(self.mode)
        try:
            while not self.stop.is_set():
                if not self.learner_present.is_set():
                    raise LearnerGone
                self.take_new_weights(weights_sub, keys, wait=self.pushed - self.consumed >= most)
                if self.pushed - self.consumed >= most:
                    # credit-based flow control: the learner is behind, so wait rather than grow the policy
                    # lag, but never forever (a broadcast can be dropped, and an idle learner publishes nothing)
                    waiting_since = waiting_since or time.perf_counter()
                    if time.perf_counter() - waiting_since < MAX_WAIT_FOR_WEIGHTS_SECONDS:
                        continue
                waiting_since = 0.0
                rollout = self.collector.collect(self.version)
                payload = self.encode_update(keys, rollout)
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

    def encode_update(self, keys: Keys, rollout) -> bytes:
        """What this actor pushes for one rollout: its gradients, or the rollout itself."""
        if self.mode == GRADIENTS:
            update = compute_update(
                self.net, rollout, self.collector.table, self.config, self.beta, hindsight=self.hindsight
            )
            named = {name: g for (name, _), g in zip(self.net.named_parameters(), update.grads) if g is not None}
            token = self.welcome.token
            gradient = Gradient(
                self.name, self.incarnation, self.version, update.frames, update.kl, update.losses, named, token
            )
            return encode_gradient(keys.run, gradient, self.config.wire_precision)
        if self.spec.by_value:
            rollout = rollout.by_value(self.env.feature_table)
        return encode_rollout(keys.run, RolloutMessage(self.name, self.incarnation, rollout, self.welcome.token))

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
        stats = Stats(
            self.name,
            self.frames,
            float(fps),
            self.bytes_sent,
            max(self.version, 0),
            tuple(episodes),
            tuple(latencies),
            self.welcome.token,
        )
        publisher.put(encode_stats(keys.run, stats))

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
                if self.received("control", self.checked_finished, sample.payload.to_bytes(), keys) is not None:
                    self.finished.set()
                    self.stop.set()

            declared = [  # noqa: F841  (kept: a dropped declaration is undeclared)
                session.liveliness().declare_subscriber(keys.learner_alive, on_learner, history=True),
                session.declare_subscriber(keys.control, on_control),
            ]
            weights_sub = session.declare_subscriber(keys.weights, RingChannel(1))
            token = None
            try:
                while not self.stop.is_set():
                    self.setup(self.register(session, keys))
                    self.fetch_weights(session, keys)
                    if token is None:
                        token = session.liveliness().declare_token(keys.actor_alive(self.name))
                    self.learner_present.wait(5.0)
                    try:
                        self.act(session, keys, weights_sub)
                    except LearnerGone:
                        version = self.version
                        LOG.info(
                            f"actor {self.name}: the learner left at version {version}; waiting for it to come back"
                        )
            except Stopped:
                pass
            if self.finished.is_set():
                LOG.info(f"actor {self.name}: the learner ended the run; {self.frames:,} frames acted")
            return self.frames
        finally:
            self.stop.set()
            session.close()
            if self.recorder is not None:
                self.recorder.close(seconds=1.0)


def run_actor(spec: ActorSpec) -> int:
    """Run one actor until the learner ends the run, SIGTERM or Ctrl-C; returns the frames it acted. The
    entry point of an actor process, in `usfnav actor` and in the processes `usfnav launch` spawns."""
    configure_logging()
    print_stacks_on_signal()
    torch.set_num_threads(max(1, spec.threads))
    actor = Actor(spec)

    stop_on_sigterm_and_sigint(lambda name: actor.stop.set())
    try:
        return actor.run()
    except Stopped:
        return actor.frames
