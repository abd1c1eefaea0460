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

from prob3d_plugins.common.errors import DataError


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
                    raise DataError(f"depth map {i} is {tuple(d.shape)}, camera {i} is {(int(h[i]), int(w[i]))}")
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


# Not kornia's project_points: it divides by z per point; this frustum test is one division-free, chunked matmul.
def _pixel_matrix(cams: FrustumCameras, lo: int, hi: int) -> Tensor:
    """(4, 3c) matrix taking homogeneous world points to ``[a | b | z]`` for cameras ``lo:hi``: ``z`` is the depth in
    front of the camera (OpenGL looks along -z) and ``(u, v) = (a / z, b / z)`` the pixel coordinates."""
    w2c = cams.w2c[lo:hi]
    fx, fy, cx, cy = (t[:, None] for t in cams.intrinsics[lo:hi].unbind(-1))
    x, y, z = w2c[:, 0], w2c[:, 1], -w2c[:, 2]  # (c, 4) rows
    return torch.cat([fx * x + cx * z, -fy * y + cy * z, z], dim=0).T.contiguous()


def _frustum_matrix(cams: FrustumCameras, lo: int, hi: int) -> Tensor:
    """(4, 4c) matrix giving ``[2a - Wz | 2b - Hz | Wz | Hz]`` (see :func:`_pixel_matrix`): the frustum test
    ``z > 0, 0 < u < W, 0 < v < H`` is then ``|2a - Wz| < Wz and |2b - Hz| < Hz``, one matrix product and no division
    (points exactly on the image border count as outside)."""
    c = hi - lo
    abz = _pixel_matrix(cams, lo, hi)
    a, b, z = abz[:, :c], abz[:, c : 2 * c], abz[:, 2 * c :]
    w = cams.width[lo:hi].to(abz.dtype)
    h = cams.height[lo:hi].to(abz.dtype)
    return torch.cat([2 * a - w * z, 2 * b - h * z, w * z, h * z], dim=1)


def _count_chunk(
    points_h: Tensor,
    frustum: Tensor,
    pixel: Optional[Tensor],
    depths: Optional[Tensor],
    occlusion_tolerance: float,
) -> Tensor:
    """(P,) number of cameras of one chunk that see each of the homogeneous ``points_h`` (P, 4), given the chunk's
    :func:`_frustum_matrix` and, for the occlusion test, its :func:`_pixel_matrix` and (c, H, W) depth maps."""
    c = frustum.shape[1] // 4
    out = points_h @ frustum  # (P, 4c)
    du, dv, wz, hz = out[:, :c], out[:, c : 2 * c], out[:, 2 * c : 3 * c], out[:, 3 * c :]
    seen = du.abs_() < wz
    seen &= dv.abs_() < hz
    if pixel is not None and depths is not None:
        abz = points_h @ pixel
        z = abz[:, 2 * c :]
        safe_z = torch.where(seen, z, torch.ones_like(z))
        col = (abz[:, :c] / safe_z).clamp(0, depths.shape[2] - 1).long()
        row = (abz[:, c : 2 * c] / safe_z).clamp(0, depths.shape[1] - 1).long()
        surface = torch.gather(depths.reshape(c, -1), 1, (row * depths.shape[2] + col).T).T  # (P, c)
        seen &= (surface <= 0) | (z <= surface * (1.0 + occlusion_tolerance))
    return seen.sum(dim=1, dtype=torch.int32)


@torch.no_grad()
def frustum_visibility_counts(
    points: Tensor,
    cameras: FrustumCameras,
    occlusion: bool = False,
    occlusion_tolerance: float = 0.02,
    point_chunk: int = 1 << 13,
    camera_chunk: int = 256,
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
    spans = [(lo, min(lo + camera_chunk, len(cams))) for lo in range(0, len(cams), camera_chunk)]
    per_chunk = [
        (
            _frustum_matrix(cams, lo, hi),
            _pixel_matrix(cams, lo, hi) if occlusion else None,
            cams.depths[lo:hi] if occlusion and cams.depths is not None else None,
        )
        for lo, hi in spans
    ]
    for start in range(0, flat.shape[0], point_chunk):
        chunk = flat[start : start + point_chunk]
        chunk = torch.cat([chunk, torch.ones_like(chunk[:, :1])], dim=-1)
        acc = counts[start : start + point_chunk]
        for frustum, pixel, depths in per_chunk:
            acc += _count_chunk(chunk, frustum, pixel, depths, occlusion_tolerance)
    return counts.reshape(lead)
