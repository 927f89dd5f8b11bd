"""Hostile and buggy clients against a real learner and a real actor on loopback: one regression test per
defect in docs/reliability.md's table (each ended the run or ruined the model before), and a seeded fuzz of
thousands of mutated messages of every type. docs/reliability.md lists the defects."""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch

from common.addresses import free_endpoint
from common.wire.messages import (
    PROTOCOL_VERSION,
    Hello,
    decode_weights,
    encode_hello,
    encode_weights,
    pack,
)
from learner.parameter_server import HandOff
from tests.service import (
    ENVS,
    T_MAX,
    Processes,
    ProtocolClient,
    alive,
    frame,
    output,
    safety,
    split_frame,
    usfnav,
    wait_for,
)

pytestmark = pytest.mark.xdist_group("hostile")  # the regression tests share one learner (the module's fixture)
RUN = "hostile"
FAST = ["--set", "history=1", "--set", "status_seconds=1", "--set", "actor_envs=8", "--set", "checkpoint_seconds=1"]


def start_learner(processes: Processes, scenes: Path, run: Path, endpoint: str, *extra: str):
    return processes.start(
        "learner",
        "learner",
        "--scenes",
        str(scenes),
        "--out",
        str(run),
        "--listen",
        endpoint,
        "--run",
        RUN,
        *FAST,
        *extra,
    )


def nested(depth: int = 1000) -> list:
    value: list = []
    for _ in range(depth):
        value = [value]
    return value


def rss_mib(pid: int) -> float:
    line = next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines() if x.startswith("VmRSS"))
    return int(line.split()[1]) / 1024


def saved(run: Path, newer_than: float) -> dict:
    """The run's checkpoint, once one is written after `newer_than`."""
    path = run / "checkpoint.pt"
    wait_for(lambda: path.is_file() and path.stat().st_mtime > newer_than, 2, "a fresh checkpoint")
    time.sleep(0.2)  # the rename is atomic; this only avoids reading one that is replaced as we open it
    return torch.load(path, weights_only=True)


def same_model(a: dict, b: dict) -> bool:
    return all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"]) and all(
        torch.equal(x, y) for x, y in zip(a["optimizer"]["square_avg"], b["optimizer"]["square_avg"])
    )


@pytest.fixture(scope="module")
def service(tiny_dir, tmp_path_factory):
    """One learner for the regression tests, with a registered hostile actor `mallory`."""
    folder = tmp_path_factory.mktemp("hostile")
    processes = Processes(folder)
    endpoint = free_endpoint()
    try:
        learner = start_learner(processes, tiny_dir, folder / "run", endpoint)
        client = ProtocolClient(endpoint, tiny_dir, RUN)
        assert any(r.ok is not None for r in client.hello("mallory"))
        yield learner, client, folder / "run"
        client.close()
    finally:
        processes.close()


def rejected_after(client: ProtocolClient, before: int, more: int) -> object:
    return wait_for(
        lambda: (s := client.status()) and sum(s.rejected.values()) >= before + more and s,
        1,
        f"{more} more rejections",
    )


# --- defect 1: one ~1 KB message ended the learner ---------------------------------------------------
def test_a_deeply_nested_message_is_rejected_and_the_learner_lives_on(service):
    learner, client, _ = service
    before = sum(client.status().rejected.values())
    deep = msgpack.packb({"v": nested(), "type": "gradient", "run": RUN})
    for key in (client.keys.gradients("mallory"), client.keys.stats("mallory"), client.keys.rollouts("anyone")):
        client.put(key, deep)
    replies = client.hello_raw(msgpack.packb({"v": 3, "type": "hello", "run": RUN, "actor": nested()}))
    assert replies and all(r.err is not None for r in replies)  # an answer that says why, not silence
    status = rejected_after(client, before, 4)
    assert learner.poll() is None
    assert all(len(r["reason"]) <= 200 for r in status.rejections)
    assert "Traceback" not in output(learner) and "RecursionError" not in output(learner)


