"""One learner step's gradients, checked one at a time as they are admitted and summed into one float32 buffer
at the step (an applier gathers a step's gradients, then admits each in turn while the other applier gathers
the next step's).

A gradient from the wire is a set of read-only bfloat16 (or float32) views of the received bytes. Admitting
one takes one norm per tensor (which is also the finiteness check: a NaN or an infinity makes its norm
non-finite) and from it the tensor's clip scale to `grad_clip`; a refused gradient is never summed. The
step then sums the admitted gradients block by block: each block of the sum stays in the cache while every
gradient's block is widened into a scratch block and added to it. Summing gradient by gradient over the
whole buffer moved about 190 MB through memory per 12.6 MB gradient (a widened copy, a norm and an add, each
a pass over 25 MB of float32); block by block it reads each gradient's bytes twice (26 MB) and the sum
once per step. On a 2-core learner memory traffic, not arithmetic, is what limits the gradients it absorbs
(docs/scaling.md), and the additions are the same, in the same order, as one add per gradient.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from common.training.rollout import Update
from common.wire.messages import ProtocolError

# Elements per block: a float32 block of the sum and one of scratch (1 MiB together) stay in a core's cache
# (L2, or the L3 it shares) while a step's gradients are added; smaller blocks cost more calls into torch
# than they save (bench/gradient_sum.py)
BLOCK = 1 << 18
# A norm in bfloat16 is within 2^-8 of the float32 norm of the same values (8 bits of mantissa; the reduction
# itself accumulates in float32): four times that keeps every tensor whose float32 norm reaches the clip
NORM_ROUNDING_MARGIN = 2.0**-6


class GradientSum:
    def __init__(self, parameters: Mapping[str, torch.Tensor], max_norm: float):
        self.max_norm = max_norm
        self.names = list(parameters)
        device = next(iter(parameters.values())).device
        total = sum(p.numel() for p in parameters.values())
        # on an accelerator each tensor is one block: there a copy from the host costs more per call than in bytes
        self.block = BLOCK if device.type == "cpu" else max(p.numel() for p in parameters.values())
        self.sum = torch.zeros(total, device=device)
        self.scratch = torch.empty(min(self.block, total), device=device)
        self.sum_views, self.sum_blocks, offset = {}, {}, 0
        for name, p in parameters.items():
            self.sum_views[name] = self.sum[offset : offset + p.numel()].view(p.shape)
            self.sum_blocks[name] = self.sum[offset : offset + p.numel()].split(self.block)
            offset += p.numel()
        self.clear()

    def clear(self) -> None:
        self.admitted: list[tuple[Mapping[str, torch.Tensor], dict[str, float]]] = []  # (grads, clip scales)
        self.present: set[str] = set()
        self.count = self.frames = 0
        self.kls: list[float] = []
        self.losses: dict[str, float] = {}

    def add(self, grads: Mapping[str, torch.Tensor], frames: int, kl: float | None, losses: dict[str, float]) -> None:
        """Admit one gradient (by parameter name; those that took no part left out) into this step, or raise
        ProtocolError and leave the step as it was. `grads` must stay unchanged until the step's `update`."""
        loss = losses.get("loss")
        if loss is not None and not math.isfinite(loss):
            raise ProtocolError(f"the update's loss is {loss}")
        names = list(grads)
        # a norm in the wire's format reads each value once; in bfloat16 it is rounded, so a tensor it puts
        # near the clip has its norm taken again in float32, and every scale is the float32 norm's
        norms = torch.stack([torch.linalg.vector_norm(grads[name]) for name in names]).float()
        for i in (norms >= self.max_norm * (1 - NORM_ROUNDING_MARGIN)).nonzero().flatten().tolist():
            norms[i] = torch.linalg.vector_norm(grads[names[i]].float())
        if not torch.isfinite(norms).all():  # NaN, infinity, or values whose norm overflows
            raise ProtocolError("a gradient holds NaN or infinity, or values whose norm overflows float32")
        scales = (self.max_norm / norms).clamp(max=1.0).tolist()
        self.admitted.append((grads, dict(zip(names, scales))))
        self.present.update(names)
        self.count += 1
        self.frames += frames
        if kl is not None:
            self.kls.append(kl)
        self.losses = losses

    def _widened(self, block: torch.Tensor) -> torch.Tensor:
        """`block` in float32, in the scratch block (valid until the next call)."""
        scratch = self.scratch[: block.numel()]
        scratch.copy_(block)
        return scratch

    def update(self) -> Update:
        """The sum of the admitted gradients, each clipped, as one update: views of the buffer, valid until
        `clear`."""
        for name in self.present:
            sources = [(g[name].reshape(-1).split(self.block), scale[name]) for g, scale in self.admitted if name in g]
            for i, total in enumerate(self.sum_blocks[name]):
                total.zero_()
                for blocks, scale in sources:
                    total.add_(self._widened(blocks[i]), alpha=scale)
        grads = [self.sum_views[name] if name in self.present else None for name in self.names]
        kl = sum(self.kls) / len(self.kls) if self.kls else None
        return Update(grads, self.frames, kl, self.losses)
