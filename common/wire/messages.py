"""The wire protocol between actors and the learner: msgpack maps with an explicit, versioned schema.

Every message is a map with ``v`` (the protocol version), ``type`` and ``run``. Arrays travel as
``{"dtype": "<f4", "shape": [...], "data": <raw bytes>}``. Decoding is strict: a size limit per type,
known fields of the right kinds, dtype and shape checked against the model or the scenes, finite
values, a known run and version. Anything else raises `ProtocolError` with the reason, which the
learner counts and logs; nothing half-checked is ever applied. docs/protocol.md describes every message.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np
import torch

from common.training.rollout import Rollout

PROTOCOL_VERSION = 1
NUM_ACTIONS = 4
MAX_HELLO_BYTES = 64 * 1024
MAX_STATS_BYTES = 1024 * 1024
MAX_ROLLOUT_BYTES = 64 * 1024 * 1024
MAX_ROLLOUT_STEPS = 10_000
MAX_EPISODES_PER_STATS = 100_000
ACTOR_MODES = ("gradients", "rollouts")


class ProtocolError(ValueError):
    """A message that must not be applied; ``str(error)`` is the reason."""


# --- encoding --------------------------------------------------------------------------------------
def _encode_default(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        array = np.ascontiguousarray(obj)
        return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.data if array.size else b""}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def pack(kind: str, run: str, **fields: Any) -> bytes:
    return msgpack.packb({"v": PROTOCOL_VERSION, "type": kind, "run": run, **fields}, default=_encode_default)


# --- strict decoding -------------------------------------------------------------------------------
def unpack(payload: bytes, kind: str, run: str, max_bytes: int) -> dict:
    """The message map, once its size, framing, version, type and run check out."""
    if len(payload) > max_bytes:
        raise ProtocolError(f"oversized: {len(payload):,} bytes, the limit for {kind} is {max_bytes:,}")
    try:
        message = msgpack.unpackb(payload, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for bad input
        raise ProtocolError(f"malformed: not msgpack ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(message, dict):
        raise ProtocolError(f"malformed: a {type(message).__name__}, not a map")
    if message.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {message.get('v')!r}, this learner speaks {PROTOCOL_VERSION}")
    if message.get("type") != kind:
        raise ProtocolError(f"a {message.get('type')!r} message on the {kind} key")
    if message.get("run") != run:
        raise ProtocolError(f"run {message.get('run')!r}, this is run {run!r}")
    return message


def field(message: Mapping, name: str, kind: type | tuple[type, ...]) -> Any:
    value = message.get(name)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ProtocolError(f"field {name!r}: expected {getattr(kind, '__name__', kind)}, found {type(value).__name__}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ProtocolError(f"field {name!r}: not finite ({value})")
    return value


def count(message: Mapping, name: str, low: int = 0, high: int = 2**62) -> int:
    value = field(message, name, int)
    if not low <= value <= high:
        raise ProtocolError(f"field {name!r}: {value} outside [{low}, {high}]")
    return value


def array(
    message: Mapping,
    name: str,
    dtypes: tuple[str, ...],
    shape: tuple[int | None, ...] | None = None,
    finite: bool = False,
) -> np.ndarray:
    """A read-only array view; None in `shape` accepts any length on that axis."""
    spec = message.get(name)
    if not isinstance(spec, dict) or set(spec) != {"dtype", "shape", "data"}:
        raise ProtocolError(f"field {name!r}: expected an array map with dtype, shape and data")
    dtype, found, data = spec["dtype"], spec["shape"], spec["data"]
    if dtype not in dtypes:
        raise ProtocolError(f"field {name!r}: dtype {dtype!r}, expected one of {', '.join(dtypes)}")
    if not isinstance(found, list) or not all(
        isinstance(n, int) and not isinstance(n, bool) and 0 <= n < 2**31 for n in found
    ):
        raise ProtocolError(f"field {name!r}: bad shape {found!r}")
    if shape is not None and (
        len(found) != len(shape) or any(want is not None and want != got for want, got in zip(shape, found))
    ):
        raise ProtocolError(
            f"field {name!r}: shape {tuple(found)}, expected {tuple('*' if s is None else s for s in shape)}"
        )
    if not isinstance(data, bytes) or len(data) != math.prod(found) * np.dtype(dtype).itemsize:
        raise ProtocolError(
            f"field {name!r}: {len(data) if isinstance(data, bytes) else type(data).__name__} data bytes for shape "
            f"{tuple(found)} of {dtype}"
        )
    values = np.frombuffer(data, dtype=np.dtype(dtype)).reshape(found)
    if finite and not np.isfinite(values).all():
        raise ProtocolError(f"field {name!r}: holds NaN or infinity")
    return values


# --- typed messages --------------------------------------------------------------------------------
class ModelSpec:
    """Names, shapes and dtypes of a model's tensors: what gradients and weights are checked against."""

    def __init__(self, net: torch.nn.Module):
        self.parameters = {name: tuple(p.shape) for name, p in net.named_parameters()}
        self.state = {name: tuple(t.shape) for name, t in net.state_dict().items()}
        self.parameter_bytes = sum(4 * math.prod(s) for s in self.parameters.values())
        self.state_bytes = sum(4 * math.prod(s) for s in self.state.values())

    def tensors(self, message: Mapping, name: str, shapes: dict[str, tuple]) -> dict[str, torch.Tensor]:
        table = message.get(name)
        if not isinstance(table, dict) or not table:
            raise ProtocolError(f"field {name!r}: expected a non-empty map of tensors")
        unknown = set(table) - set(shapes)
        if unknown:
            raise ProtocolError(f"field {name!r}: unknown tensors {sorted(map(str, unknown))[:3]}")
        return {key: torch.from_numpy(array(table, key, ("<f4",), shapes[key], finite=True).copy()) for key in table}


