"""Training hyperparameters (one dataclass, read from TOML, overridable from the command line), and the
specs of the learner and the actor processes that run with them.

Every key has a type and a range, which pydantic checks whenever a config is built, whatever it came from: a
TOML file, `--set`, a checkpoint being resumed or evaluated, an actor's welcome. A bad value is one line that
names the key, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic
import pydantic.dataclasses
import tomli_w
from annotated_types import Ge, Gt, Le, Lt
from pydantic import AfterValidator, BeforeValidator, Field

from common.addresses import DEFAULT_ENDPOINT, check_endpoint
from common.agents.losses import LossWeights
from common.agents.registry import AGENTS, AgentSpec, agent_spec
from common.env.goal_split import GOAL_SPLITS, HELDOUT, THESIS, WHOLE_SPLIT, refuse_heldout_tasks, training_goals
from common.logs import shown
from common.run_folder import RunFolder
from common.scenes.format import Scene
from common.training.precision import PRECISIONS, WIRE_PRECISIONS

# what an actor pushes: its gradients (distributed A3C), or its rollouts for the learner to learn from
GRADIENTS, ROLLOUTS = ACTOR_MODES = ("gradients", "rollouts")


# On standardized inputs 0.002 learned the mid-sized case soonest (docs/agents.md, "The study"); on the raw
# stored features at history 4 it diverges, and the reference's 7.0016e-4 is deploy/configs/reference.toml's.
DEFAULT_LR = 0.002
LOSS_REDUCTIONS = ("sum", "mean")
# the keys a network's shape depends on, besides its scenes: a resumed run may change any other
NETWORK_SHAPE_KEYS = ("agent", "history")
DEVICE_PATTERN = r"^(auto|cpu|cuda(:[0-9]+)?|mps)$"
MEMORY_PATTERN = r"^[0-9]+(\.[0-9]+)? ?([KMGT]i?B|B|%)$"  # what rerun's server_memory_limit reads: 512MiB, 25%


def _integral(value: Any) -> Any:
    """A count may be written 1e7 (TOML and --set read that as a float); 2.7 or true stays a non-integer."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


def _registered_agent(name: str) -> str:
    agent_spec(name)  # agents are rows of a registry that a user may extend at run time (docs/agents.md)
    return name


def _off_or_at_least_one(value: float) -> float:
    if 0 < value < 1:
        raise ValueError("no episode is shorter than its shortest path")
    return value


