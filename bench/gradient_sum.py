"""The learner's work per gradient in gradient mode, against alternatives, side by side.

    python bench/gradient_sum.py --scenes scenes/thesis [--agent zhu] [--history 4] [--rounds 3] [--steps 3]
        [--gradients 16] [--appliers 1]

A learner applier admits each received gradient with `GradientSum.add` (learner/gradient_sum.py), which takes
one norm per tensor (the finiteness check and the clipping), and sums the step's gradients at the step
(`GradientSum.update`) block by block, each block of the sum kept in the cache while every gradient's block
is widened and added to it. This times a step of `--gradients` real wire gradients of the agent's network for
these scenes (random values, encoded in bfloat16 and decoded as the learner decodes them), and beside it, in
the same rounds, alternatives that pass over the whole float32 buffer once per gradient:

- `whole buffer, per gradient`: each gradient's bfloat16 views widened into one float32 buffer, one norm
  per tensor, the buffer added to the sum (the learner's sum until 2026-12-25);
- `norms in float32 of the bfloat16 views, mixed add`: `vector_norm(view, dtype=float32)`, then each
  tensor's bfloat16 view added to its part of the float32 sum (`add_` across dtypes);
- `norms in bfloat16, widen, add`: the norms of the bfloat16 views (rounded to bfloat16, so the clip scale
  is off by up to 0.4%), then the same widening copy and add as the whole-buffer sum.

Each round times every variant over `--steps` steps, one after the other; it prints the median milliseconds
per gradient of each and its ratio to the learner's (below 1: faster). The learner's appliers each run on one
thread, and two of them sum at once on a 2-core learner: `--appliers 2` runs each variant in two threads at
once, each on its own sum, so that they share the memory bus as the appliers do.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import learner_capacity  # noqa: E402

from common.scenes.format import load_scene  # noqa: E402
from common.training.config import load_config, parse_overrides  # noqa: E402
from common.training.state import build_agent  # noqa: E402
from common.wire.messages import Gradient, ModelSpec, decode_gradient, encode_gradient  # noqa: E402
from learner.gradient_sum import GradientSum  # noqa: E402

RUN = "bench"
LEARNER = "GradientSum: norms at admission, the sum block by block at the step (the learner's)"
MAX_NORM = 40.0


def wire_gradient(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A gradient as the learner receives it: bfloat16 views of one received payload."""
    grads = {name: torch.randn_like(p) * 1e-3 for name, p in net.named_parameters()}
    payload = encode_gradient(RUN, Gradient("a0", "i0", 0, 1280, None, {"loss": 1.0}, grads), "bf16")
    return decode_gradient(payload, RUN, ModelSpec(net)).grads


def step_of(net: torch.nn.Module, gradients: list[dict[str, torch.Tensor]]) -> dict[str, Callable[[], None]]:
    """Each variant as one step over `gradients`, with buffers of its own."""
    parameters = dict(net.named_parameters())
    learner_sum = GradientSum(parameters, max_norm=MAX_NORM)
    sizes = [p.numel() for p in parameters.values()]
    flat_sum, widened = torch.zeros(sum(sizes)), torch.empty(sum(sizes))
    sum_views, widened_views = torch.split(flat_sum, sizes), torch.split(widened, sizes)

    def check(norms: torch.Tensor) -> list[float]:
        if not torch.isfinite(norms).all():
            raise ValueError("not finite")
        return (MAX_NORM / norms).clamp(max=1.0).tolist()

    def learner() -> None:
        learner_sum.clear()
        for grads in gradients:
            learner_sum.add(grads, 1280, None, {"loss": 1.0})
        learner_sum.update()

    def whole_buffer() -> None:
        flat_sum.zero_()
        for grads in gradients:
            for view, g in zip(widened_views, grads.values()):
                view.copy_(g.reshape(-1))
            check(torch.stack([torch.linalg.vector_norm(v) for v in widened_views]))
            flat_sum.add_(widened)

    def norms_f32_mixed_add() -> None:
        flat_sum.zero_()
        for grads in gradients:
            check(torch.stack([torch.linalg.vector_norm(g, dtype=torch.float32) for g in grads.values()]))
            for view, g in zip(sum_views, grads.values()):
                view.add_(g.reshape(-1))

    def norms_bf16_widen_add() -> None:
        flat_sum.zero_()
        for grads in gradients:
            check(torch.stack([torch.linalg.vector_norm(g) for g in grads.values()]).float())
            for view, g in zip(widened_views, grads.values()):
                view.copy_(g.reshape(-1))
            flat_sum.add_(widened)

    return {
        LEARNER: learner,
        "whole buffer, per gradient": whole_buffer,
        "norms in float32 of the bfloat16 views, mixed add": norms_f32_mixed_add,
        "norms in bfloat16, widen, add": norms_bf16_widen_add,
    }


