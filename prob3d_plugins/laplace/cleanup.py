"""Floater clean-up with the spatial uncertainty (Bayes' Rays' filter): a cleaned run that ``ns-eval`` reads.

The cleaned model (:class:`CleanedModel`) wraps the run's own model, unchanged, and multiplies every density it
evaluates - the radiance field's and the proposal networks' (every nerfstudio ``Field`` in the model, through its
``get_density`` and ``density_fn``) - by the keep mask ``1[relative_std(x) < threshold]``, where
``relative_std(x)`` is the posterior std of the perturbation at ``x`` over the prior's
(:meth:`~prob3d_plugins.laplace.posterior.LaplacePosterior.relative_std`, trilinear in the variance; 1 where no
training ray constrained the field). Points the training rays pinned down keep their density exactly; points they
did not are emptied. The mask is a buffer of the model, so the cleaned checkpoint is self-contained.

Disentangled runs: each volume is masked with *its own* posterior (:attr:`LaplacePosterior.backgrounds`): the full
volume (``model.field``) with the full volume's, background volume ``k`` with background ``k``'s, and the shared
proposal networks where any volume keeps density. The background hidden behind object ``k`` is, by construction,
seen by no ray of background ``k``'s likelihood (eq 6.1 leaves the object's pixels out), so its own std is high
there: it is what the background volume fills in, not a floater. :func:`hidden_behind_object` marks that region on
the grid (along the training rays through the object's mask, from the full volume's surface to just past the
background volume's), and background ``k`` keeps its density there. (Before issue 33 every field was masked with one
shared std, which could empty the hidden background.)

:func:`write_cleaned_run` writes ``<output_dir>/config.yml`` (the run's config with ``pipeline.model`` replaced by a
:class:`CleanedModelConfig` holding the original model config) and ``<output_dir>/nerfstudio_models/step-*.ckpt``
(the original weights under ``_model.base.`` plus the mask); ``ns-eval --load-config <output_dir>/config.yml``.
:func:`clean_run` is ``prob3d-uncertainty-clean``'s work: load a run, take or fit its posterior, write the cleaned
run.
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Type

import torch
from nerfstudio.fields.base_field import Field
from nerfstudio.models.base_model import Model, ModelConfig
from torch import Tensor, nn

from prob3d_plugins.common.errors import ConfigError, OutputExistsError
from prob3d_plugins.common.files import atomic_save, atomic_write_text
from prob3d_plugins.laplace.methods import UnsupportedRunError, load_pipeline
from prob3d_plugins.laplace.perturbation_grid import GridGeometry
from prob3d_plugins.laplace.posterior import LaplacePosterior, fit_posterior


@dataclass
class CleanedModelConfig(ModelConfig):
    """A trained model with its densities masked where the Laplace spatial uncertainty is high."""

    _target: Type = field(default_factory=lambda: CleanedModel)
    """Target class to instantiate."""
    base: Optional[ModelConfig] = None
    """The config of the run's own model (instantiated unchanged)."""
    resolution: int = 32
    """Cells per axis of the perturbation grid the mask lives on."""
    grid_aabb: Tuple[float, ...] = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    """The grid's box (min xyz, max xyz), in the coordinates of ``GridGeometry.normalise``."""
    threshold: float = 0.9
    """Densities are zeroed where the relative spatial std is at or above this value (in (0, 1])."""
    num_backgrounds: int = 0
    """Background volumes of a disentangled run masked with their own posteriors (0: one mask for every field)."""
    keep_hidden_background: bool = True
    """Disentangled runs: background volume ``k`` keeps its density where it is hidden behind object ``k``."""