AtLeastZero = Annotated[int, BeforeValidator(_integral), Field(ge=0)]
AtLeastOne = Annotated[int, BeforeValidator(_integral), Field(ge=1)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


@pydantic.dataclasses.dataclass(config=pydantic.ConfigDict(strict=True, extra="forbid"))
class TrainConfig:
    agent: Annotated[str, AfterValidator(_registered_agent)] = "zhu"
    history: AtLeastOne = 4
    gamma: Annotated[float, Field(gt=0, le=1)] = 0.99
    t_max: AtLeastOne = 5  # steps per rollout before a gradient
    lr: Positive = DEFAULT_LR
    # lr decays linearly to 0 over this many frames. The reference anneals over 10 million (reference.toml);
    # the successor-feature agents needed 8.5 to 10 million frames on the thesis preset, so the default
    # leaves them most of the rate by then (docs/agents.md, "The defaults")
    lr_anneal_frames: AtLeastOne = 30_000_000
    rmsprop_alpha: Annotated[float, Field(ge=0, lt=1)] = 0.99
    rmsprop_eps: Positive = 0.1
    grad_clip: Positive = 40.0  # per tensor
    entropy: NonNegative = 0.01
    # "sum": the policy and value terms summed over the rollout's frames, as the reference sums them; "mean":
    # averaged per frame, which under RMSProp's eps of 0.1 is like a rate frames times smaller
    # (docs/agents.md, "Loss averaged or summed")
    loss_reduction: Literal[LOSS_REDUCTIONS] = "sum"
    # each input dimension at mean 0, sd 1 over its scene's states: observation normalisation, on by default
    # as in Sample Factory (normalize_input) and RLlib (MeanStdFilter); the agents' algorithms are unchanged.
    # The generated scenes' features share most of their length, and on them no agent learned at history 4
    # without it (docs/agents.md, "Learning at thesis scale"); reference.toml turns it off
    standardize_inputs: bool = True
    # "heldout": the run trains only on the training split, so that zero-shot --split heldout reports goals
    # it never saw in any form (docs/evaluation.md, "The held-out-goal split"); "thesis": any goals
    goal_split: Literal[GOAL_SPLITS] = THESIS
    # opt-in, not in the thesis: each rollout also learns the states its envs reached as their goals (hindsight
    # relabelling, common/training/hindsight.py); needs goal_split = "heldout", whose training half they come from
    goal_relabelling: bool = False
    # opt-in, not in the thesis: 0 trains on the goals the scene files store (five per scene in the thesis);
    # N trains on N goals per scene, those and a seeded draw from the held-out split's training half, and "all"
    # on the whole of each scene's half, so that the goal encoder has more goals to generalise from; needs
    # goal_split = "heldout" (docs/evaluation.md, "More training goals")
    training_goals_per_scene: AtLeastZero | Literal[WHOLE_SPLIT] = 0
    # not in the thesis: episodes start near their goals first, the radius growing as the agent copes; without
    # it no agent learned the thesis preset's far goals within the hour (docs/agents.md, "A reverse
    # curriculum of starts"); reference.toml turns it off
    start_curriculum: bool = True
    value_coef: NonNegative | None = None  # None: the agent's default (0.5 for usf-hybrid, Algorithm 13, else 0.25)
    sf_coef: NonNegative | None = None  # None: the agent's default (0.005 sfdp, 0.1 usf-ma and usf-hybrid, else 0.0005)
    hybrid_lambda: NonNegative = 1e-8  # usf-hybrid's weight of A_psi in its advantage
    pretrained: str = ""  # usf-ma, usf-hybrid: the file `usfnav pretrain` wrote
    info_budget: NonNegative = 0.2  # I_c
    beta_step: NonNegative = 1e-6  # alpha_beta of the dual ascent
    # one worker stepping 256 tasks at once (batched acting, one gradient over t_max x 256 frames): 128 tasks
    # reached 1.5x on the tiny preset 2.4x sooner than 32, in as many frames, and 256 keep the matrix units
    # busy enough for 0.78 of this machine's bfloat16 bound, against 0.53 at 128 (docs/agents.md,
    # docs/benchmarks.md); the reference design (batch-1 acting, a Hogwild thread per task) is
    # deploy/configs/reference.toml
    workers: AtLeastOne = 1  # Hogwild threads
    envs_per_worker: AtLeastOne = 256  # tasks each worker steps at once; 1: the reference design's batch-1 acting
    tasks_per_worker: AtLeastZero = 0  # 0: every worker runs every task; 1: the reference's one task per worker
    max_episode_steps: AtLeastOne = 5000
    time_limit_terminal: bool = False  # the max_episode_steps cut is a truncation (bootstrapped); true: a terminal
    frames: AtLeastOne = 30_000_000  # budget; the run stops at frames or minutes, whichever comes first
    minutes: NonNegative = 0.0  # 0: no time limit
    target_ratio: Annotated[
        NonNegative, AfterValidator(_off_or_at_least_one), Field(description="0 (off), else at least 1")
    ] = 0.0  # >0: also stop once every task's mean length is within this factor of its shortest path
    target_min_episodes: AtLeastOne = 100  # episodes per task the target_ratio check needs
    seed: AtLeastZero = 0
    status_seconds: Positive = 5.0
    checkpoint_seconds: Positive = 120.0
    # >0: every Nth checkpoint is also kept as checkpoint-<frames>.pt (checkpoint.pt, the latest, and
    # checkpoint-best.pt, the best by its worst goal's length ratio, are always kept)
    keep_checkpoints_every: AtLeastZero = 0
    device: Annotated[str, Field(pattern=DEVICE_PATTERN, description="auto, cpu, cuda, cuda:N or mps")] = "auto"
    precision: Literal[PRECISIONS] = (
        "auto"  # the networks' number format: auto (bf16 where the hardware computes it fast), fp32, bf16
    )
    # --- the distributed service: usfnav learner, actor and launch --------------------------------
    mode: Literal[ACTOR_MODES] = GRADIENTS  # what actors push: one of ACTOR_MODES
    wire_precision: Literal[WIRE_PRECISIONS] = (
        "bf16"  # weights and gradients on the wire: bf16 (half the bytes) or fp32; masters stay fp32
    )
    vtrace: bool = True  # rollouts: V-trace off-policy correction of the learner's returns (rho_bar = c_bar = 1)
    # tasks each actor steps at once in its vector env (batched inference); each update then carries 5 x 128
    # frames, so the weights and gradients on the wire are spread over 8x the frames of 16 envs: 4,057 frames/s
    # in gradient mode against 695 (docs/benchmarks.md)
    actor_envs: AtLeastOne = 128
    max_policy_lag: AtLeastZero = 100  # updates computed from weights more than this many versions old are dropped
    weights_seconds: Positive = 0.05  # how often the learner publishes new weights (when they changed)
    # an actor waits while this many of its updates are not yet applied (gradients) or taken (rollouts) by the
    # learner. None: 1 for gradients, so each is computed on the weights holding the actor's last one and the
    # learner sums the actors' gradients of the same weights into one step; 2 for rollouts, which V-trace
    # corrects for the lag (docs/agents.md, "Gradient mode")
    max_updates_in_flight: AtLeastOne | None = None
    appliers: AtLeastOne = 2  # learner threads that apply updates Hogwild-style
    learner_batch: AtLeastOne = (
        4  # rollouts the learner joins into one gradient; actors whose gradients it sums into one step
    )
    # bounded hand-off between Zenoh callbacks and the appliers; a full queue drops and counts. 128 actors can
    # each have 2 updates in flight in it; queue_megabytes bounds its memory
    queue_size: AtLeastOne = 256
    queue_megabytes: AtLeastOne = 1024  # the same hand-off's bound in bytes, so large updates cannot exhaust memory
    # --- the dashboard (docs/dashboard.md): a rerun recording and metrics.jsonl in the run folder ---------
    dashboard: bool = (
        True  # log to rerun: the learner hosts a gRPC server and saves dashboard.rrd (metrics.jsonl is always written)
    )
    # the learner's rerun gRPC port, on the interface of its first listen endpoint; 0 or a taken port: a free one
    dashboard_port: Annotated[int, BeforeValidator(_integral), Field(ge=0, le=65535)] = 9876
    # what the learner's rerun server keeps for viewers that connect late
    dashboard_memory: Annotated[
        str, Field(pattern=MEMORY_PATTERN, description="a size such as 512MiB, or a share such as 25%")
    ] = "512MiB"
    trace_envs: AtLeastZero = 1  # environments per actor whose trajectories are drawn on the scene maps
    image_every: AtLeastOne = 10  # steps between first-person frames of a traced environment
    metrics_seconds: Positive = 1.0  # how often learner and fleet scalars are logged

    @property
    def agent_spec(self) -> AgentSpec:
        return agent_spec(self.agent)

    @property
    def loss_weights(self) -> LossWeights:
        """The loss coefficients: the config's, else the agent's defaults."""
        spec = self.agent_spec
        return LossWeights(
            entropy=self.entropy,
            value=spec.value_coef if self.value_coef is None else self.value_coef,
            successor=spec.sf_coef if self.sf_coef is None else self.sf_coef,
            info_budget=self.info_budget,
            hybrid_lambda=self.hybrid_lambda,
        )

    def updates_in_flight(self, mode: str) -> int:
        """How many of its updates an actor pushing `mode` may have waiting at the learner."""
        if self.max_updates_in_flight is not None:
            return self.max_updates_in_flight
        return 1 if mode == GRADIENTS else 2

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        return tomli_w.dumps({key: value for key, value in self.to_dict().items() if value is not None})


FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}


