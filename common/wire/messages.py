"""The wire protocol between actors and the learner: msgpack maps with an explicit, versioned schema.

Every message is a map with ``v`` (the protocol version), ``type`` and ``run``. Each type has a frozen
dataclass and an encode/decode pair here; senders call the encoder, receivers the decoder. Arrays travel as
``{"dtype": "<f4", "shape": [...], "data": <raw bytes>}``. Gradients and weights, millions of values, are
*framed* instead: a 4-byte header length, the msgpack header map, then their tensors end to end in the
model's order (bfloat16 or float32), which the receiver reads in place with `torch.frombuffer`, without a
copy. Decoding is strict: a size limit per type, known fields of the right kinds, dtype and shape checked
against the model or the scenes, finite values (a gradient's where the learner takes its norms, before it
touches anything), a known run and version. Anything else raises `ProtocolError` with the reason, which the
learner counts and logs; nothing half-checked is ever applied. docs/protocol.md describes every message.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import warnings
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np
import torch

from common.env.episodes import Episode
from common.logs import one_line, shown
from common.scenes.format import NUM_ACTIONS
from common.training.config import ACTOR_MODES, TrainConfig, load_config
from common.training.precision import WIRE_DTYPES
from common.training.rollout import Rollout
from common.wire.keys import NAME

# 2: float tensors may be bfloat16 ("bf16"). 3: a hello may leave mode and envs to the run and may carry a
# proof of identity; the welcome's token rides in every update and stats; a gradient's losses and kl are
# bounded; the status tells verified frames from claimed ones. 6: gradients and weights are framed.
PROTOCOL_VERSION = 6
MAX_HELLO_BYTES = 64 * 1024
MAX_WELCOME_BYTES = 16 * 1024 * 1024
MAX_CONTROL_BYTES = 64 * 1024
MAX_STATUS_BYTES = 1 << 30
MAX_STATS_BYTES = 1024 * 1024
MAX_ROLLOUT_BYTES = 64 * 1024 * 1024
MAX_ROLLOUT_STEPS = 10_000
MAX_EPISODES_PER_STATS = 100_000
MAX_HOST_CHARS = 255
MAX_TOKEN_CHARS = 64
MAX_LOSSES = 16  # named losses in a gradient, for the status line
MAX_KL = 1e4  # nats; vusfa's KL feeds the dual ascent on beta, so a huge claimed one would poison beta


class ProtocolError(ValueError):
    """A message that must not be applied; ``str(error)`` is the reason, at most REASON_CHARS long."""

    def __init__(self, reason: str):
        super().__init__(one_line(reason))


# --- encoding --------------------------------------------------------------------------------------
def _encode_default(obj: Any) -> Any:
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
        raise ProtocolError(f"malformed: not msgpack ({exc.__class__.__name__}: {shown(str(exc))})") from None
    if not isinstance(message, dict):
        raise ProtocolError(f"malformed: a {type(message).__name__}, not a map")
    version = message.get("v")
    if type(version) is not int or version != PROTOCOL_VERSION:  # True == 1 and 2.0 == 2 in Python
        raise ProtocolError(f"protocol version {shown(version)}, this side speaks {PROTOCOL_VERSION}")
    if message.get("type") != kind:
        raise ProtocolError(f"a {shown(message.get('type'))} message on the {kind} key")
    if message.get("run") != run:
        raise ProtocolError(f"run {shown(message.get('run'))}, this is run {run!r}")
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
        raise ProtocolError(f"field {name!r}: {shown(value)} outside [{low}, {high}]")
    return value


def array(
    message: Mapping,
    name: str,
    dtypes: tuple[str, ...],
    shape: tuple[int | None, ...] | None = None,
    finite: bool = False,
) -> np.ndarray:
    """A read-only array view; None in `shape` accepts any length on that axis."""
    dtype, found, data = checked_array(message, name, dtypes, shape)
    values = np.frombuffer(data, dtype=np.dtype(dtype)).reshape(found)
    if finite and not np.isfinite(values).all():
        raise ProtocolError(f"field {name!r}: holds NaN or infinity")
    return values


def checked_array(
    message: Mapping, name: str, dtypes: tuple[str, ...], shape: tuple[int | None, ...] | None
) -> tuple[str, list[int], bytes]:
    """An array map's dtype, shape and data, once they agree with each other and with what is expected."""
    spec = message.get(name)
    if not isinstance(spec, dict) or set(spec) != {"dtype", "shape", "data"}:
        raise ProtocolError(f"field {name!r}: expected an array map with dtype, shape and data")
    dtype, found, data = spec["dtype"], spec["shape"], spec["data"]
    if dtype not in dtypes:
        raise ProtocolError(f"field {name!r}: dtype {shown(dtype)}, expected one of {', '.join(dtypes)}")
    if not isinstance(found, list) or not all(
        isinstance(n, int) and not isinstance(n, bool) and 0 <= n < 2**31 for n in found
    ):
        raise ProtocolError(f"field {name!r}: bad shape {shown(found)}")
    if shape is not None and (
        len(found) != len(shape) or any(want is not None and want != got for want, got in zip(shape, found))
    ):
        raise ProtocolError(
            f"field {name!r}: shape {tuple(found)}, expected {tuple('*' if s is None else s for s in shape)}"
        )
    item_size = np.dtype(dtype).itemsize
    if not isinstance(data, bytes) or len(data) != math.prod(found) * item_size:
        raise ProtocolError(
            f"field {name!r}: {len(data) if isinstance(data, bytes) else type(data).__name__} data bytes for shape "
            f"{tuple(found)} of {dtype}"
        )
    return dtype, found, data


