"""Goal splits (docs/evaluation.md, "The held-out-goal split"): which goal states a run may train on and
which are kept for evaluation.

"thesis" is the thesis's protocol: a run trains on any goals, and every other state counts as unseen.
"heldout" fixes, per scene, a seeded half of its goal states as evaluation goals that no run declared to keep
the split trains on. The draw hashes (scene content hash, split seed, state), so it is the same on every
machine and under every library version, and the scene's stored training goals always stay trainable.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence

from common.env.rules import valid_starts
from common.scenes.format import Scene

THESIS, HELDOUT = GOAL_SPLITS = ("thesis", "heldout")
SPLIT_SEED = 0  # the held-out split's seed: changing it names another split
TRAINING_DRAW_SEED = 1  # the order in which training_goals_per_scene draws from the training split
WHOLE_SPLIT = "all"  # training_goals_per_scene's value for every goal of each scene's training split


def goal_states(scene: Scene) -> list[int]:
    """States an episode can be sent to: some other state reaches them (zero-shot skips the rest)."""
    return [g for g in range(scene.num_states) if len(valid_starts(scene.distance[:, g]))]


def _rank(scene: Scene, state: int, seed: int) -> bytes:
    return hashlib.sha256(f"{scene.content_hash}:{seed}:{state}".encode()).digest()


def heldout_goals(scene: Scene, seed: int = SPLIT_SEED) -> set[int]:
    """Half of the scene's goal states (rounded down), never one of its stored training goals."""
    states = goal_states(scene)
    candidates = sorted((g for g in states if g not in set(scene.training_goals)), key=lambda g: _rank(scene, g, seed))
    return set(candidates[: len(states) // 2])


def training_split(scene: Scene, seed: int = SPLIT_SEED) -> set[int]:
    """The scene's goal states outside the held-out half: the goals a run keeping the split may train on."""
    return set(goal_states(scene)) - heldout_goals(scene, seed)


def training_goals(scene: Scene, count: int | str, seed: int = SPLIT_SEED) -> list[int]:
    """`count` goals of the scene's training split (WHOLE_SPLIT: all of them): its stored training goals first,
    then a seeded draw from the rest of the split, the same on every machine. Each larger count keeps the goals
    of the smaller ones."""
    split = training_split(scene, seed)
    if count == WHOLE_SPLIT:
        count = len(split)
    if count > len(split):
        raise ValueError(
            f"training_goals_per_scene = {count}: scene {scene.name} has {len(split)} goals in the training "
            f'split of the held-out goal split; ask for at most {len(split)}, or for "{WHOLE_SPLIT}" of each '
            "scene's split"
        )
    stored = list(dict.fromkeys(scene.training_goals))
    rest = sorted(split - set(stored), key=lambda g: _rank(scene, g, TRAINING_DRAW_SEED))
    return (stored + rest)[:count]


def check_split(split: str) -> str:
    if split not in GOAL_SPLITS:
        raise ValueError(f"unknown goal split {split!r}; choose from {', '.join(GOAL_SPLITS)}")
    return split


def heldout_tasks(scenes: Sequence[Scene], tasks: Iterable[tuple[int, int]], seed: int = SPLIT_SEED) -> list:
    """The (scene, goal) tasks that lie in the held-out split."""
    held = [heldout_goals(scene, seed) for scene in scenes]
    return [(s, g) for s, g in tasks if g in held[s]]


def refuse_heldout_tasks(scenes: Sequence[Scene], tasks: Iterable[tuple[int, int]], source: str) -> None:
    """One ValueError line naming the held-out goals among `tasks`, for a run that keeps the split."""
    leaked = heldout_tasks(scenes, tasks)
    if leaked:
        names = ", ".join(f"{scenes[s].name}:{g}" for s, g in leaked)
        raise ValueError(
            f"{source}: {names} {'is a' if len(leaked) == 1 else 'are'} held-out evaluation goal"
            f'{"" if len(leaked) == 1 else "s"} of the goal split (goal_split = "heldout"); train on the training '
            'split, or set goal_split = "thesis"'
        )
