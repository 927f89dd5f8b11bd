"""The rerun dashboard: one recording per run, read back from the run folder; JSONL scalars and plots;
the viewer command; logging that never holds up training; and the status lines' progress and ETA."""

from __future__ import annotations

import collections
import json
import math
import signal
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from common.addresses import grpc_url, port_or_free
from common.dashboard.plot import curves_figure, metrics_rows, plot_run, training_seconds
from common.dashboard.recorder import Recorder
from common.dashboard.scene_map import FREE, OBSTACLE, OUTSIDE, SceneMap
from common.dashboard.telemetry import actor_recorder
from common.scenes.format import load_scene
from common.training.config import load_config
from common.training.state import TrainingState, budget_shares, duration_text, eta_text, recent_frame_rate
from tests.service import output, safety, wait_for

# one launch (the module's fixture) serves every test
pytestmark = pytest.mark.xdist_group("dashboard")

LAUNCH = (
    "--dashboard",
    "--actors",
    "2",
    "--envs",
    "8",
    "--set",
    "history=1",
    "--set",
    "dashboard_port=0",
    "--set",
    "trace_envs=2",
    "--set",
    "image_every=5",
    "--set",
    "status_seconds=5",
)


def recording_rows(path: Path) -> dict[str, list[dict]]:
    """entity -> rows (column name -> value), time columns as int64. A logged row's components may
    sit in several chunks, so rows are joined on rerun's row id, and come in the order they were logged."""
    rows: dict[str, dict[bytes, dict]] = collections.defaultdict(dict)
    for chunk in RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        columns = {}
        for name in batch.schema.names:
            column = batch.column(name)
            columns[name] = (
                column.cast("int64").to_pylist() if str(column.type).startswith("timestamp") else column.to_pylist()
            )
        for i, row_id in enumerate(columns["rerun.controls.RowId"]):
            rows[chunk.entity_path].setdefault(row_id, {}).update({name: values[i] for name, values in columns.items()})
    return {entity: [by_id[k] for k in sorted(by_id)] for entity, by_id in rows.items()}


def series(rows: dict[str, list[dict]], entity: str) -> list[float]:
    """The scalar values logged to an entity (leaving out its static series style)."""
    return [r["Scalars:scalars"][0] for r in rows.get(entity, []) if "Scalars:scalars" in r]


def replay(scene, start: int, actions: list[int]) -> list[int]:
    """The states an env visits from `start` under `actions`, straight from the scene's graph."""
    states = [start]
    for action in actions:
        nxt = int(scene.graph[states[-1], action])
        states.append(nxt if nxt >= 0 else states[-1])
    return states


@pytest.fixture(scope="module")
def launched_run(tiny_dir, tmp_path_factory):
    from tests.service import Processes

    folder = tmp_path_factory.mktemp("dashboard")
    processes = Processes(folder)
    try:
        launch = processes.start(
            "launch", "launch", "--scenes", str(tiny_dir), "--out", str(folder / "run"), "--frames", "25000", *LAUNCH
        )
        # the web viewer that launch opens answers while the run goes on
        address = wait_for(lambda: viewer_address(output(launch)), 10, "launch to open the web viewer")
        page = wait_for(lambda: _get(address) or launch.poll() is not None, 1, "the web viewer to answer")
        assert launch.wait(timeout=safety(30)) == 0, output(launch)[-3000:]  # 25,000 frames: about 30 s
    finally:
        processes.close()
    return folder / "run", output(launch), page


def viewer_address(log: str) -> str | None:
    return log.split("dashboard: web viewer at ")[1].split()[0] if "dashboard: web viewer at " in log else None


