"""``prob3d-masked``: a nerfstudio-data scene plus per-frame *foreground* masks, checked frame by frame.

Volumetric disentanglement (thesis ch. 6) trains a background volume on the pixels *outside* an object's 2D masks
(eq 6.1). nerfstudio's own ``mask_path`` means the opposite ("sample rays only where the mask is 1") and would
remove exactly the pixels the full volume needs, so the masks travel separately:

- per frame, under the transforms.json key ``foreground_mask_path`` (what ``prob3d-make-scene object-removal``
  writes), or in a folder given by ``--mask-dir`` holding one mask per image with the image's file stem
  (``.png``/``.jpg``/``.npy``); 1 (white) = object;
- any size with the image's aspect ratio: masks are scaled to the (possibly downscaled) images when loaded
  (``prob3d_plugins/datamanagers/foreground_masks.py``).

Every frame of the split must have a mask, and each mask must contain both object and background pixels (an empty or
full mask usually means a wrong file; ``--allow-empty-masks`` accepts frames that do not see the object). Errors name
the frame. The parser's metadata carries ``foreground_mask_filenames`` and ``foreground_mask_threshold``, and for
toy ``object-removal`` scenes with an edit also ``edited_filenames`` / ``edited_mask_filenames`` (the exact renders
and masks of the edited scene) and ``scene_edit`` (the edit's 4x4 world matrix and colour from ``prob3d.edit``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Type

import numpy as np
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from PIL import Image

from prob3d_plugins.dataparsers.prob3d_scene import Prob3dScene, Prob3dSceneDataParserConfig
from prob3d_plugins.errors import Prob3dError

MASK_SUFFIXES = (".png", ".jpg", ".jpeg", ".npy")


class MaskError(Prob3dError, ValueError):
    """A foreground mask is missing, unreadable, of the wrong size or degenerate (the message names the frame)."""


def read_mask(path: Path, threshold: float = 0.5) -> np.ndarray:
    """A mask file as a boolean ``[H, W]`` array (1 = object). PNG/JPG are scaled to [0, 1]; the first channel of a
    multi-channel image is used (the alpha channel when there is one)."""
    if path.suffix == ".npy":
        arr = np.load(path).astype(np.float32)
    else:
        with Image.open(path) as im:
            arr = np.asarray(im).astype(np.float32) / (65535.0 if im.mode.startswith("I;16") else 255.0)
    if arr.ndim == 3:
        arr = arr[..., 3] if arr.shape[-1] == 4 else arr[..., 0]
    if arr.ndim != 2:
        raise MaskError(f"{path}: a mask must be a 2D image, got shape {arr.shape}")
    return arr > threshold


def mask_size(path: Path) -> tuple[int, int]:
    """(height, width) of a mask file without decoding the pixels (PNG/JPG headers; ``.npy`` via mmap)."""
    if path.suffix == ".npy":
        shape = np.load(path, mmap_mode="r").shape
        return int(shape[0]), int(shape[1])
    with Image.open(path) as im:
        return im.size[1], im.size[0]


def check_mask_size(frame: str, mask_hw: tuple[int, int], image_hw: tuple[int, int]) -> None:
    """Raise :class:`MaskError` unless the mask has the image's aspect ratio (to one pixel after scaling)."""
    mh, mw = mask_hw
    ih, iw = image_hw
    scale = iw / mw
    if abs(mh * scale - ih) > max(1.0, scale):
        raise MaskError(
            f"frame {frame}: mask is {mw}x{mh} but the image is {iw}x{ih} (a different aspect ratio); "
            "masks must match their images up to a uniform scale"
        )


@dataclass
class MaskedSceneDataParserConfig(Prob3dSceneDataParserConfig):
    """``prob3d-scene`` plus validated per-frame foreground masks (see the module docstring)."""

    _target: Type = field(default_factory=lambda: MaskedScene)
    """Target class to instantiate."""
    mask_key: str = "foreground_mask_path"
    """Per-frame transforms.json key of the foreground mask (relative to the data folder)."""
    mask_dir: Optional[Path] = None
    """Folder of masks named like the images (same stem); overrides ``mask_key``. Relative paths are taken from the
    data folder."""
    mask_threshold: float = 0.5
    """A pixel is foreground where the mask value (scaled to [0, 1]) exceeds this."""
    allow_empty_masks: bool = False
    """Accept masks with no object pixels (frames that do not see the object). Full masks are always an error."""
    check_mask_content: bool = True
    """Decode every mask at parse time to reject empty or full ones (cheap for small scenes; turn off for huge ones)."""


