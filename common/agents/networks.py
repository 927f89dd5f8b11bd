"""The agents' networks, each defined once; the trainer, actors, learner and evaluators all build them
through the agents' rows in `common/agents/registry.py`.

Every network maps a batch of (state history, goal history, scene index) to an :class:`AgentOutput`.
Inputs are (B, history, D) rows of a scene's feature table; D and the history length come from the scene
files and the config, never from constants. Layers shared by all scenes come first, then one branch of
scene-specific layers per scene, as in the reference code.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from common.scenes.format import NUM_ACTIONS

HIDDEN = 512


class AgentOutput(NamedTuple):
    logits: torch.Tensor  # (B, NUM_ACTIONS)
    value: torch.Tensor  # (B,)
    psi: torch.Tensor | None = None  # (B, 512) successor features
    phi: torch.Tensor | None = None  # (B, 512) state features the SF return accumulates
    kl: torch.Tensor | None = None  # scalar: the variational bottleneck's mean KL
    omega: torch.Tensor | None = None  # (B, 512) reward vector, for agents that regress rewards on phi


def linear(fan_in: int, fan_out: int) -> nn.Linear:
    """A dense layer with the reference's U(-1/sqrt(fan_in), +1/sqrt(fan_in)) init for weight and bias."""
    layer = nn.Linear(fan_in, fan_out)
    bound = 1.0 / math.sqrt(fan_in)
    nn.init.uniform_(layer.weight, -bound, bound)
    nn.init.uniform_(layer.bias, -bound, bound)
    return layer