def test_recording_of_a_launch_holds_trajectories_curves_and_fleet(launched_run, tiny_path):
    run, log, _ = launched_run
    scene = load_scene(tiny_path)
    to_map = SceneMap(scene).to_map
    reader = RrdReader(str(run / "dashboard.rrd"))
    assert len(reader.recordings()) == 1, "learner and actors must share one recording"
    reader.store()  # the file was finished: it has its footer
    rows = recording_rows(run / "dashboard.rrd")

    # every finished episode of every traced env: its points are the locations of the states the env
    # visited, and replaying its actions through the scene's graph visits exactly those states
    episodes = {entity: r for entity, r in rows.items() if "/agents/" in entity and "/episode/" in entity}
    traced = {entity.split("/episode/")[0] for entity in episodes}
    assert traced == {f"/map/{scene.name}/agents/actor-{a}/env{e}" for a in (0, 1) for e in (0, 1)}
    checked = 0
    for entity_rows in episodes.values():
        for row in entity_rows:
            states, actions, goal = row["states"], row["actions"], row["goal"][0]
            (strip,) = row["LineStrips2D:strips"]
            np.testing.assert_allclose(np.array(strip), to_map(scene.location[states]), atol=1e-6)
            assert replay(scene, states[0], actions) == states
            assert states[-1] == goal and goal not in states[:-1]
            checked += 1
    assert checked >= 8
    for entity in traced:  # the live tail and heading of the running episode stay on visited cells
        for row in rows[f"{entity}/current"][-20:]:
            (tail,) = row["LineStrips2D:strips"]
            cells = {tuple(p) for p in np.round(to_map(scene.location), 4).tolist()}
            assert {tuple(p) for p in np.round(tail, 4).tolist()} <= cells
        assert rows[f"{entity}/heading"]
    assert rows["/view/actor-0/env0/goal"] and rows["/view/actor-1/env1/observation"]

    # an episode-length series, with the optimal length beside it, for each training goal
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    for goal in scene.training_goals:
        logged = [m for m in metrics if m["kind"] == "episode" and m["goal"] == goal]
        assert logged, f"no episode of goal {goal} finished"
        assert sorted(series(rows, f"/curves/length/{scene.name}/goal_{goal}")) == sorted(m["length"] for m in logged)
        assert sorted(series(rows, f"/curves/length/{scene.name}/goal_{goal}/optimal")) == sorted(
            m["shortest"] for m in logged
        )
        assert (
            len(series(rows, f"/curves/reward/{scene.name}/goal_{goal}"))
            == len(series(rows, f"/curves/max_value/{scene.name}/goal_{goal}"))
            == len(logged)
        )
    # the fleet: both actors' frames/s and last-seen times, the alive count, the joins
    for actor in ("actor-0", "actor-1"):
        assert max(series(rows, f"/fleet/frames_per_second/{actor}")) > 0 and series(
            rows, f"/fleet/last_seen_seconds/{actor}"
        )
    assert max(series(rows, "/fleet/actors_alive")) == 2
    events = [r["TextLog:text"][0] for r in rows["/fleet/events"]]
    assert any("actor-0 joined" in e for e in events) and any("actor-1 joined" in e for e in events)
    for curve in (
        "loss/policy",
        "entropy",
        "throughput/frames_per_second",
        "policy_lag/mean",
        "dropped/stale",
        "throughput/bytes_per_second",
    ):
        assert series(rows, f"/learner/{curve}"), curve
    assert {m["kind"] for m in metrics} >= {"episode", "learner", "fleet", "event"}


def test_launch_dashboard_serves_the_web_viewer_and_closes_it_at_the_end(launched_run):
    _, log, page = launched_run
    address = viewer_address(log)
    assert address.startswith("http://127.0.0.1:") and "?url=rerun%2Bhttp" in address
    assert page is not True and b"rerun" in page.lower(), "the web viewer did not answer while the run went on"
    assert _get(address) is None, "launch must close the web viewer it opened"
    assert "reopen it with usfnav dashboard " in log


