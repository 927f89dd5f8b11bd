"""Checkpoints: weights, optimiser statistics, beta, counters and config, written atomically.

They hold tensors and plain Python values only, so ``torch.load(path, weights_only=True)`` reads them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from common.logs import reason
from common.run_folder import atomic_write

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


def check_scenes(state: dict[str, Any], scenes, path: str | Path) -> None:
    """A checkpoint's network has one branch per scene, in order: the scenes must be the same dumps."""
    if [s["content_hash"] for s in state["scenes"]] != [s.content_hash for s in scenes]:
        names = ", ".join(s["name"] for s in state["scenes"])
        raise ValueError(
            f"{path} was trained on the scenes {names} (by content); the given scenes are other dumps or in another "
            "order, and each scene has its own branch of the network"
        )


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch's refusal of a pickle that is not plain tensors is many lines
        raise ValueError(f"{path} is not a usfnav checkpoint ({reason(exc)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path} is not a usfnav checkpoint of format {FORMAT}")
    return state
