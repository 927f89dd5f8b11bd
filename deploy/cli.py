"""The `usfnav` command line."""

from __future__ import annotations

import argparse
import dataclasses
import os
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path

from common.addresses import DEFAULT_ENDPOINT, RELAY_ENDPOINT
from common.agents.registry import AGENT_NAMES
from common.env.goal_split import GOAL_SPLITS, THESIS
from common.evaluation.zero_shot import ZeroShotOptions
from common.logs import configure_logging, console_log
from common.run_folder import RECORDING, RunFolder
from common.scenes.features import DEFAULT_EXTRACTOR, EXTRACTORS, FeatureExtractorError
from common.scenes.format import SceneFormatError, load_scene, scene_paths
from common.scenes.preview import contact_sheet, describe
from common.training.config import (
    ACTOR_MODES,
    ActorSpec,
    LearnerSpec,
    TrainConfig,
    chosen_keys,
    load_config,
    parse_overrides,
    run_config,
    training_tasks,
)

USER_ERRORS = (SceneFormatError, FeatureExtractorError, ValueError, FileNotFoundError)


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 300x400, got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError("frames must be at least 16x16")
    return h, w


def cmd_scenes_info(args) -> int:
    failed = 0
    for files in args.files:
        try:
            for path in scene_paths(files):
                try:
                    print("\n".join(describe(load_scene(path))))
                except SceneFormatError as exc:
                    print(f"usfnav: error: {exc}", file=sys.stderr)
                    failed += 1
        except SceneFormatError as exc:
            print(f"usfnav: error: {exc}", file=sys.stderr)
            failed += 1
    return 1 if failed else 0


def cmd_scenes_build(args) -> int:
    from common.scenes.build import build_preset

    start = time.perf_counter()
    paths = build_preset(
        args.preset,
        args.out,
        args.seed,
        size=args.size,
        samples=args.feature_samples,
        extractor=args.extractor,
        weights=args.weights,
        jobs=args.jobs,
    )
    for path in paths:
        scene = load_scene(path, check_consistency=False)
        print(f"wrote {path}: {scene.num_states} states, goals {list(scene.training_goals)}")
    print(f"built preset {args.preset!r} in {time.perf_counter() - start:.1f} s")
    return 0


def cmd_scenes_features(args) -> int:
    from common.scenes.build import rewrite_features

    for files in args.files:
        for path in scene_paths(files):
            name = rewrite_features(path, args.extractor, args.weights)
            print(f"{path}: resnet_feature rewritten by {name}")
    return 0


def cmd_scenes_preview(args) -> int:
    sheet, picks = contact_sheet(load_scene(args.file, check_consistency=False), args.count, args.width)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    print(f"wrote {args.out}: states {picks}")
    return 0


def cmd_demo(args) -> int:
    """The main job on the embedded default: build the tiny preset, then train zhu on it with a local
    learner and two actor processes (usfnav launch) for a bounded time."""
    from common.scenes.build import build_preset
    from deploy.launch import fleet_config, launch

    out = Path(args.out)
    paths = build_preset("tiny", out / "scenes", args.seed)
    for path in paths:
        print("\n".join(describe(load_scene(path))))
    # the tiny scene learns quickly at a higher rate and without frame stacking (docs/agents.md)
    settings = {"agent": "zhu", "history": 1, "lr": 0.002, "minutes": args.minutes, "target_ratio": 1.5}
    if args.frames:  # a frame budget instead of the time limit
        settings.update(frames=args.frames, minutes=0.0)
    config = load_config(None, {**settings, "seed": args.seed, "status_seconds": 10})
    run = RunFolder(out / "run")
    spec = LearnerSpec(fleet_config(config, args.actors, settings), str(out / "scenes"), run.path, listen=())
    launch(spec, args.actors)  # the learner prints the summary's lines
    print(f"the run's rerun recording: {run.path / RECORDING}; open it with usfnav dashboard {run.path}")
    return 0


def _overrides(args) -> dict:
    """--set, then the flags that name config keys."""
    overrides = parse_overrides(args.set)
    for key in ("agent", "frames", "minutes", "mode"):
        if getattr(args, key, None):
            overrides[key] = getattr(args, key)
    if getattr(args, "envs", None):
        overrides["actor_envs"] = args.envs
    return overrides


def _run_config(args) -> TrainConfig:
    """--config (or, with --resume and no --config, the run folder's config.toml), then the flags."""
    return run_config(args.config, args.out, args.resume, _overrides(args))


def _learner_spec(args, listen: tuple[str, ...]) -> LearnerSpec:
    zenoh_config, identity_ca = args.zenoh_config, None
    if isinstance(getattr(args, "secure", None), str):  # learner --secure DIR (launch's is a flag)
        folder = Path(args.secure)
        folder = folder / "learner" if (folder / "learner").is_dir() else folder
        zenoh_config = _secure_config(args, folder)
        identity_ca = str(folder / "ca.pem")
        listen = listen or (SECURE_ENDPOINT,)
        _tls_only("--listen", listen)
    return LearnerSpec(
        config=_run_config(args),
        scenes=args.scenes,
        out=Path(args.out),
        goals=args.goals,
        run=args.run,
        listen=listen,
        resume=args.resume,
        zenoh_config=zenoh_config,
        identity_ca=identity_ca,
    )


