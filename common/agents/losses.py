"""A3C and successor-feature learning rules (thesis chapters 4 to 8), over rollouts of T steps for B envs.

Everything is summed over the rollout like the reference code, except the successor-feature term,
which is a mean over steps, envs and feature dimensions. Every agent's loss has one signature,
``loss(out, targets, weights) -> LossTerms``, so its row in `common/agents/registry.py` names it.
"""

from __future__ import annotations

import dataclasses

import torch
from torch.nn import functional as F

from common.agents.networks import AgentOutput


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """The coefficients of the loss terms (an agent's defaults are in its row of the registry)."""

    entropy: float = 0.01
    value: float = 0.25  # 0.5 * l2_loss = 0.25 * sum of squares
    successor: float = 0.0005  # 0.005 for sfdp
    info_budget: float = 0.2  # I_c of the variational bottleneck
    hybrid_lambda: float = 1e-8  # usf-hybrid's weight of A_psi in its advantage


@dataclasses.dataclass(frozen=True)
class LossTargets:
    """What one rollout gives a loss, on flattened (T*B) samples."""

    actions: torch.Tensor  # (N,) the actions taken
    returns: torch.Tensor  # (N,) n-step or V-trace value targets
    advantage: torch.Tensor | None = None  # (N,) V-trace's importance-weighted advantage; None: R - V
    sf_returns: torch.Tensor | None = None  # (N, 512) successor-feature returns, for agents with psi
    rewards: torch.Tensor | None = None  # (N,) what omega regresses (pre-trained successor agents)
    next_phi: torch.Tensor | None = None  # (N, 512) phi of the state after each step
    next_psi: torch.Tensor | None = None  # (N, 512) psi of the state after each step
    done: torch.Tensor | None = None  # (N,) the step ended the episode at a terminal
    gamma: float = 0.99
    beta: float = 0.0  # the bottleneck's Lagrange multiplier


def discounted_returns(
    rewards: torch.Tensor, done: torch.Tensor, bootstrap: torch.Tensor, gamma: float
) -> torch.Tensor:
    """n-step returns R_t = r_t + gamma R_{t+1}, cut where an episode ended; (T, B, ...) in, same out.

    ``done[t]`` marks that the step from t ended the episode, so nothing after it is added: a terminal, or
    a time-limit truncation whose ``rewards[t]`` already includes gamma V(the state it was cut in), as
    `common.training.rollout.rollout_targets` adds it; ``bootstrap`` (B, ...) is the value of the state
    after the last step.
    """
    returns = torch.empty_like(rewards)
    running = bootstrap
    keep = (~done).to(rewards.dtype)
    for t in range(rewards.shape[0] - 1, -1, -1):
        mask = keep[t].view(-1, *([1] * (rewards.dim() - 2)))
        running = rewards[t] + gamma * mask * running
        returns[t] = running
    return returns


def successor_returns(
    next_phi: torch.Tensor, done: torch.Tensor, bootstrap_psi: torch.Tensor, gamma: float
) -> torch.Tensor:
    """R_psi(t) = phi(s_{t+1}) + gamma R_psi(t+1): phi of the next state, the goal's included at a terminal."""
    return discounted_returns(next_phi, done, bootstrap_psi, gamma)


