"""Post-hoc Laplace approximation with a diagonal generalised Gauss-Newton (GGN) curvature (thesis sec. 2.3).

Parameters ``theta``: the vertex offsets of the spatial perturbation grid
(:mod:`prob3d_plugins.laplace.perturbation_grid`), ``[V, 3]`` flattened; the trained NeRF is ``theta* = 0``.

Likelihood: every training ray's RGB is ``c_r ~ N(f_r(theta), sigma_n^2 I)`` (nerfstudio's MSE photometric loss is
its negative log up to constants), so the loss of eq. (2.2) is
``L(theta) = sum_r ||c_r - f_r(theta)||^2 / (2 sigma_n^2) + lambda ||theta||^2 / 2``.

Curvature: the GGN replaces ``nabla^2 L`` by ``J^T J / sigma_n^2 + lambda I`` (``J_r = d f_r / d theta`` at
``theta*``), exact for the quadratic part and PSD; we keep its diagonal,
``h_j = sum_r sum_c (d f_rc / d theta_j)^2 / sigma_n^2``, so eq. (2.3) becomes
``p(theta | D) ~= N(0, diag(1 / (h + lambda)))``  (:func:`posterior_variance`).

Predictive: linearised, ``f_r(theta) ~= f_r(0) + J_r theta``, so a per-ray output ``q`` (a colour channel, the depth)
has variance ``sum_j (d q / d theta_j)^2 / (h_j + lambda)`` (:func:`linearised_variance`); the colour predictive adds
``sigma_n^2``. Exact for the linearised model, one forward and four backward passes per ray (r, g, b, depth).

Noise: ``sigma_n^2`` is the training rays' mean squared RGB residual at ``theta*`` (its maximum-likelihood value).

Prior precision ``lambda``: the Laplace evidence (marginal likelihood)
``log Z(lambda) = log p(D | theta*) + (P/2) log lambda - lambda ||theta*||^2 / 2 - (1/2) sum_j log(h_j + lambda)``
cannot choose it here: ``theta* = 0`` is the prior mean, so ``d log Z / d lambda = (1/2) sum_j h_j / (lambda (h_j +
lambda)) > 0`` and the evidence grows without bound (MacKay's update ``lambda = gamma / ||theta*||^2`` diverges).
We therefore choose ``lambda`` on a held-out split of the *training* views: the value on a log grid that maximises
the Gaussian log-likelihood of held-out rays' colours under the linearised predictive (:func:`heldout_log_likelihood`,
:func:`select_prior_precision`); the grid is widened while the best value lies at one of its ends, and a one-line
:class:`PriorAtEdgeWarning` says so if it still does (:func:`interior_prior_precision`). Or ``lambda`` is fixed by the
user.

Libraries: ``laplace-torch`` (Daxberger et al. 2021), ``curvlinops`` and ``backpack`` compute GGN/Fisher/K-FAC blocks
for ``nn.Module`` parameters from a model ``f(x)`` and a loss they know. None fits here: the parameters are not
weights of a module but offsets injected into the sample positions inside the sampler -> field -> volume-rendering
chain of an arbitrary nerfstudio model; their Jacobian is extremely sparse (a ray touches only the ~8 * samples
vertices around its samples), which a generic per-sample Jacobian (backpack's ``BatchGrad``, laplace-torch's
``jacobians``) would store densely (rays x V x 3). We get every ray's Jacobian with one backward pass per output
(Bayes' Rays' trick: per-sample offsets are independent leaves, each ray's output depends on its own samples only)
and scatter it onto the grid sparsely (:mod:`prob3d_plugins.laplace.jacobians`).
"""

from __future__ import annotations

import math
import warnings
from typing import Callable, Sequence

import torch
from torch import Tensor

from prob3d_plugins.common.errors import ConfigError


def diagonal_ggn(jacobian_values: Tensor, param_index: Tensor, num_params: int, noise_var: float) -> Tensor:
    """Diagonal GGN ``h_j = sum_r sum_q J_rqj^2 / sigma_n^2`` (sec. 2.3, the curvature of eq. 2.3).

    ``jacobian_values [M, Q]``: the non-zero entries ``J_rqj`` for ``M`` (ray, parameter) pairs and ``Q`` outputs;
    ``param_index [M]``: the parameter ``j`` of each pair."""
    h = torch.zeros(num_params, dtype=torch.float64, device=jacobian_values.device)
    h.index_add_(0, param_index, (jacobian_values.double() ** 2).sum(dim=-1))
    return h / noise_var


def posterior_variance(h: Tensor, prior_precision: float) -> Tensor:
    """Marginal posterior variances ``1 / (h + lambda)`` of the diagonal Laplace posterior (eq. 2.3, with
    ``nabla^2 L`` the diagonal GGN ``h`` and ``sigma_prior^-2 = lambda``)."""
    return 1.0 / (h + prior_precision)


