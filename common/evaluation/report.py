"""`usfnav report`: zero-shot and fine-tuning results of several checkpoints in one markdown report.

Each checkpoint's results go to OUT/<label>/zero-shot and OUT/<label>/finetune, and the baseline of the same
fine-tuning from a fresh initialisation to OUT/<label>/finetune-scratch (label: the run folder's name). A
protocol whose folder already holds results written with the same settings is collected instead of
recomputed, so a report can be rebuilt, extended with one more checkpoint, or continued after an
interruption cheaply. OUT/<label> also keeps what the report reads of the checkpoint and of its run's
summary.json, so that a report over checkpoints whose results are all in OUT is rebuilt without them (a
reproduction spread over machines keeps only its report folder). Checkpoints of the same agent (seeds) are
also summarised together, next to a uniformly random policy evaluated on the same episodes.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import json
import logging
import multiprocessing
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from common.evaluation.finetune import (
    CONVERGED_RATIO,
    CURVES,
    finetune,
    frames_to_ratio,
    plot_curves,
    read_curves,
    trial_settings,
)
from common.evaluation.zero_shot import (
    SUMMARY,
    TABLE,
    ZeroShotOptions,
    label_of,
    random_zero_shot,
    scene_figures,
    split_words,
    zero_shot,
)
from common.logs import configure_logging
from common.run_folder import RunFolder, write_json_atomically, write_text_atomically
from common.scenes.format import Scene, load_scene
from common.training.checkpoint import load_training_checkpoint

SETTINGS_FILE = "settings.json"  # what a protocol folder's results were made with
CHECKPOINT_FILE = "checkpoint.json"  # in OUT/<label>: what the report reads of the checkpoint, and its path
RUN_SUMMARY_FILE = "run-summary.json"  # in OUT/<label>: a copy of the training run's summary.json
CHECKPOINT_KEYS = ("agent", "tasks", "frames", "updates", "config")  # all the report needs of a checkpoint
RANDOM_LABEL = "random policy"
FINETUNE, FINETUNE_SCRATCH = "finetune", "finetune-scratch"  # protocol folders: from the checkpoint, from scratch
LOG = logging.getLogger("usfnav.report")


def recorded_path(checkpoint: str | Path, out: Path) -> str:
    """A checkpoint as OUT's results name it: its path from OUT, so that OUT and the runs beside it can move
    together (another checkout, another machine) and still be collected."""
    return os.path.relpath(Path(checkpoint).resolve(), out.resolve())


def _read_record(path: Path, out: Path) -> dict:
    """A settings.json or checkpoint.json under OUT, its checkpoint named as recorded_path names it (records
    written before 2026-12-25 hold the absolute path)."""
    record = json.loads(path.read_text())
    if os.path.isabs(record.get("checkpoint", "")):
        record["checkpoint"] = os.path.relpath(record["checkpoint"], out.resolve())
    return record


def _is_done(folder: Path, settings: dict, result: str) -> bool:
    """Whether `folder` (OUT/<label>/<protocol>) holds the protocol's `result` file, made with these settings."""
    path = folder / SETTINGS_FILE
    return (folder / result).is_file() and path.is_file() and _read_record(path, folder.parent.parent) == settings


def _mark_done(folder: Path, settings: dict) -> None:
    (folder / SETTINGS_FILE).write_text(json.dumps(settings, indent=2))


def _run_protocol(
    protocol: str, checkpoint: str, scene_paths: list[str], folder: str, settings: dict, threads: int
) -> str:
    """One protocol for one checkpoint, in a worker process of its own (scenes reloaded from their files)."""
    import torch

    torch.set_num_threads(threads)
    scenes = [load_scene(p) for p in scene_paths]
    label = label_of(checkpoint)
    configure_logging(prefix=f"report: {label}: ")
    if protocol == "zero-shot":
        options = ZeroShotOptions(**settings["options"])
        # the report evaluates the random walk once, for every checkpoint, not once per checkpoint
        summary, _ = zero_shot(checkpoint, scenes, Path(folder), options, progress=False, random_walk=False)
        overall = summary["overall"]["all"]
        _mark_done(Path(folder), settings)
        return (
            f"report: {label}: zero-shot done, success {100 * overall['success_rate']:.1f}% over "
            f"{overall['episodes']:,} episodes"
        )
    scratch = protocol == FINETUNE_SCRATCH
    finetune(
        checkpoint, scenes, settings["frames"], folder, settings["trials"], settings["distances"], from_scratch=scratch
    )
    _mark_done(Path(folder), settings)
    return f"report: {label}: fine-tuning{' from scratch' if scratch else ''} done"


