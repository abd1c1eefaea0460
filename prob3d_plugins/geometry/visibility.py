"""Frustum visibility counts: how many training cameras see a 3D point.

This is the one implementation of the visibility test of the thesis (sec. 5.5 and eq 5.11): the two-video
evaluation masks count, for every evaluation pixel, the training-video cameras whose frustum contains the
back-projected (pseudo-)ground-truth point, and the Nerfbusters visibility loss penalises density at samples that
fewer than one training camera sees.

As in the paper the default test has **no occlusion test**: a point counts as seen by a camera when it lies in
front of it and projects inside its image (lens distortion is ignored). ``occlusion=True`` goes beyond the paper: a
point only counts when it is not behind the surface that camera saw, i.e. its depth in that camera is at most the
camera's own z-depth map at the pixel it projects to (times ``1 + occlusion_tolerance``). Pixels where the camera
saw no surface (depth 0) occlude nothing.

Conventions: cameras are nerfstudio's (camera-to-world, OpenGL axes: the camera looks along -z, y is up); pixel
``(u, v)`` covers ``[u, u + 1) x [v, v + 1)`` so the principal point of a centred camera is ``(W / 2, H / 2)``.
The work is vectorised over points and cameras and chunked over both, so memory stays bounded by
``point_chunk * camera_chunk`` elements whatever the number of points and cameras.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import torch
from torch import Tensor


@dataclass
class FrustumCameras:
    """Pinhole cameras as plain tensors, ready for projection (one device, one dtype)."""

    w2c: Tensor
    """(C, 3, 4) world-to-camera matrices, OpenGL camera axes."""
    intrinsics: Tensor
    """(C, 4) fx, fy, cx, cy in pixels."""
    width: Tensor
    """(C,) image widths in pixels."""
    height: Tensor
    """(C,) image heights in pixels."""
    depths: Optional[Tensor] = None
    """(C, H, W) z-depth maps of what each camera saw (0 = no surface), in the cameras' world units; needed only for
    the occlusion-aware test. All maps share one size: that of the largest camera (smaller ones are zero-padded)."""

    def __len__(self) -> int:
        return int(self.w2c.shape[0])

    @property
    def origins(self) -> Tensor:
        """(C, 3) camera centres in world coordinates."""
        rot = self.w2c[:, :3, :3]
        return -(rot.transpose(1, 2) @ self.w2c[:, :3, 3:]).squeeze(-1)

    def to(self, device: torch.device | str) -> FrustumCameras:
        """The same cameras on ``device``."""
        return FrustumCameras(
            self.w2c.to(device),
            self.intrinsics.to(device),
            self.width.to(device),
            self.height.to(device),
            None if self.depths is None else self.depths.to(device),
        )

    @staticmethod
    def from_c2w(
        c2w: Tensor,
        fx: Tensor,
        fy: Tensor,
        cx: Tensor,
        cy: Tensor,
        width: Tensor,
        height: Tensor,
        depths: Optional[Sequence[Tensor]] = None,
    ) -> FrustumCameras:
        """Build from camera-to-world matrices ((C, 3, 4) or (C, 4, 4)) and per-camera intrinsics ((C,) each)."""
        c2w = c2w.float()
        rot = c2w[:, :3, :3]
        rot_t = rot.transpose(1, 2)
        w2c = torch.cat([rot_t, -rot_t @ c2w[:, :3, 3:4]], dim=-1)
        count = c2w.shape[0]

        def per_camera(x: Tensor | float) -> Tensor:
            return torch.as_tensor(x, dtype=torch.float32).reshape(-1).expand(count).clone()

        intr = torch.stack([per_camera(fx), per_camera(fy), per_camera(cx), per_camera(cy)], dim=-1)
        w, h = per_camera(width).round().long(), per_camera(height).round().long()
        stacked = None
        if depths is not None:
            if len(depths) != count:
                raise ValueError(f"got {len(depths)} depth maps for {count} cameras")
            hmax, wmax = int(h.max()), int(w.max())
            stacked = torch.zeros(count, hmax, wmax, dtype=torch.float32)
            for i, d in enumerate(depths):
                d = torch.as_tensor(d, dtype=torch.float32).reshape(d.shape[0], d.shape[1])
                if tuple(d.shape) != (int(h[i]), int(w[i])):
                    raise ValueError(f"depth map {i} is {tuple(d.shape)}, camera {i} is {(int(h[i]), int(w[i]))}")
                stacked[i, : d.shape[0], : d.shape[1]] = d
        return FrustumCameras(w2c, intr, w, h, stacked)

    @staticmethod
    def from_cameras(cameras, depths: Optional[Sequence[Tensor]] = None) -> FrustumCameras:
        """Build from a nerfstudio ``Cameras`` object (any batch shape; flattened)."""
        cams = cameras.flatten() if len(cameras.shape) > 1 else cameras
        return FrustumCameras.from_c2w(
            cams.camera_to_worlds.detach().cpu(),
            cams.fx.detach().cpu().reshape(-1),
            cams.fy.detach().cpu().reshape(-1),
            cams.cx.detach().cpu().reshape(-1),
            cams.cy.detach().cpu().reshape(-1),
            cams.width.detach().cpu().reshape(-1),
            cams.height.detach().cpu().reshape(-1),
            depths,
        )


def _count_chunk(
    points: Tensor, cams: FrustumCameras, lo: int, hi: int, occlusion: bool, occlusion_tolerance: float
) -> Tensor:
    """(P,) number of cameras ``lo:hi`` that see each of ``points`` (P, 3)."""
    w2c = cams.w2c[lo:hi]  # (c, 3, 4)
    p = torch.einsum("cij,pj->cpi", w2c[:, :, :3], points) + w2c[:, None, :, 3]  # (c, P, 3)
    z = -p[..., 2]  # depth in front of the camera (OpenGL looks along -z)
    intr = cams.intrinsics[lo:hi]
    safe_z = torch.where(z > 0, z, torch.ones_like(z))
    u = intr[:, 0:1] * p[..., 0] / safe_z + intr[:, 2:3]
    v = -intr[:, 1:2] * p[..., 1] / safe_z + intr[:, 3:4]
    w = cams.width[lo:hi, None].to(u.dtype)
    h = cams.height[lo:hi, None].to(u.dtype)
    seen = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    if occlusion:
        assert cams.depths is not None
        maps = cams.depths[lo:hi]  # (c, H, W)
        width_max = maps.shape[2]
        col = u.clamp(0, width_max - 1).long()
        row = v.clamp(0, maps.shape[1] - 1).long()
        surface = torch.gather(maps.reshape(maps.shape[0], -1), 1, row * width_max + col)
        seen &= (surface <= 0) | (z <= surface * (1.0 + occlusion_tolerance))
    return seen.sum(dim=0, dtype=torch.int32)


@torch.no_grad()
def frustum_visibility_counts(
    points: Tensor,
    cameras: FrustumCameras,
    occlusion: bool = False,
    occlusion_tolerance: float = 0.02,
    point_chunk: int = 1 << 17,
    camera_chunk: int = 64,
) -> Tensor:
    """Number of ``cameras`` whose frustum contains each point (sec. 5.5; V of eq 5.11 is ``counts < 1``).

    Args:
        points: (..., 3) world points, on any device (the cameras are moved there).
        cameras: the (training) cameras.
        occlusion: also require the point not to be hidden behind the surface each camera saw (needs
            ``cameras.depths``). The paper has no occlusion test; this option is ours.
        occlusion_tolerance: relative slack of the occlusion test (a point at depth z in a camera that saw a surface at
            depth s is visible when z <= s * (1 + tolerance)); absorbs the nearest-pixel lookup on slanted surfaces.
        point_chunk: points per chunk.
        camera_chunk: cameras per chunk (``point_chunk * camera_chunk`` bounds the temporaries).

    Returns:
        (...) int32 counts.
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    if occlusion and cameras.depths is None:
        raise ValueError("the occlusion-aware visibility test needs the cameras' depth maps (FrustumCameras.depths)")
    lead = points.shape[:-1]
    flat = points.reshape(-1, 3).float()
    cams = cameras.to(flat.device)
    counts = torch.zeros(flat.shape[0], dtype=torch.int32, device=flat.device)
    for start in range(0, flat.shape[0], point_chunk):
        chunk = flat[start : start + point_chunk]
        acc = counts[start : start + point_chunk]
        for lo in range(0, len(cams), camera_chunk):
            acc += _count_chunk(chunk, cams, lo, min(lo + camera_chunk, len(cams)), occlusion, occlusion_tolerance)
    return counts.reshape(lead)
