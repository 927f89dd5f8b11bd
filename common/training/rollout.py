"""Rollouts: acting in the vector env, and the loss and gradients of one rollout.

One definition serves every trainer: `compute_update` is the one learning step. The in-process Hogwild
workers collect and learn in the same thread (`TrainingState.learn`). A distributed actor in gradient mode
collects and computes the update, then pushes it. In rollout mode it pushes the rollout itself and the
learner takes the same learning step on it.

A rollout holds state *ids* (indices into the feature table built from the scene files), so it can travel
by reference: the learner loads the same scenes and looks the features up itself. A rollout that carries
feature vectors instead (by value) is accepted everywhere too. Ids are looked up in an `input_table`: the
feature table as a tensor on the network's device, in the number format its matrix products read.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch

from common.agents.losses import (
    LossTargets,
    LossTerms,
    discounted_returns,
    successor_returns,
    vtrace_targets,
)
from common.agents.networks import AgentOutput
from common.agents.optim import clip_per_tensor
from common.env.episodes import Episode
from common.env.vector import VectorNavigationEnv
from common.training.config import TrainConfig
from common.training.precision import compute, uses_bf16

EpisodeCallback = Callable[[Episode], None]
# (actions, the env's step info, done, policy version): what a tracer sees after every step
StepCallback = Callable[[np.ndarray, dict, np.ndarray, int], None]


@dataclasses.dataclass
class Rollout:
    """T steps of B envs. The four observation fields hold int64 ids (..., history) or float32
    features (..., history, D); everything else is the same either way."""

    states: np.ndarray  # (T, B, H) the observation each action was chosen from
    next_states: np.ndarray  # (T, B, H) the observation after each step; an ended episode's final one
    last_states: np.ndarray  # (B, H) the observation to bootstrap from
    goals: np.ndarray  # (B, H)
    scene_index: np.ndarray  # (B,) int64
    actions: np.ndarray  # (T, B) int64
    rewards: np.ndarray  # (T, B) float32
    terminated: np.ndarray  # (T, B) bool: the goal was reached, or a time-limit terminal
    truncated: np.ndarray  # (T, B) bool: cut by the time limit; bootstraps from next_states
    behaviour_logits: np.ndarray  # (T, B, 4) float32: the acting policy, for off-policy correction
    version: int = 0  # the policy version that acted

    @property
    def frames(self) -> int:
        return int(self.actions.size)

    @property
    def by_reference(self) -> bool:
        return np.issubdtype(self.states.dtype, np.integer)

    def by_value(self, feature_table: np.ndarray) -> Rollout:
        """The same rollout with feature vectors in place of ids."""
        if not self.by_reference:
            return self
        look = lambda ids: feature_table[ids]  # noqa: E731
        return dataclasses.replace(
            self,
            states=look(self.states),
            next_states=look(self.next_states),
            last_states=look(self.last_states),
            goals=look(self.goals),
        )

    @staticmethod
    def concatenate(rollouts: list[Rollout]) -> Rollout:
        """Several rollouts of equal length as one wider batch (axis B)."""
        first = rollouts[0]
        if len(rollouts) == 1:
            return first
        time_major = ("states", "next_states", "actions", "rewards", "terminated", "truncated", "behaviour_logits")
        fields = {f: np.concatenate([getattr(r, f) for r in rollouts], axis=1) for f in time_major}
        fields.update(
            {
                f: np.concatenate([getattr(r, f) for r in rollouts], axis=0)
                for f in ("last_states", "goals", "scene_index")
            }
        )
        return Rollout(**fields, version=min(r.version for r in rollouts))


def input_table(feature_table: np.ndarray, precision: str, device: torch.device) -> torch.Tensor:
    """The (S, D) feature table as the networks read it: on their device, and in bfloat16 where autocast would
    round every input to bfloat16 anyway. Looking rows up there moves half the bytes of float32 and skips
    autocast's cast of each batch (docs/benchmarks.md)."""
    dtype = torch.bfloat16 if uses_bf16(precision, device) else torch.float32
    return torch.as_tensor(feature_table).to(device=device, dtype=dtype)