def _first_per_agent(labels: Sequence[str], agents: dict[str, str], count: int) -> set[str]:
    """The first `count` checkpoints (by label, in the given order) of each agent; all when count is 0."""
    seen: collections.Counter = collections.Counter()
    chosen = set()
    for label in labels:
        if not count or seen[agents[label]] < count:
            chosen.add(label)
        seen[agents[label]] += 1
    return chosen


def _first_per_setting(labels: Sequence[str], states: dict[str, dict]) -> set[str]:
    """The first checkpoint (in the given order) of each agent, config but what a trial sets over it (its seed and
    budgets among them), and training goals. A trial from scratch depends on nothing else, so the seeds of one
    agent's settings, and runs of it that differed only in their budgets, share one set of trials from scratch."""
    seen, chosen = set(), set()
    overridden = trial_settings(1, 0)
    for label in labels:
        state = states[label]
        config = {key: value for key, value in state["config"].items() if key not in overridden}
        setting = json.dumps([state["agent"], sorted(map(list, state["tasks"])), config], sort_keys=True, default=str)
        if setting not in seen:
            seen.add(setting)
            chosen.add(label)
    return chosen


def checkpoint_state(checkpoint: str | Path, folder: Path, scenes: Sequence[Scene]) -> dict:
    """What the report reads of a checkpoint (CHECKPOINT_KEYS), kept in `folder` (OUT/<label>) beside a copy of
    its run's summary.json; read back from there when the checkpoint is gone."""
    path = recorded_path(checkpoint, folder.parent)
    kept = folder / CHECKPOINT_FILE
    if Path(checkpoint).is_file():
        state = {k: v for k, v in load_training_checkpoint(checkpoint, scenes).state.items() if k in CHECKPOINT_KEYS}
        # as JSON reads it back, so that a kept state and a loaded one compare alike
        state = json.loads(json.dumps(state, default=str))
        write_json_atomically(kept, {"checkpoint": path, "state": state})
        summary = RunFolder(Path(checkpoint).parent).summary
        if summary.is_file():
            write_text_atomically(folder / RUN_SUMMARY_FILE, summary.read_text())
        return state
    if kept.is_file() and (saved := _read_record(kept, folder.parent))["checkpoint"] == path:
        LOG.info(f"report: {checkpoint} is gone; using what {kept} keeps of it")
        return saved["state"]
    raise ValueError(f"report: {checkpoint} does not exist, and {kept} keeps no earlier report's copy of it")


def run_summaries(out: Path, labels: Sequence[str]) -> dict[str, dict]:
    """The summary.json `usfnav train` (or the learner) wrote beside each checkpoint, as kept in OUT/<label>, by
    label; runs without one are left out."""
    paths = {label: out / label / RUN_SUMMARY_FILE for label in labels}
    return {label: json.loads(path.read_text()) for label, path in paths.items() if path.is_file()}


def run_wall_time(summary: dict) -> str:
    """A run's wall time, every segment of it; a run resumed from a checkpoint that did not keep its wall time
    has only its last segment's (and summaries from before run_wall_seconds existed, their one segment's)."""
    if summary.get("run_wall_seconds") is not None:
        return f"{summary['run_wall_seconds'] / 60:.1f} min"
    resumed = " since --resume" if summary.get("resumed_at_frames") else ""
    return f"{summary['wall_seconds'] / 60:.1f} min{resumed}"