# --- framed messages: a header, then tensors end to end -----------------------------------------------
FRAME = struct.Struct("<I")  # the header's length in bytes
MAX_HEADER_BYTES = 1024 * 1024
# a frame's tensors are read-only views of the received bytes, never written: torch's one warning about a buffer
# it cannot mark read-only says nothing to a user
warnings.filterwarnings("ignore", message="The given buffer is not writable", category=UserWarning)


def pack_framed(kind: str, run: str, tensors: Mapping[str, torch.Tensor], wire: str, **fields: Any) -> bytes:
    """A framed message: `fields` and the names of `tensors` in the header, their values end to end after it
    in the wire's format (`wire_precision`), in the order given, which must be the model's."""
    blob = torch.empty(sum(t.numel() for t in tensors.values()), dtype=WIRE_DTYPES[wire])
    offset = 0
    for tensor in tensors.values():
        blob[offset : offset + tensor.numel()].copy_(tensor.detach().reshape(-1))
        offset += tensor.numel()
    header = pack(kind, run, dtype=wire, tensors=list(tensors), **fields)
    return b"".join((FRAME.pack(len(header)), header, blob.view(torch.uint8).numpy().data))


def unpack_header(payload: bytes, kind: str, run: str, max_bytes: int) -> tuple[dict, memoryview]:
    """A framed message's header, once it checks out as `unpack` checks a message, and the bytes after it."""
    if len(payload) > max_bytes:
        raise ProtocolError(f"oversized: {len(payload):,} bytes, the limit for {kind} is {max_bytes:,}")
    if len(payload) < FRAME.size:
        raise ProtocolError(f"malformed: {len(payload)} bytes, shorter than a frame's header length")
    (header_bytes,) = FRAME.unpack_from(payload)
    if header_bytes > min(MAX_HEADER_BYTES, len(payload) - FRAME.size):
        raise ProtocolError(f"malformed: a header of {header_bytes:,} bytes in a frame of {len(payload):,}")
    view = memoryview(payload)
    message = unpack(view[FRAME.size : FRAME.size + header_bytes], kind, run, MAX_HEADER_BYTES)
    return message, view[FRAME.size + header_bytes :]