@dataclasses.dataclass(frozen=True)
class KeyRule:
    """What one config key accepts, read from its annotation: a type (or choices), bounds, a pattern."""

    kind: type  # bool, int, float or str
    choices: tuple[str, ...] = ()
    also: tuple[str, ...] = ()  # words a number key accepts besides its numbers ("all")
    bounds: tuple[tuple[str, float], ...] = ()  # (">", 0), ("<=", 1), ...
    pattern: str | None = None
    words: str | None = None  # the pattern said for people
    optional: bool = False  # None (left out) means the agent's default


def key_rule(key: str) -> KeyRule:
    info = TrainConfig.__pydantic_fields__[key]
    kind, optional, metadata = info.annotation, False, list(info.metadata)
    also: tuple[str, ...] = ()
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        alternatives = typing.get_args(kind)
        optional = type(None) in alternatives
        words = [a for a in alternatives if typing.get_origin(a) is Literal]
        also = tuple(word for literal in words for word in typing.get_args(literal))
        kind = next(a for a in alternatives if a is not type(None) and a not in words)
    if typing.get_origin(kind) is Annotated:  # an optional key keeps its bounds inside its own Annotated
        kind, *inner = typing.get_args(kind)
        metadata += [m for i in inner for m in getattr(i, "metadata", [i])]
    choices = typing.get_args(kind) if typing.get_origin(kind) is Literal else tuple(AGENTS) if key == "agent" else ()
    bounds = tuple(
        (symbol, getattr(m, name))
        for m in metadata
        for rule, symbol, name in ((Gt, ">", "gt"), (Ge, ">=", "ge"), (Lt, "<", "lt"), (Le, "<=", "le"))
        if isinstance(m, rule)
    )
    pattern = next((m.pattern for m in metadata if getattr(m, "pattern", None)), None)
    return KeyRule(str if choices else kind, choices, also, bounds, pattern, info.description, optional)