def vtrace_targets(
    behaviour_logits: torch.Tensor,
    target_logits: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    discounts: torch.Tensor,
    values: torch.Tensor,
    bootstrap: torch.Tensor,
    rho_bar: float = 1.0,
    c_bar: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """V-trace (Espeholt et al. 2018, Eq. 1) for (T, B) rollouts: the value targets v_s and the policy
    advantages rho_s (r_s + gamma v_{s+1} - V(x_s)). ``discounts`` is gamma where the episode goes on and 0
    where it ended. On-policy (equal logits) both reduce to the n-step return and R - V."""
    log_rho = F.log_softmax(target_logits, -1).gather(-1, actions[..., None]).squeeze(-1) - F.log_softmax(
        behaviour_logits, -1
    ).gather(-1, actions[..., None]).squeeze(-1)
    rho = log_rho.exp()
    clipped_rho, c = rho.clamp(max=rho_bar), rho.clamp(max=c_bar)
    next_values = torch.cat([values[1:], bootstrap[None]], dim=0)
    deltas = clipped_rho * (rewards + discounts * next_values - values)
    corrections = torch.empty_like(values)
    running = torch.zeros_like(bootstrap)
    for t in range(values.shape[0] - 1, -1, -1):
        running = deltas[t] + discounts[t] * c[t] * running
        corrections[t] = running
    vs = values + corrections
    next_vs = torch.cat([vs[1:], bootstrap[None]], dim=0)
    return vs, clipped_rho * (rewards + discounts * next_vs - values)


@dataclasses.dataclass
class LossTerms:
    total: torch.Tensor
    policy: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    successor: torch.Tensor
    kl: torch.Tensor | None

    def scalars(self) -> dict[str, float]:
        out = {
            "loss": self.total.item(),
            "policy_loss": self.policy.item(),
            "value_loss": self.value.item(),
            "entropy": self.entropy.item(),
            "sf_loss": self.successor.item(),
        }
        if self.kl is not None:
            out["kl"] = self.kl.item()
        return out


def policy_loss(
    logits: torch.Tensor, actions: torch.Tensor, advantage: torch.Tensor, entropy_weight: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """-sum[log pi(a) * advantage + entropy_weight * H(pi)], and the per-sample entropy."""
    log_probs = F.log_softmax(logits, dim=1)
    entropy = -(log_probs.exp() * log_probs).sum(dim=1)
    return -(log_probs.gather(1, actions[:, None]).squeeze(1) * advantage + entropy_weight * entropy).sum(), entropy


def a3c_loss(out: AgentOutput, targets: LossTargets, weights: LossWeights) -> LossTerms:
    """The combined loss: policy with entropy, value, SF regression (agents with psi), bottleneck (agents
    with a KL). The policy's advantage is R - V unless the targets carry one (V-trace's)."""
    returns = targets.returns
    advantage = targets.advantage if targets.advantage is not None else returns - out.value.detach()
    policy, entropy = policy_loss(out.logits, targets.actions, advantage, weights.entropy)
    value = weights.value * (returns - out.value).pow(2).sum()
    successor = torch.zeros((), device=returns.device)
    if out.psi is not None and targets.sf_returns is not None:
        successor = weights.successor * (targets.sf_returns - out.psi).pow(2).mean()
    total = policy + value + successor
    if out.kl is not None:
        total = total + targets.beta * (out.kl - weights.info_budget)
    return LossTerms(total, policy, value, entropy.mean().detach(), successor, out.kl)


def dual_ascent_beta(beta: float, kl: float, info_budget: float, step: float) -> float:
    """beta <- max(0, beta + step * (KL - I_c)): the Lagrange multiplier of the bottleneck's constraint."""
    return max(0.0, beta + step * (kl - info_budget))


def psi_advantage(
    next_phi: torch.Tensor,
    next_psi: torch.Tensor,
    psi: torch.Tensor,
    omega: torch.Tensor,
    done: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """usf-ma's A_psi = [phi(s_{t+1}) + gamma psi(s_{t+1}) - psi(s_t)] . omega, no bootstrap at a terminal."""
    keep = (~done).to(next_psi.dtype)[:, None]
    return ((next_phi + gamma * keep * next_psi - psi) * omega).sum(dim=1)


def pretrained_successor_loss(
    out: AgentOutput, targets: LossTargets, weights: LossWeights, hybrid: bool = False
) -> LossTerms:
    """usf-ma (Algorithm 12) and, with `hybrid`, usf-hybrid (Algorithm 13).

    A_psi = [phi(s_{t+1}) + gamma psi(s_{t+1}) - psi(s_t)] . omega, the successor-feature TD error seen
    through the reward vector; the hybrid uses lambda A_psi + (R - V). psi regresses its return
    (weight `successor`, 0.1 here), the hybrid's value head the n-step return (weight `value`), and omega
    keeps regressing rewards on phi (Eq. 6.6).
    """
    returns, next_phi = targets.returns, targets.next_phi
    advantage = psi_advantage(
        next_phi, targets.next_psi, out.psi.detach(), out.omega.detach(), targets.done, targets.gamma
    )
    value = torch.zeros((), device=returns.device)
    if hybrid:
        advantage = weights.hybrid_lambda * advantage + (returns - out.value.detach())
        value = weights.value * (returns - out.value).pow(2).sum()
    policy, entropy = policy_loss(out.logits, targets.actions, advantage, weights.entropy)
    successor = weights.successor * (targets.sf_returns - out.psi).pow(2).mean()
    reward_regression = ((next_phi * out.omega).sum(dim=1) - targets.rewards).pow(2).mean()
    total = policy + value + successor + reward_regression
    return LossTerms(total, policy, value, entropy.mean().detach(), successor, None)
