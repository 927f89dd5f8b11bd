"""Training frames/s: the reference design against batched acting, in float32 and in bfloat16, side by
side in one run.

    python bench/train_throughput.py --scenes scenes/thesis [--agent zhu] [--seconds 60]

Reference design: one task per Hogwild worker thread (20 workers for the thesis preset's 20 goals),
batch-1 acting, 5-step gradients, float32. Batched: 2 workers, each stepping 16 tasks in the vector env and
taking one gradient over 5 x 16 frames, once in float32 and once with the networks in bfloat16 (config
`precision`; float32 master weights). All use the same trainer; only the config differs.
"""

from __future__ import annotations

import argparse
import tempfile

from common.scenes.format import load_scene, scene_paths
from common.training.config import load_config
from common.training.hogwild import HogwildTrainer


def measure(agent: str, scenes, tasks, seconds: float, **overrides) -> dict:
    config = load_config(
        None, {"agent": agent, "minutes": seconds / 60, "status_seconds": 1e9, "checkpoint_seconds": 1e9, **overrides}
    )
    with tempfile.TemporaryDirectory() as out:
        return HogwildTrainer(config, scenes, tasks, out).run()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--scenes", required=True, help="folder of scene dumps (the thesis preset for docs/benchmarks.md)"
    )
    parser.add_argument("--agent", default="zhu")
    parser.add_argument("--seconds", type=float, default=60.0, help="training time per configuration")
    args = parser.parse_args()
    scenes = [load_scene(p, check_consistency=False) for p in scene_paths(args.scenes)]
    tasks = [(i, g) for i, s in enumerate(scenes) for g in s.training_goals]
    runs = {
        "reference (1 task/worker, batch-1 acting)": measure(
            args.agent,
            scenes,
            tasks,
            args.seconds,
            workers=len(tasks),
            envs_per_worker=1,
            tasks_per_worker=1,
            precision="fp32",
        ),
        **{
            f"batched (2 workers x 16 envs), {precision}": measure(
                args.agent, scenes, tasks, args.seconds, workers=2, envs_per_worker=16, precision=precision
            )
            for precision in ("fp32", "bf16")
        },
    }
    base = None
    print(f"agent {args.agent}, {len(tasks)} tasks in {len(scenes)} scenes, {args.seconds:.0f} s each")
    print(f"{'configuration':<45} {'frames/s':>10} {'updates/s':>10} {'ratio':>7}")
    for name, summary in runs.items():
        fps = summary["frames_per_second"]
        base = base or fps
        print(f"{name:<45} {fps:>10,.0f} {summary['updates'] / summary['wall_seconds']:>10,.1f} {fps / base:>6.2f}x")


if __name__ == "__main__":
    main()