def unpack_framed(
    payload: bytes, kind: str, run: str, max_bytes: int, shapes: Mapping[str, tuple]
) -> tuple[dict, dict[str, torch.Tensor]]:
    """A framed message's header, and its tensors by name as read-only views of `payload` in the wire's format,
    once the header checks out, every name is one of `shapes` and in its order, and the bytes are exactly theirs."""
    message, data = unpack_header(payload, kind, run, max_bytes)
    wire = message.get("dtype")
    if not isinstance(wire, str) or wire not in WIRE_DTYPES:
        raise ProtocolError(f"field 'dtype': {shown(wire)}, expected one of {', '.join(WIRE_DTYPES)}")
    names = field(message, "tensors", list)
    order = {name: i for i, name in enumerate(shapes)}
    if not all(isinstance(n, str) and n in order for n in names):
        raise ProtocolError(f"field 'tensors': names the model does not have, such as {shown(names[:1])}")
    if any(order[a] >= order[b] for a, b in zip(names, names[1:])):
        raise ProtocolError("field 'tensors': not in the model's order, or named twice")
    dtype = WIRE_DTYPES[wire]
    sizes = [math.prod(shapes[n]) for n in names]
    if len(data) != sum(sizes) * dtype.itemsize:
        raise ProtocolError(
            f"malformed: {len(data):,} bytes of tensors, {sum(sizes) * dtype.itemsize:,} for the {len(names)} it names"
        )
    values = torch.frombuffer(data, dtype=dtype) if len(data) else torch.zeros(0, dtype=dtype)
    tensors, offset = {}, 0
    for name, size in zip(names, sizes):
        tensors[name] = values[offset : offset + size].view(shapes[name])
        offset += size
    return message, tensors


class ModelSpec:
    """Names, shapes and dtypes of a model's tensors, in its order: what gradients and weights are checked
    against."""

    def __init__(self, net: torch.nn.Module):
        self.parameters = {name: tuple(p.shape) for name, p in net.named_parameters()}
        self.state = {name: tuple(t.shape) for name, t in net.state_dict().items()}
        self.parameter_bytes = sum(4 * math.prod(s) for s in self.parameters.values())
        self.state_bytes = sum(4 * math.prod(s) for s in self.state.values())
        self.max_gradient_bytes = self.parameter_bytes + MAX_HEADER_BYTES + FRAME.size  # float32 values at most
        self.max_weights_bytes = self.state_bytes + MAX_HEADER_BYTES + FRAME.size


# --- hello and welcome: an actor registers ---------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Hello:
    actor: str
    mode: str  # one of ACTOR_MODES, or "" for the run's
    envs: int  # 0 for the run's actor_envs
    host: str
    pid: int
    # the secure profile: {} asks for a nonce, then {certificate, signature, nonce} (common/wire/identity.py)
    proof: dict | None = None


def encode_hello(run: str, hello: Hello) -> bytes:
    return pack("hello", run, **dataclasses.asdict(hello))


def decode_hello(payload: bytes, run: str) -> Hello:
    message = unpack(payload, "hello", run, MAX_HELLO_BYTES)
    mode = field(message, "mode", str)
    if mode not in (*ACTOR_MODES, ""):
        raise ProtocolError(f"field 'mode': {shown(mode)}, expected one of {', '.join(ACTOR_MODES)} or ''")
    actor = field(message, "actor", str)
    if not NAME.match(actor):
        raise ProtocolError(f"field 'actor': {shown(actor)} is not 1 to 64 of A-Z a-z 0-9 . _ -")
    host = field(message, "host", str)
    if len(host) > MAX_HOST_CHARS:
        raise ProtocolError(f"field 'host': {len(host):,} characters, at most {MAX_HOST_CHARS}")
    proof = message.get("proof")
    if proof is not None and not isinstance(proof, dict):
        raise ProtocolError("field 'proof': expected a map or nil")
    envs, pid = count(message, "envs", 0, 100_000), count(message, "pid")
    return Hello(actor=actor, mode=mode, envs=envs, host=host, pid=pid, proof=proof)


def encode_challenge(run: str, nonce: bytes) -> bytes:
    """The learner's reply to a hello that asks for a nonce (its proof an empty map)."""
    return pack("challenge", run, nonce=nonce)


def decode_challenge(payload: bytes, run: str) -> bytes:
    """The nonce of a challenge, for the actor's second hello to sign."""
    nonce = field(unpack(payload, "challenge", run, MAX_HELLO_BYTES), "nonce", bytes)
    if len(nonce) > 1024:
        raise ProtocolError(f"field 'nonce': {len(nonce):,} bytes, at most 1024")
    return nonce


@dataclasses.dataclass(frozen=True)
class SceneRef:
    """A scene of the run, found on an actor's host by its content."""

    name: str
    content_hash: str
    states: int
    path: str  # where the learner read it


