"""Where an object is: its box in the model's coordinates, from the training masks (the visual hull).

The edits that move an object (``transform``) need the object's extent: the edited sampling adds samples only
where rays cross the moved box (``disentangle/tasks.py``), and the rotation centre defaults to the box's centre.
The box from the two trained volumes (:func:`prob3d_plugins.disentangle.tasks.foreground_bounds`) is only as tight
as the disentanglement: on a short-trained toy run it covers most of the floor (measured in
``benchmarks/results/``), because the full volume holds opaque cells there that the background volume does not.

The training masks give a tight box whatever the training did: the *visual hull* is the set of points that project
inside the object's mask in every training view that sees them [Laurentini 1994]. It holds the object (with exact
masks) and, for views around the object, little else; dilating the masks by a pixel keeps thin parts that fall
between pixel centres.
"""

from __future__ import annotations

from typing import List, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from nerfstudio.cameras.cameras import Cameras, CameraType
from torch import Tensor

from prob3d_plugins.common.errors import ConfigError, DataError


def project_points(cameras: Cameras, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel coordinates of ``points`` ``[P, 3]`` in every camera (pinhole, nerfstudio's OpenGL convention: the
    camera looks along -z, the image y axis points down). Returns ``x`` ``[N, P]`` (column), ``y`` ``[N, P]`` (row)
    in nerfstudio's image coordinates (pixel ``(i, j)`` spans ``[j, j + 1) x [i, i + 1)``), and ``depth``
    ``[N, P]`` in front of the camera (<= 0 behind it)."""
    c2w = cameras.camera_to_worlds.to(points)
    rot, origin = c2w[:, :3, :3], c2w[:, :3, 3]
    local = torch.einsum("nji,npj->npi", rot, points[None] - origin[:, None])  # R^T (p - o)
    depth = -local[..., 2]
    safe = torch.where(depth.abs() > 1e-9, depth, torch.full_like(depth, 1e-9))
    fx, fy = cameras.fx.to(points)[:, :1], cameras.fy.to(points)[:, :1]
    cx, cy = cameras.cx.to(points)[:, :1], cameras.cy.to(points)[:, :1]
    return cx + fx * local[..., 0] / safe, cy - fy * local[..., 1] / safe, depth


def mask_hull_bounds(
    cameras: Cameras,
    masks: Sequence[np.ndarray | Tensor],
    aabb: Tensor,
    resolution: int = 64,
    min_views: int = 2,
    dilate: int = 1,
    occluders: Optional[Sequence[np.ndarray | Tensor]] = None,
    min_own: float = 0.5,
) -> Optional[Tensor]:
    """Axis-aligned box ``[2, 3]`` of the visual hull of one object's training masks, on a ``resolution``^3 grid
    over ``aabb``, grown by one grid cell; None when the hull is empty.

    A grid point belongs to the hull when it projects inside the image of at least ``min_views`` cameras and inside
    the mask (dilated by ``dilate`` pixels) in every camera whose image it projects into. ``masks`` are boolean
    ``[H, W]``, one per camera (resized to the camera's image size, nearest neighbour). Pinhole cameras only
    (lens distortion ignored); ValueError for other camera types or a mask count that differs from the cameras'.

    Several objects: ``occluders`` (per camera, the other objects' masks) are pixels where this object may be hidden
    behind another one (an id mask gives each pixel to the object in front), so they do not carve; a point must then
    also fall on this object's own mask in at least ``min_own`` of the views that see it (which leaves out the other
    objects themselves)."""
    if len(masks) != len(cameras) or (occluders is not None and len(occluders) != len(cameras)):
        raise ValueError(f"mask hull: {len(masks)} masks for {len(cameras)} cameras")
    if not bool((cameras.camera_type == CameraType.PERSPECTIVE.value).all()):
        raise DataError("mask hull: only pinhole (perspective) cameras are supported")
    device = aabb.device
    axes = [torch.linspace(float(aabb[0, i]), float(aabb[1, i]), resolution, device=device) for i in range(3)]
    cell = float((aabb[1] - aabb[0]).max()) / (resolution - 1)
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    seen = torch.zeros(len(points), dtype=torch.long, device=device)
    own = torch.zeros(len(points), dtype=torch.long, device=device)
    outside = torch.zeros(len(points), dtype=torch.bool, device=device)

    def image(m, h: int, w: int) -> Tensor:
        out = torch.as_tensor(np.asarray(m), device=device).float()
        if tuple(out.shape) != (h, w):
            out = F.interpolate(out[None, None], size=(h, w), mode="nearest")[0, 0]
        if dilate > 0:
            out = F.max_pool2d(out[None, None], 2 * dilate + 1, stride=1, padding=dilate)[0, 0]
        return out > 0.5

    for i in range(len(cameras)):
        h, w = int(cameras.height[i, 0]), int(cameras.width[i, 0])
        mask = image(masks[i], h, w)
        x, y, depth = (t[0] for t in project_points(cameras[i : i + 1], points))
        in_view = (depth > 0) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
        row, col = y.clamp(0, h - 1).long(), x.clamp(0, w - 1).long()
        on_mask = mask[row, col]
        hidden_ok = on_mask if occluders is None else on_mask | image(occluders[i], h, w)[row, col]
        seen += in_view.long()
        own += (in_view & on_mask).long()
        outside |= in_view & ~hidden_ok
    keep = (seen >= min_views) & ~outside
    if occluders is not None:
        keep &= own >= min_own * seen
    hull = points[keep]
    if len(hull) == 0:
        return None
    return torch.stack([hull.min(dim=0).values - cell, hull.max(dim=0).values + cell])


def training_masks(dataset, object_id: int = 1) -> List[np.ndarray]:
    """Object ``object_id``'s boolean training masks, one per image of a ``prob3d-masked`` dataset (its metadata's
    ``foreground_mask_filenames``, or ``object_mask_sources`` for several objects; see :func:`other_masks`)."""
    from prob3d_plugins.disentangle.dataparser import read_mask, read_object_mask

    metadata = dataset.metadata
    threshold = float(metadata.get("foreground_mask_threshold", 0.5))
    sources = metadata.get("object_mask_sources")
    if sources is not None:
        if not 1 <= object_id <= len(sources[0]):
            raise ConfigError(f"object {object_id} does not exist: the data has {len(sources[0])} object(s)")
        return [read_object_mask(per[object_id - 1], threshold) for per in sources]
    if object_id != 1:
        raise ConfigError(f"object {object_id} does not exist: the data has one object")
    files = metadata.get("foreground_mask_filenames")
    if files is None:
        raise ConfigError("the dataset has no foreground masks (prob3d-masked data)")
    return [read_mask(path, threshold) for path in files]


def other_masks(dataset, object_id: int = 1) -> Optional[List[np.ndarray]]:
    """Per image, the union of the *other* objects' masks of a several-object dataset (None for one object): the
    pixels where object ``object_id`` may be hidden (``occluders`` of :func:`mask_hull_bounds`)."""
    sources = dataset.metadata.get("object_mask_sources")
    if sources is None or len(sources[0]) == 1:
        return None
    others = [k for k in range(1, len(sources[0]) + 1) if k != object_id]
    per_object = [training_masks(dataset, k) for k in others]
    return [np.logical_or.reduce([m[i] for m in per_object]) for i in range(len(sources))]


def object_bounds(model, dataset, object_id: int = 1) -> tuple[Optional[Tensor], str]:
    """The box of object ``object_id`` in the model's coordinates and where it came from: the visual hull of its
    training masks (:func:`mask_hull_bounds` on ``dataset``, the training split) when the data has masks and pinhole
    cameras, else :func:`~prob3d_plugins.disentangle.tasks.foreground_bounds` of the trained volumes (the active
    object's). Returns ``(box or None, "mask hull" | "foreground density")``."""
    from prob3d_plugins.disentangle.tasks import foreground_bounds

    aabb = model.scene_box.aabb.to(model.device)
    try:
        masks, occluders = training_masks(dataset, object_id), other_masks(dataset, object_id)
        box = mask_hull_bounds(dataset.cameras, masks, aabb, occluders=occluders)
    except (ValueError, OSError):
        box = None
    if box is not None:
        return box, "mask hull"
    return foreground_bounds(model), "foreground density"
