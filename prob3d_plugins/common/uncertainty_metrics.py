"""Scores of sampled reconstructions and their uncertainty (research notes sec. 3; Ilg et al. 2018 for AUSE).

Inputs are flat per-pixel arrays (numpy or torch): ``error`` the per-pixel error of the prediction (e.g. RMSE over
RGB of the posterior mean against the truth) and ``uncertainty`` the predicted per-pixel uncertainty (the samples'
std). All functions are pure.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.image_metrics import psnr as image_psnr
from prob3d_plugins.common.image_metrics import ssim

__all__ = [
    "ause",
    "ause_normalised",
    "best_of_n",
    "gaussian_mixture_intervals",
    "gaussian_nll",
    "mixture_interval_coverage",
    "mixture_nll",
    "mixture_pit",
    "sample_rank_coverage",
    "interval_coverage",
    "psnr",
    "sample_interval_coverage",
    "sparsification_curve",
    "sparsification_curves",
    "spearman",
    "ssim",
]


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def sparsification_curve(error, order_by, fractions: Sequence[float]) -> np.ndarray:
    """RMSE of the pixels left after removing the fraction ``f`` with the largest ``order_by`` (for each ``f``;
    ``error`` is the per-pixel error whose squares are averaged)."""
    err = _np(error).reshape(-1).astype(np.float64)
    order = np.argsort(-_np(order_by).reshape(-1), kind="stable")
    sq = err[order] ** 2
    n = len(sq)
    # suffix means: RMSE of the pixels from index k on
    suffix = np.cumsum(sq[::-1])[::-1]
    out = []
    for f in fractions:
        k = min(int(round(f * n)), n - 1)
        out.append(math.sqrt(suffix[k] / (n - k)))
    return np.asarray(out)


def ause(error, uncertainty, num_fractions: int = 100) -> float:
    """Area Under the Sparsification Error curve (RMSE): area between the sparsification curve ordered by
    ``uncertainty`` and the oracle curve ordered by ``error`` itself, fractions 0..1 (Ilg et al. ECCV 2018, eq. in
    sec. 4.1; CF-NeRF, S-NeRF). 0 for an oracle uncertainty, > 0 otherwise; lower is better."""
    fractions = np.linspace(0.0, 1.0, num_fractions, endpoint=False)
    curve = sparsification_curve(error, uncertainty, fractions)
    oracle = sparsification_curve(error, error, fractions)
    return float(
        np.trapezoid(curve - oracle, fractions) if hasattr(np, "trapezoid") else np.trapz(curve - oracle, fractions)
    )


def ause_normalised(error, uncertainty, num_fractions: int = 100) -> float:
    """AUSE normalised as Ilg et al. (ECCV 2018, sec. 4.1): both sparsification curves (RMSE, as :func:`ause`) are
    divided by the error of the full set (their common value at fraction 0), so each starts at 1 and the area
    compares across images and methods whatever their error level. 0 for an oracle; NaN if the error is all 0."""
    fractions = np.linspace(0.0, 1.0, num_fractions, endpoint=False)
    curve = sparsification_curve(error, uncertainty, fractions)
    oracle = sparsification_curve(error, error, fractions)
    if not curve[0] > 0:
        return float("nan")
    diff = (curve - oracle) / curve[0]
    return float(np.trapezoid(diff, fractions) if hasattr(np, "trapezoid") else np.trapz(diff, fractions))


def gaussian_nll(truth, mean, std, eps: float = 1e-12) -> float:
    """Mean negative log-likelihood of ``truth`` under ``N(mean, std^2 + eps)`` per element:
    ``0.5 log(2 pi s^2) + (truth - mean)^2 / (2 s^2)`` (S-NeRF / CF-NeRF's NLL). ``eps`` is a numerical guard only
    (a zero variance would divide by zero); it decides nothing: a pixel whose samples all agree but are wrong scores a
    huge NLL, as it should."""
    t, m, s = _np(truth).astype(np.float64), _np(mean).astype(np.float64), _np(std).astype(np.float64)
    var = s**2 + eps
    return float(np.mean(0.5 * np.log(2 * np.pi * var) + (t - m) ** 2 / (2 * var)))


def gaussian_mixture_intervals(
    centres: Tensor, variances: Tensor, weights: Tensor, levels: Sequence[float] = (0.5, 0.9), iterations: int = 40
) -> tuple[Tensor, Tensor]:
    """Central intervals of the Gaussian mixtures ``p_r(t) = sum_i w_ri N(t; c_ri, v_ri) / sum_i w_ri``.

    ``centres``, ``variances``, ``weights``: ``[R, S]``. Returns ``(intervals [R, L, 2], std [R])``: the
    ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles of each ray's mixture for each level (bisection on the
    mixture CDF ``sum_i w_i Phi((t - c_i) / sqrt(v_i))``, ``iterations`` halvings of a bracket 8 std wide around the
    components), and the mixture's std ``sqrt(sum_i w_i (v_i + (c_i - mean)^2))``. A ray with no weight gets equal
    weights."""
    w = weights.clamp_min(0).double() + 1e-12
    w = w / w.sum(dim=-1, keepdim=True)
    c = centres.double()
    sd = variances.double().clamp_min(1e-16).sqrt()
    mean = (w * c).sum(dim=-1, keepdim=True)
    std = (w * (sd**2 + (c - mean) ** 2)).sum(dim=-1).sqrt()
    probs = torch.tensor([q for lv in levels for q in ((1 - lv) / 2, (1 + lv) / 2)], dtype=c.dtype, device=c.device)
    lo = (c - 8 * sd).min(dim=-1).values[:, None].expand(-1, len(probs)).clone()
    hi = (c + 8 * sd).max(dim=-1).values[:, None].expand(-1, len(probs)).clone()
    for _ in range(iterations):
        mid = (lo + hi) / 2
        cdf = (w[:, None, :] * torch.special.ndtr((mid[..., None] - c[:, None, :]) / sd[:, None, :])).sum(dim=-1)
        below = cdf < probs
        lo = torch.where(below, mid, lo)
        hi = torch.where(below, hi, mid)
    q = ((lo + hi) / 2).reshape(-1, len(levels), 2)
    return q.to(centres.dtype), std.to(centres.dtype)


def _kernel_cdf(x: np.ndarray, dof: Optional[float]) -> np.ndarray:
    """CDF of the standard noise kernel: the normal (``dof`` None) or Student's t with ``dof`` degrees of freedom."""
    if dof is None:
        from scipy.special import ndtr

        return ndtr(x)
    from scipy.special import stdtr

    return stdtr(dof, x)