class DensityMask:
    """Within this context every ``Field`` of ``model`` returns its density times ``keep(positions)``, or
    ``keep_of[id(field)](positions)`` for the fields that ``keep_of`` names."""

    def __init__(self, model: nn.Module, keep, keep_of: Optional[dict] = None) -> None:
        self.fields = [m for m in model.modules() if isinstance(m, Field)]
        self.keep = keep
        self.keep_of = keep_of or {}
        self._saved: list = []

    def __enter__(self) -> DensityMask:
        for f in self.fields:
            saved = {name: f.__dict__.get(name) for name in ("get_density", "density_fn") if name in f.__dict__}
            self._saved.append((f, saved))
            get_density, density_fn = f.get_density, f.density_fn
            keep_fn = self.keep_of.get(id(f), self.keep)

            def masked_get_density(ray_samples, *args, _orig=get_density, _keep=keep_fn, **kwargs):
                density, embedding = _orig(ray_samples, *args, **kwargs)
                keep = _keep(ray_samples.frustums.get_positions().detach())
                return density * keep.to(density), embedding

            def masked_density_fn(positions, *args, _orig=density_fn, _keep=keep_fn, **kwargs):
                density = _orig(positions, *args, **kwargs)
                return density * _keep(positions.detach()).to(density)

            f.get_density = masked_get_density
            f.density_fn = masked_density_fn
        return self

    def __exit__(self, *exc) -> None:
        for f, saved in self._saved:
            for name in ("get_density", "density_fn"):
                if name in saved:
                    setattr(f, name, saved[name])
                else:
                    f.__dict__.pop(name, None)
        self._saved.clear()


class CleanedModel(Model):
    """The run's model (``self.base``) rendered through :class:`DensityMask`; everything else is delegated."""

    config: CleanedModelConfig

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.__dict__["_delegate"] = True  # from now on, unknown attributes are the base model's

    def populate_modules(self) -> None:
        super().populate_modules()
        if self.config.base is None:
            raise ConfigError("CleanedModelConfig.base is not set")
        self.base = self.config.base.setup(scene_box=self.scene_box, num_train_data=self.num_train_data, **self.kwargs)
        r = self.config.resolution
        self.register_buffer("relative_std", torch.ones((r + 1) ** 3))
        if self.config.num_backgrounds:
            self.register_buffer("relative_std_background", torch.ones(self.config.num_backgrounds, (r + 1) ** 3))
            self.register_buffer("hidden_background", torch.zeros(self.config.num_backgrounds, (r + 1) ** 3))
        box = torch.tensor(self.config.grid_aabb, dtype=torch.float32).reshape(2, 3)
        distortion = getattr(getattr(self.base, "field", None), "spatial_distortion", None)
        self.geometry = GridGeometry(resolution=r, aabb=box, spatial_distortion=distortion)

    def keep(self, positions: Tensor, volume: int = 0) -> Tensor:
        """``[..., 1]`` 1 where volume ``volume``'s density is kept (0: the field's; ``k``: background ``k``'s), 0
        where it is removed."""
        rel = self.relative_std if volume == 0 else self.relative_std_background[volume - 1]
        var = self.geometry.interpolate(rel.to(positions) ** 2, positions)
        keep = var.clamp_min(0).sqrt() < self.config.threshold
        if volume > 0 and self.config.keep_hidden_background:
            keep = keep | (self.geometry.interpolate(self.hidden_background[volume - 1].to(positions), positions) > 0)
        return keep.to(positions)[..., None]

    def keep_any(self, positions: Tensor) -> Tensor:
        """``[..., 1]`` 1 where any volume keeps density (the shared proposal networks' mask)."""
        keeps = [self.keep(positions, k) for k in range(self.config.num_backgrounds + 1)]
        return torch.stack(keeps).amax(dim=0)

    def mask(self) -> DensityMask:
        """The masking context over the base model (module docstring)."""
        if not self.config.num_backgrounds:
            return DensityMask(self.base, self.keep)
        from prob3d_plugins.laplace.jacobians import perturbed_fields

        fields = perturbed_fields(self.base)
        keep_of = {id(f): (lambda p, k=k: self.keep(p, k)) for k, f in enumerate(fields)}
        return DensityMask(self.base, self.keep_any, keep_of)

    @torch.no_grad()
    def scene_density(self, positions: Tensor) -> Tensor:
        """The field's density as this model renders it (masked by :meth:`keep`): what the protocol's 3D floater
        metrics read (:func:`prob3d_plugins.protocol.floaters.scene_density_fn`)."""
        with self.mask():
            return self.base.field.density_fn(positions)

    def forward(self, ray_bundle):
        with self.mask():
            return self.base.forward(ray_bundle)

    def get_outputs(self, ray_bundle) -> Dict[str, Tensor | List]:
        with self.mask():
            return self.base.get_outputs(ray_bundle)

    @torch.no_grad()
    def get_outputs_for_camera_ray_bundle(self, camera_ray_bundle) -> Dict[str, Tensor]:
        with self.mask():
            return self.base.get_outputs_for_camera_ray_bundle(camera_ray_bundle)

    def get_param_groups(self) -> Dict[str, List[nn.Parameter]]:
        return self.base.get_param_groups()

    def get_training_callbacks(self, training_callback_attributes):
        return self.base.get_training_callbacks(training_callback_attributes)

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        return self.base.get_metrics_dict(outputs, batch)

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        return self.base.get_loss_dict(outputs, batch, metrics_dict)

    def get_image_metrics_and_images(self, outputs, batch):
        return self.base.get_image_metrics_and_images(outputs, batch)

    def update_to_step(self, step: int) -> None:
        self.base.update_to_step(step)

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            modules = self.__dict__.get("_modules", {})
            if self.__dict__.get("_delegate") and "base" in modules:
                return getattr(modules["base"], name)
            raise


