"""Pinhole cameras in nerfstudio's convention and the camera trajectories of the toy scenes.

Convention (the same as nerfstudio's ``transforms.json``): ``c2w`` is camera-to-world with OpenGL axes, so the camera
looks along its local -z, x points right and y up in the image. Pixel (u, v) (column, row) has its centre at
(u + 0.5, v + 0.5), and its ray direction in camera coordinates is ``((u + 0.5 - cx) / fx, -(v + 0.5 - cy) / fy, -1)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Camera:
    """A pinhole camera."""

    c2w: np.ndarray
    """4x4 camera-to-world matrix, OpenGL axes."""
    fx: float
    """Focal length in pixels along x."""
    fy: float
    """Focal length in pixels along y."""
    cx: float
    """Principal point x in pixels."""
    cy: float
    """Principal point y in pixels."""
    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""

    @property
    def origin(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return self.c2w[:3, 3]

    @property
    def forward(self) -> np.ndarray:
        """Unit viewing direction (the optical axis) in world coordinates."""
        return -self.c2w[:3, 2]

    def camera_directions(self) -> np.ndarray:
        """(H*W, 3) un-normalised ray directions in camera coordinates, with z = -1, row-major."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5, indexing="xy")
        x = (u.reshape(-1) - self.cx) / self.fx
        y = -(v.reshape(-1) - self.cy) / self.fy
        return np.stack([x, y, -np.ones_like(x)], axis=-1)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space ray origins and unit directions, (H*W, 3) each, row-major."""
        d = self.camera_directions() @ self.c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return np.broadcast_to(self.origin, d.shape).copy(), d

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """World points (H*W, 3) of a z-depth map (H, W); pixels with depth 0 give the camera centre."""
        pts_cam = self.camera_directions() * depth.reshape(-1, 1)
        return pts_cam @ self.c2w[:3, :3].T + self.origin

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) (continuous, pixel centres at +0.5) and z-depths (N,) of world points."""
        w2c = np.linalg.inv(self.c2w)
        p = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = -p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[:, 0] / z + self.cx
            v = -self.fy * p[:, 1] / z + self.cy
        return np.stack([u, v], axis=-1), z

    def to_json(self) -> dict:
        """The per-frame intrinsics as nerfstudio's ``transforms.json`` keys."""
        return {"fl_x": self.fx, "fl_y": self.fy, "cx": self.cx, "cy": self.cy, "w": self.width, "h": self.height}


def look_at(
    eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0]), roll: float = 0.0
) -> np.ndarray:
    """Camera-to-world (OpenGL axes) of a camera at ``eye`` looking at ``target``, rolled by ``roll`` radians."""
    eye = np.asarray(eye, np.float64)
    forward = np.asarray(target, np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-8:  # looking straight up or down
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        right, true_up = c * right + s * true_up, -s * right + c * true_up
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, true_up, -forward, eye
    return c2w


def make_camera(c2w: np.ndarray, resolution: int, fov_deg: float) -> Camera:
    """A square camera with the given horizontal field of view."""
    f = 0.5 * resolution / np.tan(0.5 * np.deg2rad(fov_deg))
    return Camera(c2w=c2w, fx=f, fy=f, cx=resolution / 2, cy=resolution / 2, width=resolution, height=resolution)


def spherical(azimuth: np.ndarray, elevation: np.ndarray, radius: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Points (N, 3) at the given azimuth/elevation (radians, z up) and radius around ``center``."""
    az, el, r = np.broadcast_arrays(azimuth, elevation, radius)
    offs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1) * r[..., None]
    return offs + center


def handheld_arc(
    n: int,
    rng: np.random.Generator,
    azimuth_deg: tuple[float, float],
    elevation_deg: float,
    radius: float,
    target: np.ndarray,
    wobble: float = 1.0,
) -> list[np.ndarray]:
    """A hand-held-like capture: an arc of azimuths with a wavering elevation and radius, jittered aim and roll.

    ``wobble`` scales every perturbation (0 gives a clean arc).
    """
    t = np.linspace(0.0, 1.0, n)
    az = np.deg2rad(azimuth_deg[0] + (azimuth_deg[1] - azimuth_deg[0]) * t + wobble * rng.normal(0, 1.5, n))
    phase = rng.uniform(0, 2 * np.pi)
    el = np.deg2rad(elevation_deg + wobble * (6.0 * np.sin(2 * np.pi * 1.5 * t + phase) + rng.normal(0, 1.0, n)))
    r = radius * (1.0 + wobble * (0.06 * np.sin(2 * np.pi * t + phase) + rng.normal(0, 0.01, n)))
    eyes = spherical(az, el, r, target)
    aims = target + wobble * rng.normal(0, 0.05 * radius, (n, 3))
    rolls = wobble * np.deg2rad(rng.normal(0, 2.0, n))
    return [look_at(e, a, roll=ro) for e, a, ro in zip(eyes, aims, rolls, strict=True)]


def sphere_views(
    n: int, rng: np.random.Generator, radius: float, target: np.ndarray, min_elevation_deg: float = 5.0
) -> list[np.ndarray]:
    """Cameras at uniformly random directions of the upper hemisphere above ``min_elevation_deg`` (Blender-like)."""
    az = rng.uniform(0, 2 * np.pi, n)
    sin_lo = np.sin(np.deg2rad(min_elevation_deg))
    el = np.arcsin(rng.uniform(sin_lo, 0.95, n))
    return [look_at(e, target) for e in spherical(az, el, np.full(n, radius), target)]