def _check_kernel(noise_std, dof: Optional[float], std_gain: float = 0.0) -> None:
    if not bool(np.all(_np(noise_std) > 0)):
        raise ConfigError(
            f"noise_std must be positive, got {noise_std if np.ndim(_np(noise_std)) == 0 else 'an array'}"
        )
    if dof is not None and not dof > 0:
        raise ConfigError(f"dof must be positive (or None for a Gaussian), got {dof}")
    if not std_gain >= 0:
        raise ConfigError(f"std_gain must be >= 0, got {std_gain}")


def _flat_masked(samples, truth, mask) -> tuple[np.ndarray, np.ndarray]:
    """``samples [N, ...]`` as ``[elements, N]`` and ``truth`` as ``[elements]``, both restricted to ``mask``."""
    s = _np(samples).astype(np.float64)
    t = _np(truth).astype(np.float64)
    flat, t = s.reshape(s.shape[0], -1).T, t.reshape(-1)
    if mask is not None:
        keep = np.broadcast_to(_np(mask).astype(bool), _np(truth).shape).reshape(-1)
        flat, t = flat[keep], t[keep]
    return flat, t


def _scales(flat: np.ndarray, noise_std, std_gain: float, truth=None, mask=None) -> np.ndarray:
    """Each element's kernel scale ``sqrt(noise_std^2 + std_gain^2 Var_k(sample_k))``: ``[elements, 1]`` for one
    ``noise_std``, ``[elements, N]`` for a ``noise_std`` of the samples' shape (one std per sample and element,
    flattened like them with ``truth`` and ``mask``)."""
    if np.ndim(_np(noise_std)) == 0:
        noise = np.full((flat.shape[0], 1), float(_np(noise_std)))
    else:
        noise, _ = _flat_masked(noise_std, truth, mask)
    if std_gain == 0:
        return noise
    return np.sqrt(noise**2 + std_gain**2 * flat.var(axis=1, keepdims=True))


