"""How close `usfnav train` comes to what this machine can compute, side by side in one run.

    python bench/compute_bound.py --scenes scenes/thesis [--seconds 60] [--envs 256] [--set KEY=VALUE ...]

The bound: a plain torch copy of the zhu network (written here, not the project's) doing exactly the
network work of one of the trainer's updates, on random inputs of the thesis preset's shape (2304 features x
history 4), with no environment, no feature lookups and no Python in between, on every core: acting for
t_max = 5 steps of `envs` tasks (each goal encoded once, forward passes without gradients), then learning
on those 5 x envs frames (the goals encoded once, forward and backward, the bootstrap values) and one
RMSProp step. In bf16, autocast runs both, once per phase, as the trainer does. Then `usfnav train --agent
zhu` runs on the given scenes with its defaults (and any --set overrides) for the same time, and its
frames/s is compared with both bounds.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import torch
from torch import nn

# this folder's modules, and the repository's packages without an install
sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parent.parent)]

from train_throughput import measure  # noqa: E402

from common.scenes.format import load_scene, scene_paths  # noqa: E402
from common.training.config import parse_overrides  # noqa: E402

T_MAX = 5


class PlainZhu(nn.Module):
    """Zhu et al.'s siamese actor-critic: a shared state/goal encoder, fusion, a policy and value head."""

    def __init__(self, inputs: int):
        super().__init__()
        self.siamese, self.fusion = nn.Linear(inputs, 512), nn.Linear(1024, 512)
        self.fc, self.policy, self.value = nn.Linear(512, 512), nn.Linear(512, 4), nn.Linear(512, 1)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.siamese(x))

    def forward(self, state: torch.Tensor, goal_code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hidden = torch.relu(self.fc(torch.relu(self.fusion(torch.cat([self.encode(state), goal_code], 1)))))
        return self.policy(hidden), self.value(hidden).squeeze(1)


def bound(bf16: bool, seconds: float, envs: int, inputs: int = 2304 * 4) -> float:
    """Frames/s of acting plus learning, one update of T_MAX x `envs` frames at a time, for `seconds`."""
    torch.manual_seed(0)
    net = PlainZhu(inputs)
    optimiser = torch.optim.RMSprop(net.parameters(), lr=7e-4, alpha=0.99, eps=0.1)
    goal, last = torch.randn(envs, inputs), torch.randn(envs, inputs)
    states = torch.randn(T_MAX, envs, inputs)
    returns, actions = torch.randn(T_MAX * envs), torch.randint(0, 4, (T_MAX * envs,))

    def precision():
        return torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    frames, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        with torch.no_grad(), precision():
            code = net.encode(goal)
            for step in range(T_MAX):
                net(states[step], code)
        with precision():
            code = net.encode(goal)
            with torch.no_grad():
                net(last, code.detach())
            logits, value = net(states.flatten(0, 1), code.repeat(T_MAX, 1))
        log_probs = torch.log_softmax(logits.float(), 1)
        advantage = (returns - value.float()).detach()
        loss = -(log_probs.gather(1, actions[:, None]).squeeze(1) * advantage).sum()
        loss = loss + 0.25 * (returns - value.float()).pow(2).sum()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        frames += T_MAX * envs
    return frames / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", required=True, help="folder of scene dumps (the thesis preset)")
    parser.add_argument("--seconds", type=float, default=60.0, help="time per measurement")
    parser.add_argument("--envs", type=int, default=256, help="tasks per update in the bound")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override")
    args = parser.parse_args()
    scenes = [load_scene(p, check_consistency=False) for p in scene_paths(args.scenes)]
    tasks = [(i, g) for i, s in enumerate(scenes) for g in s.training_goals]
    fp32, bf16 = bound(False, args.seconds, args.envs), bound(True, args.seconds, args.envs)
    trained = measure("zhu", scenes, tasks, args.seconds, dashboard=False, **parse_overrides(args.set))
    fps = trained["frames_per_second"]
    print(f"{torch.get_num_threads()} threads; {len(tasks)} tasks in {len(scenes)} scenes; {args.seconds:.0f} s each")
    print(f"plain-torch bound at {args.envs} envs x {T_MAX} steps, fp32: {fp32:>9,.0f} frames/s")
    print(f"plain-torch bound at {args.envs} envs x {T_MAX} steps, bf16: {bf16:>9,.0f} frames/s")
    overrides = " ".join(args.set) or "defaults"
    print(f"usfnav train ({overrides}): {fps:>9,.0f} frames/s = {fps / fp32:.2f} of fp32, {fps / bf16:.2f} of bf16")


if __name__ == "__main__":
    main()