def decode_gradient(payload: bytes, run: str, spec: ModelSpec) -> dict:
    message = unpack(payload, "gradient", run, spec.parameter_bytes + 1024 * 1024)
    kl = message.get("kl")
    return {
        "actor": field(message, "actor", str),
        "incarnation": field(message, "incarnation", str),
        "version": count(message, "version"),
        "frames": count(message, "frames", 1, 10_000_000),
        "kl": None if kl is None else field(message, "kl", float),
        "losses": {k: float(v) for k, v in field(message, "losses", dict).items() if isinstance(v, (int, float))},
        "grads": spec.tensors(message, "grads", spec.parameters),
    }


def decode_weights(payload: bytes, run: str, spec: ModelSpec) -> dict:
    message = unpack(payload, "weights", run, spec.state_bytes + 1024 * 1024)
    state = spec.tensors(message, "state", spec.state)
    if set(state) != set(spec.state):
        raise ProtocolError(f"field 'state': {len(state)} of the model's {len(spec.state)} tensors")
    beta = field(message, "beta", float)
    if beta < 0:
        raise ProtocolError(f"field 'beta': negative ({beta})")
    consumed = {k: v for k, v in field(message, "consumed", dict).items() if isinstance(k, str) and isinstance(v, int)}
    return {
        "incarnation": field(message, "incarnation", str),
        "version": count(message, "version"),
        "beta": beta,
        "published": field(message, "published", float),
        "consumed": consumed,
        "state": state,
    }


def encode_rollout(rollout: Rollout, run: str, actor: str, incarnation: str) -> bytes:
    """By reference the observation fields are int32 state ids, a few bytes per frame; by value they are
    float32 features."""
    observations = ("states", "next_states", "last_states", "goals")
    fields = {
        name: getattr(rollout, name).astype(np.int32 if rollout.by_reference else np.float32) for name in observations
    }
    return pack(
        "rollout",
        run,
        actor=actor,
        incarnation=incarnation,
        version=rollout.version,
        **fields,
        scene_index=rollout.scene_index.astype(np.int32),
        actions=rollout.actions.astype(np.uint8),
        rewards=rollout.rewards.astype(np.float32),
        terminated=rollout.terminated,
        truncated=rollout.truncated,
        behaviour_logits=rollout.behaviour_logits.astype(np.float32),
    )


