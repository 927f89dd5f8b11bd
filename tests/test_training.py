"""`usfnav train`: a real run writes its config, checkpoints and summary, resumes, and learns."""

from __future__ import annotations

import json
import os
import subprocess
import tomllib
from pathlib import Path

import pytest
import torch

from bench.learning_budgets import CHECKS
from common.agents.registry import AGENT_NAMES, AGENTS
from common.dashboard.plot import episode_rows
from common.env.curriculum import FIRST_RADIUS, RADIUS_STEP
from common.scenes.format import load_scene
from common.training.config import load_config, parse_overrides, saved_config
from tests.service import USFNAV, safety, usfnav

FAST = ["--set", "history=1", "--set", "workers=2", "--set", "envs_per_worker=4", "--set", "status_seconds=0.5"]


def test_set_overrides_take_the_type_of_their_key():
    """`--set` values become the key's type, also for keys whose default is None."""
    config = load_config(None, parse_overrides(["max_updates_in_flight=3", "value_coef=0.5", "lr=0.003"]))
    assert (config.max_updates_in_flight, config.value_coef, config.lr) == (3, 0.5, 0.003)
    assert type(config.max_updates_in_flight) is int
    assert config.updates_in_flight("gradients") == config.updates_in_flight("rollouts") == 3
    defaults = load_config()
    assert (defaults.updates_in_flight("gradients"), defaults.updates_in_flight("rollouts")) == (1, 2)


def test_the_defaults_depart_from_the_thesis_where_measured_and_the_reference_presets_do_not():
    """By default the time-limit cut is a truncation (gymnasium's convention), episodes start on a curriculum
    and lr anneals over 30 M frames (docs/agents.md, "The defaults"); the presets that reproduce the thesis
    keep its terminal cut, starts anywhere and the reference's 10 M-frame schedule. A config saved before
    the curriculum existed is read without it, as it trained."""
    defaults = load_config()
    assert not defaults.time_limit_terminal and defaults.start_curriculum
    assert defaults.lr_anneal_frames == defaults.frames == 30_000_000
    configs = Path(__file__).resolve().parent.parent / "deploy" / "configs"
    for preset in ("reference.toml", "thesis-reproduction.toml"):
        config = load_config(configs / preset)
        assert config.time_limit_terminal and not config.start_curriculum, preset
        assert config.lr_anneal_frames == 10_000_000, preset
    older = tomllib.loads(defaults.to_toml())  # a run folder's config.toml
    del older["start_curriculum"]
    assert not saved_config(older).start_curriculum


def test_train_writes_config_checkpoint_and_summary_then_resumes(tiny_dir, tmp_path):
    run = tmp_path / "run"
    first = usfnav("train", "--agent", "vusfa", "--scenes", str(tiny_dir), "--frames", "1500", "--out", str(run), *FAST)
    assert first.returncode == 0, first.stderr
    assert "frames/s" in first.stdout and "beta" in first.stdout  # status lines, with vusfa's beta
    config = load_config(run / "config.toml")
    assert config.agent == "vusfa" and config.history == 1 and config.frames == 1500
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=True)
    assert checkpoint["frames"] >= 1500 and checkpoint["updates"] > 0 and checkpoint["beta"] >= 0.0
    assert "square_avg" in checkpoint["optimizer"] and checkpoint["config"]["agent"] == "vusfa"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["agent"] == "vusfa" and summary["frames"] == checkpoint["frames"]
    assert {"frames_per_second", "updates", "wall_seconds", "tasks"} <= set(summary)
    goals = load_scene(next(tiny_dir.glob("*.h5"))).training_goals
    assert [t["goal"] for t in summary["tasks"]] == list(goals)
    assert all(
        {"mean_length_last_100", "mean_shortest_last_100", "mean_reward_last_100", "mean_max_value_last_100"} <= set(t)
        for t in summary["tasks"]
    )

    again = usfnav(
        "train", "--agent", "vusfa", "--scenes", str(tiny_dir), "--frames", "3000", "--out", str(run), "--resume", *FAST
    )
    assert again.returncode == 0, again.stderr
    resumed = torch.load(run / "checkpoint.pt", weights_only=True)
    assert resumed["frames"] >= 3000 and resumed["updates"] > checkpoint["updates"]
    assert resumed["frames"] - checkpoint["frames"] < 3000  # continued, not restarted


