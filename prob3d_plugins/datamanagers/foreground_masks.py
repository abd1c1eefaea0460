"""Foreground masks in the batch: a dataset that loads them next to each image, and the datamanager that uses it.

The dataset adds ``fg_mask`` (``[H, W, 1]`` float, 1 = object) to every image's data. nerfstudio's pixel sampler
collates every per-pixel key, so each training ray's batch entry carries its mask value and the model applies the
masked loss itself (eq 6.1). Unlike nerfstudio's ``mask``, it never changes which pixels are sampled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Type

import numpy as np
import torch
import torch.nn.functional as F
from nerfstudio.data.datasets.base_dataset import InputDataset
from PIL import Image

from prob3d_plugins.datamanagers.camera_metadata import CameraMetadataDataManager, CameraMetadataDataManagerConfig
from prob3d_plugins.dataparsers.masked_scene import MaskError, check_mask_size, read_mask


class ForegroundMaskDataset(InputDataset):
    """An InputDataset whose items also hold ``fg_mask``, scaled to the image size (nearest neighbour).

    With ``load_background_truth`` (set by the datamanager for the evaluation split) and a scene that has
    object-removal ground truth (``background_filenames``), items also hold ``background_image``, so ``ns-eval``
    can score the object removal."""

    load_background_truth: bool = False
    """Also load the ground-truth background image of each frame (evaluation only)."""

    def __init__(self, dataparser_outputs, scale_factor: float = 1.0):
        super().__init__(dataparser_outputs, scale_factor)
        self.mask_filenames = self.metadata.get("foreground_mask_filenames")
        self.mask_threshold = float(self.metadata.get("foreground_mask_threshold", 0.5))
        if self.mask_filenames is None:
            raise MaskError(
                "this dataset has no foreground masks: use the prob3d-masked data parser (frames need "
                "'foreground_mask_path', or pass --mask-dir)"
            )

    def get_metadata(self, data: Dict) -> Dict:
        idx = data["image_idx"]
        path = self.mask_filenames[idx]
        mask = torch.from_numpy(read_mask(path, self.mask_threshold).astype(np.float32))
        h, w = data["image"].shape[:2]
        if mask.shape != (h, w):
            check_mask_size(path.name, tuple(mask.shape), (h, w))
            mask = F.interpolate(mask[None, None], size=(h, w), mode="nearest")[0, 0]
        out = {"fg_mask": mask[..., None]}
        backgrounds = self.metadata.get("background_filenames")
        if self.load_background_truth and backgrounds is not None:
            with Image.open(backgrounds[idx]) as im:
                bg = im.convert("RGB").resize((w, h), Image.BILINEAR) if im.size != (w, h) else im.convert("RGB")
                out["background_image"] = torch.from_numpy(np.asarray(bg).astype(np.float32) / 255.0)
        return out


@dataclass
class ForegroundMaskDataManagerConfig(CameraMetadataDataManagerConfig):
    """Datamanager whose batches carry ``fg_mask`` per ray (plus the camera facts of ``CameraMetadataDataManager``)."""

    _target: Type = field(default_factory=lambda: ForegroundMaskDataManager)
    """Target class to instantiate."""


class ForegroundMaskDataManager(CameraMetadataDataManager):
    """``CameraMetadataDataManager`` over :class:`ForegroundMaskDataset`."""

    @property
    def dataset_type(self) -> Type[ForegroundMaskDataset]:  # type: ignore[override]
        return ForegroundMaskDataset

    def create_eval_dataset(self) -> ForegroundMaskDataset:
        dataset = super().create_eval_dataset()
        dataset.load_background_truth = True
        return dataset
