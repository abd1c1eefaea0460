"""The one PSNR (prob3d_plugins.common.image_metrics) against hand computations, and the shared constants."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchmetrics.functional.image import peak_signal_noise_ratio

from prob3d_plugins.common import uncertainty_metrics as uncertainty
from prob3d_plugins.common.image_metrics import psnr, psnr_from_mse
from prob3d_plugins.protocol import metrics as protocol_metrics


def test_psnr_matches_hand_computations():
    gt = np.zeros((4, 5, 3))
    pred = np.full((4, 5, 3), 0.1)  # MSE 0.01 -> 20 dB
    assert psnr(pred, gt) == pytest.approx(20.0, abs=1e-9)
    assert psnr(pred * 255, gt, data_range=255.0) == pytest.approx(20.0, abs=1e-9)
    assert psnr(gt, gt) == pytest.approx(100.0)  # MSE floored at 1e-10
    # mask: only the pixels where it is true count (pixels x channels pooled)
    pred[0, 0] = 1.0  # error 1 on one pixel
    mask = np.zeros((4, 5), dtype=bool)
    mask[0, :2] = True  # that pixel (error 1) and one with error 0.1: MSE (1 + 0.01) / 2
    assert psnr(pred, gt, mask) == pytest.approx(-10 * math.log10(1.01 / 2), abs=1e-9)
    # torch: a 0-dim tensor, differentiable, the same value
    t_pred = torch.tensor(pred, requires_grad=True)
    value = psnr(t_pred, torch.tensor(gt), torch.tensor(mask))
    assert value.shape == () and float(value) == pytest.approx(-10 * math.log10(1.01 / 2), abs=1e-9)
    value.backward()
    assert t_pred.grad is not None and float(t_pred.grad[0, 0, 0]) < 0  # lowering the error raises PSNR
    assert psnr_from_mse(0.001) == pytest.approx(30.0)
    assert torch.allclose(psnr_from_mse(torch.tensor([0.1, 0.01])), torch.tensor([10.0, 20.0]))


def test_psnr_agrees_with_torchmetrics_and_its_callers():
    gen = torch.Generator().manual_seed(0)
    pred, gt = torch.rand(8, 6, 3, generator=gen), torch.rand(8, 6, 3, generator=gen)
    reference = float(peak_signal_noise_ratio(pred, gt, data_range=1.0))
    assert float(psnr(pred, gt)) == pytest.approx(reference, abs=1e-4)
    assert protocol_metrics.psnr(pred, gt) == pytest.approx(reference, abs=1e-4)
    assert uncertainty.psnr(pred, gt) == pytest.approx(reference, abs=1e-4)
    # the protocol's masked PSNR is the mean of per-channel PSNRs, a different number
    mask = torch.ones(8, 6, dtype=torch.bool)
    per_channel = [-10 * math.log10(float(((pred[..., c] - gt[..., c]) ** 2).mean())) for c in range(3)]
    assert protocol_metrics.masked_psnr(pred, gt, mask) == pytest.approx(sum(per_channel) / 3, abs=1e-4)
    assert protocol_metrics.masked_psnr(pred, gt, mask) > reference + 0.01  # Jensen: above the pooled PSNR


def test_collection_objects_fit_the_scene_bound():
    from prob3d_plugins.common import constants
    from prob3d_plugins.triplane import dataparser as collection
    from prob3d_plugins.triplane import model as triplane_latent

    assert collection.SCENE_BOUND == triplane_latent.SCENE_BOUND == constants.SCENE_BOUND  # one value, re-exported
    assert constants.COLLECTION_HEIGHT_RANGE[1] / 2 * math.sqrt(2) <= constants.SCENE_BOUND


def test_two_video_error_has_one_home():
    from prob3d_plugins.common.errors import Prob3dError, TwoVideoDataError
    from prob3d_plugins.protocol import dataparser as nerfbusters_data

    assert nerfbusters_data.TwoVideoDataError is TwoVideoDataError and issubclass(TwoVideoDataError, Prob3dError)