# --- defect 2: a gradient without `entropy` crashed the learner at its next status line -------------
def test_a_gradient_that_names_fewer_losses_is_applied_and_the_status_line_copes(service):
    learner, client, _ = service
    updates = client.status().updates
    client.put(client.keys.gradients("mallory"), client.gradient("mallory", losses={"loss": 0.1}))
    wait_for(lambda: client.status().updates == updates + 1, 1, "the gradient to be applied")
    lines = len(output(learner).splitlines())
    wait_for(lambda: len(output(learner).splitlines()) > lines + 1, 2, "the next status line")
    assert learner.poll() is None and "Traceback" not in output(learner)


# --- defect 3: finite but extreme values made the model NaN ------------------------------------------
def test_extreme_values_are_refused_or_clipped_and_the_model_stays_finite(service):
    learner, client, run = service
    before = sum(client.status().rejected.values())
    huge_rewards = client.rollout_fields("mallory")
    huge_rewards["rewards"][:] = 1e38
    client.put(client.keys.rollouts("mallory"), pack("rollout", RUN, **huge_rewards))
    client.put(client.keys.gradients("mallory"), client.gradient("mallory", value=1e38))  # its norm overflows
    status = rejected_after(client, before, 2)
    reasons = " ".join(r["reason"] for r in status.rejections[-2:])
    assert "rewards outside" in reasons and "NaN or infinity" in reasons
    updates = status.updates
    client.put(client.keys.gradients("mallory"), client.gradient("mallory", value=1e12))  # finite: clipped
    wait_for(lambda: client.status().updates == updates + 1, 1, "the clipped gradient to be applied")
    state = saved(run, time.time())
    assert all(torch.isfinite(t).all() for t in state["model"].values())
    assert all(torch.isfinite(t).all() and t.max() < 1e6 for t in state["optimizer"]["square_avg"])
    assert learner.poll() is None


# --- defect 4: claimed counts were trusted -------------------------------------------------------------
def test_claims_beyond_what_an_actor_can_have_done_are_refused(service):
    _, client, _ = service
    status = client.status()
    before, frames = sum(status.rejected.values()), status.frames
    client.put(client.keys.gradients("mallory"), client.gradient("mallory", frames=10_000_000))
    goal = client.scenes[0].training_goals[0] if client.scenes[0].training_goals else 0
    fake = [[0, goal, 1, 5, 1.0, 1.0, False]] * 50  # shorter than their shortest path: no real episode is
    client.put(client.keys.stats("mallory"), pack("stats", RUN, **client.stats_fields("mallory", fake)))
    unknown_goals = [[0, g, 9, 3, 1.0, 1.0, False] for g in range(5000)]
    client.put(client.keys.stats("mallory"), pack("stats", RUN, **client.stats_fields("mallory", unknown_goals)))
    status = rejected_after(client, before, 3)
    reasons = " ".join(r["reason"] for r in status.rejections[-3:])
    assert "frames in one update" in reasons and "shortest path" in reasons and "not one of the run's tasks" in reasons
    assert status.frames == frames
    assert status.frames_claimed >= ENVS * T_MAX and status.frames_verified == 0


def test_an_update_under_a_registered_name_needs_that_registrations_token(service):
    _, client, _ = service
    status = client.status()
    before, updates = sum(status.rejected.values()), status.updates
    for token in ("", "0" * 32):  # another Zenoh session claiming mallory's name: it never saw the welcome
        client.put(client.keys.gradients("mallory"), client.gradient("mallory", token=token))
    status = rejected_after(client, before, 2)
    assert status.updates == updates
    assert all("not the token" in r["reason"] for r in status.rejections[-2:])


