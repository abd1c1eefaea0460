"""A VanillaDataManager over a collection: random rays across all (owned) training scenes, each tagged with its
scene.

The ``prob3d-collection`` dataparser puts ``scene_index`` in ``Cameras.metadata``; nerfstudio's ray generator copies
camera metadata onto every ray, so each training batch (rays drawn uniformly from all training images, i.e. across the
scenes) arrives at the model with ``ray_bundle.metadata["scene_index"]`` (camera index -> scene index). With several
processes (``--machine.num-devices``), this datamanager tells the dataparser its rank and world size before it reads
the data, so each rank loads and samples only the scenes it owns (``s % world_size == rank``; see
:class:`~prob3d_plugins.triplane.model.LatentTable`).

Two gaps of nerfstudio 1.1.5's multi-process path are closed for the triplane-latent methods, the first one here:

- ``VanillaPipeline.get_train_loss_dict`` asserts ``datamanager.train_sampler is not None`` and calls its
  ``set_epoch(step)`` whenever ``world_size > 1``, but ``VanillaDataManager`` never sets one, so
  ``--machine.num-devices 2`` stops at step 1. Each rank already holds only its own scenes and the pixel sampler
  draws its rays, so the samplers set here are rank-local ``DistributedSampler`` s (``num_replicas=1``) that only
  supply ``set_epoch``.
- ``VanillaPipeline`` wraps the model in ``DDP(model, device_ids=[local_rank])``, which torch refuses for a CPU model.
  :class:`~prob3d_plugins.triplane.pipeline.CollectionPipeline` (the methods' pipeline) makes that wrap
  without ``device_ids`` for a CPU model, so the multi-process path also runs, and is tested, on a CPU (gloo).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from torch.utils.data.distributed import DistributedSampler

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.triplane.dataparser import CollectionDataParserConfig


@dataclass
class CollectionDataManagerConfig(VanillaDataManagerConfig):
    """VanillaDataManager config for ``prob3d-collection`` data."""

    _target: Type = field(default_factory=lambda: CollectionDataManager)
    """Target class to instantiate."""


class CollectionDataManager(VanillaDataManager):
    """Shards the collection's scenes over processes (see the module docstring)."""

    def __init__(
        self, config: CollectionDataManagerConfig, device="cpu", test_mode="val", world_size=1, local_rank=0, **kwargs
    ) -> None:
        import torch.distributed as dist

        if not isinstance(config.dataparser, CollectionDataParserConfig):
            raise ConfigError("the collection datamanager needs the prob3d-collection dataparser")
        rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else local_rank
        config.dataparser.shard_rank = rank if world_size > 1 else 0
        config.dataparser.shard_world_size = max(1, world_size)
        super().__init__(
            config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank, **kwargs
        )
        if world_size > 1:
            self.train_sampler = DistributedSampler(self.train_dataset, num_replicas=1, rank=0)
            self.eval_sampler = DistributedSampler(self.eval_dataset, num_replicas=1, rank=0)
