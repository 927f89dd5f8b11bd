"""Checkpoints a user can trust: every command that reads one refuses a broken or hostile file in one line,
before it trains or evaluates anything; a run keeps its latest and its best, and says what it resumed."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time

import pytest
import torch

from common.addresses import free_endpoint
from common.dashboard.plot import metrics_rows
from common.training.checkpoint import load_training_checkpoint
from tests.service import usfnav, usfnav_at_once, wait_for

SMALL = ["--set", "history=1", "--set", "envs_per_worker=4", "--set", "dashboard=false"]


@pytest.fixture(scope="module")
def trained(tiny_dir, tmp_path_factory):
    run = tmp_path_factory.mktemp("trained") / "run"
    result = usfnav(
        "train", "--agent", "zhu", "--scenes", str(tiny_dir), "--frames", "600", "--out", str(run), *SMALL, expected=20
    )
    assert result.returncode == 0, result.stderr
    return run


class Exploit:
    """A pickle that runs a command when it is unpickled without restrictions."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (subprocess.call, (["touch", str(self.marker)],))


def broken_checkpoints(trained, folder):
    """Each broken checkpoint in its own run folder (beside a copy of the run's config.toml), and the marker
    file the malicious one would create."""
    state = torch.load(trained / "checkpoint.pt", weights_only=True)
    marker = folder / "the pickle ran"
    without_scenes = {k: v for k, v in state.items() if k != "scenes"}
    nan = {**state, "model": {k: torch.full_like(v, float("nan")) for k, v in state["model"].items()}}
    hostile = {**state, "beta": Exploit(marker)}
    runs = {}
    for name, content in (("no-scenes", without_scenes), ("nan", nan), ("pickle", hostile)):
        run = folder / name
        run.mkdir()
        shutil.copy(trained / "config.toml", run)
        torch.save(content, run / "checkpoint.pt")
        runs[name] = run
    return runs, marker


def commands(checkpoint, run, scenes, out):
    """Every command that reads a checkpoint, on `checkpoint` (inside its run folder `run`)."""
    return {
        "train --resume": ["train", "--agent", "zhu", "--scenes", scenes, "--out", str(run), "--resume"],
        "learner --resume": [
            *("learner", "--scenes", scenes, "--out", str(run), "--resume", "--listen", free_endpoint()),
        ],
        "eval zero-shot": ["eval", "zero-shot", "--checkpoint", str(checkpoint), "--scenes", scenes, "--out", out],
        "eval finetune": [
            *("eval", "finetune", "--checkpoint", str(checkpoint), "--scenes", scenes, "--out", out),
            *("--frames", "100", "--trials", "1"),
        ],
        "report": ["report", str(checkpoint), "--scenes", scenes, "--out", out],
    }


def test_every_command_refuses_a_broken_checkpoint_in_one_line_and_runs_nothing(trained, tiny_dir, tmp_path):
    runs, marker = broken_checkpoints(trained, tmp_path)
    expected = {"no-scenes": "lacks scenes", "nan": "NaN or infinity", "pickle": "not a usfnav checkpoint"}
    for kind, run in runs.items():
        before = (run / "checkpoint.pt").read_bytes()
        results = usfnav_at_once(commands(run / "checkpoint.pt", run, str(tiny_dir), str(tmp_path / f"{kind}-out")), 15)
        for name, result in results.items():
            lines = result.stderr.strip().splitlines()
            assert result.returncode == 2 and len(lines) == 1 and expected[kind] in lines[0], (kind, name, lines)
        assert not any((tmp_path / f"{kind}-out").rglob("*.csv")), f"{kind}: something was evaluated"
        assert (run / "checkpoint.pt").read_bytes() == before and not (run / "summary.json").exists(), kind
    assert not marker.exists(), "the malicious pickle ran"


def test_a_run_keeps_its_latest_best_and_every_nth_checkpoint_and_names_what_it_resumed(trained, tiny_dir, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    first = torch.load(run / "checkpoint.pt", weights_only=True)
    keep = ["--set", "keep_checkpoints_every=1", "--set", "target_min_episodes=1"]
    again = usfnav(
        "train", "--agent", "zhu", "--scenes", str(tiny_dir), "--frames", "3000", "--out", str(run), "--resume",
        *SMALL, *keep, expected=20,
    )  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert f"resumed from {run / 'checkpoint.pt'} (zhu, {first['frames']:,} frames" in again.stdout
    summary = json.loads((run / "summary.json").read_text())
    latest = load_training_checkpoint(run / "checkpoint.pt")
    assert (run / f"checkpoint-{summary['frames']}.pt").is_file()  # every checkpoint kept, the final one too
    assert summary["stopped"] == "frames" and latest.state["frames"] == summary["frames"]
    if all(task["episodes"] >= 1 for task in summary["tasks"]):  # the best is chosen once every goal has episodes
        best = load_training_checkpoint(summary["best_checkpoint"])
        assert best.state["best_ratio"] == summary["best_worst_ratio"] >= 1
    reshaped = usfnav(
        "train", "--agent", "zhu", "--scenes", str(tiny_dir), "--out", str(run), "--resume", "--set", "history=2",
        expected=5,
    )  # fmt: skip
    assert reshaped.returncode == 2 and "changes the network's shape (history 1 -> 2)" in reshaped.stderr


def test_a_run_killed_past_its_checkpoint_resumes_with_its_curves_logged_once_and_its_whole_wall_time(
    trained, tiny_dir, tmp_path, processes
):
    """SIGKILL after the run logged frames its checkpoint lacks: --resume drops those rows from metrics.jsonl (the
    resumed run trains and logs those frames again), and summary.json's run_wall_seconds adds the time the
    checkpoint had trained to the resumed segment's."""
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    first = torch.load(run / "checkpoint.pt", weights_only=True)
    checkpointed = first["frames"]
    assert first["wall_seconds"] >= json.loads((run / "summary.json").read_text())["wall_seconds"] > 0
    options = ["--agent", "zhu", "--scenes", str(tiny_dir), "--out", str(run), "--resume", *SMALL]
    killed = processes.start("killed", "train", *options, "--frames", "1000000", "--set", "checkpoint_seconds=3600")
    wait_for(
        lambda: any(r.get("frames", 0) > checkpointed + 400 for r in metrics_rows(run)) or killed.poll() is not None,
        10,
        "rows past the checkpoint",
    )
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    assert killed.returncode == -signal.SIGKILL, killed.log_path.read_text()
    assert torch.load(run / "checkpoint.pt", weights_only=True)["frames"] == checkpointed

    resumed_at = time.time()
    again = usfnav("train", *options, "--frames", str(checkpointed + 1000), expected=20)
    assert again.returncode == 0, again.stderr
    assert "rows logged after this checkpoint" in again.stdout
    rows = metrics_rows(run)
    assert not [r for r in rows if r["wall"] < resumed_at and r.get("frames", 0) > checkpointed]
    assert max(r["frames"] for r in rows) > checkpointed  # the resumed run logged those frames once
    summary = json.loads((run / "summary.json").read_text())
    assert summary["resumed_at_frames"] == checkpointed
    assert f"({summary['frames'] - checkpointed:,} since --resume at {checkpointed:,})" in again.stdout
    assert summary["run_wall_seconds"] == pytest.approx(first["wall_seconds"] + summary["wall_seconds"])
    assert torch.load(run / "checkpoint.pt", weights_only=True)["wall_seconds"] >= summary["run_wall_seconds"]