def test_goals_on_the_command_line_and_bad_input(tiny_dir, tmp_path):
    bad = usfnav("train", "--agent", "zhu", "--scenes", str(tiny_dir), "--goals", "kitchen:3", "--out", str(tmp_path))
    assert bad.returncode == 2 and "SCENE:STATE" in bad.stderr and "Traceback" not in bad.stderr
    unknown = usfnav(
        "train", "--agent", "zhu", "--scenes", str(tiny_dir), "--set", "learning_rate=1", "--out", str(tmp_path)
    )
    assert unknown.returncode == 2 and "unknown config keys: learning_rate" in unknown.stderr
    # short episodes cut by truncation exercise the bootstrap from the state an episode stopped in
    ok = usfnav(
        "train",
        "--agent",
        "sfdp",
        "--scenes",
        str(tiny_dir),
        "--goals",
        "tiny_living_room:3",
        "--frames",
        "600",
        "--out",
        str(tmp_path / "one"),
        "--set",
        "max_episode_steps=8",
        "--set",
        "time_limit_terminal=false",
        *FAST,
    )
    assert ok.returncode == 0, ok.stderr
    assert [t["goal"] for t in json.loads((tmp_path / "one" / "summary.json").read_text())["tasks"]] == [3]


def pretrain(scene_dir, out, steps: int, *options: str, expected: float = 20):
    """`usfnav pretrain` at history 1, the learning tests' history."""
    command = ["pretrain", "--scenes", str(scene_dir), "--out", str(out), "--history", "1", "--steps", str(steps)]
    return usfnav(*command, *options, expected=expected)