def allowed(key: str) -> str:
    """What `key` accepts, in words."""
    rule = key_rule(key)
    kinds = {bool: "true or false", int: "an integer", float: "a finite number", str: "text"}
    return (
        ("one of " + ", ".join(rule.choices) if rule.choices else kinds[rule.kind])
        + (" " + " and ".join(f"{symbol} {value:g}" for symbol, value in rule.bounds) if rule.bounds else "")
        + "".join(f', or "{word}"' for word in rule.also)
        + (f": {rule.words}" if rule.words else f" matching {rule.pattern}" if rule.pattern else "")
        + (" (leave it out for the agent's default)" if rule.optional else "")
    )


def _toml_value(text: str) -> Any:
    """A --set value as TOML reads it (true, 1e-3, 10_000, inf); text that is no TOML value stays text."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parsed_overrides(overrides: dict[str, Any]) -> dict[str, Any]:
    """--set texts as the values they spell: text keys keep their text, the others are read as TOML values."""
    return {
        key: _toml_value(value)
        if isinstance(value, str) and key in FIELDS and not isinstance(FIELDS[key].default, str)
        else value
        for key, value in overrides.items()
    }


def checked_config(values: dict[str, Any], source: str = "config") -> TrainConfig:
    """A TrainConfig from `values`, or one ValueError line naming each bad key, its value and what it allows."""
    unknown = sorted(set(values) - set(FIELDS))
    if unknown:
        raise ValueError(f"{source}: unknown config keys: {', '.join(unknown)} (known: {', '.join(FIELDS)})")
    try:
        config = TrainConfig(**values)
    except pydantic.ValidationError as exc:
        bad = {str(error["loc"][0]): error for error in exc.errors()}
        raise ValueError(
            f"{source}: "
            + "; ".join(f"{key} = {shown(values[key])} is not allowed: {key} must be {allowed(key)}" for key in bad)
        ) from None
    check_goal_split_keys(config, source)
    return config


def check_goal_split_keys(config: TrainConfig, source: str = "config") -> None:
    """Relabelled and drawn training goals come from the held-out split's training half, and nowhere else."""
    for key, value in (("goal_relabelling", "true"), ("training_goals_per_scene", config.training_goals_per_scene)):
        if getattr(config, key) and config.goal_split != HELDOUT:
            raise ValueError(
                f'{source}: {key} = {value} needs goal_split = "heldout": it trains on goals beyond the '
                "scenes' stored training goals, which the thesis's protocol would report as unseen"
            )