def timed(runs: list[Callable[[], None]], steps: int) -> float:
    """Seconds for `steps` calls of each of `runs`, all at once in threads of their own."""
    start = threading.Barrier(len(runs) + 1)

    def work(run: Callable[[], None]) -> None:
        run()  # warm: first-touch pages and kernels
        start.wait()
        for _ in range(steps):
            run()

    threads = [threading.Thread(target=work, args=(run,)) for run in runs]
    for t in threads:
        t.start()
    start.wait()
    began = time.perf_counter()
    for t in threads:
        t.join()
    return time.perf_counter() - began


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=Path, required=True, help="folder of scene dumps (the thesis preset)")
    parser.add_argument("--agent", default="zhu")
    parser.add_argument("--history", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=3, help="steps per variant per round")
    parser.add_argument("--gradients", type=int, default=16, help="gradients per step (one per actor at lag 0)")
    parser.add_argument("--appliers", type=int, default=1, help="threads summing at once, each on its own sum")
    args = parser.parse_args()
    paths = sorted(args.scenes.glob("*.h5"))
    if not paths:
        parser.error(f"--scenes: no .h5 scene dumps in {args.scenes} (usfnav scenes build --preset thesis --out DIR)")
    if min(args.rounds, args.steps, args.gradients, args.appliers) < 1:
        parser.error("--rounds, --steps, --gradients and --appliers must be at least 1")
    torch.set_num_threads(1)  # as each of the learner's appliers
    config = load_config(None, parse_overrides([f"agent={args.agent}", f"history={args.history}"]))
    net, _ = build_agent(config, [load_scene(p) for p in paths])
    gradients = [wire_gradient(net) for _ in range(args.gradients)]
    appliers = [step_of(net, gradients) for _ in range(args.appliers)]
    print("# The learner's sum of a step's gradients, against alternatives")
    print(f"- machine: {learner_capacity.machine()}; memory bandwidth {learner_capacity.memory_bandwidth():.1f} GB/s")
    print(f"- command: python bench/{Path(__file__).name} {' '.join(sys.argv[1:])}")
    parameters = sum(p.numel() for p in net.parameters())
    print(
        f"- {args.agent}, history {args.history}, {len(paths)} scenes: {parameters:,} parameters in bfloat16; "
        f"{args.gradients} gradients per step; {args.appliers} applier thread(s) at once, one torch thread each"
    )
    times: dict[str, list[float]] = {name: [] for name in appliers[0]}
    for _ in range(args.rounds):
        for name in times:
            seconds = timed([variants[name] for variants in appliers], args.steps)
            times[name].append(seconds / (args.steps * args.gradients) * 1e3)
    base = statistics.median(times[LEARNER])
    print("\n| variant | ms per gradient and applier, median (rounds) | over the learner's |")
    print("|---|---|---|")
    for name, ms in times.items():
        rounds = ", ".join(f"{m:.2f}" for m in ms)
        print(f"| {name} | {statistics.median(ms):.2f} ({rounds}) | {statistics.median(ms) / base:.2f} |")


if __name__ == "__main__":
    main()
