"""`usfnav launch`: a learner and N actor processes on this machine, started with spawn.

Zenoh sessions do not survive a fork, so children are spawned. Ctrl-C reaches every child of the
terminal's process group; SIGTERM to the launcher alone (a scheduler, `timeout`, `kill PID`) is passed on
to each child. Either way each of them finishes cleanly (the learner writes its checkpoint and
summary.json), and the launcher reaps every child it started, escalating to SIGTERM and SIGKILL only
for one that does not exit in time.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import multiprocessing
import os
import time
from collections.abc import Collection
from pathlib import Path

from actor.worker import run_actor
from common.addresses import free_endpoint
from common.dashboard.viewer import has_display, start_viewer, stop_process
from common.logs import console_log
from common.run_folder import RunFolder
from common.signals import STACKS_SIGNAL, interrupt_on_sigterm_and_sigint
from common.training.config import ActorSpec, LearnerSpec, TrainConfig
from deploy.pki import add_actor, init_pki
from learner.parameter_server import run_learner

# the envs of 2 actors at the default actor_envs, whose learner steps (1,280 frames at t_max 5) learn the thesis
# preset; 8 actors of 128 envs needed more frames to learn it (docs/scaling.md, "8 actors against 2")
FLEET_ENVS = 256
REAP_SECONDS = 30.0
STACKS_SECONDS = 1.0  # for a stuck child to print its stacks before it is stopped
DASHBOARD_WAIT_SECONDS = 60.0
LOG = logging.getLogger("usfnav.launch")


def check_actors(actors: int) -> None:
    if actors < 1:
        raise ValueError(f"--actors must be at least 1, got {actors}")


def fleet_config(config: TrainConfig, actors: int, explicit: Collection[str]) -> TrainConfig:
    """`config` for `actors` actors: unless `explicit` names them, the fleet's FLEET_ENVS envs are split among
    the actors and the learner's steps sum one update of each, so that a step covers the same frames at lag
    0 however many actors there are."""
    check_actors(actors)
    changes = {}
    if "actor_envs" not in explicit:
        changes["actor_envs"] = max(1, math.ceil(FLEET_ENVS / actors))
    if "learner_batch" not in explicit:
        changes["learner_batch"] = max(config.learner_batch, actors)
    return dataclasses.replace(config, **changes)


def reap(process: multiprocessing.Process, seconds: float) -> None:
    process.join(seconds)
    if process.is_alive():
        LOG.warning(f"launch: {process.name} still runs after {seconds:.0f} s; its threads' stacks follow; stopping it")
        with contextlib.suppress(ProcessLookupError):  # it may have exited since
            os.kill(process.pid, STACKS_SIGNAL)
        process.join(STACKS_SECONDS)
        process.terminate()
        process.join(5)
    if process.is_alive():
        process.kill()
        process.join()


def open_dashboard(out: Path, learner: multiprocessing.Process):
    """The viewer for the run, once the learner has written where its rerun server is."""
    deadline = time.monotonic() + DASHBOARD_WAIT_SECONDS
    while not RunFolder(out).dashboard_server.is_file():
        if not learner.is_alive() or time.monotonic() > deadline:
            LOG.warning("launch: the learner did not start its dashboard; training goes on without a viewer")
            return None
        time.sleep(0.2)
    return start_viewer(out, None, None)


def secure_on_loopback(spec: LearnerSpec, actors: int) -> tuple[LearnerSpec, list[str]]:
    """The run over mutual TLS on loopback, with a throwaway PKI in RUN/pki (kept across --resume): the
    learner's spec and each actor's identity folder."""
    if spec.zenoh_config or spec.listen:
        raise ValueError("launch --secure picks its own Zenoh config and a tls/ loopback endpoint: leave out "
                         "--zenoh-config and --listen")  # fmt: skip
    pki = Path(spec.out) / "pki"
    names = [f"actor-{i}" for i in range(actors)]
    if not (pki / "ca-key.pem").is_file():
        init_pki(pki, ["127.0.0.1"], names)
    for name in names:
        if not (pki / "actors" / name).is_dir():
            add_actor(pki, name)
    endpoint = "tls/" + free_endpoint().split("/", 1)[1]
    learner = pki / "learner"
    secure = dataclasses.replace(
        spec, listen=(endpoint,), zenoh_config=str(learner / "zenoh.json5"), identity_ca=str(learner / "ca.pem")
    )
    return secure, [str(pki / "actors" / name) for name in names]


def launch(spec: LearnerSpec, actors: int, dashboard: bool = False, secure: bool = False) -> dict:
    """Run the learner of `spec` (on a free loopback port when it names no endpoint) and `actors` actors
    until the learner ends the run; returns its summary. With `dashboard`, the rerun viewer opens too; with
    `secure`, everything goes over mutual TLS (`secure_on_loopback`)."""
    check_actors(actors)
    config = spec.config
    if dashboard and not config.dashboard:
        raise ValueError("--dashboard needs the config's dashboard = true")
    if secure:
        spec, identities = secure_on_loopback(spec, actors)
        actor_configs = [str(Path(i) / "zenoh.json5") for i in identities]
    else:
        identities, actor_configs = [None] * actors, [spec.zenoh_config] * actors
    spec = dataclasses.replace(spec, run=spec.run_name, listen=spec.listen or (free_endpoint(),))
    folder = RunFolder(spec.out)
    folder.summary.unlink(missing_ok=True)
    folder.dashboard_server.unlink(missing_ok=True)
    context = multiprocessing.get_context("spawn")
    learner = context.Process(target=run_learner, args=(spec,), name="learner")
    fleet = [
        context.Process(
            target=run_actor,
            args=(
                ActorSpec(
                    connect=spec.listen[:1],
                    envs=config.actor_envs,
                    mode=config.mode,
                    run=spec.run,
                    name=f"actor-{i}",
                    zenoh_config=actor_configs[i],
                    identity=identities[i],
                ),
            ),
            name=f"actor-{i}",
        )
        for i in range(actors)
    ]
    with interrupt_on_sigterm_and_sigint(), console_log(folder.console_log):
        LOG.info(
            f"launch: learner on {spec.listen[0]}, run {spec.run}, {actors} actors x {config.actor_envs} envs in "
            f"{config.mode} mode; run folder {spec.out}"
        )
        started = time.perf_counter()
        learner.start()
        for process in fleet:
            process.start()
        viewer = open_dashboard(spec.out, learner) if dashboard else None
        try:
            try:
                learner.join()
            except KeyboardInterrupt:
                LOG.info("launch: interrupted; waiting for the learner to save its checkpoint and summary")
                for process in (learner, *fleet):  # a SIGTERM reached the launcher alone; each child handles it
                    if process.is_alive():
                        process.terminate()
                learner.join(REAP_SECONDS)
        finally:
            for process in (learner, *fleet):
                reap(process, REAP_SECONDS)
            if viewer is not None and not has_display():
                stop_process(viewer)  # the web viewer's server; a browser tab keeps what it has shown
            if viewer is not None:
                LOG.info(f"launch: the run's recording stays in {spec.out}; reopen it with usfnav dashboard {spec.out}")
    if learner.exitcode != 0 or not folder.summary.is_file():
        raise RuntimeError(
            f"the learner exited with code {learner.exitcode} after {time.perf_counter() - started:.0f} s; see its "
            "messages above"
        )
    return json.loads(folder.summary.read_text())