# --- defect 5: bookkeeping grew without bound -------------------------------------------------------------
def test_junk_names_and_huge_fields_leave_the_bookkeeping_bounded(service):
    learner, client, run = service
    log_before = len(output(learner))
    for i in range(130):
        client.put(f"usfnav/{RUN}/gradients/{'k' * 10_000}{i}", b"\xc1")
    for name in ("", "a/b", "*", "x" * 10_000, "bell\x07", "space here"):
        replies = client.hello_raw(pack("hello", RUN, actor=name, mode="gradients", envs=1, host="h", pid=1))
        assert replies and all(r.err is not None for r in replies), name
    for _ in range(10):
        client.put(client.keys.gradients("mallory"), pack("x" * 8_000_000, RUN))
    # more than the learner keeps records of, all sent before any reply is read: a query that waits too long for
    # the learner ends without a reply, so each hello must stay cheap however many came before (each once
    # re-sent a dashboard layout with a panel per name: 45% of these went unanswered on a busy core)
    queries = [
        client.session.get(
            client.keys.hello, payload=encode_hello(RUN, Hello(f"drive-by-{i}", "", 0, "h", 1)), timeout=safety(5)
        )  # 1,200 queries answered in turn: 5 s on a busy core
        for i in range(1200)
    ]
    welcomed = sum(any(reply.ok is not None for reply in replies) for replies in queries)
    assert welcomed == 1200
    assert 1000 <= len(client.status().actors) <= 1024
    # per-key counters only for registered actors, once the publisher has re-encoded (every 0.05 s)
    wait_for(lambda: set(client.weights().consumed) <= set(client.status().actors), 1, "weights without the evicted")
    reply = client.observer.wait_for_reply(client.keys.status)
    assert len(reply) < 2 * 1024 * 1024
    assert len(output(learner)) - log_before < 200_000  # the 80 MB of log lines are gone
    assert learner.poll() is None


# --- defect 6: queues were bounded by count only, and payloads copied before their size check ------------
def test_an_oversized_update_is_refused_before_it_is_queued(service):
    learner, client, _ = service
    before = sum(client.status().rejected.values())
    rss = rss_mib(learner.pid)
    client.put(client.keys.rollouts("mallory"), b"\0" * (96 * 1024 * 1024))
    status = rejected_after(client, before, 1)
    assert "oversized" in status.rejections[-1]["reason"]
    assert rss_mib(learner.pid) - rss < 400  # the payload itself, once, in Zenoh's buffers: never a queued copy


# --- defect 7: the smaller ones ----------------------------------------------------------------------------
def test_a_version_that_is_a_bool_or_a_float_is_refused(service):
    _, client, _ = service
    before = sum(client.status().rejected.values())
    good, data = split_frame(client.gradient("mallory"))
    # 3.0 == 3 and True == 1 in Python: a check by value alone let both through (true passed under version 1)
    for version in (float(PROTOCOL_VERSION), True):
        client.put(client.keys.gradients("mallory"), frame({**good, "v": version}, data))
    status = rejected_after(client, before, 2)
    assert all("protocol version" in r["reason"] for r in status.rejections[-2:])


def test_the_hand_off_queue_is_bounded_in_bytes_as_well_as_in_messages():
    handoff = HandOff(max_items=64, max_bytes=100 * 1024 * 1024)
    assert handoff.reserve(60 * 1024 * 1024) and handoff.put(("rollouts", "key", b""), 60 * 1024 * 1024)
    assert not handoff.reserve(60 * 1024 * 1024)  # two 60 MB updates: refused before any copy, at 1 of 64 messages
    assert handoff.get(timeout=0) == ("rollouts", "key", b"")  # 0: taken without waiting, as it is queued
    assert handoff.reserve(60 * 1024 * 1024)  # taken off the queue, its bytes are free again


