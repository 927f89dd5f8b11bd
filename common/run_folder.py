"""A run folder: the name of every file a run writes, how each is written, and the names derived from it.

`usfnav train`, `learner` and `launch` write the same layout, so every tool that reads a run (resume,
report, dashboard, plot) finds its files here. A leaf module: it imports nothing of the project.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

CONFIG = "config.toml"  # the run's hyperparameters, as it ran
CHECKPOINT = "checkpoint.pt"  # the latest weights, optimiser statistics, counters (common/training/checkpoint.py)
BEST_CHECKPOINT = "checkpoint-best.pt"  # the checkpoint whose worst goal's length ratio was the lowest
CONSOLE_LOG = "console.log"  # the run's log lines, as the console showed them
SUMMARY = "summary.json"  # written when the run ends
LEARNER_READY = "learner.json"  # a distributed learner's endpoints, run name and incarnation, once it listens
METRICS = "metrics.jsonl"  # every scalar and finished episode, one JSON object a line
DASHBOARD_SERVER = "dashboard.json"  # where a live run's rerun server is, for `usfnav dashboard`
RECORDING = "dashboard.rrd"  # the rerun recording; each --resume adds dashboard-<k>.rrd
VERSIONS = "versions.json"  # a distributed learner's reserved policy versions, so a resumed one never repeats one


@dataclasses.dataclass(frozen=True)
class RunFolder:
    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    @property
    def config(self) -> Path:
        return self.path / CONFIG

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINT

    @property
    def best_checkpoint(self) -> Path:
        return self.path / BEST_CHECKPOINT

    def numbered_checkpoint(self, frames: int) -> Path:
        """A checkpoint kept by keep_checkpoints_every, named by the frames it had trained on."""
        return self.path / f"checkpoint-{frames}.pt"

    @property
    def console_log(self) -> Path:
        return self.path / CONSOLE_LOG

    @property
    def summary(self) -> Path:
        return self.path / SUMMARY

    @property
    def learner_ready(self) -> Path:
        return self.path / LEARNER_READY

    @property
    def metrics(self) -> Path:
        return self.path / METRICS

    @property
    def versions(self) -> Path:
        return self.path / VERSIONS

    @property
    def dashboard_server(self) -> Path:
        return self.path / DASHBOARD_SERVER

    def recordings(self) -> list[Path]:
        """The run's recordings: dashboard.rrd, then one more per --resume."""
        return sorted(self.path.glob("dashboard*.rrd"), key=lambda p: (len(p.name), p.name))

    def drop_metrics_after(self, frames: int) -> int:
        """On --resume from a checkpoint at `frames`: metrics.jsonl loses the rows logged after that checkpoint
        was saved (and a line a crash cut short), since the resumed run trains those frames again and would log
        them twice; TensorBoard's SummaryWriter(purge_step=...) does the same. Returns how many rows went."""
        if not self.metrics.is_file():
            return 0
        dropped = 0

        def keep_rows_to_frames(partial: Path) -> None:
            nonlocal dropped
            with self.metrics.open("rb") as rows, partial.open("wb") as kept:
                for line in rows:
                    try:
                        row = json.loads(line)
                    except ValueError:
                        dropped += 1
                        continue
                    if row.get("frames", 0) > frames:
                        dropped += 1
                    else:
                        kept.write(line if line.endswith(b"\n") else line + b"\n")

        atomic_write(self.metrics, keep_rows_to_frames)
        return dropped

    def new_recording(self) -> Path:
        """The next recording file: dashboard.rrd, else the first free dashboard-<k>.rrd."""
        path, k = self.path / RECORDING, 1
        while path.exists():
            path, k = self.path / f"dashboard-{k}.rrd", k + 1
        return path

    @property
    def default_run_name(self) -> str:
        """The folder's name, made into a valid key chunk: runs in different folders get different keys."""
        return re.sub(r"[^A-Za-z0-9_.-]", "-", self.path.resolve().name)[:64] or "run"

    def recording_id(self, run: str) -> str:
        """The same for every process of a run, and across --resume; different for runs in other folders."""
        return f"{run}-{hashlib.sha1(str(self.path.resolve()).encode()).hexdigest()[:8]}"


def utc_now() -> str:
    """The time stamps a run folder's files carry: UTC, to the second, ISO 8601."""
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def atomic_write(path: str | Path, write: Callable[[Path], Any]) -> Path:
    """`write(partial)` fills PATH.partial, which then replaces PATH in one rename: a crash mid-write leaves
    the previous file (or none) under the real name, never half of one. A failed write leaves no partial.

    A power loss too: the partial's bytes reach the disk before the rename (else the file system may write the
    rename first, and a power cut leaves an empty or short file under the real name), and the folder's entry
    after it (else the rename itself may be lost). Two fsyncs per file are cheap for what is written this way,
    checkpoints minutes apart and small JSON files, never a message."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    try:
        write(partial)
        _fsync(partial)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    _fsync(path.parent)
    return path


def _fsync(path: Path) -> None:
    """Flush a file's data, or a folder's entries, to the disk (a folder opens read-only, as a file can)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_text_atomically(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda partial: partial.write_text(text))


def write_json_atomically(path: str | Path, value: Any) -> Path:
    return write_text_atomically(path, json.dumps(value, indent=2))
