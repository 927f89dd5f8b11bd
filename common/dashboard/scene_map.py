"""Top-down maps of scenes for the dashboard, computed from any scene file's `location` alone.

The grid step is the smallest spacing between locations. Cells of the bounding grid with no state are
obstacles; a wall is drawn on every cell edge between a free cell and an obstacle or the outside. This
works for generated scenes and for real THOR dumps alike, which carry no layout. The map is an image
with one pixel per cell (a ring of outside cells around the grid), so map coordinates are in cells:
x to the right, +z up the screen.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from common.scenes.format import Scene

FREE = (232, 232, 224)
OBSTACLE = (120, 120, 128)
OUTSIDE = (60, 60, 66)
WALL = (20, 20, 24)
GOAL = (230, 60, 40)
EPISODE_COLOURS = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (148, 103, 189),
    (23, 190, 207),
    (188, 189, 34),
    (227, 119, 194),
    (140, 86, 75),
)
ARROW_LENGTH = 0.45  # in cells


def heading(rotation: int | np.ndarray) -> np.ndarray:
    """Unit vectors in map coordinates: rotation 0 faces +z (up the screen), 90 faces +x (right)."""
    radians = np.radians(np.asarray(rotation, dtype=np.float32))
    return np.stack([np.sin(radians), -np.cos(radians)], axis=-1)


def episode_colour(episode: int) -> tuple[int, int, int]:
    return EPISODE_COLOURS[episode % len(EPISODE_COLOURS)]


class SceneMap:
    def __init__(self, scene: Scene):
        self.scene = scene
        cells = np.unique(scene.location, axis=0)
        gaps = [np.diff(np.unique(cells[:, axis])) for axis in (0, 1)]
        gaps = np.concatenate([g[g > 1e-6] for g in gaps])
        self.step = float(gaps.min()) if gaps.size else 1.0
        self.origin = cells.min(axis=0)
        index = np.rint((cells - self.origin) / self.step).astype(int)
        width, depth = index.max(axis=0) + 1
        self.free = np.zeros((width + 2, depth + 2), dtype=bool)  # [x cell, z cell], with the outside ring
        self.free[index[:, 0] + 1, index[:, 1] + 1] = True

    def to_map(self, location: np.ndarray) -> np.ndarray:
        """(..., 2) scene (x, z) in metres -> map coordinates: the centre of the location's pixel."""
        cell = (np.asarray(location, dtype=np.float64) - self.origin) / self.step + 1
        rows = self.free.shape[1]
        return np.stack([cell[..., 0] + 0.5, rows - 1 - cell[..., 1] + 0.5], axis=-1).astype(np.float32)

    def image(self) -> np.ndarray:
        """(rows, columns, 3) uint8: free cells, obstacles inside the grid, the outside ring."""
        free = self.free.T[::-1]  # rows from +z down, columns along x
        inside = np.zeros_like(free)
        inside[1:-1, 1:-1] = True
        return np.where(free[..., None], FREE, np.where(inside[..., None], OBSTACLE, OUTSIDE)).astype(np.uint8)

    def walls(self) -> list[np.ndarray]:
        """Segments (2, 2) in map coordinates on every edge between a free cell and a blocked one."""
        free = self.free.T[::-1]
        segments = []
        for (dr, dc), (a, b) in (
            ((0, 1), ((1, 0), (1, 1))),
            ((0, -1), ((0, 0), (0, 1))),
            ((1, 0), ((0, 1), (1, 1))),
            ((-1, 0), ((0, 0), (1, 0))),
        ):
            blocked_beside = free & ~np.roll(free, shift=(-dr, -dc), axis=(0, 1))
            for r, c in zip(*np.nonzero(blocked_beside)):
                segments.append(np.array([[c + a[0], r + a[1]], [c + b[0], r + b[1]]], dtype=np.float32))
        return segments

    def log(self, recorder, entity: str, goals: list[int]) -> None:
        """The static map: the occupancy image, walls and the training goals."""
        goal_xy = self.to_map(self.scene.location[goals]) if goals else np.zeros((0, 2), np.float32)
        recorder.log(f"{entity}/occupancy", rr.Image(self.image(), draw_order=-10.0), static=True)
        recorder.log(
            f"{entity}/walls", rr.LineStrips2D(self.walls(), colors=[WALL], radii=0.04, draw_order=2.0), static=True
        )
        recorder.log(
            f"{entity}/goals",
            rr.Points2D(goal_xy, radii=0.3, colors=[GOAL], labels=[f"goal {g}" for g in goals], draw_order=3.0),
            static=True,
        )
