"""Fine-tuning transfer (thesis Figs. 7.3 and 8.5; docs/evaluation.md): how fast a trained agent adapts to new
goals at shortest-path distance 1, 2 and 4 from its training goals, and to random new goals.

Each trial picks its new goals with a fixed seed, the same seeds for every agent, and fine-tunes a copy of
the checkpoint (weights, optimiser statistics, beta) with the in-process trainer for a set number of
frames, logging every episode's length against the frames trained so far. The same trials from a freshly
initialised model of the checkpoint's config are the baseline that transfer must beat: the frames each takes
to reach 1.5x the shortest path (the training runs' target) compare the two.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import logging
import warnings
from collections.abc import Collection, Sequence
from pathlib import Path

import numpy as np

from common.convergence import CONVERGED_RATIO, first_within, worst_goal_curve
from common.env.goal_split import HELDOUT, THESIS, heldout_goals
from common.run_folder import write_json_atomically
from common.scenes.format import Scene
from common.training.checkpoint import load_training_checkpoint
from common.training.config import saved_config
from common.training.episode_log import EPISODE_WINDOW
from common.training.hogwild import HogwildTrainer

DISTANCES = ("1", "2", "4", "random")
TRIAL_SEEDS = (11, 23, 37, 41, 53)
FROM_SCRATCH = "from scratch"  # an agent's label, with this appended, for trials from a fresh initialisation
LOG = logging.getLogger("usfnav.finetune")
# a trial's own trainer says only what went wrong: its status lines would drown the trials' results
TRIAL_LOG = logging.getLogger("usfnav.finetune.trial")
TRIAL_LOG.setLevel(logging.WARNING)
# A trial trains one goal, which needs no run's 256 envs: a step over fewer frames learns more per frame. With
# 32 an sfdp checkpoint came within 1.5x of a random new goal in 2.4x fewer frames than with 256, and of one at
# distance 1 that 256 had not reached in 300,000 frames (docs/evaluation.md).
TRIAL_ENVS = 32
TRIAL_RESULT = "trial.json"  # in a trial's folder once it finished: a rerun of the protocol collects it
# one row per fine-tuning episode, compressed: a trial that learns a near goal ends tens of thousands of episodes
# (2 MB of CSV), which gzip shrinks about 14x
CURVES = "curves.csv.gz"
CURVE_COLUMNS = ["agent", "trial", "distance", "scene", "goal", "from_goal", "frames", "length", "shortest"]


def pick_new_goal(
    scenes: Sequence[Scene],
    training: Sequence[tuple[int, int]],
    distance: str,
    rng: np.random.Generator,
    forbidden: Collection[tuple[int, int]] = (),
) -> tuple[int, int, int]:
    """(scene, new goal, the training goal it is near): a state `distance` steps from a training goal, or
    any state that is not a training goal for "random". Never a training goal itself, nor a `forbidden` one
    (the held-out goals, for a run that keeps the held-out split)."""
    taken = set(training) | set(forbidden)
    order = rng.permutation(len(training))
    for index in order:
        s, g = training[index]
        if distance == "random":
            candidates = [x for x in range(scenes[s].num_states) if (s, x) not in taken]
        else:
            candidates = [x for x in np.flatnonzero(scenes[s].distance[g] == int(distance)) if (s, int(x)) not in taken]
        candidates = [int(x) for x in candidates if (scenes[s].distance[:, x] > 0).any()]
        if candidates:
            return s, candidates[rng.integers(len(candidates))], g
    where = " outside the held-out split" if forbidden else ""
    raise ValueError(f"no state{where} is {distance} steps from any training goal")


def trial_settings(frames: int, seed: int) -> dict:
    """What a trial sets over its checkpoint's config: a trial from scratch depends on nothing of the config
    these keys name."""
    return {
        "frames": frames,
        "minutes": 0.0,
        "target_ratio": 0.0,
        "seed": seed,
        "status_seconds": 1e9,
        "checkpoint_seconds": 1e9,
        "start_curriculum": False,  # the protocol's episodes start as the thesis's do, whatever trained the agent
        "dashboard": False,  # a trial is one point of the protocol's plot, not a run to watch
        "envs_per_worker": TRIAL_ENVS,
    }


def finetune_trial(
    checkpoint: dict,
    scenes: Sequence[Scene],
    task: tuple[int, int],
    frames: int,
    seed: int,
    out: Path,
    overrides: dict | None = None,
    from_scratch: bool = False,
) -> list[tuple[int, int, int]]:
    """Fine-tune from the checkpoint (or, `from_scratch`, from a fresh initialisation of its config) on one new
    goal; returns (frames so far, length, shortest) per episode."""
    settings = {**trial_settings(frames, seed), **(overrides or {})}
    trainer = HogwildTrainer(saved_config(checkpoint["config"], settings), scenes, [task], out)
    if not from_scratch:
        trainer.net.load_state_dict(checkpoint["model"])
        trainer.optimizer.load_state_dict(checkpoint["optimizer"])
        trainer.beta = checkpoint["beta"]
    trainer.curve = []
    trainer.log = TRIAL_LOG
    trainer.run()
    return trainer.curve


def finished_trial(run: Path, settings: dict) -> list[tuple[int, int, int]] | None:
    """The curve of a trial that already finished in `run` with these settings (so that a protocol stopped part
    way, a killed `usfnav report` among them, loses only the trial it was in), else None."""
    path = run / TRIAL_RESULT
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    if saved.get("settings") != json.loads(json.dumps(settings)):  # as JSON reads them back
        return None
    LOG.info(f"{run.name}: collecting the trial that finished in {run}")
    return [tuple(episode) for episode in saved["curve"]]


def finetune(
    checkpoint_path: str | Path,
    scenes: Sequence[Scene],
    frames: int,
    out: str | Path,
    trials: int = 5,
    distances: Sequence[str] = DISTANCES,
    overrides: dict | None = None,
    from_scratch: bool = False,
) -> Path:
    """Every (trial, distance) fine-tuning run; writes and returns OUT/curves.csv.gz. `from_scratch`: the same trials
    from a fresh initialisation of the checkpoint's config, labelled "AGENT from scratch"."""
    checkpoint = load_training_checkpoint(checkpoint_path, scenes).state
    if trials > len(TRIAL_SEEDS):
        raise ValueError(f"--trials: at most {len(TRIAL_SEEDS)} (the fixed trial seeds)")
    for d in distances:
        if d not in DISTANCES:
            raise ValueError(f"--distances: expected some of {', '.join(DISTANCES)}, got {d!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    training = [tuple(t) for t in checkpoint["tasks"]]
    # a run that keeps the held-out split is never fine-tuned on a held-out goal either
    forbidden = (
        [(s, g) for s, scene in enumerate(scenes) for g in heldout_goals(scene)]
        if checkpoint["config"].get("goal_split", THESIS) == HELDOUT
        else []
    )
    agent = f"{checkpoint['agent']} {FROM_SCRATCH}" if from_scratch else checkpoint["agent"]
    rows = []
    for trial, seed in enumerate(TRIAL_SEEDS[:trials]):
        for distance in distances:
            s, goal, near = pick_new_goal(
                scenes, training, distance, np.random.default_rng([seed, DISTANCES.index(distance)]), forbidden
            )
            run = out / "runs" / f"trial{trial}-d{distance}"
            settings = {
                "checkpoint": str(Path(checkpoint_path).resolve()),
                "trained_frames": int(checkpoint["frames"]),
                "updates": int(checkpoint["updates"]),
                "task": [int(s), int(goal)],
                "frames": frames,
                "seed": seed,
                "from_scratch": from_scratch,
                "overrides": overrides or {},
            }
            curve = finished_trial(run, settings)
            if curve is None:
                curve = finetune_trial(checkpoint, scenes, (s, goal), frames, seed, run, overrides, from_scratch)
                write_json_atomically(run / TRIAL_RESULT, {"settings": settings, "curve": curve})
            rows += [
                [agent, trial, distance, scenes[s].name, goal, near, f, length, shortest]
                for f, length, shortest in curve
            ]
            tail = [length / max(shortest, 1) for _, length, shortest in curve[-20:]]
            reached = frames_to_ratio([(length, shortest, f) for f, length, shortest in curve])
            LOG.info(
                f"trial {trial} distance {distance}: {scenes[s].name} goal {goal} (near training goal {near}), "
                f"{len(curve)} episodes; last 20 at {np.mean(tail) if tail else float('nan'):.2f}x the shortest path; "
                + (f"{CONVERGED_RATIO}x after {reached:,} frames" if reached is not None else f"not {CONVERGED_RATIO}x")
            )
    path = out / CURVES
    # no timestamp in the gzip header: the same curves give the same bytes, so a rebuilt report changes no file
    with io.TextIOWrapper(gzip.GzipFile(path, "wb", mtime=0), newline="") as f:
        writer = csv.writer(f)
        writer.writerow(CURVE_COLUMNS)
        writer.writerows(rows)
    return path


def frames_to_ratio(
    episodes: Sequence[tuple[int, int, int]], ratio: float = CONVERGED_RATIO, window: int = EPISODE_WINDOW
) -> int | None:
    """The frames at the first episode (length, shortest, frames when it ended; in the order they ended) whose
    last `window` episodes took at most `ratio` times their shortest paths on average, the rule by which a
    training run counts as learned (common/convergence.py); None when none did."""
    if not episodes:
        return None
    rows = [{"scene": "", "goal": 0, "length": n, "shortest": s, "frames": f, "wall": 0.0} for n, s, f in episodes]
    return first_within(worst_goal_curve(rows, 1, ratio, window), 1).get("1", {}).get("frames")


def read_curves(paths: Sequence[str | Path]) -> list[dict]:
    """Every curve row; "source" (the file) keeps trial k of one checkpoint apart from trial k of another."""
    rows = []
    for path in paths:
        with gzip.open(path, "rt", newline="") as f:
            rows += [
                {
                    **r,
                    "source": str(path),
                    "trial": int(r["trial"]),
                    "frames": int(r["frames"]),
                    "length": int(r["length"]),
                    "shortest": int(r["shortest"]),
                }
                for r in csv.DictReader(f)
            ]
    return rows


def binned_mean_ratios(rows: list[dict], frames: int, bins: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bin centres, and the mean and standard deviation over trials (of every source) of each trial's mean
    episode length over the shortest path per bin of frames (bins without an episode in a trial are skipped for
    that trial)."""
    edges = np.linspace(0, frames, bins + 1)
    by_trial: dict[tuple, list[dict]] = {}
    for r in rows:
        by_trial.setdefault((r["source"], r["trial"]), []).append(r)
    per_trial = np.full((len(by_trial), bins), np.nan)
    for t_index, trial in enumerate(sorted(by_trial)):
        mine = by_trial[trial]
        positions = np.clip(np.digitize([r["frames"] for r in mine], edges) - 1, 0, bins - 1)
        ratios = [r["length"] / max(r["shortest"], 1) for r in mine]
        counts = np.bincount(positions, minlength=bins)
        sums = np.bincount(positions, weights=ratios, minlength=bins)
        reached = counts > 0
        per_trial[t_index, reached] = sums[reached] / counts[reached]
    # a bin that no trial reached (short fine-tuning, long episodes) is NaN on purpose: the plot leaves a gap
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return (edges[:-1] + edges[1:]) / 2, np.nanmean(per_trial, axis=0), np.nanstd(per_trial, axis=0)


def plot_curves(rows: list[dict], out: str | Path, title: str = "Fine-tuning on new goals") -> Path:
    """Episode length over the new goal's shortest path against frames per agent, one standard deviation
    shaded, one panel per distance (the thesis's Fig. 7.3, with lengths as ratios so that trials on goals at
    different distances average, on a log scale beside the 1.5x that the tables count)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    distances = [d for d in DISTANCES if any(r["distance"] == d for r in rows)]
    frames = max(r["frames"] for r in rows)
    figure, axes = plt.subplots(1, len(distances), figsize=(4 * len(distances), 3.4), sharey=True, squeeze=False)
    for axis, distance in zip(axes[0], distances):
        for agent in sorted({r["agent"] for r in rows}):
            mine = [r for r in rows if r["agent"] == agent and r["distance"] == distance]
            if not mine:
                continue
            x, mean, std = binned_mean_ratios(mine, frames)
            axis.plot(x, mean, label=agent)
            axis.fill_between(x, np.maximum(mean - std, 1.0), mean + std, alpha=0.25)
        axis.axhline(CONVERGED_RATIO, color="black", linestyle="--", linewidth=0.8, label=f"{CONVERGED_RATIO:g}x")
        axis.set_yscale("log")
        axis.set_title(f"distance {distance}" if distance != "random" else "random goals")
        axis.set_xlabel("fine-tuning frames")
        axis.xaxis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 2.5, 5, 10]))
        axis.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1000:,.0f}k" if v else "0"))
        axis.grid(alpha=0.3)
    axes[0][0].set_ylabel("episode length / shortest path")
    # beside the panels, where no curve runs under it
    figure.legend(*axes[0][0].get_legend_handles_labels(), loc="center right")
    figure.suptitle(title)
    figure.tight_layout(rect=(0, 0, 0.86, 1))
    out = Path(out)
    figure.savefig(out, dpi=120)
    plt.close(figure)
    return out
