"""The distributed service with real processes on loopback: learning in both modes, actors and the
learner killed with SIGKILL, hostile messages, and Ctrl-C of `usfnav launch`."""

from __future__ import annotations

import json
import os
import re
import signal
import socket

import pytest
import torch
import zenoh

from bench.learning_budgets import CHECKS
from common.addresses import free_endpoint
from common.agents.registry import build_network
from common.scenes.format import load_scene
from common.wire.messages import (
    Gradient,
    Hello,
    ModelSpec,
    decode_weights,
    decode_welcome,
    encode_gradient,
    encode_hello,
    pack,
)
from tests.service import alive, connect_observer, output, read_json, safety, usfnav, wait_for

FAST = ["--set", "history=1", "--set", "status_seconds=1", "--set", "actor_envs=8"]


# each mode's run and frame budget: bench/learning_budgets.py, measured in docs/benchmarks.md
@pytest.mark.learning
@pytest.mark.parametrize("mode", ["gradients", "rollouts"])
def test_launch_learns_the_tiny_scene_through_the_distributed_path(mode, tiny_dir, tmp_path, processes):
    check, run = CHECKS[f"launch-{mode}"], tmp_path / "run"
    launch = processes.start("launch", *check.command(tiny_dir, run, seed=0))
    assert launch.wait(timeout=safety(120)) == 0, output(launch)[-3000:]  # about 1 to 2 min alone, 2 to 4 in CI
    summary = json.loads((run / "summary.json").read_text())
    print(output(launch)[-1500:])
    assert summary["reached_target"], (summary["frames"], summary["tasks"])
    for task in summary["tasks"]:
        assert task["episodes"] >= 100 and task["mean_length_last_100"] <= check.ratio * task["mean_shortest_last_100"]
    assert summary["mode"] == mode and set(summary["actors"]) == {"actor-0", "actor-1"}
    assert summary["policy_lag"]["max"] <= 100 and summary["rejected"] == {}
    assert "policy lag min/mean/max" in output(launch) and "checkpoint" in output(launch)
    assert f"{mode}, lr 0.002)" in output(launch)
    if mode == "gradients":  # each step sums both actors' gradients of the weights it is applied to
        assert summary["policy_lag"]["mean"] < 0.5, summary["policy_lag"]


def start_learner(processes, tiny_dir, run, endpoint, *extra):
    return processes.start(
        "learner",
        "learner",
        "--scenes",
        str(tiny_dir),
        "--out",
        str(run),
        "--listen",
        endpoint,
        "--run",
        "faults",
        *FAST,
        *extra,
    )


def test_actor_killed_with_sigkill_then_a_restarted_actor_rejoins(tiny_dir, tmp_path, processes):
    endpoint = free_endpoint()
    learner = start_learner(processes, tiny_dir, tmp_path / "run", endpoint)
    observer = connect_observer(endpoint, "faults")
    try:
        doomed = processes.start("a0", "actor", "--connect", endpoint, "--name", "a0")
        processes.start("a1", "actor", "--connect", endpoint, "--name", "a1")
        wait_for(
            lambda: (s := observer.status()) and all(s.actors.get(a, {}).get("frames", 0) > 0 for a in ("a0", "a1")),
            10,
            "both actors to report frames",
        )
        doomed.send_signal(signal.SIGKILL)
        doomed.wait(timeout=safety(1))  # SIGKILL: reaped at once
        wait_for(
            lambda: not observer.status().actors["a0"]["alive"], 11, "the learner to see a0 leave"
        )  # the lease: 10 s
        before = observer.status().updates
        wait_for(lambda: observer.status().updates > before + 20, 3, "training to go on with one actor")
        assert learner.poll() is None
        processes.start("a0-again", "actor", "--connect", endpoint, "--name", "a0")
        frames = observer.status().actors["a0"]["frames"]
        wait_for(
            lambda: (s := observer.status()).actors["a0"]["alive"] and s.actors["a0"]["frames"] != frames,
            10,
            "the restarted actor to rejoin and act",
        )
        assert "actor a0 left" in output(learner) and output(learner).count("actor a0 joined") == 2
    finally:
        observer.close()


