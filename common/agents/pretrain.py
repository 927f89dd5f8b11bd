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
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from common.agents.networks import HIDDEN, conv_tower, init_uniform
from common.env.expert import ShortestPathExpert
from common.env.rules import REWARD_SCHEMES
from common.scenes.format import Scene


class StateAutoencoder(nn.Module):
    def __init__(self, history: int, side: int = 110):
        super().__init__()
        if side != 110:
            raise ValueError("the autoencoder is laid out for 110x110 frames")
        self.history, self.side = history, side
        self.encoder = init_uniform(nn.Sequential(conv_tower(history), nn.Linear(3200, HIDDEN)))
        self.decoder = init_uniform(
            nn.Sequential(
                nn.Linear(HIDDEN, 3200),
                nn.LeakyReLU(0.2),
                nn.Unflatten(1, (128, 5, 5)),
                nn.ConvTranspose2d(128, 64, 3, 2, output_padding=1),
                nn.LeakyReLU(0.2),
                nn.ConvTranspose2d(64, 32, 4, 2),
                nn.LeakyReLU(0.2),
                nn.ConvTranspose2d(32, history, 8, 4, output_padding=2),
            )
        )
        self.forward_model = init_uniform(
            nn.Sequential(nn.Linear(HIDDEN + 4, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN))
        )
        self.inverse_model = init_uniform(nn.Sequential(nn.Linear(2 * HIDDEN, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, 4)))

    def phi(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, history, side*side) -> (B, 512)."""
        return self.encoder(frames.view(frames.shape[0], self.history, self.side, self.side))

    def decode(self, phi: torch.Tensor) -> torch.Tensor:
        return self.decoder(phi).flatten(2)

    def losses(self, state, action, next_state) -> dict[str, torch.Tensor]:
        phi, phi_next = self.phi(state), self.phi(next_state)
        predicted_next = self.forward_model(torch.cat([phi, F.one_hot(action, 4).float()], dim=1))
        return {
            "reconstruction": F.mse_loss(self.decode(phi), state),
            "forward_dynamics": F.mse_loss(self.decode(predicted_next), next_state),
            "inverse_dynamics": F.cross_entropy(self.inverse_model(torch.cat([phi, phi_next], dim=1)), action),
        }


class OmegaNetwork(nn.Module):
    """Goal frames -> the reward vector omega (three convolutions, then two dense layers)."""

    def __init__(self, history: int, side: int = 110):
        super().__init__()
        self.history, self.side = history, side
        self.net = init_uniform(
            nn.Sequential(conv_tower(history), nn.Linear(3200, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN))
        )

    def forward(self, goal_frames: torch.Tensor) -> torch.Tensor:
        return self.net(goal_frames.view(goal_frames.shape[0], self.history, self.side, self.side))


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
