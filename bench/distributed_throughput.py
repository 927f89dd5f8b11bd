"""The distributed service against the in-process reference design, side by side in one run.

    python bench/distributed_throughput.py --scenes scenes/thesis [--agent zhu] [--seconds 60] [--actors 2]
        [--wire bf16,fp32] [--links tcp,multi-host,tls] [--modes gradients,rollouts]

These configurations, one after the other on this machine:
- the in-process reference design (one task per Hogwild worker thread, batch-1 acting, 5-step gradients),
  as in bench/train_throughput.py;
- `usfnav launch` in gradient mode: a learner and N actor processes, actors push A3C gradients;
- `usfnav launch` in rollout mode: actors push rollouts by reference, the learner computes the gradients;
each launch once per `--wire` precision (weights and gradients in bfloat16 or float32 on the wire) and per
`--links`: plain TCP (on one machine, Zenoh's shared memory carries the large payloads); plain TCP with
deploy/zenoh/multi-host.json5 (shared memory off, every byte through the socket, as between machines); or
mutual TLS with a throwaway PKI (`usfnav launch --secure`, whose configs also turn shared memory off). TLS
against multi-host is the cost of encryption.
For each it prints frames/s (frames the learner applied, per second of the learner's run), the ratio to
the reference design, bytes on the wire per frame, learner updates/s, weight-broadcast latency p50/p99
(from publishing to an actor acting with the new version) and policy lag.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

# this folder's modules, and the repository's packages without an install
sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parent.parent)]

from train_throughput import measure  # noqa: E402

from common.scenes.format import load_scene, scene_paths  # noqa: E402
from common.training.config import LearnerSpec, load_config  # noqa: E402
from common.training.precision import WIRE_PRECISIONS  # noqa: E402
from deploy.launch import launch  # noqa: E402

LINKS = ("tcp", "multi-host", "tls")
MODES = ("gradients", "rollouts")
MULTI_HOST = Path(__file__).resolve().parent.parent / "deploy" / "zenoh" / "multi-host.json5"


def distributed(
    agent: str,
    scene_dir: str,
    seconds: float,
    actors: int,
    mode: str,
    envs: int,
    wire_precision: str = "bf16",
    link: str = "tcp",
) -> dict:
    config = load_config(
        None,
        {
            "agent": agent,
            "mode": mode,
            "wire_precision": wire_precision,
            "actor_envs": envs,
            "minutes": seconds / 60,
            "status_seconds": 1e9,
            "checkpoint_seconds": 1e9,
        },
    )
    with tempfile.TemporaryDirectory() as out:
        zenoh_config = str(MULTI_HOST) if link == "multi-host" else None
        spec = LearnerSpec(config, scene_dir, Path(out) / "run", listen=(), zenoh_config=zenoh_config)
        return launch(spec, actors, secure=link == "tls")


def launch_arguments(description: str) -> argparse.ArgumentParser:
    """The options of the benchmarks that run `usfnav launch`."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--scenes", required=True, help="folder of scene dumps (the thesis preset for docs/benchmarks.md)"
    )
    parser.add_argument("--agent", default="zhu")
    parser.add_argument("--seconds", type=float, default=60.0, help="training time per run")
    parser.add_argument("--actors", type=int, default=2, help="actor processes of the distributed runs")
    parser.add_argument("--envs", type=int, default=128, help="envs per actor (the default actor_envs)")
    return parser


def main() -> None:
    parser = launch_arguments(__doc__)
    parser.add_argument("--wire", default="bf16,fp32", help="comma-separated wire precisions to run launch with")
    parser.add_argument(
        "--links",
        default="tcp",
        help="comma-separated: tcp (plain), multi-host (plain, shared memory off), tls (usfnav launch --secure)",
    )
    parser.add_argument("--modes", default="gradients,rollouts", help="comma-separated launch modes")
    args = parser.parse_args()
    wires, links, modes = args.wire.split(","), args.links.split(","), args.modes.split(",")
    if not set(wires) <= set(WIRE_PRECISIONS):
        parser.error(f"--wire: expected some of {', '.join(WIRE_PRECISIONS)}, got {args.wire!r}")
    if not set(links) <= set(LINKS):
        parser.error(f"--links: expected some of {', '.join(LINKS)}, got {args.links!r}")
    if not set(modes) <= set(MODES):
        parser.error(f"--modes: expected some of {', '.join(MODES)}, got {args.modes!r}")
    scenes = [load_scene(p, check_consistency=False) for p in scene_paths(args.scenes)]
    tasks = [(i, g) for i, s in enumerate(scenes) for g in s.training_goals]
    runs = {
        "in-process reference design": measure(
            args.agent, scenes, tasks, args.seconds, workers=len(tasks), envs_per_worker=1, tasks_per_worker=1
        )
    }
    for mode in modes:
        for wire in wires:
            for link in links:
                runs[f"launch, {mode}, {wire}, {link}"] = distributed(
                    args.agent, args.scenes, args.seconds, args.actors, mode, args.envs, wire, link
                )
    print(
        f"agent {args.agent}, {len(tasks)} tasks in {len(scenes)} scenes, {args.seconds:.0f} s each; distributed: "
        f"{args.actors} actors x {args.envs} envs"
    )
    print(
        f"{'configuration':<36} {'frames/s':>9} {'ratio':>7} {'bytes/frame':>12} {'updates/s':>10} "
        f"{'weights p50/p99 ms':>19} {'lag min/mean/max':>17}"
    )
    base = runs["in-process reference design"]["frames_per_second"]
    for name, s in runs.items():
        fps = s["frames_per_second"]
        updates = s.get("updates_per_second", s["updates"] / s["wall_seconds"])
        latency = s.get("weight_latency_ms")
        lag = s.get("policy_lag")
        latency_text = f"{latency['p50']:.0f} / {latency['p99']:.0f}" if latency else "-"
        lag_text = f"{lag['min']:.0f}/{lag['mean']:.1f}/{lag['max']:.0f}" if lag and lag["mean"] is not None else "-"
        wire = f"{s['bytes_per_frame']:,.0f}" if "bytes_per_frame" in s else "-"
        print(
            f"{name:<36} {fps:>9,.0f} {fps / base:>6.2f}x {wire:>12} {updates:>10,.1f} {latency_text:>19} "
            f"{lag_text:>17}"
        )


if __name__ == "__main__":
    main()