SECURE_ENDPOINT = "tls/127.0.0.1:7447"


def _secure_config(args, folder: Path) -> str:
    """The Zenoh config of an identity folder that `usfnav secure init` wrote."""
    if args.zenoh_config:
        raise ValueError("--secure brings its own Zenoh config: leave out --zenoh-config")
    config = folder / "zenoh.json5"
    if not config.is_file():
        raise ValueError(f"--secure: {folder} is not a folder that usfnav secure init wrote (no zenoh.json5)")
    return str(config)


def _tls_only(option: str, endpoints: tuple[str, ...]) -> None:
    plain = [e for e in endpoints if not e.startswith("tls/")]
    if plain:
        raise ValueError(f"{option} {plain[0]}: the secure profile speaks TLS only, e.g. {SECURE_ENDPOINT}")


def cmd_train(args) -> int:
    """Train an agent in this process with Hogwild worker threads."""
    from common.training.hogwild import HogwildTrainer

    config = _run_config(args)
    scenes = [load_scene(p) for p in scene_paths(args.scenes)]
    tasks = training_tasks(args.goals, scenes, config.goal_split, config.training_goals_per_scene)
    with console_log(RunFolder(args.out).console_log):
        HogwildTrainer(config, scenes, tasks, args.out, resume=args.resume).run()  # which prints the summary's lines
    return 0


def cmd_learner(args) -> int:
    """The parameter-server learner: a Zenoh router that applies actors' updates and publishes weights."""
    from learner.parameter_server import run_learner

    run_learner(_learner_spec(args, tuple(args.listen or [DEFAULT_ENDPOINT])))  # which prints the summary's lines
    return 0


def cmd_actor(args) -> int:
    """One actor: N tasks in the vector env, pushing gradients or rollouts to the learner."""
    from actor.worker import run_actor
    from common.wire.identity import certificate_name

    zenoh_config, name = args.zenoh_config, args.name
    if args.replica and (not args.secure or args.name):
        raise ValueError("--replica names an actor after the certificate it shares: give --secure, and no --name")
    if args.secure:
        zenoh_config = _secure_config(args, Path(args.secure))
        certified = certificate_name(args.secure)
        name = f"{certified}.{socket.gethostname()}-{os.getpid()}" if args.replica else name or certified
        _tls_only("--connect", tuple(args.connect))
    run_actor(
        ActorSpec(
            connect=tuple(args.connect),
            envs=args.envs,
            mode=args.mode,
            run=args.run,
            name=name,
            scene_dirs=tuple(args.scenes),
            by_value=args.by_value,
            zenoh_config=zenoh_config,
            threads=args.threads,
            identity=args.secure,
        )
    )
    return 0


SECURE_RELAY_ENDPOINT = "tls/127.0.0.1:7448"


def cmd_relay(args) -> int:
    """A Zenoh router for one actor host: its actors connect to it, and it links them to the learner."""
    from deploy.relay import RelaySpec, run_relay

    zenoh_config, listen = args.zenoh_config, tuple(args.listen or ())
    if args.secure:
        zenoh_config = _secure_config(args, Path(args.secure))
        listen = listen or (SECURE_RELAY_ENDPOINT,)
        _tls_only("--listen", listen)
        _tls_only("--connect", tuple(args.connect))
    spec = RelaySpec(tuple(args.connect), listen or (RELAY_ENDPOINT,), zenoh_config, secure=bool(args.secure))
    return run_relay(spec)


def cmd_secure_init(args) -> int:
    """A CA, the learner's certificate and one per actor, for mutual TLS (deploy/pki.py)."""
    from deploy.pki import init_pki

    folders = init_pki(args.dir, _names(args.learner_host), _names(args.actors or ""), args.days)
    learner, *actors = folders
    print(f"wrote the CA to {args.dir} (ca-key.pem stays there: only add-actor and add-relay need it)")
    print(f"  {learner}: the learner's; usfnav learner --secure {args.dir} (or this folder, copied to its machine)")
    for folder in actors:
        print(f"  {folder}: copy it to the actor's machine; usfnav actor --secure {folder} --connect tls/HOST:PORT")
    return 0


def cmd_secure_add_actor(args) -> int:
    """One more actor's certificate, signed by the CA in DIR: it can join a running secure learner."""
    from deploy.pki import add_actor

    folder = add_actor(args.dir, args.name, args.days)
    print(f"wrote {folder}: copy it to the actor's machine; run usfnav actor --secure {folder} --connect tls/...")
    return 0


def cmd_secure_add_relay(args) -> int:
    """A relay's certificate, signed by the CA in DIR, naming every address its actors dial (usfnav relay)."""
    from deploy.pki import add_relay

    folder = add_relay(args.dir, args.name, _names(args.host), args.days)
    print(
        f"wrote {folder}: copy it to the actor host; run usfnav relay --secure {folder} --connect tls/LEARNER:7447, "
        f"and that host's actors with --connect tls/{_names(args.host)[0]}:7448"
    )
    return 0


