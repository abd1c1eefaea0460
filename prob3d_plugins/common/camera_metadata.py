"""A VanillaDataManager that tells the model about the training cameras.

nerfstudio builds the model from ``train_dataset.metadata`` (the dataparser's metadata) and never shows it the
cameras. Models that size themselves from the data (k-planes' time resolution = half the number of distinct times)
need a little more, so this datamanager adds to that metadata:

- ``train_times``: the sorted distinct training times (a 1D tensor), or ``None`` when the cameras carry no times;
- ``train_camera_origins``: ``[N, 3]`` training camera centres (in the dataparser's frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

import torch
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig


@dataclass
class CameraMetadataDataManagerConfig(VanillaDataManagerConfig):
    """VanillaDataManager config that adds camera facts to the model's metadata."""

    _target: Type = field(default_factory=lambda: CameraMetadataDataManager)
    """Target class to instantiate."""


class CameraMetadataDataManager(VanillaDataManager):
    """Adds ``train_times`` and ``train_camera_origins`` to the train dataset's metadata (see module docstring)."""

    def create_train_dataset(self):
        dataset = super().create_train_dataset()
        cameras = self.train_dataparser_outputs.cameras
        times = None if cameras.times is None else torch.unique(cameras.times.reshape(-1)).sort().values
        dataset.metadata["train_times"] = times
        dataset.metadata["train_camera_origins"] = cameras.camera_to_worlds[:, :3, 3].clone()
        return dataset