def train_side_by_side(runs: dict[str, list[str]], out, ratio: float, expected: float) -> dict[str, dict]:
    """Each `usfnav train` command of `runs` (name -> arguments, a frame budget among them) at once, one thread
    each; each must end with the mean length over the last 100 episodes of every training goal within `ratio`
    of the shortest path. Returns each summary.json."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    processes: dict[str, subprocess.Popen] = {}
    try:
        for name, args in runs.items():
            (out / name).mkdir(parents=True)
            with open(out / name / "train.log", "w") as log:
                processes[name] = subprocess.Popen([*USFNAV, *args], stdout=log, stderr=subprocess.STDOUT, env=env)
        for name, process in processes.items():
            log = (out / name / "train.log").read_text
            assert process.wait(timeout=safety(expected)) == 0, log()[-3000:]  # the caller's `expected`
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
                process.wait()
    summaries = {name: json.loads((out / name / "run" / "summary.json").read_text()) for name in runs}
    for name, summary in summaries.items():
        print(
            name,
            f"{summary['frames']:,} frames in {summary['wall_seconds']:.0f} s;",
            ", ".join(f"{t['mean_length_last_100']:.1f}/{t['mean_shortest_last_100']:.1f}" for t in summary["tasks"]),
        )
        for task in summary["tasks"]:
            assert task["episodes"] >= 100, (name, task)
            assert task["mean_length_last_100"] <= ratio * task["mean_shortest_last_100"], (name, task)
        assert summary["reached_target"], name
    return summaries


# A random policy needs about 25x the shortest path on the tiny scene. sfdp and vusfa with every default but
# history 1 and the start curriculum (off, as the budgets were measured) reach 3x within their frame budgets
# (bench/learning_budgets.py; the seeds measured, their frames and the margin are in docs/benchmarks.md).
# Each run is deterministic: one worker and a fixed seed end on the same update each time on one machine; the
# budgets cover the seeds' spread in float32 and bfloat16, for machines that round differently. The 1.5x
# claims with every default (history 4) are bench/time_to_learn.py's, in docs/agents.md.
@pytest.mark.learning
def test_sfdp_and_vusfa_reach_three_times_the_shortest_path_within_their_frame_budgets(tiny_dir, tmp_path):
    checks = [CHECKS["train-sfdp"], CHECKS["train-vusfa"]]
    runs = {check.name: check.command(tiny_dir, tmp_path / check.name / "run", seed=0) for check in checks}
    train_side_by_side(runs, tmp_path, ratio=3.0, expected=300)  # about 2 to 5 minutes side by side


def test_a_one_worker_run_with_a_fixed_seed_repeats_update_for_update(tiny_dir, tmp_path):
    """What makes the in-process learning test's frame budget mean the same on every machine: the seed fixes the
    initial weights, the starts and the sampled actions, and the stopping rule is checked after each update."""
    runs = []
    for name in ("first", "again"):
        run = tmp_path / name
        done = usfnav(
            "train", "--agent", "vusfa", "--scenes", str(tiny_dir), "--frames", "5000", "--out", str(run),
            "--set", "history=1", "--set", "envs_per_worker=64", "--set", "status_seconds=60", "--set", "seed=3",
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        runs.append((torch.load(run / "checkpoint.pt", weights_only=True), episode_rows(run)))
    (first, first_episodes), (again, again_episodes) = runs
    assert first["frames"] == again["frames"] == 5120 and first["updates"] == again["updates"] == 16
    assert all(torch.equal(first["model"][k], again["model"][k]) for k in first["model"])
    assert first["beta"] == again["beta"]
    key = ("frames", "goal", "length", "reward")
    episodes = [
        [tuple(e[k] for k in key) for e in rows if e["kind"] == "episode"] for rows in (first_episodes, again_episodes)
    ]
    assert episodes[0] and episodes[0] == episodes[1]
    other = usfnav(
        "train", "--agent", "vusfa", "--scenes", str(tiny_dir), "--frames", "5000", "--out", str(tmp_path / "other"),
        "--set", "history=1", "--set", "envs_per_worker=64", "--set", "status_seconds=60", "--set", "seed=4",
    )  # fmt: skip
    assert other.returncode == 0, other.stderr
    different = torch.load(tmp_path / "other" / "checkpoint.pt", weights_only=True)
    assert not all(torch.equal(first["model"][k], different["model"][k]) for k in first["model"])


# usf-ma is the agent of Ma et al. that the thesis could not train (section 6.1.3, Fig. 6.7); here too its
# policy collapses within 100k frames (docs/agents.md), so reaching 1.5x would be news: strict xfail.
NOT_CONVERGING = pytest.mark.xfail(
    strict=True, raises=AssertionError, reason="thesis 6.1.3: A3C with A_psi alone does not converge"
)
# The settings every agent's 1.5x run in docs/agents.md ("Learning on the tiny preset") was measured with,
# before standardized inputs became the default: history 1, one worker of 128 batched envs, the stored
# features, lr 0.002 (vusfa 0.0015). The slowest of those runs took 641,440 frames (zhu-cnn); each agent gets
# 3 million, about 4.7 times that (one run each, not a distribution over seeds: these stay out of CI).
SLOW_BUDGET = 3_000_000


@pytest.mark.slow
@pytest.mark.parametrize("agent", [pytest.param(a, marks=NOT_CONVERGING) if a == "usf-ma" else a for a in AGENT_NAMES])
def test_agent_reaches_one_and_a_half_times_the_shortest_path(agent, tiny_dir, tmp_path):
    settings = [
        "history=1", "envs_per_worker=128", "standardize_inputs=false", f"lr={0.0015 if agent == 'vusfa' else 0.002}",
        "target_ratio=1.5", "status_seconds=30", "dashboard=false",
    ]  # fmt: skip
    if AGENTS[agent].pretrained:  # docs/agents.md: losses at 0.001 to 0.04 by 300 steps
        pretrained = tmp_path / "pretrained.pt"
        assert pretrain(tiny_dir, pretrained, 300, expected=600).returncode == 0
        settings.append(f"pretrained={pretrained}")
    args = ["train", "--agent", agent, "--scenes", str(tiny_dir), "--frames", str(SLOW_BUDGET)]
    args += ["--out", str(tmp_path / agent / "run"), *(arg for item in settings for arg in ("--set", item))]
    train_side_by_side({agent: args}, tmp_path, ratio=1.5, expected=1800)  # up to half an hour each


def test_pretraining_feeds_usf_ma_and_usf_hybrid(tiny_dir, tmp_path):
    pretrained = tmp_path / "pretrained.pt"
    result = pretrain(tiny_dir, pretrained, 40, "--batch", "16")
    assert result.returncode == 0, result.stderr
    assert "pretraining phi and omega" in result.stderr  # progress bar
    saved = torch.load(pretrained, weights_only=True)
    assert saved["transitions"] > 0 and saved["history"] == 1
    for key in ("reconstruction", "inverse_dynamics", "reward"):
        assert saved["final_losses"][key] < saved["first_losses"][key], key  # it learned something
    for agent in ("usf-ma", "usf-hybrid"):
        run = tmp_path / agent
        trained = usfnav(
            "train",
            "--agent",
            agent,
            "--scenes",
            str(tiny_dir),
            "--frames",
            "200",
            "--out",
            str(run),
            "--set",
            f"pretrained={pretrained}",
            *FAST,
        )
        assert trained.returncode == 0, trained.stderr
        state = torch.load(run / "checkpoint.pt", weights_only=True)
        # phi is frozen: the autoencoder's weights are exactly the pre-trained ones
        for key, value in saved["autoencoder"].items():
            torch.testing.assert_close(state["model"][f"autoencoder.{key}"], value, rtol=0, atol=0)
        assert any(
            not torch.equal(state["model"][f"omega_net.{k}"], v) for k, v in saved["omega"].items()
        )  # omega keeps learning
    missing = usfnav(
        "train", "--agent", "usf-ma", "--scenes", str(tiny_dir), "--frames", "100", "--out", str(tmp_path / "x"), *FAST
    )
    assert missing.returncode == 2 and "usfnav pretrain" in missing.stderr


def test_standardized_inputs_are_what_every_role_feeds_the_network(tiny_path):
    """With `standardize_inputs`, the trainer, actor, learner and evaluator (all through build_agent) see each
    feature dimension at mean 0 and sd 1 over the scene's states; without it, the stored features as they are."""
    from common.training.state import build_agent

    scene = load_scene(tiny_path)
    raw = scene.features[:, 0, :]
    _, tables = build_agent(load_config(None, {"agent": "zhu", "history": 1, "standardize_inputs": False}), [scene])
    assert tables is None
    _, (table,) = build_agent(load_config(None, {"agent": "zhu", "history": 1}), [scene])  # the default
    assert abs(table.mean(axis=0)).max() < 1e-4
    assert abs(table.std(axis=0)[raw.std(axis=0) > 1e-3] - 1).max() < 1e-3
    _, (cnn_table,) = build_agent(load_config(None, {"agent": "zhu-cnn"}), [scene])
    assert cnn_table.shape == (len(raw), 110 * 110) and abs(cnn_table.mean(axis=0)).max() < 1e-4


