"""Error of estimated camera poses against exact ones, up to the similarity that structure from motion leaves free.

Structure from motion recovers cameras only up to a similarity (rotation, translation, scale) of the world.
:func:`pose_errors` fits that similarity to the camera centres (least squares, Umeyama's closed form, through
pycolmap's ``estimate_sim3d``), applies it to the estimated cameras and reports per camera the rotation error
(degrees, the angle of ``R_exact^T R_aligned``) and the position error (in the units of the exact cameras).
Both inputs are camera-to-world matrices with the same camera axes (e.g. nerfstudio's OpenGL convention).

The fit uses the centres only, so a reconstruction whose centres are distorted (drift) shows a rotation error even
where its camera orientations are right; ``relative_rotation_deg`` needs no fit: per camera, the median over all
other cameras of the angle between the estimated and the exact relative rotation ``R_i^T R_j``.
"""

from __future__ import annotations

import numpy as np

from prob3d_plugins.common.errors import DataError


def align_similarity(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale ``s``, rotation ``R`` and translation ``t`` minimising ``sum |s R source_i + t - target_i|^2``."""
    import pycolmap

    if len(source) < 3:
        raise DataError(f"a similarity needs at least 3 camera centres, got {len(source)}")
    sim = pycolmap.estimate_sim3d(np.asarray(source, np.float64), np.asarray(target, np.float64))
    if sim is None:
        raise DataError("the camera centres are degenerate (collinear or coincident): no similarity fits them")
    return float(sim.scale), np.asarray(sim.rotation.matrix()), np.asarray(sim.translation)


def pose_errors(estimated_c2w: np.ndarray, exact_c2w: np.ndarray) -> dict[str, np.ndarray | float]:
    """Per-camera rotation error (degrees) and position error (exact-camera units) after the similarity fit.

    ``estimated_c2w`` and ``exact_c2w`` are (N, 4, 4) (or (N, 3, 4)) camera-to-world matrices of the same N cameras.
    """
    est = np.asarray(estimated_c2w, np.float64)[:, :3, :4]
    gt = np.asarray(exact_c2w, np.float64)[:, :3, :4]
    scale, rotation, translation = align_similarity(est[:, :, 3], gt[:, :, 3])
    centres = scale * est[:, :, 3] @ rotation.T + translation
    aligned = rotation[None] @ est[:, :, :3]
    relative = np.einsum("nji,njk->nik", gt[:, :, :3], aligned)
    cos = np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rel_est = np.einsum("nji,mjk->nmik", est[:, :, :3], est[:, :, :3])  # R_i^T R_j
    rel_gt = np.einsum("nji,mjk->nmik", gt[:, :, :3], gt[:, :, :3])
    pair_cos = np.clip((np.einsum("nmij,nmij->nm", rel_est, rel_gt) - 1.0) / 2.0, -1.0, 1.0)
    pair_deg = np.degrees(np.arccos(pair_cos))
    np.fill_diagonal(pair_deg, np.nan)
    return {
        "rotation_deg": np.degrees(np.arccos(cos)),
        "relative_rotation_deg": np.nanmedian(pair_deg, axis=1),
        "position": np.linalg.norm(centres - gt[:, :, 3], axis=1),
        "scale": scale,
    }
