"""Shared RMSProp with the reference semantics, per-tensor clipping and the annealed learning rate."""

from __future__ import annotations

from collections.abc import Iterable

import torch


class SharedRMSProp:
    """ms <- alpha ms + (1 - alpha) g^2 ; w <- w - lr g / sqrt(ms + eps), with ms starting at 1.

    torch.optim.RMSprop puts eps outside the square root and starts ms at 0, so it is not used. The
    statistics live beside the shared parameters and every worker updates both without a lock (Hogwild).
    """

    def __init__(self, params: Iterable[torch.nn.Parameter], alpha: float = 0.99, eps: float = 0.1):
        # written through `.data`, whose in-place changes autograd does not track: a learner thread whose
        # backward pass on these same shared weights is under way then reads them as Hogwild allows, instead of
        # failing autograd's check that no tensor it saved was modified
        self.weights = [p.data for p in params]
        self.alpha, self.eps = alpha, eps
        self.square_avg = [torch.ones_like(w) for w in self.weights]

    def share_memory(self) -> SharedRMSProp:
        for s in self.square_avg:
            s.share_memory_()
        return self

    @torch.no_grad()
    def step(self, grads: Iterable[torch.Tensor | None], lr: float) -> None:
        for w, ms, g in zip(self.weights, self.square_avg, grads):
            if g is None:  # e.g. another scene's branch
                continue
            ms.mul_(self.alpha).addcmul_(g, g, value=1.0 - self.alpha)
            w.addcdiv_(g, ms.add(self.eps).sqrt_(), value=-lr)

    def state_dict(self) -> dict:
        return {"square_avg": [s.clone() for s in self.square_avg], "alpha": self.alpha, "eps": self.eps}

    def load_state_dict(self, state: dict) -> None:
        for s, saved in zip(self.square_avg, state["square_avg"]):
            s.copy_(saved)
        self.alpha, self.eps = float(state["alpha"]), float(state["eps"])


def clip_per_tensor(grads: Iterable[torch.Tensor | None], max_norm: float) -> list[torch.Tensor | None]:
    """Scale each tensor down to norm max_norm (tf.clip_by_norm per variable, not by global norm)."""
    clipped = []
    for g in grads:
        if g is not None:
            norm = g.norm()
            if norm > max_norm:
                g = g * (max_norm / norm)
        clipped.append(g)
    return clipped


def annealed_lr(initial: float, frames: int, total_frames: int) -> float:
    """Linear decay to 0 over the run, as the reference anneals per global step."""
    return initial * max(total_frames - frames, 0) / total_frames
