"""Algorithm 11: pre-train the state representation phi and the reward-vector network omega on expert rollouts.

The state representation is a convolutional autoencoder over stacked grey frames with two auxiliary
heads (Eq. 6.4): reconstruction, forward dynamics (predict the next frames from phi and the action) and
inverse dynamics (predict the action from phi of two consecutive states). omega maps the goal's frames to
a vector such that phi(s_{t+1}) . omega(g) regresses the reward r_t (Eq. 6.6). `usf-ma` and `usf-hybrid`
load the result: phi stays fixed, omega keeps training with the agent.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from common.agents.networks import OmegaNetwork, StateAutoencoder
from common.env.expert import ShortestPathExpert
from common.env.rules import REWARD_SCHEMES
from common.scenes.format import Scene


def expert_transitions(scenes: list[Scene], tasks: list[tuple[int, int]], history: int) -> dict[str, np.ndarray]:
    """Every shortest path from every start to every training goal, as (state, action, reward, next, goal)."""
    reward = REWARD_SCHEMES["training"]
    rows = {"scene": [], "state": [], "action": [], "reward": [], "next": [], "goal": []}
    for s, goal in tasks:
        scene = scenes[s]
        expert = ShortestPathExpert(scene)
        for start in np.flatnonzero(scene.distance[:, goal] > 0):
            frames = [int(start)] * history
            state = int(start)
            while state != goal:
                action = expert.action(state, goal)
                state = int(scene.graph[state, action])
                after = frames[1:] + [state]
                rows["scene"].append(s)
                rows["state"].append(frames)
                rows["action"].append(action)
                rows["reward"].append(reward.goal if state == goal else reward.step)
                rows["next"].append(after)
                rows["goal"].append([goal] * history)
                frames = after
    return {k: np.asarray(v) for k, v in rows.items()}


def pretrain(
    scenes: list[Scene],
    tasks: list[tuple[int, int]],
    tables: list[np.ndarray],
    history: int,
    steps: int,
    batch: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    device: str = "cpu",
    quiet: bool = False,
) -> dict:
    """Train the autoencoder (Eq. 6.4) and omega (Eq. 6.6) on expert rollouts; returns a checkpoint dict."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    data = expert_transitions(scenes, tasks, history)
    offsets = np.concatenate([[0], np.cumsum([len(t) for t in tables])])
    table = torch.from_numpy(np.concatenate(tables)).to(device)
    autoencoder, omega = StateAutoencoder(history).to(device), OmegaNetwork(history).to(device)
    optimiser = torch.optim.Adam(list(autoencoder.parameters()) + list(omega.parameters()), lr=lr)
    gather = lambda key, idx: table[torch.from_numpy(data[key][idx] + offsets[data["scene"][idx]][:, None]).to(device)]  # noqa: E731
    history_of_losses = []
    for _ in tqdm(range(steps), desc="pretraining phi and omega", unit="step", disable=quiet):
        idx = rng.integers(len(data["action"]), size=batch)
        state, next_state, goal = gather("state", idx), gather("next", idx), gather("goal", idx)
        action = torch.from_numpy(data["action"][idx]).to(device)
        reward = torch.from_numpy(data["reward"][idx]).float().to(device)
        losses = autoencoder.losses(state, action, next_state)
        phi_next = autoencoder.phi(next_state).detach()  # omega regresses rewards on a fixed phi
        losses["reward"] = F.mse_loss((phi_next * omega(goal)).sum(dim=1), reward)
        optimiser.zero_grad()
        sum(losses.values()).backward()
        optimiser.step()
        history_of_losses.append({k: v.item() for k, v in losses.items()})
    window = max(1, min(50, steps // 4))  # loss averages over the first and the last steps
    return {
        "autoencoder": {k: v.cpu() for k, v in autoencoder.state_dict().items()},
        "omega": {k: v.cpu() for k, v in omega.state_dict().items()},
        "history": history,
        "steps": steps,
        "transitions": int(len(data["action"])),
        "final_losses": {k: float(np.mean([h[k] for h in history_of_losses[-window:]])) for k in history_of_losses[-1]},
        "first_losses": {k: float(np.mean([h[k] for h in history_of_losses[:window]])) for k in history_of_losses[0]},
    }
