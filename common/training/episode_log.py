"""Finished episodes per (scene, goal), over a window of the latest: what the status line, the stopping
rule (`target_ratio`) and summary.json report."""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable

import numpy as np

from common.convergence import EPISODE_WINDOW
from common.env.episodes import Episode

# (scene name, goal) -> (episodes in window, mean length, mean shortest path from the same starts, mean episode
# reward, mean of each episode's max value)
PerTask = dict[tuple[str, int], tuple[int, float, float, float, float]]


class EpisodeLog:
    def __init__(self):
        self.lock = threading.Lock()
        self.by_task: dict[tuple[str, int], collections.deque[Episode]] = collections.defaultdict(
            lambda: collections.deque(maxlen=EPISODE_WINDOW)
        )
        self.count = 0
        self.frozen = False

    def freeze(self) -> None:
        """Keep the statistics as they were when the run ended: episodes that workers or actors finish
        after the stopping decision would otherwise change a target that was already met."""
        with self.lock:
            self.frozen = True

    def add(self, scene: str, episode: Episode) -> None:
        with self.lock:
            if self.frozen:
                return
            if episode.curriculum:
                return
            self.by_task[(scene, episode.goal)].append(episode)
            self.count += 1

    def tasks_seen(self) -> int:
        """Tasks with an episode in their window: under a start curriculum, those whose starts cover the scene."""
        with self.lock:
            return len(self.by_task)  # a task's window exists once an episode was added to it

    def per_task(self) -> PerTask:
        with self.lock:
            return self._per_task()

    def _per_task(self) -> PerTask:
        return {
            key: (
                len(window),
                float(np.mean([e.length for e in window])),
                float(np.mean([e.shortest for e in window])),
                float(np.mean([e.reward for e in window])),
                float(np.mean([e.max_value for e in window])),
            )
            for key, window in self.by_task.items()
            if window
        }

    def freeze_if(self, test: Callable[[PerTask], bool]) -> bool:
        """Freeze when `test` holds for the current per-task statistics, atomically: no episode can
        slip in between the check and the freeze."""
        with self.lock:
            if not self.frozen and test(self._per_task()):
                self.frozen = True
            return self.frozen

    def per_scene(self) -> dict[str, tuple[float, float]]:
        """scene -> (mean length, mean shortest path) over the windows of its goals."""
        with self.lock:
            grouped = collections.defaultdict(list)
            for (scene, _), window in self.by_task.items():
                grouped[scene].extend(window)
            return {
                scene: (float(np.mean([e.length for e in group])), float(np.mean([e.shortest for e in group])))
                for scene, group in grouped.items()
            }