def _observations(array: np.ndarray, table: torch.Tensor | None, device: torch.device) -> torch.Tensor:
    """Ids (..., H) looked up in `table` as (..., H, D); feature vectors (by value) as they are."""
    if np.issubdtype(array.dtype, np.integer):
        ids = torch.as_tensor(array, device=table.device).flatten()
        return table.index_select(0, ids).view(*array.shape, table.shape[1])
    return torch.as_tensor(array, device=device)


class RolloutCollector:
    """Acts with `net` in `env` for t_max steps at a time; reports every finished episode."""

    def __init__(
        self,
        env: VectorNavigationEnv,
        net: torch.nn.Module,
        config: TrainConfig,
        device: torch.device,
        seed: int,
        on_episode: EpisodeCallback,
    ):
        self.env, self.net, self.config, self.device = env, net, config, device
        self.on_episode = on_episode
        self.on_step: StepCallback | None = None  # set by a tracer, once the env has been reset here
        self.rng = torch.Generator().manual_seed(seed)
        self.table = input_table(env.feature_table, config.precision, device)
        self.ids, info = env.reset(seed=seed)
        self.goal_ids = env.goal_ids()
        self.goal = _observations(self.goal_ids, self.table, device)
        self.scene = torch.from_numpy(env.scene_index).to(device)
        self.max_value = np.full(env.num_envs, -np.inf)

    def collect(self, version: int = 0) -> Rollout:
        # one autocast region for the whole rollout: the weights do not change within it, so each is cast
        # to bfloat16 once, and the goals, which stay, are encoded once
        with torch.no_grad(), compute(self.config.precision, self.device):
            return self._collect(version)

    def _collect(self, version: int) -> Rollout:
        env = self.env
        states, actions, rewards, terminated, truncated, next_states, logits = [], [], [], [], [], [], []
        goal_code = self.net.encode_goal(self.goal)
        for _ in range(self.config.t_max):
            out = self.net(_observations(self.ids, self.table, self.device), None, self.scene, goal_code)
            step_logits = out.logits.float().cpu()
            action = torch.multinomial(torch.softmax(step_logits, dim=1), 1, generator=self.rng).squeeze(1).numpy()
            self.max_value = np.maximum(self.max_value, out.value.float().cpu().numpy())
            new_ids, reward, term, trunc, info = env.step(action)
            done = term | trunc
            if self.on_step is not None:
                self.on_step(action, info, done, version)
            after = new_ids.copy()
            if done.any():
                after[done] = info["final_ids"][done]
                for i in np.flatnonzero(done):
                    scene, goal = env.tasks[i]
                    self.on_episode(
                        Episode(
                            scene,
                            goal,
                            int(info["episode_length"][i]),
                            int(info["episode_shortest"][i]),
                            float(info["episode_return"][i]),
                            float(self.max_value[i]),
                            bool(info["curriculum"][i]),
                        )
                    )
                self.max_value[done] = -np.inf
            states.append(self.ids)
            actions.append(action)
            rewards.append(reward.astype(np.float32))
            terminated.append(term.copy())
            truncated.append(trunc.copy())
            next_states.append(after)
            logits.append(step_logits.numpy())
            self.ids = new_ids
            if env.num_envs == 1 and done[0]:
                break  # the reference design ends a rollout at a terminal
        return Rollout(
            states=np.stack(states),
            next_states=np.stack(next_states),
            last_states=self.ids.copy(),
            goals=self.goal_ids.copy(),
            scene_index=env.scene_index.copy(),
            actions=np.stack(actions).astype(np.int64),
            rewards=np.stack(rewards),
            terminated=np.stack(terminated),
            truncated=np.stack(truncated),
            behaviour_logits=np.stack(logits),
            version=version,
        )