def training_table(runs: dict[str, dict]) -> str:
    """How far each run trained (frames/s: its last segment's, after any --resume)."""
    lines = [
        "| run | agent | frames | wall time | frames/s | training goals: mean length (last 100 episodes) / shortest "
        "path |",
        "|---|---|---|---|---|---|",
    ]
    for label, summary in runs.items():
        tasks = [t for t in summary["tasks"] if t["episodes"]]
        length = np.mean([t["mean_length_last_100"] for t in tasks]) if tasks else float("nan")
        shortest = np.mean([t["mean_shortest_last_100"] for t in tasks]) if tasks else float("nan")
        lines.append(
            f"| {label} | {summary['agent']} | {summary['frames']:,} | {run_wall_time(summary)} | "
            f"{summary['frames_per_second']:,.0f} | {length:.0f} / {shortest:.1f} ({length / shortest:.1f}x) |"
        )
    return "\n".join(lines) + "\n"


def frames_to_learn_table(runs: dict[str, dict]) -> str | None:
    """Per agent, over its runs that stopped at a target (`target_ratio`): how many reached it, and the frames
    that took as mean +- standard deviation over those that did; None when no run had a target."""
    groups: dict[str, list[dict]] = {}
    for summary in runs.values():
        if summary.get("reached_target") is not None:
            groups.setdefault(summary["agent"], []).append(summary)
    if not groups:
        return None
    lines = ["| agent | runs | reached the target | frames to the target |", "|---|---|---|---|"]
    for agent, group in groups.items():
        reached = [s["frames"] for s in group if s["reached_target"]]
        lines.append(f"| {agent} | {len(group)} | {len(reached)} | {mean_and_sd(reached, 0)} |")
    return "\n".join(lines) + "\n"


def _by_agent(summaries: dict[str, dict], agents: dict[str, str]) -> dict[str, list[dict]]:
    """Zero-shot summaries grouped by agent, agents in the order their first checkpoint came."""
    groups: dict[str, list[dict]] = {}
    for label, summary in summaries.items():
        groups.setdefault(agents[label], []).append(summary)
    return groups


def mean_and_sd(values: list[float], digits: int, unit: str = "") -> str:
    """mean +- standard deviation (over checkpoints, runs or trials; just the value for one), thousands separated."""
    if not values:
        return "-"
    return f"{np.mean(values):,.{digits}f}{unit}" + (f" ± {np.std(values):,.{digits}f}" if len(values) > 1 else "")


