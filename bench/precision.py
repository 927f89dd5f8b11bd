"""One learning step and one rollout of acting in float32 and in bfloat16, side by side in one run.

    python bench/precision.py --scenes scenes/tiny [--agent zhu] [--history 1] [--envs 32] [--repeats 15]

The same rollout (t_max steps of `envs` tasks) is collected and learned from in each number format
(config `precision`), on one torch thread; each figure is the best of `repeats` timings, so that the
noise of a shared machine counts as little as it can.
"""

from __future__ import annotations

import argparse
import time

import torch

from common.env.vector import VectorNavigationEnv
from common.scenes.format import load_scene, scene_paths
from common.training.config import load_config
from common.training.rollout import RolloutCollector, compute_update
from common.training.state import build_agent


def best_ms(work, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return 1000 * min(times)


def measure(precision: str, args: argparse.Namespace, scenes, tasks) -> dict[str, float]:
    config = load_config(None, {"agent": args.agent, "history": args.history, "precision": precision})
    torch.manual_seed(0)
    net, tables = build_agent(config, scenes)
    env = VectorNavigationEnv(
        scenes, [tasks[k % len(tasks)] for k in range(args.envs)], history=args.history, input_tables=tables
    )
    collector = RolloutCollector(env, net, config, torch.device("cpu"), seed=0, on_episode=lambda episode: None)
    rollout = collector.collect()
    return {
        "acting (one rollout)": best_ms(collector.collect, args.repeats),
        "learning step (loss, gradients, clipping)": best_ms(
            lambda: compute_update(net, rollout, collector.table, config), args.repeats
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", required=True, help="folder of scene dumps")
    parser.add_argument("--agent", default="zhu")
    parser.add_argument("--history", type=int, default=1)
    parser.add_argument("--envs", type=int, default=32, help="tasks stepped at once")
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)
    scenes = [load_scene(p, check_consistency=False) for p in scene_paths(args.scenes)]
    tasks = [(i, g) for i, s in enumerate(scenes) for g in s.training_goals]
    results = {precision: measure(precision, args, scenes, tasks) for precision in ("fp32", "bf16")}
    config = load_config(None, {"agent": args.agent})
    frames = config.t_max * args.envs
    print(f"agent {args.agent}, history {args.history}, {args.envs} envs x {config.t_max} steps = {frames} frames")
    print(f"{'':<44} {'fp32 ms':>9} {'bf16 ms':>9} {'ratio':>7}")
    for name in results["fp32"]:
        fp32, bf16 = results["fp32"][name], results["bf16"][name]
        print(f"{name:<44} {fp32:>9.1f} {bf16:>9.1f} {fp32 / bf16:>6.2f}x")


if __name__ == "__main__":
    main()