@dataclasses.dataclass(frozen=True)
class DashboardRef:
    url: str  # the learner's rerun gRPC server
    recording_id: str


@dataclasses.dataclass(frozen=True)
class Welcome:
    incarnation: str
    actor_index: int
    config: TrainConfig
    scenes: tuple[SceneRef, ...]
    tasks: tuple[tuple[int, int], ...]
    version: int
    dashboard: DashboardRef | None
    token: str = ""  # this registration's secret: every update and stats message carries it


def encode_welcome(run: str, welcome: Welcome) -> bytes:
    fields = dataclasses.asdict(welcome)
    fields["config"] = welcome.config.to_dict()
    return pack("welcome", run, **fields)


def decode_welcome(payload: bytes, run: str) -> Welcome:
    message = unpack(payload, "welcome", run, MAX_WELCOME_BYTES)
    try:
        config = load_config(None, field(message, "config", dict))
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"field 'config': {exc}") from None
    scenes = []
    for entry in field(message, "scenes", list):
        if not isinstance(entry, dict):
            raise ProtocolError("field 'scenes': each entry is a map")
        scenes.append(
            SceneRef(
                field(entry, "name", str),
                field(entry, "content_hash", str),
                count(entry, "states", 1),
                field(entry, "path", str),
            )
        )
    tasks = field(message, "tasks", list)
    if not all(
        isinstance(t, list) and len(t) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in t)
        for t in tasks
    ):
        raise ProtocolError("field 'tasks': each entry is [scene, goal]")
    dashboard = message.get("dashboard")
    if dashboard is not None:
        if not isinstance(dashboard, dict):
            raise ProtocolError("field 'dashboard': expected a map or nil")
        dashboard = DashboardRef(field(dashboard, "url", str), field(dashboard, "recording_id", str))
    return Welcome(
        incarnation=field(message, "incarnation", str),
        actor_index=count(message, "actor_index"),
        config=config,
        scenes=tuple(scenes),
        tasks=tuple((s, g) for s, g in tasks),
        version=count(message, "version"),
        dashboard=dashboard,
        token=token(message),
    )


def token(message: Mapping) -> str:
    value = field(message, "token", str)
    if len(value) > MAX_TOKEN_CHARS:
        raise ProtocolError(f"field 'token': {len(value):,} characters, at most {MAX_TOKEN_CHARS}")
    return value


# --- weights: the learner to every actor -----------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Weights:
    incarnation: str
    version: int
    beta: float
    published: float  # the learner's wall clock when it encoded them, for the weight latency
    consumed: dict[str, int]  # per actor: its updates taken off the queue (flow control); absent: none
    state: dict[str, torch.Tensor]


def encode_weights(run: str, weights: Weights, wire: str) -> bytes:
    fields = {f.name: getattr(weights, f.name) for f in dataclasses.fields(weights) if f.name != "state"}
    return pack_framed("weights", run, weights.state, wire, **fields)


def decode_weights(payload: bytes, run: str, spec: ModelSpec) -> Weights:
    """Weights whose `state` are read-only views of `payload` in the wire's format (load them with
    `load_state_dict`, which copies them)."""
    message, state = unpack_framed(payload, "weights", run, spec.max_weights_bytes, spec.state)
    if len(state) != len(spec.state):
        raise ProtocolError(f"field 'tensors': {len(state)} of the model's {len(spec.state)} tensors")
    norms = torch.stack([torch.linalg.vector_norm(t, dtype=torch.float32) for t in state.values()])
    if not torch.isfinite(norms).all():
        raise ProtocolError("the weights hold NaN or infinity, or values whose norm overflows float32")
    beta = field(message, "beta", float)
    if beta < 0:
        raise ProtocolError(f"field 'beta': negative ({beta})")
    consumed = {k: v for k, v in field(message, "consumed", dict).items() if isinstance(k, str) and isinstance(v, int)}
    return Weights(
        incarnation=field(message, "incarnation", str),
        version=count(message, "version"),
        beta=beta,
        published=field(message, "published", float),
        consumed=consumed,
        state=state,
    )


