"""Held-out success against the number of training goals (docs/agents.md, "More training goals").

    python bench/goal_count_curve.py --scenes SCENES --agent usf --counts 5,12,24 --seeds 0,1,2 \\
        --frames 600000 [--set KEY=VALUE ...] [--jobs 2] [--episodes 10] [--goals-per-scene 0] [--out DIR]

For each count and seed: `usfnav train` under the held-out goal split with `training_goals_per_scene` =
count ("all": each scene's whole training split), for the same frame budget at every count (so that the curve
compares goals, not training time), then `usfnav eval zero-shot --split heldout` of its checkpoint, with the
random walk on the same episodes. The held-out goals are the same at every count, so every point is measured
on the same unseen goals. Runs go to OUT/goals<count>/seed<S>, `--jobs` of them side by side on one thread
each (keep jobs at or below the number of cores, and say so beside the figures). A finished run or evaluation
is kept, so a stopped curve picks up where it left off. At the end it prints a markdown table: per count and
scene, held-out success and SPL, mean ± sd over the seeds, beside the random walk's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

# this folder's modules, and the repository's packages without an install
sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parent.parent)]

from learning_study import run_on_one_thread  # noqa: E402

from common.env.goal_split import WHOLE_SPLIT  # noqa: E402
from common.evaluation.report import mean_and_sd  # noqa: E402

USFNAV = [sys.executable, "-m", "deploy.cli"]


def one_point(args: argparse.Namespace, count: str, seed: int) -> dict:
    """The zero-shot summary of one (count, seed): trained and evaluated unless already done."""
    folder = Path(args.out) / f"goals{count}" / f"seed{seed}"
    run, evaluation = folder / "run", folder / "zero-shot"
    if not (evaluation / "summary.json").exists():
        folder.mkdir(parents=True, exist_ok=True)
        if not (run / "summary.json").exists():
            overrides = [*args.set, "goal_split=heldout", f"training_goals_per_scene={count}", f"seed={seed}"]
            overrides += ["dashboard=false", "status_seconds=30"]
            train = [*USFNAV, "train", "--agent", args.agent, "--scenes", args.scenes, "--frames", str(args.frames)]
            train += ["--out", str(run), *[a for item in overrides for a in ("--set", item)]]
            run_on_one_thread(train, folder / "train.log", f"training at {count} goals, seed {seed}")
        zero_shot = [*USFNAV, "eval", "zero-shot", "--checkpoint", str(run / "checkpoint.pt")]
        zero_shot += ["--scenes", args.scenes, "--split", "heldout", "--out", str(evaluation), "--seed", "0"]
        zero_shot += ["--episodes", str(args.episodes), "--goals-per-scene", str(args.goals_per_scene)]
        run_on_one_thread(zero_shot, folder / "zero-shot.log", f"zero-shot at {count} goals, seed {seed}")
    summary = json.loads((evaluation / "summary.json").read_text())
    unseen = summary["overall"]["unseen"]
    print(
        f"[{time.strftime('%H:%M:%S')}] {count} goals per scene, seed {seed}: held-out success "
        f"{unseen['success_rate']:.1%}, SPL {unseen['spl']:.3f} (random walk "
        f"{summary['random_walk']['overall']['unseen']['success_rate']:.1%})",
        flush=True,
    )
    return summary


def curve_table(summaries: dict[str, list[dict]]) -> str:
    """Per count and scene: held-out success and SPL, mean ± sd over seeds, agent then random walk."""
    first = next(iter(summaries.values()))[0]
    scenes = [key for key in first["random_walk"] if key != "overall"] + ["overall"]
    lines = [
        "| goals per scene | seeds | figure | " + " | ".join(scenes) + " |",
        "|---|---|---|" + "---|" * len(scenes),
    ]
    for count, runs in summaries.items():
        for figure, key, scale, digits, unit in (("success", "success_rate", 100, 1, "%"), ("SPL", "spl", 1, 3, "")):
            for who, pick in (("agent", lambda s: s), ("random walk", lambda s: s["random_walk"])):
                values = [[scale * pick(s)[scene]["unseen"][key] for s in runs] for scene in scenes]
                cells = [mean_and_sd(per_scene, digits, unit) for per_scene in values]
                lines.append(f"| {count} | {len(runs)} | {figure}, {who} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", required=True, help="folder of scene dumps")
    parser.add_argument("--agent", default="usf")
    parser.add_argument(
        "--counts", default="5,12,24", help='training goals per scene, comma-separated ("all": the whole split)'
    )
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    parser.add_argument("--frames", type=int, default=600_000, help="training frames at every count")
    parser.add_argument("--episodes", type=int, default=10, help="zero-shot starts per goal")
    parser.add_argument("--goals-per-scene", type=int, default=0, help="held-out goals evaluated per scene (0: all)")
    parser.add_argument("--jobs", type=int, default=1, help="(count, seed) runs side by side, one thread each")
    parser.add_argument("--set", action="append", default=[], help="KEY=VALUE for every run")
    parser.add_argument("--out", default="runs/goal-count-curve")
    args = parser.parse_args()
    counts = args.counts.split(",")
    if not all(c.isdigit() or c == WHOLE_SPLIT for c in counts):
        parser.error(f'--counts: numbers of goals or "{WHOLE_SPLIT}", comma-separated, not {args.counts!r}')
    seeds = [int(s) for s in args.seeds.split(",")]
    points = [(count, seed) for count in counts for seed in seeds]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(lambda point: one_point(args, *point), points))
    summaries = {count: [r for (c, _), r in zip(points, results) if c == count] for count in counts}
    print(f"\n{args.agent}, {args.frames:,} training frames per run, held-out-goal split; mean ± sd over seeds\n")
    print(curve_table(summaries))


if __name__ == "__main__":
    main()
