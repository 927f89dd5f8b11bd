"""Time to learn: train until every training goal's mean episode length over its last 100 episodes is within
`--ratio` of its shortest path, and report the wall time and frames it took.

    python bench/time_to_learn.py --scenes scenes/tiny --agent sfdp [--ratio 1.5] [--minutes 60]
        [--set KEY=VALUE ...] [--launch [--actors 2]] [--out DIR] [--finished]

It runs `usfnav train` (or, with --launch, `usfnav launch`: a learner and actors on this machine) as a
user would, its status lines showing progress, then reads the run folder and prints one line: agent, seed,
frames, wall time, whether the target was reached. It writes OUT/time_to_learn.png (the worst goal's ratio
against frames and against wall time; the target dashed) and OUT/time_to_learn.json (the same figures).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.convergence import CONVERGED_RATIO, first_within, worst_goal_curve  # noqa: E402
from common.dashboard.plot import episode_rows  # noqa: E402
from common.run_folder import RunFolder, write_json_atomically  # noqa: E402
from common.training.episode_log import EPISODE_WINDOW  # noqa: E402


def past_curriculum(rows: list[dict]) -> dict[str, int]:
    """ "scene:goal" -> frames at its first episode from the run's own starts, for runs with a start curriculum."""
    if not any(row.get("curriculum") for row in rows):
        return {}
    first: dict[str, int] = {}
    for row in rows:
        if not row.get("curriculum"):
            first.setdefault(f"{row['scene']}:{row['goal']}", row["frames"])
    return first


def curriculum_note(past: dict[str, int], summary: dict) -> str:
    if not past:
        return ""
    if len(past) < len(summary["tasks"]):
        return f"; {len(past)} of {len(summary['tasks'])} goals past the start curriculum"
    return f"; the last goal past the start curriculum at {max(past.values()):,} frames"


def plot(curve: dict[str, list], goals: int, ratio: float, title: str, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    partial = any(n < goals for n in curve["goals_counted"])
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    minutes = [s / 60 for s in curve["seconds"]]
    for axis, x, label in ((axes[0], curve["frames"], "frames"), (axes[1], minutes, "wall time (min)")):
        axis.plot(x, curve["worst_ratio"])
        axis.axhline(ratio, linestyle="--", color="grey")
        axis.set_xlabel(label)
        axis.set_yscale("log")
        axis.grid(alpha=0.3)
        if partial:  # a start curriculum: how many goals the worst is taken over
            counted = axis.twinx()
            counted.step(x, curve["goals_counted"], where="post", color="tab:orange", alpha=0.7)
            counted.set_ylim(0, goals + 0.5)
            counted.set_ylabel("goals past the start curriculum", color="tab:orange")
    axes[0].set_ylabel(f"worst goal: mean length / shortest\n(last {EPISODE_WINDOW} episodes)")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", required=True, help="folder of scene dumps")
    parser.add_argument("--agent", default="zhu")
    parser.add_argument(
        "--ratio", type=float, default=CONVERGED_RATIO, help="target: every goal within this of its shortest"
    )
    parser.add_argument("--minutes", type=float, default=60.0, help="give up after this long")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override")
    parser.add_argument("--launch", action="store_true", help="train with usfnav launch instead of usfnav train")
    parser.add_argument("--actors", type=int, default=2, help="with --launch: actor processes")
    parser.add_argument("--out", default="runs/time-to-learn", help="run folder")
    parser.add_argument(
        "--finished", action="store_true", help="do not train: report on OUT, a run that already ended (same options)"
    )
    args = parser.parse_args()
    command = ["launch", "--actors", str(args.actors)] if args.launch else ["train"]
    overrides = [f"target_ratio={args.ratio}", *args.set]
    command += ["--agent", args.agent, "--scenes", args.scenes, "--minutes", str(args.minutes), "--out", args.out]
    command += [arg for item in overrides for arg in ("--set", item)]
    print("usfnav " + " ".join(command), flush=True)
    if not args.finished:
        done = subprocess.run([sys.executable, "-m", "deploy.cli", *command])
        if done.returncode != 0:
            sys.exit(done.returncode)
    folder = RunFolder(args.out)
    if not folder.summary.is_file():
        sys.exit(f"{folder.summary} does not exist: the run in {args.out} has not ended")
    summary = json.loads(folder.summary.read_text())
    rows = episode_rows(folder.path)
    curve = worst_goal_curve(rows, len(summary["tasks"]), args.ratio)
    reached = bool(summary["reached_target"])
    seed = next((item.split("=", 1)[1] for item in args.set if item.startswith("seed=")), "0")
    mode = f"launch, {args.actors} actors" if args.launch else "train"
    title = f"{args.agent} (seed {seed}, {mode}): {'reached' if reached else 'not reached'} {args.ratio}x"
    png = plot(curve, len(summary["tasks"]), args.ratio, title, folder.path / "time_to_learn.png")
    # the stopping rule's own windows (summary.json): the curve also holds the episodes that actors or workers
    # finished after the run had stopped, which can move a window that had already met the target
    ratios = [  # a goal still under its start curriculum has no episodes of its own yet
        t["mean_length_last_100"] / max(t["mean_shortest_last_100"], 1) for t in summary["tasks"] if t["episodes"]
    ]
    within = [r for r in ratios if r <= args.ratio]
    result = {
        "agent": args.agent,
        "seed": int(seed),
        "command": "usfnav " + " ".join(command),
        "ratio": args.ratio,
        "reached": reached,
        "frames": summary["frames"],
        "wall_seconds": summary["wall_seconds"],
        "frames_per_second": summary["frames_per_second"],
        "worst_ratio_at_end": max(ratios) if ratios else None,
        "goals": len(summary["tasks"]),
        "goals_within_ratio": len(within),  # over each goal's last 100 episodes (fewer if it has fewer)
        "goals_within_first_at": first_within(curve, len(summary["tasks"])),
        "past_curriculum_at_frames": past_curriculum(rows),
        "curve": curve,
    }
    write_json_atomically(folder.path / "time_to_learn.json", result)
    minutes, rest = divmod(summary["wall_seconds"], 60)
    worst_note = f"the worst at {max(ratios):.2f}x" if ratios else "no goal has an episode from its own starts yet"
    print(
        f"time to learn: {args.agent}, seed {seed}, {mode}: {'reached' if reached else 'NOT reached'} {args.ratio}x "
        f"in {summary['frames']:,} frames, {int(minutes)} min {rest:.0f} s "
        f"({summary['frames_per_second']:,.0f} frames/s); {len(within)} of {len(summary['tasks'])} goals within "
        f"{args.ratio}x, {worst_note}{curriculum_note(result['past_curriculum_at_frames'], summary)}; {png}"
    )


if __name__ == "__main__":
    main()