def decode_rollout(payload: bytes, run: str, num_states: int, num_scenes: int, history: int, feature_dim: int) -> dict:
    message = unpack(payload, "rollout", run, MAX_ROLLOUT_BYTES)
    by_reference = isinstance(message.get("states"), dict) and message["states"].get("dtype") == "<i4"
    tail = (history,) if by_reference else (history, feature_dim)
    dtypes = ("<i4",) if by_reference else ("<f4",)
    states = array(message, "states", dtypes, (None, None, *tail), finite=True)
    steps, envs = states.shape[:2]
    if not (1 <= steps <= MAX_ROLLOUT_STEPS and envs >= 1):
        raise ProtocolError(f"field 'states': {steps} steps of {envs} envs")
    observations = {
        "states": states,
        "next_states": array(message, "next_states", dtypes, (steps, envs, *tail), finite=True),
        "last_states": array(message, "last_states", dtypes, (envs, *tail), finite=True),
        "goals": array(message, "goals", dtypes, (envs, *tail), finite=True),
    }
    if by_reference:
        for name, ids in observations.items():
            if ids.size and (ids.min() < 0 or ids.max() >= num_states):
                raise ProtocolError(f"field {name!r}: state ids outside [0, {num_states})")
        observations = {k: v.astype(np.int64) for k, v in observations.items()}
    scene_index = array(message, "scene_index", ("<i4",), (envs,)).astype(np.int64)
    actions = array(message, "actions", ("|u1",), (steps, envs)).astype(np.int64)
    if scene_index.min() < 0 or scene_index.max() >= num_scenes:
        raise ProtocolError(f"field 'scene_index': outside [0, {num_scenes})")
    if actions.max() >= NUM_ACTIONS:
        raise ProtocolError(f"field 'actions': outside [0, {NUM_ACTIONS})")
    rollout = Rollout(
        **observations,
        scene_index=scene_index,
        actions=actions,
        rewards=array(message, "rewards", ("<f4",), (steps, envs), finite=True).copy(),
        terminated=array(message, "terminated", ("|b1",), (steps, envs)).copy(),
        truncated=array(message, "truncated", ("|b1",), (steps, envs)).copy(),
        behaviour_logits=array(message, "behaviour_logits", ("<f4",), (steps, envs, NUM_ACTIONS), finite=True).copy(),
        version=count(message, "version"),
    )
    return {
        "actor": field(message, "actor", str),
        "incarnation": field(message, "incarnation", str),
        "version": rollout.version,
        "frames": rollout.frames,
        "rollout": rollout,
    }


def decode_stats(payload: bytes, run: str, num_scenes: int) -> dict:
    message = unpack(payload, "stats", run, MAX_STATS_BYTES)
    episodes = field(message, "episodes", list)
    if len(episodes) > MAX_EPISODES_PER_STATS:
        raise ProtocolError(f"field 'episodes': {len(episodes)} entries")
    checked = []
    for entry in episodes:
        if not (
            isinstance(entry, list)
            and len(entry) == 6
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in entry)
        ):
            raise ProtocolError("field 'episodes': each entry is [scene, goal, length, shortest, reward, max_value]")
        scene, goal, length, shortest, reward, max_value = entry
        if not (
            isinstance(scene, int)
            and 0 <= scene < num_scenes
            and isinstance(goal, int)
            and isinstance(length, int)
            and isinstance(shortest, int)
        ):
            raise ProtocolError(f"field 'episodes': bad entry {entry!r}")
        if not (math.isfinite(reward) and (math.isfinite(max_value) or max_value == -math.inf)):
            raise ProtocolError("field 'episodes': reward or max value not finite")
        checked.append((scene, goal, length, shortest, float(reward), float(max_value)))
    latencies = field(message, "weight_latencies", list)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in latencies):
        raise ProtocolError("field 'weight_latencies': expected finite numbers")
    return {
        "actor": field(message, "actor", str),
        "frames": count(message, "frames"),
        "frames_per_second": field(message, "frames_per_second", float),
        "bytes_sent": count(message, "bytes_sent"),
        "version": count(message, "version"),
        "episodes": checked,
        "weight_latencies": [float(v) for v in latencies],
    }


def decode_hello(payload: bytes, run: str) -> dict:
    message = unpack(payload, "hello", run, MAX_HELLO_BYTES)
    mode = field(message, "mode", str)
    if mode not in ACTOR_MODES:
        raise ProtocolError(f"field 'mode': {mode!r}, expected one of {', '.join(ACTOR_MODES)}")
    return {
        "actor": field(message, "actor", str),
        "mode": mode,
        "envs": count(message, "envs", 1, 100_000),
        "host": field(message, "host", str),
        "pid": count(message, "pid"),
    }