def mixture_pit(samples, truth, noise_std, dof: Optional[float] = None, mask=None, std_gain: float = 0.0) -> np.ndarray:
    """Probability integral transform of ``truth`` under the predictive mixture of the samples ``[N, ...]``
    convolved with the noise kernel, ``F(y) = (1 / N) sum_k K((y - sample_k) / s)``, element by element (``K``: the
    normal CDF, or Student's t with ``dof`` degrees of freedom, the Gaussian noise whose variance is itself
    uncertain, inverse-gamma distributed). The scale is ``s = noise_std``, or with ``std_gain`` g > 0 each element's
    ``s = sqrt(noise_std^2 + g^2 Var_k(sample_k))``: the noise grows where the samples disagree. ``noise_std`` may
    also be an array of the samples' shape, one std per sample and element (a heteroscedastic noise). Calibrated
    predictives give uniform values; ``mask`` as :func:`sample_interval_coverage`. Returns the flat array of the kept
    elements."""
    _check_kernel(noise_std, dof, std_gain)
    flat, t = _flat_masked(samples, truth, mask)
    return _kernel_cdf((t[:, None] - flat) / _scales(flat, noise_std, std_gain, truth, mask), dof).mean(axis=1)


def mixture_interval_coverage(
    samples,
    truth,
    noise_std,
    levels: Sequence[float] = (0.5, 0.9),
    mask=None,
    dof: Optional[float] = None,
    std_gain: float = 0.0,
) -> tuple[float, ...]:
    """Fraction of ``truth`` inside the central interval of each of ``levels`` of the predictive mixture of the
    samples ``[N, ...]`` convolved with the noise, ``p(y) = (1 / N) sum_k N(y; sample_k, noise_std^2)`` (or with a
    Student-t kernel of ``dof`` degrees of freedom, and a scale that grows with the samples' spread by ``std_gain``:
    :func:`mixture_pit`), element by element. The truth lies in the central ``level`` interval exactly when its CDF
    value lies in ``[(1 - level) / 2, (1 + level) / 2]``, so this is read off :func:`mixture_pit` (no quantile
    search; :func:`gaussian_mixture_intervals` finds the intervals themselves). ``mask`` as
    :func:`sample_interval_coverage`. As ``noise_std`` falls to 0 it tends to the samples' own interval; a
    calibrated predictive gives about ``level``."""
    if not all(0 < lv < 1 for lv in levels):
        raise ConfigError(f"levels must lie in (0, 1), got {tuple(levels)}")
    u = mixture_pit(samples, truth, noise_std, dof, mask, std_gain)
    if u.size == 0:
        return tuple(float("nan") for _ in levels)
    return tuple(float(np.mean(np.abs(u - 0.5) <= lv / 2)) for lv in levels)


def mixture_nll(samples, truth, noise_std, dof: Optional[float] = None, mask=None, std_gain: float = 0.0) -> float:
    """Mean negative log density of ``truth`` under the predictive mixture of :func:`mixture_pit`,
    ``-log((1 / N) sum_k k((y - sample_k) / s) / s)`` with ``k`` the normal or Student-t density (a proper score:
    it rewards sharp and calibrated predictives together; NaN for an empty ``mask``)."""
    from scipy.special import logsumexp
    from scipy.stats import norm
    from scipy.stats import t as student_t

    _check_kernel(noise_std, dof, std_gain)
    flat, t = _flat_masked(samples, truth, mask)
    if t.size == 0:
        return float("nan")
    scale = _scales(flat, noise_std, std_gain, truth, mask)
    x = (t[:, None] - flat) / scale
    logk = (norm.logpdf(x) if dof is None else student_t.logpdf(x, dof)) - np.log(scale)
    logp = logsumexp(logk, axis=1) - np.log(flat.shape[1])
    return float(-np.mean(logp))


def spearman(uncertainty, error) -> float:
    """Spearman rank correlation of per-pixel uncertainty with |error| (NaN if either is constant)."""
    from scipy.stats import spearmanr

    u, e = _np(uncertainty).reshape(-1), np.abs(_np(error).reshape(-1))
    if np.ptp(u) == 0 or np.ptp(e) == 0:
        return float("nan")
    return float(spearmanr(u, e).statistic)


def psnr(pred, truth, mask: Optional[np.ndarray] = None) -> float:
    """PSNR (data range 1, in float64) of images ``[..., 3]`` (:func:`prob3d_plugins.common.image_metrics.psnr`)."""
    return float(image_psnr(_np(pred).astype(np.float64), _np(truth).astype(np.float64), mask))


def best_of_n(samples, truth) -> tuple[float, int]:
    """(best PSNR, index) over samples ``[N, ...]`` against ``truth``."""
    scores = [psnr(s, truth) for s in _np(samples)]
    i = int(np.argmax(scores))
    return scores[i], i