# --- updates: an actor's gradient or rollout -------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Gradient:
    actor: str
    incarnation: str
    version: int  # the policy version it was computed from
    frames: int
    kl: float | None  # the bottleneck's KL, for the learner's dual ascent on beta
    losses: dict[str, float]
    grads: dict[str, torch.Tensor]  # by parameter name, in the model's order; those that took no part left out
    token: str = ""  # the sender's registration (the welcome's)


def encode_gradient(run: str, gradient: Gradient, wire: str) -> bytes:
    fields = {f.name: getattr(gradient, f.name) for f in dataclasses.fields(gradient) if f.name != "grads"}
    return pack_framed("gradient", run, gradient.grads, wire, **fields)


def decode_gradient(payload: bytes, run: str, spec: ModelSpec) -> Gradient:
    """A gradient whose `grads` are read-only views of `payload` in the wire's format. Their values are not
    checked here: the learner takes every tensor's norm before the gradient touches its sum, and that norm is
    the finiteness check (`learner.gradient_sum`)."""
    message, grads = unpack_framed(payload, "gradient", run, spec.max_gradient_bytes, spec.parameters)
    if not grads:
        raise ProtocolError("field 'tensors': a gradient of no tensors")
    kl = message.get("kl")
    if kl is not None:
        kl = field(message, "kl", float)
        if not 0 <= kl <= MAX_KL:
            raise ProtocolError(f"field 'kl': {kl:g} outside [0, {MAX_KL:g}]")
    return Gradient(
        actor=field(message, "actor", str),
        incarnation=field(message, "incarnation", str),
        version=count(message, "version"),
        frames=count(message, "frames", 1, 10_000_000),
        kl=kl,
        losses=losses(field(message, "losses", dict)),
        grads=grads,
        token=token(message),
    )


def losses(table: dict) -> dict[str, float]:
    """A gradient's named losses: a few short names with finite values (they only feed the status line)."""
    if len(table) > MAX_LOSSES:
        raise ProtocolError(f"field 'losses': {len(table)} entries, at most {MAX_LOSSES}")
    for name, value in table.items():
        if not (isinstance(name, str) and len(name) <= 32):
            raise ProtocolError(f"field 'losses': bad name {shown(name)}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ProtocolError(f"field 'losses': {name} is {shown(value)}, not a finite number")
    return {name: float(value) for name, value in table.items()}


@dataclasses.dataclass(frozen=True)
class RolloutMessage:
    actor: str
    incarnation: str
    rollout: Rollout
    token: str = ""

    @property
    def version(self) -> int:
        return self.rollout.version

    @property
    def frames(self) -> int:
        return self.rollout.frames


def encode_rollout(run: str, message: RolloutMessage) -> bytes:
    """By reference the observation fields are int32 state ids, a few bytes per frame; by value they are
    float32 features."""
    rollout = message.rollout
    observations = ("states", "next_states", "last_states", "goals")
    dtype = np.int32 if rollout.by_reference else np.float32
    return pack(
        "rollout",
        run,
        actor=message.actor,
        incarnation=message.incarnation,
        token=message.token,
        version=rollout.version,
        **{name: getattr(rollout, name).astype(dtype) for name in observations},
        scene_index=rollout.scene_index.astype(np.int32),
        actions=rollout.actions.astype(np.uint8),
        rewards=rollout.rewards.astype(np.float32),
        terminated=rollout.terminated,
        truncated=rollout.truncated,
        behaviour_logits=rollout.behaviour_logits.astype(np.float32),
    )


def decode_rollout(
    payload: bytes, run: str, num_states: int, num_scenes: int, history: int, feature_dim: int
) -> RolloutMessage:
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
    return RolloutMessage(field(message, "actor", str), field(message, "incarnation", str), rollout, token(message))


# --- stats: an actor's finished episodes and rates --------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Stats:
    actor: str
    frames: int  # acted since the actor started
    frames_per_second: float
    bytes_sent: int
    version: int  # the policy version it acts with
    episodes: tuple[Episode, ...]  # finished since its last stats
    weight_latencies: tuple[float, ...]  # seconds from the learner's publishing to the actor's loading
    token: str = ""


def encode_stats(run: str, stats: Stats) -> bytes:
    fields = dataclasses.asdict(stats)
    # an episode travels as [scene, goal, length, shortest, reward, max_value, curriculum]: a few bytes each
    fields["episodes"] = [dataclasses.astuple(e) for e in stats.episodes]
    return pack("stats", run, **fields)


def decode_stats(payload: bytes, run: str, num_scenes: int) -> Stats:
    message = unpack(payload, "stats", run, MAX_STATS_BYTES)
    episodes = field(message, "episodes", list)
    if len(episodes) > MAX_EPISODES_PER_STATS:
        raise ProtocolError(f"field 'episodes': {len(episodes)} entries")
    checked = []
    for entry in episodes:
        if not (
            isinstance(entry, list)
            and len(entry) == 7
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in entry[:6])
            and isinstance(entry[6], bool)
        ):
            raise ProtocolError(
                "field 'episodes': each entry is [scene, goal, length, shortest, reward, max_value, curriculum]"
            )
        scene, goal, length, shortest, reward, max_value, curriculum = entry
        if not (
            isinstance(scene, int)
            and 0 <= scene < num_scenes
            and isinstance(goal, int)
            and isinstance(length, int)
            and isinstance(shortest, int)
        ):
            raise ProtocolError(f"field 'episodes': bad entry {shown(entry)}")
        if not (math.isfinite(reward) and (math.isfinite(max_value) or max_value == -math.inf)):
            raise ProtocolError("field 'episodes': reward or max value not finite")
        checked.append(Episode(scene, goal, length, shortest, float(reward), float(max_value), curriculum))
    latencies = field(message, "weight_latencies", list)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in latencies):
        raise ProtocolError("field 'weight_latencies': expected finite numbers")
    return Stats(
        actor=field(message, "actor", str),
        frames=count(message, "frames"),
        frames_per_second=field(message, "frames_per_second", float),
        bytes_sent=count(message, "bytes_sent"),
        version=count(message, "version"),
        episodes=tuple(checked),
        weight_latencies=tuple(float(v) for v in latencies),
        token=token(message),
    )