def agent_table(summaries: dict[str, dict], agents: dict[str, str]) -> str:
    """One row per agent: each zero-shot figure as the mean +- standard deviation over its checkpoints."""

    def figure(rows: list[dict], split: str, key: str, scale: float, digits: int, unit: str) -> str:
        return mean_and_sd(
            [scale * r["overall"][split][key] for r in rows if r["overall"][split] is not None], digits, unit
        )

    columns = [
        ("success, training goals", "training", "success_rate", 100, 1, "%"),
        ("SPL, training goals", "training", "spl", 1, 3, ""),
        ("success, unseen goals", "unseen", "success_rate", 100, 1, "%"),
        ("SPL, unseen goals", "unseen", "spl", 1, 3, ""),
        ("mean length, unseen goals", "unseen", "mean_length", 1, 1, ""),
        ("collisions per episode", "all", "collisions_per_episode", 1, 1, ""),
    ]
    lines = ["| agent | checkpoints | " + " | ".join(c[0] for c in columns) + " |", "|---|---|" + "---|" * len(columns)]
    for agent, rows in _by_agent(summaries, agents).items():
        lines.append(f"| {agent} | {len(rows)} | " + " | ".join(figure(rows, *c[1:]) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def scene_table(summaries: dict[str, dict], agents: dict[str, str]) -> str:
    """Success on all goals, scenes as rows and agents as columns (the thesis's Tables 7.1 and 8.1), each a
    mean +- standard deviation over the agent's checkpoints."""
    groups = _by_agent(summaries, agents)
    lines = ["| scene | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
    for scene in scene_figures(next(iter(summaries.values()))):
        lines.append(
            f"| {scene} | "
            + " | ".join(
                mean_and_sd([100 * s[scene]["all"]["success_rate"] for s in group], 1, "%") for group in groups.values()
            )
            + " |"
        )
    return "\n".join(lines) + "\n"


def unseen_scene_table(summaries: dict[str, dict], agents: dict[str, str], floor: dict) -> str:
    """Success and SPL on unseen goals, scenes as rows, each a mean +- standard deviation over the agent's
    checkpoints beside the random policy's (`floor`) on the same episodes; below, per agent, how many of its
    checkpoints beat the random policy on both in every scene."""
    groups = _by_agent(summaries, agents)
    scenes = [s for s in scene_figures(floor) if s != "overall"]

    def figures(summary: dict, scene: str) -> tuple[float, float] | None:
        unseen = summary[scene]["unseen"]
        return None if unseen is None else (100 * unseen["success_rate"], unseen["spl"])

    def cells(group: list[dict], scene: str) -> str:
        values = [f for s in group if (f := figures(s, scene)) is not None]
        return f"{mean_and_sd([v[0] for v in values], 1, '%')} | {mean_and_sd([v[1] for v in values], 3)}"

    header = [f"{name} {figure}" for name in (*groups, RANDOM_LABEL) for figure in ("success", "SPL")]
    lines = ["| scene | " + " | ".join(header) + " |", "|---|" + "---|" * len(header)]
    for scene in (*scenes, "overall"):
        lines.append(f"| {scene} | " + " | ".join(cells(group, scene) for group in (*groups.values(), [floor])) + " |")

    def beats_floor(summary: dict) -> bool:
        pairs = [(figures(summary, scene), figures(floor, scene)) for scene in scenes]
        return all(
            mine is not None and base is not None and mine[0] > base[0] and mine[1] > base[1] for mine, base in pairs
        )

    lines.append("")
    for agent, group in groups.items():
        lines.append(
            f"- {agent}: {sum(beats_floor(s) for s in group)} of {len(group)} checkpoints above the random policy in "
            f"both success and SPL in every scene"
        )
    return "\n".join(lines) + "\n"


def _by_agent_and_distance(rows: list[dict], cell: Callable[[list[list[dict]]], str]) -> str:
    """A fine-tuning table: agents as rows, distances as columns, each cell `cell` of its trials (each trial's
    curve rows, in the order its episodes ended), or "-" where none ran."""
    trials: dict[tuple[str, str], dict[tuple[str, int], list[dict]]] = collections.defaultdict(
        lambda: collections.defaultdict(list)
    )
    for r in rows:
        trials[(r["agent"], r["distance"])][(r["source"], r["trial"])].append(r)
    distances = sorted({d for _, d in trials}, key=lambda d: (d == "random", d))
    lines = [
        "| agent | " + " | ".join(f"distance {d}" if d != "random" else "random goals" for d in distances) + " |",
        "|---|" + "---|" * len(distances),
    ]
    for agent in sorted({a for a, _ in trials}):
        cells = [cell(list(mine.values())) if (mine := trials.get((agent, d))) else "-" for d in distances]
        lines.append(f"| {agent} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def finetune_table(rows: list[dict]) -> str:
    """Per agent and distance, mean +- standard deviation over trials: the episodes finished within the
    fine-tuning frames (more means shorter episodes) and their mean length over the shortest path."""

    def cell(trials: list[list[dict]]) -> str:
        counts = [len(trial) for trial in trials]
        ratios = [float(np.mean([r["length"] / max(r["shortest"], 1) for r in trial])) for trial in trials]
        return f"{np.mean(counts):.0f} ± {np.std(counts):.0f} episodes, {np.mean(ratios):.0f}x ± {np.std(ratios):.0f}"

    return _by_agent_and_distance(rows, cell)


def frames_to_target_table(rows: list[dict], frames: int) -> str:
    """Per agent and distance: how many trials reached CONVERGED_RATIO times the shortest path within the
    fine-tuning frames, and the mean +- standard deviation of the frames it took those that did."""

    def cell(trials: list[list[dict]]) -> str:
        episodes = ([(r["length"], r["shortest"], r["frames"]) for r in trial] for trial in trials)
        reached = [f for trial in episodes if (f := frames_to_ratio(trial)) is not None]
        counted = f"{len(reached)} of {len(trials)}"
        return f"{counted}: {mean_and_sd(reached, 0)} frames" if reached else f"{counted} within {frames:,} frames"

    return _by_agent_and_distance(rows, cell)


def plot_zero_shot(summaries: dict[str, dict], agents: dict[str, str], floor: dict, out: Path) -> Path:
    """Success on training and unseen goals per agent: a bar at the mean over checkpoints, a dot per
    checkpoint, and the random policy's success (`floor`, a summary) as dashed lines."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    groups = _by_agent(summaries, agents)
    figure, axis = plt.subplots(figsize=(1.6 * len(groups) + 2, 3.4))
    for offset, split, colour in ((-0.2, "training", "tab:blue"), (0.2, "unseen", "tab:orange")):
        for x, group in enumerate(groups.values()):
            values = [100 * s["overall"][split]["success_rate"] for s in group if s["overall"][split] is not None]
            if values:
                axis.bar(
                    x + offset,
                    np.mean(values),
                    width=0.38,
                    color=colour,
                    alpha=0.6,
                    label=f"{split} goals" if x == 0 else None,
                )
                axis.scatter([x + offset] * len(values), values, color="black", s=10, zorder=3)
        if floor["overall"][split] is not None:
            axis.axhline(
                100 * floor["overall"][split]["success_rate"],
                color=colour,
                linestyle="--",
                label=f"random policy, {split} goals",
            )
    axis.set_xticks(range(len(groups)), list(groups))
    axis.set_ylabel("zero-shot success (%)")
    axis.legend(fontsize="small", loc="lower right")
    axis.grid(alpha=0.3, axis="y")
    figure.tight_layout()
    figure.savefig(out, dpi=120)
    plt.close(figure)
    return out


def report(
    checkpoints: Sequence[str | Path],
    scenes: Sequence[Scene],
    out: str | Path,
    zero_shot_options: ZeroShotOptions,
    finetune_frames: int,
    trials: int,
    distances: Sequence[str],
    finetune_per_agent: int = 0,
    jobs: int = 1,
    finetune_from_scratch: bool = False,
) -> Path:
    """Every checkpoint's protocols (up to `jobs` at a time, each in its own process), then OUT/report.md.
    `finetune_from_scratch`: each fine-tuned checkpoint's trials also from a fresh initialisation of its config."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    labels = [label_of(c) for c in checkpoints]
    if len(set(labels)) != len(labels):
        raise ValueError(f"report: checkpoints must come from differently named run folders (got {', '.join(labels)})")
    states = {label: checkpoint_state(c, out / label, scenes) for label, c in zip(labels, checkpoints)}
    agents = {label: states[label]["agent"] for label in labels}
    tuned = _first_per_agent(labels, agents, finetune_per_agent) if finetune_frames else set()
    tunings = [FINETUNE, FINETUNE_SCRATCH] if finetune_from_scratch else [FINETUNE]
    from_scratch = _first_per_setting([label for label in labels if label in tuned], states)
    protocols_of = {
        label: [p for p in tunings if p == FINETUNE or label in from_scratch] if label in tuned else []
        for label in labels
    }
    work = []
    for checkpoint, label in zip(checkpoints, labels):
        # the checkpoint's frame and update counters tell a retrained run from the one evaluated before
        source = {
            "checkpoint": recorded_path(checkpoint, out),
            "trained_frames": int(states[label]["frames"]),
            "updates": int(states[label]["updates"]),
        }
        protocols = [("zero-shot", {**source, "options": dataclasses.asdict(zero_shot_options)})]
        if label in tuned:
            tuning = {**source, "frames": finetune_frames, "trials": trials, "distances": list(distances)}
            protocols += [(protocol, tuning) for protocol in protocols_of[label]]
        for protocol, settings in protocols:
            folder = out / label / protocol
            if _is_done(folder, settings, SUMMARY if protocol == "zero-shot" else CURVES):
                LOG.info(f"report: {label}: collecting the {protocol} results already in {folder}")
            elif not Path(checkpoint).is_file():
                raise ValueError(f"report: {checkpoint} is gone and {folder} holds no {protocol} results of it")
            else:
                work.append((protocol, str(checkpoint), [str(s.path) for s in scenes], str(folder), settings))
    if work:
        work.sort(key=lambda item: item[0] == "zero-shot")  # the long runs first, so that the pool ends together
        jobs = max(1, min(jobs, len(work)))
        # torch's own count follows OMP_NUM_THREADS and the CPUs this process may use, as a training run's does
        threads = max(1, torch.get_num_threads() // jobs)
        LOG.info(f"report: {len(work)} protocol runs, {jobs} at a time")
        with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            for done in concurrent.futures.as_completed([pool.submit(_run_protocol, *item, threads) for item in work]):
                LOG.info(done.result())

    summaries = {label: json.loads((out / label / "zero-shot" / SUMMARY).read_text()) for label in labels}
    baseline_settings = {
        "training": sorted([int(s), int(g)] for s, g in states[labels[0]]["tasks"]),
        "options": {k: v for k, v in dataclasses.asdict(zero_shot_options).items() if k != "greedy"},
    }
    baseline = out / "random" / "zero-shot"
    if not _is_done(baseline, baseline_settings, SUMMARY):
        training = [tuple(t) for t in baseline_settings["training"]]
        random_zero_shot(scenes, training, baseline, ZeroShotOptions(**baseline_settings["options"]))
        _mark_done(baseline, baseline_settings)
    floor = json.loads((baseline / SUMMARY).read_text())
    summaries_with_floor, agents_with_floor = {**summaries, RANDOM_LABEL: floor}, {**agents, RANDOM_LABEL: RANDOM_LABEL}
    zero_plot = plot_zero_shot(summaries, agents, floor, out / "zero_shot.png")

    split = split_words(zero_shot_options.split)
    lines = [
        "# usfnav evaluation report",
        "",
        f"Checkpoints: {', '.join(f'`{c}`' for c in checkpoints)}",
        f"Scenes: {', '.join(s.name for s in scenes)}",
        "",
        *(["## Training", "", training_table(runs), ""] if (runs := run_summaries(out, labels)) else []),
        *(
            [
                "Runs that stopped once every training goal's last 100 episodes came within their target of the "
                "shortest path (`target_ratio`), by agent; frames to the target as mean ± standard deviation over "
                "the runs that reached it:",
                "",
                learned,
                "",
            ]
            if (learned := frames_to_learn_table(runs))
            else []
        ),
        "## Zero-shot success by agent",
        "",
        f"Mean ± standard deviation over each agent's checkpoints; the random policy acts on the same episodes; "
        f"{split}.",
        "",
        agent_table(summaries_with_floor, agents_with_floor),
        f"![zero-shot success]({zero_plot.name})",
        "",
        f"Success on all goals per scene, laid out like the thesis's Tables 7.1 and 8.1; {split}:",
        "",
        scene_table(summaries_with_floor, agents_with_floor),
        f"Unseen goals per scene, beside the random policy on the same episodes; {split}:",
        "",
        unseen_scene_table(summaries, agents, floor),
        "## Zero-shot success by checkpoint",
        "",
        f"Each on the {split}.",
        "",
    ]
    lines += [(out / label / "zero-shot" / TABLE).read_text() + "\n" for label in labels]
    curve_files = [out / label / protocol / CURVES for label in labels for protocol in protocols_of[label]]
    if curve_files:
        rows = read_curves(curve_files)
        plot = plot_curves(rows, out / "finetune.png")
        tuned_labels = ", ".join(dict.fromkeys(path.parent.parent.name for path in curve_files))
        scratch = (
            ' Rows "AGENT from scratch" ran the same trials from a fresh initialisation, once for the seeds of one '
            "agent's settings (only the trials' seeds set a fresh model's weights)."
            if finetune_from_scratch
            else ""
        )
        lines += [
            "## Fine-tuning on new goals",
            "",
            f"Fine-tuned: {tuned_labels}. {trials} trials with fixed seeds (the same for every agent), "
            f"{finetune_frames:,} frames each; episode length over the new goal's shortest path against frames, "
            "one standard deviation shaded." + scratch,
            "",
            f"![fine-tuning]({plot.name})",
            "",
            "An episode is counted at the frame it ends, so the first bins hold only the episodes short enough to "
            "end early: compare agents at the same frames, not the start of a curve with its end.",
            "",
            "Episodes finished within the fine-tuning frames, and their length over the shortest path (mean ± "
            "standard deviation over trials):",
            "",
            finetune_table(rows),
            f"Trials whose last 100 episodes came within {CONVERGED_RATIO}x the shortest path on average, and the "
            "frames that took (mean ± standard deviation over the trials that got there):",
            "",
            frames_to_target_table(rows, finetune_frames),
        ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