def test_runs_saved_before_inputs_were_standardized_by_default_still_read_the_stored_features(tiny_dir, tmp_path):
    """A checkpoint or run folder written before `standardize_inputs` existed (and was on by default) trained
    on the stored features: evaluating it, or resuming it, must not standardize them."""
    from common.evaluation.zero_shot import load_policy
    from common.training.config import run_config

    run = tmp_path / "run"
    done = usfnav(
        "train", "--agent", "zhu", "--scenes", str(tiny_dir), "--frames", "600", "--out", str(run), *FAST,
        "--set", "standardize_inputs=false",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=True)
    del checkpoint["config"]["standardize_inputs"]  # as an older version saved it
    torch.save(checkpoint, run / "checkpoint.pt")
    config_toml = run / "config.toml"
    config_toml.write_text("".join(line for line in config_toml.open() if not line.startswith("standardize_inputs")))

    scenes = [load_scene(path) for path in sorted(tiny_dir.glob("*.h5"))]
    _, _, tables = load_policy(run / "checkpoint.pt", scenes, greedy=True, seed=0)
    assert tables is None  # the stored features, as it was trained
    assert not run_config(None, run, resume=True, overrides={}).standardize_inputs
    assert load_config(config_toml).standardize_inputs  # a config file a user writes gets today's default


