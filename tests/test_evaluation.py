"""Zero-shot evaluation on the tiny preset: the expert is perfect, a random policy matches an independent
Monte-Carlo estimate, and `usfnav eval zero-shot` on a real checkpoint writes its tables."""

from __future__ import annotations

import csv
import gzip
import json
import tomllib
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import common.env  # noqa: F401  (registers usfnav/Navigation-v0)
from common.env.goal_split import (
    HELDOUT,
    SPLIT_SEED,
    THESIS,
    goal_states,
    heldout_goals,
    training_goals,
    training_split,
)
from common.evaluation.finetune import CURVES, DISTANCES, frames_to_ratio, pick_new_goal
from common.evaluation.zero_shot import episode_plan, expert_policy, random_policy, run_episodes, summarise
from common.scenes.format import load_scene
from common.training.checkpoint import load_checkpoint
from common.training.config import deal_tasks, training_tasks
from tests.service import usfnav

GENERALISE = Path(__file__).resolve().parent.parent / "deploy" / "configs" / "generalise.toml"

# one trained checkpoint (the module's fixture) serves every test
pytestmark = pytest.mark.xdist_group("evaluation")


def test_the_expert_reaches_every_goal_on_a_shortest_path(tiny_path):
    scene = load_scene(tiny_path)
    goals = [(0, g) for g in range(scene.num_states)]
    episodes = run_episodes(
        [scene], expert_policy, episode_plan([scene], goals, 10, seed=0), set(), history=1, progress=False
    )
    summary = summarise(episodes)["overall"]["all"]
    assert summary["episodes"] == 10 * scene.num_states and summary["goals"] == scene.num_states
    assert summary["success_rate"] == 1.0 and summary["spl"] == 1.0 and summary["collisions_per_episode"] == 0.0
    assert all(e.length == e.shortest for e in episodes)


def test_a_goal_is_evaluated_from_the_same_starts_whatever_other_goals_are_evaluated(tiny_path):
    """Checkpoints trained on different goals are evaluated on different goal lists: their unseen goals must
    still be played from the same starts."""
    scene = load_scene(tiny_path)
    alone = episode_plan([scene], [(0, 7)], 10, seed=0)
    among = episode_plan([scene], [(0, 0), (0, 3), (0, 7), (0, 12)], 10, seed=0)
    assert [episode for episode in among if episode[1] == 7] == alone and len(among) == 40
    assert episode_plan([scene], [(0, 7)], 10, seed=1) != alone


def test_a_random_policy_matches_an_independent_monte_carlo_estimate(tiny_path):
    """The same goals, 400 random-walk episodes each way: the batched evaluator's success rate against
    the single gymnasium env's, with a 30-step cap so that success is neither rare nor certain."""
    scene = load_scene(tiny_path)
    goals, per_goal, cap = [(0, g) for g in (0, 7, 19, 33)], 100, 30
    episodes = run_episodes(
        [scene],
        random_policy(seed=1),
        episode_plan([scene], goals, per_goal, seed=2),
        set(),
        history=1,
        max_steps=cap,
        progress=False,
    )
    evaluated = np.mean([e.success for e in episodes])

    rng = np.random.default_rng(3)
    successes = []
    for _, goal in goals:
        env = gym.make(
            "usfnav/Navigation-v0",
            scene_path=str(tiny_path),
            goal=goal,
            history=1,
            max_episode_steps=cap,
            time_limit_terminal=False,
        )
        for episode in range(per_goal):
            env.reset(seed=10_000 * goal + episode)
            while True:
                _, _, terminated, truncated, _ = env.step(int(rng.integers(4)))
                if terminated or truncated:
                    successes.append(terminated)
                    break
        env.close()
    estimated = np.mean(successes)
    n = len(successes)
    assert 0.15 < estimated < 0.85  # informative: far from 0 and 1
    # two independent binomial estimates of one rate: within 4 standard errors of their difference
    tolerance = 4 * np.sqrt(2 * estimated * (1 - estimated) / n)
    assert abs(evaluated - estimated) < tolerance, (evaluated, estimated, tolerance)


def evaluate(protocol: str, checkpoint, scene_dir, out, *options: str):
    """`usfnav eval PROTOCOL` on a checkpoint and its scenes, writing to `out`."""
    return usfnav(
        "eval", protocol, "--checkpoint", str(checkpoint), "--scenes", str(scene_dir), "--out", str(out), *options
    )


