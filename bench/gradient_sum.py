"""The learner's work per gradient in gradient mode, against alternatives, side by side.

    python bench/gradient_sum.py --scenes scenes/thesis [--agent zhu] [--history 4] [--rounds 3] [--repeats 40]
        [--threads 1]

A learner applier admits each received gradient with `GradientSum.add` (learner/gradient_sum.py): it widens
the bfloat16 views of the received bytes into one float32 buffer, takes one norm per tensor (the finiteness
check and the clipping) and adds the buffer to the step's sum. This times that call on a real wire gradient
of the agent's network for these scenes (random values, encoded in bfloat16 and decoded as the learner
decodes it), and beside it, in the same rounds, two alternatives that skip the widening copy:

- `norms in float32 of the bfloat16 views, mixed add`: `vector_norm(view, dtype=float32)`, then each
  tensor's bfloat16 view added to its part of the float32 sum (`add_` across dtypes);
- `norms in bfloat16, widen, add`: the norms of the bfloat16 views (rounded to bfloat16, so the clip scale
  is off by up to 0.4%), then the same widening copy and add as the learner.

Each round times every variant over `--repeats` calls, one after the other; it prints the median
milliseconds per gradient of each and its ratio to the learner's (below 1: faster). The learner's appliers
each run on one thread, hence `--threads 1`.
"""

from __future__ import annotations

import argparse
import statistics
import sys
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


def wire_gradient(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A gradient as the learner receives it: bfloat16 views of one received payload."""
    grads = {name: torch.randn_like(p) * 1e-3 for name, p in net.named_parameters()}
    payload = encode_gradient(RUN, Gradient("a0", "i0", 0, 1280, None, {"loss": 1.0}, grads), "bf16")
    return decode_gradient(payload, RUN, ModelSpec(net)).grads


def alternatives(net: torch.nn.Module, grads: dict[str, torch.Tensor]) -> dict[str, Callable[[], None]]:
    parameters = dict(net.named_parameters())
    learner_sum = GradientSum(parameters, max_norm=40.0)
    sizes = [p.numel() for p in parameters.values()]
    flat_sum, widened = torch.zeros(sum(sizes)), torch.empty(sum(sizes))
    sum_views, widened_views = torch.split(flat_sum, sizes), torch.split(widened, sizes)

    def learner() -> None:
        learner_sum.add(grads, 1280, None, {"loss": 1.0})

    def norms_f32_mixed_add() -> None:
        norms = torch.stack([torch.linalg.vector_norm(g, dtype=torch.float32) for g in grads.values()])
        if not torch.isfinite(norms).all():
            raise ValueError("not finite")
        for view, g in zip(sum_views, grads.values()):
            view.add_(g.reshape(-1))

    def norms_bf16_widen_add() -> None:
        norms = torch.stack([torch.linalg.vector_norm(g) for g in grads.values()])
        if not torch.isfinite(norms).all():
            raise ValueError("not finite")
        for view, g in zip(widened_views, grads.values()):
            view.copy_(g.reshape(-1))
        flat_sum.add_(widened)

    return {
        "GradientSum.add (the learner's)": learner,
        "norms in float32 of the bfloat16 views, mixed add": norms_f32_mixed_add,
        "norms in bfloat16, widen, add": norms_bf16_widen_add,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=Path, required=True, help="folder of scene dumps (the thesis preset)")
    parser.add_argument("--agent", default="zhu")
    parser.add_argument("--history", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=40, help="calls per variant per round")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as one applier)")
    args = parser.parse_args()
    paths = sorted(args.scenes.glob("*.h5"))
    if not paths:
        parser.error(f"--scenes: no .h5 scene dumps in {args.scenes} (usfnav scenes build --preset thesis --out DIR)")
    if min(args.rounds, args.repeats, args.threads) < 1:
        parser.error("--rounds, --repeats and --threads must be at least 1")
    torch.set_num_threads(args.threads)
    config = load_config(None, parse_overrides([f"agent={args.agent}", f"history={args.history}"]))
    net, _ = build_agent(config, [load_scene(p) for p in paths])
    grads = wire_gradient(net)
    variants = alternatives(net, grads)
    print("# The learner's sum of one gradient, against alternatives")
    print(f"- machine: {learner_capacity.machine()}; torch threads: {args.threads}")
    print(f"- command: python bench/{Path(__file__).name} {' '.join(sys.argv[1:])}")
    parameters = sum(p.numel() for p in net.parameters())
    print(f"- {args.agent}, history {args.history}, {len(paths)} scenes: {parameters:,} parameters in bfloat16")
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name, run in variants.items():
            run()  # warm: first-touch pages and kernels
            start = time.perf_counter()
            for _ in range(args.repeats):
                run()
            times[name].append((time.perf_counter() - start) / args.repeats * 1e3)
    base = statistics.median(times["GradientSum.add (the learner's)"])
    print("\n| variant | ms per gradient, median (rounds) | over the learner's |")
    print("|---|---|---|")
    for name, ms in times.items():
        rounds = ", ".join(f"{m:.2f}" for m in ms)
        print(f"| {name} | {statistics.median(ms):.2f} ({rounds}) | {statistics.median(ms) / base:.2f} |")


if __name__ == "__main__":
    main()
