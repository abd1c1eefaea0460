"""Adam with torch's multi-tensor (``foreach``) and single-kernel (``fused``) paths selectable from a config.

nerfstudio's ``AdamOptimizerConfig`` passes its fields to ``torch.optim.Adam`` and has neither flag, so torch picks
its default: the per-parameter loop on the CPU, ``foreach`` on CUDA. ``fused=True`` (CPU and CUDA, torch >= 2.4)
updates every parameter of a group in one kernel; the values agree with the loop to float rounding
(``tests/test_throughput_equality.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from nerfstudio.engine.optimizers import AdamOptimizerConfig


@dataclass
class FastAdamOptimizerConfig(AdamOptimizerConfig):
    """``AdamOptimizerConfig`` with torch's ``foreach`` and ``fused`` switches (None: torch's default)."""

    foreach: Optional[bool] = None
    """Multi-tensor Adam (one op per step over all parameters of a group); None lets torch choose."""
    fused: Optional[bool] = None
    """Single-kernel Adam (CPU and CUDA); None lets torch choose (not both ``fused`` and ``foreach``)."""


def use_fused_adam(config: Any) -> None:
    """Replace every plain ``AdamOptimizerConfig`` of a ``TrainerConfig`` by :class:`FastAdamOptimizerConfig` with
    ``fused=True`` (same lr, eps, weight decay, gradient clipping and schedule)."""
    for group in config.optimizers.values():
        opt = group["optimizer"]
        if type(opt) is AdamOptimizerConfig:
            group["optimizer"] = FastAdamOptimizerConfig(
                lr=opt.lr, eps=opt.eps, max_norm=opt.max_norm, weight_decay=opt.weight_decay, fused=True
            )