def linearised_variance(
    jacobian_values: Tensor, ray_index: Tensor, param_index: Tensor, variance: Tensor, num_rays: int
) -> Tensor:
    """Per-ray predictive variance of the linearised outputs, ``sum_j J_rqj^2 var_j`` -> ``[num_rays, Q]``."""
    contrib = jacobian_values.double() ** 2 * variance[param_index].double()[:, None]
    out = torch.zeros(num_rays, jacobian_values.shape[-1], dtype=torch.float64, device=jacobian_values.device)
    out.index_add_(0, ray_index, contrib)
    return out


def heldout_log_likelihood(residuals: Tensor, model_variance: Tensor, noise_var: float) -> float:
    """Mean Gaussian log-likelihood of held-out residuals ``[N, C]`` under ``N(0, model_variance + sigma_n^2)``."""
    var = model_variance.double() + noise_var
    r = residuals.double()
    return float((-0.5 * (torch.log(2 * math.pi * var) + r**2 / var)).mean())


def select_prior_precision(
    candidates: Sequence[float],
    h: Tensor,
    jacobian_values: Tensor,
    ray_index: Tensor,
    param_index: Tensor,
    residuals: Tensor,
    noise_var: float,
) -> tuple[float, list[float]]:
    """The candidate ``lambda`` with the highest held-out log-likelihood (see the module docstring), and all scores.

    ``jacobian_values [M, 3]`` / ``ray_index`` / ``param_index``: the held-out rays' colour Jacobians;
    ``residuals [N, 3]``: their colour errors at ``theta*``."""
    scores = []
    for lam in candidates:
        var = linearised_variance(jacobian_values, ray_index, param_index, posterior_variance(h, lam), len(residuals))
        scores.append(heldout_log_likelihood(residuals, var, noise_var))
    best = max(range(len(scores)), key=lambda i: scores[i])
    return float(candidates[best]), scores


class PriorAtEdgeWarning(UserWarning):
    """The chosen prior precision lies at an end of the (widened) candidate grid: the held-out score is still rising
    there, so the choice is a bound, not a maximum."""


def interior_prior_precision(
    score: Callable[[float], float],
    candidates: Sequence[float],
    max_extensions: int = 4,
    points_per_extension: int = 4,
) -> tuple[float, list[float], list[float], bool]:
    """Maximise ``score(lambda)`` over the log grid ``candidates`` (sorted here), widening the grid by
    ``points_per_extension`` more points of the same log spacing beyond whichever end holds the maximum, at most
    ``max_extensions`` times. Returns (best lambda, every candidate scored (ascending), their scores, whether the best
    is still at an end of the grid; then a one-line :class:`PriorAtEdgeWarning` is issued)."""
    grid = sorted(float(c) for c in candidates)
    if len(grid) < 3:
        raise ConfigError("need at least 3 candidate prior precisions")
    step = (math.log10(grid[-1]) - math.log10(grid[0])) / (len(grid) - 1)
    scores = {lam: score(lam) for lam in grid}
    for _extension in range(max_extensions):
        lams = sorted(scores)
        best = max(lams, key=lambda lam: scores[lam])
        if best not in (lams[0], lams[-1]):
            break
        sign = 1 if best == lams[-1] else -1
        for k in range(1, points_per_extension + 1):
            lam = 10 ** (math.log10(best) + sign * k * step)
            scores[lam] = score(lam)
    lams = sorted(scores)
    best = max(lams, key=lambda lam: scores[lam])
    at_edge = best in (lams[0], lams[-1])
    if at_edge:
        warnings.warn(
            f"prior precision {best:.3g} is at the {'upper' if best == lams[-1] else 'lower'} end of the grid "
            f"[{lams[0]:.3g}, {lams[-1]:.3g}]: the held-out score still rises there",
            PriorAtEdgeWarning,
            stacklevel=2,
        )
    return best, lams, [scores[lam] for lam in lams], at_edge


def map_check(gradient: Tensor, h: Tensor, prior_precision: float) -> dict:
    """The MAP assumption at the trained model (issue 33): the Laplace posterior is centred on ``theta* = 0``, which
    holds if the loss's gradient there is zero. With the diagonal curvature, one Newton step from 0 would move each
    offset by ``delta_j = -g_j / (h_j + lambda)``; returned in units of the posterior std ``(h_j + lambda)^-1/2``
    (``|g_j| / sqrt(h_j + lambda)``: below about 1, the optimum lies within the posterior's spread), over the
    parameters the data touches (``h_j > 0``), and the gradient's norm."""
    seen = h > 0
    precision = h[seen] + prior_precision
    in_stds = gradient[seen].abs() / precision.sqrt()
    step = gradient[seen].abs() / precision
    empty = not bool(seen.any())
    return {
        "map_gradient_norm": float(gradient.norm()),
        "map_newton_step_rms": 0.0 if empty else float(step.pow(2).mean().sqrt()),
        "map_newton_step_in_stds_median": 0.0 if empty else float(in_stds.median()),
        "map_newton_step_in_stds_max": 0.0 if empty else float(in_stds.max()),
    }
