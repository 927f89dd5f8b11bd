"""A run's telemetry: what the trainer or learner logs, and how actors join its recording.

The learner (or the in-process trainer) owns the recording: it saves `dashboard.rrd` in the run folder
and hosts a rerun gRPC server that viewers and actors connect to, on the interface it was told to use
(loopback by default). Every process logs with the same application and recording id, so rerun merges
them into one recording. The same scalars go to `metrics.jsonl` for scripts and `usfnav plot`.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import threading
from collections.abc import Sequence
from pathlib import Path

import rerun as rr

from common.addresses import endpoint_host, grpc_url, port_or_free, reachable, url_address
from common.dashboard.layout import CURVES, FLEET_EVENTS, curve_entity, dashboard_blueprint
from common.dashboard.recorder import APP_ID, Recorder
from common.dashboard.scene_map import EPISODE_COLOURS, SceneMap
from common.dashboard.viewer import RecordingSaver
from common.env.episodes import Episode
from common.logs import reason
from common.run_folder import RunFolder, utc_now, write_json_atomically
from common.scenes.format import Scene

LOG = logging.getLogger("usfnav.dashboard")
# trajectory panels in the layout: more make the viewer unreadable, and each hello re-sends the whole layout, so
# a flood of hellos under new names would cost the learner time and memory without bound
MAX_VIEWS = 32


class RunTelemetry:
    """The trainer's side: scene maps, per-goal curves, learner scalars, the fleet, metrics.jsonl."""

    def __init__(
        self,
        scenes: Sequence[Scene],
        tasks: Sequence[tuple[int, int]],
        out: Path,
        run: str,
        *,
        enabled: bool = True,
        port: int = 0,
        memory_limit: str = "512MiB",
        bottleneck: bool = False,
        serve_on: str | None = "127.0.0.1",
        save_remote: bool = False,
    ):
        """`enabled`: log to rerun at all (metrics.jsonl is always written). `port`: the rerun gRPC server's
        (0 or a taken one: a free one), on the interface `serve_on` (None: no server). `memory_limit`: what
        the server keeps for late viewers. `bottleneck`: show the variational bottleneck's beta and KL.
        `save_remote`: the recording also receives other processes' streams (the actors'), so a saver
        process writes the file."""
        folder = RunFolder(out)
        self.scenes = [s.name for s in scenes]
        self.bottleneck = bottleneck
        self.views: list[str] = []
        self.server_file: Path | None = None  # dashboard.json, which close() marks as ended
        self.server_info: dict = {}
        self.url: str | None = None
        self.saver: RecordingSaver | None = None
        self.recording_id = folder.recording_id(run)
        stream = None
        if enabled:
            stream = rr.RecordingStream(APP_ID, recording_id=self.recording_id)
            self.recording = folder.new_recording()
            sinks = [] if save_remote else [rr.FileSink(str(self.recording))]
            if serve_on is not None or save_remote:
                serve_on = serve_on or "127.0.0.1"
                bound = port_or_free(serve_on, port)
                if port and bound != port:
                    LOG.warning(f"dashboard: port {port} is taken on {serve_on}; serving on {bound}")
                sinks.append(rr.GrpcServerSink(bind_ip=serve_on, port=bound, server_memory_limit=memory_limit))
                self.url = grpc_url(serve_on, bound)
            stream.set_sinks(*sinks, default_blueprint=self.blueprint())
            if save_remote:
                self.saver = RecordingSaver(
                    grpc_url("127.0.0.1" if serve_on in ("0.0.0.0", "::") else serve_on, bound), self.recording
                )
            server = {
                "url": self.url,
                "recording_id": self.recording_id,
                "pid": os.getpid(),
                "recording": str(self.recording),
            }
            write_json_atomically(folder.dashboard_server, server)
            self.server_file, self.server_info = folder.dashboard_server, server
        self.recorder = Recorder(stream, folder.metrics)
        self.pending: list[tuple[str, Episode, dict]] = []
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
        return dashboard_blueprint(self.scenes, self.views, self.bottleneck)

    def add_views(self, views: Sequence[str]) -> None:
        """New traced environments: show their panels (the blueprint is sent again), up to MAX_VIEWS. The rest are
        still recorded, under their entity paths; only the layout leaves them out."""
        new = [v for v in views if v not in self.views][: MAX_VIEWS - len(self.views)]
        if new:
            self.views.extend(new)
            blueprint = self.blueprint()
            self.recorder.call(lambda stream: stream.send_blueprint(blueprint, make_active=True, make_default=True))

    def episode(self, scene: str, episode: Episode, times: dict) -> None:
        """Kept until the next `flush`: workers call this for every finished episode."""
        with self.pending_lock:
            self.pending.append((scene, episode, times))

    def flush(self) -> None:
        """The episodes finished since the last flush, as one send_columns per curve and goal."""
        with self.pending_lock:
            pending, self.pending = self.pending, []
        if not pending:
            return
        by_goal = collections.defaultdict(list)
        for scene, episode, times in pending:
            by_goal[(scene, episode.goal)].append((episode, times))
        for (scene, goal), group in by_goal.items():
            times = {name: [t[name] for _, t in group] for name in group[0][1]}
            for curve in ("length", "reward", "max_value"):
                self.recorder.columns(curve_entity(curve, scene, goal), times, [getattr(e, curve) for e, _ in group])
            self.recorder.columns(
                f"{curve_entity('length', scene, goal)}/optimal", times, [e.shortest for e, _ in group]
            )
        self.recorder.rows(
            [
                {"kind": "episode", **times, **dataclasses.asdict(episode), "scene": scene}
                for scene, episode, times in pending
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
        if self.server_file is not None:  # `usfnav dashboard` then opens the recording, not a server that is gone
            try:
                write_json_atomically(
                    self.server_file, {**self.server_info, "url": None, "pid": None, "ended": utc_now()}
                )
            except OSError as exc:
                LOG.warning(f"dashboard: {self.server_file} not marked as ended: {reason(exc)}")
        problems = self.recorder.problems()
        return f"dashboard: {problems}" if problems else None


def actor_recorder(url: str, run_recording_id: str, connect: Sequence[str]) -> Recorder | None:
    """A recorder that streams to the learner's rerun server, or None (with one line saying why) when
    that server cannot be reached from this host: a sink that cannot connect would only cost time."""
    host, port = url_address(url)
    if host in ("0.0.0.0", "::"):  # the learner serves on every interface: use the address we reached it by
        host = endpoint_host(connect[0])
        url = grpc_url(host, port)
    if not reachable(host, port):
        LOG.warning(
            f"dashboard: the learner's rerun server {url} cannot be reached from here; this actor logs no "
            "trajectories (set the learner's dashboard interface with its --listen)"
        )
        return None
    stream = rr.RecordingStream(APP_ID, recording_id=run_recording_id)
    stream.set_sinks(rr.GrpcSink(url))
    return Recorder(stream)
