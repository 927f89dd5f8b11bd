"""The record of one finished training episode: what the collector reports, the trainer's statistics keep,
an actor's stats message carries, the dashboard draws and metrics.jsonl stores."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Episode:
    scene: int  # index of the scene in the run's scene list
    goal: int  # the goal's state id in that scene
    length: int  # steps taken
    shortest: int  # shortest-path length from the episode's start to the goal
    reward: float  # the episode's summed reward
    max_value: float  # the highest value the acting policy predicted in the episode (-inf: none)
    # started near its goal under a start curriculum (common/env/curriculum.py), not from the run's own start
    # distribution: drawn and logged, but left out of the statistics that the stopping rule and summary read
    curriculum: bool = False
