"""The navigation rules of the reference code (rewards as in thesis section 4.1), shared by the single and the
vector environment."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class RewardScheme:
    goal: float
    collision: float
    step: float


# Training: +10 at the goal and -0.01 a step, clipped to [-1, 1]; collisions cost nothing extra.
# Evaluation: the env's own unclipped reward, as the reference code reports it.
REWARD_SCHEMES = {
    "training": RewardScheme(goal=float(np.clip(10.0, -1, 1)), collision=-0.01, step=-0.01),
    "evaluation": RewardScheme(goal=10.0, collision=-0.1, step=-0.01),
}
MAX_EPISODE_STEPS = 5000


def reward_scheme(name: str) -> RewardScheme:
    if name not in REWARD_SCHEMES:
        raise ValueError(f"unknown reward scheme {name!r}; choose from {', '.join(REWARD_SCHEMES)}")
    return REWARD_SCHEMES[name]


def valid_starts(distance_to_goal: np.ndarray) -> np.ndarray:
    """States an episode may start from: not the goal, and able to reach it."""
    return np.flatnonzero(distance_to_goal > 0)


def sample_start(rng: np.random.Generator, starts: np.ndarray) -> int:
    """One uniform draw; both environments call exactly this, so equal seeds give equal starts."""
    return int(starts[rng.integers(len(starts))])


def shortest_path_actions(next_states: np.ndarray, next_distance: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """The first action (lowest index) that brings each state one step closer to its goal, else -1.

    ``next_states`` (B, 4) are ``graph`` rows; ``next_distance`` (B, 4) the goal distance after each
    action; ``distance`` (B,) the goal distance now.
    """
    closer = (next_states >= 0) & (next_distance == (distance - 1)[:, None]) & (distance > 0)[:, None]
    return np.where(closer.any(axis=1), closer.argmax(axis=1), -1)
