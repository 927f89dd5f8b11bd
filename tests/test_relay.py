"""`usfnav relay` with real processes on loopback: actors that reach the learner only through a relay train a
run to its end while the learner holds one link, a relay started before its learner links up when the
learner comes, and in the secure profile an actor behind a relay may do only what it may at the learner."""

from __future__ import annotations

import json
import signal
import socket
import time
from pathlib import Path

import pytest
import zenoh

from common.addresses import endpoint_port, free_endpoint
from common.wire.messages import pack
from common.wire.session import zenoh_config
from deploy.cli import main
from tests.service import ProtocolClient, connect_observer, output, safety, usfnav, wait_for

REPO = Path(__file__).resolve().parent.parent
MULTI_HOST = str(REPO / "deploy" / "zenoh" / "multi-host.json5")
FAST = ["--set", "history=1", "--set", "status_seconds=1", "--set", "actor_envs=8", "--set", "dashboard=false"]


def established(port: int) -> int:
    """TCP connections this machine has accepted on `port` (IPv4): the learner's links."""
    lines = Path("/proc/net/tcp").read_text().splitlines()[1:]
    fields = [line.split() for line in lines]
    return sum(1 for f in fields if int(f[1].rsplit(":", 1)[1], 16) == port and f[3] == "01")


def start_learner(processes, tiny_dir, run, endpoint, *extra):
    return processes.start(
        "learner", "learner", "--scenes", str(tiny_dir), "--out", str(run), "--listen", endpoint, *FAST, *extra
    )


def stopped_cleanly(relay, how: int = signal.SIGTERM) -> None:
    relay.send_signal(how)
    assert relay.wait(timeout=safety(1)) == 0, output(relay)[-2000:]  # closes its router at once
    assert "relay: stopping" in output(relay)


def test_actors_behind_a_relay_train_the_run_while_the_learner_holds_one_link(tiny_dir, tmp_path, processes):
    learner_at, relay_at, run = free_endpoint(), free_endpoint(), tmp_path / "run"
    learner = start_learner(processes, tiny_dir, run, learner_at, "--zenoh-config", MULTI_HOST, "--frames", "4000")
    relay = processes.start(
        "relay", "relay", "--connect", learner_at, "--listen", relay_at, "--zenoh-config", MULTI_HOST
    )
    # the actors and this test's observer know only the relay
    actors = [processes.start(f"a{i}", "actor", "--connect", relay_at, "--name", f"r{i}") for i in range(2)]
    observer = connect_observer(relay_at, "run")
    try:
        wait_for(
            lambda: all(observer.status().actors.get(a, {}).get("frames", 0) > 0 for a in ("r0", "r1")),
            10,
            "both actors to act through the relay",
        )
        # each broadcast crosses once, on the relay's link: no actor holds one of its own
        assert established(endpoint_port(learner_at)) == 1
    finally:
        observer.close()
    assert learner.wait(timeout=safety(20)) == 0, output(learner)[-3000:]  # 4,000 frames: about 20 s
    for actor in actors:
        assert actor.wait(timeout=safety(2)) == 0, output(actor)[-2000:]  # ends as it hears the run end
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frames"] >= 4000 and set(summary["actors"]) == {"r0", "r1"} and summary["rejected"] == {}
    assert all("the learner ended the run" in output(a) for a in actors)
    wait_for(lambda: "relay: lost the link to the learner" in output(relay), 1, "the relay to see the learner go")
    assert relay.poll() is None  # a relay outlives the run: it serves whichever run comes next
    stopped_cleanly(relay)
    log = output(relay)
    assert f"relay: listening on {relay_at}" in log and f"relay: linked to the learner at {learner_at}" in log


def test_a_relay_started_before_its_learner_links_up_when_the_learner_comes(tiny_dir, tmp_path, processes):
    learner_at, relay_at, run = free_endpoint(), free_endpoint(), tmp_path / "run"
    relay = processes.start("relay", "relay", "--connect", learner_at, "--listen", relay_at)
    wait_for(lambda: f"relay: listening on {relay_at}" in output(relay), 3, "the relay to listen")
    actor = processes.start("a0", "actor", "--connect", relay_at, "--name", "early")
    # connected to the relay, the actor waits for a learner to announce a run through it
    wait_for(lambda: "no learner has announced a run yet" in output(actor), 5, "the actor to report it waits")
    wait_for(lambda: "relay: no learner at" in output(relay), 12, "the relay to report it waits")
    start_learner(processes, tiny_dir, run, learner_at, "--frames", "2000")
    wait_for(lambda: "relay: linked to the learner at" in output(relay), 5, "the relay to link up")
    assert actor.wait(timeout=safety(20)) == 0, output(actor)[-2000:]  # trains, and exits with the run
    assert "the learner ended the run" in output(actor)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frames"] >= 2000 and set(summary["actors"]) == {"early"}
    stopped_cleanly(relay, signal.SIGINT)


