"""Shared fixtures: a generated tiny scene (built once) and scene files in the exact public dump layout."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from collections import deque
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.service import Processes

os.environ.setdefault("MUJOCO_GL", "egl")
# pytest runs one test process per core (xdist), so each of them and every process a test starts computes on
# one thread: two OpenMP teams spinning on two cores slowed one fine-tuning test from 20 s to 5 minutes
os.environ.setdefault("OMP_NUM_THREADS", "1")
# the rerun binary keeps its settings (analytics, first-run banner) under XDG folders: not the user's in tests
_RERUN_HOME = tempfile.mkdtemp(prefix="usfnav-tests-xdg-")
atexit.register(shutil.rmtree, _RERUN_HOME, ignore_errors=True)
os.environ["XDG_CONFIG_HOME"] = os.environ["XDG_DATA_HOME"] = _RERUN_HOME
# viewers that tests open are web viewers on loopback, never windows on the developer's display
for _display in ("DISPLAY", "WAYLAND_DISPLAY"):
    os.environ.pop(_display, None)

# A 4x3 grid of 0.5 m cells with one obstacle, plus one island cell that nothing connects to.
GRID_CELLS = [(x, z) for x in range(4) for z in range(3) if (x, z) != (1, 1)] + [(6, 6)]
HEADINGS = {0: (0, 1), 90: (1, 0), 180: (0, -1), 270: (-1, 0)}


def public_layout_arrays(
    cells: list[tuple[int, int]] = GRID_CELLS, frame: tuple[int, int] = (300, 400)
) -> dict[str, np.ndarray]:
    """A scene built by hand as the public dumps store it: graph with -1, spd with -1 and 1000."""
    states = [(cell, r) for cell in cells for r in (0, 90, 180, 270)]
    index = {s: i for i, s in enumerate(states)}
    n = len(states)
    graph = -np.ones((n, 4), dtype=np.int64)
    for i, ((x, z), r) in enumerate(states):
        dx, dz = HEADINGS[r]
        for action, sign in ((0, 1), (3, -1)):
            target = ((x + sign * dx, z + sign * dz), r)
            graph[i, action] = index.get(target, -1)
        graph[i, 1] = index[((x, z), (r + 90) % 360)]
        graph[i, 2] = index[((x, z), (r - 90) % 360)]
    spd = -np.ones((n, n), dtype=np.int64)
    for s in range(n):  # plain BFS, independent of the project's code
        spd[s, s] = 0
        queue = deque([s])
        while queue:
            u = queue.popleft()
            for v in graph[u]:
                if v >= 0 and spd[s, v] < 0:
                    spd[s, v] = spd[s, u] + 1
                    queue.append(v)
    unreachable = np.argwhere(spd < 0)
    spd[tuple(unreachable[::2].T)] = 1000  # some dumps use 1000 for "unreachable"
    rng = np.random.default_rng(0)
    return {
        "observation": rng.integers(0, 256, size=(n, *frame, 3), dtype=np.uint8),
        "resnet_feature": rng.random((n, 10, 2048), dtype=np.float32),
        "location": np.array([(0.5 * x, 0.5 * z) for (x, z), _ in states], dtype=np.float64),
        "rotation": np.array([r for _, r in states], dtype=np.int64),
        "graph": graph,
        "shortest_path_distance": spd,
    }


def write_dump(path: Path, arrays: dict[str, np.ndarray], drop: tuple[str, ...] = ()) -> Path:
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            if key not in drop:
                f.create_dataset(key, data=value)
    return path


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The learning tests first: each keeps both cores busy for minutes, and a long test started last would
    leave the other test process idle at the end of the run."""
    items.sort(key=lambda item: item.get_closest_marker("learning") is None)


@pytest.fixture(scope="session")
def public_arrays() -> dict[str, np.ndarray]:
    return public_layout_arrays()


@pytest.fixture(scope="session")
def public_dump(tmp_path_factory, public_arrays) -> Path:
    return write_dump(tmp_path_factory.mktemp("public") / "bathroom_like.h5", public_arrays)


@pytest.fixture(scope="session")
def tiny_dir(tmp_path_factory) -> Path:
    from common.scenes.build import build_preset

    out = tmp_path_factory.mktemp("tiny")
    build_preset("tiny", out, seed=0, quiet=True)
    return out


@pytest.fixture(scope="session")
def tiny_path(tiny_dir) -> Path:
    (path,) = sorted(tiny_dir.glob("*.h5"))
    return path


@pytest.fixture
def processes(tmp_path):
    """`usfnav` processes a test starts, each killed by PID and reaped when the test ends, pass or fail."""
    started = Processes(tmp_path)
    try:
        yield started
    finally:
        started.close()