def cmd_secure_revoke(args) -> int:
    """Revoke the certificate of actor or relay NAME in DIR: its serial number joins DIR/learner/revoked.crl.pem,
    a revocation list signed by DIR's CA. A learner started with DIR/learner reads the list within seconds, also
    while it runs: it refuses that certificate at every hello, and the updates and stats of an actor that
    registered with it. Revoking twice changes nothing."""
    from deploy.pki import revoke

    path, newly = revoke(args.dir, args.name)
    done = f"revoked {args.name}'s certificate in {path}" if newly else f"{args.name} was revoked already ({path})"
    print(f"{done}: where the learner runs on another machine, copy this file into its folder (next to ca.pem)")
    return 0


def _names(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


def cmd_launch(args) -> int:
    """A learner and N actors on this machine."""
    from deploy.launch import fleet_config, launch

    spec = _learner_spec(args, tuple(args.listen or ()))
    chosen = chosen_keys(args.config, args.out, args.resume, _overrides(args))
    spec = dataclasses.replace(spec, config=fleet_config(spec.config, args.actors, chosen))
    launch(spec, args.actors, dashboard=args.dashboard, secure=args.secure)  # the learner prints the summary's lines
    return 0


def cmd_dashboard(args) -> int:
    """Open the rerun viewer on a live run or a finished run's recording."""
    from common.dashboard.viewer import start_viewer, stop_process
    from common.signals import interrupt_on_sigterm_and_sigint

    # as the learner and actors do: both signals stop it, and neither orphans the rerun viewer process
    with interrupt_on_sigterm_and_sigint():
        run = Path(args.run_dir) if args.run_dir else None
        viewer = start_viewer(run, args.connect, True if args.web else None, args.web_port)
        try:
            return viewer.wait()
        except KeyboardInterrupt:
            stop_process(viewer)
            return 0


def cmd_plot(args) -> int:
    """A run's per-goal training curves as a PNG."""
    from common.dashboard.plot import plot_run

    print(f"wrote {plot_run(Path(args.run), args.out, args.smooth, args.x)}")
    return 0


def _zero_shot_options(args) -> ZeroShotOptions:
    return ZeroShotOptions(
        args.goals_per_scene, args.episodes, args.max_steps, args.greedy, args.batch, args.seed, args.split
    )


def cmd_eval_zero_shot(args) -> int:
    """Zero-shot success of a checkpoint on every (or a sample of) goal state, from random starts."""
    from common.evaluation.zero_shot import zero_shot

    scenes = [load_scene(p) for p in scene_paths(args.scenes)]
    start = time.perf_counter()
    summary, table = zero_shot(args.checkpoint, scenes, Path(args.out), _zero_shot_options(args))
    print(table)
    print(
        f"{summary['overall']['all']['episodes']:,} episodes in {time.perf_counter() - start:.0f} s; wrote "
        f"episodes.csv, goals.csv, table.md and summary.json to {args.out}"
    )
    return 0


def cmd_report(args) -> int:
    """Zero-shot and fine-tuning results of several checkpoints in one markdown report."""
    from common.evaluation.report import report

    scenes = [load_scene(p) for p in scene_paths(args.scenes)]
    path = report(
        args.checkpoints,
        scenes,
        args.out,
        _zero_shot_options(args),
        args.finetune_frames,
        args.trials,
        [d.strip() for d in args.distances.split(",")],
        args.finetune_per_agent,
        args.jobs,
        args.finetune_from_scratch,
    )
    print(f"wrote {path}")
    return 0


def cmd_eval_finetune(args) -> int:
    """Fine-tuning transfer: new goals near the training goals, fixed trial seeds, curves and a plot."""
    from common.evaluation.finetune import finetune, plot_curves, read_curves

    scenes = [load_scene(p) for p in scene_paths(args.scenes)]
    distances = [d.strip() for d in args.distances.split(",")]
    overrides = parse_overrides(args.set)
    path = finetune(
        args.checkpoint, scenes, args.frames, args.out, args.trials, distances, overrides, args.from_scratch
    )
    plot = plot_curves(read_curves([path]), Path(args.out) / "finetune.png")
    print(f"wrote {path} and {plot}")
    return 0


def cmd_pretrain(args) -> int:
    """Algorithm 11: pre-train phi (autoencoder with dynamics losses) and omega on expert rollouts."""
    from common.agents.pretrain import pretrain
    from common.training.checkpoint import save_checkpoint

    scenes = [load_scene(p) for p in scene_paths(args.scenes)]
    tasks = training_tasks(args.goals, scenes, args.goal_split)
    tables = [scene.grey_frames() for scene in scenes]
    result = pretrain(scenes, tasks, tables, args.history, args.steps, args.batch, args.lr, args.seed)
    result["scenes"] = [{"name": s.name, "content_hash": s.content_hash} for s in scenes]
    result["goals"] = [[scenes[s].name, g] for s, g in tasks]  # what a run keeping the goal split checks
    save_checkpoint(args.out, result)
    print(f"pre-trained on {result['transitions']} expert transitions for {args.steps} steps; wrote {args.out}")
    for key in result["final_losses"]:
        print(f"  {key:<17} {result['first_losses'][key]:.4f} -> {result['final_losses'][key]:.4f}")
    return 0


def _add_run_options(parser: argparse.ArgumentParser, out: str, agent_required: bool) -> None:
    parser.add_argument(
        "--agent",
        required=agent_required,
        choices=AGENT_NAMES,
        help="which agent" + ("" if agent_required else " (default: the config's, else zhu)"),
    )
    parser.add_argument("--scenes", required=True, help="folder of scene dumps, or one file")
    parser.add_argument("--config", help="TOML file of hyperparameters (see deploy/configs/)")
    budget = parser.add_mutually_exclusive_group()
    budget.add_argument("--frames", type=int, help="stop after this many environment frames")
    budget.add_argument("--minutes", type=float, help="stop after this many minutes")
    parser.add_argument("--out", default=out, help="run folder")
    parser.add_argument("--goals", help="SCENE:STATE,... training goals (default: those stored in the scene files)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config value, e.g. --set envs_per_worker=16",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue from RUN_DIR/checkpoint.pt (and its config.toml when no --config is given)",
    )


def _add_service_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"where the learner listens (repeatable; default {DEFAULT_ENDPOINT}, launch picks a free loopback port)",
    )
    parser.add_argument("--run", help="run name, the key namespace (default: the run folder's name)")
    parser.add_argument("--zenoh-config", help="a Zenoh json5 config to start from (see deploy/zenoh/)")


