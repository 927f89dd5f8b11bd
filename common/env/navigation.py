"""`usfnav/Navigation-v0`: reach a goal state, given as its features, in a scene dump."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from common.env.expert import ShortestPathExpert
from common.env.rules import MAX_EPISODE_STEPS, reward_scheme, sample_start, valid_starts
from common.scenes.format import NUM_ACTIONS, Scene, load_scene


@functools.lru_cache(maxsize=32)
def cached_scene(path: str) -> Scene:
    """Scenes are read-only; many environments on one scene share one copy."""
    return load_scene(path, check_consistency=False)


class NavigationEnv(gym.Env):
    """Target-driven navigation on a grid of (location, heading) states, following the reference code.

    Observations are ``{"state": (history, D), "goal": (history, D)}`` float32 features, oldest frame
    first; the goal is its state's feature repeated ``history`` times. Actions: 0 forward, 1 rotate
    right, 2 rotate left, 3 backward.

    ``max_episode_steps`` cuts an episode (None: never). The cut is reported as ``truncated``, as gymnasium
    defines it, so a learner bootstraps from the state it stopped in; with ``time_limit_terminal`` it is
    reported as ``terminated`` instead, as the reference trainer treats it (no bootstrap). ``info["time_limit"]``
    marks the cut either way.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        scene_path: str | Path,
        goal: int,
        *,
        history: int = 4,
        reward: str = "training",
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        time_limit_terminal: bool = False,
        feature_sample: int = 0,
        render_mode: str | None = None,
    ):
        self.scene = cached_scene(str(scene_path))
        n = self.scene.num_states
        if not 0 <= int(goal) < n:
            raise ValueError(f"goal {goal} is not a state of {scene_path} (0..{n - 1})")
        if history < 1:
            raise ValueError("history must be at least 1")
        if not 0 <= feature_sample < self.scene.features.shape[1]:
            raise ValueError(
                f"feature_sample {feature_sample} out of range: the scene stores {self.scene.features.shape[1]} per "
                "state"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use 'rgb_array' or None")
        self.goal = int(goal)
        self.history = history
        self.rewards = reward_scheme(reward)
        self.max_episode_steps = max_episode_steps
        self.time_limit_terminal = time_limit_terminal
        self.render_mode = render_mode
        self._features = self.scene.features[:, feature_sample, :]
        self._distance_to_goal = self.scene.distance[:, self.goal]
        self._starts = valid_starts(self._distance_to_goal)
        if len(self._starts) == 0:
            raise ValueError(f"goal {goal} of {scene_path} cannot be reached from any other state")
        shape = (history, self.scene.feature_dim)
        # Every observation is a row of the scene's feature table, so its range bounds the space.
        low, high = float(self._features.min()), float(self._features.max())
        self.observation_space = gym.spaces.Dict(
            {
                "state": gym.spaces.Box(low, high, shape, np.float32),
                "goal": gym.spaces.Box(low, high, shape, np.float32),
            }
        )
        self.action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self._goal_obs = np.repeat(self._features[self.goal][None], history, axis=0)
        self.state = -1
        self._history_ids = np.zeros(history, dtype=np.int64)
        self.episode_steps = 0
        self._expert = ShortestPathExpert(self.scene)

    def _obs(self) -> dict[str, np.ndarray]:
        return {"state": self._features[self._history_ids], "goal": self._goal_obs.copy()}

    def _info(self, collided: bool) -> dict[str, Any]:
        return {
            "state": self.state,
            "collided": collided,
            "distance": int(self._distance_to_goal[self.state]),
            "location": self.scene.location[self.state].copy(),
            "rotation": int(self.scene.rotation[self.state]),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start = options.get("start") if options else None
        self.state = sample_start(self.np_random, self._starts) if start is None else int(start)
        self._history_ids[:] = self.state
        self.episode_steps = 0
        return self._obs(), self._info(False)

    def step(self, action):
        if self.state < 0:
            raise RuntimeError("call reset() before step()")
        action = int(action)
        if not 0 <= action < NUM_ACTIONS:
            raise ValueError(f"action {action} is not in 0..{NUM_ACTIONS - 1}")
        nxt = int(self.scene.graph[self.state, action])
        collided = nxt < 0
        self.state = self.state if collided else nxt
        self._history_ids[:-1] = self._history_ids[1:]
        self._history_ids[-1] = self.state
        self.episode_steps += 1
        terminated = self.state == self.goal
        reward = self.rewards.goal if terminated else self.rewards.collision if collided else self.rewards.step
        cut = not terminated and self.max_episode_steps is not None and self.episode_steps >= self.max_episode_steps
        truncated = cut and not self.time_limit_terminal
        terminated = terminated or (cut and self.time_limit_terminal)
        info = self._info(collided)
        info["time_limit"] = cut
        return self._obs(), float(reward), bool(terminated), bool(truncated), info

    def expert_action(self) -> int:
        """The shortest-path action from the current state (-1 at the goal)."""
        return self._expert.action(self.state, self.goal)

    def render(self):
        if self.render_mode == "rgb_array":
            return self.scene.observations([self.state])[0]
        return None
