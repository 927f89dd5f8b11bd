"""A run's telemetry: what the trainer or learner logs, and how actors join its recording.

The learner (or the in-process trainer) owns the recording: it saves `dashboard.rrd` in the run folder
and hosts a rerun gRPC server that viewers and actors connect to, on the interface it was told to use
(loopback by default). Every process logs with the same application and recording id, so rerun merges
them into one recording. The same scalars go to `metrics.jsonl` for scripts and `usfnav plot`.
"""

from __future__ import annotations

import collections
import hashlib
import json
import os
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import rerun as rr

from common.dashboard.layout import CURVES, FLEET_EVENTS, curve_entity, dashboard_blueprint
from common.dashboard.recorder import APP_ID, Recorder, grpc_url, port_or_free, reachable, url_address
from common.dashboard.scene_map import EPISODE_COLOURS, SceneMap
from common.dashboard.viewer import RecordingSaver
from common.scenes.format import Scene
from common.training.config import TrainConfig
from common.wire.session import endpoint_host

METRICS_FILE = "metrics.jsonl"
RECORDING_FILE = "dashboard.rrd"
SERVER_FILE = "dashboard.json"  # where a live run's rerun server is, for `usfnav dashboard --run`


def recording_id(run: str, out: Path) -> str:
    """The same for every process of a run, and across --resume; different for runs in other folders."""
    return f"{run}-{hashlib.sha1(str(Path(out).resolve()).encode()).hexdigest()[:8]}"


def recording_files(out: Path) -> list[Path]:
    """The run's recordings: dashboard.rrd, then one more per --resume."""
    return sorted(Path(out).glob("dashboard*.rrd"), key=lambda p: (len(p.name), p.name))


def _new_recording_path(out: Path) -> Path:
    path, k = out / RECORDING_FILE, 1
    while path.exists():
        path, k = out / f"dashboard-{k}.rrd", k + 1
    return path