# --- the learner's status and its end-of-run announcement -----------------------------------------
@dataclasses.dataclass(frozen=True)
class Status:
    """What the learner's status queryable answers: counters, the fleet, lag, drops and rejections."""

    incarnation: str
    version: int
    frames: int
    updates: int
    beta: float
    actors: dict[str, dict]  # by name: index, host, pid, mode, envs, alive, joined, last_seen, frames, lag
    policy_lag: dict[str, float | None]  # min, mean, max over the actors' recent updates
    rejected: dict[str, int]  # by message kind
    rejections: list[dict]  # the latest: sender, kind, reason, time
    dropped: dict[str, int]  # by reason: stale, previous learner, queue full
    frames_dropped: int
    frames_verified: int  # of applied rollouts, counted from their arrays
    frames_claimed: int  # of applied gradients, as their senders said (bounded by what they could have stepped)
    bytes_received: dict[str, int]  # by message kind
    queue_depth: int
    losses: dict[str, float]


def encode_status(run: str, status: Status) -> bytes:
    return pack("status", run, **dataclasses.asdict(status))


def decode_status(payload: bytes, run: str) -> Status:
    message = unpack(payload, "status", run, MAX_STATUS_BYTES)
    maps = ("actors", "policy_lag", "rejected", "dropped", "bytes_received", "losses")
    return Status(
        incarnation=field(message, "incarnation", str),
        version=count(message, "version"),
        frames=count(message, "frames"),
        updates=count(message, "updates"),
        beta=field(message, "beta", float),
        **{name: field(message, name, dict) for name in maps},
        rejections=field(message, "rejections", list),
        frames_dropped=count(message, "frames_dropped"),
        frames_verified=count(message, "frames_verified"),
        frames_claimed=count(message, "frames_claimed"),
        queue_depth=count(message, "queue_depth"),
    )


@dataclasses.dataclass(frozen=True)
class Finished:
    """The learner ended the run (on its control key): actors stop, if it is the learner they registered with."""

    incarnation: str
    version: int


def encode_finished(run: str, finished: Finished) -> bytes:
    return pack("finished", run, **dataclasses.asdict(finished))


def decode_finished(payload: bytes, run: str) -> Finished:
    message = unpack(payload, "finished", run, MAX_CONTROL_BYTES)
    return Finished(field(message, "incarnation", str), count(message, "version"))
