"""The CI learning tests' runs and their frame budgets, measured: each test's exact run over several seeds, the
frames each seed needed to reach the test's bound, and whether the test's budget covers them with margin.

    python bench/learning_budgets.py --scenes scenes/tiny [--check NAME ...] [--seeds 0,1,2,3,4] [--jobs 2]
        [--ceiling 3] [--out DIR]

A learning test runs a fixed number of frames, never minutes, so it asks the same of a fast machine and a
slow one. Each run here stops at its bound (every training goal's mean length over its last 100 episodes
within `ratio` of its shortest path), so the frames a run ends at are the frames it needed. It gets
`--ceiling` times the test's budget to get there. One line per run, then per check: the frames of every
seed, the worst, and the budget against 1.5 times the worst (the margin the tests keep). docs/testing.md
lists the checks and docs/benchmarks.md the measured distributions ("The learning tests' frame budgets").

The in-process checks are deterministic: one worker, a fixed seed, the stopping rule checked after each
update, so a run repeats on the same machine. Another machine may round differently: the runs under
USFNAV_PRECISION=fp32 (as a machine without bfloat16 units computes) are a second distribution of the same
test. The distributed checks depend on the timing between processes and are not deterministic.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.training.precision import PRECISION_VARIABLE  # noqa: E402
from tests.service import USFNAV  # noqa: E402

MARGIN = 1.5  # a test's budget is at least this many times the worst measured seed's frames


@dataclasses.dataclass(frozen=True)
class LearningCheck:
    """One CI learning test's run: `usfnav ARGS --frames BUDGET`, which must end within `ratio` on every goal."""

    name: str
    args: tuple[str, ...]  # the usfnav command and its options, without --scenes, --out, --frames and the seed
    ratio: float
    budget: int  # frames

    def command(self, scenes: Path | str, out: Path | str, seed: int, frames: int | None = None) -> list[str]:
        """The usfnav arguments of this run with `seed`, stopping at `frames` (default: the budget)."""
        return [
            *self.args,
            "--scenes", str(scenes), "--out", str(out), "--frames", str(frames or self.budget),
            "--set", f"seed={seed}", "--set", f"target_ratio={self.ratio}",
        ]  # fmt: skip


# The bound is 3x the shortest path at history 1: the 1.5x claims with every default (history 4) are
# bench/time_to_learn.py's, in docs/agents.md, and take 3 to 4 times the frames (a random walk needs about 25x).
# The budgets were measured with episodes starting anywhere, before the start curriculum became a default; a
# curriculum's episodes do not count toward the bound, so the checks keep the starts they were measured with.
_QUIET = ("--set", "status_seconds=10", "--set", "dashboard=false", "--set", "start_curriculum=false")
_TRAIN = ("train", "--set", "history=1", *_QUIET)
# two actors of 32 envs each at the default learning rate; gradient mode sums the two actors' gradients of the
# same weights into one step; rollout mode has one applier and two rollouts per learner gradient
_LAUNCH = ("launch", "--actors", "2", "--envs", "32", "--set", "history=1", *_QUIET)

# Each budget is at least MARGIN times the most frames any measured seed needed, in float32 and in bfloat16
# (docs/benchmarks.md, "The learning tests' frame budgets": 5 seeds each, the worst in-process run 249,600
# frames, the worst distributed one 114,880, in rollout mode on one busy core).
IN_PROCESS_BUDGET = 400_000
DISTRIBUTED_BUDGET = 180_000
CHECKS = {
    check.name: check
    for check in (
        LearningCheck("train-sfdp", (*_TRAIN, "--agent", "sfdp"), 3.0, IN_PROCESS_BUDGET),
        LearningCheck("train-vusfa", (*_TRAIN, "--agent", "vusfa"), 3.0, IN_PROCESS_BUDGET),
        LearningCheck("launch-gradients", (*_LAUNCH, "--mode", "gradients"), 3.0, DISTRIBUTED_BUDGET),
        LearningCheck(
            "launch-rollouts",
            (*_LAUNCH, "--mode", "rollouts", "--set", "appliers=1", "--set", "learner_batch=2"),
            3.0,
            DISTRIBUTED_BUDGET,
        ),
        LearningCheck(
            "launch-secure",
            (*_LAUNCH, "--secure", "--mode", "gradients"),
            3.0,
            DISTRIBUTED_BUDGET,
        ),
    )
}


def measure(check: LearningCheck, scenes: str, seed: int, ceiling: float, out: Path) -> dict:
    """One run of `check` with `seed`, up to `ceiling` times its budget; its frames and whether it got there."""
    run = out / f"{check.name}-seed{seed}"
    log = run.parent / f"{run.name}.log"
    run.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with open(log, "w") as stream:
        done = subprocess.run(
            [*USFNAV, *check.command(scenes, run, seed, int(check.budget * ceiling))],
            stdout=stream,
            stderr=subprocess.STDOUT,
            env=env,
        )
    if done.returncode != 0:
        return {"check": check.name, "seed": seed, "error": f"exit {done.returncode}, see {log}"}
    summary = json.loads((run / "summary.json").read_text())
    return {
        "check": check.name,
        "seed": seed,
        "reached": bool(summary["reached_target"]),
        "frames": summary["frames"],
        "wall_seconds": round(summary["wall_seconds"], 1),
    }


def verdict(check: LearningCheck, results: list[dict]) -> str:
    reached = [r["frames"] for r in results if r.get("reached")]
    line = f"{check.name}: frames to {check.ratio:g}x per seed " + ", ".join(
        f"{r['seed']}: {r['frames']:,}" if r.get("reached") else f"{r['seed']}: not reached" for r in results
    )
    if len(reached) < len(results):
        return line + f"; {len(results) - len(reached)} seed(s) did not reach the bound: the budget is too small"
    worst = max(reached)
    covered = check.budget >= MARGIN * worst
    return line + (
        f"; worst {worst:,}, budget {check.budget:,} = {check.budget / worst:.2f}x the worst "
        f"({'covers' if covered else 'BELOW'} the {MARGIN:g}x margin)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", required=True, help="folder of the tiny preset (usfnav scenes build --preset tiny)")
    parser.add_argument("--check", action="append", choices=sorted(CHECKS), help="checks to run (default: all)")
    parser.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated seeds")
    parser.add_argument("--ceiling", type=float, default=3.0, help="frames each run may take, in budgets")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once (each computes on one thread)")
    parser.add_argument("--out", default="runs/learning-budgets", help="folder of the runs and results.jsonl")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    checks = [CHECKS[name] for name in args.check or sorted(CHECKS)]
    out = Path(args.out)
    print(f"precision: {os.environ.get(PRECISION_VARIABLE) or 'auto'}; seeds {seeds}; {args.jobs} at once", flush=True)
    results: dict[str, list[dict]] = {check.name: [] for check in checks}
    with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(measure, c, args.scenes, s, args.ceiling, out) for c in checks for s in seeds]
        for future in concurrent.futures.as_completed(futures):
            result = future.result()
            results[result["check"]].append(result)
            out.mkdir(parents=True, exist_ok=True)
            with open(out / "results.jsonl", "a") as stream:
                stream.write(json.dumps({**result, "precision": os.environ.get(PRECISION_VARIABLE) or "auto"}) + "\n")
            print(json.dumps(result), flush=True)
    for check in checks:
        print(verdict(check, sorted(results[check.name], key=lambda r: r["seed"])))


if __name__ == "__main__":
    main()
