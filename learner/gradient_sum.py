"""One learner step's gradients, summed one at a time into one float32 buffer (an applier gathers a step's
gradients, then admits each in turn while the other applier gathers the next step's).

A gradient from the wire is a set of read-only bfloat16 (or float32) views of the received bytes. Each is
widened into a preallocated float32 buffer laid out like the model's parameters, checked with one norm per
tensor (which is also the finiteness check: a NaN or an infinity makes its norm non-finite), clipped per
tensor to `grad_clip` with those norms, and added to the sum. No decoded gradient is kept, and no pass over
all of them is needed at the step: the learner's work per gradient is three passes over its values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from common.training.rollout import Update
from common.wire.messages import ProtocolError


class GradientSum:
    def __init__(self, parameters: Mapping[str, torch.Tensor], max_norm: float):
        self.max_norm = max_norm
        self.names = list(parameters)
        device = next(iter(parameters.values())).device
        total = sum(p.numel() for p in parameters.values())
        self.sum = torch.zeros(total, device=device)
        self.incoming = torch.empty(total, device=device)  # the gradient being admitted, widened
        self.sum_views, self.incoming_views, offset = {}, {}, 0
        for name, p in parameters.items():
            self.sum_views[name] = self.sum[offset : offset + p.numel()].view(p.shape)
            self.incoming_views[name] = self.incoming[offset : offset + p.numel()].view(p.shape)
            offset += p.numel()
        self.clear()

    def clear(self) -> None:
        self.sum.zero_()
        self.present: set[str] = set()
        self.count = self.frames = 0
        self.kls: list[float] = []
        self.losses: dict[str, float] = {}

    def add(self, grads: Mapping[str, torch.Tensor], frames: int, kl: float | None, losses: dict[str, float]) -> None:
        """Take one gradient (by parameter name; those that took no part left out), or raise ProtocolError and
        leave the sum as it was."""
        loss = losses.get("loss")
        if loss is not None and not math.isfinite(loss):
            raise ProtocolError(f"the update's loss is {loss}")
        names = list(grads)
        for name in names:
            self.incoming_views[name].copy_(grads[name])
        norms = torch.stack([torch.linalg.vector_norm(self.incoming_views[name]) for name in names])
        if not torch.isfinite(norms).all():  # NaN, infinity, or values whose norm overflows
            raise ProtocolError("a gradient holds NaN or infinity, or values whose norm overflows float32")
        scales = (self.max_norm / norms).clamp(max=1.0).tolist()
        if len(names) == len(self.names) and min(scales) >= 1.0:  # every parameter, none clipped: one pass
            self.sum.add_(self.incoming)
        else:
            for name, scale in zip(names, scales):
                self.sum_views[name].add_(self.incoming_views[name], alpha=scale)
        self.present.update(names)
        self.count += 1
        self.frames += frames
        if kl is not None:
            self.kls.append(kl)
        self.losses = losses

    def update(self) -> Update:
        """The sum as one update: views of the buffer, valid until `clear`."""
        grads = [self.sum_views[name] if name in self.present else None for name in self.names]
        kl = sum(self.kls) / len(self.kls) if self.kls else None
        return Update(grads, self.frames, kl, self.losses)
