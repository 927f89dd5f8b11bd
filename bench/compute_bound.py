"""How close `usfnav train` and the learner come to what this machine can compute, side by side in one run.

    python bench/compute_bound.py --scenes scenes/thesis [--seconds 30] [--rounds 3] [--envs 256]
        [--learner ACTORS] [--set KEY=VALUE ...]

The bound: a plain torch copy of the zhu network (written here, not the project's) doing exactly the
network work of one of the trainer's updates, on random inputs of the thesis preset's shape (2304 features x
history 4), with no environment, no feature lookups and no Python in between, on every core: acting for
t_max = 5 steps of `envs` tasks (each goal encoded once, forward passes without gradients), then learning
on those 5 x envs frames (the goals encoded once, forward and backward, the bootstrap values) and one
RMSProp step. In bf16, autocast runs both, once per phase, as the trainer does.

Each round measures the bound in float32 and in bfloat16, then a real `usfnav train --agent zhu` process on
the given scenes with its defaults (and any --set overrides), its frames/s read from its metrics.jsonl over
the same time after a warm-up (bench/learner_capacity.py's reference point), so that its start does not
count. Rounds alternate, so a shared machine's drift falls on both sides; the ratio printed last is the
median of the rounds' ratios, against the bound in the precision the trainer computes in.

With --learner N, each round also measures the bound's learning phase alone, and the learner in rollout mode
fed by N synthetic actors of `envs` envs (bench/learner_capacity.py's points), which does that work and no
acting: its frames/s against that bound is the learner's share.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch import nn

# this folder's modules, and the repository's packages without an install
sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parent.parent)]

import learner_capacity  # noqa: E402

from common.training.config import ROLLOUTS, load_config, parse_overrides  # noqa: E402
from common.training.precision import uses_bf16  # noqa: E402
from common.training.state import pick_device  # noqa: E402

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


def bound(bf16: bool, seconds: float, envs: int, acting: bool = True, inputs: int = 2304 * 4) -> float:
    """Frames/s of acting (unless not `acting`) plus learning, one update of T_MAX x `envs` frames at a time,
    for `seconds`."""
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
        if acting:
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


def fresh(folder: Path) -> Path:
    """A new folder for one measured point's logs."""
    folder.mkdir()
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", required=True, help="folder of scene dumps (the thesis preset)")
    parser.add_argument("--seconds", type=float, default=30.0, help="time per measurement (default: %(default)s)")
    parser.add_argument(
        "--rounds", type=int, default=3, help="rounds of bound then trainer, alternating (default: %(default)s)"
    )
    parser.add_argument("--envs", type=int, default=256, help="tasks per update in the bound (default: %(default)s)")
    parser.add_argument(
        "--learner",
        type=int,
        default=0,
        metavar="ACTORS",
        help="also measure the learner in rollout mode, fed by this many synthetic actors (default: not measured)",
    )
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override")
    args = parser.parse_args()
    if args.rounds < 1 or args.seconds <= 0 or args.envs < 1 or args.learner < 0:
        parser.error("--rounds, --seconds and --envs must be positive, --learner not negative")
    try:
        config = load_config(None, parse_overrides(args.set))
    except ValueError as exc:
        parser.error(str(exc))
    trainer_bf16 = uses_bf16(config.precision, pick_device(config.device))
    capacity = learner_capacity.build_parser().parse_args(
        ["--scenes", args.scenes, "--seconds", f"{args.seconds:g}", "--envs", str(args.envs)]
        + [f"--set={item}" for item in args.set]
    )
    overrides = " ".join(args.set) or "defaults"
    print(f"{torch.get_num_threads()} threads; {args.seconds:g} s per measurement, {args.rounds} rounds")
    print(f"usfnav train ({overrides}) computes in {'bf16' if trainer_bf16 else 'fp32'}")
    ratios: dict[str, list[float]] = {"usfnav train": [], "learner": []}
    folder = Path(tempfile.mkdtemp(prefix="compute-bound-"))
    try:
        for round_ in range(1, args.rounds + 1):
            fp32, bf16 = bound(False, args.seconds, args.envs), bound(True, args.seconds, args.envs)
            trained = learner_capacity.measure_train(capacity, fresh(folder / f"train-{round_}"))["frames_per_second"]
            own = bf16 if trainer_bf16 else fp32
            ratios["usfnav train"].append(trained / own)
            print(
                f"round {round_}: bound at {args.envs} envs x {T_MAX} steps {fp32:,.0f} frames/s fp32, "
                f"{bf16:,.0f} bf16; "
                f"usfnav train {trained:,.0f} = {trained / fp32:.2f} of fp32, {trained / bf16:.2f} of bf16",
                flush=True,
            )
            if args.learner:
                learning = bound(trainer_bf16, args.seconds, args.envs, acting=False)
                point = learner_capacity.measure(ROLLOUTS, args.learner, capacity, fresh(folder / f"learner-{round_}"))
                ratios["learner"].append(point["frames_per_second"] / learning)
                print(
                    f"round {round_}: learning alone {learning:,.0f} frames/s; the learner on rollouts of "
                    f"{args.learner} synthetic actors {point['frames_per_second']:,.0f} = {ratios['learner'][-1]:.2f} "
                    f"of it (dropped {sum(point['dropped'].values())}, lag {learner_capacity.lag_cell(point['lag'])})",
                    flush=True,
                )
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    for name, values in ratios.items():
        if values:
            shown = ", ".join(f"{v:.2f}" for v in values)
            print(f"{name}: median {statistics.median(values):.2f} of its bound (rounds: {shown})")


if __name__ == "__main__":
    main()
