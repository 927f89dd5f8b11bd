"""The wire protocol: round trips, strict rejection of bad input, and V-trace against a numpy reference."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
import torch

from common.agents.losses import discounted_returns, vtrace_targets
from common.agents.registry import build_network
from common.env.episodes import Episode
from common.training.config import load_config
from common.training.rollout import Rollout
from common.wire.keys import Keys
from common.wire.messages import (
    FRAME,
    DashboardRef,
    Finished,
    Gradient,
    Hello,
    ModelSpec,
    ProtocolError,
    RolloutMessage,
    SceneRef,
    Stats,
    Status,
    Weights,
    Welcome,
    decode_finished,
    decode_gradient,
    decode_hello,
    decode_rollout,
    decode_stats,
    decode_status,
    decode_weights,
    decode_welcome,
    encode_finished,
    encode_gradient,
    encode_hello,
    encode_rollout,
    encode_stats,
    encode_status,
    encode_weights,
    encode_welcome,
    pack,
)
from learner.gradient_sum import GradientSum
from tests.service import frame, split_frame

RUN = "test-run"


def small_net():
    return build_network("zhu", feature_dim=8, history=2, num_scenes=2)


def gradient_message(net, **changes) -> dict:
    fields = {
        "actor": "a0",
        "incarnation": "i0",
        "version": 3,
        "frames": 80,
        "kl": None,
        "losses": {"loss": 1.0},
        "grads": {n: torch.full_like(p, 0.5) for n, p in net.named_parameters()},
        "token": "t0",
    }
    fields.update(changes)
    return fields


def rollout(steps=5, envs=3, history=2) -> Rollout:
    rng = np.random.default_rng(0)
    ids = lambda *shape: rng.integers(0, 40, (*shape, history))  # noqa: E731
    return Rollout(
        states=ids(steps, envs),
        next_states=ids(steps, envs),
        last_states=ids(envs),
        goals=ids(envs),
        scene_index=np.array([0, 1, 1][:envs]),
        actions=rng.integers(0, 4, (steps, envs)),
        rewards=rng.normal(size=(steps, envs)).astype(np.float32),
        terminated=rng.random((steps, envs)) < 0.2,
        truncated=np.zeros((steps, envs), bool),
        behaviour_logits=rng.normal(size=(steps, envs, 4)).astype(np.float32),
        version=7,
    )


def test_gradient_round_trip_and_rejections():
    net = small_net()
    spec = ModelSpec(net)
    good = encode_gradient(RUN, Gradient(**gradient_message(net)), "bf16")
    decoded = decode_gradient(good, RUN, spec)
    assert decoded.version == 3 and decoded.frames == 80
    for name, p in net.named_parameters():
        assert torch.equal(decoded.grads[name].float(), torch.full_like(p, 0.5))
    header, data = split_frame(good)

    name, param = next(iter(net.named_parameters()))
    cases = {
        "shorter than a frame": good[:3],
        "a header of": FRAME.pack(len(good)) + good[FRAME.size :],
        "not msgpack": frame(b"\xc1\xff\x00garbage", data),
        "bytes of tensors": good[:-2],  # truncated
        "oversized": good + b"x" * (spec.parameter_bytes + 2 * 1024 * 1024),
        "names the model does not have": frame({**header, "tensors": ["nope.weight"]}, data),
        "not in the model's order": frame({**header, "tensors": header["tensors"][::-1]}, data),
        "field 'dtype'": frame({**header, "dtype": "fp8"}, data),
        "a gradient of no tensors": frame({**header, "tensors": []}, b""),
        "run": frame({**header, "run": "another-run"}, data),
        "a 'rollout' message": frame({**header, "type": "rollout"}, data),
        "field 'version'": encode_gradient(RUN, Gradient(**gradient_message(net, version=-1)), "bf16"),
        "protocol version 99": frame({**header, "v": 99}, data),
    }
    for expected, payload in cases.items():
        with pytest.raises(ProtocolError, match=expected) as refused:
            decode_gradient(payload, RUN, spec)
        assert "\n" not in str(refused.value)  # one line, for the learner's log
    wrong_shape = encode_gradient(RUN, Gradient(**gradient_message(net, grads={name: torch.zeros(3, 3)})), "fp32")
    with pytest.raises(ProtocolError, match="bytes of tensors"):
        decode_gradient(wrong_shape, RUN, spec)


def test_framed_tensors_are_read_in_place_in_half_the_bytes_in_bfloat16():
    net = small_net()
    spec = ModelSpec(net)
    grads = {n: torch.randn_like(p) for n, p in net.named_parameters()}
    full = encode_gradient(RUN, Gradient("a0", "i0", 3, 80, None, {}, grads), "fp32")
    half = encode_gradient(RUN, Gradient("a0", "i0", 3, 80, None, {}, grads), "bf16")
    assert len(half) < 0.55 * len(full)
    exact, rounded = decode_gradient(full, RUN, spec), decode_gradient(half, RUN, spec)
    blob = np.frombuffer(half, np.uint8)
    for name, g in grads.items():
        assert torch.equal(exact.grads[name], g)
        assert rounded.grads[name].dtype == torch.bfloat16 and torch.equal(rounded.grads[name], g.to(torch.bfloat16))
        # a view of the received bytes, not a copy
        offset = rounded.grads[name].data_ptr() - blob.ctypes.data
        assert 0 < offset < len(half)


def test_a_gradient_with_nan_or_infinity_is_refused_and_the_sum_is_unchanged_bit_for_bit():
    net = small_net()
    spec = ModelSpec(net)
    gradient_sum = GradientSum(dict(net.named_parameters()), max_norm=40.0)
    ones = {n: torch.full_like(p, 0.5) for n, p in net.named_parameters()}
    gradient_sum.add(ones, 80, None, {"loss": 1.0})
    before = [g.clone() for g in gradient_sum.update().grads]
    name = next(iter(ones))
    for bad in (float("nan"), float("inf"), 1e38):  # 1e38: finite, but its norm overflows float32
        values = {**ones, name: torch.full_like(ones[name], bad)}
        encoded = encode_gradient(RUN, Gradient(**gradient_message(net, grads=values)), "bf16")
        decoded = decode_gradient(encoded, RUN, spec)
        with pytest.raises(ProtocolError, match="NaN or infinity"):
            gradient_sum.add(decoded.grads, 80, None, {"loss": 1.0})
        assert gradient_sum.count == 1
    with pytest.raises(ProtocolError, match="loss is nan"):
        gradient_sum.add(ones, 80, None, {"loss": float("nan")})
    after = gradient_sum.update()
    assert gradient_sum.count == 1 and after.frames == 80
    assert all(torch.equal(a, b) for a, b in zip(after.grads, before, strict=True))


def test_the_sum_is_each_widened_gradient_clipped_with_its_float32_norms_and_added_bit_for_bit(monkeypatch):
    """The learner takes the norms of the bfloat16 values and sums block by block; the step must be what
    widening each gradient, clipping each tensor with its float32 norm and adding it to the whole buffer
    gives, to the last bit, whichever tensors are clipped or just below the clip."""
    monkeypatch.setattr("learner.gradient_sum.BLOCK", 7)  # blocks that split tensors, and one left short
    net = small_net()
    spec = ModelSpec(net)
    max_norm = 1.0
    gradient_sum = GradientSum(dict(net.named_parameters()), max_norm=max_norm)
    expected = {n: torch.zeros_like(p) for n, p in net.named_parameters()}
    clipped = near = 0
    for i in range(6):
        grads = {}
        for n, p in net.named_parameters():
            g = torch.randn_like(p)
            # norms at 0.5x to 1.5x the clip, some within bfloat16's rounding of it
            grads[n] = g / g.norm() * max_norm * (0.5 + torch.rand(()).item()) if i % 2 else g / g.norm() * 0.999
        encoded = encode_gradient(RUN, Gradient(**gradient_message(net, grads=grads)), "bf16")
        decoded = decode_gradient(encoded, RUN, spec)
        gradient_sum.add(decoded.grads, 80, None, {"loss": 1.0})
        for n, g in decoded.grads.items():
            widened = g.float()
            norm = torch.linalg.vector_norm(widened)
            scale = (max_norm / norm).clamp(max=1.0).item()
            clipped += scale < 1.0
            near += 0.99 < norm.item() < 1.01
            expected[n].add_(widened, alpha=scale)
    assert clipped and near
    summed = [g.clone() for g in gradient_sum.update().grads]  # the update's views are of one buffer, reused
    assert all(torch.equal(s, expected[n]) for s, n in zip(summed, expected, strict=True))
    again = gradient_sum.update().grads  # the same step read twice
    assert all(torch.equal(a, s) for a, s in zip(again, summed, strict=True))


def test_the_sum_of_gradients_is_each_clipped_per_tensor_then_added():
    net = small_net()
    spec = ModelSpec(net)
    names = [n for n, _ in net.named_parameters()]
    gradient_sum = GradientSum(dict(net.named_parameters()), max_norm=1.0)
    first = {n: torch.randn_like(p) for n, p in net.named_parameters()}
    partial = {n: torch.randn_like(p) * 1e-3 for n, p in list(net.named_parameters())[:2]}  # the rest took no part
    for grads, kl in ((first, 0.25), (partial, 0.75)):
        decoded = decode_gradient(encode_gradient(RUN, Gradient("a0", "i0", 3, 80, kl, {}, grads), "fp32"), RUN, spec)
        gradient_sum.add(decoded.grads, 80, kl, {"loss": 1.0})
    update = gradient_sum.update()
    assert update.frames == 160 and update.kl == 0.5 and gradient_sum.count == 2
    for name, summed in zip(names, update.grads):
        clipped = first[name] * min(1.0, 1.0 / first[name].norm().item())
        expected = clipped + partial[name] * min(1.0, 1.0 / partial[name].norm().item()) if name in partial else clipped
        assert torch.allclose(summed, expected, rtol=1e-6, atol=1e-7), name
    gradient_sum.clear()
    assert gradient_sum.count == 0 and gradient_sum.update().frames == 0
    assert all(g is None for g in gradient_sum.update().grads)


def test_rollout_by_reference_and_by_value():
    original = rollout()
    payload = encode_rollout(RUN, RolloutMessage("a0", "i0", original))
    assert len(payload) / original.frames < 1024  # by reference: well under 1 KB per frame
    back = decode_rollout(payload, RUN, num_states=40, num_scenes=2, history=2, feature_dim=8).rollout
    for field in (
        "states",
        "next_states",
        "last_states",
        "goals",
        "scene_index",
        "actions",
        "rewards",
        "terminated",
        "truncated",
        "behaviour_logits",
    ):
        np.testing.assert_array_equal(getattr(back, field), getattr(original, field))
    assert back.version == 7 and back.by_reference

    table = np.random.default_rng(1).normal(size=(40, 8)).astype(np.float32)
    by_value = decode_rollout(
        encode_rollout(RUN, RolloutMessage("a0", "i0", original.by_value(table))), RUN, 40, 2, 2, 8
    )
    by_value = by_value.rollout
    np.testing.assert_array_equal(by_value.states, table[original.states])
    assert not by_value.by_reference

    with pytest.raises(ProtocolError, match="state ids outside"):
        decode_rollout(payload, RUN, num_states=10, num_scenes=2, history=2, feature_dim=8)
    with pytest.raises(ProtocolError, match="shape"):
        decode_rollout(payload, RUN, num_states=40, num_scenes=2, history=4, feature_dim=8)
    with pytest.raises(ProtocolError, match="scene_index"):
        decode_rollout(payload, RUN, num_states=40, num_scenes=1, history=2, feature_dim=8)


def test_weights_stats_and_hello_are_checked():
    net = small_net()
    spec = ModelSpec(net)
    state = net.state_dict()
    weights = decode_weights(encode_weights(RUN, Weights("i0", 5, 0.0, 1.0, {"a0": 2}, state), "fp32"), RUN, spec)
    assert weights.consumed == {"a0": 2} and all(torch.equal(weights.state[k], v) for k, v in state.items())
    partial = dict(list(state.items())[:2])
    with pytest.raises(ProtocolError, match="of the model's"):
        decode_weights(encode_weights(RUN, Weights("i0", 5, 0.0, 1.0, {}, partial), "bf16"), RUN, spec)
    name = next(iter(state))
    for bad in (float("nan"), float("-inf")):
        poisoned = {**state, name: torch.full_like(state[name], bad)}
        with pytest.raises(ProtocolError, match="NaN or infinity"):
            decode_weights(encode_weights(RUN, Weights("i0", 5, 0.0, 1.0, {}, poisoned), "bf16"), RUN, spec)

    stats = pack(
        "stats",
        RUN,
        actor="a0",
        frames=10,
        frames_per_second=5.0,
        bytes_sent=100,
        version=1,
        episodes=[[0, 3, 7, 4, 9.3, 1.5, False]],
        weight_latencies=[0.01],
        token="t0",
    )
    assert decode_stats(stats, RUN, num_scenes=1).episodes == (Episode(0, 3, 7, 4, 9.3, 1.5),)
    with pytest.raises(ProtocolError, match="episodes"):
        decode_stats(stats, RUN, num_scenes=0)
    for entry in ([0, 3, 7, 4, 9.3, 1.5], [0, 3, 7, 4, 9.3, 1.5, 1]):  # protocol 4's episode; a number for the flag
        unflagged = msgpack.unpackb(stats)
        unflagged["episodes"] = [entry]
        with pytest.raises(ProtocolError, match="curriculum"):
            decode_stats(msgpack.packb(unflagged), RUN, num_scenes=1)
    with pytest.raises(ProtocolError, match="mode"):
        decode_hello(pack("hello", RUN, actor="a0", mode="telepathy", envs=4, host="h", pid=1), RUN)


def test_every_message_decodes_to_what_was_encoded():
    """Each message type's encoder and decoder are a pair: what a sender encodes, the receiver gets back."""
    net = small_net()
    spec = ModelSpec(net)
    hello = Hello("a0", "rollouts", 16, "host-1", 4242)
    assert decode_hello(encode_hello(RUN, hello), RUN) == hello
    welcome = Welcome(
        incarnation="i0",
        actor_index=3,
        config=load_config(None, {"agent": "vusfa", "history": 2, "actor_envs": 8}),
        scenes=(SceneRef("kitchen", "abc123", 40, "/scenes/kitchen.h5"),),
        tasks=((0, 7), (0, 12)),
        version=11,
        dashboard=DashboardRef("rerun+http://127.0.0.1:9876/proxy", "run-1234"),
    )
    assert decode_welcome(encode_welcome(RUN, welcome), RUN) == welcome
    assert decode_welcome(encode_welcome(RUN, Welcome(**{**vars(welcome), "dashboard": None})), RUN).dashboard is None
    state = {k: v.clone() for k, v in net.state_dict().items()}
    weights = decode_weights(encode_weights(RUN, Weights("i0", 5, 0.25, 12.5, {"a0": 2}, state), "fp32"), RUN, spec)
    assert (weights.incarnation, weights.version, weights.beta, weights.published, weights.consumed) == (
        "i0",
        5,
        0.25,
        12.5,
        {"a0": 2},
    )
    assert all(torch.equal(weights.state[k], v) for k, v in state.items())
    grads = {n: torch.full_like(p, 0.5) for n, p in net.named_parameters()}
    encoded = encode_gradient(RUN, Gradient("a0", "i0", 3, 80, 0.1, {"loss": 1.5}, grads), "fp32")
    gradient = decode_gradient(encoded, RUN, spec)
    assert (gradient.actor, gradient.version, gradient.frames, gradient.kl, gradient.losses) == (
        "a0",
        3,
        80,
        0.1,
        {"loss": 1.5},
    )
    assert all(torch.equal(gradient.grads[k], v) for k, v in grads.items())
    stats = Stats(
        "a0",
        100,
        50.0,
        2048,
        7,
        (Episode(0, 3, 7, 4, 9.3, 1.5), Episode(1, 2, 5, 5, 9.6, -1.0, curriculum=True)),
        (0.01,),
    )
    assert decode_stats(encode_stats(RUN, stats), RUN, num_scenes=2) == stats
    status = Status(
        incarnation="i0",
        version=9,
        frames=900,
        updates=9,
        beta=0.0,
        actors={"a0": {"alive": True, "frames": 10}},
        policy_lag={"min": 0.0, "mean": 1.0, "max": 2.0},
        rejected={"stats": 1},
        rejections=[{"sender": "x", "kind": "stats", "reason": "malformed", "time": 1.0}],
        dropped={"stale": 2},
        frames_dropped=20,
        frames_verified=700,
        frames_claimed=200,
        bytes_received={"gradients": 4096},
        queue_depth=0,
        losses={"loss": 0.5},
    )
    assert decode_status(encode_status(RUN, status), RUN) == status
    assert decode_finished(encode_finished(RUN, Finished("a1b2", 9)), RUN) == Finished("a1b2", 9)


