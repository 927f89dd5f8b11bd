"""The `usfnav` command line."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from common.agents.networks import AGENTS
from common.scenes.features import DEFAULT_EXTRACTOR, EXTRACTORS, FeatureExtractorError
from common.scenes.format import ROTATIONS, Scene, SceneFormatError, load_scene, scene_paths

USER_ERRORS = (SceneFormatError, FeatureExtractorError, ValueError, FileNotFoundError)


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 300x400, got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError("frames must be at least 16x16")
    return h, w


def describe(scene: Scene) -> list[str]:
    """The lines `usfnav scenes info` prints for one scene."""
    n = scene.num_states
    x, z = scene.location[:, 0], scene.location[:, 1]
    locations = len(np.unique(scene.location, axis=0))
    rotations = sorted(set(scene.rotation.tolist()))
    moves = scene.graph >= 0
    reachable = scene.distance >= 0
    off_diagonal = n * n - n
    reachable_pairs = (reachable.sum() - n) / off_diagonal if off_diagonal else 1.0
    lines = [
        f"{scene.path}",
        f"  name              {scene.name}" + (f" ({scene.attrs['room_type']})" if "room_type" in scene.attrs else ""),
        f"  states            {n} ({locations} locations x {len(rotations)} rotations)",
        f"  location extent   x {x.min():.2f} .. {x.max():.2f} m, z {z.min():.2f} .. {z.max():.2f} m",
        f"  rotations         {', '.join(str(r) for r in rotations)} degrees" + ("" if set(rotations) == set(ROTATIONS) else f" (missing {sorted(set(ROTATIONS) - set(rotations))})"),
        f"  features          {tuple(scene.features.shape)} float32, extractor: {scene.feature_extractor}"
        + ("" if "feature_extractor" in scene.attrs else " (no attribute; public dumps hold ImageNet ResNet-50 features)"),
        f"  graph             {int(moves.sum())} of {moves.size} moves possible ({1 - moves.mean():.0%} blocked)",
        f"  reachability      {reachable_pairs:.1%} of ordered state pairs; longest shortest path {int(scene.distance.max())} steps",
        f"  training goals    {' '.join(str(g) for g in scene.training_goals) if scene.training_goals else 'none stored'}",
        f"  content hash      {scene.content_hash}",
    ]
    if "generator" in scene.attrs:
        lines.append(f"  generator         {scene.attrs['generator']}, seed {scene.attrs.get('seed')}")
    lines += [f"  warning           {w}" for w in scene.warnings]
    return lines


def cmd_scenes_info(args) -> int:
    failed = 0
    for spec in args.files:
        try:
            for path in scene_paths(spec):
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
    paths = build_preset(args.preset, args.out, args.seed, size=args.size, samples=args.feature_samples, extractor=args.extractor, weights=args.weights, jobs=args.jobs)
    for path in paths:
        scene = load_scene(path, check_consistency=False)
        print(f"wrote {path}: {scene.num_states} states, goals {list(scene.training_goals)}")
    print(f"built preset {args.preset!r} in {time.perf_counter() - start:.1f} s")
    return 0


def cmd_scenes_features(args) -> int:
    from common.scenes.build import rewrite_features

    for spec in args.files:
        for path in scene_paths(spec):
            name = rewrite_features(path, args.extractor, args.weights)
            print(f"{path}: resnet_feature rewritten by {name}")
    return 0


def cmd_scenes_preview(args) -> int:
    from PIL import Image

    scene = load_scene(args.file, check_consistency=False)
    # Evenly spaced states, cycling through headings, so the sheet shows several walls of the room.
    cells = np.unique(scene.location, axis=0)
    picks = []
    for k, cell in enumerate(cells[np.linspace(0, len(cells) - 1, args.count).astype(int)]):
        here = np.flatnonzero((scene.location == cell).all(axis=1))
        picks.append(int(here[k % len(here)]))
    frames = scene.observations(picks)
    tiles = [Image.fromarray(f).resize((args.width, args.width * f.shape[0] // f.shape[1]), Image.Resampling.LANCZOS) for f in frames]
    columns = min(4, len(tiles))
    rows = -(-len(tiles) // columns)
    sheet = Image.new("RGB", (columns * tiles[0].width, rows * tiles[0].height))
    for i, tile in enumerate(tiles):
        sheet.paste(tile, ((i % columns) * tile.width, (i // columns) * tile.height))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    print(f"wrote {args.out}: states {picks}")
    return 0


def cmd_demo(args) -> int:
    """Until the distributed service lands: build the tiny preset, summarise it, and drive the env."""
    from common.env.vector import VectorNavigationEnv
    from common.scenes.build import build_preset

    scene_dir = Path(args.out) / "scenes"
    paths = build_preset("tiny", scene_dir, args.seed)
    scenes = [load_scene(p) for p in paths]
    for scene in scenes:
        print("\n".join(describe(scene)))
    tasks = [(i, g) for i, s in enumerate(scenes) for g in s.training_goals]
    for policy in ("expert", "random"):
        env = VectorNavigationEnv(scenes, tasks, max_episode_steps=500)
        _, info = env.reset(seed=args.seed)
        optimal = info["distance"].astype(float)
        rng = np.random.default_rng(args.seed)
        lengths, shortest = [], []
        pending = optimal.copy()
        for _ in range(20_000):
            actions = env.expert_actions() if policy == "expert" else rng.integers(0, 4, env.num_envs)
            _, _, terminated, truncated, info = env.step(actions)
            for i in np.flatnonzero(terminated | truncated):
                lengths.append(info["episode_length"][i])
                shortest.append(pending[i])
                pending[i] = info["distance"][i]
            if len(lengths) >= 200:
                break
        print(f"{policy:>6} policy: {len(lengths)} episodes, mean length {np.mean(lengths):.1f} steps, mean shortest path {np.mean(shortest):.1f} steps")
    return 0


def _parse_goals(text: str, scenes: list[Scene]) -> list[tuple[int, int]]:
    names = {s.name: i for i, s in enumerate(scenes)}
    tasks = []
    for item in text.split(","):
        name, _, goal = item.strip().rpartition(":")
        if name not in names or not goal.isdigit():
            raise ValueError(f"--goals: expected SCENE:STATE items with SCENE in {sorted(names)}, got {item!r}")
        tasks.append((names[name], int(goal)))
    return tasks


def _training_tasks(goals: str | None, scenes: list[Scene]) -> list[tuple[int, int]]:
    """--goals when given, else every training goal the scene files store."""
    tasks = _parse_goals(goals, scenes) if goals else [(i, g) for i, s in enumerate(scenes) for g in s.training_goals]
    if not tasks:
        raise ValueError("no training goals: the scenes store none, so pass --goals SCENE:STATE,...")
    return tasks


def cmd_train(args) -> int:
    """Train an agent in this process with Hogwild worker threads."""
    from common.training.config import load_config
    from common.training.hogwild import HogwildTrainer

    overrides = dict(item.split("=", 1) for item in args.set)
    overrides["agent"] = args.agent
    if args.frames:
        overrides["frames"] = args.frames
    if args.minutes:
        overrides["minutes"] = args.minutes
    config = load_config(args.config, overrides)
    scenes = [load_scene(p) for p in scene_paths(args.scenes)]
    tasks = _training_tasks(args.goals, scenes)
    trainer = HogwildTrainer(config, scenes, tasks, args.out, resume=args.resume)
    print(f"training {config.agent} on {len(tasks)} tasks in {len(scenes)} scenes with {config.workers} workers x {config.envs_per_worker} envs; run folder {args.out}")
    summary = trainer.run(log=lambda line: print(line, flush=True))
    print(f"done: {summary['frames']:,} frames in {summary['wall_seconds']:.0f} s ({summary['frames_per_second']:,.0f} frames/s), {summary['updates']:,} updates; checkpoint {summary['checkpoint']}")
    for task in summary["tasks"]:
        if task["episodes"]:
            print(f"  {task['scene']}:{task['goal']}  mean length {task['mean_length_last_100']:.1f} over {task['episodes']} episodes, shortest {task['mean_shortest_last_100']:.1f}")
    return 0


def cmd_pretrain(args) -> int:
    """Algorithm 11: pre-train phi (autoencoder with dynamics losses) and omega on expert rollouts."""
    from common.agents.pretrain import pretrain
    from common.training.checkpoint import save_checkpoint

    scenes = [load_scene(p) for p in scene_paths(args.scenes)]
    tasks = _training_tasks(args.goals, scenes)
    tables = [scene.grey_frames() for scene in scenes]
    result = pretrain(scenes, tasks, tables, args.history, args.steps, args.batch, args.lr, args.seed)
    result["scenes"] = [{"name": s.name, "content_hash": s.content_hash} for s in scenes]
    save_checkpoint(args.out, result)
    print(f"pre-trained on {result['transitions']} expert transitions for {args.steps} steps; wrote {args.out}")
    for key in result["final_losses"]:
        print(f"  {key:<17} {result['first_losses'][key]:.4f} -> {result['final_losses'][key]:.4f}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    parser = argparse.ArgumentParser(prog="usfnav", description="Distributed deep RL for target-driven visual navigation (Universal Successor Features agents).", formatter_class=fmt)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("demo", help="the main job for now: build the tiny preset, summarise it, run the expert and a random policy", description=cmd_demo.__doc__, formatter_class=fmt)
    demo.add_argument("--out", default="runs/demo", help="folder for the generated scenes")
    demo.add_argument("--seed", type=int, default=0, help="scene and policy seed")
    demo.set_defaults(func=cmd_demo)

    train = sub.add_parser("train", help="train an agent in one process (Hogwild worker threads)", description="Train an agent on scene dumps with Hogwild A3C workers in this process. Hyperparameters come from --config (TOML; see deploy/configs/) and --set overrides; the config, checkpoints (checkpoint.pt) and summary.json go to --out.", formatter_class=fmt)
    train.add_argument("--agent", required=True, choices=AGENTS, help="which agent")
    train.add_argument("--scenes", required=True, help="folder of scene dumps, or one file")
    train.add_argument("--config", help="TOML file of hyperparameters")
    budget = train.add_mutually_exclusive_group()
    budget.add_argument("--frames", type=int, help="stop after this many environment frames")
    budget.add_argument("--minutes", type=float, help="stop after this many minutes")
    train.add_argument("--out", default="runs/train", help="run folder")
    train.add_argument("--goals", help="SCENE:STATE,... training goals (default: those stored in the scene files)")
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one config value, e.g. --set envs_per_worker=16")
    train.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    train.set_defaults(func=cmd_train)

    pre = sub.add_parser("pretrain", help="pre-train phi and omega for usf-ma and usf-hybrid (Algorithm 11)", description="Collect every shortest path from every start to each training goal, then train the convolutional autoencoder (reconstruction + forward- + inverse-dynamics losses, Eq. 6.4) and the omega network (reward regression, Eq. 6.6) on them with Adam. usf-ma and usf-hybrid load the file: usfnav train --agent usf-ma --set pretrained=FILE.", formatter_class=fmt)
    pre.add_argument("--scenes", required=True, help="folder of scene dumps with observations, or one file")
    pre.add_argument("--out", required=True, help="file to write (e.g. runs/pretrained.pt)")
    pre.add_argument("--goals", help="SCENE:STATE,... goals (default: the scene files' training goals)")
    pre.add_argument("--history", type=int, default=4, help="stacked frames; must match the agent's history")
    pre.add_argument("--steps", type=int, default=2000, help="gradient steps")
    pre.add_argument("--batch", type=int, default=64, help="transitions per step")
    pre.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    pre.add_argument("--seed", type=int, default=0)
    pre.set_defaults(func=cmd_pretrain)

    scenes = sub.add_parser("scenes", help="inspect, generate and featurise scene dumps", description="Scene dumps in the AI2-THOR HDF5 layout (one row per grid location and heading).", formatter_class=fmt)
    scenes_sub = scenes.add_subparsers(dest="scenes_command", required=True, metavar="SUBCOMMAND")

    info = scenes_sub.add_parser("info", help="validate dumps and print what they hold", description="Validate each dump (keys, shapes, dtypes, index ranges) and print its states, extent, rotations, features, reachability and training goals. A bad file gets one line naming the file, key, expected and found value, and the exit code is 1.", formatter_class=fmt)
    info.add_argument("files", nargs="+", metavar="FILE", help="scene .h5 files or folders of them")
    info.set_defaults(func=cmd_scenes_info)

    build = scenes_sub.add_parser("build", help="generate furnished rooms rendered with MuJoCo", description="Generate procedural rooms (bathroom, bedroom, kitchen, living room) on a 0.5 m grid, render every state headless with MuJoCo (MUJOCO_GL=egl by default; osmesa also works) and write dumps in the public layout. The same seed gives identical files.", formatter_class=fmt)
    build.add_argument("--preset", choices=["tiny", "thesis"], required=True, help="tiny: one scene of at most 64 states for tests; thesis: four scenes of 180, 408, 468 and 676 states (within 5%%)")
    build.add_argument("--out", required=True, help="output folder")
    build.add_argument("--seed", type=int, default=0, help="generator seed")
    build.add_argument("--size", type=_size, default=(300, 400), metavar="HxW", help="observation size in pixels")
    build.add_argument("--feature-samples", type=int, default=1, help="features per state; samples after the first are rendered at a Gaussian offset of the camera (the public dumps hold 10)")
    build.add_argument("--extractor", choices=EXTRACTORS, default=DEFAULT_EXTRACTOR, help="what writes resnet_feature (see docs/scenes.md)")
    build.add_argument("--weights", help="local ResNet-50 ImageNet weights for --extractor resnet50")
    build.add_argument("--jobs", type=int, default=None, help="render processes (default: number of cores, at most 4)")
    build.set_defaults(func=cmd_scenes_build)

    feats = scenes_sub.add_parser("features", help="recompute resnet_feature from a dump's observations", description="Replace a dump's resnet_feature with another extractor's output (one sample per state) and record the extractor in the file's attributes.", formatter_class=fmt)
    feats.add_argument("files", nargs="+", metavar="FILE", help="scene .h5 files or folders of them")
    feats.add_argument("--extractor", choices=EXTRACTORS, default=DEFAULT_EXTRACTOR, help="feature extractor")
    feats.add_argument("--weights", help="local ResNet-50 ImageNet weights for --extractor resnet50")
    feats.set_defaults(func=cmd_scenes_features)

    preview = scenes_sub.add_parser("preview", help="save a contact sheet of a dump's first-person frames", description="Save a PNG of first-person frames from evenly spread states, cycling through headings.", formatter_class=fmt)
    preview.add_argument("file", help="scene .h5 file")
    preview.add_argument("--out", required=True, help="PNG path")
    preview.add_argument("--count", type=int, default=8, help="number of frames")
    preview.add_argument("--width", type=int, default=200, help="width of each frame in the sheet")
    preview.set_defaults(func=cmd_scenes_preview)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except USER_ERRORS as exc:
        print(f"usfnav: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("usfnav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