@torch.no_grad()
def hidden_behind_object(
    pipeline, geometry: GridGeometry, object_id: int, rays_per_image: int = 4096, samples: int = 32
) -> Tensor:
    """``[V]`` 1 at the grid vertices around the background hidden behind object ``object_id`` of a disentangled run:
    along the training rays through the object's mask (at most ``rays_per_image`` per view, a fixed seed), the
    points from the full volume's depth (the object's surface) to 5% of the ray's length past the background
    volume's depth (the surface it fills in behind the object); 0 elsewhere."""
    from prob3d_plugins.laplace.curvature import training_rays
    from prob3d_plugins.laplace.jacobians import volume_output

    model = pipeline.model
    dataset = pipeline.datamanager.train_dataset
    marked = torch.zeros(geometry.num_vertices, dtype=torch.bool)
    generator = torch.Generator().manual_seed(0)
    for i in range(len(dataset)):
        inside = dataset.get_data(i)["fg_mask"][..., object_id - 1].reshape(-1) > 0.5
        pixels = inside.nonzero()[:, 0]
        if len(pixels) > rays_per_image:
            pixels = pixels[torch.randperm(len(pixels), generator=generator)[:rays_per_image]]
        if not len(pixels):
            continue
        bundle = training_rays(dataset, i, model.device).flatten()[pixels.to(model.device)]
        out = model.get_outputs_for_camera_ray_bundle(bundle.reshape((len(bundle), 1)))
        near = out["depth"].reshape(-1, 1).cpu()
        far = out[volume_output(object_id, "depth")].reshape(-1, 1).cpu()
        far = torch.maximum(far, near) * 1.05
        t = near + (far - near) * torch.linspace(0, 1, samples)[None, :]  # [R, S]
        points = bundle.origins.cpu()[:, None, :] + bundle.directions.cpu()[:, None, :] * t[..., None]
        idx, _ = geometry.corners(points)
        marked[idx.reshape(-1).cpu()] = True
    return marked.float()


