"""The Nerfbusters terms of a training step (thesis sec. 5.6), for any proposal-sampled density field.

DSDS and the visibility loss act on a density field, not on nerfacto: :class:`NerfbustersTerms` adds them to a
nerfstudio model that has a ``field`` (``get_density``, ``density_fn``), a ``proposal_sampler``
(:class:`~nerfstudio.model_components.ray_samplers.ProposalNetworkSampler`), a ``collider`` and ``scene_box``, and
that returns ``weights_list`` / ``ray_samples_list`` while training. :class:`NerfbustersTermsConfig` holds their
settings; a model config inherits it next to its base's config
(:class:`~prob3d_plugins.nerfbusters.model.NerfbustersModelConfig` on nerfacto, the paper's base;
:class:`~prob3d_plugins.nerfbusters.kplanes_model.NerfbustersKPlanesModelConfig` on K-Planes).

- **visibility loss** (eq 5.11, :func:`~prob3d_plugins.nerfbusters.losses.visibility_loss`): each step,
  ``visibility_num_rays`` one-pixel cameras on a sphere of radius ``visibility_radius`` around a random point of the
  cube box (the scene box x 1.5), all looking at it (nerfstudio's ``random_train_pose``, as released), shoot rays
  through that point to the collider's far plane; at every sampling level (each proposal network on its own samples,
  the field on the final samples) the mean density of the samples that fewer than ``visibility_min_views`` training
  cameras see (frustum test, :mod:`prob3d_plugins.protocol.visibility`) is penalised. Which levels get its
  *gradient* is ``visibility_gradient``: ``released`` (default) as the released code, whose visibility forward is
  the second proposal-sampler call of a step, so that nerfstudio's sampler evaluates the proposal densities without
  gradient unless its update schedule fires on that call (only in the first 10 steps): after that the loss trains
  the field only; ``thesis`` trains every level's network with it (eq 5.11 read literally).
- **regulariser** ``cube_regulariser`` on ``num_cubes`` density cubes of ``cube_resolution``^3 (placement:
  :mod:`prob3d_plugins.nerfbusters.cube_sampling`): ``dsds`` (eq 5.10 with the shipped cube prior, in the form
  ``dsds_form``: ``released`` by default), plain SDS through a density activation (``sds``, Table 5.4's ablation,
  as the released ``use_cube_loss`` path: ``sds_activation`` ``sigmoid`` or ``clamp``, t = ``sds_t``), the Table 5.3
  baselines in the released code's forms
  (``sparsity-released``: no gradient; ``tv-released``) or ours (``sparsity``, ``tv``), ``regnerf`` (RegNeRF's depth
  smoothness on rendered patches of random unseen views; not a cube term, but it takes the regulariser's slot as in
  Table 5.3), or ``none``. Cube densities come from the field (the fine level) only, as the reference. The density
  queries are chunked (``cube_chunk`` cubes at a time) and the prior runs without gradients.
- **DSDS activity** (what the prior did this step), as shares of all cube voxels: ``dsds_below_tau`` (binarised as
  empty), ``dsds_predicted_empty`` (the prior's x0 < 0), ``dsds_pushed_down`` (predicted empty with a density above
  0: eq 5.10 pushes it down), ``dsds_occupied_deleted`` (above tau but predicted empty: what the prior deletes) and
  ``dsds_pushed_up`` (predicted occupied below w), logged with the step's metrics and kept in
  ``NerfbustersTerms.dsds_activity``.

``regulariser_weight_scale`` multiplies the default weight of every term it names: the visibility loss and the
regulariser (an explicit ``visibility_loss_mult`` / ``cube_loss_mult`` is used as given).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal, Optional, Tuple

import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.data.datamanagers.random_cameras_datamanager import random_train_pose
from nerfstudio.model_components.renderers import DepthRenderer
from torch import Tensor

from prob3d_plugins.common.assets import CUBE_PRIOR, data_root
from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.nerfbusters.cube_sampling import OccupancyGrid, cube_points, cube_sizes, sample_cube_centres
from prob3d_plugins.nerfbusters.losses import (
    DSDS_FORMS,
    density_sparsity,
    density_to_x,
    density_tv_3d,
    dsds_loss,
    dsds_targets,
    regnerf_depth_smoothness,
    released_sparsity,
    released_tv,
    sds_gradient,
    sds_surrogate,
    visibility_loss,
)
from prob3d_plugins.protocol.visibility import FrustumCameras, frustum_visibility_counts

Regulariser = Literal["dsds", "sds", "sparsity-released", "tv-released", "sparsity", "tv", "regnerf", "none"]
"""The regulariser next to the visibility loss (Table 5.3's rows; ``sds``: Table 5.4's plain-SDS ablation)."""
RELEASED_WEIGHTS = {
    "dsds": 0.1,
    "sds": 0.1,
    "sparsity-released": 1e-2,
    "tv-released": 1e-7,
    "regnerf": 1e-7,
    "sparsity": 1e-2,
    "tv": 1e-3,
    "none": 0.0,
}
"""Default weight of each regulariser: the released pipeline's for dsds, sds, sparsity-released, tv-released and regnerf;
ours for our sparsity (the released sparsity weight) and our TV (1e-3: our TV is a mean norm, not a mean square)."""
RELEASED_VISIBILITY_WEIGHT = 1e-6
"""The released weight of the visibility loss."""

DEFAULT_PRIOR = data_root() / CUBE_PRIOR
"""Where the shipped cube prior is (``data/``, made by ``prob3d-train-cube-prior``; see ``data/README.md``). Configs
keep ``prior_checkpoint=None`` for it, so a saved ``config.yml`` records no install path."""


class PriorMissingError(Prob3dError, FileNotFoundError):
    """The cube prior checkpoint is not there."""


@dataclass
class NerfbustersTermsConfig:
    """Settings of the Nerfbusters terms (inherited by a model config next to its base's config)."""

    use_visibility_loss: bool = True
    """Add the visibility loss (eq 5.11)."""
    visibility_loss_mult: Optional[float] = None
    """Weight of the visibility loss; None = the released 1e-6 x ``regulariser_weight_scale``."""
    visibility_gradient: Literal["released", "thesis"] = "released"
    """Which networks the visibility loss trains: ``released`` (the field; the proposal networks only while the
    proposal sampler's update schedule fires on the visibility call, the first 10 steps), or ``thesis`` (every
    sampling level's network, at every step)."""
    visibility_num_rays: int = 10
    """Rays per step from the sphere through a random scene point."""
    visibility_radius: float = 1.5 * math.sqrt(3.0)
    """Radius of that sphere (the released code's 1.5 sqrt(3))."""
    visibility_min_views: int = 1
    """Samples seen by fewer training cameras than this are penalised."""
    cube_regulariser: Regulariser = "dsds"
    """The regulariser: DSDS (Nerfbusters), a Table 5.3 baseline in the released form or ours, RegNeRF, or none."""
    cube_loss_mult: Optional[float] = None
    """Weight of the regulariser; None = :data:`RELEASED_WEIGHTS` (DSDS 0.1 as released) x ``regulariser_weight_scale``."""
    regulariser_weight_scale: float = 1.0
    """Multiplies the default weights of the visibility loss and of the regulariser (1 = the released weights)."""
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
    dsds_form: Literal["released", "thesis", "noised"] = "released"
    """DSDS: ``released`` (binarised cube as x_t at t, no noise, w = 0), ``thesis`` (the same with w = tau = 0.01), or
    our ``noised`` variant (noised to a random t in ``dsds_noised_t_range`` first; measured to act almost like the
    released form, see the losses module)."""
    dsds_t: int = 10
    """t of the released and thesis forms (released: 10; the thesis picks a small t in [10, 50])."""
    dsds_noised_t_range: Tuple[int, int] = (10, 50)
    """t range of the noised form (drawn per cube)."""
    sds_activation: Literal["sigmoid", "clamp"] = "sigmoid"
    """Plain SDS (``cube_regulariser=sds``): the released density activation into [-1, 1]."""
    sds_t: int = 9
    """Plain SDS: the noise level (the released ``cube_loss_trange=(9, 10)`` draws 9)."""
    regnerf_num_patches: int = 10
    """RegNeRF: depth patches rendered per step (the released 10)."""
    regnerf_patch_resolution: int = 32
    """RegNeRF: patch side in pixels (the released 32)."""
    regnerf_depth: Literal["expected", "median"] = "expected"
    """RegNeRF: which depth is smoothed. ``expected`` (RegNeRF's own; differentiable) or ``median`` (the released
    code's ``depth`` output, which carries no gradient to the densities)."""
    prior_checkpoint: Optional[Path] = None
    """The cube prior: the ``final`` folder of a ``prob3d-train-cube-prior`` run (diffusers' format), or a single-file
    prior of an earlier version; None: the prior shipped with prob3d
    (:mod:`prob3d_plugins.common.assets`), found wherever the package is installed."""


class NerfbustersTerms:
    """The Nerfbusters terms as a mixin of a nerfstudio model (see the module docstring); call
    :meth:`setup_nerfbusters` at the end of ``populate_modules`` and add :meth:`nerfbusters_losses` to the loss dict."""

    config: NerfbustersTermsConfig

    def setup_nerfbusters(self) -> None:
        """The occupancy grid of the cube placement, and room for the training cameras and the prior."""
        box = self.scene_box.aabb.float()
        centre, half = box.mean(dim=0), (box[1] - box[0]) / 2
        cube_box = torch.stack([centre - half * self.config.cube_box_scale, centre + half * self.config.cube_box_scale])
        self.occupancy_grid = OccupancyGrid(
            cube_box, self.config.occupancy_grid_resolution, self.config.occupancy_grid_decay
        )
        self.training_cameras: Optional[FrustumCameras] = None
        self._prior: list = []  # kept out of the state dict and the optimisers
        self._loss_step = 0
        self.dsds_activity: list[dict[str, float]] = []
        self._depth_expected = DepthRenderer(method="expected")
        self._depth_median = DepthRenderer(method="median")

    def nerfbusters_density_fns(self, bundle: RayBundle) -> list[Callable[[Tensor], Tensor]]:
        """The proposal networks' density functions for ``bundle`` (override where they need the rays, e.g. times)."""
        return self.density_fns

    # ------------------------------------------------------------------------------------------------------------
    def set_training_cameras(self, cameras: FrustumCameras) -> None:
        """The cameras that define visibility (the training video's)."""
        self.training_cameras = cameras

    def cube_prior(self):
        """The cube prior, loaded on first use (a missing file names the command that makes one)."""
        if not self._prior:
            from prob3d_plugins.nerfbusters.cube_prior import CubePrior

            given = self.config.prior_checkpoint
            path = Path(given) if given is not None else data_root() / CUBE_PRIOR
            if not path.exists():
                raise PriorMissingError(
                    f"{path}: no cube prior; make one with `prob3d-train-cube-prior --output-dir DIR` and pass "
                    "--pipeline.model.prior-checkpoint DIR/final"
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

    def _collide(self, bundle: RayBundle) -> RayBundle:
        """Near and far from the model's collider (nerfacto's: 0.05 to 1000, "far off into the distance")."""
        return self.collider(bundle) if self.collider is not None else bundle

    def visibility_rays(self) -> RayBundle:
        """Rays from a sphere of radius ``visibility_radius`` around a random point of the cube box, through that point
        to the collider's far plane (sec. 5.6.4; the released ``random_train_pose`` call with one-pixel cameras).

        The released code then asks for the rays of camera 0 ten times (``camera_indices=[0] * 10``), which in
        nerfstudio's ``generate_rays`` repeats one ray; we take one ray from each camera, the "batches of rays" the
        thesis describes.
        """
        box = self.occupancy_grid.aabb.to(self.device)
        centre = box[0] + torch.rand(3).to(self.device) * (box[1] - box[0])
        cameras, _, _ = random_train_pose(
            size=self.config.visibility_num_rays,
            resolution=1,
            device=self.device,
            radius_mean=self.config.visibility_radius,
            radius_std=0.0,
            central_rotation_range=(0, 360),
            vertical_rotation_range=(-90, 90),
            focal_range=(3.0, 3.0),
            jitter_std=0.0,
            center=tuple(float(c) for c in centre),
        )
        indices = torch.arange(self.config.visibility_num_rays, device=self.device)[:, None]
        bundle = cameras.generate_rays(camera_indices=indices).flatten()
        bundle.camera_indices = torch.zeros_like(bundle.camera_indices)  # appearance embedding 0, as released
        return self._collide(bundle)

    def proposal_sampler_updates(self) -> bool:
        """Whether nerfstudio's proposal sampler evaluates the proposal densities *with* gradient on its next call
        (its own rule: the update schedule fires, or one of the first 10 steps)."""
        sampler = self.proposal_sampler
        return bool(sampler._steps_since_update > sampler.update_sched(sampler._step) or sampler._step < 10)

    def level_densities(self, bundle: RayBundle) -> list[tuple[Tensor, Tensor]]:
        """(positions, densities) of every sampling level of ``bundle``: each proposal network on its own samples,
        then the field on the final samples (nerfstudio 1.1.5's sampler returns the proposal levels only).

        With ``visibility_gradient="released"`` the proposal densities carry gradient exactly when the sampler's own
        call would give them one (:meth:`proposal_sampler_updates`, read before the call).
        """
        proposal_grad = self.config.visibility_gradient == "thesis" or self.proposal_sampler_updates()
        fns = self.nerfbusters_density_fns(bundle)
        final, _, proposal_samples = self.proposal_sampler(bundle, density_fns=fns)
        levels = []
        for level, samples in enumerate(proposal_samples):
            positions = samples.frustums.get_positions()
            with torch.set_grad_enabled(proposal_grad and torch.is_grad_enabled()):
                levels.append((positions, fns[level](positions)))
        density, _ = self.field.get_density(final)
        levels.append((final.frustums.get_positions(), density))
        return levels

    def visibility_term(self, bundle: Optional[RayBundle] = None) -> Tensor:
        """Eq 5.11 summed over the sampling levels of the visibility rays (``bundle``: given rays instead)."""
        if self.training_cameras is None:
            raise RuntimeError("the visibility loss needs the training cameras (NerfbustersPipeline sets them)")
        bundle = self.visibility_rays() if bundle is None else bundle
        total = torch.zeros((), device=self.device)
        for positions, density in self.level_densities(bundle):
            counts = frustum_visibility_counts(positions.detach(), self.training_cameras)
            total = total + visibility_loss(density[..., 0], counts, self.config.visibility_min_views)
        return total

    def regnerf_term(self) -> Tensor:
        """RegNeRF depth smoothness on ``regnerf_num_patches`` patches rendered from random poses (the released
        ``random_train_pose`` call: radius 1.5 around the origin, elevations -90 to 20 degrees, focal 3, jitter 0.05)."""
        p, s = self.config.regnerf_num_patches, self.config.regnerf_patch_resolution
        cameras, _, _ = random_train_pose(
            size=p,
            resolution=s,
            device=self.device,
            radius_mean=self.config.cube_box_scale,
            radius_std=0.0,
            central_rotation_range=(-180, 180),
            vertical_rotation_range=(-90, 20),
            focal_range=(3.0, 3.0),
            jitter_std=0.05,
            center=tuple(float(c) for c in self.scene_box.aabb.float().mean(dim=0)),
        )
        bundle = cameras.generate_rays(camera_indices=torch.arange(p, device=self.device)[:, None]).flatten()
        bundle.camera_indices = torch.zeros_like(bundle.camera_indices)
        bundle = self._collide(bundle)
        final, _, _ = self.proposal_sampler(bundle, density_fns=self.nerfbusters_density_fns(bundle))
        density, _ = self.field.get_density(final)
        weights = final.get_weights(density)
        renderer = self._depth_expected if self.config.regnerf_depth == "expected" else self._depth_median
        depth = renderer(weights=weights, ray_samples=final)
        # generate_rays gives (S, S, P) rays; patches are (P, S, S)
        return regnerf_depth_smoothness(depth.reshape(s, s, p).permute(2, 0, 1))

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

    def dsds_settings(self) -> dict:
        """Keyword arguments of :func:`~prob3d_plugins.nerfbusters.losses.dsds` for ``dsds_form``."""
        form = dict(DSDS_FORMS[self.config.dsds_form])
        if self.config.dsds_form == "noised":
            form["t_range"] = tuple(self.config.dsds_noised_t_range)
        else:
            form["t_range"] = (self.config.dsds_t, self.config.dsds_t)
        return form

    def cube_term(self) -> Tensor:
        """The regulariser on this step's cubes (or, for ``regnerf``, patches), unweighted."""
        kind = self.config.cube_regulariser
        if kind == "regnerf":
            return self.regnerf_term()
        density, scales = self.cube_densities()
        if kind == "sparsity-released":
            return released_sparsity(density)
        if kind == "tv-released":
            return released_tv(density)
        if kind == "sparsity":
            return density_sparsity(density)
        if kind == "tv":
            return density_tv_3d(density)
        if kind == "sds":
            x = density_to_x(density, self.config.sds_activation)
            return sds_surrogate(x, sds_gradient(self.cube_prior(), x, self.config.sds_t, scale=scales))
        form = self.dsds_settings()
        w = form.pop("w")
        x0 = dsds_targets(self.cube_prior(), density, scale=scales, **form)
        self._record_dsds_activity(density, x0, form["tau"], w, form.get("occupied_at_tau", False))
        return dsds_loss(density, x0, w)

    def _record_dsds_activity(self, density: Tensor, x0: Tensor, tau: float, w: float, occupied_at_tau: bool) -> None:
        """What DSDS did on this step's cubes (shares of all cube voxels), kept in :attr:`dsds_activity`."""
        d = density.detach()
        empty = (x0.detach().reshape(d.shape) < 0).float()
        below = (d < tau) if occupied_at_tau else (d <= tau)
        self.dsds_activity.append(
            {
                "step": float(self._loss_step),
                "dsds_below_tau": float(below.float().mean()),
                "dsds_predicted_empty": float(empty.mean()),
                "dsds_pushed_down": float((empty * (d > 0).float()).mean()),
                "dsds_occupied_deleted": float((empty * (~below).float()).mean()),
                "dsds_pushed_up": float(((1 - empty) * (d < w).float()).mean()),
            }
        )

    @property
    def visibility_weight(self) -> float:
        """``visibility_loss_mult``, or the released 1e-6 x ``regulariser_weight_scale``."""
        mult = self.config.visibility_loss_mult
        if mult is None:
            return RELEASED_VISIBILITY_WEIGHT * self.config.regulariser_weight_scale
        return float(mult)

    @property
    def regulariser_weight(self) -> float:
        """``cube_loss_mult``, or the default weight of the chosen regulariser x ``regulariser_weight_scale``."""
        mult = self.config.cube_loss_mult
        if mult is None:
            return RELEASED_WEIGHTS[self.config.cube_regulariser] * self.config.regulariser_weight_scale
        return float(mult)

    def nerfbusters_losses(self, outputs: dict, metrics_dict: Optional[dict] = None) -> dict[str, Tensor]:
        """This training step's visibility and regulariser losses (weighted); updates the occupancy grid every
        ``occupancy_grid_update_every`` steps and puts the DSDS activity into ``metrics_dict``."""
        losses: dict[str, Tensor] = {}
        if self._loss_step % self.config.occupancy_grid_update_every == 0:
            self._update_grid(outputs)
        self._loss_step += 1
        if self.config.use_visibility_loss:
            losses["visibility_loss"] = self.visibility_weight * self.visibility_term()
        kind = self.config.cube_regulariser
        if kind == "regnerf" or (kind != "none" and self.config.num_cubes > 0):
            n_before = len(self.dsds_activity)
            losses[f"{kind.replace('-', '_')}_loss"] = self.regulariser_weight * self.cube_term()
            if metrics_dict is not None and len(self.dsds_activity) > n_before:
                activity = self.dsds_activity[-1]
                metrics_dict.update({k: torch.tensor(v) for k, v in activity.items() if k != "step"})
        return losses