def test_a_welcome_with_a_config_the_actor_cannot_run_is_refused():
    welcome = pack(
        "welcome",
        RUN,
        incarnation="i0",
        actor_index=0,
        config={"agent": "nope"},
        scenes=[],
        tasks=[],
        version=0,
        dashboard=None,
    )
    with pytest.raises(ProtocolError, match="agent must be one of"):
        decode_welcome(welcome, RUN)
    with pytest.raises(ProtocolError, match="a 'gradient' message"):
        decode_finished(pack("gradient", RUN, version=1), RUN)


def test_run_and_actor_names_are_key_safe():
    assert Keys("demo").gradients("a0") == "usfnav/demo/gradients/a0"
    for bad in ("a/b", "x*", "", "a b"):
        with pytest.raises(ValueError, match="run name"):
            Keys(bad)


def numpy_vtrace(behaviour, target, actions, rewards, discounts, values, bootstrap):
    """IMPALA's recursion, written out step by step."""

    def log_softmax(x):
        return x - np.log(np.exp(x - x.max(-1, keepdims=True)).sum(-1, keepdims=True)) - x.max(-1, keepdims=True)

    steps = rewards.shape[0]
    pick = lambda lp: np.take_along_axis(lp, actions[..., None], -1)[..., 0]  # noqa: E731
    rho = np.exp(pick(log_softmax(target)) - pick(log_softmax(behaviour)))
    rho_clipped, c = np.minimum(rho, 1.0), np.minimum(rho, 1.0)
    vs = np.zeros_like(values)
    for t in range(steps):
        total = np.zeros_like(bootstrap)
        for s in range(t, steps):
            weight = np.prod([discounts[k] * c[k] for k in range(t, s)], axis=0) if s > t else 1.0
            next_value = values[s + 1] if s + 1 < steps else bootstrap
            total += weight * rho_clipped[s] * (rewards[s] + discounts[s] * next_value - values[s])
        vs[t] = values[t] + total
    next_vs = np.concatenate([vs[1:], bootstrap[None]])
    return vs, rho_clipped * (rewards + discounts * next_vs - values)


