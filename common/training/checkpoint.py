"""Checkpoints: weights, optimiser statistics, beta, counters, config and provenance, written atomically, and
the one loader that every command reading a training checkpoint goes through (`train --resume`,
`learner --resume`, `eval zero-shot`, `eval finetune`, `report`).

They hold tensors and plain Python values only, so ``torch.load(path, weights_only=True)`` reads them.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from common.logs import reason, shown
from common.run_folder import atomic_write
from common.scenes.format import Scene
from common.training.config import TrainConfig, saved_config

FORMAT = 1


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """A crash mid-write leaves the previous checkpoint intact. A failed write (a full disk) is an OSError,
    whichever layer noticed it: torch.save's zip writer reports one as a RuntimeError."""

    def write(partial: Path) -> None:
        try:
            torch.save({"format": FORMAT, **state}, partial)
        except RuntimeError as exc:
            raise OSError(f"{partial.name}: {reason(exc)}") from None

    return atomic_write(path, write)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Any file `save_checkpoint` wrote (a training checkpoint, or `usfnav pretrain`'s output), format checked."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no checkpoint at {path}")
    try:
        with warnings.catch_warnings():  # torch warns in many lines before it refuses a pickle of other objects
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path} is not a usfnav checkpoint ({reason(exc)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path} is not a usfnav checkpoint of format {FORMAT}")
    return state


@dataclasses.dataclass(frozen=True)
class TrainingCheckpoint:
    """A training checkpoint that checked out: its raw state, and its config as a validated TrainConfig."""

    path: Path
    state: dict[str, Any]
    config: TrainConfig

    @property
    def tasks(self) -> list[tuple[int, int]]:
        return [(scene, goal) for scene, goal in self.state["tasks"]]

    def describe(self) -> str:
        """One line for logs: which checkpoint, how far its run had come."""
        state = self.state
        return (
            f"{self.path} ({state['agent']}, {state['frames']:,} frames, {state['updates']:,} updates, version "
            f"{state.get('version', state['updates'])})"
        )


def _is_count(value: Any) -> bool:
    return type(value) is int and value >= 0


def _broken_tensor(tensors: dict[str, Any]) -> str | None:
    """The name of the first entry that is no tensor or holds NaN or infinity, else None."""
    for name, tensor in tensors.items():
        if not isinstance(tensor, torch.Tensor) or not torch.isfinite(tensor).all():
            return name
    return None


def load_training_checkpoint(path: str | Path, scenes: Sequence[Scene] | None = None) -> TrainingCheckpoint:
    """A training checkpoint, refused in one ValueError line unless every part checks out: the format, the
    agent and a config that validates, counters that are counts, finite weights and optimiser statistics, the
    scenes it names (and, given `scenes`, that they are these dumps in this order), and its tasks."""
    state = load_checkpoint(path)
    path = Path(path)
    missing = [
        k
        for k in ("agent", "model", "optimizer", "beta", "frames", "updates", "config", "scenes", "tasks")
        if k not in state
    ]
    if missing:
        raise ValueError(f"{path} is not a training checkpoint: it lacks {', '.join(missing)}")
    config = saved_config(state["config"], source=f"{path}'s config")
    if state["agent"] != config.agent:
        raise ValueError(f"{path} holds a {shown(state['agent'])} network but its config names {config.agent}")
    counts = [state["frames"], state["updates"], state.get("version", state["updates"])]
    if not all(_is_count(v) for v in counts) or counts[2] < counts[1]:
        raise ValueError(f"{path}: frames, updates and version are not counts (version at least updates)")
    if not isinstance(state["beta"], float) or not math.isfinite(state["beta"]):
        raise ValueError(f"{path}: beta is {shown(state['beta'])}, not a finite number")
    model, optimizer = state["model"], state["optimizer"]
    if (
        not isinstance(model, dict)
        or not isinstance(optimizer, dict)
        or not isinstance(optimizer.get("square_avg"), list)
    ):
        raise ValueError(f"{path}: its model and optimiser are not tables of tensors")
    broken = _broken_tensor(model) or _broken_tensor({f"RMSProp {i}": s for i, s in enumerate(optimizer["square_avg"])})
    if broken is not None:
        raise ValueError(f"{path} holds NaN or infinity (in {broken}): use an earlier checkpoint")
    saved_scenes = state["scenes"]
    if (
        not isinstance(saved_scenes, list)
        or not all(
            isinstance(s, dict) and isinstance(s.get("name"), str) and isinstance(s.get("content_hash"), str)
            for s in saved_scenes
        )
        or not saved_scenes
    ):
        raise ValueError(f"{path}: its scenes are not a list of names and content hashes")
    tasks = state["tasks"]
    if (
        not isinstance(tasks, list)
        or not tasks
        or not all(
            isinstance(t, list | tuple) and len(t) == 2 and all(_is_count(v) for v in t) and t[0] < len(saved_scenes)
            for t in tasks
        )
    ):
        raise ValueError(f"{path}: its tasks are not (scene, goal) pairs of its scenes")
    radii = state.get("curriculum", [])  # checkpoints before radii were saved have none
    if not isinstance(radii, list) or not all(
        isinstance(r, list) and len(r) == 3 and all(_is_count(v) for v in r) for r in radii
    ):
        raise ValueError(f"{path}: its start-curriculum radii are not (scene, goal, radius) counts")
    if scenes is not None:
        check_scenes(state, scenes, path)
    return TrainingCheckpoint(path, state, config)


def check_scenes(state: dict[str, Any], scenes: Sequence[Scene], path: str | Path) -> None:
    """A checkpoint's network has one branch per scene, in order: the scenes must be the same dumps."""
    if [s["content_hash"] for s in state["scenes"]] != [s.content_hash for s in scenes]:
        names = ", ".join(s["name"] for s in state["scenes"])
        raise ValueError(
            f"{path} was trained on the scenes {names} (by content); the given scenes are other dumps or in another "
            "order, and each scene has its own branch of the network"
        )
