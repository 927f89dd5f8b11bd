"""What the rerun dashboard costs in training frames/s, side by side in one run.

    python bench/dashboard_overhead.py --scenes scenes/thesis [--seconds 60] [--repeats 2] [--actors 2]

`usfnav launch` (a learner and N actor processes, gradient mode) runs in three configurations, in turn,
`--repeats` times, so that drift on a shared machine hits each of them alike:
- `dashboard = false`: no rerun recording (metrics.jsonl is still written);
- `dashboard = true`: the default: the learner's rerun server and the saver writing dashboard.rrd, every
  actor tracing `trace_envs` environments with a first-person frame every `image_every` steps;
- the same with a viewer attached: one more client of the learner's rerun server that receives every
  message, as an open viewer does (a second `rerun URL --save` process).
Then the in-process trainer (`usfnav train`, 2 Hogwild workers x 16 envs) with `dashboard = false` and
`true`, interleaved the same way: there the tracer and the logging thread share one process (and its
GIL) with the workers.
frames/s is the mean of `throughput/frames_per_second` over the run after a warm-up, read from
metrics.jsonl; the cost is the drop against `dashboard = false`, as a ratio of the two means.
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

# this folder's modules, and the repository's packages without an install
sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parent.parent)]

from distributed_throughput import launch_arguments  # noqa: E402

from common.dashboard.viewer import RecordingSaver  # noqa: E402
from common.run_folder import RunFolder  # noqa: E402
from common.scenes.format import load_scene, scene_paths  # noqa: E402
from common.training.config import LearnerSpec, load_config  # noqa: E402
from common.training.hogwild import HogwildTrainer  # noqa: E402
from deploy.launch import launch  # noqa: E402

CONFIGURATIONS = ("dashboard = false", "dashboard = true", "dashboard = true, viewer attached")
WARM_UP_SECONDS = 15.0


def steady_frames_per_second(run: Path) -> float:
    rows = [json.loads(line) for line in RunFolder(run).metrics.read_text().splitlines()]
    learner = [r for r in rows if r["kind"] == "learner"]
    start = learner[0]["wall"]
    steady = [r["throughput/frames_per_second"] for r in learner if r["wall"] - start >= WARM_UP_SECONDS]
    return float(np.mean(steady))


def attach_viewer(run: Path, folder: Path, stop: threading.Event) -> None:
    while not RunFolder(run).dashboard_server.is_file():
        if stop.wait(0.2):
            return
    url = json.loads(RunFolder(run).dashboard_server.read_text())["url"]
    viewer = RecordingSaver(url, folder / "viewer.rrd")
    stop.wait()
    viewer.finish(seconds=1.0)


def measure_in_process(dashboard: bool, scene_dir: str, seconds: float, agent: str) -> float:
    scenes = [load_scene(p) for p in scene_paths(scene_dir)]
    tasks = [(i, g) for i, s in enumerate(scenes) for g in s.training_goals]
    config = load_config(
        None,
        {
            "agent": agent,
            "workers": 2,
            "envs_per_worker": 16,
            "minutes": seconds / 60,
            "status_seconds": 1e9,
            "checkpoint_seconds": 1e9,
            "dashboard_port": 0,
            "dashboard": dashboard,
        },
    )
    with tempfile.TemporaryDirectory() as folder:
        HogwildTrainer(config, scenes, tasks, folder).run()
        return steady_frames_per_second(Path(folder))


def measure(configuration: str, scene_dir: str, seconds: float, actors: int, envs: int, agent: str) -> float:
    config = load_config(
        None,
        {
            "agent": agent,
            "actor_envs": envs,
            "minutes": seconds / 60,
            "status_seconds": 1e9,
            "checkpoint_seconds": 1e9,
            "dashboard_port": 0,
            "dashboard": configuration != "dashboard = false",
        },
    )
    with tempfile.TemporaryDirectory() as folder:
        run = Path(folder) / "run"
        stop = threading.Event()
        viewer = (
            threading.Thread(target=attach_viewer, args=(run, Path(folder), stop))
            if "viewer" in configuration
            else None
        )
        if viewer:
            viewer.start()
        try:
            launch(LearnerSpec(config, scene_dir, run, listen=()), actors)
        finally:
            stop.set()
            if viewer:
                viewer.join()
        return steady_frames_per_second(run)


def main() -> None:
    parser = launch_arguments(__doc__)
    parser.add_argument("--repeats", type=int, default=2, help="runs of each configuration, interleaved")
    args = parser.parse_args()
    results: dict[str, list[float]] = {c: [] for c in CONFIGURATIONS}
    local: dict[str, list[float]] = {f"train, {c}": [] for c in CONFIGURATIONS[:2]}
    started = time.perf_counter()
    for repeat in range(args.repeats):
        for configuration in CONFIGURATIONS:
            results[configuration].append(
                measure(configuration, args.scenes, args.seconds, args.actors, args.envs, args.agent)
            )
            print(
                f"  run {repeat + 1}, launch, {configuration}: {results[configuration][-1]:,.0f} frames/s", flush=True
            )
    for repeat in range(args.repeats):
        for configuration in CONFIGURATIONS[:2]:
            local[f"train, {configuration}"].append(
                measure_in_process(configuration == "dashboard = true", args.scenes, args.seconds, args.agent)
            )
            print(
                f"  run {repeat + 1}, train, {configuration}: {local[f'train, {configuration}'][-1]:,.0f} frames/s",
                flush=True,
            )
    print(
        f"agent {args.agent}; launch: {args.actors} actors x {args.envs} envs, gradient mode; train: 2 workers x 16 "
        f"envs; {args.seconds:.0f} s per run (first {WARM_UP_SECONDS:.0f} s left out), {args.repeats} runs each, "
        f"{time.perf_counter() - started:.0f} s in all"
    )
    print(f"{'configuration':<44} {'frames/s (runs)':>24} {'mean':>8} {'ratio':>7} {'cost':>7}")
    for table in (results, local):
        base = float(np.mean(next(iter(table.values()))))
        for configuration, values in table.items():
            mean = float(np.mean(values))
            print(
                f"{configuration:<44} {' / '.join(f'{v:,.0f}' for v in values):>24} {mean:>8,.0f} "
                f"{mean / base:>6.3f}x {1 - mean / base:>6.1%}"
            )


if __name__ == "__main__":
    main()
