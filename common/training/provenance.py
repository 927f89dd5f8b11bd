"""What made a run: the code, the libraries, the machine, the resolved device and number format, the seed and
the scenes' contents. summary.json and every checkpoint carry it, so a figure can be traced to its run."""

from __future__ import annotations

import functools
import importlib.metadata
import platform
import socket
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from common.run_folder import utc_now
from common.scenes.format import Scene
from common.training.precision import fast_bf16, uses_bf16

# the distributions whose versions decide what a run computes, by their names on PyPI
LIBRARIES = ("torch", "numpy", "eclipse-zenoh", "rerun-sdk", "mujoco", "gymnasium", "h5py", "pydantic")
REPOSITORY = Path(__file__).resolve().parents[2]


@functools.cache
def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str:
    command = ["git", "-C", str(REPOSITORY), *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=10, check=True).stdout.strip()


@functools.cache  # what cannot change while a process runs is read once, not once per trainer
def git_commit() -> dict[str, Any] | None:
    """The commit this code was run from, and whether tracked files had changes; None outside a git checkout."""
    if not (REPOSITORY / ".git").exists():
        return None
    try:
        return {
            "commit": _git("rev-parse", "HEAD"),
            "dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        }
    except (OSError, subprocess.SubprocessError):
        return None


@functools.cache
def cpu_model() -> str:
    """/proc/cpuinfo's model name where there is one (Linux), else what the platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(seed: int, precision: str, device: torch.device, scenes: Sequence[Scene]) -> dict[str, Any]:
    """Everything above for a run about to start (`ended` and `stopped` are the trainer's to add)."""
    return {
        "usfnav": _version("usfnav"),
        "git": git_commit(),
        "python": platform.python_version(),
        "libraries": {name: _version(name) for name in LIBRARIES},
        "host": socket.gethostname(),
        "cpu": cpu_model(),
        "cpu_bf16_units": fast_bf16(torch.device("cpu")),
        "device": str(device),
        "precision": "bf16" if uses_bf16(precision, device) else "fp32",
        "seed": seed,
        "argv": sys.argv,
        "scenes": [{"name": s.name, "content_hash": s.content_hash, "states": s.num_states} for s in scenes],
        "started": utc_now(),
    }
