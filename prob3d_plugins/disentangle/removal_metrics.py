"""Object-removal evaluation on toy ``object-removal`` scenes (thesis ch. 6), against exact background renders.

- :func:`region_metrics`: PSNR / SSIM (/ LPIPS) of a result inside the object's mask, where the background must be
  invented (outside it every method just reproduces the photo).
- :func:`inpaint_frames`: the per-frame 2D baselines, opencv's ``cv2.inpaint`` (Telea or Navier-Stokes) and
  scikit-image's biharmonic inpainting.
- :func:`reprojection_error`: multi-view consistency. The removed region of view i is lifted to 3D with the *exact*
  background depth, projected into a neighbouring view j, and compared with view j's result there (visible points
  only). A 3D-consistent result scores near the ground truth's own floor (shading and resampling); per-frame 2D
  inpainting invents each view separately and scores higher.

- :class:`EditTruth`: exact ground truth of an edit on a toy scene (the background renders for removal and
  camouflage, the edited renders for ``transform --scene-edit``) and its scores (PSNR / SSIM inside the object's
  mask, or inside the union of the old and new masks for a transform; PSNR of the whole image).
- :func:`noisy_mask`: dilated, eroded or jittered masks (robustness of removal to mask noise, thesis Fig. 6.9d).

Images are ``[H, W, 3]`` float arrays in [0, 1], masks ``[H, W]`` bool, depths ``[H, W]`` z-depth in scene units
(0 = no surface), cameras 4x4 camera-to-world (OpenGL axes) with pinhole intrinsics ``(fx, fy, cx, cy)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Sequence

import cv2
import numpy as np
import torch

from prob3d_plugins.common.errors import ConfigError, DataError
from prob3d_plugins.common.image_metrics import masked_lpips, masked_psnr, masked_ssim, psnr

InpaintMethod = Literal["telea", "ns", "biharmonic"]


def region_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    mask: np.ndarray,
    spatial_lpips: Optional[Callable] = None,
) -> Dict[str, float]:
    """PSNR (per channel, averaged), SSIM and optionally LPIPS inside ``mask``; NaN when the mask is empty."""
    p, g, m = torch.from_numpy(pred).float(), torch.from_numpy(gt).float(), torch.from_numpy(mask).bool()
    out = {"psnr": masked_psnr(p, g, m), "ssim": masked_ssim(p, g, m)}
    if spatial_lpips is not None:
        out["lpips"] = masked_lpips(p, g, m, spatial_lpips)
    return out


def inpaint_frames(
    images: Sequence[np.ndarray],
    masks: Sequence[np.ndarray],
    method: InpaintMethod = "telea",
    radius: int = 3,
    dilate: int = 1,
) -> list[np.ndarray]:
    """Per-frame 2D inpainting: ``cv2.inpaint`` (``telea``: Telea 2004; ``ns``: Navier-Stokes; ``radius`` is their
    neighbourhood) or scikit-image's ``inpaint_biharmonic`` (``biharmonic``: the smooth fill that solves the
    biharmonic equation inside the mask, per channel). Masks are dilated by ``dilate`` pixels first, so
    anti-aliased object borders are filled too. Images are quantised to 8 bits first for every method, so all
    start from the same pixels."""
    if method not in ("telea", "ns", "biharmonic"):
        raise ConfigError(f"unknown inpainting method {method!r}; choose telea, ns or biharmonic")
    kernel = np.ones((2 * dilate + 1, 2 * dilate + 1), np.uint8)
    out = []
    for img, m in zip(images, masks, strict=True):
        u8 = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
        mk = m.astype(np.uint8) * 255
        if dilate > 0:
            mk = cv2.dilate(mk, kernel)
        if method == "biharmonic":
            from skimage.restoration import inpaint_biharmonic

            filled = inpaint_biharmonic(u8.astype(np.float64) / 255.0, mk > 0, channel_axis=-1)
            out.append(np.clip(filled, 0.0, 1.0).astype(np.float32))
        else:
            flag = {"telea": cv2.INPAINT_TELEA, "ns": cv2.INPAINT_NS}[method]
            out.append(cv2.inpaint(u8, mk, radius, flag).astype(np.float32) / 255.0)
    return out


def _unproject(depth: np.ndarray, c2w: np.ndarray, intr: Sequence[float], ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy = intr
    z = depth[ys, xs]
    cam = np.stack([(xs + 0.5 - cx) / fx * z, -(ys + 0.5 - cy) / fy * z, -z, np.ones_like(z)], axis=-1)
    return (cam @ c2w.T)[:, :3]


# Not kornia's warp_frame_depth: one camera matrix for both views, no projected depth (needed); cv2.remap warps.
def _project(points: np.ndarray, c2w: np.ndarray, intr: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    fx, fy, cx, cy = intr
    w2c = np.linalg.inv(c2w)
    cam = np.concatenate([points, np.ones((len(points), 1))], axis=-1) @ w2c.T
    z = -cam[:, 2]
    safe = np.where(z > 1e-8, z, 1.0)
    u = fx * cam[:, 0] / safe + cx - 0.5
    v = -fy * cam[:, 1] / safe + cy - 0.5
    return u, v, z


def reprojection_error(
    result_i: np.ndarray,
    result_j: np.ndarray,
    mask_i: np.ndarray,
    depth_i: np.ndarray,
    depth_j: np.ndarray,
    c2w_i: np.ndarray,
    c2w_j: np.ndarray,
    intr_i: Sequence[float],
    intr_j: Sequence[float],
    depth_tolerance: float = 0.02,
) -> tuple[float, int]:
    """Mean absolute colour difference between view i's result inside ``mask_i`` and view j's result at the
    reprojected points (bilinear), over the points that land in view j and are visible there (their depth matches
    ``depth_j`` within ``depth_tolerance`` relative). Returns (error, number of points); NaN and 0 when none."""
    ys, xs = np.nonzero(mask_i & (depth_i > 0))
    if len(ys) == 0:
        return math.nan, 0
    pts = _unproject(depth_i, c2w_i, intr_i, ys, xs)
    u, v, z = _project(pts, c2w_j, intr_j)
    h, w = depth_j.shape
    inside = (z > 1e-6) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    ui = np.clip(np.rint(u).astype(int), 0, w - 1)
    vi = np.clip(np.rint(v).astype(int), 0, h - 1)
    dj = depth_j[vi, ui]
    visible = inside & (dj > 0) & (np.abs(dj - z) <= depth_tolerance * np.maximum(z, 1e-6))
    if not visible.any():
        return math.nan, 0
    map_x = u[visible].astype(np.float32).reshape(1, -1)
    map_y = v[visible].astype(np.float32).reshape(1, -1)
    sampled = cv2.remap(result_j.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)[0]
    err = np.abs(result_i[ys[visible], xs[visible]] - sampled).mean()
    return float(err), int(visible.sum())


def sequence_reprojection_error(
    results: Sequence[np.ndarray],
    masks: Sequence[np.ndarray],
    depths: Sequence[np.ndarray],
    c2ws: Sequence[np.ndarray],
    intrinsics: Sequence[Sequence[float]],
    depth_tolerance: float = 0.02,
) -> float:
    """:func:`reprojection_error` between each view and the next one (both directions), averaged with the number
    of points as weights. Views are taken in the given order (a capture path)."""
    total, count = 0.0, 0
    for i in range(len(results) - 1):
        for a, b in ((i, i + 1), (i + 1, i)):
            err, n = reprojection_error(
                results[a],
                results[b],
                masks[a],
                depths[a],
                depths[b],
                c2ws[a],
                c2ws[b],
                intrinsics[a],
                intrinsics[b],
                depth_tolerance,
            )
            if n:
                total += err * n
                count += n
    return total / count if count else math.nan


# ---- exact ground truth of edits ------------------------------------------------------------------------------------


def _load_rgb(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(np.float32) / 255.0


def _load_mask(path: Path) -> np.ndarray:
    from prob3d_plugins.disentangle.dataparser import read_mask

    return read_mask(path)


@dataclass
class EditTruth:
    """Ground-truth images and scoring regions of one dataset split for an edit (see the module docstring)."""

    images: List[Path]
    """The exact renders of the edited scene, one per camera of the split."""
    masks: List[List[Path]]
    """Per camera, the masks whose union is the scored region."""
    against: str
    """What the renders are compared with (``background`` or ``edited``)."""
    region: str
    """How the region is made (for the report)."""

    @classmethod
    def from_metadata(cls, metadata: dict, kind: Literal["background", "edited"]) -> EditTruth:
        """From a ``prob3d-masked`` parser's metadata; raises ValueError naming what the scene lacks."""
        masks = metadata.get("foreground_mask_filenames")
        if masks is None:
            raise DataError("--evaluate needs a scene with foreground masks (prob3d-masked data)")
        if kind == "background":
            images = metadata.get("background_filenames")
            if images is None:
                raise DataError("--evaluate: this scene has no exact background renders (background_file_path)")
            return cls(list(images), [[m] for m in masks], "background", "object mask")
        images = metadata.get("edited_filenames")
        new = metadata.get("edited_mask_filenames")
        if images is None or new is None:
            raise DataError(
                "--evaluate: this scene has no exact renders of the edited object (make it with prob3d-make-scene "
                "object-removal, whose --edit is on by default)"
            )
        return cls(
            list(images), [[a, b] for a, b in zip(masks, new, strict=True)], "edited", "union of old and new masks"
        )

    def score(self, index: int, pred: np.ndarray) -> Dict[str, float]:
        """PSNR / SSIM of ``pred`` (``[H, W, 3]``) inside the region of camera ``index``, and whole-image PSNR."""
        gt = _load_rgb(self.images[index])
        if gt.shape != pred.shape:
            raise DataError(
                f"{self.images[index].name}: ground truth is {gt.shape[1]}x{gt.shape[0]} but the render is "
                f"{pred.shape[1]}x{pred.shape[0]} (evaluate at the scene's resolution)"
            )
        region = np.zeros(gt.shape[:2], dtype=bool)
        for m in self.masks[index]:
            mask = _load_mask(m)
            if mask.shape != region.shape:
                mask = cv2.resize(mask.astype(np.uint8), region.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
            region |= mask
        out = region_metrics(pred, gt, region)
        out["psnr_image"] = psnr(np.clip(pred, 0, 1), gt)
        out["region_pixels"] = int(region.sum())
        return out


def summarise_scores(scores: Sequence[Dict[str, float]]) -> Dict[str, float]:
    """Mean of each score over the frames (NaN frames, with an empty region, left out)."""
    if not scores:
        return {}
    keys = [k for k in scores[0] if k != "region_pixels"]
    return {k: float(np.nanmean([s[k] for s in scores])) for k in keys}


def scene_edit_in_model_frame(dataparser_outputs):
    """The scene's recorded edit (``metadata["scene_edit"]``, a world-space 4x4 similarity) as a
    :class:`~prob3d_plugins.disentangle.volume_mixing.Similarity` in the model's frame, ``D M D^-1`` with ``D`` the
    dataparser's map ``p -> scale (R p + t)``. None when the scene records no edit."""
    import torch

    from prob3d_plugins.disentangle.volume_mixing import Similarity

    edit = getattr(dataparser_outputs, "metadata", {}).get("scene_edit")
    if edit is None:
        return None
    world = torch.tensor(edit["matrix"], dtype=torch.float64)
    d = torch.eye(4, dtype=torch.float64)
    d[:3, :] = torch.as_tensor(dataparser_outputs.dataparser_transform, dtype=torch.float64)[:3, :]
    d[:3, :] *= float(dataparser_outputs.dataparser_scale)
    return Similarity.from_matrix(d @ world @ torch.linalg.inv(d))


# ---- mask noise -----------------------------------------------------------------------------------------------------

MaskNoise = Literal["none", "dilate", "erode", "jitter"]


def noisy_mask(mask: np.ndarray, kind: MaskNoise, pixels: int, rng: np.random.Generator) -> np.ndarray:
    """A corrupted copy of a boolean mask: ``dilate`` / ``erode`` by ``pixels`` (a square kernel), or ``jitter``:
    shifted by a random offset with ``max(|dx|, |dy|) == pixels`` (drawn from ``rng``, per mask; borders filled with
    background). ``none`` or ``pixels == 0`` returns a copy."""
    if kind == "none" or pixels <= 0:
        return mask.copy()
    m = mask.astype(np.uint8)
    kernel = np.ones((2 * pixels + 1, 2 * pixels + 1), np.uint8)
    if kind == "dilate":
        return cv2.dilate(m, kernel) > 0
    if kind == "erode":
        return cv2.erode(m, kernel) > 0
    if kind == "jitter":
        ring = [
            (x, y)
            for x in range(-pixels, pixels + 1)
            for y in range(-pixels, pixels + 1)
            if max(abs(x), abs(y)) == pixels
        ]
        dx, dy = ring[int(rng.integers(len(ring)))]
        h, w = m.shape
        shift = np.float32([[1, 0, dx], [0, 1, dy]])
        return cv2.warpAffine(m, shift, (w, h), flags=cv2.INTER_NEAREST, borderValue=0) > 0
    raise ConfigError(f"unknown mask noise {kind!r}; choose none, dilate, erode or jitter")
