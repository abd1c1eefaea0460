"""The pipeline of the triplane-latent methods: nerfstudio's VanillaPipeline, with a CPU-capable DDP wrap.

``VanillaPipeline.__init__`` wraps the model in ``DDP(model, device_ids=[local_rank])`` whenever ``world_size > 1``,
which torch refuses for a CPU model, so ``--machine.num-devices 2 --machine.device-type cpu`` (gloo) cannot start.
:class:`CollectionPipeline` builds the same pipeline, but during its own ``__init__`` only the name ``DDP`` of
nerfstudio's pipeline module refers to :class:`CpuAwareDDP` (a subclass, so ``isinstance(model, DDP)`` still holds),
which leaves ``device_ids`` out for a model whose parameters are all on the CPU. The name is restored when
``__init__`` returns or raises, so no other pipeline or method ever sees the change.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any, Iterator, Type

import torch
from nerfstudio.pipelines import base_pipeline
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from torch.nn.parallel import DistributedDataParallel

__all__ = ["CollectionPipeline", "CollectionPipelineConfig", "CpuAwareDDP", "cpu_aware_ddp"]


class CpuAwareDDP(DistributedDataParallel):
    """``DistributedDataParallel`` that drops ``device_ids`` for a module whose parameters are all on the CPU."""

    def __init__(self, module: torch.nn.Module, *args: Any, device_ids: Any = None, **kwargs: Any) -> None:
        if all(p.device.type == "cpu" for p in module.parameters()):
            device_ids = None
        super().__init__(module, *args, device_ids=device_ids, **kwargs)


@contextlib.contextmanager
def cpu_aware_ddp() -> Iterator[None]:
    """Within the block, nerfstudio's pipeline module wraps models with :class:`CpuAwareDDP`; restored after."""
    original = base_pipeline.DDP
    base_pipeline.DDP = CpuAwareDDP
    try:
        yield
    finally:
        base_pipeline.DDP = original


@dataclass
class CollectionPipelineConfig(VanillaPipelineConfig):
    """VanillaPipeline config whose multi-process wrap also works on the CPU (see the module docstring)."""

    _target: Type = field(default_factory=lambda: CollectionPipeline)
    """Target class to instantiate."""


class CollectionPipeline(VanillaPipeline):
    """VanillaPipeline built with :func:`cpu_aware_ddp` in effect (see the module docstring)."""

    def __init__(self, config: CollectionPipelineConfig, device: str, *args: Any, **kwargs: Any) -> None:
        with cpu_aware_ddp():
            super().__init__(config, device, *args, **kwargs)
