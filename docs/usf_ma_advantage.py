"""Why usf-ma collapses (docs/agents.md): the scale of its advantage A_psi at the start of training, and of
the reward that phi(s') . omega predicts, against the environment's real rewards; then, per training goal,
that predicted reward over every state of the scene, split by whether Algorithm 11's expert paths ever
step into the state (only those states constrain omega's reward regression).

    python docs/usf_ma_advantage.py --scenes scenes/tiny --pretrained runs/pretrained.pt [--rollouts 20]

The pre-trained file comes from `usfnav pretrain --scenes scenes/tiny --history 1 --out runs/pretrained.pt`.
Rollouts are collected by the freshly built agent with its training settings (history 1, 32 batched envs).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from common.agents.losses import psi_advantage
from common.agents.pretrain import expert_transitions
from common.env.rules import REWARD_SCHEMES
from common.env.vector import VectorNavigationEnv
from common.scenes.format import Scene, load_scene, scene_paths
from common.training.config import load_config
from common.training.rollout import RolloutCollector
from common.training.state import build_agent


def advantage_scale(agent: str, scenes, pretrained: str, rollouts: int) -> dict[str, float]:
    config = load_config(
        None, {"agent": agent, "history": 1, "workers": 1, "envs_per_worker": 32, "pretrained": pretrained}
    )
    net, tables = build_agent(config, scenes)
    tasks = [(s, g) for s, scene in enumerate(scenes) for g in scene.training_goals]
    env = VectorNavigationEnv(
        scenes, [tasks[k % len(tasks)] for k in range(config.envs_per_worker)], history=1, input_tables=tables
    )
    collector = RolloutCollector(env, net, config, torch.device("cpu"), seed=0, on_episode=lambda episode: None)
    advantages, predicted, rewards, steps_only = [], [], [], []
    for _ in range(rollouts):
        rollout = collector.collect()
        steps = rollout.actions.shape[0]
        goal = torch.from_numpy(tables[0][rollout.goals]).repeat(steps, 1, 1)
        scene = torch.as_tensor(rollout.scene_index).repeat(steps)
        with torch.no_grad():
            now = net(torch.from_numpy(tables[0][rollout.states]).flatten(0, 1), goal, scene)
            after = net(torch.from_numpy(tables[0][rollout.next_states]).flatten(0, 1), goal, scene)
        done = torch.from_numpy(rollout.terminated).flatten()
        advantages.append(psi_advantage(after.phi, after.psi, now.psi, now.omega, done, config.gamma))
        predicted.append((after.phi * now.omega).sum(dim=1))
        rewards.append(torch.from_numpy(rollout.rewards).flatten())
        steps_only.append(~done)
    a, p, r, mid = torch.cat(advantages), torch.cat(predicted), torch.cat(rewards), torch.cat(steps_only)
    # away from the goal every real reward is the same step penalty, so any spread there is prediction noise
    return {
        "A_psi sd": a.std().item(),
        "predicted reward sd, non-goal steps": p[mid].std().item(),
        "real reward sd, non-goal steps": r[mid].std().item(),
        "real reward mean": r.mean().item(),
    }


def predicted_reward_by_coverage(scene: Scene, pretrained: str) -> list[str]:
    """Per training goal: phi(s) . omega(goal) over every state s, at the goal and elsewhere."""
    reward = REWARD_SCHEMES["training"]
    config = load_config(None, {"agent": "usf-ma", "history": 1, "pretrained": pretrained})
    net, tables = build_agent(config, [scene])
    frames = torch.from_numpy(tables[0])
    expert = expert_transitions([scene], [(0, g) for g in scene.training_goals], history=1)
    lines = []
    with torch.no_grad():
        phi = net.autoencoder.phi(frames)
        for goal in scene.training_goals:
            predicted = (phi * net.omega_net(frames[[goal]])).sum(dim=1).numpy()
            covered = np.zeros(len(predicted), dtype=bool)
            covered[expert["next"][expert["goal"][:, 0] == goal, -1]] = True
            covered[goal] = False
            uncovered = ~covered
            uncovered[goal] = False
            lines.append(
                f"goal {goal:3d}: predicted {predicted[goal]:.2f} at the goal (real {reward.goal:g}); off the goal, "
                f"real {reward.step:g}:"
                f" on {covered.sum()} expert-path states mean {predicted[covered].mean():+.2f} sd "
                f"{predicted[covered].std():.2f},"
                f" on {uncovered.sum()} states no expert path enters mean {predicted[uncovered].mean():+.2f} sd "
                f"{predicted[uncovered].std():.2f} max {predicted[uncovered].max():.2f}"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", required=True, help="folder of scene dumps with observations (one scene is used)")
    parser.add_argument("--pretrained", required=True, help="file written by usfnav pretrain --history 1")
    parser.add_argument("--rollouts", type=int, default=20, help="5-step rollouts of 32 envs per agent")
    args = parser.parse_args()
    torch.manual_seed(0)
    np.random.seed(0)
    scenes = [load_scene(scene_paths(args.scenes)[0])]
    for agent in ("usf-ma", "usf-hybrid"):
        figures = advantage_scale(agent, scenes, args.pretrained, args.rollouts)
        print(f"{agent:10s} " + "  ".join(f"{k} {v:.4f}" for k, v in figures.items()))
    print("\n".join(predicted_reward_by_coverage(scenes[0], args.pretrained)))


if __name__ == "__main__":
    main()
