"""A learning study: time to learn for several configs, each over several seeds, run a few at a time.

    python bench/learning_study.py --scenes SCENES --agent zhu --minutes 10 --seeds 0,1 --jobs 2 \\
        --point "" --point "lr=0.002" --point "lr=0.002,t_max=20" [--set KEY=VALUE ...] [--out DIR] \\
        [--milestones 8,9]

Each --point is a comma-separated list of config overrides ("" is the defaults); --set applies to every
point. Every (point, seed) is one `bench/time_to_learn.py` run in OUT/<point>/seed<S>, computing on one
thread, `--jobs` of them side by side (so keep jobs at or below the number of cores, and say so beside
the figures: runs that share cores each run slower). A finished run's time_to_learn.json is kept, so a
study that was stopped picks up where it left off. At the end it prints a markdown table: per point, each
seed's time to learn (or how far it got) and how many seeds reached the target; with --milestones, also
when each run first had that many goals within the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

TIME_TO_LEARN = Path(__file__).resolve().parent / "time_to_learn.py"


def run_on_one_thread(command: list[str], log: Path, what: str) -> None:
    """`command` with one torch thread, its output in `log`; a RuntimeError naming `what` if it fails."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with open(log, "w") as out:
        done = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"{what} failed (exit {done.returncode}); see {log}")


def point_label(point: str) -> str:
    return point.replace(",", "_").replace("=", "-") or "defaults"


def one_run(args: argparse.Namespace, point: str, seed: int) -> dict:
    out = Path(args.out) / point_label(point) / f"seed{seed}"
    result_file = out / "time_to_learn.json"
    if result_file.exists():
        return json.loads(result_file.read_text())
    overrides = [*args.set, *filter(None, point.split(",")), f"seed={seed}", "dashboard=false", "status_seconds=30"]
    command = [sys.executable, str(TIME_TO_LEARN), "--scenes", args.scenes, "--agent", args.agent]
    command += ["--ratio", str(args.ratio), "--minutes", str(args.minutes), "--out", str(out)]
    command += [arg for item in overrides for arg in ("--set", item)]
    out.mkdir(parents=True, exist_ok=True)
    run_on_one_thread(command, out / "study.log", f"{point_label(point)} seed {seed}")
    result = json.loads(result_file.read_text())
    print(f"[{time.strftime('%H:%M:%S')}] {point_label(point)} seed {seed}: {describe(result)}", flush=True)
    return result


def describe(result: dict, milestones: Sequence[int] = ()) -> str:
    minutes, seconds = divmod(result["wall_seconds"], 60)
    wall = f"{int(minutes)} min {seconds:.0f} s"
    if result["reached"]:
        text = f"{result['frames']:,} frames, {wall}"
    else:
        worst = result["worst_ratio_at_end"]
        far = f", the worst {worst:.2f}x" if worst else ""
        within = f"{result['goals_within_ratio']} of {result['goals']} goals"
        text = f"not in {wall}: {within} at {result['frames']:,} frames{far}"
    first = result.get("goals_within_first_at")
    if milestones and first is None:
        raise ValueError(f"{result['command']}: no goals_within_first_at; rerun bench/time_to_learn.py --finished")
    for k in milestones:
        at = first.get(str(k))
        text += f"; {k} of {result['goals']}: " + (f"{at['frames']:,} ({at['seconds']:.0f} s)" if at else "never")
    return text


def table(args: argparse.Namespace, results: dict[tuple[str, int], dict]) -> str:
    seeds = args.seed_list
    lines = [
        f"| config ({args.agent}; {', '.join(args.set) or 'no common overrides'}) | "
        + " | ".join(f"seed {s}" for s in seeds)
        + f" | reached {args.ratio}x |",
        "|---|" + "---|" * len(seeds) + "---|",
    ]
    for point in args.point:
        row = [results[(point, s)] for s in seeds]
        cells = " | ".join(describe(r, args.milestone_list) for r in row)
        lines.append(f"| {point or 'defaults'} | {cells} | {sum(r['reached'] for r in row)} of {len(row)} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", required=True, help="folder of scene dumps")
    parser.add_argument("--agent", default="zhu")
    parser.add_argument("--point", action="append", required=True, help="comma-separated overrides; '' = defaults")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an override for every point")
    parser.add_argument("--seeds", default="0,1", help="comma-separated seeds per point")
    parser.add_argument("--minutes", type=float, default=10.0, help="each run gives up after this long")
    parser.add_argument("--ratio", type=float, default=1.5, help="target: every goal within this of its shortest")
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side, one thread each")
    parser.add_argument("--out", default="runs/learning-study", help="folder of the runs")
    parser.add_argument(
        "--milestones",
        default="",
        help="comma-separated goal counts: also give the frames and seconds at which that many goals first had "
        "their last 100 episodes within the ratio (for runs that learn most goals but not all)",
    )
    args = parser.parse_args()
    try:
        args.seed_list = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    try:
        args.milestone_list = [int(k) for k in args.milestones.split(",") if k]
    except ValueError:
        parser.error(f"--milestones: expected comma-separated integers, got {args.milestones!r}")
    if args.jobs < 1:
        parser.error("--jobs must be at least 1")
    runs = [(point, seed) for point in args.point for seed in args.seed_list]
    print(f"{len(runs)} runs of up to {args.minutes:g} min, {args.jobs} at a time; runs in {args.out}", flush=True)
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = {run: pool.submit(one_run, args, *run) for run in runs}
        results = {run: future.result() for run, future in futures.items()}
    report = table(args, results)
    Path(args.out, "study.md").write_text(report + "\n")
    print(report)


if __name__ == "__main__":
    main()