def write_cleaned_run(
    config,
    checkpoint_path: Path,
    posterior,
    threshold: float,
    output_root: Path,
    name: str = "cleaned",
    overwrite: bool = False,
    hidden_background: Optional[Tensor] = None,
) -> Path:
    """Write the cleaned run (module docstring) in nerfstudio's layout,
    ``<output_root>/<experiment>/<method>/<name>/``, and return its ``config.yml``. ``hidden_background [K, V]``
    (:func:`hidden_behind_object` of each object): where each background volume keeps its density regardless of its
    std (None: nowhere)."""
    if not 0.0 < threshold <= 1.0:
        raise ConfigError(f"threshold must be in (0, 1], got {threshold}")
    new = copy.deepcopy(config)
    new.output_dir = Path(output_root)
    new.timestamp = name
    new.load_dir = None
    new.load_step = None
    base_dir = new.get_base_dir()
    if base_dir.exists() and any(base_dir.iterdir()) and not overwrite:
        raise OutputExistsError(f"{base_dir} is not empty (pass --overwrite to replace the cleaned run)")
    aabb = posterior.geometry.aabb.reshape(-1).tolist()
    new.pipeline.model = CleanedModelConfig(
        base=config.pipeline.model,
        resolution=posterior.geometry.resolution,
        grid_aabb=tuple(aabb),
        threshold=threshold,
        num_backgrounds=len(posterior.backgrounds),
    )
    state = torch.load(checkpoint_path, map_location="cpu", weights_only=False)
    pipeline_state = {}
    for key, value in state["pipeline"].items():
        k = key[len("module.") :] if key.startswith("module.") else key
        pipeline_state[k.replace("_model.", "_model.base.", 1) if k.startswith("_model.") else k] = value
    pipeline_state["_model.relative_std"] = posterior.relative_std().float().cpu()
    if posterior.backgrounds:
        pipeline_state["_model.relative_std_background"] = torch.stack(
            [b.relative_std().float().cpu() for b in posterior.backgrounds]
        )
        hidden = hidden_background
        if hidden is None:
            hidden = torch.zeros(len(posterior.backgrounds), posterior.geometry.num_vertices)
        pipeline_state["_model.hidden_background"] = hidden.float().cpu()
    models = new.get_checkpoint_dir()
    models.mkdir(parents=True, exist_ok=True)
    atomic_save({"step": state["step"], "pipeline": pipeline_state}, models / Path(checkpoint_path).name)
    import yaml

    config_path = base_dir / "config.yml"
    atomic_write_text(config_path, yaml.dump(new))
    return config_path


class CleanupRemovesEverythingWarning(UserWarning):
    """The clean-up's threshold lies below the relative std of (nearly) every grid vertex: the cleaned run renders
    (nearly) nothing. The relative std's scale depends on the run (its captures, its model, the chosen prior
    precision), so a threshold chosen on one kind of run can empty another."""


def clean_run(
    load_config: Path,
    laplace: Optional[Path],
    threshold: float,
    output_root: Path,
    name: str = "cleaned",
    overwrite: bool = False,
) -> Path:
    """``prob3d-uncertainty-clean``'s work: the cleaned run (:func:`write_cleaned_run`) of the run ``load_config``,
    with the posterior saved in ``laplace`` or, when it is None, one fitted here with ``prob3d-uncertainty``'s
    defaults (:func:`~prob3d_plugins.laplace.posterior.fit_posterior`) and saved as ``laplace.pt`` beside the cleaned
    config; returns that config's path."""
    if not 0.0 < threshold <= 1.0:
        raise UnsupportedRunError(f"--threshold must be in (0, 1], got {threshold}")
    config, pipeline, checkpoint = load_pipeline(load_config)
    if laplace is None:
        posterior = fit_posterior(pipeline)
        posterior.info["config"] = str(load_config)
    else:
        try:
            posterior = LaplacePosterior.load(laplace, pipeline.model)
        except (FileNotFoundError, ValueError) as err:
            raise UnsupportedRunError(str(err)) from err
    relative = posterior.relative_std()
    removed = float((relative >= threshold).float().mean())
    if removed >= 0.999:
        smallest = float(relative.min())
        warnings.warn(
            f"--threshold {threshold:g} removes {100 * removed:.2f}% of the grid vertices (the smallest relative std "
            f"is {smallest:.3g}): the cleaned run renders (nearly) nothing; choose a threshold above {smallest:.3g} "
            "(on kplanes-small bases of one-sided captures 0.999 was chosen on validation scenes: "
            "benchmarks/results/uncertainty_race_cpu_2026-12-24.md)",
            CleanupRemovesEverythingWarning,
            stacklevel=2,
        )
    hidden = None
    if posterior.backgrounds:
        hidden = torch.stack(
            [hidden_behind_object(pipeline, posterior.geometry, k) for k in range(1, len(posterior.backgrounds) + 1)]
        )
    path = write_cleaned_run(config, checkpoint, posterior, threshold, output_root, name, overwrite, hidden)
    if laplace is None:
        posterior.save(path.parent / "laplace.pt", overwrite=True)
    print(f"removed {100 * removed:.1f}% of the grid vertices; wrote {path}")
    return path