def test_learner_killed_with_sigkill_then_resumed_while_actors_keep_running(tiny_dir, tmp_path, processes):
    endpoint, run = free_endpoint(), tmp_path / "run"
    first = start_learner(processes, tiny_dir, run, endpoint, "--set", "checkpoint_seconds=1")
    actors = [processes.start(f"a{i}", "actor", "--connect", endpoint, "--name", f"a{i}") for i in range(2)]
    observer = connect_observer(endpoint, "faults")
    try:
        wait_for(lambda: (s := observer.status()) and s.updates > 30, 10, "some updates")
        saved = wait_for(
            lambda: (
                (p := run / "checkpoint.pt").is_file()
                and torch.load(p, weights_only=True)["updates"] > 0
                and torch.load(p, weights_only=True)
            ),
            2,
            "a checkpoint",
        )
        before = observer.status()
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=safety(1))  # SIGKILL: reaped at once
        at_kill = torch.load(run / "checkpoint.pt", weights_only=True)["updates"]
        assert at_kill >= saved["updates"]

        second = start_learner(processes, tiny_dir, run, endpoint, "--resume")
        wait_for(lambda: (s := observer.status()) and s.incarnation != before.incarnation, 10, "the resumed learner")
        resumed = observer.status()
        # above every version the killed learner can have published, not back at its checkpoint's
        assert resumed.version > max(before.version, at_kill)
        wait_for(
            lambda: (
                (s := observer.status())
                and s.updates > resumed.updates + 30
                and all(s.actors.get(a, {}).get("alive") for a in ("a0", "a1"))
            ),
            15,
            "both original actors to train the resumed learner",
        )
        assert all(actor.poll() is None for actor in actors)  # never restarted
        assert all("learner left" in output(actor) for actor in actors)
        later = observer.status()
        assert later.version > resumed.version >= at_kill
        second.send_signal(signal.SIGTERM)
        assert second.wait(timeout=safety(3)) == 0  # SIGTERM: a checkpoint and the summary
        summary = json.loads((run / "summary.json").read_text())
        assert summary["updates"] >= later.updates
    finally:
        observer.close()


