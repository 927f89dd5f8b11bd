"""`usfnav launch`: a learner and N actor processes on this machine, started with spawn.

Zenoh sessions do not survive a fork, so children are spawned. Ctrl-C reaches every child of the
terminal's process group; each of them finishes cleanly (the learner writes its checkpoint and
summary.json), and the launcher reaps every child it started, escalating to SIGTERM and SIGKILL only
for one that does not exit in time.
"""

from __future__ import annotations

import json
import multiprocessing
import socket
import time
from collections.abc import Callable
from pathlib import Path

from common.dashboard.telemetry import SERVER_FILE
from common.dashboard.viewer import has_display, start_viewer, stop_process
from common.training.config import TrainConfig, load_config
from common.wire.keys import default_run_name

REAP_SECONDS = 30.0
DASHBOARD_WAIT_SECONDS = 60.0


def free_loopback_endpoint() -> str:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"


def _learner_process(
    config: dict,
    scene_dir: str,
    out: str,
    goals: str | None,
    run: str | None,
    listen: list[str],
    resume: bool,
    zenoh_base: str | None,
) -> None:
    from learner.parameter_server import run_learner

    run_learner(
        load_config(None, config),
        scene_dir,
        out,
        goals,
        run,
        listen,
        resume,
        zenoh_base,
        log=lambda line: print(line, flush=True),
    )


def _actor_process(
    connect: list[str], envs: int, mode: str, run: str | None, name: str, zenoh_base: str | None
) -> None:
    from actor.worker import run_actor

    run_actor(connect, envs, mode, run, name, zenoh_base=zenoh_base, log=lambda line: print(line, flush=True))


def reap(process: multiprocessing.Process, seconds: float) -> None:
    process.join(seconds)
    if process.is_alive():
        process.terminate()
        process.join(5)
    if process.is_alive():
        process.kill()
        process.join()


def open_dashboard(out: Path, learner: multiprocessing.Process, log: Callable[[str], None]):
    """The viewer for the run, once the learner has written where its rerun server is."""
    deadline = time.monotonic() + DASHBOARD_WAIT_SECONDS
    while not (out / SERVER_FILE).is_file():
        if not learner.is_alive() or time.monotonic() > deadline:
            log("launch: the learner did not start its dashboard; training goes on without a viewer")
            return None
        time.sleep(0.2)
    return start_viewer(out, None, None, log=log)


def launch(
    config: TrainConfig,
    scene_dir: str,
    out: str | Path,
    actors: int,
    goals: str | None = None,
    listen: str | None = None,
    run: str | None = None,
    resume: bool = False,
    zenoh_base: str | None = None,
    dashboard: bool = False,
    log: Callable[[str], None] = print,
) -> dict:
    """Run the learner and `actors` actors until the learner ends the run; returns its summary.
    With `dashboard`, the rerun viewer opens for the run too."""
    if actors < 1:
        raise ValueError(f"--actors must be at least 1, got {actors}")
    out = Path(out)
    endpoint = listen or free_loopback_endpoint()
    run = run or default_run_name(out)
    if dashboard and not config.dashboard:
        raise ValueError("--dashboard needs the config's dashboard = true")
    (out / "summary.json").unlink(missing_ok=True)
    (out / SERVER_FILE).unlink(missing_ok=True)
    context = multiprocessing.get_context("spawn")
    learner = context.Process(
        target=_learner_process,
        args=(config.to_dict(), scene_dir, str(out), goals, run, [endpoint], resume, zenoh_base),
        name="learner",
    )
    fleet = [
        context.Process(
            target=_actor_process,
            args=([endpoint], config.actor_envs, config.mode, run, f"actor-{i}", zenoh_base),
            name=f"actor-{i}",
        )
        for i in range(actors)
    ]
    log(
        f"launch: learner on {endpoint}, run {run}, {actors} actors x {config.actor_envs} envs in {config.mode} "
        f"mode; run folder {out}"
    )
    started = time.perf_counter()
    learner.start()
    for process in fleet:
        process.start()
    viewer = open_dashboard(out, learner, log) if dashboard else None
    try:
        try:
            learner.join()
        except KeyboardInterrupt:
            log("launch: interrupted; waiting for the learner to save its checkpoint and summary")
            learner.join(REAP_SECONDS)
    finally:
        for process in (learner, *fleet):
            reap(process, REAP_SECONDS)
        if viewer is not None and not has_display():
            stop_process(viewer)  # the web viewer's server; a browser tab keeps what it has shown
        if viewer is not None:
            log(f"launch: the run's recording stays in {out}; reopen it with usfnav dashboard --run {out}")
    summary_path = out / "summary.json"
    if learner.exitcode != 0 or not summary_path.is_file():
        raise RuntimeError(
            f"the learner exited with code {learner.exitcode} after {time.perf_counter() - started:.0f} s; see its "
            "messages above"
        )
    return json.loads(summary_path.read_text())
