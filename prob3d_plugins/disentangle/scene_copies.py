"""Copies of an ``object-removal`` scene with changed *training* data, for the removal benchmarks
(``benchmarks/disentangle_benchmark.py``): 2D-inpainted training images (:func:`make_inpainted_scene`, the per-frame
baseline), dilated, eroded or jittered training masks (:func:`make_noisy_mask_scene`, removal against mask noise,
thesis Fig. 6.9d) and inverted training masks (:func:`make_foreground_only_scene`, a NeRF of the masked foreground
region alone, Fig. 6.9b). Evaluation frames and all ground truth stay as they are; a copy that exists is reused.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
from PIL import Image

from prob3d_plugins.common.errors import DataError
from prob3d_plugins.common.files import atomic_folder, save_png
from prob3d_plugins.disentangle.dataparser import read_mask
from prob3d_plugins.disentangle.removal_metrics import inpaint_frames, noisy_mask


def read_rgb(path: Path) -> np.ndarray:
    """An image file as ``[H, W, 3]`` float32 RGB in [0, 1]."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(np.float32) / 255.0


def scene_frames(scene: Path) -> dict:
    """The frames of a scene's ``transforms.json`` by file name, each with the scene-wide keys merged in."""
    meta = json.loads((scene / "transforms.json").read_text())
    return {Path(f["file_path"]).name: {**meta, **f} for f in meta["frames"]}


def make_inpainted_scene(scene: Path, out: Path, method: str) -> Path:
    """A copy of ``scene`` whose *training* images are inpainted in 2D (evaluation images untouched)."""
    if (out / "transforms.json").exists():
        return out
    with atomic_folder(out) as tmp:
        shutil.copytree(scene, tmp, dirs_exist_ok=True)
        frames = scene_frames(scene)
        train = [f for f in frames.values() if f.get("split") == "train"]
        images = [read_rgb(scene / f["file_path"]) for f in train]
        masks = [read_mask(scene / f["foreground_mask_path"]) for f in train]
        for f, img in zip(train, inpaint_frames(images, masks, method), strict=True):
            save_png(tmp / f["file_path"], (img * 255 + 0.5).astype(np.uint8))  # this rounding, as before
        (tmp / "prob3d_scene.json").unlink(missing_ok=True)
    return out


def noisy_id_mask(ids: np.ndarray, kind: str, pixels: int, rng: np.random.Generator) -> np.ndarray:
    """An id mask (``[H, W]`` ints, k = object k, 0 = background) with each object's mask corrupted by
    :func:`~prob3d_plugins.disentangle.removal_metrics.noisy_mask` on its own (a jitter shifts each object its own way). A
    pixel keeps its object when that object's noisy mask still holds it; pixels that two dilated objects claim go
    to the lower id. An object eroded away keeps its central pixel (the parser refuses an object with no pixel)."""
    out = np.zeros_like(ids)
    noisy = {int(k): noisy_mask(ids == k, kind, pixels, rng) for k in np.unique(ids) if k > 0}  # type: ignore[arg-type]
    for k, m in noisy.items():
        out[m & (ids == k)] = k
    for k, m in noisy.items():
        out[m & (out == 0)] = k
    for k in noisy:
        if not (out == k).any():
            ys, xs = np.nonzero(ids == k)
            out[ys[len(ys) // 2], xs[len(xs) // 2]] = k
    return out


def make_noisy_mask_scene(scene: Path, out: Path, kind: str, pixels: int, seed: int = 0) -> Path:
    """A copy of ``scene`` whose *training* masks are corrupted by :func:`noisy_mask` (``dilate``, ``erode`` or
    ``jitter`` by ``pixels``); evaluation masks and all ground truth untouched. Several-object scenes: each object
    of the id masks (``object_mask_path``) is corrupted on its own (:func:`noisy_id_mask`) and the union masks are
    rewritten from them."""
    if (out / "transforms.json").exists():
        return out
    with atomic_folder(out) as tmp:
        shutil.copytree(scene, tmp, dirs_exist_ok=True)
        rng = np.random.default_rng(seed)
        for f in scene_frames(scene).values():
            if f.get("split") != "train":
                continue
            if f.get("object_mask_path"):
                with Image.open(scene / f["object_mask_path"]) as im:
                    ids = noisy_id_mask(np.asarray(im), kind, pixels, rng)
                save_png(tmp / f["object_mask_path"], ids.astype(np.uint8))
                save_png(tmp / f["foreground_mask_path"], (ids > 0).astype(np.uint8) * 255)
                continue
            m = noisy_mask(read_mask(scene / f["foreground_mask_path"]), kind, pixels, rng)  # type: ignore[arg-type]
            if not m.any():  # keep the parser's "no object pixel" check meaningful: an eroded-away mask keeps 1 pixel
                ys, xs = np.nonzero(read_mask(scene / f["foreground_mask_path"]))
                m[ys[len(ys) // 2], xs[len(xs) // 2]] = True
            save_png(tmp / f["foreground_mask_path"], m.astype(np.uint8) * 255)
        (tmp / "prob3d_scene.json").unlink(missing_ok=True)
    return out


def make_foreground_only_scene(scene: Path, out: Path) -> Path:
    """A copy of a one-object ``scene`` whose *training* masks are inverted (evaluation masks and all ground truth
    untouched), for the thesis' Fig. 6.9 (b): the background volume of a ``disentangled-nerf`` trained on it learns
    only the pixels *inside* the object's masks (eq 6.1 with the inverted mask), so it is a NeRF trained on the
    masked foreground region alone, beside the foreground that ours derives by eq 6.2."""
    if (out / "transforms.json").exists():
        return out
    with atomic_folder(out) as tmp:
        shutil.copytree(scene, tmp, dirs_exist_ok=True)
        for f in scene_frames(scene).values():
            if f.get("split") != "train":
                continue
            if f.get("object_mask_path"):
                raise DataError(f"{scene}: the foreground-only copy is for one-object scenes (it has id masks)")
            m = read_mask(scene / f["foreground_mask_path"])
            save_png(tmp / f["foreground_mask_path"], (~m).astype(np.uint8) * 255)
        (tmp / "prob3d_scene.json").unlink(missing_ok=True)
    return out