def test_bad_messages_are_rejected_counted_and_never_applied(tiny_dir, tmp_path, processes):
    endpoint = free_endpoint()
    learner = start_learner(processes, tiny_dir, tmp_path / "run", endpoint, "--set", "max_policy_lag=0")
    observer = connect_observer(endpoint, "faults")
    try:
        weights_payload = observer.wait_for_reply(observer.keys.weights_query)
        scenes = [load_scene(p) for p in sorted(tiny_dir.glob("*.h5"))]
        net = build_network("zhu", scenes[0].feature_dim, 1, len(scenes))
        spec = ModelSpec(net)
        weights = decode_weights(weights_payload, "faults", spec)
        name, param = next(iter(net.named_parameters()))
        token = [""]  # the welcome's, once "evil" registers

        def gradient(grads, version=weights.version, incarnation=weights.incarnation):
            return encode_gradient(
                "faults", Gradient("evil", incarnation, version, 10, None, {}, grads, token[0]), "bf16"
            )

        def send(key: str, payload: bytes) -> None:
            observer.session.put(
                key, payload, congestion_control=zenoh.CongestionControl.BLOCK
            )  # as actors send: never dropped on the way

        nan = {name: torch.full_like(param, float("nan"))}
        good = gradient({n: torch.full_like(p, 0.01) for n, p in net.named_parameters()})
        rollout_fields = dict(actor="evil", incarnation=weights.incarnation, version=weights.version)
        stats_fields = dict(actor="evil", frames=1, frames_per_second=1.0, bytes_sent=1, version=0, weight_latencies=[])
        bad = {
            observer.keys.gradients("evil"): [
                b"\x93not-msgpack\xc1",
                good[: len(good) // 2],
                good + pack("gradient", "faults", padding=b"x" * (spec.parameter_bytes + 2 * 1024 * 1024)),
                gradient({name: torch.zeros(2, 3)}),
                gradient(nan),
            ],
            observer.keys.rollouts("evil"): [
                b"\xc1",
                pack("rollout", "faults", **rollout_fields)[:-3],
                pack("rollout", "faults", **rollout_fields, padding=b"x" * (65 * 1024 * 1024)),
                pack("rollout", "faults", **rollout_fields, states={"dtype": "<i4", "shape": [2], "data": b"\0" * 8}),
                pack(
                    "rollout",
                    "faults",
                    **rollout_fields,
                    states={
                        "dtype": "<f4",
                        "shape": [1, 1, 1, scenes[0].feature_dim],
                        "data": b"\xff\xff\xff\x7f" * scenes[0].feature_dim,
                    },
                ),
            ],
            observer.keys.stats("evil"): [
                b"\xc1",
                pack("stats", "faults", **stats_fields, episodes=[])[:-2],
                pack("stats", "faults", **stats_fields, episodes=[[0, 1, 2, 3, 4.0, 5.0, False]] * 60_000),
                pack("stats", "faults", **stats_fields, episodes=[[0, 1, 2]]),
                pack("stats", "faults", **stats_fields, episodes=[[0, 1, 2, 3, float("nan"), 5.0, False]]),
            ],
        }
        for key, payloads in bad.items():
            for payload in payloads:
                send(key, payload)
        hello_rejected = [
            r.err
            for r in observer.session.get(observer.keys.hello, payload=b"\xc1", timeout=safety(0.1))  # replied at once
            if r.err is not None
        ]
        expected = {
            "gradients": 5,
            "rollouts": 5,
            "stats": 5,
            "hello": 1,
        }  # each of the five kinds of damage, on every key
        status = wait_for(
            lambda: (s := observer.status()) and s.rejected == expected and s, 3, f"rejections {expected}"
        )
        assert hello_rejected and status.updates == 0 and status.version == weights.version
        reasons = " ".join(r["reason"] for r in status.rejections)
        for reason in ("malformed", "oversized", "shape", "NaN", "incomplete"):
            assert reason in reasons, reason
        after = decode_weights(observer.wait_for_reply(observer.keys.weights_query), "faults", spec)
        assert all(torch.equal(after.state[k], v) for k, v in weights.state.items())  # bit for bit
        assert learner.poll() is None and "rejected a gradients message from an unregistered sender" in output(learner)

        send(observer.keys.gradients("evil"), good)
        wait_for(
            lambda: "never registered" in " ".join(r["reason"] for r in observer.status().rejections),
            1,
            "an unregistered sender to be refused",
        )
        hello = encode_hello("faults", Hello("evil", "gradients", 2, "test", os.getpid()))
        replies = observer.session.get(observer.keys.hello, payload=hello, timeout=safety(0.1))  # replied at once
        welcomes = [r.ok for r in replies if r.ok]
        token[0] = decode_welcome(welcomes[0].payload.to_bytes(), "faults").token
        good = gradient({n: torch.full_like(p, 0.01) for n, p in net.named_parameters()})
        send(observer.keys.gradients("evil"), good)  # registered, with its welcome's token: applied
        wait_for(lambda: observer.status().updates == 1, 1, "the good gradient to be applied")
        # the same gradient is now one version behind, beyond max_policy_lag=0; one from a previous learner too
        send(observer.keys.gradients("evil"), good)
        send(
            observer.keys.gradients("evil"),
            gradient({name: torch.zeros_like(param)}, version=0, incarnation="gone"),
        )
        status = wait_for(
            lambda: (s := observer.status()).dropped == {"stale": 1, "previous learner": 1} and s,
            1,
            "the stale updates to be dropped",
        )
        assert status.updates == 1 and status.frames_dropped == 10 and status.policy_lag["max"] == 1
    finally:
        observer.close()


# Ctrl-C in a terminal signals the whole process group; a scheduler, `timeout` or `kill PID` the launcher alone
@pytest.mark.parametrize("stop", ["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_stops_launch_cleanly_and_reaps_every_child(stop, tiny_dir, tmp_path, processes):
    run = tmp_path / "run"
    launch = processes.start("launch", "launch", "--scenes", str(tiny_dir), "--out", str(run), "--actors", "2", *FAST)
    ready = wait_for(lambda: read_json(run / "learner.json"), 5, "the learner")
    observer = connect_observer(ready["endpoints"][0], ready["run"])
    try:
        status = wait_for(
            lambda: (s := observer.status()) and len(s.actors) == 2 and s.updates > 5 and s,
            15,
            "two actors training",
        )
    finally:
        observer.close()
    pids = [ready["pid"], *(a["pid"] for a in status.actors.values())]
    if stop == "ctrl-c":
        os.killpg(launch.pid, signal.SIGINT)
    else:
        launch.send_signal(signal.SIGTERM)
    assert launch.wait(timeout=safety(5)) == 0, output(launch)[-12000:]  # a checkpoint, the summary, the children
    assert not any(alive(pid) for pid in pids)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["updates"] >= status.updates and (run / "checkpoint.pt").is_file()
    assert ("SIGINT" if stop == "ctrl-c" else "SIGTERM") + ": finishing" in output(launch)


def test_sigusr1_prints_a_learners_thread_stacks_and_it_goes_on_serving(tiny_dir, tmp_path, processes):
    run = tmp_path / "run"
    learner = start_learner(processes, tiny_dir, run, free_endpoint())
    ready = wait_for(lambda: read_json(run / "learner.json"), 5, "the learner")
    learner.send_signal(signal.SIGUSR1)
    wait_for(lambda: "in _publisher" in output(learner), 2, "the stacks of the learner's threads")
    observer = connect_observer(ready["endpoints"][0], ready["run"])
    try:
        assert learner.poll() is None and observer.status().updates == 0  # still serving
    finally:
        observer.close()


def test_the_learner_warns_while_its_actors_envs_leave_goals_untrained(tiny_dir, tmp_path, processes):
    endpoint = free_endpoint()
    learner = start_learner(processes, tiny_dir, tmp_path / "run", endpoint)  # the tiny preset's 5 goals
    processes.start("a0", "actor", "--connect", endpoint, "--name", "a0", "--envs", "2")
    wait_for(
        lambda: "3 of the run's 5 goals get no env of the 1 live actors (2 envs in all)" in output(learner),
        12,
        "the learner's warning",
    )
    processes.start("a1", "actor", "--connect", endpoint, "--name", "a1", "--envs", "5")
    wait_for(lambda: "every one of the run's 5 goals has an env again" in output(learner), 12, "the all-clear")
    assert "get no env of the 2 live actors" not in output(learner)


def test_a_learner_whose_queue_cannot_hold_its_fleets_gradients_says_what_to_raise(tiny_dir, tmp_path, processes):
    endpoint = free_endpoint()
    refused = start_learner(processes, tiny_dir, tmp_path / "refused", endpoint, "--set", "queue_megabytes=1")
    assert refused.wait(timeout=safety(5)) == 2
    line = re.search(r"queue_megabytes = 1 cannot hold one of this model's gradients .*at least (\d+)", output(refused))
    assert line, output(refused)[-2000:]
    one_gradient = line.group(1)  # holds one gradient, not the two in flight that the actor below may send
    learner = start_learner(
        processes,
        tiny_dir,
        tmp_path / "run",
        endpoint,
        *("--set", f"queue_megabytes={one_gradient}", "--set", "max_updates_in_flight=2"),
    )
    processes.start("a0", "actor", "--connect", endpoint, "--name", "a0", "--envs", "2")
    wait_for(
        lambda: "the 1 live gradient actors may have 2 gradients of" in output(learner), 12, "the learner's warning"
    )
    assert f"(queue_megabytes = {one_gradient}, queue_size = " in output(learner)
    assert "raise queue_megabytes to at least" in output(learner)


def test_actor_waits_for_a_learner_that_is_not_there_yet(tiny_dir, tmp_path, processes):
    endpoint = free_endpoint()
    # this actor also sends its rollouts by value (feature vectors), the path for envs the learner cannot look up
    actor = processes.start("a0", "actor", "--connect", endpoint, "--name", "early", "--mode", "rollouts", "--by-value")
    wait_for(lambda: "no learner at" in output(actor), 5, "the actor to report it is waiting")
    start_learner(processes, tiny_dir, tmp_path / "run", endpoint, "--frames", "3000")
    wait_for(lambda: actor.poll() is not None, 20, "the actor to train and exit with the run")
    assert (
        actor.returncode == 0
        and "the learner ended the run" in output(actor)
        and "observations by value" in output(actor)
    )
    # a learner that came up while the actor was dialling is no reason to suspect a secure one
    assert "handshake failed" not in output(actor), output(actor)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] >= 3000 and summary["rejected"] == {}
    assert summary["bytes_per_frame"] > 4 * 2304  # feature vectors, not ids, crossed the wire


def test_an_actor_names_a_cause_only_once_handshakes_keep_failing_on_a_port_that_accepts_tcp(processes):
    """Something that accepts TCP but speaks no Zenoh there (as a tls/-only learner is to a tcp/ actor): the
    first report only waits for the handshake, which a learner still starting up may not complete, and later
    ones say why it usually fails."""
    with socket.create_server(("127.0.0.1", 0)) as listener:
        listener.settimeout(0.1)
        held: list[socket.socket] = []
        actor = processes.start("a0", "actor", "--connect", f"tcp/127.0.0.1:{listener.getsockname()[1]}")

        def accept_and_report(*texts: str) -> bool:
            try:
                held.append(listener.accept()[0])  # held open, as a peer that never answers the handshake
            except TimeoutError:
                pass
            return any(text in output(actor) for text in texts)

        try:
            wait_for(lambda: accept_and_report("waiting for its Zenoh handshake", "handshake failed"), 20, "a report")
            assert "accepts connections; waiting for its Zenoh handshake" in output(actor), output(actor)
            assert "handshake failed" not in output(actor), output(actor)
            wait_for(lambda: accept_and_report("a secure learner speaks tls/ only"), 30, "the cause, later")
        finally:
            for connection in held:
                connection.close()
    assert "no learner at" not in output(actor)


def test_bad_command_lines_fail_with_one_line(tiny_dir, tmp_path):
    cases = [
        (["actor", "--connect", "127.0.0.1:7447"], "expected PROTOCOL/ADDRESS:PORT"),
        (["learner", "--scenes", str(tiny_dir), "--out", str(tmp_path / "r"), "--resume"], "no checkpoint"),
        (
            ["launch", "--scenes", str(tiny_dir), "--out", str(tmp_path / "r"), "--actors", "0"],
            "--actors must be at least 1",
        ),
        (
            ["learner", "--scenes", str(tiny_dir), "--out", str(tmp_path / "r"), "--set", "mode=telepathy"],
            "mode must be one of gradients, rollouts",
        ),
    ]
    for args, message in cases:
        result = usfnav(*args, expected=3)
        assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr, (
            args,
            result.stderr,
        )


def test_launch_shares_its_envs_among_its_actors_unless_the_user_chose_them(tmp_path):
    """`usfnav launch --actors N` keeps a learner step at the frames of 2 actors of 128 envs, at lag 0: 256
    envs shared, one update of each actor per step; a value the user gave, in a file, --set or --envs, stays."""
    from common.training.config import chosen_keys
    from deploy.cli import _overrides, _run_config, build_parser
    from deploy.launch import fleet_config

    def launched(*flags: str) -> tuple[int, int]:
        args = build_parser().parse_args(["launch", "--scenes", str(tmp_path), "--out", str(tmp_path / "r"), *flags])
        chosen = chosen_keys(args.config, args.out, args.resume, _overrides(args))
        fleet = fleet_config(_run_config(args), args.actors, chosen)
        return fleet.actor_envs, fleet.learner_batch

    assert launched() == (128, 4)  # 2 actors: the defaults
    assert launched("--actors", "8") == (32, 8)
    assert launched("--actors", "1") == (256, 4)
    assert launched("--actors", "16", "--set", "learner_batch=2") == (16, 2)
    assert launched("--actors", "8", "--envs", "64") == (64, 8)
    chosen = tmp_path / "fleet.toml"
    chosen.write_text("actor_envs = 100\n")
    assert launched("--actors", "8", "--config", str(chosen)) == (100, 8)