def resumed_past_the_curriculum(run, tiny_dir, settings: list[str], frames: int, goals: set[int]) -> list[dict]:
    """`run` resumed to `frames` as if the start curriculum of `goals` had widened past their farthest starts
    before it stopped; the episodes logged after the resume."""
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=True)
    checkpoint["curriculum"] = [[s, g, 1000 if g in goals else r] for s, g, r in checkpoint["curriculum"]]
    torch.save(checkpoint, run / "checkpoint.pt")
    logged = len(episode_rows(run))
    resumed = usfnav(
        "train", "--agent", "zhu", "--scenes", str(tiny_dir), "--frames", str(frames), "--out", str(run), "--resume",
        *settings,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    return [row for row in episode_rows(run)[logged:] if row["kind"] == "episode"]


def test_a_start_curriculum_is_logged_but_not_counted_toward_the_target(tiny_dir, tmp_path):
    run = tmp_path / "run"
    # one worker, so that the run repeats: no goal gets past its curriculum in these frames (none did in 20,000)
    settings = [*FAST, "--set", "workers=1", "--set", "start_curriculum=true", "--set", "max_episode_steps=200"]
    done = usfnav(
        "train", "--agent", "zhu", "--scenes", str(tiny_dir), "--frames", "6000", "--out", str(run), *settings
    )
    assert done.returncode == 0, done.stderr
    assert "goals past the curriculum 0/5" in done.stdout
    episodes = [row for row in episode_rows(run) if row["kind"] == "episode"]
    assert episodes and all(e["curriculum"] for e in episodes)
    assert max(e["shortest"] for e in episodes) <= FIRST_RADIUS + RADIUS_STEP
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["tasks"]) == 5 and all(t["episodes"] == 0 for t in summary["tasks"])  # none counted
    # once the first goal's radius is past its farthest start, its episodes are the run's own, and only they
    # count; the other goals' stay marked
    first = summary["tasks"][0]["goal"]
    after = resumed_past_the_curriculum(run, tiny_dir, settings, 12000, goals={first})
    own = [e for e in after if not e["curriculum"]]
    assert own and {e["goal"] for e in own} == {first} and any(e["curriculum"] for e in after)
    tasks = {t["goal"]: t for t in json.loads((run / "summary.json").read_text())["tasks"]}
    assert tasks[first]["episodes"] == len(own[-100:])
    assert tasks[first]["mean_length_last_100"] == pytest.approx(sum(e["length"] for e in own[-100:]) / len(own[-100:]))
    assert all(t["episodes"] == 0 for goal, t in tasks.items() if goal != first)


def test_a_resumed_run_keeps_each_goals_start_curriculum_radius(tiny_dir, tmp_path):
    run = tmp_path / "run"
    settings = [*FAST, "--set", "start_curriculum=true", "--set", "max_episode_steps=200"]
    first = usfnav(
        "train", "--agent", "zhu", "--scenes", str(tiny_dir), "--frames", "3000", "--out", str(run), *settings
    )
    assert first.returncode == 0, first.stderr
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=True)
    saved = {(scene, goal): radius for scene, goal, radius in checkpoint["curriculum"]}
    assert sorted(saved) == sorted((s, g) for s, g in checkpoint["tasks"])
    assert all(radius >= FIRST_RADIUS for radius in saved.values())
    after = resumed_past_the_curriculum(run, tiny_dir, settings, 5000, goals={goal for _, goal in saved})
    assert after and not any(e["curriculum"] for e in after)  # not back at radius 2: the run's own starts
    assert {radius for _, _, radius in torch.load(run / "checkpoint.pt", weights_only=True)["curriculum"]} == {1000}
