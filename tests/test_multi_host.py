"""The multi-host Zenoh config of deploy/: a learner and actors on two "hosts", separate network namespaces
joined by a veth pair, so real TCP runs between them (skipped where `ip netns` is not allowed), and its links
over loopback TCP kept through a learner that stops reading."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from common.addresses import free_endpoint
from common.wire.session import zenoh_config
from tests.service import LEARNER_ADDRESS, NamespacesUnavailable, Processes, output, safety, two_namespaces, wait_for

REPO = Path(__file__).resolve().parent.parent
MULTI_HOST = REPO / "deploy" / "zenoh" / "multi-host.json5"


@pytest.fixture
def two_hosts():
    """Two namespaces, learner side and actor side, with one veth link between them; removed afterwards."""
    with contextlib.ExitStack() as stack:
        try:
            hosts = stack.enter_context(two_namespaces())
        except NamespacesUnavailable as exc:
            pytest.skip(str(exc))
        yield hosts.learner_ns, hosts.actor_ns, hosts.learner_link


def test_learner_and_actors_in_separate_network_namespaces(two_hosts, tiny_dir, tmp_path):
    learner_ns, actor_ns, learner_link = two_hosts
    config = str(REPO / "deploy" / "zenoh" / "multi-host.json5")
    processes = Processes(tmp_path)
    run = tmp_path / "run"
    try:
        learner = processes.start(
            "learner",
            "learner",
            "--scenes",
            str(tiny_dir),
            "--out",
            str(run),
            "--listen",
            f"tcp/{LEARNER_ADDRESS}:7447",
            "--zenoh-config",
            config,
            "--frames",
            "4000",
            "--set",
            "history=1",
            "--set",
            "status_seconds=1",
            prefix=("ip", "netns", "exec", learner_ns),
        )
        actors = [
            processes.start(
                f"a{i}",
                "actor",
                "--connect",
                f"tcp/{LEARNER_ADDRESS}:7447",
                "--zenoh-config",
                config,
                "--name",
                f"remote-{i}",
                "--envs",
                "8",
                prefix=("ip", "netns", "exec", actor_ns),
            )
            for i in range(2)
        ]
        assert learner.wait(timeout=safety(20)) == 0, output(learner)[-3000:]  # 4,000 frames: about 20 s
        for actor in actors:
            assert actor.wait(timeout=safety(2)) == 0, output(actor)[-2000:]  # ends as it hears the run end
        summary = json.loads((run / "summary.json").read_text())
        assert summary["frames"] >= 4000 and set(summary["actors"]) == {"remote-0", "remote-1"}
        received = int(
            subprocess.run(
                ["ip", "netns", "exec", learner_ns, "cat", f"/sys/class/net/{learner_link}/statistics/rx_bytes"],
                capture_output=True,
                text=True,
                timeout=safety(0.1),  # cat: at once
            ).stdout
        )
        assert received >= summary["bytes_received"]["gradients"] > 0  # the gradients crossed the veth link
        assert all(a["host"] == os.uname().nodename for a in summary["actors"].values())
        wait_for(lambda: all("the learner ended the run" in output(a) for a in actors), 1, "actors to log the end")
        # the actors streamed their traced environments over the link to the learner's rerun server
        from rerun.chunk import RrdReader

        entities = {chunk.entity_path for chunk in RrdReader(str(run / "dashboard.rrd")).stream().to_chunks()}
        for name in ("remote-0", "remote-1"):
            assert any(e.startswith("/map/") and f"/agents/{name}/env0/current" in e for e in entities), sorted(
                entities
            )[:20]
    finally:
        processes.close()


# A router, as the learner opens it, that prints the size of each message it receives
COUNTING_ROUTER = """
import sys, threading
import zenoh
from common.wire.session import zenoh_config
session = zenoh.open(zenoh_config("router", listen=[sys.argv[1]], base=sys.argv[2]))
subscriber = session.declare_subscriber("test/updates", lambda s: print(len(s.payload.to_bytes()), flush=True))
threading.Event().wait()
"""


def test_an_actor_blocked_on_a_paused_learner_keeps_its_link_and_its_updates(tmp_path):
    """Updates are put with congestion control "block": while the learner reads nothing (here SIGSTOP for 7 s,
    longer than the 5 s after which Zenoh closes such a link by default), the actor waits, and once the
    learner reads again every update arrives, over the same link."""
    endpoint = free_endpoint()
    log = tmp_path / "router.log"
    with open(log, "w") as out:
        router = subprocess.Popen(
            [sys.executable, "-c", COUNTING_ROUTER, endpoint, str(MULTI_HOST)],
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=REPO,
            start_new_session=True,
        )
    session = None
    resume = threading.Timer(7.0, lambda: os.kill(router.pid, signal.SIGCONT))
    try:
        received = lambda: [int(line) for line in log.read_text().split() if line.isdigit()]  # noqa: E731
        session = zenoh.open(zenoh_config("client", connect=[endpoint], base=MULTI_HOST))
        publisher = session.declare_publisher("test/updates", congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(lambda: publisher.matching_status.matching, 1, "the router's subscriber")
        update = bytes(12_600_000)  # a thesis-preset gradient in bf16
        publisher.put(update)
        wait_for(lambda: len(received()) == 1, 1, "the router to receive the first update")
        os.kill(router.pid, signal.SIGSTOP)
        resume.start()
        for _ in range(11):  # more than the socket buffers hold: the puts block until the router reads again
            publisher.put(update)
        wait_for(lambda: len(received()) == 12, 2, "every update after the pause")
        assert received() == [len(update)] * 12
        assert not resume.is_alive()  # the puts waited for the pause to end
    finally:
        resume.cancel()
        os.kill(router.pid, signal.SIGCONT)
        if session is not None:
            session.close()
        router.kill()
        router.wait(timeout=safety(1))
