"""One row per agent: everything the trainer, the actor, the learner, the evaluator and the dashboard need to
know about an agent, in one place. Nobody else checks an agent's name.

Adding an agent is one row here plus its network class in `common/agents/networks.py` (docs/agents.md).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence

import numpy as np
from torch import nn

from common.agents.losses import LossTargets, LossTerms, LossWeights, a3c_loss, pretrained_successor_loss
from common.agents.networks import VUSFA, AgentOutput, PretrainedSuccessor, UniversalSuccessor, Zhu, ZhuCNN
from common.scenes.format import Scene

FEATURES = "features"  # the scene's resnet_feature rows
FRAMES = "frames"  # 110x110 grey frames of the scene's observations


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    name: str
    # (feature_dim, history, num_scenes) -> the network; agents built on pre-trained parts also take
    # `pretrained=`, what `usfnav pretrain` saved
    network: Callable[..., nn.Module]
    loss: Callable[[AgentOutput, LossTargets, LossWeights], LossTerms]
    inputs: str = FEATURES
    pretrained: bool = False  # needs `usfnav pretrain`'s phi and omega (config key `pretrained`)
    successor_features: bool = False  # outputs psi and phi: its rollouts also give successor-feature returns
    off_policy_correction: bool = True  # V-trace may correct its returns and advantage (rollout mode)
    bottleneck: bool = False  # a variational bottleneck: its KL, the dual-ascent beta and their curves
    value_coef: float = 0.25  # default weight of the value loss (config key value_coef)
    sf_coef: float = 0.0005  # default weight of the successor-feature loss (config key sf_coef)

    def build(self, feature_dim: int, history: int, num_scenes: int, pretrained: dict | None = None) -> nn.Module:
        if self.pretrained:
            return self.network(feature_dim, history, num_scenes, pretrained=pretrained)
        return self.network(feature_dim, history, num_scenes)

    def input_tables(self, scenes: Sequence[Scene]) -> list[np.ndarray] | None:
        """What each scene feeds the agent: None for its resnet_feature, else one (N, D) table per scene."""
        return [scene.grey_frames() for scene in scenes] if self.inputs == FRAMES else None


AGENTS: dict[str, AgentSpec] = {
    spec.name: spec
    for spec in (
        AgentSpec("zhu", Zhu, a3c_loss),
        AgentSpec("zhu-cnn", ZhuCNN, a3c_loss, inputs=FRAMES),
        AgentSpec(
            "usf-ma",
            functools.partial(PretrainedSuccessor, value_head=False),
            pretrained_successor_loss,
            inputs=FRAMES,
            pretrained=True,
            successor_features=True,
            off_policy_correction=False,  # its advantage is the successor TD error, not R - V
            sf_coef=0.1,
        ),
        AgentSpec(
            "usf-hybrid",
            functools.partial(PretrainedSuccessor, value_head=True),
            functools.partial(pretrained_successor_loss, hybrid=True),
            inputs=FRAMES,
            pretrained=True,
            successor_features=True,
            off_policy_correction=False,
            value_coef=0.5,  # Algorithm 13
            sf_coef=0.1,
        ),
        AgentSpec(
            "usf", functools.partial(UniversalSuccessor, psi_dependent_policy=False), a3c_loss, successor_features=True
        ),
        AgentSpec(
            "sfdp",
            functools.partial(UniversalSuccessor, psi_dependent_policy=True),
            a3c_loss,
            successor_features=True,
            sf_coef=0.005,
        ),
        AgentSpec("vusfa", VUSFA, a3c_loss, successor_features=True, bottleneck=True),
    )
}
AGENT_NAMES = tuple(AGENTS)


def agent_spec(name: str) -> AgentSpec:
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; choose from {', '.join(AGENTS)}")
    return AGENTS[name]


def build_network(
    agent: str, feature_dim: int, history: int, num_scenes: int, pretrained: dict | None = None
) -> nn.Module:
    """The network of an agent, by its name; `pretrained` is what `usfnav pretrain` saved."""
    return agent_spec(agent).build(feature_dim, history, num_scenes, pretrained)