def interval_coverage(truth, mean, std, level: float) -> float:
    """Fraction of ``truth`` inside the central ``level`` interval of ``N(mean, std^2)``, i.e.
    ``|truth - mean| <= z std`` with ``z = Phi^-1((1 + level) / 2)`` (0.674 for 50%, 1.645 for 90%)."""
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + level / 2.0))
    t, m, s = (_np(a).reshape(-1).astype(np.float64) for a in (truth, mean, std))
    return float(np.mean(np.abs(t - m) <= z * s))


def sparsification_curves(error, uncertainties: dict, num_fractions: int = 20) -> dict:
    """Sparsification curves (RMSE of the pixels left, :func:`sparsification_curve`) of ``error`` for each named
    uncertainty, plus ``"oracle"`` (ordered by the error itself), with the ``"fractions"`` removed (for plots)."""
    fractions = np.linspace(0.0, 1.0, num_fractions, endpoint=False)
    out = {name: sparsification_curve(error, u, fractions) for name, u in uncertainties.items()}
    out["oracle"] = sparsification_curve(error, error, fractions)
    out["fractions"] = fractions
    return out


def _masked_mean(inside: np.ndarray, mask=None) -> float:
    """Mean of the boolean ``inside`` over the elements ``mask`` (broadcastable) keeps; NaN when it keeps none."""
    if mask is None:
        return float(inside.mean())
    keep = np.broadcast_to(_np(mask).astype(bool), inside.shape)
    return float(inside[keep].mean()) if keep.any() else float("nan")


def sample_rank_coverage(samples, truth, level: float, mask=None, seed: int = 0) -> float:
    """Fraction of ``truth`` whose randomised rank among ``samples [N, ...]`` (over the first axis, element by
    element) falls in the central ``level`` part: the randomised PIT ``u = (#{s < t} + V (#{s = t} + 1)) / (N + 1)``,
    ``V ~ U(0, 1)`` (the rank histogram's PIT, Gneiting et al. 2007), inside ``[(1 - level) / 2, (1 + level) / 2]``.

    For samples exchangeable with the truth (calibrated), the rank is uniform on ``0..N`` whatever N, so ``u`` is
    exactly uniform and the coverage is ``level`` at any N; :func:`sample_interval_coverage`'s empirical-quantile
    interval gives only about ``level (N - 1) / (N + 1)`` there (0.79 at 90% with N = 16, 0.54 with N = 4). Ties
    (repeated samples, a white background) are split uniformly by ``V``. ``mask`` as for
    :func:`sample_interval_coverage`; ``seed`` draws ``V``."""
    if not 0 < level < 1:
        raise ConfigError(f"level must lie in (0, 1), got {level}")
    s = _np(samples).astype(np.float64)
    t = _np(truth).astype(np.float64)
    below = (s < t[None]).sum(0)
    ties = (s == t[None]).sum(0)
    v = np.random.default_rng(seed).random(t.shape)
    u = (below + v * (ties + 1)) / (s.shape[0] + 1)
    inside = (u >= (1 - level) / 2) & (u <= (1 + level) / 2)
    return _masked_mean(inside, mask)


def sample_interval_coverage(samples, truth, level: float, mask=None) -> float:
    """Fraction of ``truth`` inside the samples' central ``level`` interval: between the empirical
    ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles (numpy's linear interpolation) of ``samples [N, ...]``
    over the first axis, element by element (e.g. per pixel and channel). ``mask`` (broadcastable to ``truth``, e.g.
    ``[V, H, W, 1]`` for RGB) restricts it to some elements (the object's pixels). Calibrated samples give about
    ``level``; too narrow samples less, too wide more. With N samples the interval cannot be wider than their range,
    so the coverage of even perfectly calibrated samples is at most about ``(N - 1) / (N + 1)``, and on average about
    ``level (N - 1) / (N + 1)`` (:func:`sample_rank_coverage` has no such bias)."""
    if not 0 < level < 1:
        raise ConfigError(f"level must lie in (0, 1), got {level}")
    s = _np(samples).astype(np.float64)
    t = _np(truth).astype(np.float64)
    lo, hi = np.quantile(s, [(1 - level) / 2, (1 + level) / 2], axis=0)
    inside = (t >= lo) & (t <= hi)
    return _masked_mean(inside, mask)
