"""When a run counts as learned: every goal's mean episode length over its last EPISODE_WINDOW episodes within
CONVERGED_RATIO of its mean shortest path from the same starts (docs/results.md, bench/time_to_learn.py, the
dashboard's plots and the fine-tuning protocol all use this rule)."""

from __future__ import annotations

import collections

EPISODE_WINDOW = 100  # a goal's latest finished episodes: what the rule, the status line and summary.json average
CONVERGED_RATIO = 1.5


def worst_goal_curve(rows: list[dict], goals: int, ratio: float, window: int = EPISODE_WINDOW) -> dict[str, list]:
    """The worst goal's mean length / mean shortest path over its last `window` episodes, at every
    episode: "frames", "seconds" (since the first episode), "worst_ratio", "goals_counted", and
    "goals_within" (the goals with `window` episodes whose window is within `ratio`).

    Episodes started under a start curriculum are left out, as the stopping rule leaves them out. Without a
    curriculum, the curve begins once each of the `goals` training goals has finished an episode. With one,
    it begins at the first episode from a goal's own starts, over the goals past the curriculum so far.
    """
    windows: dict[tuple[str, int], collections.deque] = collections.defaultdict(
        lambda: collections.deque(maxlen=window)
    )
    needed = 1 if any(row.get("curriculum") for row in rows) else goals
    curve: dict[str, list] = {"frames": [], "seconds": [], "worst_ratio": [], "goals_counted": [], "goals_within": []}
    start = rows[0]["wall"]
    for row in rows:
        if row.get("curriculum"):  # started near its goal: not the run's own start distribution
            continue
        windows[(row["scene"], row["goal"])].append((row["length"], row["shortest"]))
        if len(windows) < needed:
            continue
        curve["frames"].append(row["frames"])
        curve["seconds"].append(row["wall"] - start)
        ratios = [sum(e[0] for e in w) / max(sum(e[1] for e in w), 1) for w in windows.values()]
        curve["worst_ratio"].append(max(ratios))
        curve["goals_counted"].append(len(windows))
        full = (len(w) == window for w in windows.values())
        curve["goals_within"].append(sum(r <= ratio and f for r, f in zip(ratios, full)))
    return curve


def first_within(curve: dict[str, list], goals: int) -> dict[str, dict[str, float]]:
    """For each number of goals, the frames and seconds at which that many first had their last
    episodes (the curve's window) within the ratio (absent: never)."""
    first: dict[str, dict[str, float]] = {}
    for frames, seconds, within in zip(curve["frames"], curve["seconds"], curve["goals_within"]):
        for k in range(1, min(within, goals) + 1):
            first.setdefault(str(k), {"frames": frames, "seconds": round(seconds, 1)})
    return first
