"""Hindsight goals (Andrychowicz et al. 2017): a rollout also teaches the goal its envs did reach.

With `goal_relabelling = true`, every rollout's envs whose T steps ended no episode are learned from a second
time, as if the state their last step reached had been their goal: the same states and actions, the goal
input replaced, the last step's reward the goal's and the step a terminal. Successor features make such
goals cheap to learn, since only the reward weights of a goal differ (thesis section 5.1). The acting policy
chose those actions for another goal, so the relabelled copy learns with V-trace's off-policy correction
where the agent allows it. Only states of the held-out split's training half become goals
(common/env/goal_split.py), so zero-shot on the held-out split still reports goals never trained on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from common.env.goal_split import training_split
from common.env.rules import reward_scheme
from common.scenes.format import Scene
from common.training.config import TrainConfig, check_goal_split_keys
from common.training.rollout import Rollout


@dataclasses.dataclass(frozen=True)
class HindsightGoals:
    allowed: np.ndarray  # (states of all scenes,) bool, by global state id: may become a relabelled goal
    goal_reward: float  # the training reward of reaching a goal

    def relabel(self, rollout: Rollout) -> Rollout | None:
        """The relabelled copy of `rollout`'s eligible envs, or None where none is: an env is eligible when
        no episode ended in its T steps (so its goal was not reached) and its last step reached, for the first
        time in them (not its first state either), an allowed state."""
        if not rollout.by_reference:
            raise ValueError("goal relabelling needs rollouts of state ids, not of features")
        reached = rollout.next_states[..., -1]  # (T, B) the state after each step
        final = reached[-1]
        # reached before its last step, or where the segment started: no episode starts on its goal
        earlier = (reached[:-1] == final).any(axis=0) | (rollout.states[0, :, -1] == final)
        ended = (rollout.terminated | rollout.truncated).any(axis=0)
        eligible = self.allowed[final] & ~earlier & ~ended  # an env that reached its own goal has ended
        envs = np.flatnonzero(eligible)
        if not len(envs):
            return None
        rewards = rollout.rewards[:, envs].copy()
        rewards[-1] = self.goal_reward
        terminated = np.zeros_like(rollout.terminated[:, envs])
        terminated[-1] = True
        return Rollout(
            states=rollout.states[:, envs],
            next_states=rollout.next_states[:, envs],
            last_states=rollout.last_states[envs],
            goals=np.repeat(final[envs, None], rollout.goals.shape[1], axis=1),
            scene_index=rollout.scene_index[envs],
            actions=rollout.actions[:, envs],
            rewards=rewards,
            terminated=terminated,
            truncated=np.zeros_like(terminated),
            behaviour_logits=rollout.behaviour_logits[:, envs],
            version=rollout.version,
        )


def hindsight_goals(scenes: Sequence[Scene], config: TrainConfig) -> HindsightGoals | None:
    """The run's hindsight goals (None unless `goal_relabelling`): the training split of every scene, by
    global state id in the order the vector env concatenates the scenes."""
    if not config.goal_relabelling:
        return None
    check_goal_split_keys(config)
    allowed = [np.zeros(scene.num_states, dtype=bool) for scene in scenes]
    for scene, mask in zip(scenes, allowed):
        mask[sorted(training_split(scene))] = True
    return HindsightGoals(np.concatenate(allowed), reward_scheme("training").goal)