@pytest.fixture(scope="module")
def checkpoint(tiny_dir, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    trained = usfnav(
        "train",
        "--agent",
        "sfdp",
        "--scenes",
        str(tiny_dir),
        "--frames",
        "400",
        "--out",
        str(run),
        "--set",
        "history=1",
        "--set",
        "envs_per_worker=4",
    )
    assert trained.returncode == 0, trained.stderr
    return run / "checkpoint.pt"


def test_zero_shot_command_on_a_checkpoint(checkpoint, tiny_dir, tmp_path):
    out = tmp_path / "eval"
    result = evaluate(
        "zero-shot",
        checkpoint,
        tiny_dir,
        out,
        "--goals-per-scene",
        "6",
        "--episodes",
        "3",
        "--max-steps",
        "50",
        "--batch",
        "7",
    )
    assert result.returncode == 0, result.stderr
    assert "zero-shot episodes" in result.stderr  # progress bar
    with open(out / "goals.csv") as f:
        goals = list(csv.DictReader(f))
    # 6 sampled goal states, and the 5 training goals beside them however many the sample already held
    assert 6 < len(goals) <= 11 and sum(g["training_goal"] == "1" for g in goals) == 5
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * len(goals) and {r["scene"] for r in rows} == {"tiny_living_room"}
    assert all(int(r["length"]) <= 50 and (r["success"] == "1") == (float(r["spl"]) > 0) for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["overall"]["all"]["episodes"] == len(rows) and summary["overall"]["training"]["goals"] == 5
    table = (out / "table.md").read_text()
    assert "| success, unseen goals |" in table and "tiny_living_room" in table and table in result.stdout + "\n"


def test_zero_shot_refuses_other_scenes(checkpoint, tmp_path):
    from common.scenes.build import build_preset

    other = tmp_path / "other"
    build_preset("tiny", other, seed=5, quiet=True)
    result = usfnav(
        "eval", "zero-shot", "--checkpoint", str(checkpoint), "--scenes", str(other), "--out", str(tmp_path / "e")
    )
    assert result.returncode == 2 and "was trained on the scenes" in result.stderr and "Traceback" not in result.stderr


def test_finetuning_near_a_trained_goal_lowers_its_episode_length(tiny_dir, tmp_path):
    """The same 400 starts on the new goal, before and after fine-tuning. (The fine-tuning log alone cannot
    show this: an episode is logged when it ends, so its first entries are the short episodes.)"""
    from common.evaluation.finetune import finetune, read_curves
    from common.evaluation.zero_shot import load_policy
    from common.training.config import load_config
    from common.training.hogwild import HogwildTrainer

    scenes = [load_scene(p) for p in sorted(tiny_dir.glob("*.h5"))]
    tasks = [(0, g) for g in scenes[0].training_goals]
    # the learning tests' settings for 100k frames (40 s of float32 training before): about halfway to 3x the
    # shortest path on this scene
    settings = {"agent": "zhu", "history": 1, "workers": 1, "envs_per_worker": 32, "lr": 0.002}
    config = load_config(None, {**settings, "frames": 100_000, "status_seconds": 1e9})
    HogwildTrainer(config, scenes, tasks, tmp_path / "run").run()
    curves = read_curves(
        [
            finetune(
                tmp_path / "run" / "checkpoint.pt",
                scenes,
                60_000,
                tmp_path / "tune",
                trials=1,
                distances=["1"],
            )
        ]
    )
    assert {r["distance"] for r in curves} == {"1"} and len(curves) >= 200
    goal, near = int(curves[0]["goal"]), int(curves[0]["from_goal"])
    assert goal not in scenes[0].training_goals and scenes[0].distance[near, goal] == 1

    def mean_length(checkpoint) -> float:
        policy, _, tables = load_policy(checkpoint, scenes, greedy=False, seed=0)
        episodes = run_episodes(
            scenes,
            policy,
            episode_plan(scenes, [(0, goal)], 400, seed=5),
            set(),
            history=1,
            max_steps=5000,
            input_tables=tables,
            progress=False,
        )
        return float(np.mean([e.length for e in episodes]))

    before, after = (
        mean_length(tmp_path / "run" / "checkpoint.pt"),
        mean_length(tmp_path / "tune" / "runs" / "trial0-d1" / "checkpoint.pt"),
    )
    print(f"mean episode length on goal {goal}: {before:.2f} before fine-tuning, {after:.2f} after")
    assert after < before


def test_finetune_command_writes_curves_and_a_plot(checkpoint, tiny_dir, tmp_path):
    from PIL import Image

    out = tmp_path / "tune"
    result = evaluate(
        "finetune",
        checkpoint,
        tiny_dir,
        out,
        "--frames",
        "1500",
        "--trials",
        "2",
        "--distances",
        "1,random",
        "--set",
        "envs_per_worker=4",
        "--set",
        "workers=1",
    )
    assert result.returncode == 0, result.stderr
    with gzip.open(out / CURVES, "rt") as f:
        rows = list(csv.DictReader(f))
    assert {(r["trial"], r["distance"]) for r in rows} == {("0", "1"), ("0", "random"), ("1", "1"), ("1", "random")}
    assert all(r["agent"] == "sfdp" for r in rows)
    with Image.open(out / "finetune.png") as image:
        assert image.width > 600
    # a trial is a point of the plot, not a run to watch: no live dashboard, no recording
    assert (out / "runs" / "trial0-d1" / "summary.json").is_file() and not list((out / "runs").glob("*/dashboard.*"))
    # --from-scratch: the same trial from a fresh model, labelled so; the fine-tuned copy stays near its source
    scratch = tmp_path / "scratch"
    fresh = evaluate(
        "finetune", checkpoint, tiny_dir, scratch, "--frames", "300", "--trials", "1", "--distances", "1",
        "--from-scratch", "--set", "envs_per_worker=4", "--set", "workers=1",
    )  # fmt: skip
    assert fresh.returncode == 0, fresh.stderr
    with gzip.open(scratch / CURVES, "rt") as f:
        assert {r["agent"] for r in csv.DictReader(f)} == {"sfdp from scratch"}

    def parameters(path) -> torch.Tensor:
        return torch.cat([t.flatten().float() for t in load_checkpoint(path)["model"].values()])

    source = parameters(checkpoint)
    tuned, started_afresh = (
        (parameters(folder / "runs" / "trial0-d1" / "checkpoint.pt") - source).norm() for folder in (out, scratch)
    )
    assert started_afresh > 5 * tuned, (float(started_afresh), float(tuned))
    bad = evaluate("finetune", checkpoint, tiny_dir, out, "--distances", "3")
    assert bad.returncode == 2 and "--distances" in bad.stderr


def test_frames_to_the_target_count_from_the_first_full_window_within_it():
    """A goal 10 steps away: 120 episodes of 30 steps, then 90 of 12, one ending every 100 frames. The last 100
    first average within 1.5x (15 steps) once 84 short ones are among them: 16 * 30 + 84 * 12 = 1,488 <= 1,500."""
    episodes = [(30, 10, 100 * (i + 1)) for i in range(120)] + [(12, 10, 100 * (121 + i)) for i in range(90)]
    short_needed = next(j for j in range(101) if (100 - j) * 30 + j * 12 <= 1500)
    assert short_needed == 84 and frames_to_ratio(episodes) == 100 * (120 + short_needed)
    assert frames_to_ratio(episodes[:150]) is None and frames_to_ratio(episodes[:99]) is None
    assert frames_to_ratio([(10, 10, 5)] * 100) == 5 and frames_to_ratio(episodes, window=1) == 100 * 121


def test_report_runs_then_collects_several_checkpoints(checkpoint, tiny_dir, tmp_path):
    import shutil

    second = tmp_path / "second-run" / "checkpoint.pt"
    second.parent.mkdir()
    shutil.copy(checkpoint, second)
    other_seed = tmp_path / "other-seed" / "checkpoint.pt"  # the same settings but for the seed and the budget
    other_seed.parent.mkdir()
    state = torch.load(checkpoint, weights_only=False)
    config = {**state["config"], "seed": state["config"]["seed"] + 1, "frames": state["config"]["frames"] + 1}
    torch.save({**state, "config": config}, other_seed)
    out = tmp_path / "report"
    args = [
        "report",
        str(checkpoint),
        str(second),
        "--scenes",
        str(tiny_dir),
        "--out",
        str(out),
        "--goals-per-scene",
        "4",
        "--episodes",
        "2",
        "--max-steps",
        "40",
        "--finetune-frames",
        "600",
        "--trials",
        "1",
        "--distances",
        "1",
        "--finetune-per-agent",
        "1",
        "--finetune-from-scratch",
        "--jobs",
        "2",
    ]
    first = usfnav(*args)
    assert first.returncode == 0, first.stderr
    text = (out / "report.md").read_text()
    assert (
        text.count("\n| success, training goals |") == 2
        and "| agent | checkpoints | success, training goals | SPL, training goals | success, unseen goals |" in text
        and "(second-run)" in text
        and "![fine-tuning](finetune.png)" in text
    )
    # a 4-goal sample holds 4 of the 5 training goals beside it (its sampled states may hold the fifth), so both
    # training and unseen goals are reported
    training = [
        json.loads((out / label / "zero-shot" / "summary.json").read_text())["overall"]["training"]
        for label in (checkpoint.parent.name, "second-run")
    ]
    assert all(t is not None and 4 <= t["goals"] <= 5 for t in training)
    # the same weights twice: one agent row, over 2 checkpoints, with no spread; the random floor on the same episodes
    agent_row = next(line for line in text.splitlines() if line.startswith("| sfdp | 2 |"))
    assert agent_row.count("± 0.0") >= 4
    floor = json.loads((out / "random" / "zero-shot" / "summary.json").read_text())["overall"]["all"]
    assert "| scene | sfdp | random policy |" in text and "| tiny_living_room | " in text
    assert (
        "| random policy | 1 |" in text
        and floor["episodes"]
        == json.loads((out / "second-run" / "zero-shot" / "summary.json").read_text())["overall"]["all"]["episodes"]
    )
    # the training table reads the summary.json beside a checkpoint; the copied one has none
    training = text.split("## Training")[1].split("## Zero-shot")[0]
    assert f"| {checkpoint.parent.name} | sfdp |" in training and "second-run" not in training
    # --finetune-per-agent 1: only the first sfdp checkpoint is fine-tuned, from it and from scratch
    assert (out / checkpoint.parent.name / "finetune" / CURVES).is_file() and not (
        out / "second-run" / "finetune"
    ).exists()
    with gzip.open(out / checkpoint.parent.name / "finetune-scratch" / CURVES, "rt") as f:
        assert {r["agent"] for r in csv.DictReader(f)} == {"sfdp from scratch"}
    reached = text.split("Trials whose last 100 episodes came within 1.5x")[1]
    assert "| sfdp | " in reached and "| sfdp from scratch | " in reached
    assert "1 of 1: " in reached or "0 of 1 within 600 frames" in reached
    assert (out / "finetune.png").is_file() and (out / "zero_shot.png").is_file()
    again = usfnav(*args)
    assert again.returncode == 0 and again.stdout.count("collecting the") == 4 and "protocol runs" not in again.stdout
    assert (out / "report.md").read_text() == text
    # every checkpoint fine-tuned: another seed of the same settings shares the first one's trials from scratch
    every = usfnav(*args[:3], str(other_seed), *args[3:-4], "0", *args[-3:])
    assert every.returncode == 0, every.stderr
    assert (out / "other-seed" / "finetune" / CURVES).is_file()
    assert not (out / "other-seed" / "finetune-scratch").exists()
    assert not (out / "second-run" / "finetune-scratch").exists()
    assert "once for the seeds of one agent's settings" in (out / "report.md").read_text()


def test_a_report_is_rebuilt_from_its_folder_once_the_checkpoints_are_gone(checkpoint, tiny_dir, tmp_path):
    """A reproduction spread over machines keeps only the report's folder: its results, what it read of each
    checkpoint and a copy of the run's summary.json rebuild the same report without the run folders."""
    import shutil

    run = tmp_path / "moved-run"
    shutil.copytree(checkpoint.parent, run)
    out = tmp_path / "report"
    options = ["--scenes", str(tiny_dir), "--out", str(out), "--goals-per-scene", "3", "--episodes", "2"]
    options += ["--max-steps", "30"]
    first = usfnav("report", str(run / "checkpoint.pt"), *options, "--finetune-frames", "0")
    assert first.returncode == 0, first.stderr
    text = (out / "report.md").read_text()
    assert "| moved-run | sfdp |" in text.split("## Training")[1]
    shutil.rmtree(run)
    again = usfnav("report", str(run / "checkpoint.pt"), *options, "--finetune-frames", "0")
    assert again.returncode == 0, again.stderr
    assert "is gone; using what" in again.stdout and "protocol runs" not in again.stdout
    assert (out / "report.md").read_text() == text
    # what the kept results cannot answer is refused in one line, before any protocol runs
    more = usfnav("report", str(run / "checkpoint.pt"), *options, "--finetune-frames", "300", "--trials", "1")
    assert more.returncode != 0 and not (out / "moved-run" / "finetune").exists()
    assert more.stderr.strip().splitlines()[-1].endswith("holds no finetune results of it"), more.stderr
    never = usfnav("report", str(tmp_path / "never" / "checkpoint.pt"), *options, "--finetune-frames", "0")
    assert never.returncode != 0 and "does not exist" in never.stderr.strip().splitlines()[-1]


def test_a_report_folder_moved_with_its_runs_collects_its_results(checkpoint, tiny_dir, tmp_path):
    """Results name their checkpoint by its path from OUT: a checkout at another place (or another machine's,
    the same layout) collects them instead of recomputing, and so do records that hold the absolute path."""
    import shutil

    here = tmp_path / "here"
    shutil.copytree(checkpoint.parent, here / "runs" / "sfdp-seed0")
    options = ["--scenes", str(tiny_dir), "--goals-per-scene", "3", "--episodes", "2", "--max-steps", "30"]
    options += ["--finetune-frames", "0"]
    first = usfnav("report", str(here / "runs/sfdp-seed0/checkpoint.pt"), "--out", str(here / "report"), *options)
    assert first.returncode == 0, first.stderr
    settings = here / "report/sfdp-seed0/zero-shot/settings.json"
    assert json.loads(settings.read_text())["checkpoint"] == "../runs/sfdp-seed0/checkpoint.pt"
    there = tmp_path / "there"
    shutil.move(here, there)
    moved = usfnav("report", str(there / "runs/sfdp-seed0/checkpoint.pt"), "--out", str(there / "report"), *options)
    assert moved.returncode == 0, moved.stderr
    assert "collecting the zero-shot results" in moved.stdout and "protocol runs" not in moved.stdout
    # a record from before the path was relative: the absolute path of the same checkpoint
    settings = there / "report/sfdp-seed0/zero-shot/settings.json"
    record = json.loads(settings.read_text())
    settings.write_text(json.dumps({**record, "checkpoint": str(there / "runs/sfdp-seed0/checkpoint.pt")}))
    older = usfnav("report", str(there / "runs/sfdp-seed0/checkpoint.pt"), "--out", str(there / "report"), *options)
    assert older.returncode == 0, older.stderr
    assert "collecting the zero-shot results" in older.stdout and "protocol runs" not in older.stdout


def test_the_report_counts_the_runs_that_reached_their_target_and_their_frames_per_agent():
    from common.evaluation.report import frames_to_learn_table

    def run(agent: str, frames: int, reached: bool | None) -> dict:
        return {"agent": agent, "frames": frames, "reached_target": reached}

    runs = {
        "zhu-seed0": run("zhu", 6_000_000, True),
        "zhu-seed1": run("zhu", 8_000_000, True),
        "zhu-seed2": run("zhu", 16_000_000, False),  # stopped at its frame budget: not in the mean
        "usf-seed0": run("usf", 7_000_000, True),
        "vusfa-no-target": run("vusfa", 500_000, None),  # trained without a target: not in the table
    }
    table = frames_to_learn_table(runs)
    assert "| zhu | 3 | 2 | 7,000,000 ± 1,000,000 |" in table and "| usf | 1 | 1 | 7,000,000 |" in table
    assert "vusfa" not in table
    assert frames_to_learn_table({"a": run("zhu", 1, None)}) is None


def test_the_training_table_gives_a_resumed_run_its_whole_wall_time_or_says_it_cannot():
    from common.evaluation.report import training_table

    task = {"episodes": 100, "mean_length_last_100": 12.0, "mean_shortest_last_100": 10.0}

    def run(wall: float, **resume) -> dict:
        return {"agent": "usf", "frames": 9_000_000, "frames_per_second": 4_000.0, "wall_seconds": wall,
                "tasks": [task], **resume}  # fmt: skip

    table = training_table(
        {
            "one-segment": run(600.0, resumed_at_frames=None, run_wall_seconds=600.0),
            "resumed": run(1_440.0, resumed_at_frames=3_000_000, run_wall_seconds=2_280.0),
            "resumed-from-an-old-checkpoint": run(1_440.0, resumed_at_frames=3_000_000, run_wall_seconds=None),
            "summary-before-resumes-were-counted": run(600.0),
        }
    )
    assert "| one-segment | usf | 9,000,000 | 10.0 min |" in table
    assert "| resumed | usf | 9,000,000 | 38.0 min |" in table
    assert "| resumed-from-an-old-checkpoint | usf | 9,000,000 | 24.0 min since --resume |" in table
    assert "| summary-before-resumes-were-counted | usf | 9,000,000 | 10.0 min |" in table


def test_a_finetuning_bin_that_no_trial_reached_is_a_gap_without_a_warning(recwarn):
    from common.evaluation.finetune import binned_mean_ratios

    # two trials whose episodes all end in the first half of 1,000 frames: the second half has no episode
    rows = [
        {"source": "a", "trial": t, "frames": f, "length": 10.0 + t, "shortest": 1} for t in (0, 1) for f in (100, 300)
    ]
    centres, mean, spread = binned_mean_ratios(rows, 1000, bins=4)
    assert list(centres) == [125.0, 375.0, 625.0, 875.0]
    assert mean[:2].tolist() == [10.5, 10.5] and spread[:2].tolist() == [0.5, 0.5]
    assert np.isnan(mean[2:]).all() and np.isnan(spread[2:]).all()
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_the_heldout_split_is_a_seeded_partition_of_the_goal_states(tiny_path):
    scene = load_scene(tiny_path)
    states = set(goal_states(scene))
    held, trainable = heldout_goals(scene), training_split(scene)
    assert held.isdisjoint(trainable) and held | trainable == states
    assert set(scene.training_goals) <= trainable and len(held) == len(states) // 2
    # the same from the scene's content on every load; another seed draws another half
    assert heldout_goals(load_scene(tiny_path)) == held and heldout_goals(scene, seed=1) != held


def test_a_run_keeping_the_split_refuses_a_heldout_goal_in_one_line(tiny_dir, tiny_path, tmp_path):
    scene = load_scene(tiny_path)
    held, trainable = sorted(heldout_goals(scene)), sorted(training_split(scene) - set(scene.training_goals))
    goals = f"{scene.name}:{trainable[0]},{scene.name}:{held[0]}"
    refused = usfnav(
        "train", "--agent", "sfdp", "--scenes", str(tiny_dir), "--frames", "400", "--out", str(tmp_path / "run"),
        "--goals", goals, "--set", "goal_split=heldout",
    )  # fmt: skip
    assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
    (line,) = refused.stderr.strip().splitlines()
    assert f"{scene.name}:{held[0]} is a held-out evaluation goal" in line and f":{trainable[0]}" not in line
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    # the training split, and any goal under the thesis's protocol, are accepted
    assert training_tasks(f"{scene.name}:{trainable[0]}", [scene], HELDOUT) == [(0, trainable[0])]
    assert training_tasks(goals, [scene], THESIS) == [(0, trainable[0]), (0, held[0])]
    assert training_tasks(None, [scene], HELDOUT) == [(0, g) for g in scene.training_goals]


def test_more_training_goals_come_from_the_training_split_and_are_the_goals_trained_on(tiny_dir, tiny_path, tmp_path):
    """training_goals_per_scene = N: a run trains on N goals of each scene's training split, its stored goals
    among them and never a held-out one, checked on the goals its episodes were sent to; "all", on all of them."""
    scene = load_scene(tiny_path)
    split = training_split(scene)
    drawn = {count: training_goals(scene, count) for count in (3, 5, 12, len(split))}
    assert drawn[3] == list(scene.training_goals[:3]) and drawn[5] == list(scene.training_goals)
    assert set(drawn[len(split)]) == split and len(set(drawn[12])) == 12
    assert all(drawn[a] == drawn[b][:a] for a, b in zip(drawn, list(drawn)[1:]))  # a larger count keeps the goals
    assert training_goals(scene, "all") == drawn[len(split)]
    # "all" as deploy/configs/generalise.toml sets it, with the split and relabelling beside it
    for count, options in (("12", ("--set", "goal_split=heldout", "--set", "training_goals_per_scene=12")),
                           ("all", ("--config", str(GENERALISE)))):  # fmt: skip
        out = tmp_path / f"run-{count}"
        done = usfnav(
            "train", "--agent", "usf", "--scenes", str(tiny_dir), "--frames", "1200", "--out", str(out),
            *options, "--set", "envs_per_worker=24", "--set", "dashboard=false",
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        goals = drawn[len(split) if count == "all" else int(count)]
        episodes = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        trained = {e["goal"] for e in episodes if e["kind"] == "episode"}
        assert trained <= set(goals) and trained - set(scene.training_goals)  # drawn goals were sent episodes
        assert not trained & heldout_goals(scene)
        saved = load_checkpoint(out / "checkpoint.pt")
        assert [tuple(task) for task in saved["tasks"]] == [(0, g) for g in goals]
        assert tomllib.loads((out / "config.toml").read_text())["goal_relabelling"] == (count == "all")
    # a sampled evaluation of the whole-split run samples its many training goals too, not only the unseen ones
    sampled = tmp_path / "eval-all"
    result = evaluate(
        "zero-shot", out / "checkpoint.pt", tiny_dir, sampled, "--split", "heldout", "--goals-per-scene", "6",
        "--episodes", "1", "--max-steps", "10",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    with open(sampled / "goals.csv") as f:
        evaluated = [(int(g["goal"]), g["training_goal"] == "1") for g in csv.DictReader(f)]
    assert sum(training for _, training in evaluated) == 6 and {g for g, t in evaluated if t} <= split
    unseen = {goal for goal, training in evaluated if not training}
    assert len(unseen) == 6 and unseen <= heldout_goals(scene)


def test_more_goals_than_envs_are_dealt_across_every_scene(tiny_path):
    """With more training goals than envs, the envs dealt the first goals train every scene, not the first
    scenes alone (the thesis preset's 884 goals in 256 envs once left its kitchen and living room untrained)."""
    scene = load_scene(tiny_path)
    tasks = training_tasks(None, [scene, scene, scene], HELDOUT, "all")
    assert sorted(tasks) == sorted((i, g) for i in range(3) for g in training_goals(scene, "all"))
    for envs in (3, 16, 40):
        dealt = deal_tasks(tasks, 0, envs)
        counts = [sum(1 for i, _ in dealt if i == k) for k in range(3)]
        assert max(counts) - min(counts) <= 1, counts
    assert tasks[:15] == [(i, g) for g in scene.training_goals for i in range(3)]  # the stored goals come first


HELDOUT_SET = ("--set", "goal_split=heldout")


@pytest.mark.parametrize(
    ("arguments", "refusal"),
    [
        (("--set", "training_goals_per_scene=5"), 'training_goals_per_scene = 5 needs goal_split = "heldout"'),
        (("--set", "training_goals_per_scene=all"), 'training_goals_per_scene = all needs goal_split = "heldout"'),
        ((*HELDOUT_SET, "--set", "training_goals_per_scene=999"), "goals in the training split of the held-out"),
        ((*HELDOUT_SET, "--set", "training_goals_per_scene=5", "--goals", "tiny_living_room:0"), "both choose"),
    ],
)
def test_more_training_goals_than_the_split_or_the_envs_hold_are_refused_in_one_line(
    tiny_dir, tmp_path, arguments, refusal
):
    out = tmp_path / "run"
    refused = usfnav(
        "train", "--agent", "usf", "--scenes", str(tiny_dir), "--frames", "200", "--out", str(out), *arguments
    )
    assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
    (line,) = refused.stderr.strip().splitlines()
    assert refusal in line
    assert not (out / "checkpoint.pt").exists()


def test_a_run_with_more_goals_than_envs_says_which_share_is_never_trained_on(tiny_dir, tmp_path):
    arguments = ("--set", "goal_split=heldout", "--set", "training_goals_per_scene=12", "--set", "envs_per_worker=8")
    done = usfnav(
        "train", "--agent", "usf", "--scenes", str(tiny_dir), "--frames", "80", "--out", str(tmp_path), *arguments
    )
    assert done.returncode == 0, done.stderr
    assert "warning: 4 of the run's 12 goals get no env, so they are never trained on (1 workers x 8 envs)" in (
        done.stdout + done.stderr
    )


def test_finetuning_a_run_that_keeps_the_split_never_picks_a_heldout_goal(tiny_path):
    scene = load_scene(tiny_path)
    held = heldout_goals(scene)
    training = [(0, g) for g in scene.training_goals]
    for distance in DISTANCES:
        for seed in range(20):
            _, goal, _ = pick_new_goal([scene], training, distance, np.random.default_rng(seed), {(0, g) for g in held})
            assert goal not in held and goal not in scene.training_goals


def _relabelled(agent: str, tiny_path, steps: int = 5, envs: int = 32):
    """A real rollout of `agent` on the tiny scene under the held-out split, and its hindsight copy."""
    import torch

    from common.agents.registry import build_network
    from common.env.vector import VectorNavigationEnv
    from common.training.config import load_config
    from common.training.hindsight import hindsight_goals
    from common.training.rollout import RolloutCollector

    scene = load_scene(tiny_path)
    config = load_config(
        None, {"agent": agent, "history": 2, "t_max": steps, "goal_split": HELDOUT, "goal_relabelling": True}
    )
    torch.manual_seed(0)
    net = build_network(agent, scene.feature_dim, 2, 1)
    env = VectorNavigationEnv([scene], [(0, scene.training_goals[k % 5]) for k in range(envs)], history=2)
    collector = RolloutCollector(env, net, config, torch.device("cpu"), 0, lambda episode: None)
    hindsight = hindsight_goals([scene], config)
    rollouts = [collector.collect() for _ in range(4)]
    return scene, config, net, collector, hindsight, rollouts


def test_relabelled_rewards_are_those_of_the_relabelled_goal(tiny_path):
    """Each relabelled env, replayed in a fresh env whose goal is its relabelled goal from the same start with
    the same actions, gets the rewards and terminals the relabelled copy says, and the goal is never held out."""
    from common.env.vector import VectorNavigationEnv

    scene, _, _, _, hindsight, rollouts = _relabelled("usf", tiny_path)
    held = heldout_goals(scene)
    relabelled = 0
    for rollout in rollouts:
        copy = hindsight.relabel(rollout)
        if copy is None:
            continue
        goals = copy.goals[:, -1]
        relabelled += len(goals)
        assert not set(goals.tolist()) & held and set(goals.tolist()) <= training_split(scene)
        assert (copy.goals == goals[:, None]).all() and copy.frames <= rollout.frames
        replay = VectorNavigationEnv([scene], [(0, int(g)) for g in goals], history=2)
        replay.reset_to(copy.states[0, :, -1])
        for t in range(copy.actions.shape[0]):
            _, rewards, terminated, truncated, _ = replay.step(copy.actions[t])
            np.testing.assert_array_equal(rewards.astype(np.float32), copy.rewards[t])
            np.testing.assert_array_equal(terminated, copy.terminated[t])
            assert not truncated.any() and not copy.truncated[t].any()
        assert copy.terminated[-1].all() and not copy.terminated[:-1].any()
    assert relabelled > 0


def test_relabelling_trains_on_the_reached_goals_and_never_on_a_heldout_one(tiny_dir, tiny_path, tmp_path, monkeypatch):
    """A run with goal_relabelling: every goal its updates were computed for, relabelled or not, lies in the
    training split, and the relabelled copies change the update."""
    from common.training.config import load_config
    from common.training.hindsight import HindsightGoals
    from common.training.hogwild import HogwildTrainer
    from common.training.rollout import compute_update

    used: list[int] = []
    relabel = HindsightGoals.relabel

    def watched(self, rollout):
        used.extend(rollout.goals[:, -1].tolist())
        copy = relabel(self, rollout)
        if copy is not None:
            used.extend(copy.goals[:, -1].tolist())
        return copy

    monkeypatch.setattr(HindsightGoals, "relabel", watched)
    scene = load_scene(tiny_path)
    values = {"agent": "sfdp", "history": 1, "envs_per_worker": 16, "frames": 1200, "goal_split": HELDOUT}
    config = load_config(None, {**values, "goal_relabelling": True})
    HogwildTrainer(config, [scene], [(0, g) for g in scene.training_goals], tmp_path / "run").run()
    assert used and not set(used) & heldout_goals(scene)
    assert set(used) - set(scene.training_goals)  # states reached became goals too
    # the same rollout with and without its relabelled copy
    _, config, net, collector, hindsight, rollouts = _relabelled("sfdp", tiny_path)
    rollout = next(r for r in rollouts if hindsight.relabel(r) is not None)
    plain = compute_update(net, rollout, collector.table, config)
    both = compute_update(net, rollout, collector.table, config, hindsight=hindsight)
    assert plain.frames == both.frames == rollout.frames
    assert any(a is not None and not np.allclose(a.numpy(), b.numpy()) for a, b in zip(plain.grads, both.grads))


def test_goal_relabelling_without_the_heldout_split_is_refused_in_one_line(tiny_dir, tmp_path):
    refused = usfnav(
        "train", "--agent", "usf", "--scenes", str(tiny_dir), "--frames", "200", "--out", str(tmp_path / "run"),
        "--set", "goal_relabelling=true",
    )  # fmt: skip
    assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
    (line,) = refused.stderr.strip().splitlines()
    assert 'goal_relabelling = true needs goal_split = "heldout"' in line


def test_zero_shot_on_the_heldout_split(checkpoint, tiny_dir, tiny_path, tmp_path):
    """Unseen goals are exactly the held-out ones, the random walk acts on the same episodes beside the agent,
    and a run trained without the split is said to be one."""
    scene = load_scene(tiny_path)
    out = tmp_path / "eval"
    result = evaluate(
        "zero-shot", checkpoint, tiny_dir, out, "--split", "heldout", "--episodes", "2", "--max-steps", "30",
        "--batch", "64",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stdout.splitlines() if "trained without the held-out split" in line]
    assert len(warnings) == 1 and "0 of its 5 training goals are held-out goals" in warnings[0]
    with open(out / "goals.csv") as f:
        goals = list(csv.DictReader(f))
    assert {int(g["goal"]) for g in goals if g["training_goal"] == "0"} == heldout_goals(scene)
    assert {int(g["goal"]) for g in goals if g["training_goal"] == "1"} == set(scene.training_goals)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["split"] == "heldout" and summary["split_seed"] == SPLIT_SEED
    assert summary["overall"]["unseen"]["goals"] == len(heldout_goals(scene))
    floor = summary["random_walk"]["overall"]
    assert floor["unseen"]["goals"] == summary["overall"]["unseen"]["goals"]
    assert floor["all"]["episodes"] == summary["overall"]["all"]["episodes"]

    def episodes(folder):
        with open(folder / "episodes.csv") as f:
            return [(r["goal"], r["start"], r["shortest_path"]) for r in csv.DictReader(f)]

    assert episodes(out) == episodes(out / "random")
    table = (out / "table.md").read_text()
    assert "heldout goal split" in table and "held-out-goal split (seed 0)" in table
    assert "| random walk: success, unseen goals |" in table and "| success, unseen goals |" in table


def test_the_default_zero_shot_names_the_thesis_split(checkpoint, tiny_dir, tmp_path):
    out = tmp_path / "eval"
    result = evaluate(
        "zero-shot", checkpoint, tiny_dir, out, "--goals-per-scene", "3", "--episodes", "1", "--max-steps", "30"
    )
    assert result.returncode == 0 and "held-out split" not in result.stdout, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["split"] == "thesis" and summary["split_seed"] is None and "random_walk" in summary


def test_report_on_the_heldout_split_names_it_per_table(checkpoint, tiny_dir, tiny_path, tmp_path):
    out = tmp_path / "report"
    args = ["report", str(checkpoint), "--scenes", str(tiny_dir), "--out", str(out), "--split", "heldout"]
    result = usfnav(*args, "--episodes", "1", "--max-steps", "30", "--finetune-frames", "0")
    assert result.returncode == 0, result.stderr
    text = (out / "report.md").read_text()
    by_agent, by_checkpoint = text.split("## Zero-shot success by agent")[1].split("## Zero-shot success by checkpoint")
    assert by_agent.count("held-out-goal split (seed 0)") == 3 and "heldout goal split" in by_checkpoint
    held = len(heldout_goals(load_scene(tiny_path)))
    agent, floor = (
        json.loads((folder / "summary.json").read_text())
        for folder in (out / checkpoint.parent.name / "zero-shot", out / "random" / "zero-shot")
    )
    for summary in (agent, floor):
        assert summary["split"] == "heldout" and summary["overall"]["unseen"]["goals"] == held
    # unseen goals per scene: the agent's success and SPL beside the random policy's, and whether it beat both
    mine, base = agent["tiny_living_room"]["unseen"], floor["tiny_living_room"]["unseen"]
    row = f"| tiny_living_room | {100 * mine['success_rate']:.1f}% | {mine['spl']:.3f} | "
    assert "| scene | sfdp success | sfdp SPL | random policy success | random policy SPL |" in by_agent
    assert row + f"{100 * base['success_rate']:.1f}% | {base['spl']:.3f} |" in by_agent
    above = mine["success_rate"] > base["success_rate"] and mine["spl"] > base["spl"]
    assert f"- sfdp: {int(above)} of 1 checkpoints above the random policy" in by_agent


def test_a_run_that_keeps_the_split_is_evaluated_on_it_without_a_warning(tiny_dir, tiny_path, tmp_path):
    scene = load_scene(tiny_path)
    goal = min(training_split(scene) - set(scene.training_goals))
    run = tmp_path / "run"
    trained = usfnav(
        "train", "--agent", "sfdp", "--scenes", str(tiny_dir), "--frames", "200", "--out", str(run),
        "--goals", f"{scene.name}:{goal}", "--set", "goal_split=heldout", "--set", "history=1",
        "--set", "envs_per_worker=4",
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    out = tmp_path / "eval"
    result = evaluate(
        "zero-shot", run / "checkpoint.pt", tiny_dir, out, "--split", "heldout", "--episodes", "1",
        "--max-steps", "20",
    )  # fmt: skip
    assert result.returncode == 0 and "trained without the held-out split" not in result.stdout, result.stderr
    with open(out / "goals.csv") as f:
        goals = list(csv.DictReader(f))
    assert [int(g["goal"]) for g in goals if g["training_goal"] == "1"] == [goal]
    assert {int(g["goal"]) for g in goals if g["training_goal"] == "0"} == heldout_goals(scene)


def test_a_run_that_keeps_the_split_refuses_a_phi_pretrained_on_a_heldout_goal(tiny_dir, tiny_path, tmp_path):
    scene = load_scene(tiny_path)
    held = min(heldout_goals(scene))
    pretrained = tmp_path / "pretrained.pt"
    command = ["pretrain", "--scenes", str(tiny_dir), "--out", str(pretrained), "--history", "1", "--steps", "2"]
    goals = ["--goals", f"{scene.name}:{held}"]
    refused = usfnav(*command, *goals, "--goal-split", "heldout")
    assert refused.returncode == 2 and "is a held-out evaluation goal" in refused.stderr, refused.stderr
    assert usfnav(*command, *goals).returncode == 0
    train = ["train", "--agent", "usf-ma", "--scenes", str(tiny_dir), "--frames", "100", "--out", str(tmp_path / "run")]
    train += ["--set", f"pretrained={pretrained}", "--set", "history=1", "--set", "envs_per_worker=4"]
    leaked = usfnav(*train, "--set", "goal_split=heldout")
    assert leaked.returncode == 2 and "Traceback" not in leaked.stderr, leaked.stderr
    (line,) = leaked.stderr.strip().splitlines()
    assert f"(its usfnav pretrain goals): {scene.name}:{held} is a held-out evaluation goal" in line


def test_a_run_trained_without_the_split_cannot_resume_keeping_it(checkpoint, tiny_dir, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(checkpoint.parent, run)
    before = (run / "checkpoint.pt").read_bytes()
    resumed = usfnav(
        "train", "--agent", "sfdp", "--scenes", str(tiny_dir), "--frames", "800", "--out", str(run), "--resume",
        "--set", "goal_split=heldout",
    )  # fmt: skip
    assert resumed.returncode == 2 and "trained without the held-out goal split" in resumed.stderr, resumed.stderr
    assert "Traceback" not in resumed.stderr and (run / "checkpoint.pt").read_bytes() == before


def test_a_killed_finetune_keeps_the_trials_it_finished(checkpoint, tiny_dir, tmp_path, processes):
    """SIGKILL during the second trial: the rerun collects the first, runs the second again, and a rerun with
    other settings collects nothing."""
    import signal

    from tests.service import wait_for

    out = tmp_path / "tune"
    options = ["--trials", "2", "--distances", "1", "--set", "envs_per_worker=4", "--set", "workers=1"]
    command = ["eval", "finetune", "--checkpoint", str(checkpoint), "--scenes", str(tiny_dir), "--out", str(out)]
    first = processes.start("finetune", *command, "--frames", "3000", *options)
    runs = out / "runs"
    wait_for(lambda: (runs / "trial1-d1").is_dir() or first.poll() is not None, 30, "the second trial to start")
    first.send_signal(signal.SIGKILL)
    first.wait()
    assert first.returncode == -signal.SIGKILL, first.log_path.read_text()
    assert not (out / CURVES).exists() and not (runs / "trial1-d1" / "trial.json").exists()
    finished = json.loads((runs / "trial0-d1" / "trial.json").read_text())["curve"]

    again = evaluate("finetune", checkpoint, tiny_dir, out, "--frames", "3000", *options)
    assert again.returncode == 0, again.stderr
    assert (again.stdout + again.stderr).count("collecting the trial that finished") == 1
    with gzip.open(out / CURVES, "rt") as f:
        rows = list(csv.DictReader(f))
    assert [[int(r["frames"]), int(r["length"]), int(r["shortest"])] for r in rows if r["trial"] == "0"] == finished
    assert {r["trial"] for r in rows} == {"0", "1"}

    other = evaluate("finetune", checkpoint, tiny_dir, out, "--frames", "2000", *options)
    assert other.returncode == 0, other.stderr
    assert "collecting the trial" not in other.stdout + other.stderr
    with gzip.open(out / CURVES, "rt") as f:
        assert max(int(r["frames"]) for r in csv.DictReader(f)) <= 2000 + 4 * 5  # one more step of 4 envs at most
