"""The number format the networks compute in: bfloat16 where the hardware has units for it (AMX or
AVX512-BF16 on a CPU, a GPU that computes bfloat16), float32 elsewhere or when asked.

Weights, the optimiser's statistics and checkpoints stay float32 ("master weights"); `torch.autocast` runs
the forward passes' matrix products in bfloat16 and their reductions in float32, and the loss is computed
from float32 copies of the outputs. docs/benchmarks.md has the measured speed of each, and
docs/agents.md the learning runs that compare them.

Between machines, weights and gradients travel in bfloat16 by default (`wire_precision`): half the bytes
of float32, the compression PyTorch's DDP offers as `bf16_compress_hook`. The receiver widens them back to
float32 before anything is applied.
"""

from __future__ import annotations

import contextlib
import os

import torch

PRECISIONS = ("auto", "fp32", "bf16")
WIRE_DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}  # by `wire_precision`
WIRE_PRECISIONS = tuple(WIRE_DTYPES)
PRECISION_VARIABLE = "USFNAV_PRECISION"  # overrides what precision=auto picks


def fast_bf16(device: torch.device) -> bool:
    """Whether `device` computes bfloat16 matrix products faster than float32."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported()
    return False


def auto_precision(device: torch.device) -> str:
    """What `auto` means on `device`: USFNAV_PRECISION where set (fp32 or bf16, for example to run the whole
    test suite in float32 as a machine without bfloat16 units does, docs/testing.md), else bf16 where the
    hardware computes it fast."""
    forced = os.environ.get(PRECISION_VARIABLE, "").strip()
    if forced:
        if forced not in ("fp32", "bf16"):
            raise ValueError(f"{PRECISION_VARIABLE} must be fp32 or bf16, got {forced!r}")
        return forced
    return "bf16" if fast_bf16(device) else "fp32"


def uses_bf16(precision: str, device: torch.device) -> bool:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision == "bf16" or (precision == "auto" and auto_precision(device) == "bf16")


def compute(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The context forward passes run in: autocast to bfloat16, or nothing."""
    if uses_bf16(precision, device):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