# Keys added after runs had saved their configs, with the value a saved config without the key meant then:
# a checkpoint or run folder from before standardize_inputs existed trained on the stored features, and one
# from before start_curriculum existed started its episodes anywhere: neither may be read with today's default.
MEANING_WHEN_MISSING_FROM_A_SAVED_CONFIG: dict[str, Any] = {"standardize_inputs": False, "start_curriculum": False}


def _read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config file {path}: {exc}") from None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Defaults, then the TOML file, then command-line overrides (--set texts are read as TOML values)."""
    values: dict[str, Any] = _read_toml(path) if path is not None else {}
    return checked_config({**values, **parsed_overrides(overrides or {})}, f"config file {path}" if path else "config")


def saved_config(
    values: dict[str, Any], overrides: dict[str, Any] | None = None, source: str = "config"
) -> TrainConfig:
    """The config a run saved (a checkpoint's "config", a run folder's config.toml), then `overrides`."""
    if not isinstance(values, dict):
        raise ValueError(f"{source}: the saved config is not a table of keys")
    return checked_config(
        {**MEANING_WHEN_MISSING_FROM_A_SAVED_CONFIG, **values, **parsed_overrides(overrides or {})}, source
    )


def parse_goals(text: str, scenes: list[Scene]) -> list[tuple[int, int]]:
    names = {s.name: i for i, s in enumerate(scenes)}
    tasks = []
    for item in text.split(","):
        name, _, goal = item.strip().rpartition(":")
        if name not in names or not goal.isdigit():
            raise ValueError(f"--goals: expected SCENE:STATE items with SCENE in {sorted(names)}, got {item!r}")
        tasks.append((names[name], int(goal)))
    return tasks


def deal_tasks(tasks: list[tuple[int, int]], index: int, count: int) -> list[tuple[int, int]]:
    """The `count` tasks of dealer `index` (a worker, or an actor's envs) when each dealer takes `count` of the
    run's tasks in turn: from task index x count on, wrapping around."""
    return [tasks[(index * count + k) % len(tasks)] for k in range(count)]


def training_tasks(
    goals: str | None, scenes: list[Scene], goal_split: str = THESIS, goals_per_scene: int | str = 0
) -> list[tuple[int, int]]:
    """--goals when given, else `goals_per_scene` goals of each scene's training split when that is set ("all":
    the whole split; the scenes taken in turn, goal by goal), else every training goal the scene files store;
    under the "heldout" goal split, never a held-out evaluation goal."""
    if goals and goals_per_scene:
        raise ValueError(
            f"--goals and training_goals_per_scene = {goals_per_scene} both choose the training goals; use one"
        )
    if goals:
        tasks = parse_goals(goals, scenes)
    elif goals_per_scene:
        # the scenes in turn, goal by goal: where the envs are fewer than the goals, the goals dealt an env
        # (deal_tasks, from the first on) then span every scene instead of filling the envs with the first scenes
        per_scene = [training_goals(s, goals_per_scene) for s in scenes]
        deepest = max(len(scene_goals) for scene_goals in per_scene)
        tasks = [(i, g[k]) for k in range(deepest) for i, g in enumerate(per_scene) if k < len(g)]
    else:
        tasks = [(i, g) for i, s in enumerate(scenes) for g in s.training_goals]
    if not tasks:
        raise ValueError("no training goals: the scenes store none, so pass --goals SCENE:STATE,...")
    if goal_split != THESIS:
        refuse_heldout_tasks(scenes, tasks, "--goals")
    return tasks


