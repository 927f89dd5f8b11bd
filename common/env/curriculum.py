"""A reverse curriculum of start states (`start_curriculum`, a training default; not in the thesis).

On the thesis preset the goals whose starts lie far from them are the ones no agent learns: a random walk
needs thousands of steps to find them, so almost every frame of their episodes teaches nothing
(docs/agents.md, "Learning at thesis scale"). Starting episodes near the goal first, and moving the starts
out as the agent copes, is the reverse curriculum of Florensa et al. (2017), here on the scene's exact
distances. Each task keeps its own radius: its episodes start uniformly among the states at most `radius`
steps from its goal. The radius grows once the task's latest episodes from within it took at most
ADVANCE_RATIO times their shortest paths on average, until it covers every start; from then on the task
draws exactly as without a curriculum.
"""

from __future__ import annotations

import collections

import numpy as np

FIRST_RADIUS = 2
RADIUS_STEP = 2
ADVANCE_WINDOW = 20  # episodes at one radius that decide whether it grows
ADVANCE_RATIO = 2.0  # looser than a run's 1.5x target: each larger radius keeps training the nearer starts


class StartCurriculum:
    """Per-task start radii for a vector env's task rows."""

    def __init__(self, starts: list[np.ndarray], distances: list[np.ndarray]):
        """`starts[row]` are the row's valid start states, `distances[row]` their shortest-path lengths."""
        self.sorted_starts = []
        self.sorted_distances = []
        for row_starts, row_distances in zip(starts, distances):
            order = np.argsort(row_distances, kind="stable")
            self.sorted_starts.append(row_starts[order])
            self.sorted_distances.append(row_distances[order])
        self.radius = [FIRST_RADIUS] * len(starts)
        self.windows = [collections.deque(maxlen=ADVANCE_WINDOW) for _ in starts]
        # how many of the row's sorted starts lie within its radius: counted when the radius changes, not per draw
        self.within = [self._count_within(row) for row in range(len(starts))]

    def _count_within(self, row: int) -> int:
        return int(np.searchsorted(self.sorted_distances[row], self.radius[row], side="right"))

    def complete(self, row: int) -> bool:
        """The row's radius covers every start: its episodes are the run's own start distribution."""
        return self.within[row] == len(self.sorted_starts[row])

    def draw(self, rng: np.random.Generator, row: int) -> int:
        return int(self.sorted_starts[row][rng.integers(self.within[row])])

    def record(self, row: int, length: int, shortest: int) -> None:
        """An episode that started within the row's current radius has ended."""
        if self.complete(row):
            return
        window = self.windows[row]
        window.append((length, shortest))
        if len(window) == ADVANCE_WINDOW and sum(e[0] for e in window) <= ADVANCE_RATIO * sum(e[1] for e in window):
            self.radius[row] += RADIUS_STEP
            self.within[row] = self._count_within(row)
            window.clear()

    def widen_to(self, row: int, radius: int) -> None:
        """Resume a row at a radius it reached before (a checkpoint's): never narrower than it is now."""
        if radius > self.radius[row]:
            self.radius[row] = radius
            self.within[row] = self._count_within(row)
            self.windows[row].clear()

    def completed_rows(self) -> int:
        return sum(self.complete(row) for row in range(len(self.radius)))