def test_bad_relay_command_lines_fail_with_one_line(tmp_path, capsys):
    # in this process, as a user's shell would see them: each fails before any router opens, or at its opening
    pki, taken = tmp_path / "pki", socket.socket()
    assert main(["secure", "init", str(pki), "--learner-host", "127.0.0.1", "--actors", "a0"]) == 0
    assert main(["secure", "add-relay", str(pki), "node"]) == 0
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    cases = [
        (["relay", "--connect", "127.0.0.1:7447"], "expected PROTOCOL/ADDRESS:PORT"),
        (["relay", "--connect", "tcp/127.0.0.1:1", "--listen", "127.0.0.1:7448"], "expected PROTOCOL/ADDRESS:PORT"),
        (["relay", "--secure", str(pki / "relays" / "node"), "--connect", "tcp/127.0.0.1:1"], "speaks TLS only"),
        (["relay", "--secure", str(pki / "actors" / "a0"), "--connect", "tls/127.0.0.1:1"], "not a relay's identity"),
        (
            ["relay", "--connect", "tcp/127.0.0.1:1", "--listen", f"tcp/127.0.0.1:{taken.getsockname()[1]}"],
            "could not open its router on",
        ),
        (["secure", "add-relay", str(pki), "a0"], "a name is one identity"),
        (["secure", "add-actor", str(pki), "node"], "a name is one identity"),
        (["secure", "add-relay", str(pki), "learner"], "that is the learner's"),
        (["secure", "add-relay", str(pki), "other", "--host", ","], "--host: name at least one host"),
    ]
    capsys.readouterr()
    try:
        for args, message in cases:
            assert main(args) == 2, args
            error = capsys.readouterr().err
            assert message in error and len(error.strip().splitlines()) == 1, (args, error)
    finally:
        taken.close()


def test_behind_a_secure_relay_an_actor_may_do_only_what_it_may_at_the_learner(tiny_dir, tmp_path, processes):
    pki, run_name, run = tmp_path / "pki", "guarded", tmp_path / "run"
    assert usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1", "--actors", "a0,spy").returncode == 0
    assert usfnav("secure", "add-relay", str(pki), "node").returncode == 0  # names 127.0.0.1, its actors dial it
    learner_at = f"tls/127.0.0.1:{endpoint_port(free_endpoint())}"
    relay_at = f"tls/127.0.0.1:{endpoint_port(free_endpoint())}"
    learner = start_learner(
        processes, tiny_dir, run, learner_at, "--secure", str(pki), "--run", run_name, "--frames", "3000"
    )
    relay = processes.start(
        "relay", "relay", "--secure", str(pki / "relays" / "node"), "--connect", learner_at, "--listen", relay_at
    )
    # a certificate holder behind the relay, trying what no actor may: overhear another actor's updates (and so
    # its token), answer hellos in the learner's place (and so see another's proof), broadcast weights and control
    spy = ProtocolClient(relay_at, tiny_dir, run_name, base=pki / "actors" / "spy" / "zenoh.json5")
    try:
        overheard, hijacked = [], []
        spy.session.declare_subscriber(spy.keys.gradients("a0"), overheard.append)
        spy.session.declare_queryable(spy.keys.hello, hijacked.append)
        time.sleep(1)  # the declarations settle before the actor registers
        actor = processes.start(
            "a0", "actor", "--secure", str(pki / "actors" / "a0"), "--connect", relay_at, "--envs", "8"
        )
        wait_for(lambda: spy.status().actors.get("a0", {}).get("frames", 0) > 0, 10, "a0 to act through the relay")
        assert hijacked == [] and overheard == []  # a0's hello reached the learner alone
        incarnation = spy.weights().incarnation
        finished = pack("finished", run_name, incarnation=incarnation, version=1)

        def spoof_until_the_learner_ends() -> bool:
            spy.put(spy.keys.weights, b"spoofed weights")
            spy.put(spy.keys.control, finished)
            return learner.poll() is not None

        # the spoofing starts while a0 acts and goes on to the run's end: a0 is the only actor, so a finished that
        # reached it at any point would leave the learner short of its 3,000 frames, however fast the machine
        wait_for(spoof_until_the_learner_ends, 20, "the learner to end its 3,000-frame run", interval=0.2)
        assert learner.returncode == 0, output(learner)[-3000:]
        assert actor.wait(timeout=safety(2)) == 0, output(actor)[-2000:]
        assert overheard == [] and hijacked == []
    finally:
        spy.close()
    # a0 trained to the end and never saw the spy's broadcasts; the learner heard only a0's name
    assert "the learner ended the run" in output(actor) and "ignored a" not in output(actor)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frames"] >= 3000 and set(summary["actors"]) == {"a0"}
    # a plain client cannot reach the relay at all: mutual TLS there, as at the learner
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config("client", connect=[relay_at.replace("tls/", "tcp/")])).close()
    stopped_cleanly(relay)
