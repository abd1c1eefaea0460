"""``prob3d-masked``: a nerfstudio-data scene plus per-frame *foreground* masks, checked frame by frame.

Volumetric disentanglement (thesis ch. 6) trains a background volume on the pixels *outside* an object's 2D masks
(eq 6.1). nerfstudio's own ``mask_path`` means the opposite ("sample rays only where the mask is 1") and would
remove exactly the pixels the full volume needs, so the masks travel separately:

- per frame, under the transforms.json key ``foreground_mask_path`` (what ``prob3d-make-scene object-removal``
  writes), or in a folder given by ``--mask-dir`` holding one mask per image with the image's file stem
  (``.png``/``.jpg``/``.npy``); 1 (white) = object;
- any size with the image's aspect ratio: masks are scaled to the (possibly downscaled) images when loaded
  (``prob3d_plugins/disentangle/foreground_masks.py``).

**Several objects** (thesis Fig. 6.8). A mask per object, either an *id mask* per frame (a PNG whose pixel value
k > 0 is object k, 0 = background; the transforms.json key ``object_mask_path``, which ``prob3d-make-scene
object-removal --num-objects 2`` writes, or ``--id-mask-dir``) or *one folder per object* (``--object-mask-dirs A B``,
binary masks named like the images). The metadata then also carries ``num_objects`` (K) and
``object_mask_sources`` (per frame, K ``(path, id)`` pairs: object k is where the file equals ``id``, or where it
exceeds the threshold when ``id`` is None); ``foreground_mask_filenames`` stays the union masks when the frames have
them. Without any of these the parser reads one object exactly as before.

Every frame of the split must have a mask, and each mask must contain both object and background pixels (an empty or
full mask usually means a wrong file; ``--allow-empty-masks`` accepts frames that do not see the object). Errors name
the frame. The parser's metadata carries ``foreground_mask_filenames`` and ``foreground_mask_threshold``, and for
toy ``object-removal`` scenes with an edit also ``edited_filenames`` / ``edited_mask_filenames`` (the exact renders
and masks of the edited scene) and ``scene_edit`` (the edit's 4x4 world matrix and colour from ``prob3d.edit``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Tuple, Type

import numpy as np
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from PIL import Image

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.common.files import read_json
from prob3d_plugins.scenes.dataparser import Prob3dScene, Prob3dSceneDataParserConfig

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


def read_id_mask(path: Path) -> np.ndarray:
    """An id mask file as an integer ``[H, W]`` array (pixel value k = object k, 0 = background; PNG values are
    not scaled). The first channel of a multi-channel image is used."""
    if path.suffix == ".npy":
        arr = np.load(path)
    else:
        with Image.open(path) as im:
            arr = np.asarray(im)
    if arr.ndim == 3:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise MaskError(f"{path}: an id mask must be a 2D image, got shape {arr.shape}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(arr == np.round(arr)):
            raise MaskError(f"{path}: an id mask must hold whole numbers (object ids), got fractional values")
    return arr.astype(np.int64)


ObjectSource = Tuple[Path, Optional[int]]
"""Where one object's mask of a frame is: ``(file, id)``; the object is where the file equals ``id`` (an id mask),
or where it exceeds the threshold when ``id`` is None (a binary mask)."""


def read_object_mask(source: ObjectSource, threshold: float = 0.5) -> np.ndarray:
    """One object's boolean ``[H, W]`` mask from its :data:`ObjectSource`."""
    path, ident = source
    return read_mask(path, threshold) if ident is None else read_id_mask(path) == ident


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
    id_mask_key: str = "object_mask_path"
    """Per-frame transforms.json key of an id mask (value k = object k, 0 = background): several objects. Used when
    the frames have it and ``--mask-dir`` is not given; otherwise one object is read from ``mask_key`` /
    ``--mask-dir``. An empty key reads a several-object scene's union masks as one object."""
    id_mask_dir: Optional[Path] = None
    """Folder of id masks named like the images (same stem); overrides ``id_mask_key``."""
    object_mask_dirs: Tuple[Path, ...] = ()
    """One folder of binary masks per object (object k = the k-th folder), named like the images; overrides the id
    masks. Relative paths are taken from the data folder."""
    num_objects: Optional[int] = None
    """Objects in the id masks (default: the transforms' ``prob3d.num_objects``, else the largest id found)."""