def test_vtrace_matches_the_reference_and_reduces_to_n_step_returns_on_policy():
    rng = np.random.default_rng(3)
    steps, envs = 6, 4
    behaviour, target = rng.normal(size=(2, steps, envs, 4)).astype(np.float32)
    actions = rng.integers(0, 4, (steps, envs))
    rewards = rng.normal(size=(steps, envs)).astype(np.float32)
    done = rng.random((steps, envs)) < 0.25
    discounts = (0.99 * ~done).astype(np.float32)
    values, bootstrap = rng.normal(size=(steps, envs)).astype(np.float32), rng.normal(size=envs).astype(np.float32)
    t = torch.from_numpy
    vs, advantage = vtrace_targets(
        t(behaviour), t(target), t(actions), t(rewards), t(discounts), t(values), t(bootstrap)
    )
    want_vs, want_advantage = numpy_vtrace(behaviour, target, actions, rewards, discounts, values, bootstrap)
    np.testing.assert_allclose(vs.numpy(), want_vs, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(advantage.numpy(), want_advantage, rtol=1e-5, atol=1e-5)

    on_vs, on_advantage = vtrace_targets(
        t(target), t(target), t(actions), t(rewards), t(discounts), t(values), t(bootstrap)
    )
    returns = discounted_returns(t(rewards), t(done), t(bootstrap), 0.99)
    torch.testing.assert_close(on_vs, returns)
    torch.testing.assert_close(on_advantage, returns - t(values))