def test_plot_draws_the_runs_curves(launched_run, tmp_path):
    run, _, _ = launched_run
    png = plot_run(run, tmp_path / "curves.png", window=5)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def horizontal_lines(ax) -> dict[str, float]:
    """label -> y of the axes' horizontal lines (two points at one height)."""
    return {
        line.get_label(): float(line.get_ydata()[0])
        for line in ax.get_lines()
        if len(line.get_ydata()) == 2 and line.get_ydata()[0] == line.get_ydata()[1]
    }


def test_plot_against_minutes_names_agent_and_run_and_draws_the_convergence_line(launched_run, tmp_path):
    from deploy.cli import main

    run, _, _ = launched_run
    out = tmp_path / "minutes.png"
    assert main(["plot", str(run), "--x", "minutes", "--out", str(out), "--smooth", "5"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000

    agent = load_config(run / "config.toml").agent
    figure = curves_figure(run, window=5, x="minutes")
    try:
        assert f"run {run.name}, agent {agent}:" in figure.get_suptitle()
        ratio_axis, bottom = figure.axes[1], figure.axes[-1]
        assert bottom.get_xlabel() == "minutes of training"
        # the launch set no target_ratio: the line is at 1.5x, the convergence criterion, and says so
        assert horizontal_lines(ratio_axis) == {"1.5x: the convergence criterion": 1.5}
        walls = [row["wall"] for row in metrics_rows(run)]
        latest = max(x for line in bottom.get_lines() for x in line.get_xdata())
        assert 0 < latest <= (max(walls) - min(walls)) / 60 + 1e-9  # minutes since the run's first row
    finally:
        figure.clear()


def test_plot_of_a_resumed_run_joins_its_segments_and_draws_its_target_ratio(tmp_path):
    """A run trained 10 s, stopped, and was resumed 20 minutes later for 5 s more: minutes of training run on
    from 10 s, and the target line is the run's own target_ratio."""
    run = tmp_path / "resumed"
    run.mkdir()
    (run / "config.toml").write_text(load_config(None, {"agent": "sfdp", "target_ratio": 2.0}).to_toml())
    rows = []
    for segment_start, seconds, first_frames in ((1_000.0, 10, 0), (2_200.0, 5, 8_000)):
        for t in range(seconds + 1):
            times = {"frames": first_frames + 1_000 * t, "version": t, "wall": segment_start + t}
            rows.append({"kind": "learner", **times, "throughput/frames_per_second": 1_000.0})
            rows.append(
                {"kind": "episode", **times, "scene": "kitchen", "goal": 3, "length": 8, "shortest": 4}
                | {"reward": 0.5, "max_value": 0.4, "curriculum": False}
            )
    (run / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))

    assert training_seconds(metrics_rows(run))[-1] == 15.0
    figure = curves_figure(run, window=3, x="minutes")
    try:
        assert "run resumed, agent sfdp:" in figure.get_suptitle()
        (curve, optimal) = figure.axes[0].get_lines()
        np.testing.assert_allclose(curve.get_xdata() * 60, [*range(11), *range(10, 16)])
        assert horizontal_lines(figure.axes[1]) == {"target_ratio 2x": 2.0}
    finally:
        figure.clear()


def test_status_line_shows_the_share_of_the_budget_and_an_eta(tiny_path, tmp_path):
    state = TrainingState(
        load_config(None, {"history": 1, "frames": 10_000_000}), [load_scene(tiny_path)], [], tmp_path
    )
    state.frames = 2_500_000
    line = state.status_line(9_000.0, elapsed=120.0, recent_fps=10_000.0)
    assert line.startswith("frames 2,500,000/10,000,000 (25.0%) | 9,000 frames/s | eta 12m30s |")
    assert "\n" not in line and "time " not in line  # no time limit set: no share of one
    assert "eta" not in state.status_line(9_000.0, elapsed=120.0)  # the line at the end of the run


def test_eta_is_the_sooner_of_frame_budget_and_time_limit_and_copes_with_no_rate():
    assert budget_shares(2_500_000, 10_000_000, 600.0, 30.0) == [
        "frames 2,500,000/10,000,000 (25.0%)",
        "time 10m/30m (33.3%)",
    ]
    assert eta_text(2_500_000, 10_000_000, 600.0, 0.0, 10_000.0) == "eta 12m30s"
    assert eta_text(2_500_000, 10_000_000, 600.0, 30.0, 10_000.0) == "eta 12m30s"  # the budget comes first
    assert eta_text(2_500_000, 10_000_000, 600.0, 15.0, 10_000.0) == "eta 5m (time limit)"
    assert eta_text(2_500_000, 10_000_000, 600.0, 0.0, 0.0) == "eta -"
    assert eta_text(2_500_000, 10_000_000, 600.0, 0.0, math.nan) == "eta -"
    assert eta_text(2_500_000, 10_000_000, 600.0, 15.0, 0.0) == "eta 5m (time limit)"  # the limit ends it anyway
    assert eta_text(10_000_512, 10_000_000, 600.0, 0.0, 10_000.0) == "eta 0s"
    assert [duration_text(s) for s in (0.4, 45, 59.6, 750, 3599.6, 3600, 11_100, 360_000)] == [
        "0s", "45s", "1m", "12m30s", "1h", "1h", "3h05m", "100h"
    ]  # fmt: skip


def test_eta_rate_is_over_the_last_minute_not_the_whole_run():
    """A resumed run starts at 5,000,000 frames and a warm-up at 100 frames/s: a minute later the rate is the
    steady one, 10,000 frames/s."""
    samples = [(0.0, 5_000_000)]
    frames = 5_000_000
    for t in range(5, 300, 5):
        frames += 500 if t <= 30 else 50_000
        rate = recent_frame_rate(samples, float(t), frames)
    assert rate == 10_000.0 and len(samples) <= 14
    assert recent_frame_rate([(7.0, 10)], 7.0, 10) == 0.0  # no time has passed: no rate, not a division by 0


def test_launch_status_lines_show_progress_and_eta(launched_run):
    _, log, _ = launched_run
    lines = [line for line in log.splitlines() if "/25,000 (" in line and " frames/s" in line]
    assert lines, log[-3000:]
    assert any(" | eta " in line and "actors " in line for line in lines), lines  # the learner's own parts too


def test_plot_and_dashboard_name_what_is_missing(tmp_path):
    from deploy.cli import main

    assert main(["plot", str(tmp_path)]) == 2
    assert main(["dashboard", str(tmp_path)]) == 2
    assert main(["dashboard", "--connect", "rerun+http://nowhere"]) == 2


def test_dashboard_serves_a_finished_run_on_loopback(launched_run, tmp_path):
    from tests.service import Processes, alive, child_pids

    run, _, _ = launched_run
    processes = Processes(tmp_path)
    try:
        # Ctrl-C, and a service manager's SIGTERM: either ends the rerun viewer process it started too
        for stop in (signal.SIGINT, signal.SIGTERM):
            port = port_or_free("127.0.0.1", 0)
            viewer = processes.start(f"dashboard-{stop.name}", "dashboard", str(run), "--web", "--web-port", str(port))
            address = wait_for(
                lambda viewer=viewer: (
                    "web viewer at" in output(viewer) and output(viewer).split("web viewer at ")[1].split()[0]
                ),
                3,
                "the viewer's address",
            )
            assert address.startswith(f"http://127.0.0.1:{port}/")
            page = wait_for(lambda address=address: _get(address), 3, "the web viewer to answer")
            assert b"rerun" in page.lower()
            rerun_viewers = child_pids(viewer.pid)
            assert rerun_viewers
            viewer.send_signal(stop)
            assert viewer.wait(timeout=safety(1)) == 0  # ends its viewer child, then itself
            assert not [pid for pid in rerun_viewers if alive(pid)], stop.name
    finally:
        processes.close()


def _get(url: str) -> bytes | None:
    try:
        with urllib.request.urlopen(url, timeout=2) as response:  # one request's window; callers ask again
            return response.read()
    except OSError:
        return None


class ThreadsOfCalls:
    """A rerun stream that notes which thread made each of its calls."""

    def __init__(self, stream):
        self.stream, self.threads = stream, collections.Counter()

    def __getattr__(self, name):
        method = getattr(self.stream, name)

        def noted(*args, **kwargs):
            self.threads[threading.current_thread().name] += 1
            return method(*args, **kwargs)

        return noted


def test_logging_never_waits_for_an_unreachable_server():
    """A sink that cannot connect makes each rerun call slow (about 300 us, against 40): the training loop must
    never make one. Every call on the stream comes from the recorder's own thread, and closing gives up on the
    unreachable server instead of hanging."""
    import rerun as rr

    dead = grpc_url("127.0.0.1", port_or_free("127.0.0.1", 0))
    assert actor_recorder(dead, "r", ["tcp/127.0.0.1:1"]) is None
    stream = rr.RecordingStream("usfnav", recording_id="unreachable")
    stream.set_sinks(rr.GrpcSink(dead))
    noted = ThreadsOfCalls(stream)
    recorder = Recorder(noted)
    for i in range(5000):  # archetypes built lazily, in the logging thread, as the telemetry does
        recorder.log("/x", lambda i=i: rr.Scalars(float(i)), {"frames": i})
    closing = threading.Thread(target=recorder.close, kwargs={"seconds": 1.0}, name="closing")
    closing.start()
    closing.join(timeout=safety(1))  # close gives the queue 1 s, then drops what the server never took
    assert not closing.is_alive(), "closing waited for a server that is not there"
    # the training loop's thread made none; close made its flush and disconnect, once the queue was done
    assert set(noted.threads) == {"recorder", "closing"} and noted.threads["recorder"] >= 5000, noted.threads
    assert noted.threads["closing"] == 2, noted.threads


def test_scene_map_finds_obstacles_and_walls(public_dump):
    scene_map = SceneMap(load_scene(public_dump))
    # the conftest grid: 4x3 cells with (1, 1) blocked, and an island cell at (6, 6), on a 0.5 m step
    assert scene_map.step == pytest.approx(0.5)
    assert scene_map.free.sum() == 12
    inner = scene_map.free[1:-1, 1:-1]
    assert inner.shape == (7, 7) and not inner[1, 1] and inner[6, 6]
    # walls: the 4x3 block's outline (14 edges), the blocked cell's 4 edges, the island's 4
    assert len(scene_map.walls()) == 14 + 4 + 4
    # the image: one pixel per cell, +z up, so the island (x 6, z 6) is in the top row; cell centres
    image = scene_map.image()
    assert (
        image.shape == (9, 9, 3)
        and (image[1, 7] == FREE).all()
        and (image[6, 2] == OBSTACLE).all()
        and (image[0, 0] == OUTSIDE).all()
    )
    np.testing.assert_allclose(scene_map.to_map(np.array([[3.0, 3.0], [0.0, 0.0]])), [[7.5, 1.5], [1.5, 7.5]])


def test_a_bad_event_is_reported_and_logging_goes_on(tmp_path):
    import rerun as rr

    stream = rr.RecordingStream("usfnav", recording_id="bad-event")
    stream.set_sinks(rr.FileSink(str(tmp_path / "x.rrd")))
    recorder = Recorder(stream, tmp_path / "metrics.jsonl")
    recorder.log("/bad", lambda: 1 / 0)
    recorder.row({"kind": "after"})
    recorder.close()
    assert "ZeroDivisionError" in recorder.problems()
    assert json.loads((tmp_path / "metrics.jsonl").read_text()) == {"kind": "after"}