class RunTelemetry:
    """The trainer's side: scene maps, per-goal curves, learner scalars, the fleet, metrics.jsonl."""

    def __init__(
        self,
        config: TrainConfig,
        scenes: Sequence[Scene],
        tasks: Sequence[tuple[int, int]],
        out: Path,
        run: str,
        serve_on: str | None = "127.0.0.1",
        save_remote: bool = False,
        log: Callable[[str], None] = print,
    ):
        """`serve_on`: the interface of the rerun gRPC server (None: none). `save_remote`: the recording
        also receives other processes' streams (the actors'), so a saver process writes the file."""
        self.scenes = [s.name for s in scenes]
        self.vusfa = config.agent == "vusfa"
        self.views: list[str] = []
        self.url: str | None = None
        self.saver: RecordingSaver | None = None
        self.recording_id = recording_id(run, out)
        stream = None
        if config.dashboard:
            stream = rr.RecordingStream(APP_ID, recording_id=self.recording_id)
            self.recording = _new_recording_path(out)
            sinks = [] if save_remote else [rr.FileSink(str(self.recording))]
            if serve_on is not None or save_remote:
                serve_on = serve_on or "127.0.0.1"
                port = port_or_free(serve_on, config.dashboard_port)
                if config.dashboard_port and port != config.dashboard_port:
                    log(f"dashboard: port {config.dashboard_port} is taken on {serve_on}; serving on {port}")
                sinks.append(
                    rr.GrpcServerSink(bind_ip=serve_on, port=port, server_memory_limit=config.dashboard_memory)
                )
                self.url = grpc_url(serve_on, port)
            stream.set_sinks(*sinks, default_blueprint=self.blueprint())
            if save_remote:
                self.saver = RecordingSaver(
                    grpc_url("127.0.0.1" if serve_on in ("0.0.0.0", "::") else serve_on, port), self.recording
                )
            partial = out / f"{SERVER_FILE}.partial"
            partial.write_text(
                json.dumps(
                    {
                        "url": self.url,
                        "recording_id": self.recording_id,
                        "pid": os.getpid(),
                        "recording": str(self.recording),
                    },
                    indent=2,
                )
            )
            os.replace(partial, out / SERVER_FILE)
        self.recorder = Recorder(stream, out / METRICS_FILE)
        self.pending: list[tuple] = []
        self.pending_lock = threading.Lock()
        goals: dict[int, list[int]] = {}
        for s, g in tasks:
            goals.setdefault(s, []).append(g)
        for index, scene in enumerate(scenes):
            SceneMap(scene).log(self.recorder, f"/map/{scene.name}", sorted(set(goals.get(index, []))))
            for k, goal in enumerate(sorted(set(goals.get(index, [])))):
                self._style_goal(scene.name, goal, k)
        self.recorder.log(FLEET_EVENTS, rr.TextLog("run started", level=rr.TextLogLevel.INFO), {"frames": 0})

    def _style_goal(self, scene: str, goal: int, k: int) -> None:
        """One colour per goal across its curves; its optimal length as a thin line of the same colour."""
        colour = EPISODE_COLOURS[k % len(EPISODE_COLOURS)]
        for curve in CURVES:
            self.recorder.log(
                curve_entity(curve, scene, goal),
                rr.SeriesLines(colors=[colour], names=[f"goal {goal}"], widths=[2.0]),
                static=True,
            )
        self.recorder.log(
            f"{curve_entity('length', scene, goal)}/optimal",
            rr.SeriesLines(colors=[colour], names=[f"goal {goal} optimal"], widths=[0.75]),
            static=True,
        )

    def blueprint(self):
        return dashboard_blueprint(self.scenes, self.views, self.vusfa)

    def add_views(self, views: Sequence[str]) -> None:
        """New traced environments: show their panels (the blueprint is sent again)."""
        new = [v for v in views if v not in self.views]
        if new:
            self.views.extend(new)
            blueprint = self.blueprint()
            self.recorder.call(lambda stream: stream.send_blueprint(blueprint, make_active=True, make_default=True))

    def episode(
        self, scene: str, goal: int, length: int, shortest: int, reward: float, max_value: float, times: dict
    ) -> None:
        """Kept until the next `flush`: workers call this for every finished episode."""
        with self.pending_lock:
            self.pending.append((scene, goal, length, shortest, reward, max_value, times))

    def flush(self) -> None:
        """The episodes finished since the last flush, as one send_columns per curve and goal."""
        with self.pending_lock:
            pending, self.pending = self.pending, []
        if not pending:
            return
        by_goal = collections.defaultdict(list)
        for episode in pending:
            by_goal[episode[:2]].append(episode)
        for (scene, goal), episodes in by_goal.items():
            times = {name: [e[6][name] for e in episodes] for name in episodes[0][6]}
            for column, curve in ((2, "length"), (4, "reward"), (5, "max_value")):
                self.recorder.columns(curve_entity(curve, scene, goal), times, [e[column] for e in episodes])
            self.recorder.columns(f"{curve_entity('length', scene, goal)}/optimal", times, [e[3] for e in episodes])
        self.recorder.rows(
            [
                {
                    "kind": "episode",
                    **e[6],
                    "scene": e[0],
                    "goal": e[1],
                    "length": e[2],
                    "shortest": e[3],
                    "reward": e[4],
                    "max_value": e[5],
                }
                for e in pending
            ]
        )

    def scalars(self, values: dict[str, float | None], times: dict) -> None:
        """Learner scalars by their path under /learner, such as `loss/policy`."""
        self.recorder.scalars("/learner", values, times, kind="learner")

    def fleet(self, alive: int, actors: dict[str, dict], times: dict) -> None:
        def build():
            out = [("/fleet/actors_alive", rr.Scalars(alive))]
            for name, a in actors.items():
                out += [
                    (f"/fleet/frames_per_second/{name}", rr.Scalars(a["frames_per_second"])),
                    (f"/fleet/last_seen_seconds/{name}", rr.Scalars(a["last_seen_seconds"])),
                ]
            return out

        self.recorder.log("/fleet", build, times)
        self.recorder.row({"kind": "fleet", **times, "alive": alive, "actors": actors})

    def event(self, text: str, times: dict, level: str = "INFO") -> None:
        self.recorder.log(FLEET_EVENTS, rr.TextLog(text, level=level), times)
        self.recorder.row({"kind": "event", **times, "text": text, "level": level})

    def close(self) -> str | None:
        """Flush the recording and finish the file; later calls do nothing. Returns what went wrong
        while logging, if anything, for the run's log."""
        if self.recorder.closed:
            return None
        self.flush()
        self.recorder.close()
        if self.saver is not None:
            self.saver.finish()
        problems = self.recorder.problems()
        return f"dashboard: {problems}" if problems else None


def actor_recorder(
    url: str, run_recording_id: str, connect: Sequence[str], log: Callable[[str], None]
) -> Recorder | None:
    """A recorder that streams to the learner's rerun server, or None (with one line saying why) when
    that server cannot be reached from this host: a sink that cannot connect would only cost time."""
    host, port = url_address(url)
    if host in ("0.0.0.0", "::"):  # the learner serves on every interface: use the address we reached it by
        host = endpoint_host(connect[0])
        url = grpc_url(host, port)
    if not reachable(host, port):
        log(
            f"dashboard: the learner's rerun server {url} cannot be reached from here; this actor logs no "
            "trajectories (set the learner's dashboard interface with its --listen)"
        )
        return None
    stream = rr.RecordingStream(APP_ID, recording_id=run_recording_id)
    stream.set_sinks(rr.GrpcSink(url))
    return Recorder(stream)
