"""The shortest-path expert: for any (state, goal), an action that follows a shortest path."""

from __future__ import annotations

import numpy as np

from common.env.rules import shortest_path_actions
from common.scenes.format import Scene


class ShortestPathExpert:
    """Greedy descent on ``shortest_path_distance`` through ``graph``; agrees with spd by construction."""

    def __init__(self, scene: Scene):
        self.graph = scene.graph
        self.distance = scene.distance

    def actions(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Vectorised: (B,) states and goals -> (B,) actions; -1 where already at the goal or unreachable."""
        states, goals = np.asarray(states, dtype=np.int64), np.asarray(goals, dtype=np.int64)
        rows = self.graph[states]
        next_distance = self.distance[np.where(rows >= 0, rows, states[:, None]), goals[:, None]]
        return shortest_path_actions(rows, next_distance, self.distance[states, goals])

    def action(self, state: int, goal: int) -> int:
        return int(self.actions(np.array([state]), np.array([goal]))[0])

    def path(self, start: int, goal: int) -> list[int]:
        """The states visited from start to goal, both included."""
        if self.distance[start, goal] < 0:
            raise ValueError(f"state {goal} cannot be reached from {start}")
        path = [int(start)]
        while path[-1] != goal:
            path.append(int(self.graph[path[-1], self.action(path[-1], goal)]))
        return path
