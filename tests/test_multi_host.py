"""A learner and actors on two "hosts": separate network namespaces joined by a veth pair, so real TCP
runs between them, with the multi-host Zenoh config of deploy/. Skipped where `ip netns` is not allowed."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
from pathlib import Path

import pytest

from tests.service import LEARNER_ADDRESS, NamespacesUnavailable, Processes, output, safety, two_namespaces, wait_for

REPO = Path(__file__).resolve().parent.parent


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
