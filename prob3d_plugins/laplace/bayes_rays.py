"""Bayes' Rays' own uncertainty render (Goli et al. 2024, the released code), beside ours, so the two can be compared.

Bayes' Rays keeps one curvature value per grid vertex, the Hessian diagonal summed over r, g, b and the 3 axes, over
about ``N`` training rays, and a prior ``lambda_BR = 1e-4 / R^3`` (``R`` cells per axis; 256 in the release):

- vertex variance (:func:`vertex_variance`): ``var_v = 1 / (H_v / N + 1e-4 / R^3)``, with ``H_v / N`` the mean per-ray
  curvature (ours: ``h_v sigma_n^2 / N``, ``h`` the full-data GGN of :mod:`prob3d_plugins.laplace.curvature` divided
  by the noise variance, summed over the vertex's 3 axes);
- point std (:func:`point_std`): over the 8 corners ``c`` of a point's cell with trilinear weights ``a_c``,
  ``sigma(x) = sqrt(sum_c a_c^2 var_c / sum_c a_c^2)``;
- render (:func:`render_log_std`): ``u = sum_i w_i log10 sigma(x_i) + (1 - sum_i w_i) (-3)`` (empty space blended in
  at the lower bound), clipped to ``[-3, 6]``; the release then maps it linearly to ``[0, 1]`` for display.

Its clean-up keeps density where ``log10 sigma(x) <= 6 t``. These are log-scaled, unitless rankings (the prior does
not depend on the scene), unlike our stds in scene units.
"""

from __future__ import annotations

from torch import Tensor

LOG_STD_RANGE = (-3.0, 6.0)
"""Bayes' Rays' bounds of the rendered ``log10`` std (lower: where the Hessian reaches about 1000; upper: the prior)."""


def vertex_variance(h_per_vertex: Tensor, noise_var: float, num_train_rays: int, resolution: int) -> Tensor:
    """``[V]`` Bayes' Rays' vertex variance ``1 / (H_v / N + 1e-4 / R^3)`` from our per-vertex GGN ``h`` (divided by
    ``noise_var``, summed over the 3 axes): ``H_v / N = h_v sigma_n^2 / N``."""
    return 1.0 / (h_per_vertex.double() * noise_var / num_train_rays + 1e-4 / resolution**3)


def point_std(variance: Tensor, corner_index: Tensor, corner_weight: Tensor) -> Tensor:
    """``[N]`` ``sqrt(sum_c a_c^2 var_c / sum_c a_c^2)`` over each point's 8 corners (``[N, 8]`` index and trilinear
    weight)."""
    a2 = corner_weight.double() ** 2
    return ((a2 * variance[corner_index]).sum(-1) / a2.sum(-1)).sqrt()


def render_log_std(weights: Tensor, log_std: Tensor) -> Tensor:
    """``[R]`` ``clip(sum_i w_i log10 sigma_i + (1 - sum_i w_i) * (-3), -3, 6)`` of rays with sample weights and
    ``log10`` stds ``[R, S]``."""
    lo, hi = LOG_STD_RANGE
    u = (weights * log_std).sum(-1) + (1.0 - weights.sum(-1)) * lo
    return u.clamp(lo, hi)