class MaskedScene(Prob3dScene):
    """``prob3d-scene`` with foreground masks (see the module docstring)."""

    config: MaskedSceneDataParserConfig

    def _mask_paths(self, image_filenames: List[Path]) -> List[Path]:
        cfg = self.config
        root = cfg.data if cfg.data.is_dir() else cfg.data.parent
        if cfg.mask_dir is not None:
            folder = cfg.mask_dir if cfg.mask_dir.is_absolute() else root / cfg.mask_dir
            if not folder.is_dir():
                raise MaskError(f"--mask-dir {folder} is not a folder")
            paths = []
            for img in image_filenames:
                found = [folder / f"{img.stem}{s}" for s in MASK_SUFFIXES if (folder / f"{img.stem}{s}").exists()]
                if not found:
                    raise MaskError(f"frame {img.name}: no mask {img.stem}{{{','.join(MASK_SUFFIXES)}}} in {folder}")
                paths.append(found[0])
            return paths
        meta_path = cfg.data if cfg.data.suffix == ".json" else root / "transforms.json"
        frames = {Path(f["file_path"]).name: f for f in json.loads(meta_path.read_text())["frames"]}
        paths = []
        missing = [img.name for img in image_filenames if frames.get(img.name, {}).get(cfg.mask_key) is None]
        if missing:
            some = ", ".join(missing[:3]) + (" ..." if len(missing) > 3 else "")
            what = "any" if len(missing) == len(image_filenames) else f"{len(missing)} of {len(image_filenames)}"
            raise MaskError(
                f"frame {missing[0]}: no foreground mask ('{cfg.mask_key}' is missing for {what} frames: {some}); "
                "every training frame needs one (or pass --mask-dir)"
            )
        for img in image_filenames:
            path = root / frames[img.name][cfg.mask_key]
            if not path.exists():
                raise MaskError(f"frame {img.name}: mask file {path} does not exist")
            paths.append(path)
        return paths

    def _check(self, image: Path, mask: Path) -> None:
        try:
            with Image.open(image) as im:
                image_hw = (im.size[1], im.size[0])
            check_mask_size(image.name, mask_size(mask), image_hw)
        except (OSError, ValueError) as err:
            if isinstance(err, MaskError):
                raise
            raise MaskError(f"frame {image.name}: cannot read mask {mask}: {err}") from err
        if not self.config.check_mask_content:
            return
        m = read_mask(mask, self.config.mask_threshold)
        if m.all():
            raise MaskError(
                f"frame {image.name}: the mask {mask.name} marks every pixel as object, so the background volume "
                "gets no pixel of this frame (inverted mask?)"
            )
        if not m.any() and not self.config.allow_empty_masks:
            raise MaskError(
                f"frame {image.name}: the mask {mask.name} has no object pixel (wrong file or threshold?); pass "
                "--allow-empty-masks if this frame does not see the object"
            )

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        outputs = super()._generate_dataparser_outputs(split, **kwargs)
        masks = self._mask_paths(outputs.image_filenames)
        for image, mask in zip(outputs.image_filenames, masks, strict=True):
            self._check(image, mask)
        outputs.metadata = {
            **outputs.metadata,
            "foreground_mask_filenames": masks,
            "foreground_mask_threshold": self.config.mask_threshold,
            **self._edit_metadata(outputs.image_filenames),
        }
        return outputs

    def _edit_metadata(self, image_filenames: List[Path]) -> dict:
        """The edited scene's ground truth (toy object-removal scenes), when every frame of the split has it."""
        cfg = self.config
        root = cfg.data if cfg.data.is_dir() else cfg.data.parent
        meta_path = cfg.data if cfg.data.suffix == ".json" else root / "transforms.json"
        if not meta_path.is_file():
            return {}
        meta = json.loads(meta_path.read_text())
        edit = meta.get("prob3d", {}).get("edit")
        if edit is None:
            return {}
        frames = {Path(f["file_path"]).name: f for f in meta["frames"]}
        out: dict = {"scene_edit": edit}
        for key, name in (("edited_file_path", "edited_filenames"), ("edited_mask_path", "edited_mask_filenames")):
            entries = [frames.get(p.name, {}).get(key) for p in image_filenames]
            if all(e is not None for e in entries):
                out[name] = [root / e for e in entries]
        return out
