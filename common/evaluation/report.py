"""`usfnav report`: zero-shot and fine-tuning results of several checkpoints in one markdown report.

Each checkpoint's results go to OUT/<label>/ (label: the run folder's name). Results that are already
there, written with the same settings, are collected instead of recomputed, so a report can be rebuilt
or extended with one more checkpoint cheaply.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from common.evaluation.finetune import finetune, plot_curves, read_curves
from common.evaluation.zero_shot import episode_plan, load_policy, markdown_table, run_episodes, summarise, write_outputs
from common.scenes.format import Scene


def label_of(checkpoint: str | Path) -> str:
    path = Path(checkpoint).resolve()
    return path.parent.name if path.name == "checkpoint.pt" else path.stem


def zero_shot_goals(scenes: Sequence[Scene], goals_per_scene: int, seed: int) -> list[tuple[int, int]]:
    """Every state of every scene, or a seeded sample of `goals_per_scene` per scene."""
    rng = np.random.default_rng(seed)
    goals = []
    for index, scene in enumerate(scenes):
        states = np.arange(scene.num_states)
        if goals_per_scene and goals_per_scene < scene.num_states:
            states = np.sort(rng.choice(states, goals_per_scene, replace=False))
        goals += [(index, int(g)) for g in states]
    return goals


def zero_shot(checkpoint: str | Path, scenes: Sequence[Scene], out: Path, goals_per_scene: int = 0, episodes: int = 10, max_steps: int = 500, greedy: bool = False,
              batch: int = 1024, seed: int = 0) -> tuple[dict, str]:
    """Run the zero-shot protocol and write its files; returns the summary and the markdown table."""
    policy, state, tables = load_policy(checkpoint, scenes, greedy, seed)
    plan = episode_plan(scenes, zero_shot_goals(scenes, goals_per_scene, seed), episodes, seed)
    result = run_episodes(scenes, policy, plan, {tuple(t) for t in state["tasks"]}, state["config"]["history"], max_steps, batch, tables)
    summary = summarise(result)
    title = f"Zero-shot, {state['agent']} ({label_of(checkpoint)}), {'greedy' if greedy else 'sampled'} actions, {max_steps}-step cap"
    write_outputs(result, summary, out, title)
    return summary, markdown_table(summary, title)


def report(checkpoints: Sequence[str | Path], scenes: Sequence[Scene], out: str | Path, zero_shot_options: dict, finetune_frames: int, trials: int,
           distances: Sequence[str], log: Callable[[str], None] = print) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"zero_shot": zero_shot_options, "finetune_frames": finetune_frames, "trials": trials, "distances": list(distances)}
    sections, curve_files = [], []
    for checkpoint in checkpoints:
        label = label_of(checkpoint)
        folder = out / label
        done = folder / "settings.json"
        if done.is_file() and json.loads(done.read_text()) == settings:
            log(f"report: {label}: collecting the results already in {folder}")
            table = (folder / "zero-shot" / "table.md").read_text()
        else:
            log(f"report: {label}: zero-shot protocol")
            _, table = zero_shot(checkpoint, scenes, folder / "zero-shot", **zero_shot_options)
            if finetune_frames:
                log(f"report: {label}: fine-tuning, {trials} trials x {len(distances)} distances x {finetune_frames:,} frames")
                finetune(checkpoint, scenes, finetune_frames, folder / "finetune", trials, distances, log=log)
            done.write_text(json.dumps(settings))
        sections.append(table)
        if (folder / "finetune" / "curves.csv").is_file():
            curve_files.append(folder / "finetune" / "curves.csv")
    lines = ["# usfnav evaluation report", "", f"Checkpoints: {', '.join(f'`{c}`' for c in checkpoints)}", f"Scenes: {', '.join(s.name for s in scenes)}", "", "## Zero-shot success", ""]
    lines += [section + "\n" for section in sections]
    if curve_files:
        plot = plot_curves(read_curves(curve_files), out / "finetune.png")
        lines += ["## Fine-tuning on new goals", "", f"{trials} trials with fixed seeds (the same for every agent), {finetune_frames:,} frames each; mean episode length against frames, one standard deviation shaded.", "", f"![fine-tuning]({plot.name})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