def _detached(code: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    return tuple(c.detach() for c in code)


def _float32(out: AgentOutput) -> AgentOutput:
    """The loss is computed in float32 whatever the forward pass ran in."""
    return AgentOutput(*(None if t is None else t.float() for t in out))


def _after_each_step(
    net: torch.nn.Module,
    rollout: Rollout,
    out: AgentOutput,
    boot: AgentOutput,
    table: torch.Tensor | None,
    scenes: torch.Tensor,
    every_step: tuple[torch.Tensor, ...],
) -> AgentOutput:
    """The (detached) outputs for the state after each of the T x B steps. Where an episode went on, that state
    is the one the next step acted from (after the last step, the bootstrap state), whose outputs are already
    computed; only the final states of ended episodes need a forward pass of their own. That saves a whole
    forward pass over the rollout for every successor-feature agent."""
    steps, envs = rollout.actions.shape

    def shifted(now: torch.Tensor | None, last: torch.Tensor | None) -> torch.Tensor | None:
        if now is None or now.dim() == 0:  # absent, or a batch-wide scalar such as the KL
            return None
        now = now.detach().view(steps, envs, *now.shape[1:])
        return torch.cat([now[1:], last.detach()[None]]).flatten(0, 1)

    after = AgentOutput(*(shifted(now, last) for now, last in zip(out, boot)))
    ended = np.flatnonzero(rollout.terminated | rollout.truncated)  # (T, B) flattened as the batch is
    if len(ended):
        rows = torch.as_tensor(ended, device=scenes.device)
        finals = rollout.next_states.reshape(steps * envs, *rollout.next_states.shape[2:])[ended]
        with torch.no_grad():
            theirs = _float32(
                net(_observations(finals, table, scenes.device), None, scenes[rows], tuple(c[rows] for c in every_step))
            )
        for mine, their in zip(after, theirs):
            if mine is not None:
                mine[rows] = their
    return after


def rollout_targets(
    net: torch.nn.Module,
    rollout: Rollout,
    table: torch.Tensor | None,
    config: TrainConfig,
    beta: float = 0.0,
    vtrace: bool = False,
) -> tuple[AgentOutput, LossTargets]:
    """The network's outputs on one rollout's states and what its loss regresses them to (thesis sections 4.1
    and 5.2): n-step or V-trace returns and SF returns. An episode cut by the time limit (`truncated`) is not
    ended by a terminal, so its returns bootstrap from the value (and psi) of the state it was cut in; a
    terminal adds nothing after it. `table` is the `input_table` the rollout's ids index (None for a rollout
    by value)."""
    agent = config.agent_spec
    device = next(net.parameters()).device
    steps, envs = rollout.actions.shape
    gamma = config.gamma
    scene = torch.as_tensor(rollout.scene_index, device=device)
    scenes = scene.repeat(steps)
    rewards = torch.as_tensor(rollout.rewards, device=device)
    done = torch.as_tensor(rollout.terminated, device=device)
    cut = torch.as_tensor(rollout.truncated, device=device)
    successor = agent.successor_features
    with compute(config.precision, device):
        # each env's goal is encoded once, and its code serves all T steps (its gradient sums over them)
        goal_code = net.encode_goal(_observations(rollout.goals, table, device))
        every_step = tuple(c.repeat(steps, *([1] * (c.dim() - 1))) for c in goal_code)
        with torch.no_grad():
            boot = _float32(net(_observations(rollout.last_states, table, device), None, scene, _detached(goal_code)))
        out = _float32(net(_observations(rollout.states, table, device).flatten(0, 1), None, scenes, every_step))
        if successor or cut.any():  # phi of every next state, or values where an episode was cut
            nxt = _after_each_step(net, rollout, out, boot, table, scenes, _detached(every_step))
    # the return of a cut step is r + gamma V(the state it was cut in), and nothing after it is added
    bootstrapped = rewards + gamma * cut * nxt.value.view(steps, envs) if cut.any() else rewards
    ended = done | cut
    advantage = None
    if vtrace and agent.off_policy_correction:
        behaviour = torch.as_tensor(rollout.behaviour_logits, device=device)
        returns, advantage = vtrace_targets(
            behaviour,
            out.logits.detach().view(steps, envs, -1),
            torch.as_tensor(rollout.actions, device=device),
            bootstrapped,
            gamma * (~ended).to(rewards.dtype),
            out.value.detach().view(steps, envs),
            boot.value,
        )
        advantage = advantage.flatten()
    else:
        returns = discounted_returns(bootstrapped, ended, boot.value, gamma)
    sf_returns = None
    if successor:
        next_phi = nxt.phi.view(steps, envs, -1) + gamma * cut[..., None] * nxt.psi.view(steps, envs, -1)
        sf_returns = successor_returns(next_phi, ended, boot.psi, gamma).flatten(0, 1)
    targets = LossTargets(
        actions=torch.as_tensor(rollout.actions, device=device).flatten(),
        returns=returns.flatten(),
        advantage=advantage,
        sf_returns=sf_returns,
        rewards=rewards.flatten(),  # omega regresses the step's own reward, never a bootstrapped value
        next_phi=nxt.phi if successor else None,
        next_psi=nxt.psi if successor else None,
        done=done.flatten(),
        gamma=gamma,
        beta=beta,
    )
    return out, targets


def rollout_loss(
    net: torch.nn.Module,
    rollout: Rollout,
    table: torch.Tensor | None,
    config: TrainConfig,
    beta: float = 0.0,
    vtrace: bool = False,
) -> LossTerms:
    """The agent's loss on one rollout, against its `rollout_targets`."""
    out, targets = rollout_targets(net, rollout, table, config, beta, vtrace)
    terms = config.agent_spec.loss(out, targets, config.loss_weights)
    if config.loss_reduction == "mean":  # the summed terms per frame; the successor term is a mean already
        frames = rollout.frames
        policy, value = terms.policy / frames, terms.value / frames
        total = terms.total - terms.policy - terms.value + policy + value
        terms = dataclasses.replace(terms, total=total, policy=policy, value=value)
    return terms


@dataclasses.dataclass(frozen=True)
class Update:
    """One learning step's worth of change, from one rollout: what the shared RMSProp applies."""

    grads: list[torch.Tensor | None]  # per parameter, in `net.parameters()` order; None: it took no part
    frames: int
    kl: float | None  # the bottleneck's KL (agents with one), for the dual ascent on beta
    losses: dict[str, float]  # the loss terms, for the status line and the dashboard


class Relabelling(Protocol):
    """What gives a rollout a second set of goals (common/training/hindsight.py)."""

    def relabel(self, rollout: Rollout) -> Rollout | None: ...


def compute_update(
    net: torch.nn.Module,
    rollout: Rollout,
    table: torch.Tensor | None,
    config: TrainConfig,
    beta: float = 0.0,
    vtrace: bool = False,
    hindsight: Relabelling | None = None,
) -> Update:
    """Per-tensor clipped gradients of `rollout_loss` with respect to `net`'s parameters (None where a
    parameter took no part, such as another scene's branch). With `hindsight`, the loss adds that of the
    rollout's relabelled copy, off-policy corrected where the agent allows it; the losses reported stay the
    rollout's own."""
    loss = rollout_loss(net, rollout, table, config, beta, vtrace)
    total = loss.total
    relabelled = hindsight.relabel(rollout) if hindsight is not None else None
    if relabelled is not None:
        total = total + rollout_loss(net, relabelled, table, config, beta, vtrace=True).total
    params = list(net.parameters())
    # autograd.grad, not backward(): nothing lands in `.grad`, so the learner's threads can all compute on the
    # one shared network at once
    found = iter(torch.autograd.grad(total, [p for p in params if p.requires_grad], allow_unused=True))
    grads = clip_per_tensor([next(found) if p.requires_grad else None for p in params], config.grad_clip)
    return Update(grads, rollout.frames, loss.kl.item() if loss.kl is not None else None, loss.scalars())
