"""`usfnav plot RUN`: the per-goal training curves of a run as a PNG, from its metrics.jsonl.

Laid out like the thesis's Figs. 4.2 and 4.3 (TensorBoard scalars per goal): one column per scene and a
row each for episode length (with the optimal length from the same starts, dashed), length / shortest path
with the run's target ratio, episode reward and max value per episode, against training frames or minutes
of training, smoothed over a window of episodes.
"""

from __future__ import annotations

import collections
import json
import tomllib
from pathlib import Path

import numpy as np

from common.convergence import CONVERGED_RATIO  # drawn for runs that set no target_ratio
from common.run_folder import RunFolder

ROWS = (
    ("length", "episode length"),
    ("ratio", "length / shortest\n(own starts)"),
    ("reward", "episode reward"),
    ("max_value", "max value per episode"),
)
X_AXES = {"frames": "frames", "minutes": "minutes of training"}
# metrics.jsonl gets a learner row every metrics_seconds (1 s) while a run trains, waiting for actors too: a
# longer silence is the time between a run's end (or kill) and its --resume, which "minutes of training" leaves
# out; a restart takes longer than this (imports, scenes, the network)
PAUSE_SECONDS = 15.0


def episode_rows(run: Path) -> list[dict]:
    """Every finished episode of a run (frames, version, wall, scene, goal, length, shortest, reward,
    max_value, curriculum), in the order they were logged."""
    return [row for row in metrics_rows(run) if row.get("kind") == "episode"]


def metrics_rows(run: Path) -> list[dict]:
    """Every row of a run's metrics.jsonl, in the order they were logged; a ValueError when it holds no
    finished episode yet."""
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
            rows.append(row)
    if not any(row.get("kind") == "episode" for row in rows):
        raise ValueError(f"{path} holds no finished episodes yet")
    return rows


def training_seconds(rows: list[dict], pause: float = PAUSE_SECONDS) -> list[float]:
    """Each row's seconds of training since the run's first row, by its `wall` clock. A resumed run appends
    to the same file: a silence of more than `pause` seconds between rows is the time between one
    segment's end and the next one's start, and is left out, so the segments follow each other."""
    order = sorted(range(len(rows)), key=lambda i: rows[i]["wall"])
    seconds = [0.0] * len(rows)
    first = previous = rows[order[0]]["wall"] if rows else 0.0
    paused = 0.0
    for i in order:
        wall = rows[i]["wall"]
        if wall - previous > pause:
            paused += wall - previous
        seconds[i] = wall - first - paused
        previous = wall
    return seconds


def read_episodes(run: Path, pause: float = PAUSE_SECONDS) -> dict[str, dict[int, dict[str, np.ndarray]]]:
    """scene -> goal -> column -> values, in the order the episodes finished; the columns are the episode's
    fields, "minutes" of training when it finished, and "curriculum" (started near its goal)."""
    rows = metrics_rows(run)
    columns: dict = collections.defaultdict(lambda: collections.defaultdict(lambda: collections.defaultdict(list)))
    for row, seconds in zip(rows, training_seconds(rows, pause)):
        if row.get("kind") != "episode":
            continue
        of_goal = columns[row["scene"]][row["goal"]]
        for key in ("frames", "length", "shortest", "reward", "max_value"):
            of_goal[key].append(row[key])
        of_goal["minutes"].append(seconds / 60)
        of_goal["curriculum"].append(bool(row.get("curriculum", False)))  # older runs did not log it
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


def run_description(run: Path) -> tuple[str | None, float, float]:
    """The agent, its target_ratio (0: none) and the silence that ends a segment, from RUN/config.toml
    (agent None: the folder has none). The run wrote every key there, so the file is read as it is, without
    the config's validation (which lives above this package)."""
    path = RunFolder(run).config
    if not path.is_file():
        return None, 0.0, PAUSE_SECONDS
    try:
        values = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return (
        values.get("agent"),
        float(values.get("target_ratio", 0.0)),
        max(PAUSE_SECONDS, 5 * float(values.get("metrics_seconds", 0.0))),
    )


def curves_figure(run: Path, window: int = 20, x: str = "frames"):
    """The figure `usfnav plot` saves, titled with the run folder's name and its agent (a matplotlib Figure that
    the caller closes). `x`: "frames", or "minutes" of training (`training_seconds`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    if window < 1:
        raise ValueError(f"--smooth must be at least 1, got {window}")
    if x not in X_AXES:
        raise ValueError(f"--x must be {' or '.join(X_AXES)}, got {x!r}")
    agent, target_ratio, pause = run_description(run)
    target, target_label = (
        (target_ratio, f"target_ratio {target_ratio:g}x")
        if target_ratio > 0
        else (CONVERGED_RATIO, f"{CONVERGED_RATIO:g}x: the convergence criterion")
    )
    episodes = read_episodes(run, pause)
    scenes = sorted(episodes)
    fig, axes = plt.subplots(
        len(ROWS), len(scenes), figsize=(max(6.0, 4.2 * len(scenes)), 11.0), squeeze=False, sharex="col"
    )
    for col, scene in enumerate(scenes):
        for g, (goal, cols) in enumerate(sorted(episodes[scene].items())):
            colour = f"C{g % 10}"
            own = ~cols["curriculum"].astype(bool)  # as the stopping rule: only episodes from the run's own starts
            for row, (key, label) in enumerate(ROWS):
                ax = axes[row, col]
                if key == "ratio":
                    if own.any():
                        lengths = smooth(cols["length"][own], window)
                        shortest = np.maximum(smooth(cols["shortest"][own], window), 1.0)
                        ax.plot(cols[x][own], lengths / shortest, color=colour, lw=1.3)
                else:
                    ax.plot(cols[x], smooth(cols[key], window), color=colour, lw=1.3, label=f"goal {goal}")
                if key == "length":
                    ax.plot(cols[x], smooth(cols["shortest"], window), color=colour, lw=1.0, ls="--")
                ax.set_ylabel(label if col == 0 else "")
        ratio_axis = axes[[key for key, _ in ROWS].index("ratio"), col]
        ratio_axis.axhline(target, color="black", lw=1.0, ls=":", label=target_label)
        ratio_axis.set_yscale("log")
        # 1x, 2x, 5x, 10x...: matplotlib's own labels of a log axis spanning under two decades read "6 x 10^1"
        ratio_axis.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ratio_axis.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}x"))
        ratio_axis.yaxis.set_minor_formatter(NullFormatter())
        ratio_axis.legend(fontsize=7)
        axes[0, col].set_title(scene)
        axes[0, col].set_yscale("log")
        axes[-1, col].set_xlabel(X_AXES[x])
        axes[0, col].legend(fontsize=7, ncol=2)
    fig.suptitle(
        f"run {Path(run).resolve().name}, agent {agent or 'unknown (no config.toml)'}: per-goal training curves\n"
        f"(mean of the last {window} episodes; dashed: optimal length from the same starts)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def plot_run(run: Path, out: Path | None = None, window: int = 20, x: str = "frames") -> Path:
    """`curves_figure` as a PNG at `out` (default RUN/curves.png)."""
    import matplotlib.pyplot as plt

    fig = curves_figure(run, window, x)
    out = Path(out) if out else Path(run) / "curves.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
