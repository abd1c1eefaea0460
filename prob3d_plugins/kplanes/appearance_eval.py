"""Phototourism-style evaluation of appearance-code models: fit a test image's code on its left half, score the right.

Test images have their own appearance (exposure, white balance) that no training code describes, so the K-Planes
protocol (and NeRF-W's) optimises a fresh appearance code per test image on the *left* half of the image, with the
model frozen, and reports PSNR/SSIM/LPIPS on the *right* half only. With ``appearance_eval="left-half"`` this
pipeline's ``get_average_eval_image_metrics`` (what ``ns-eval`` calls) does exactly that; ``"mean"`` keeps
nerfstudio's behaviour (mean code, whole image).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional, Type

import torch
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils import profiler

from prob3d_plugins.common.progress import progress_bar


@dataclass
class AppearanceEvalPipelineConfig(VanillaPipelineConfig):
    """VanillaPipeline with the half-image test-time appearance protocol."""

    _target: Type = field(default_factory=lambda: AppearanceEvalPipeline)
    """Target class to instantiate."""
    appearance_eval: Literal["left-half", "mean"] = "left-half"
    """``left-half``: optimise each test image's appearance code on its left half and score its right half;
    ``mean``: the mean training code and the whole image."""
    appearance_steps: int = 100
    """Optimisation steps per test image."""
    appearance_lr: float = 0.1
    """Adam learning rate of the test code."""
    appearance_rays: int = 1024
    """Rays per optimisation step (drawn from the left half)."""


class AppearanceEvalPipeline(VanillaPipeline):
    """See the module docstring."""

    config: AppearanceEvalPipelineConfig

    def fit_appearance(self, camera, image: torch.Tensor) -> torch.Tensor:
        """Optimise an appearance code for one test image on its left half (the model stays frozen)."""
        model = self.model
        fld = model.field
        was_training = model.training
        model.eval()
        width = image.shape[1]
        rays = camera.generate_rays(camera_indices=0, keep_shape=True)[:, : width // 2].flatten()
        target = image[:, : width // 2].reshape(-1, image.shape[-1])[:, :3].to(self.device)
        code = fld.mean_appearance().detach().clone().requires_grad_(True)
        optim = torch.optim.Adam([code], lr=self.config.appearance_lr)
        generator = torch.Generator().manual_seed(0)
        for _ in range(self.config.appearance_steps):
            idx = torch.randint(len(rays), (min(self.config.appearance_rays, len(rays)),), generator=generator)
            fld.set_test_appearance(code)
            with torch.enable_grad():
                outputs = model(rays[idx.to(rays.origins.device)])
                loss = torch.nn.functional.mse_loss(outputs["rgb"], model.renderer_rgb.blend_background(target[idx]))
                (grad,) = torch.autograd.grad(loss, [code])
            code.grad = grad
            optim.step()
        fld.set_test_appearance(None)
        model.train(was_training)
        return code.detach()

    @profiler.time_function
    def get_average_eval_image_metrics(
        self, step: Optional[int] = None, output_path=None, get_std: bool = False
    ) -> dict[str, float]:
        """Average metrics over the eval split, with the half-image protocol when enabled."""
        model = self.model
        if self.config.appearance_eval != "left-half" or getattr(model.field, "appearance_embedding", None) is None:
            return super().get_average_eval_image_metrics(step, output_path, get_std)
        self.eval()
        per_image: list[dict[str, float]] = []
        loader = self.datamanager.fixed_indices_eval_dataloader
        with progress_bar(transient=True) as bar:  # as nerfstudio's own evaluation loop
            task = bar.add_task("[green]Appearance codes (left half), metrics (right half)...", total=len(loader))
            for camera, batch in loader:
                image = batch["image"]
                code = self.fit_appearance(camera, image)
                model.field.set_test_appearance(code)
                with torch.no_grad():
                    outputs = model.get_outputs_for_camera(camera=camera)
                model.field.set_test_appearance(None)
                half = image.shape[1] // 2
                right_out = {k: v[:, half:] for k, v in outputs.items() if torch.is_tensor(v) and v.dim() == 3}
                right_batch = {**batch, "image": image[:, half:]}
                metrics, _ = model.get_image_metrics_and_images(right_out, right_batch)
                per_image.append(metrics)
                bar.advance(task)
        self.train()
        keys = per_image[0].keys()
        result = {}
        for key in keys:
            values = torch.tensor([m[key] for m in per_image])
            result[key] = float(values.mean())
            if get_std:
                result[f"{key}_std"] = float(values.std()) if len(values) > 1 else 0.0
        return result