def test_broken_checkpoints_are_refused_in_one_line(service, tiny_dir, tmp_path):
    _, _, run = service
    good = saved(run, 0)
    cases = {
        "schema": {**good, "model": {"nonsense": torch.zeros(2)}},
        "nan": {**good, "model": {k: torch.full_like(v, float("nan")) for k, v in good["model"].items()}},
        "counters": {**good, "updates": "many"},
    }
    for name, state in cases.items():
        folder = tmp_path / name
        folder.mkdir()
        torch.save(state, folder / "checkpoint.pt")
    pickled = tmp_path / "pickle"
    pickled.mkdir()
    torch.save({"format": 1, "payload": os.getcwd}, pickled / "checkpoint.pt")  # a function: not plain data
    for folder in (*(tmp_path / n for n in cases), pickled):
        done = usfnav("learner", "--scenes", str(tiny_dir), "--out", str(folder), "--resume", *FAST, expected=15)
        lines = [line for line in (done.stdout + done.stderr).splitlines() if line.strip()]
        assert done.returncode != 0 and len(lines) == 1 and ("checkpoint" in lines[0] or "NaN" in lines[0]), lines


# --- the fuzz -------------------------------------------------------------------------------------------------
class Mutator:
    """Mutations of valid messages, each of which makes the message invalid by construction, so that
    after the fuzz the model must be bit-for-bit as before and every message counted."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def choice(self, items):
        return items[int(self.rng.integers(len(items)))]

    def __call__(self, message: dict, required: list[str], arrays: list[str], ranges: dict) -> bytes:
        ops = (
            ["truncate", "nest", "drop", "huge", "header"] + ["nan", "shape"] * bool(arrays) + ["range"] * bool(ranges)
        )
        op = self.choice(ops)
        m = dict(message)
        if op == "truncate":
            packed = msgpack.packb(m)
            return packed[: int(self.rng.integers(1, len(packed)))]
        if op == "nest":
            m[self.choice(required)] = nested(int(self.rng.integers(50, 1000)))
        elif op == "drop":
            del m[self.choice(required)]
        elif op == "huge":
            m[self.choice(required)] = {"x" * 100_000: nested(5)} if self.rng.random() < 0.5 else "x" * 1_000_000
        elif op == "header":
            field, value = self.choice(
                [("v", True), ("v", 3.0), ("v", 2), ("v", "3"), ("type", "welcome"), ("run", "other")]
            )
            m[field] = value
        elif op == "nan":
            name = self.choice(arrays)
            spec = dict(m[name])
            data = bytearray(spec["data"])
            at = int(self.rng.integers(len(data) // 4)) * 4
            data[at : at + 4] = np.array([self.choice([np.nan, np.inf, -np.inf])], "<f4").tobytes()
            m[name] = {**spec, "data": bytes(data)}
        elif op == "shape":
            name = self.choice(arrays)
            spec = dict(m[name])
            m[name] = {**spec, "shape": [spec["shape"][0] + 1, *spec["shape"][1:]]}
        else:
            field = self.choice(sorted(ranges))
            m[field] = self.choice(ranges[field])
        return msgpack.packb(m)


def arrays_of(message: dict, floats_only: bool = True) -> list[str]:
    return [
        k
        for k, v in message.items()
        if isinstance(v, dict) and set(v) == {"dtype", "shape", "data"} and (not floats_only or v["dtype"] == "<f4")
    ]


def test_fuzz_thousands_of_mutated_messages_change_nothing_and_are_all_counted(tiny_dir, tmp_path):
    processes = Processes(tmp_path)
    endpoint, run = free_endpoint(), tmp_path / "run"
    try:
        learner = start_learner(processes, tiny_dir, run, endpoint, "--set", "queue_size=4096")
        client = ProtocolClient(endpoint, tiny_dir, RUN)
        assert any(r.ok is not None for r in client.hello("fuzz"))
        weights = client.weights()
        before = saved(run, 0)
        rss_before = rss_mib(learner.pid)
        mutate = Mutator(seed=16)
        gradient, gradient_data = split_frame(client.gradient("fuzz"))
        rollout = msgpack.unpackb(pack("rollout", RUN, **client.rollout_fields("fuzz")))
        stats = msgpack.unpackb(pack("stats", RUN, **client.stats_fields("fuzz", [[0, 0, 9, 3, 1.0, 1.0, False]])))
        hello = msgpack.unpackb(encode_hello(RUN, Hello("fuzz-new", "gradients", 4, "h", 1)))
        ahead = weights.version + 1_000_000
        kinds = {
            "gradients": (
                gradient,
                ["actor", "incarnation", "version", "frames", "losses", "tensors", "dtype"],
                {"version": [ahead, -1], "frames": [0, 10_000_000, ENVS * T_MAX + 1], "losses": [{"loss": 1e400}]},
            ),
            "rollouts": (
                rollout,
                ["actor", "incarnation", "version", "states", "actions", "rewards", "behaviour_logits", "goals"],
                {"version": [ahead], "rewards": [pack_array(np.full((T_MAX, ENVS), 5.0, np.float32))]},
            ),
            "stats": (
                stats,
                ["actor", "frames", "frames_per_second", "episodes", "weight_latencies", "version"],
                {
                    "episodes": [
                        [[0, 999_999, 9, 3, 1.0, 1.0, False]],
                        [[7, 0, 9, 3, 1.0, 1.0, False]],
                        [[0, 0, 1, 3, 1.0, 1.0, False]],
                    ]
                },
            ),
            "hello": (hello, ["actor", "mode", "envs", "host", "pid"], {"envs": [-1, 10**6], "mode": ["push"]}),
        }
        sent = {kind: 0 for kind in kinds}
        keys = {
            "gradients": client.keys.gradients("fuzz"),
            "rollouts": client.keys.rollouts("fuzz"),
            "stats": client.keys.stats("fuzz"),
        }
        rss_half, sent_bytes = 0.0, 0
        for i in range(4000):
            if i == 2000:
                # alone the whole test takes about 16 s; beside the learning tests in CI it has taken 140 s
                wait_for(lambda: sum(client.status().rejected.values()) >= 1900, 30, "the first half to be counted")
                rss_half = rss_mib(learner.pid)
            kind = ("gradients", "rollouts", "stats", "hello")[i % 4]
            message, required, ranges = kinds[kind]
            if kind == "gradients" and i % 8 == 0:  # a tensor the model lacks, one named twice, or one left out
                names = list(gradient["tensors"])
                at = int(mutate.rng.integers(len(names)))
                damaged = (
                    names[:at] + ["no.such.tensor"] + names[at + 1 :],
                    names[:at] + [names[at], names[at]] + names[at + 1 :],
                    names[:at] + names[at + 1 :],
                )[i // 8 % 3]
                payload = frame({**message, "tensors": damaged}, gradient_data)
            elif kind == "gradients" and i % 8 == 4:  # a well-formed header over damaged values
                data = bytearray(gradient_data)
                at = int(mutate.rng.integers(len(data) // 2)) * 2
                data[at : at + 2] = mutate.choice([b"\xc0\x7f", b"\x80\x7f", b"\x80\xff"])  # NaN, +inf, -inf
                payload = frame(message, bytes(data) if i % 16 == 4 else gradient_data[:-2])
            elif kind == "gradients":  # the header mutated as other messages are, the values as they were
                payload = frame(mutate(message, required, [], ranges), gradient_data)
            else:
                payload = mutate(message, required, arrays_of(message), ranges)
            sent_bytes += len(payload)
            if kind == "hello":
                replies = client.hello_raw(payload)
                assert replies and all(r.err is not None for r in replies)
            else:
                client.put(keys[kind], payload)
            sent[kind] += 1
        total = sum(sent.values())
        status = wait_for(
            lambda: (s := client.status()) and sum(s.rejected.values()) + sum(s.dropped.values()) >= total and s,
            30,
            f"all {total} messages counted",
        )
        after = saved(run, time.time())
        rss_after = rss_mib(learner.pid)
        print(f"fuzz: sent {sent}; rejected {status.rejected}; dropped {status.dropped}")
        print(
            f"fuzz: {sent_bytes / 2**20:.0f} MiB sent; learner RSS {rss_before:.0f} MiB before, {rss_half:.0f} after "
            f"2000, {rss_after:.0f} after 4000"
        )
        assert sum(status.rejected.values()) + sum(status.dropped.values()) == total
        assert status.updates == 0 and status.frames == 0
        assert same_model(before, after)  # parameters and RMSProp statistics bit for bit
        assert learner.poll() is None and "Traceback" not in output(learner)
        # Zenoh's receive buffers and the allocator's pools grow once, to the largest messages seen (alone: +310 MiB
        # over the first 2,000 messages, +6 over the next 2,000); keeping the ~290 MiB sent on top would cross this
        assert rss_after - rss_before < 512, f"{sent_bytes / 2**20:.0f} MiB sent"

        # a real actor, then hostile weights and control messages on the run's broadcast keys
        actor = processes.start("actor", "actor", "--connect", endpoint, "--name", "real")
        wait_for(lambda: client.status().actors.get("real", {}).get("frames", 0) > 0, 10, "the real actor to act")
        real = decode_weights(
            client.observer.wait_for_reply(client.keys.weights_query),
            RUN,
            client.spec,
        )
        ahead = dataclasses.replace(real, version=real.version + 10**9, published=time.time())
        spoofed, spoofed_data = split_frame(encode_weights(RUN, ahead, "bf16"))
        finished = msgpack.unpackb(pack("finished", RUN, incarnation=real.incarnation, version=1))
        # well-formed ends of the run, but from another learner, or further ahead than this one can have got
        strangers_end = pack("finished", RUN, incarnation="0" * 12, version=1)
        too_far = pack("finished", RUN, incarnation=real.incarnation, version=real.version + 10**9)
        client.put(client.keys.weights, msgpack.packb({"v": nested(), "type": "weights", "run": RUN}))
        client.put(client.keys.control, msgpack.packb({"v": nested(), "type": "finished", "run": RUN}))
        wsent = 2
        for i in range(598):
            if i % 3 == 0:
                client.put(client.keys.weights, frame(spoofed, spoofed_data))  # valid but implausibly far ahead
            elif i % 3 == 1:
                mutated = mutate(spoofed, ["incarnation", "version", "tensors", "beta"], [], {})
                client.put(client.keys.weights, frame(mutated, spoofed_data))
            elif i % 6 == 2:
                client.put(client.keys.control, mutate(finished, ["version"], [], {"version": [-1, "x"]}))
            else:
                client.put(client.keys.control, strangers_end if i % 12 == 5 else too_far)
            wsent += 1
        frames = client.status().actors["real"]["frames"]
        wait_for(lambda: client.status().actors["real"]["frames"] > frames, 2, "the actor to go on acting")
        time.sleep(1.0)
        status = client.status()
        assert actor.poll() is None and "Traceback" not in output(actor)
        # spoof never adopted: the real actor's updates are never ahead of the learner (the kept rejections
        # also hold the fuzz's own last ones, some of them ahead by construction, more so under load)
        adopted = [r for r in status.rejections if r["sender"] == "real" and "ahead of the learner" in r["reason"]]
        assert not adopted, adopted
        assert "ignored a control message" in output(actor) and "ignored a weights message" in output(actor)
        print(f"fuzz: {wsent} weights and control messages to the actor; it acted on ({status.actors['real']})")
        learner.send_signal(signal.SIGTERM)
        assert learner.wait(timeout=safety(3)) == 0  # SIGTERM: a checkpoint and the summary
        wait_for(lambda: not alive(actor.pid), 3, "the actor to end with the run")
        client.close()
    finally:
        processes.close()


def pack_array(values: np.ndarray) -> dict:
    return {"dtype": values.dtype.str, "shape": list(values.shape), "data": values.tobytes()}