class MaskedScene(Prob3dScene):
    """``prob3d-scene`` with foreground masks (see the module docstring)."""

    config: MaskedSceneDataParserConfig

    def _mask_paths(self, image_filenames: List[Path]) -> List[Path]:
        cfg = self.config
        if cfg.mask_dir is not None:
            return self._by_stem(cfg.mask_dir, image_filenames, "--mask-dir")
        root = self._root()
        frames = {Path(f["file_path"]).name: f for f in self._meta().get("frames", [])}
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

    def _root(self) -> Path:
        return self.config.data if self.config.data.is_dir() else self.config.data.parent

    def _meta(self) -> dict:
        cfg = self.config
        meta_path = cfg.data if cfg.data.suffix == ".json" else self._root() / "transforms.json"
        return read_json(meta_path) if meta_path.is_file() else {}

    def _by_stem(self, folder: Path, image_filenames: List[Path], flag: str) -> List[Path]:
        folder = folder if folder.is_absolute() else self._root() / folder
        if not folder.is_dir():
            raise MaskError(f"{flag} {folder} is not a folder")
        paths = []
        for img in image_filenames:
            found = [folder / f"{img.stem}{s}" for s in MASK_SUFFIXES if (folder / f"{img.stem}{s}").exists()]
            if not found:
                raise MaskError(f"frame {img.name}: no mask {img.stem}{{{','.join(MASK_SUFFIXES)}}} in {folder}")
            paths.append(found[0])
        return paths

    def _id_mask_paths(self, image_filenames: List[Path]) -> Optional[List[Path]]:
        """The frames' id masks (``--id-mask-dir`` or the ``id_mask_key`` of every frame), or None."""
        cfg = self.config
        if cfg.id_mask_dir is not None:
            return self._by_stem(cfg.id_mask_dir, image_filenames, "--id-mask-dir")
        if cfg.mask_dir is not None or not cfg.id_mask_key:  # one object, as asked
            return None
        frames = {Path(f["file_path"]).name: f for f in self._meta().get("frames", [])}
        entries = [frames.get(img.name, {}).get(cfg.id_mask_key) for img in image_filenames]
        if all(e is None for e in entries):
            return None
        missing = [img.name for img, e in zip(image_filenames, entries, strict=True) if e is None]
        if missing:
            raise MaskError(
                f"frame {missing[0]}: no id mask ('{cfg.id_mask_key}' is missing for {len(missing)} of "
                f"{len(image_filenames)} frames); every frame needs one when any has one"
            )
        paths = [self._root() / e for e in entries]
        for img, path in zip(image_filenames, paths, strict=True):
            if not path.exists():
                raise MaskError(f"frame {img.name}: id mask file {path} does not exist")
        return paths

    def _object_sources(self, image_filenames: List[Path]) -> Optional[List[List[ObjectSource]]]:
        """Per frame, each object's mask source (several objects), or None for the single-object layout."""
        cfg = self.config
        if cfg.object_mask_dirs:
            per_object = [self._by_stem(d, image_filenames, "--object-mask-dirs") for d in cfg.object_mask_dirs]
            return [[(paths[i], None) for paths in per_object] for i in range(len(image_filenames))]
        id_paths = self._id_mask_paths(image_filenames)
        if id_paths is None:
            return None
        k = cfg.num_objects if cfg.num_objects is not None else self._meta().get("prob3d", {}).get("num_objects")
        if k is None:
            k = max(int(read_id_mask(p).max()) for p in id_paths)
        if k < 1:
            raise MaskError(f"the id masks hold no object (every pixel is 0; e.g. {id_paths[0]})")
        return [[(p, j) for j in range(1, int(k) + 1)] for p in id_paths]

    def _check_objects(self, image: Path, sources: List[ObjectSource]) -> None:
        """Per-object checks of one frame: readable, one size, ids in range, no full mask, no empty one (unless
        ``--allow-empty-masks``)."""
        cfg = self.config
        try:
            with Image.open(image) as im:
                image_hw = (im.size[1], im.size[0])
            sizes = [mask_size(path) for path, _ in sources]
        except (OSError, ValueError) as err:
            raise MaskError(f"frame {image.name}: cannot read an object mask: {err}") from err
        for j, ((path, _), hw) in enumerate(zip(sources, sizes, strict=True), start=1):
            if hw != sizes[0]:
                raise MaskError(
                    f"frame {image.name}: object {j}'s mask {path.name} is {hw[1]}x{hw[0]} but object 1's is "
                    f"{sizes[0][1]}x{sizes[0][0]}; every object's mask of a frame must have one size"
                )
        check_mask_size(image.name, sizes[0], image_hw)
        if not cfg.check_mask_content:
            return
        ids = {p for p, ident in sources if ident is not None}
        for path in ids:
            top = int(read_id_mask(path).max())
            if top > len(sources):
                raise MaskError(
                    f"frame {image.name}: the id mask {path.name} holds id {top} but the scene has {len(sources)} "
                    "objects (pass --num-objects)"
                )
        union = None
        for j, source in enumerate(sources, start=1):
            m = read_object_mask(source, cfg.mask_threshold)
            union = m if union is None else union | m
            if m.all():
                raise MaskError(
                    f"frame {image.name}: object {j}'s mask {source[0].name} marks every pixel, so its background "
                    "volume gets no pixel of this frame (inverted mask?)"
                )
            if not m.any() and not cfg.allow_empty_masks:
                raise MaskError(
                    f"frame {image.name}: object {j} has no pixel in {source[0].name} (wrong file or id?); pass "
                    "--allow-empty-masks if this frame does not see the object"
                )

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
        sources = self._object_sources(outputs.image_filenames)
        if sources is None:
            masks = self._mask_paths(outputs.image_filenames)
            for image, mask in zip(outputs.image_filenames, masks, strict=True):
                self._check(image, mask)
            objects: dict = {}
        else:
            for image, frame_sources in zip(outputs.image_filenames, sources, strict=True):
                self._check_objects(image, frame_sources)
            try:  # the union masks, when the frames have them (removal scores, --evaluate)
                masks = self._mask_paths(outputs.image_filenames)
            except MaskError:
                masks = None
            objects = {"num_objects": len(sources[0]), "object_mask_sources": sources}
            objects.update(self._object_background_metadata(outputs.image_filenames, len(sources[0])))
        outputs.metadata = {
            **outputs.metadata,
            "foreground_mask_filenames": masks,
            "foreground_mask_threshold": self.config.mask_threshold,
            **objects,
            **self._edit_metadata(outputs.image_filenames),
        }
        if masks is None:
            outputs.metadata.pop("foreground_mask_filenames")
        return outputs

    def _object_background_metadata(self, image_filenames: List[Path], k: int) -> dict:
        """``object_background_filenames`` (per frame, the exact render without each object), when every frame of a
        several-object toy scene has them."""
        frames = {Path(f["file_path"]).name: f for f in self._meta().get("frames", [])}
        entries = [frames.get(p.name, {}).get("object_background_file_paths") for p in image_filenames]
        if not all(e is not None and len(e) == k for e in entries):
            return {}
        return {"object_background_filenames": [[self._root() / r for r in e] for e in entries]}

    def _edit_metadata(self, image_filenames: List[Path]) -> dict:
        """The edited scene's ground truth (toy object-removal scenes), when every frame of the split has it."""
        cfg = self.config
        root = cfg.data if cfg.data.is_dir() else cfg.data.parent
        meta_path = cfg.data if cfg.data.suffix == ".json" else root / "transforms.json"
        if not meta_path.is_file():
            return {}
        meta = read_json(meta_path)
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
