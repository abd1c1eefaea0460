"""Nerfbusters (thesis sec. 5.6): nerfacto fine-tuned with a visibility loss and a local 3D diffusion prior.

The model is nerfstudio's nerfacto plus two terms in ``get_loss_dict``:

- **visibility loss** (eq 5.11, :func:`~prob3d_plugins.losses.nerfbusters_losses.visibility_loss`): each step,
  ``visibility_num_rays`` rays start on a sphere of radius ``visibility_radius`` around a random point of the scene
  box and pass through that point; at every sampling level (both proposal networks and the field) the density of
  samples that fewer than ``visibility_min_views`` training cameras see (frustum test,
  :mod:`prob3d_plugins.geometry.visibility`) is penalised;
- **cube regulariser** on ``num_cubes`` density cubes of ``cube_resolution``^3 (placement:
  :mod:`prob3d_plugins.geometry.cube_sampling`): ``dsds`` (eq 5.10 with the shipped cube prior), or the Table 5.3
  baselines ``sparsity`` and ``tv``, or ``none``. Densities come from the field (the fine level) only, as the
  reference. The density queries are chunked (``cube_chunk`` cubes at a time) and the prior runs without gradients.

The ablation variants of Table 5.3 are switches: ``--pipeline.model.use-visibility-loss {True,False}`` and
``--pipeline.model.cube-regulariser {dsds,sparsity,tv,none}``. Fine-tuning from a nerfacto run is the pipeline's job
(:mod:`prob3d_plugins.pipelines.nerfbusters_pipeline`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Tuple, Type

import torch
from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.models.nerfacto import NerfactoModel, NerfactoModelConfig
from torch import Tensor

from prob3d_plugins.assets import CUBE_PRIOR, data_root
from prob3d_plugins.errors import Prob3dError
from prob3d_plugins.geometry.cube_sampling import OccupancyGrid, cube_points, cube_sizes, sample_cube_centres
from prob3d_plugins.geometry.visibility import FrustumCameras, frustum_visibility_counts
from prob3d_plugins.losses.nerfbusters_losses import (
    PAPER_DSDS,
    RELEASED_DSDS,
    density_sparsity,
    density_tv_3d,
    dsds_loss,
    dsds_targets,
    visibility_loss,
)

DEFAULT_PRIOR = data_root() / CUBE_PRIOR
"""Where the shipped cube prior is (``data/``, made by ``prob3d-train-cube-prior``; see ``data/README.md``). Configs
keep ``prior_checkpoint=None`` for it, so a saved ``config.yml`` records no install path."""


class PriorMissingError(Prob3dError, FileNotFoundError):
    """The cube prior checkpoint is not there."""


@dataclass
class NerfbustersModelConfig(NerfactoModelConfig):
    """Config of :class:`NerfbustersModel` (nerfacto + visibility loss + cube regulariser)."""

    _target: Type = field(default_factory=lambda: NerfbustersModel)
    """Target class to instantiate."""
    predict_normals: bool = True
    """Predict normals (the reference's setting; the protocol scores normals)."""
    camera_optimizer: CameraOptimizerConfig = field(default_factory=lambda: CameraOptimizerConfig(mode="off"))
    """Poses are fixed while fine-tuning (the paper turns pose refinement off for evaluation)."""
    use_visibility_loss: bool = True
    """Add the visibility loss (eq 5.11)."""
    visibility_loss_mult: float = 1e-6
    """Weight of the visibility loss (the released code's)."""
    visibility_num_rays: int = 10
    """Rays per step from the sphere through a random scene point."""
    visibility_radius: float = 1.5 * math.sqrt(3.0)
    """Radius of that sphere (the released code's 1.5 sqrt(3))."""
    visibility_min_views: int = 1
    """Samples seen by fewer training cameras than this are penalised."""
    cube_regulariser: Literal["dsds", "sparsity", "tv", "none"] = "dsds"
    """Regulariser on density cubes: DSDS (Nerfbusters) or a Table 5.3 baseline."""
    cube_loss_mult: float = 0.1
    """Weight of the cube regulariser (DSDS: the released pipeline's 0.1)."""
    num_cubes: int = 40
    """Density cubes per step."""
    cube_resolution: int = 32
    """Voxels per cube side (the prior's resolution)."""
    cube_chunk: int = 8
    """Cubes per density query (bounds memory)."""
    cube_scale_range: Tuple[float, float] = (0.01, 0.10)
    """Cube side as a fraction of the cube box's extent."""
    cube_box_scale: float = 1.5
    """Cubes live in the scene box scaled by this (the released code's 1.5)."""
    cube_importance_fraction: float = 0.5
    """Fraction of cubes placed by the occupancy grid (the rest uniformly)."""
    occupancy_grid_resolution: int = 20
    """Occupancy grid cells per side (20 in the paper, 100 in the released code)."""
    occupancy_grid_quantity: Literal["weights", "densities"] = "weights"
    """What the grid accumulates: the training samples' weights, or their densities clamped to [0, 1]."""
    occupancy_grid_update_every: int = 10
    """Steps between grid updates."""
    occupancy_grid_decay: float = 0.5
    """EMA decay of the grid per update."""
    dsds_form: Literal["paper", "released"] = "paper"
    """DSDS as in the thesis (noised to t in [10, 50], w = tau = 0.01) or as released (t = 10, no noise, w = 0)."""
    prior_checkpoint: Optional[Path] = None
    """The cube prior (``prob3d-train-cube-prior`` output); None: the prior shipped with prob3d
    (:mod:`prob3d_plugins.assets`), found wherever the package is installed."""


class NerfbustersModel(NerfactoModel):
    """nerfacto + the Nerfbusters regularisers (see the module docstring)."""

    config: NerfbustersModelConfig

    def populate_modules(self) -> None:
        super().populate_modules()
        box = self.scene_box.aabb.float()
        centre, half = box.mean(dim=0), (box[1] - box[0]) / 2
        cube_box = torch.stack([centre - half * self.config.cube_box_scale, centre + half * self.config.cube_box_scale])
        self.occupancy_grid = OccupancyGrid(
            cube_box, self.config.occupancy_grid_resolution, self.config.occupancy_grid_decay
        )
        self.training_cameras: Optional[FrustumCameras] = None
        self._prior: list = []  # kept out of the state dict and the optimisers
        self._loss_step = 0

    # ------------------------------------------------------------------------------------------------------------
    def set_training_cameras(self, cameras: FrustumCameras) -> None:
        """The cameras that define visibility (the training video's)."""
        self.training_cameras = cameras

    def cube_prior(self):
        """The cube prior, loaded on first use (a missing file names the command that makes one)."""
        if not self._prior:
            from prob3d_plugins.diffusion.cube_prior import CubePrior

            given = self.config.prior_checkpoint
            path = Path(given) if given is not None else data_root() / CUBE_PRIOR
            if not path.is_file():
                raise PriorMissingError(
                    f"{path}: no cube prior; make one with `prob3d-train-cube-prior --out DIR` and pass "
                    "--pipeline.model.prior-checkpoint DIR/final.pt"
                )
            prior = CubePrior.load(path, map_location="cpu").eval()
            for p in prior.parameters():
                p.requires_grad_(False)
            self._prior.append(prior)
        prior = self._prior[0]
        if prior.alphas_cumprod.device != self.device:
            prior.to(self.device)
        return prior

    # ------------------------------------------------------------------------------------------------------------
    def _update_grid(self, outputs: dict) -> None:
        samples = outputs["ray_samples_list"][-1]
        weights = outputs["weights_list"][-1].detach()
        positions = samples.frustums.get_positions().detach()
        if self.config.occupancy_grid_quantity == "weights":
            values = weights
        else:
            density, _ = self.field.get_density(samples)
            values = density.detach().clamp(0, 1)
        self.occupancy_grid.update(positions.reshape(-1, 3), values.reshape(-1))

    def visibility_rays(self, generator: Optional[torch.Generator] = None) -> RayBundle:
        """Rays from random points of a sphere around a random scene point, through it (sec. 5.6.4)."""
        box = self.scene_box.aabb.to(self.device).float()
        n = self.config.visibility_num_rays
        centre = box[0] + torch.rand(3, generator=generator).to(self.device) * (box[1] - box[0])
        u = torch.nn.functional.normalize(torch.randn(n, 3, generator=generator), dim=-1).to(self.device)
        radius = self.config.visibility_radius
        ones = torch.ones(n, 1, device=self.device)
        return RayBundle(
            origins=centre + radius * u,
            directions=-u,
            pixel_area=ones * 1e-6,
            camera_indices=torch.zeros(n, 1, dtype=torch.long, device=self.device),
            nears=ones * 0.0,
            fars=ones * 2.0 * radius,
        )

    def visibility_term(self) -> Tensor:
        """Eq 5.11 over the proposal and field samples of the visibility rays."""
        if self.training_cameras is None:
            raise RuntimeError("the visibility loss needs the training cameras (NerfbustersPipeline sets them)")
        bundle = self.visibility_rays()
        _, _, samples_list = self.proposal_sampler(bundle, density_fns=self.density_fns)
        total = torch.zeros((), device=self.device)
        for level, samples in enumerate(samples_list):
            positions = samples.frustums.get_positions()
            if level < len(samples_list) - 1:
                density = self.density_fns[level](positions)
            else:
                density, _ = self.field.get_density(samples)
            counts = frustum_visibility_counts(positions.detach(), self.training_cameras)
            total = total + visibility_loss(density[..., 0], counts, self.config.visibility_min_views)
        return total

    def cube_densities(self) -> tuple[Tensor, Tensor]:
        """(N, R, R, R) field densities of this step's cubes and their sizes as a fraction of the cube box."""
        box = self.occupancy_grid.aabb
        n, r = self.config.num_cubes, self.config.cube_resolution
        centres = sample_cube_centres(self.occupancy_grid, box, n, self.config.cube_importance_fraction)
        sizes = cube_sizes(box, n, self.config.cube_scale_range)
        points = cube_points(centres, sizes, r, box)
        chunks = []
        for start in range(0, n, self.config.cube_chunk):
            pts = points[start : start + self.config.cube_chunk].reshape(-1, 3)
            chunks.append(self.field.density_fn(pts).reshape(-1, r, r, r))
        return torch.cat(chunks, dim=0), sizes / float((box[1] - box[0]).max())

    def cube_term(self) -> Tensor:
        """The cube regulariser on this step's cubes (unweighted)."""
        density, scales = self.cube_densities()
        kind = self.config.cube_regulariser
        if kind == "sparsity":
            return density_sparsity(density)
        if kind == "tv":
            return density_tv_3d(density)
        form = dict(PAPER_DSDS if self.config.dsds_form == "paper" else RELEASED_DSDS)
        w = form.pop("w")
        x0 = dsds_targets(self.cube_prior(), density, scale=scales, **form)
        return dsds_loss(density, x0, w)

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> dict[str, Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if not self.training:
            return loss_dict
        if self._loss_step % self.config.occupancy_grid_update_every == 0:
            self._update_grid(outputs)
        self._loss_step += 1
        if self.config.use_visibility_loss:
            loss_dict["visibility_loss"] = self.config.visibility_loss_mult * self.visibility_term()
        if self.config.cube_regulariser != "none" and self.config.num_cubes > 0:
            loss_dict[f"{self.config.cube_regulariser}_loss"] = self.config.cube_loss_mult * self.cube_term()
        return loss_dict
