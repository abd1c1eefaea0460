"""Foreground masks in the batch: a dataset that loads them next to each image, and the datamanager that uses it.

The dataset adds ``fg_mask`` (``[H, W, K]`` float, 1 = object; K = 1 for one object, else one channel per object
of a several-object scene, channel k-1 = object k) to every image's data. nerfstudio's pixel sampler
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
from torch import Tensor

from prob3d_plugins.common.camera_metadata import CameraMetadataDataManager, CameraMetadataDataManagerConfig
from prob3d_plugins.disentangle.dataparser import MaskError, check_mask_size, read_mask, read_object_mask


class ForegroundMaskDataset(InputDataset):
    """An InputDataset whose items also hold ``fg_mask``, scaled to the image size (nearest neighbour).

    With ``load_background_truth`` (set by the datamanager for the evaluation split) and a scene that has
    object-removal ground truth (``background_filenames``), items also hold ``background_image``, so ``ns-eval``
    can score the object removal; several-object scenes also give ``object_background_image_k`` (the render without
    object k)."""

    load_background_truth: bool = False
    """Also load the ground-truth background image of each frame (evaluation only)."""

    def __init__(self, dataparser_outputs, scale_factor: float = 1.0):
        super().__init__(dataparser_outputs, scale_factor)
        self.mask_filenames = self.metadata.get("foreground_mask_filenames")
        self.mask_threshold = float(self.metadata.get("foreground_mask_threshold", 0.5))
        self.object_sources = self.metadata.get("object_mask_sources")
        """Several objects: per frame, each object's mask source (see ``prob3d-masked``); None for one object."""
        if self.mask_filenames is None and self.object_sources is None:
            raise MaskError(
                "this dataset has no foreground masks: use the prob3d-masked data parser (frames need "
                "'foreground_mask_path', or pass --mask-dir)"
            )

    @property
    def num_objects(self) -> int:
        """K, the channels of ``fg_mask``."""
        return 1 if self.object_sources is None else len(self.object_sources[0])

    def _scaled(self, mask: np.ndarray, name: str, hw: tuple[int, int]) -> Tensor:
        out = torch.from_numpy(mask.astype(np.float32))
        if out.shape != hw:
            check_mask_size(name, tuple(out.shape), hw)
            out = F.interpolate(out[None, None], size=hw, mode="nearest")[0, 0]
        return out

    def get_metadata(self, data: Dict) -> Dict:
        idx = data["image_idx"]
        h, w = data["image"].shape[:2]
        if self.object_sources is None:
            path = self.mask_filenames[idx]
            mask = self._scaled(read_mask(path, self.mask_threshold), path.name, (h, w))[..., None]
        else:
            mask = torch.stack(
                [
                    self._scaled(read_object_mask(src, self.mask_threshold), src[0].name, (h, w))
                    for src in self.object_sources[idx]
                ],
                dim=-1,
            )
        out = {"fg_mask": mask}
        backgrounds = self.metadata.get("background_filenames")
        if self.load_background_truth and backgrounds is not None:
            out["background_image"] = _load_rgb(backgrounds[idx], (h, w))
        per_object = self.metadata.get("object_background_filenames")
        if self.load_background_truth and per_object is not None:  # several objects: the render without object k
            for k, path in enumerate(per_object[idx], start=1):
                out[f"object_background_image_{k}"] = _load_rgb(path, (h, w))
        return out


def _load_rgb(path, hw: tuple[int, int]) -> Tensor:
    """An RGB image as ``[H, W, 3]`` floats in [0, 1], resized (bilinear) to ``hw`` when needed."""
    h, w = hw
    with Image.open(path) as im:
        rgb = im.convert("RGB").resize((w, h), Image.BILINEAR) if im.size != (w, h) else im.convert("RGB")
        return torch.from_numpy(np.asarray(rgb).astype(np.float32) / 255.0)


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