def _add_zero_shot_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--goals-per-scene",
        type=int,
        default=0,
        help="evaluate a random sample of this many goal states per scene, and as many training goals at most (0: all)",
    )
    parser.add_argument("--episodes", type=int, default=10, help="random starts per goal")
    parser.add_argument("--max-steps", type=int, default=500, help="step cap; reaching the goal within it is a success")
    parser.add_argument("--greedy", action="store_true", help="argmax actions instead of sampling")
    parser.add_argument("--batch", type=int, default=1024, help="episodes per vector env (one forward pass)")
    parser.add_argument("--seed", type=int, default=0, help="starts, goal sample and action sampling")
    parser.add_argument(
        "--split",
        choices=GOAL_SPLITS,
        default=THESIS,
        help="the goals reported as unseen: thesis, every state the run did not train on; heldout, only the "
        "held-out evaluation goals (docs/evaluation.md)",
    )


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a default only where there is one: an option without a default says what happens in its help."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def _command(parent, name: str, func: Callable[[argparse.Namespace], int] | None = None, **texts: str):
    """A command (or a group of them) with the project's help formatting, run by `func`."""
    parser = parent.add_parser(name, formatter_class=_HelpFormatter, **texts)
    if func is not None:
        parser.set_defaults(func=func)
    return parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="usfnav",
        description="Distributed deep RL for target-driven visual navigation (Universal Successor Features agents).",
        formatter_class=_HelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = _command(
        sub,
        "demo",
        help="the main job: build the tiny preset and train on it with a local learner and actors",
        description=cmd_demo.__doc__,
        func=cmd_demo,
    )
    demo.add_argument("--out", default="runs/demo", help="folder for the scenes (OUT/scenes) and the run (OUT/run)")
    demo.add_argument("--seed", type=int, default=0, help="scene and training seed")
    demo.add_argument(
        "--minutes",
        type=float,
        default=3.0,
        help="training time (it stops earlier once every goal is within 1.5x of its shortest path)",
    )
    demo.add_argument("--frames", type=int, help="train for this many frames instead of --minutes")
    demo.add_argument("--actors", type=int, default=2, help="actor processes")

    train = _command(
        sub,
        "train",
        help="train an agent in one process (Hogwild worker threads)",
        description="Train an agent on scene dumps with Hogwild A3C workers in this process. Hyperparameters come "
        "from --config (TOML; see deploy/configs/) and --set overrides; the config, checkpoints "
        "(checkpoint.pt) and summary.json go to --out.",
        func=cmd_train,
    )
    _add_run_options(train, "runs/train", agent_required=True)

    learner = _command(
        sub,
        "learner",
        help="the parameter-server learner of a distributed run (a Zenoh router)",
        description="Serve a distributed run: a Zenoh router listening on --listen that registers actors, applies "
        "their gradients (or learns from their rollouts) Hogwild-style with the shared RMSProp, and "
        "publishes versioned weights. Writes config.toml, learner.json (endpoint, run name), periodic "
        "checkpoints and summary.json to --out. See docs/protocol.md and deploy/README.md.",
        func=cmd_learner,
    )
    _add_run_options(learner, "runs/learner", agent_required=False)
    _add_service_options(learner)
    learner.add_argument(
        "--secure",
        metavar="DIR",
        help=f"mutual TLS with the certificates of usfnav secure init DIR (or its learner/ folder): listens on tls/ "
        f"only (default {SECURE_ENDPOINT}) and admits only actors whose certificate DIR's CA signed",
    )

    actor = _command(
        sub,
        "actor",
        help="an actor of a distributed run: acts in the env, pushes updates",
        description="Connect to a learner (retrying while it is away), register, fetch weights, and act in N tasks "
        "with batched inference, pushing gradients (distributed A3C) or rollouts. Survives learner "
        "restarts. The agent, scenes and tasks come from the learner; scene files are found by content "
        "at the learner's paths or in --scenes.",
        func=cmd_actor,
    )
    actor.add_argument(
        "--connect",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help=f"the learner's endpoint, e.g. {DEFAULT_ENDPOINT} (repeatable)",
    )
    actor.add_argument("--envs", type=int, help="tasks stepped at once (default: the run's actor_envs)")
    actor.add_argument("--mode", choices=ACTOR_MODES, help="what to push (default: the run's mode)")
    actor.add_argument("--run", help="run name (default: the only run on the router)")
    actor.add_argument("--name", help="actor name (default: HOST-PID)")
    actor.add_argument(
        "--scenes",
        action="append",
        default=[],
        metavar="DIR",
        help="folder that holds the learner's scene files, when they are elsewhere on this host",
    )
    actor.add_argument("--by-value", action="store_true", help="rollouts carry feature vectors instead of state ids")
    actor.add_argument("--threads", type=int, default=1, help="torch threads")
    actor.add_argument("--zenoh-config", help="a Zenoh json5 config to start from (see deploy/zenoh/)")
    actor.add_argument(
        "--secure",
        metavar="FOLDER",
        help="mutual TLS with the identity in FOLDER (DIR/actors/NAME of usfnav secure init); the name defaults "
        "to its certificate's, NAME, and --connect must be a tls/ endpoint",
    )
    actor.add_argument(
        "--replica",
        action="store_true",
        help="one of several actors that share the --secure certificate (compose's deploy.replicas): named "
        "NAME.HOST-PID, which that certificate also proves",
    )

    relay = _command(
        sub,
        "relay",
        help="a Zenoh router for one actor host: the learner then sends each weights broadcast once per host",
        description="Relay between the actors of this host and the learner. Without a relay each actor process "
        "holds its own link to the learner, which sends every weights broadcast once per actor process; with one "
        "relay per host the learner sends it once per host, and the relay passes it to its actors. Start one relay "
        "on each actor host, connected to the learner, and point that host's actors at it instead of the learner: "
        f"usfnav actor --connect {RELAY_ENDPOINT}. Updates, hellos, queries, stats and liveliness go through it "
        "both ways; it is Zenoh's own routing between two routers, the same for every run. It reconnects by "
        "itself when the learner restarts and logs each time the link comes up or goes down. SIGTERM or Ctrl-C "
        "stop it (exit 0). See deploy/README.md.",
        func=cmd_relay,
    )
    relay.add_argument(
        "--connect",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="the learner's endpoint, e.g. tcp/10.0.0.1:7447 (repeatable)",
    )
    relay.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"where this host's actors connect (repeatable; default {RELAY_ENDPOINT}, {SECURE_RELAY_ENDPOINT} "
        "with --secure)",
    )
    relay.add_argument(
        "--zenoh-config",
        help="a Zenoh json5 config to start from, as the learner's (deploy/zenoh/multi-host.json5 across hosts); "
        "shared memory stays on for this host's actors",
    )
    relay.add_argument(
        "--secure",
        metavar="FOLDER",
        help="mutual TLS with the identity in FOLDER (DIR/relays/NAME of usfnav secure add-relay): listens on and "
        "connects over tls/ only, and lets its actors do only what the learner lets actors do",
    )

    secure = _command(
        sub,
        "secure",
        help="certificates for mutual TLS between a learner and its actors",
        description="A private CA and certificates for the secure profile (learner --secure DIR, actor --secure "
        "DIR/actors/NAME). Keys are written 0600 and never printed.",
    )
    secure_sub = secure.add_subparsers(dest="secure_command", required=True, metavar="COMMAND")
    init = _command(
        secure_sub,
        "init",
        help="a new CA, the learner's certificate and one per actor",
        description=cmd_secure_init.__doc__,
        func=cmd_secure_init,
    )
    init.add_argument("dir", metavar="DIR", help="folder for the CA and the identities (must not hold a CA yet)")
    init.add_argument(
        "--learner-host",
        required=True,
        metavar="HOST[,HOST...]",
        help="every IP or DNS name actors connect to (the certificate names them, so name checks stay on)",
    )
    init.add_argument("--actors", metavar="NAME[,NAME...]", help="actor names, one certificate each")
    init.add_argument("--days", type=int, default=365, help="how long the certificates are valid")
    add = _command(
        secure_sub,
        "add-actor",
        help="one more actor's certificate, signed by DIR's CA",
        description=cmd_secure_add_actor.__doc__,
        func=cmd_secure_add_actor,
    )
    add.add_argument("dir", metavar="DIR", help="the folder of usfnav secure init")
    add.add_argument("name", metavar="NAME", help="the actor's name (1 to 64 of A-Z a-z 0-9 _ -)")
    add.add_argument("--days", type=int, default=365, help="how long the certificate is valid")
    add_relay = _command(
        secure_sub,
        "add-relay",
        help="a relay's certificate (usfnav relay --secure), signed by DIR's CA",
        description=cmd_secure_add_relay.__doc__ + " A relay sees its actors' traffic in the clear (TLS ends "
        "there), and its certificate is trusted like the learner's for the hosts it names: issue one only to a "
        "machine you trust as much as the learner's.",
        func=cmd_secure_add_relay,
    )
    add_relay.add_argument("dir", metavar="DIR", help="the folder of usfnav secure init")
    add_relay.add_argument(
        "name", metavar="NAME", help="the relay's name, unlike any actor's (1 to 64 of A-Z a-z 0-9 _ -)"
    )
    add_relay.add_argument(
        "--host",
        default="127.0.0.1,localhost",
        metavar="HOST[,HOST...]",
        help="every IP or DNS name this host's actors dial to reach the relay (the certificate names them)",
    )
    add_relay.add_argument("--days", type=int, default=365, help="how long the certificate is valid")
    revoke = _command(
        secure_sub,
        "revoke",
        help="revoke an actor's or a relay's certificate: the learner refuses it from then on",
        description=cmd_secure_revoke.__doc__ + " The TLS link of a revoked certificate still opens (Zenoh's TLS "
        "reads no revocation list): it can still receive the weights. Where that matters, make a new CA "
        "(docs/security.md).",
        func=cmd_secure_revoke,
    )
    revoke.add_argument("dir", metavar="DIR", help="the folder of usfnav secure init")
    revoke.add_argument("name", metavar="NAME", help="the actor or relay whose certificate to revoke")

    launch = _command(
        sub,
        "launch",
        help="the main job: a learner and N actor processes on this machine",
        description="Start a learner and N actors (spawned processes) on this machine and train until --frames, "
        "--minutes or the config's target; Ctrl-C stops everything cleanly. Prints and writes the same "
        "summary.json as usfnav train.",
        func=cmd_launch,
    )
    _add_run_options(launch, "runs/launch", agent_required=False)
    _add_service_options(launch)
    launch.add_argument(
        "--actors",
        type=int,
        default=2,
        help="actor processes; unless you set actor_envs they share 256 envs, and unless you set learner_batch "
        "the learner sums one update of each into a step, so a step covers the same frames however many there "
        "are (docs/scaling.md)",
    )
    launch.add_argument(
        "--secure",
        action="store_true",
        help="everything over mutual TLS on loopback, with a throwaway CA and certificates in RUN/pki",
    )
    launch.add_argument("--envs", type=int, help="tasks per actor (config key actor_envs; default: 256 / --actors)")
    launch.add_argument("--mode", choices=ACTOR_MODES, help="what actors push (config key mode)")
    launch.add_argument(
        "--dashboard",
        action="store_true",
        help="also open the rerun dashboard for the run (usfnav dashboard OUT)",
    )

    board = _command(
        sub,
        "dashboard",
        help="open the live rerun dashboard of a run, or a finished run's recording",
        description="Open the rerun viewer with the dashboard layout (scene maps with trajectories, what the traced "
        "agents see, per-goal curves, learner curves, the fleet). Given a run folder, it connects to the run's "
        "live rerun server when the run is going (RUN_DIR/dashboard.json), else opens RUN_DIR/dashboard*.rrd. "
        "The native viewer opens where there is a display; elsewhere, or with --web, the web viewer is "
        "served on 127.0.0.1 and its address printed. Ctrl-C closes it. See docs/dashboard.md.",
        func=cmd_dashboard,
    )
    where = board.add_mutually_exclusive_group(required=True)
    where.add_argument("run_dir", nargs="?", metavar="RUN_DIR", help="run folder of usfnav train, learner or launch")
    where.add_argument(
        "--connect", metavar="ENDPOINT", help="a rerun server: rerun+http://HOST:PORT/proxy or HOST:PORT"
    )
    board.add_argument(
        "--web", action="store_true", help="serve the web viewer on 127.0.0.1 even where there is a display"
    )
    board.add_argument("--web-port", type=int, default=9090, help="the web viewer's HTTP port (a free one if taken)")

    plot = _command(
        sub,
        "plot",
        help="draw a run's per-goal training curves as a PNG",
        description="Read RUN/metrics.jsonl and draw, per scene, the episode length (optimal dashed), length / "
        "shortest path, episode reward and max value of each training goal against frames or minutes, like the "
        "thesis's Figs. 4.2 and 4.3. The length / shortest row counts only episodes from the run's own starts (not "
        "a start curriculum's), as the stopping rule does, and draws the run's target_ratio from RUN/config.toml "
        "(1.5x, the convergence criterion of docs/results.md, when the run set none); with --smooth 100 it is "
        "the mean the stopping rule compares. The title names the agent and the run folder.",
        func=cmd_plot,
    )
    plot.add_argument("run", help="run folder")
    plot.add_argument("--out", help="PNG path (default: RUN/curves.png)")
    plot.add_argument("--smooth", type=int, default=20, help="mean over this many episodes")
    plot.add_argument(
        "--x",
        choices=("frames", "minutes"),
        default="frames",
        help="the x axis: training frames, or minutes of training by the wall clock since the run's first logged "
        "row; a resumed run's segments follow each other, the time between a segment's end and the --resume "
        "(15 s or more with nothing logged) left out",
    )

    pre = _command(
        sub,
        "pretrain",
        help="pre-train phi and omega for usf-ma and usf-hybrid (Algorithm 11)",
        description="Collect every shortest path from every start to each training goal, then train the "
        "convolutional autoencoder (reconstruction + forward- + inverse-dynamics losses, Eq. 6.4) and "
        "the omega network (reward regression, Eq. 6.6) on them with Adam. usf-ma and usf-hybrid load "
        "the file: usfnav train --agent usf-ma --set pretrained=FILE.",
        func=cmd_pretrain,
    )
    pre.add_argument("--scenes", required=True, help="folder of scene dumps with observations, or one file")
    pre.add_argument("--out", required=True, help="file to write (e.g. runs/pretrained.pt)")
    pre.add_argument("--goals", help="SCENE:STATE,... goals (default: those stored in the scene files)")
    pre.add_argument(
        "--goal-split",
        choices=GOAL_SPLITS,
        default=THESIS,
        help="heldout: refuse --goals that are held-out evaluation goals, as a run with goal_split = heldout does",
    )
    pre.add_argument("--history", type=int, default=4, help="stacked frames; must match the agent's history")
    pre.add_argument("--steps", type=int, default=2000, help="gradient steps")
    pre.add_argument("--batch", type=int, default=64, help="transitions per step")
    pre.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    pre.add_argument("--seed", type=int, default=0)

    evaluate = _command(
        sub,
        "eval",
        help="evaluate a checkpoint with the thesis's protocols",
        description="Evaluations of trained checkpoints: the thesis's zero-shot and fine-tuning protocols "
        "(Tables 7.1 and 8.1, Figs. 7.3 and 8.5; docs/evaluation.md).",
    )
    eval_sub = evaluate.add_subparsers(dest="eval_command", required=True, metavar="PROTOCOL")
    zero = _command(
        eval_sub,
        "zero-shot",
        help="success rate, length, SPL and collisions on every goal state",
        description="Every state of every scene as a goal (or --goals-per-scene of them), --episodes random starts "
        "each (the same for every checkpoint at the same --seed), at most --max-steps steps, sampled "
        "actions unless --greedy. Batched: one forward pass acts for up to --batch episodes. Writes "
        "episodes.csv, goals.csv, table.md (laid out like the thesis's Table 7.1) and summary.json, with "
        "training goals reported apart from unseen ones, and a random walk's figures on the same episodes beside "
        "the agent's (its files in OUT/random). --split heldout: only the held-out evaluation goals count as unseen.",
        func=cmd_eval_zero_shot,
    )
    zero.add_argument("--checkpoint", required=True, help="checkpoint.pt of a run")
    zero.add_argument("--scenes", required=True, help="the scene dumps it was trained on (same content and order)")
    zero.add_argument("--out", default="runs/eval/zero-shot", help="output folder")
    _add_zero_shot_options(zero)

    tune = _command(
        eval_sub,
        "finetune",
        help="fine-tuning transfer to new goals at distance 1, 2, 4 and random",
        description="For each of --trials fixed seeds (the same for every agent) and each distance, pick a new goal "
        "that many steps from a training goal (or any new goal for 'random'), fine-tune a copy of the "
        "checkpoint on it for --frames frames with the in-process trainer, and log episode length "
        "against frames; each trial's log line says after how many frames its last 100 episodes came within "
        "1.5x the shortest path. Writes curves.csv.gz and finetune.png (episode length over the shortest path "
        "against frames, one standard deviation shaded, one panel per distance, like the thesis's Fig. 7.3). "
        "--from-scratch runs the same trials from a fresh initialisation of the checkpoint's config: the "
        "baseline transfer must beat.",
        func=cmd_eval_finetune,
    )
    tune.add_argument("--checkpoint", required=True, help="checkpoint.pt of a run")
    tune.add_argument("--scenes", required=True, help="the scene dumps it was trained on")
    tune.add_argument("--out", default="runs/eval/finetune", help="output folder")
    tune.add_argument("--frames", type=int, default=200_000, help="fine-tuning frames per trial and distance")
    tune.add_argument("--trials", type=int, default=5, help="trials (fixed seeds)")
    tune.add_argument("--distances", default="1,2,4,random", help="comma-separated distances from the training goals")
    tune.add_argument(
        "--from-scratch",
        action="store_true",
        help="start each trial from a fresh initialisation of the checkpoint's config instead of its weights",
    )
    tune.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a training setting for fine-tuning, e.g. --set envs_per_worker=16",
    )

    rep = _command(
        sub,
        "report",
        help="zero-shot and fine-tuning results of several checkpoints in one markdown report",
        description="Run (or collect, when OUT/<run>/<protocol>/ already holds results made with the same settings) "
        "the zero-shot protocol and the fine-tuning protocol for each checkpoint, then write "
        "OUT/report.md: per agent, the zero-shot figures as mean +- standard deviation over its "
        "checkpoints (seeds) next to a uniformly random policy on the same episodes, a success plot, "
        "each checkpoint's table, and the fine-tuning plot and table of all of them. OUT/<run>/ keeps what the "
        "report read of the checkpoint, so a checkpoint that is gone is served from there when OUT holds all "
        "its results.",
        func=cmd_report,
    )
    rep.add_argument(
        "checkpoints", nargs="+", metavar="CKPT", help="checkpoint.pt files (labelled by their run folder)"
    )
    rep.add_argument("--scenes", required=True, help="the scene dumps they were trained on")
    rep.add_argument("--out", default="runs/report", help="output folder")
    _add_zero_shot_options(rep)
    rep.add_argument(
        "--finetune-frames",
        type=int,
        default=200_000,
        help="fine-tuning frames per trial and distance (0: skip fine-tuning)",
    )
    rep.add_argument("--trials", type=int, default=5, help="fine-tuning trials (fixed seeds)")
    rep.add_argument("--distances", default="1,2,4,random", help="fine-tuning distances")
    rep.add_argument(
        "--finetune-per-agent",
        type=int,
        default=0,
        help="fine-tune only the first N checkpoints given of each agent (0: all); fine-tuning costs far more than "
        "zero-shot",
    )
    rep.add_argument(
        "--finetune-from-scratch",
        action="store_true",
        help="also run the fine-tuning trials from a fresh initialisation, the baseline transfer must beat: once for "
        "each agent's settings (checkpoints that differ only in their seed share them)",
    )
    rep.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="protocol runs at a time, each in its own process with its share of the cores",
    )

    scenes = _command(
        sub,
        "scenes",
        help="inspect, generate and featurise scene dumps",
        description="Scene dumps in the AI2-THOR HDF5 layout (one row per grid location and heading).",
    )
    scenes_sub = scenes.add_subparsers(dest="scenes_command", required=True, metavar="SUBCOMMAND")

    info = _command(
        scenes_sub,
        "info",
        help="validate dumps and print what they hold",
        description="Validate each dump (keys, shapes, dtypes, index ranges) and print its states, extent, "
        "rotations, features, reachability and training goals. A bad file gets one line naming the file, "
        "key, expected and found value, and the exit code is 1.",
        func=cmd_scenes_info,
    )
    info.add_argument("files", nargs="+", metavar="FILE", help="scene .h5 files or folders of them")

    build = _command(
        scenes_sub,
        "build",
        help="generate furnished rooms rendered with MuJoCo",
        description="Generate procedural rooms (bathroom, bedroom, kitchen, living room) on a 0.5 m grid, render "
        "every state headless with MuJoCo (MUJOCO_GL=egl by default; osmesa also works) and write dumps "
        "in the public layout. The same seed gives identical files.",
        func=cmd_scenes_build,
    )
    build.add_argument(
        "--preset",
        choices=["tiny", "thesis"],
        required=True,
        help="tiny: one scene of at most 64 states for tests; thesis: four scenes of 180, 408, 468 and 676 states "
        "(within 5%%)",
    )
    build.add_argument("--out", required=True, help="output folder")
    build.add_argument("--seed", type=int, default=0, help="generator seed")
    build.add_argument("--size", type=_size, default=(300, 400), metavar="HxW", help="observation size in pixels")
    build.add_argument(
        "--feature-samples",
        type=int,
        default=1,
        help="features per state; samples after the first are rendered at a Gaussian offset of the camera (the "
        "public dumps hold 10)",
    )
    build.add_argument(
        "--extractor",
        choices=EXTRACTORS,
        default=DEFAULT_EXTRACTOR,
        help="what writes resnet_feature (see docs/scenes.md)",
    )
    build.add_argument("--weights", help="local ResNet-50 ImageNet weights for --extractor resnet50")
    build.add_argument("--jobs", type=int, default=None, help="render processes (default: number of cores, at most 4)")

    feats = _command(
        scenes_sub,
        "features",
        help="recompute resnet_feature from a dump's observations",
        description="Replace a dump's resnet_feature with another extractor's output (one sample per state) and "
        "record the extractor in the file's attributes.",
        func=cmd_scenes_features,
    )
    feats.add_argument("files", nargs="+", metavar="FILE", help="scene .h5 files or folders of them")
    feats.add_argument("--extractor", choices=EXTRACTORS, default=DEFAULT_EXTRACTOR, help="feature extractor")
    feats.add_argument("--weights", help="local ResNet-50 ImageNet weights for --extractor resnet50")

    preview = _command(
        scenes_sub,
        "preview",
        help="save a contact sheet of a dump's first-person frames",
        description="Save a PNG of first-person frames from evenly spread states, cycling through headings.",
        func=cmd_scenes_preview,
    )
    preview.add_argument("file", help="scene .h5 file")
    preview.add_argument("--out", required=True, help="PNG path")
    preview.add_argument("--count", type=int, default=8, help="number of frames")
    preview.add_argument("--width", type=int, default=200, help="width of each frame in the sheet")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging()
    try:
        return args.func(args)
    except USER_ERRORS as exc:
        print(f"usfnav: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # a child process of launch failed; it printed its own error
        print(f"usfnav: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("usfnav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