def per_scene(branches: nn.ModuleList, scene: torch.Tensor, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Run each sample through its own scene's branch; a batch may mix scenes."""
    scenes = torch.unique(scene)
    if len(scenes) == 1:
        return branches[int(scenes[0])](*inputs)
    order, outputs = [], []
    for s in scenes.tolist():
        idx = torch.nonzero(scene == s, as_tuple=True)[0]
        order.append(idx)
        outputs.append(branches[s](*(x[idx] for x in inputs)))
    inverse = torch.argsort(torch.cat(order))
    return tuple(torch.cat(parts)[inverse] for parts in zip(*outputs))


class ZhuBranch(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc3, self.policy, self.value = linear(HIDDEN, HIDDEN), linear(HIDDEN, NUM_ACTIONS), linear(HIDDEN, 1)

    def forward(self, fused):
        h = F.relu(self.fc3(fused))
        return self.policy(h), self.value(h).squeeze(-1)


class Zhu(nn.Module):
    """Zhu et al.'s deep siamese actor-critic: one encoder for state and goal, fused, then per-scene heads."""

    def __init__(self, feature_dim: int, history: int, num_scenes: int):
        super().__init__()
        self.siamese = linear(feature_dim * history, HIDDEN)
        self.fusion = linear(2 * HIDDEN, HIDDEN)
        self.branches = nn.ModuleList(ZhuBranch() for _ in range(num_scenes))

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.siamese(x.flatten(1)))

    def encode_goal(self, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return (self.encode(goal),)

    def forward(self, state, goal, scene, goal_code: tuple[torch.Tensor, ...] | None = None) -> AgentOutput:
        (embedded_goal,) = goal_code or self.encode_goal(goal)
        fused = F.relu(self.fusion(torch.cat([self.encode(state), embedded_goal], dim=1)))
        logits, value = per_scene(self.branches, scene, fused)
        return AgentOutput(logits, value)


def init_uniform(module: nn.Module) -> nn.Module:
    """The reference's U(+-1/sqrt(fan_in)) init for every dense and (transposed) convolutional layer."""
    for layer in module.modules():
        if isinstance(layer, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
            if isinstance(layer, nn.ConvTranspose2d):  # weight is (in, out, kh, kw)
                fan_in = layer.weight.shape[0] * layer.kernel_size[0] * layer.kernel_size[1]
            else:
                fan_in = layer.weight[0].numel()
            bound = 1.0 / math.sqrt(fan_in)
            nn.init.uniform_(layer.weight, -bound, bound)
            nn.init.uniform_(layer.bias, -bound, bound)
    return module


def conv_tower(channels: int) -> nn.Sequential:
    """Stacked 110x110 frames -> 3200 values: the CNN agents' convolutions (8x8/4 32, 4x4/2 64, 3x3/2 128)."""
    return init_uniform(
        nn.Sequential(
            nn.Conv2d(channels, 32, 8, 4),
            nn.LeakyReLU(0.2),
            nn.Conv2d(32, 64, 4, 2),
            nn.LeakyReLU(0.2),
            nn.Conv2d(64, 128, 3, 2),
            nn.LeakyReLU(0.2),
            nn.Flatten(),
        )
    )


class ZhuCNN(Zhu):
    """Zhu's head on a siamese CNN over stacked 110x110 grey frames (thesis ch. 4.2.1)."""

    def __init__(self, feature_dim: int, history: int, num_scenes: int, side: int = 110):
        super().__init__(1, 1, num_scenes)
        if feature_dim != side * side:
            raise ValueError(
                f"zhu-cnn reads {side}x{side} grey frames ({side * side} values), the input table has {feature_dim}"
            )
        self.side = side
        self.conv = conv_tower(history)
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, history, side, side)).shape[1]
        self.siamese = linear(flat, HIDDEN)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        frames = x.view(x.shape[0], x.shape[1], self.side, self.side)
        return F.relu(self.siamese(self.conv(frames)))


class SuccessorBranch(nn.Module):
    """Per-scene fc3, successor features psi, and the policy (optionally fed psi with its gradient stopped)."""

    def __init__(self, psi_dependent_policy: bool):
        super().__init__()
        self.fc3, self.psi = linear(HIDDEN, HIDDEN), linear(HIDDEN, HIDDEN)
        self.psi_dependent_policy = psi_dependent_policy
        if psi_dependent_policy:
            self.policy_hidden = linear(2 * HIDDEN, HIDDEN)
        self.policy = linear(HIDDEN, NUM_ACTIONS)

    def forward(self, fused):
        h = F.relu(self.fc3(fused))
        psi = self.psi(h)
        if self.psi_dependent_policy:  # SFDP: no policy gradient reaches the psi head
            h = F.relu(self.policy_hidden(torch.cat([h, psi.detach()], dim=1)))
        return self.policy(h), psi


class UniversalSuccessor(nn.Module):
    """USF-A3C (`usf`) and SFDP (`sfdp`): V = psi . omega, phi the siamese embedding of the state.

    The siamese encoder (fc then a linear layer to phi) is shared by state and goal; omega is an MLP on
    the goal embedding. V is trained by the A3C value loss, so both psi and omega learn from returns,
    and psi also regresses its successor-feature return.
    """

    def __init__(self, feature_dim: int, history: int, num_scenes: int, psi_dependent_policy: bool):
        super().__init__()
        self.fc1 = linear(feature_dim * history, HIDDEN)
        self.embed = linear(HIDDEN, self.embedding_width())
        self.omega_hidden, self.omega_out = linear(HIDDEN, HIDDEN), linear(HIDDEN, HIDDEN)
        self.fusion = linear(2 * HIDDEN, HIDDEN)
        self.branches = nn.ModuleList(SuccessorBranch(psi_dependent_policy) for _ in range(num_scenes))

    def embedding_width(self) -> int:
        return HIDDEN

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.embed(F.relu(self.fc1(x.flatten(1))))

    def omega(self, goal_code: torch.Tensor) -> torch.Tensor:
        return self.omega_out(F.relu(self.omega_hidden(goal_code)))

    def heads(self, phi_state, goal_fusion, goal_code, scene, kl=None) -> AgentOutput:
        fused = F.relu(self.fusion(torch.cat([phi_state, goal_fusion], dim=1)))
        logits, psi = per_scene(self.branches, scene, fused)
        value = (psi * self.omega(goal_code)).sum(dim=1)
        return AgentOutput(logits, value, psi, phi_state, kl)

    def encode_goal(self, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return (self.encode(goal),)

    def forward(self, state, goal, scene, goal_code: tuple[torch.Tensor, ...] | None = None) -> AgentOutput:
        (phi_goal,) = goal_code or self.encode_goal(goal)
        return self.heads(self.encode(state), phi_goal, phi_goal, scene)


class VUSFA(UniversalSuccessor):
    """SFDP with a variational siamese bottleneck (thesis ch. 8).

    The encoder gives mu and sigma (softplus keeps sigma positive); fusion and phi use the means, omega
    the reparameterised goal sample z = mu + eps * sigma (the mean when not training). ``kl`` is
    0.5 * mean(mu^2 + sigma^2 - log sigma^2 - 1) over state and goal codes.

    sigma starts at INITIAL_SIGMA through its bias. With a zero bias it would start at softplus(0) = 0.69,
    while mu differs between states by about 0.04, so omega would see almost only noise and learn little
    about the goal; the bottleneck's beta, not the init, is what should widen sigma.
    """

    INITIAL_SIGMA = 0.05

    def __init__(self, feature_dim: int, history: int, num_scenes: int):
        super().__init__(feature_dim, history, num_scenes, psi_dependent_policy=True)
        with torch.no_grad():
            self.embed.bias[HIDDEN:].fill_(math.log(math.expm1(self.INITIAL_SIGMA)))

    def embedding_width(self) -> int:
        return 2 * HIDDEN

    def gaussian(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, raw = self.encode(x).chunk(2, dim=1)
        return mu, F.softplus(raw) + 1e-4

    def encode_goal(self, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.gaussian(goal)

    def forward(self, state, goal, scene, goal_code: tuple[torch.Tensor, ...] | None = None) -> AgentOutput:
        (mu_s, sigma_s), (mu_g, sigma_g) = self.gaussian(state), goal_code or self.encode_goal(goal)
        z_goal = mu_g + torch.randn_like(sigma_g) * sigma_g if self.training else mu_g
        mus, sigmas = torch.cat([mu_s, mu_g]), torch.cat([sigma_s, sigma_g])
        kl = 0.5 * (mus.pow(2) + sigmas.pow(2) - torch.log(sigmas.pow(2)) - 1).mean()
        return self.heads(mu_s, mu_g, z_goal, scene, kl)


class StateAutoencoder(nn.Module):
    """usf-ma's and usf-hybrid's state representation phi: a convolutional autoencoder over stacked grey
    frames, with forward- and inverse-dynamics heads for its pre-training losses (Eq. 6.4)."""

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
            nn.Sequential(nn.Linear(HIDDEN + NUM_ACTIONS, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN))
        )
        self.inverse_model = init_uniform(
            nn.Sequential(nn.Linear(2 * HIDDEN, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, NUM_ACTIONS))
        )

    def phi(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, history, side*side) -> (B, 512)."""
        return self.encoder(frames.view(frames.shape[0], self.history, self.side, self.side))

    def decode(self, phi: torch.Tensor) -> torch.Tensor:
        return self.decoder(phi).flatten(2)

    def losses(self, state, action, next_state) -> dict[str, torch.Tensor]:
        phi, phi_next = self.phi(state), self.phi(next_state)
        predicted_next = self.forward_model(torch.cat([phi, F.one_hot(action, NUM_ACTIONS).float()], dim=1))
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


class PretrainedBranch(nn.Module):
    def __init__(self, value_head: bool):
        super().__init__()
        self.fc3, self.psi, self.policy = linear(HIDDEN, HIDDEN), linear(HIDDEN, HIDDEN), linear(HIDDEN, NUM_ACTIONS)
        self.value = linear(HIDDEN, 1) if value_head else None

    def forward(self, fused):
        h = F.relu(self.fc3(fused))
        value = self.value(h).squeeze(-1) if self.value is not None else torch.zeros(h.shape[0], device=h.device)
        return self.policy(h), self.psi(h), value


class PretrainedSuccessor(nn.Module):
    """USF-A3C of Ma et al. (`usf-ma`) and the hybrid (`usf-hybrid`) on a pre-trained, frozen phi.

    phi comes from the autoencoder of `usfnav pretrain` and never changes; omega starts from its
    pre-trained reward regression and keeps learning. The advantage is the successor-feature TD error
    projected on omega (and, for the hybrid, plus the usual A3C advantage of its value head).
    """

    def __init__(self, feature_dim: int, history: int, num_scenes: int, pretrained: dict | None, value_head: bool):
        super().__init__()
        if pretrained is None:
            raise ValueError(
                "usf-ma and usf-hybrid need a pre-trained phi and omega: run `usfnav pretrain` and pass --set "
                "pretrained=FILE"
            )
        if pretrained["history"] != history:
            raise ValueError(
                f"the pre-trained representation stacks {pretrained['history']} frames, the config asks for history "
                f"{history}"
            )
        self.autoencoder = StateAutoencoder(history, int(math.isqrt(feature_dim)))
        self.autoencoder.load_state_dict(pretrained["autoencoder"])
        self.autoencoder.requires_grad_(False)
        self.omega_net = OmegaNetwork(history)
        self.omega_net.load_state_dict(pretrained["omega"])
        self.fusion = linear(2 * HIDDEN, HIDDEN)
        self.branches = nn.ModuleList(PretrainedBranch(value_head) for _ in range(num_scenes))
        self.hybrid = value_head

    def encode_goal(self, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.autoencoder.phi(goal), self.omega_net(goal)

    def forward(self, state, goal, scene, goal_code: tuple[torch.Tensor, ...] | None = None) -> AgentOutput:
        phi_goal, omega = goal_code or self.encode_goal(goal)
        phi_state = self.autoencoder.phi(state)
        fused = F.relu(self.fusion(torch.cat([phi_state, phi_goal], dim=1)))
        logits, psi, head_value = per_scene(self.branches, scene, fused)
        value = head_value if self.hybrid else (psi * omega).sum(dim=1)
        return AgentOutput(logits, value, psi, phi_state, None, omega)
