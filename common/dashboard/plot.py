"""`usfnav plot RUN`: the per-goal training curves of a run as a PNG, from its metrics.jsonl.

Laid out like the thesis's Figs. 4.2 and 4.3 (TensorBoard scalars per goal): one column per scene and a
row each for episode length (with the optimal length from the same starts, dashed), episode reward and
max value per episode, against training frames, smoothed over a window of episodes.
"""

from __future__ import annotations

import collections
import json
from pathlib import Path

import numpy as np

from common.run_folder import RunFolder

ROWS = (("length", "episode length"), ("reward", "episode reward"), ("max_value", "max value per episode"))


def episode_rows(run: Path) -> list[dict]:
    """Every finished episode of a run (frames, version, wall, scene, goal, length, shortest, reward,
    max_value), in the order they were logged."""
    path = RunFolder(run).metrics
    if not path.is_file():
        raise ValueError(f"{path} does not exist: is {run} a run folder (usfnav train, learner or launch)?")
    rows = []
    with open(path) as f:
        for number, line in enumerate(f, 1):
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                if line.endswith("\n"):
                    raise ValueError(f"{path}:{number}: not a JSON line") from None
                break  # the last line of a run that was killed while writing it
            if row.get("kind") == "episode":
                rows.append(row)
    if not rows:
        raise ValueError(f"{path} holds no finished episodes yet")
    return rows


def read_episodes(run: Path) -> dict[str, dict[int, dict[str, np.ndarray]]]:
    """scene -> goal -> column -> values, in the order the episodes finished."""
    columns: dict = collections.defaultdict(lambda: collections.defaultdict(lambda: collections.defaultdict(list)))
    for row in episode_rows(run):
        for key in ("frames", "length", "shortest", "reward", "max_value"):
            columns[row["scene"]][row["goal"]][key].append(row[key])
    return {
        s: {g: {k: np.asarray(v, dtype=float) for k, v in cols.items()} for g, cols in goals.items()}
        for s, goals in columns.items()
    }


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to `window` episodes (shorter at the start)."""
    sums = np.cumsum(np.insert(values, 0, 0.0))
    index = np.arange(1, len(values) + 1)
    lo = np.maximum(0, index - window)
    return (sums[index] - sums[lo]) / (index - lo)


def plot_run(run: Path, out: Path | None = None, window: int = 20) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if window < 1:
        raise ValueError(f"--smooth must be at least 1, got {window}")
    episodes = read_episodes(run)
    scenes = sorted(episodes)
    fig, axes = plt.subplots(
        len(ROWS), len(scenes), figsize=(max(6.0, 4.2 * len(scenes)), 8.5), squeeze=False, sharex="col"
    )
    for col, scene in enumerate(scenes):
        for g, (goal, cols) in enumerate(sorted(episodes[scene].items())):
            colour = f"C{g % 10}"
            for row, (key, label) in enumerate(ROWS):
                ax = axes[row, col]
                ax.plot(cols["frames"], smooth(cols[key], window), color=colour, lw=1.3, label=f"goal {goal}")
                if key == "length":
                    ax.plot(cols["frames"], smooth(cols["shortest"], window), color=colour, lw=1.0, ls="--")
                ax.set_ylabel(label if col == 0 else "")
        axes[0, col].set_title(scene)
        axes[0, col].set_yscale("log")
        axes[-1, col].set_xlabel("frames")
        axes[0, col].legend(fontsize=7, ncol=2)
    fig.suptitle(
        f"{Path(run).resolve().name}: per-goal training curves\n(mean of the last {window} episodes; dashed: optimal "
        "length from the same starts)",
        fontsize=10,
    )
    fig.tight_layout()
    out = Path(out) if out else Path(run) / "curves.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
