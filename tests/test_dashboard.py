"""The rerun dashboard: one recording per run, read back from the run folder; JSONL scalars and plots;
the viewer command; and logging that never holds up training."""

from __future__ import annotations

import collections
import json
import signal
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from common.addresses import grpc_url, port_or_free
from common.dashboard.plot import plot_run
from common.dashboard.recorder import Recorder
from common.dashboard.scene_map import FREE, OBSTACLE, OUTSIDE, SceneMap
from common.dashboard.telemetry import actor_recorder
from common.scenes.format import load_scene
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
