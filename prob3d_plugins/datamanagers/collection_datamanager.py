"""A VanillaDataManager over a collection: random rays across all (owned) training scenes, each tagged with its
scene.

The ``prob3d-collection`` dataparser puts ``scene_index`` in ``Cameras.metadata``; nerfstudio's ray generator copies
camera metadata onto every ray, so each training batch (rays drawn uniformly from all training images, i.e. across the
scenes) arrives at the model with ``ray_bundle.metadata["scene_index"]`` (camera index -> scene index). With several
processes (``--machine.num-devices``), this datamanager tells the dataparser its rank and world size before it reads
the data, so each rank loads and samples only the scenes it owns (``s % world_size == rank``; see
:class:`~prob3d_plugins.models.triplane_latent.LatentTable`).

Two gaps of nerfstudio 1.1.5's multi-process path are closed here, for this datamanager only:

- ``VanillaPipeline.get_train_loss_dict`` asserts ``datamanager.train_sampler is not None`` and calls its
  ``set_epoch(step)`` whenever ``world_size > 1``, but ``VanillaDataManager`` never sets one, so
  ``--machine.num-devices 2`` stops at step 1. Each rank already holds only its own scenes and the pixel sampler
  draws its rays, so the samplers set here are rank-local ``DistributedSampler`` s (``num_replicas=1``) that only
  supply ``set_epoch``.
- ``VanillaPipeline`` wraps the model in ``DDP(model, device_ids=[local_rank])``, which torch refuses for a CPU model.
  With ``--machine.device-type cpu`` (gloo) the wrap is made without ``device_ids``, so the multi-process path also
  runs, and is tested, on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Type

import torch
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from torch.utils.data.distributed import DistributedSampler

from prob3d_plugins.dataparsers.collection import CollectionDataParserConfig


@dataclass
class CollectionDataManagerConfig(VanillaDataManagerConfig):
    """VanillaDataManager config for ``prob3d-collection`` data."""

    _target: Type = field(default_factory=lambda: CollectionDataManager)
    """Target class to instantiate."""


class CollectionDataManager(VanillaDataManager):
    """Shards the collection's scenes over processes (see the module docstring)."""

    def __init__(self, config: CollectionDataManagerConfig, device="cpu", test_mode="val", world_size=1,
                 local_rank=0, **kwargs) -> None:
        import torch.distributed as dist

        if not isinstance(config.dataparser, CollectionDataParserConfig):
            raise ValueError("the collection datamanager needs the prob3d-collection dataparser")
        rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else local_rank
        config.dataparser.shard_rank = rank if world_size > 1 else 0
        config.dataparser.shard_world_size = max(1, world_size)
        super().__init__(config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank,
                         **kwargs)
        if world_size > 1:
            self.train_sampler = DistributedSampler(self.train_dataset, num_replicas=1, rank=0)
            self.eval_sampler = DistributedSampler(self.eval_dataset, num_replicas=1, rank=0)
            if torch.device(device).type == "cpu":
                _wrap_cpu_models_without_device_ids()


def _wrap_cpu_models_without_device_ids() -> None:
    """Rebind the ``DDP`` name nerfstudio's pipeline module uses (it is fully imported here: this runs inside
    ``VanillaPipeline.__init__``, before the model is wrapped) to a subclass that drops ``device_ids`` for CPU
    modules (a subclass, so the module's ``isinstance(model, DDP)`` checks still hold)."""
    import nerfstudio.pipelines.base_pipeline as base_pipeline

    ddp = base_pipeline.DDP
    if getattr(ddp, "_prob3d_cpu_aware", False):
        return

    class CpuAwareDDP(ddp):  # type: ignore[misc, valid-type]
        _prob3d_cpu_aware = True

        def __init__(self, module: torch.nn.Module, *args: Any, device_ids: Any = None, **kwargs: Any) -> None:
            if all(p.device.type == "cpu" for p in module.parameters()):
                device_ids = None
            super().__init__(module, *args, device_ids=device_ids, **kwargs)

    base_pipeline.DDP = CpuAwareDDP
