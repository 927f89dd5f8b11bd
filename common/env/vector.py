"""B navigation tasks stepped together with numpy: the environment actors and evaluators use.

A ``gymnasium.vector.VectorEnv`` of B tasks with gymnasium's same-step autoreset
(``metadata["autoreset_mode"]`` is ``AutoresetMode.SAME_STEP``). All scenes are concatenated into one
global state table, so a step for every task is a handful of array lookups with no per-task Python loop.
Observations are state ids (B, history); call :meth:`VectorNavigationEnv.features` to gather feature
vectors only when a model needs them, so that stepping stays cheap and rollouts can travel by reference.

Episodes reset in the same step they end: the returned ids, and ``info``'s state, distance, location
and rotation, are the new episode's first frame. When any episode ended, ``info`` also describes the
ended ones: ``final_obs`` (B, history) holds their last ids on the rows gymnasium's mask ``_final_obs``
marks (``final_ids`` is the same array), and ``final_state``, ``episode_length``, ``episode_return``,
``episode_shortest`` (the shortest path from its start) and ``curriculum`` hold -1, 0 or false on the
other rows. Start states are drawn from one generator per task, seeded ``seed + i`` like gymnasium's
vector envs, with the same draw as :class:`~common.env.navigation.NavigationEnv`, so task i agrees step
for step with a single env reset with ``seed + i`` (unless a start curriculum draws them).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from common.env.curriculum import StartCurriculum
from common.env.rules import MAX_EPISODE_STEPS, reward_scheme, sample_start, shortest_path_actions, valid_starts
from common.scenes.format import NUM_ACTIONS, Scene


class VectorNavigationEnv(VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` navigation tasks; observations are global state ids (num_envs, history), oldest first.

    ``step`` reports the ``max_episode_steps`` cut as ``truncated``, as gymnasium defines it, unless
    ``time_limit_terminal`` reports it as ``terminated``, as the reference trainer treats it;
    ``info["time_limit"]`` marks the cut either way. ``close`` has nothing to release.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        scenes: Sequence[Scene],
        tasks: Sequence[tuple[int, int]],
        *,
        history: int = 4,
        reward: str = "training",
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        time_limit_terminal: bool = False,
        feature_sample: int = 0,
        input_tables: Sequence[np.ndarray] | None = None,
        start_curriculum: bool = False,
    ):
        """``tasks`` are (scene index, goal state id) pairs, one per environment.

        ``input_tables`` replaces each scene's ``resnet_feature`` sample as what :meth:`features`
        returns (e.g. grey frames for CNN agents): one (N, D) array per scene.

        ``start_curriculum`` draws starts near each goal first (:mod:`common.env.curriculum`; off here, on in
        the training config's defaults);
        ``info["curriculum"]`` then marks the ended episodes that started under a curriculum radius.
        """
        if not tasks:
            raise ValueError("a vector env needs at least one (scene, goal) task")
        self.scenes = list(scenes)
        self.tasks = [(int(s), int(g)) for s, g in tasks]
        self.num_envs = len(self.tasks)
        self.history = history
        self.max_episode_steps = max_episode_steps
        self.time_limit_terminal = time_limit_terminal
        tables = input_tables if input_tables is not None else [s.features[:, feature_sample, :] for s in self.scenes]
        dims = {t.shape[-1] for t in tables}
        if len(dims) != 1:
            raise ValueError(f"all scenes must share one feature dimension, found {sorted(dims)}")
        sizes = [s.num_states for s in self.scenes]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        total = int(self.offsets[-1])
        self.single_observation_space = spaces.Box(0, total - 1, (history,), np.int64)
        self.single_action_space = spaces.Discrete(NUM_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        graphs = []
        for scene, off in zip(self.scenes, self.offsets):
            graphs.append(np.where(scene.graph >= 0, scene.graph + off, -1))
        self.graph = np.concatenate(graphs)  # (S, 4) global ids, -1 blocked
        self.feature_table = np.concatenate(tables).astype(np.float32)
        self.location = np.concatenate([s.location for s in self.scenes])
        self.rotation = np.concatenate([s.rotation for s in self.scenes])
        self.scene_of_state = np.repeat(np.arange(len(sizes)), sizes)

        unique_tasks = sorted(set(self.tasks))
        task_row = {t: i for i, t in enumerate(unique_tasks)}
        # distance[row, global state] to that task's goal; -1 outside the task's scene
        self.goal_distance = -np.ones((len(unique_tasks), total), dtype=np.int64)
        self._starts = []
        for row, (s, g) in enumerate(unique_tasks):
            if not 0 <= s < len(self.scenes) or not 0 <= g < sizes[s]:
                raise ValueError(f"task (scene {s}, goal {g}) does not name a scene and one of its states")
            column = self.scenes[s].distance[:, g]
            self.goal_distance[row, self.offsets[s] : self.offsets[s + 1]] = column
            starts = valid_starts(column)
            if len(starts) == 0:
                raise ValueError(f"goal {g} of {self.scenes[s].name} cannot be reached from any other state")
            self._starts.append(starts + self.offsets[s])
        self.task_row = np.array([task_row[t] for t in self.tasks], dtype=np.int64)
        self.curriculum = (
            StartCurriculum(self._starts, [self.goal_distance[row, s] for row, s in enumerate(self._starts)])
            if start_curriculum
            else None
        )
        self.goal = np.array([self.offsets[s] + g for s, g in self.tasks], dtype=np.int64)
        self.scene_index = np.array([s for s, _ in self.tasks], dtype=np.int64)

        scheme = reward_scheme(reward)
        self._reward_goal, self._reward_collision, self._reward_step = scheme.goal, scheme.collision, scheme.step
        self.state = np.zeros(self.num_envs, dtype=np.int64)
        self.history_ids = np.zeros((self.num_envs, history), dtype=np.int64)
        self.episode_length = np.zeros(self.num_envs, dtype=np.int64)
        self.episode_return = np.zeros(self.num_envs, dtype=np.float64)
        self.started_in_curriculum = np.zeros(self.num_envs, dtype=bool)
        self.start_distance = np.zeros(self.num_envs, dtype=np.int64)
        self._rngs = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        self._env_index = np.arange(self.num_envs)

    # --- episode bookkeeping -------------------------------------------------------------------
    def _restart(self, envs: np.ndarray) -> None:
        curriculum = self.curriculum
        for i in envs:  # only the tasks whose episode just ended
            row = self.task_row[i]
            if curriculum is None:
                self.state[i] = sample_start(self._rngs[i], self._starts[row])
            else:
                self.started_in_curriculum[i] = not curriculum.complete(row)
                self.state[i] = curriculum.draw(self._rngs[i], row)
        self.history_ids[envs] = self.state[envs, None]
        self.start_distance[envs] = self.goal_distance[self.task_row[envs], self.state[envs]]
        self.episode_length[envs] = 0
        self.episode_return[envs] = 0.0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """A new episode in every task. ``seed`` seeds task i's start draws with ``seed + i``;
        ``options={"starts": ids}`` starts the tasks at those global state ids, as :meth:`reset_to` does."""
        unknown = set(options or {}) - {"starts"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}: the only one is 'starts'")
        super().reset(seed=seed)
        if seed is not None:
            self._rngs = [seeding.np_random(seed + i)[0] for i in range(self.num_envs)]
        if options and options.get("starts") is not None:
            return self.reset_to(options["starts"])
        self._restart(self._env_index)
        return self.history_ids.copy(), self._info(np.zeros(self.num_envs, dtype=bool))

    def reset_to(self, states: np.ndarray) -> tuple[np.ndarray, dict]:
        """Start every env at the given global state ids, as evaluations with fixed starts need."""
        states = np.asarray(states, dtype=np.int64)
        if states.shape != (self.num_envs,) or (self.goal_distance[self.task_row, states] <= 0).any():
            raise ValueError("reset_to needs one start per env, each able to reach its goal and not on it")
        self.state = states.copy()
        self.history_ids[:] = states[:, None]
        self.start_distance[:] = self.goal_distance[self.task_row, states]
        self.started_in_curriculum[:] = False
        self.episode_length[:] = 0
        self.episode_return[:] = 0.0
        return self.history_ids.copy(), self._info(np.zeros(self.num_envs, dtype=bool))

    def _info(self, collided: np.ndarray) -> dict:
        state = self.state
        return {
            "state": state.copy(),
            "collided": collided,
            "distance": self.goal_distance[self.task_row, state],
            "location": self.location[state],
            "rotation": self.rotation[state],
        }

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """(B,) actions -> ids (B, history), rewards, terminated, truncated, info (arrays of B)."""
        actions = np.asarray(actions, dtype=np.int64)
        # numpy would read action -1 as the last action and step on silently; viewed unsigned, a negative action
        # is huge, so one reduction checks both ends (3 to 5% of a step at B = 256, measured in-process)
        if actions.shape != (self.num_envs,) or actions.view(np.uint64).max() >= self.graph.shape[1]:
            raise ValueError(
                f"actions: expected {self.num_envs} integers in [0, {self.graph.shape[1]}), got shape "
                f"{actions.shape} with values {np.unique(actions)[:8].tolist()}"
            )
        nxt = self.graph[self.state, actions]
        collided = nxt < 0
        nxt = np.where(collided, self.state, nxt)
        self.state = nxt
        self.history_ids[:, :-1] = self.history_ids[:, 1:]
        self.history_ids[:, -1] = nxt
        self.episode_length += 1
        terminated = nxt == self.goal
        rewards = np.where(terminated, self._reward_goal, np.where(collided, self._reward_collision, self._reward_step))
        self.episode_return += rewards
        if self.max_episode_steps is not None:
            cut = ~terminated & (self.episode_length >= self.max_episode_steps)
        else:
            cut = np.zeros(self.num_envs, dtype=bool)
        truncated = cut if not self.time_limit_terminal else np.zeros(self.num_envs, dtype=bool)
        terminated = terminated | (cut & self.time_limit_terminal)
        done = terminated | truncated
        ended = {}
        if done.any():
            # one (B, history) array, not gymnasium's object array of rows: building that costs a few percent
            # of a step at B = 256
            final_obs = self.history_ids.copy()
            ended = {
                "final_obs": final_obs,
                "_final_obs": done,
                "final_ids": final_obs,
                "final_state": np.where(done, nxt, -1),
                "episode_length": np.where(done, self.episode_length, 0),
                "episode_return": np.where(done, self.episode_return, 0.0),
                "episode_shortest": np.where(done, self.start_distance, 0),
                "curriculum": done & self.started_in_curriculum,
            }
            for i in np.flatnonzero(ended["curriculum"]):
                self.curriculum.record(self.task_row[i], int(self.episode_length[i]), int(self.start_distance[i]))
            self._restart(np.flatnonzero(done))
        info = self._info(collided)  # describes the returned ids: a new episode's start where one ended
        info["time_limit"] = cut
        info.update(ended)
        return self.history_ids.copy(), rewards, terminated, truncated, info

    # --- the start curriculum across restarts --------------------------------------------------
    def curriculum_radii(self) -> dict[tuple[int, int], int]:
        """Each task's start radius ({} without a curriculum), for a checkpoint."""
        if self.curriculum is None:
            return {}
        return {self.tasks[i]: self.curriculum.radius[self.task_row[i]] for i in range(self.num_envs)}

    def resume_curriculum(self, radii: dict[tuple[int, int], int]) -> None:
        """Widen each task's radius to the one saved for it; episodes already under way keep their starts."""
        if self.curriculum is None:
            return
        for i, task in enumerate(self.tasks):
            if task in radii:
                self.curriculum.widen_to(self.task_row[i], radii[task])

    # --- what models and experts need ----------------------------------------------------------
    def features(self, ids: np.ndarray) -> np.ndarray:
        """Feature vectors for global state ids of any shape: (..., D) float32."""
        return self.feature_table[ids]

    def goal_ids(self) -> np.ndarray:
        """(B, history) goal ids: the goal frame repeated, as the reference code feeds it."""
        return np.repeat(self.goal[:, None], self.history, axis=1)

    def expert_actions(self) -> np.ndarray:
        """Shortest-path actions for every task's current state."""
        rows = self.graph[self.state]
        next_distance = self.goal_distance[self.task_row[:, None], np.where(rows >= 0, rows, self.state[:, None])]
        return shortest_path_actions(rows, next_distance, self.goal_distance[self.task_row, self.state])

    def local_state(self, ids: np.ndarray) -> np.ndarray:
        """Global ids -> state ids within their own scene file."""
        return ids - self.offsets[self.scene_of_state[ids]]
