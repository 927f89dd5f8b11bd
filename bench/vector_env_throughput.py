"""Vector-env throughput: env steps per second at B = 1, 16 and 256, side by side in one run.

    python bench/vector_env_throughput.py [--scenes DIR] [--seconds S]

Random actions, observations as state ids (what actors step and send). A second column adds the
feature gather a model's forward pass needs, so both costs are visible. Without --scenes the tiny
preset is built into a temporary folder; pass the thesis preset for the figures in docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the repository, when run without an install

from common.env.vector import VectorNavigationEnv
from common.scenes.build import build_preset
from common.scenes.format import load_scene, scene_paths


def steps_per_second(env: VectorNavigationEnv, seconds: float, gather: bool) -> float:
    actions = np.random.default_rng(0).integers(0, 4, size=(512, env.num_envs))
    env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for a in actions:
            ids, *_ = env.step(a)
            if gather:
                env.features(ids)
        steps += len(actions)
    return steps * env.num_envs / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", help="folder of scene dumps (default: build the tiny preset)")
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.scenes or build_preset("tiny", tmp, quiet=True)[0].parent
        scenes = [load_scene(p, check_consistency=False) for p in scene_paths(folder)]
    tasks = [(i, g) for i, s in enumerate(scenes) for g in s.training_goals]
    print(
        f"scenes: {', '.join(s.name for s in scenes)} ({sum(s.num_states for s in scenes)} states, feature dim "
        f"{scenes[0].feature_dim})"
    )
    print(f"{'B':>5} {'steps/s (ids)':>15} {'steps/s (+features)':>21} {'ids / B=1':>10}")
    base = None
    for batch in (1, 16, 256):
        env = VectorNavigationEnv(scenes, [tasks[i % len(tasks)] for i in range(batch)])
        ids_only = steps_per_second(env, args.seconds, gather=False)
        with_features = steps_per_second(env, args.seconds, gather=True)
        base = base or ids_only
        print(f"{batch:>5} {ids_only:>15,.0f} {with_features:>21,.0f} {ids_only / base:>9.1f}x")


if __name__ == "__main__":
    main()
