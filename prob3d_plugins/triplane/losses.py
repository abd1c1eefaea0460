"""Losses of the triplane-latent auto-decoder and the Gaussian observation likelihoods of posterior sampling.

All are small pure functions of tensors returning a scalar (means, so weights do not depend on batch size).
"""

from __future__ import annotations

from typing import Union

from torch import Tensor


def latent_l2(latents: Tensor) -> Tensor:
    """Mean squared latent value (SSDNeRF ``RegLoss(power=2)``; a Gaussian prior on the codes in auto-decoding,
    DeepSDF eq. 9). ``latents``: ``[B, C, r, r]``."""
    return latents.square().mean()


def latent_tv(latents: Tensor) -> Tensor:
    """Total variation of latent grids ``[B, C, r, r]``: mean squared difference between neighbours along both
    spatial axes (SSDNeRF stage-1 ``TVLoss``; K-Planes eq. 5.3 form)."""
    dh = latents[..., 1:, :] - latents[..., :-1, :]
    dw = latents[..., :, 1:] - latents[..., :, :-1]
    return dh.square().mean() + dw.square().mean()


def gaussian_nll(pred: Tensor, target: Tensor, sigma: Union[float, Tensor]) -> Tensor:
    """Per-observation Gaussian negative log-likelihood without its constant,
    ``-log N(y; A(z), diag(sigma^2)) = sum_c (y_c - A_c(z))^2 / (2 sigma_c^2) + const``, averaged over observations
    (rows of ``pred``/``target``; channels are summed). ``sigma``: one std for every channel, or one per channel
    (``[C]``, broadcast over the rows). DPS (Chung et al. 2023) eq. 11 with ``A`` = rendering."""
    residual = ((pred - target) / sigma).reshape(pred.shape[0], -1)
    return residual.square().sum(-1).mean() / 2.0


def heteroscedastic_gaussian_nll(pred: Tensor, target: Tensor, variance: Tensor) -> Tensor:
    """Per-observation Gaussian negative log-likelihood with a variance per observation and channel,
    ``sum_c [(y_c - A_c(z))^2 / (2 v_c) + log(v_c) / 2] + const``, averaged over observations (rows; ``variance``
    broadcast to ``pred``). The log term stays because ``v`` depends on the latent (the opacity-dependent noise of
    :mod:`~prob3d_plugins.triplane.decoder_noise`, ``v = (1 - a(z)) v0 + a(z) v1``): without it the likelihood
    would not be normalised in ``y`` for every ``z``. For a constant ``v`` it equals :func:`gaussian_nll` plus a
    constant."""
    variance = variance.expand_as(pred)
    terms = (pred - target).square() / (2.0 * variance) + 0.5 * variance.log()
    return terms.reshape(pred.shape[0], -1).sum(-1).mean()