def parse_overrides(items: list[str]) -> dict[str, str]:
    """`--set KEY=VALUE` items as a dict (values stay strings; `load_config` reads them by the key's type)."""
    overrides = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        overrides[key.strip()] = value.strip()
    return overrides


def _run_config_file(path: str | Path | None, out: str | Path, resume: bool) -> Path | None:
    """The file a run's config starts from: `path`, or, when resuming without one, the run folder's config.toml."""
    saved = RunFolder(out).config
    if path is None and resume and saved.is_file():
        return saved
    return Path(path) if path is not None else None


def run_config(path: str | Path | None, out: str | Path, resume: bool, overrides: dict[str, Any]) -> TrainConfig:
    """A run's config: the file at `path` (or, when resuming without one, the config.toml the run folder
    holds), then `overrides`."""
    source = _run_config_file(path, out, resume)
    if path is None and source is not None:
        return saved_config(_read_toml(source), overrides, str(source))
    return load_config(path, overrides)


def chosen_keys(path: str | Path | None, out: str | Path, resume: bool, overrides: dict[str, Any]) -> set[str]:
    """The keys `run_config` takes from its file or `overrides`, not from the defaults."""
    source = _run_config_file(path, out, resume)
    return set(overrides) | (set(_read_toml(source)) if source is not None else set())


@dataclasses.dataclass(frozen=True)
class LearnerSpec:
    """Everything `run_learner` needs, by name: what `usfnav learner` builds and `usfnav launch` passes on."""

    config: TrainConfig
    scenes: str  # a folder of scene dumps, or one file
    out: Path  # the run folder
    goals: str | None = None  # SCENE:STATE,... (default: the training goals the scene files store)
    run: str | None = None  # the run's key namespace (default: the run folder's name)
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)  # Zenoh endpoints the learner's router listens on
    resume: bool = False  # continue from the run folder's checkpoint
    zenoh_config: str | None = None  # a Zenoh json5 file to start from (deploy/zenoh/)
    identity_ca: str | None = None  # the secure profile's CA: actors prove their names with certificates it signed

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "listen", tuple(check_endpoint(e) for e in self.listen))
        if self.resume and not RunFolder(self.out).checkpoint.is_file():
            raise ValueError(f"--resume: no checkpoint at {RunFolder(self.out).checkpoint}")

    @property
    def run_name(self) -> str:
        return self.run or RunFolder(self.out).default_run_name


@dataclasses.dataclass(frozen=True)
class ActorSpec:
    """Everything `run_actor` needs, by name: what `usfnav actor` builds and `usfnav launch` passes on. The
    agent, scenes and tasks come from the learner's welcome, not from here."""

    connect: tuple[str, ...]  # the learner's Zenoh endpoints
    envs: int | None = None  # tasks stepped at once (default: the run's actor_envs)
    mode: str | None = None  # what to push, one of ACTOR_MODES (default: the run's mode)
    run: str | None = None  # the run to join (default: the only one on the router)
    name: str | None = None  # its name in the run (default: HOST-PID)
    scene_dirs: tuple[str, ...] = ()  # folders holding the learner's scene files, when they are elsewhere here
    by_value: bool = False  # rollouts carry feature vectors instead of state ids
    zenoh_config: str | None = None  # a Zenoh json5 file to start from (deploy/zenoh/)
    threads: int = 1  # torch threads
    identity: str | None = None  # the secure profile: the folder with its certificate and key (deploy/pki.py)

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", tuple(check_endpoint(e) for e in self.connect))
        object.__setattr__(self, "scene_dirs", tuple(self.scene_dirs))
        if not self.connect:
            raise ValueError("an actor needs at least one learner endpoint (--connect)")
        if self.mode is not None and self.mode not in ACTOR_MODES:
            raise ValueError(f"--mode: expected one of {', '.join(ACTOR_MODES)}, got {self.mode!r}")
        if self.envs is not None and self.envs < 1:
            raise ValueError(f"--envs must be at least 1, got {self.envs}")
