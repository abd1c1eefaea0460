"""Old module paths of prob3d (before the one-folder-per-method layout of 2026-12-24), kept importable.

A run trained before the re-layout stores class paths such as ``prob3d_plugins.models.kplanes.KPlanesModelConfig``
in its ``config.yml``, which ``ns-eval``, ``ns-render`` and ``ns-viewer`` import when they load it. So that such runs
stay loadable, :func:`install` adds a meta-path finder that answers only the old names listed in :data:`MOVED`: each
old module is a thin alias whose attributes are those of its new home (the same objects, so ``isinstance`` and
pickling are unaffected). New code imports the new paths; nothing in prob3d itself uses the old ones.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from types import ModuleType
from typing import Optional, Sequence

MOVED: dict[str, str] = {
    "prob3d_plugins.assets": "prob3d_plugins.common.assets",
    "prob3d_plugins.compat": "prob3d_plugins.common.compat",
    "prob3d_plugins.constants": "prob3d_plugins.common.constants",
    "prob3d_plugins.datamanagers.camera_metadata": "prob3d_plugins.common.camera_metadata",
    "prob3d_plugins.datamanagers.collection_datamanager": "prob3d_plugins.triplane.datamanager",
    "prob3d_plugins.datamanagers.foreground_masks": "prob3d_plugins.disentangle.foreground_masks",
    "prob3d_plugins.dataparsers.collection": "prob3d_plugins.triplane.dataparser",
    "prob3d_plugins.dataparsers.kplanes_data": "prob3d_plugins.kplanes.dataparsers",
    "prob3d_plugins.dataparsers.masked_scene": "prob3d_plugins.disentangle.dataparser",
    "prob3d_plugins.dataparsers.nerfbusters_data": "prob3d_plugins.protocol.dataparser",
    "prob3d_plugins.dataparsers.prob3d_scene": "prob3d_plugins.scenes.dataparser",
    "prob3d_plugins.diffusion.cube_data": "prob3d_plugins.nerfbusters.cube_data",
    "prob3d_plugins.diffusion.cube_prior": "prob3d_plugins.nerfbusters.cube_prior",
    "prob3d_plugins.diffusion.latent_prior": "prob3d_plugins.triplane.latent_prior",
    "prob3d_plugins.diffusion.unet3d": "prob3d_plugins.nerfbusters.unet3d",
    "prob3d_plugins.engine.schedule_trainer": "prob3d_plugins.common.schedule_trainer",
    "prob3d_plugins.errors": "prob3d_plugins.common.errors",
    "prob3d_plugins.evaluation.image_metrics": "prob3d_plugins.common.image_metrics",
    "prob3d_plugins.evaluation.pose_error": "prob3d_plugins.protocol.pose_error",
    "prob3d_plugins.evaluation.protocol": "prob3d_plugins.protocol.evaluate",
    "prob3d_plugins.evaluation.protocol_metrics": "prob3d_plugins.protocol.metrics",
    "prob3d_plugins.evaluation.removal": "prob3d_plugins.disentangle.removal_metrics",
    "prob3d_plugins.evaluation.uncertainty": "prob3d_plugins.common.uncertainty_metrics",
    "prob3d_plugins.fields.edit_fields": "prob3d_plugins.disentangle.edit_fields",
    "prob3d_plugins.fields.kplanes_encoding": "prob3d_plugins.kplanes.encoding",
    "prob3d_plugins.fields.kplanes_field": "prob3d_plugins.kplanes.field",
    "prob3d_plugins.fields.triplane_field": "prob3d_plugins.triplane.field",
    "prob3d_plugins.figures": "prob3d_plugins.common.figures",
    "prob3d_plugins.files": "prob3d_plugins.common.files",
    "prob3d_plugins.geometry.cube_sampling": "prob3d_plugins.nerfbusters.cube_sampling",
    "prob3d_plugins.geometry.visibility": "prob3d_plugins.protocol.visibility",
    "prob3d_plugins.geometry.volume_mixing": "prob3d_plugins.disentangle.volume_mixing",
    "prob3d_plugins.losses.disentangle_losses": "prob3d_plugins.disentangle.losses",
    "prob3d_plugins.losses.kplanes_losses": "prob3d_plugins.kplanes.losses",
    "prob3d_plugins.losses.nerfbusters_losses": "prob3d_plugins.nerfbusters.losses",
    "prob3d_plugins.losses.triplane_losses": "prob3d_plugins.triplane.losses",
    "prob3d_plugins.manipulation.bounds": "prob3d_plugins.disentangle.bounds",
    "prob3d_plugins.manipulation.clip_model": "prob3d_plugins.disentangle.clip_model",
    "prob3d_plugins.manipulation.tasks": "prob3d_plugins.disentangle.tasks",
    "prob3d_plugins.models.disentangled": "prob3d_plugins.disentangle.model",
    "prob3d_plugins.models.kplanes": "prob3d_plugins.kplanes.model",
    "prob3d_plugins.models.nerfbusters": "prob3d_plugins.nerfbusters.model",
    "prob3d_plugins.models.triplane_latent": "prob3d_plugins.triplane.model",
    "prob3d_plugins.pipelines.appearance_eval": "prob3d_plugins.kplanes.appearance_eval",
    "prob3d_plugins.pipelines.collection_pipeline": "prob3d_plugins.triplane.pipeline",
    "prob3d_plugins.pipelines.nerfbusters_pipeline": "prob3d_plugins.nerfbusters.pipeline",
    "prob3d_plugins.pipelines.protocol_pipeline": "prob3d_plugins.protocol.pipeline",
    "prob3d_plugins.plugin_conflicts": "prob3d_plugins.common.plugin_conflicts",
    "prob3d_plugins.posterior.autodecoder": "prob3d_plugins.triplane.autodecoder",
    "prob3d_plugins.posterior.guidance": "prob3d_plugins.triplane.guidance",
    "prob3d_plugins.posterior.observations": "prob3d_plugins.triplane.observations",
    "prob3d_plugins.posterior.run": "prob3d_plugins.triplane.posterior_run",
    "prob3d_plugins.posterior.samplers": "prob3d_plugins.triplane.samplers",
    "prob3d_plugins.posterior.splits": "prob3d_plugins.triplane.splits",
    "prob3d_plugins.progress": "prob3d_plugins.common.progress",
    "prob3d_plugins.uncertainty.cleanup": "prob3d_plugins.laplace.cleanup",
    "prob3d_plugins.uncertainty.jacobians": "prob3d_plugins.laplace.jacobians",
    "prob3d_plugins.uncertainty.laplace": "prob3d_plugins.laplace.laplace",
    "prob3d_plugins.uncertainty.methods": "prob3d_plugins.laplace.methods",
    "prob3d_plugins.uncertainty.perturbation_grid": "prob3d_plugins.laplace.perturbation_grid",
    "prob3d_plugins.uncertainty.posterior": "prob3d_plugins.laplace.posterior",
    "prob3d_plugins.uncertainty.render": "prob3d_plugins.laplace.render",
    "prob3d_plugins.video": "prob3d_plugins.common.video",
}
"""Old module path -> its new home."""

OLD_PACKAGES: frozenset[str] = frozenset(
    [
        "prob3d_plugins.datamanagers",
        "prob3d_plugins.dataparsers",
        "prob3d_plugins.diffusion",
        "prob3d_plugins.engine",
        "prob3d_plugins.evaluation",
        "prob3d_plugins.fields",
        "prob3d_plugins.geometry",
        "prob3d_plugins.losses",
        "prob3d_plugins.manipulation",
        "prob3d_plugins.models",
        "prob3d_plugins.pipelines",
        "prob3d_plugins.posterior",
        "prob3d_plugins.uncertainty",
    ]
)
"""The layer-first packages that no longer exist (empty alias packages, so their moved submodules import)."""


class _MovedModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds and loads the aliases of :data:`MOVED` and :data:`OLD_PACKAGES`; any other name is left to Python."""

    def find_spec(
        self, fullname: str, path: Optional[Sequence[str]] = None, target: Optional[ModuleType] = None
    ) -> Optional[importlib.machinery.ModuleSpec]:
        if fullname in MOVED:
            return importlib.machinery.ModuleSpec(fullname, self)
        if fullname in OLD_PACKAGES:
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> Optional[ModuleType]:
        return None

    def exec_module(self, module: ModuleType) -> None:
        new_name = MOVED.get(module.__name__)
        if new_name is None:
            module.__path__ = []  # an empty package: its moved submodules are found by this finder
            module.__doc__ = f"Removed package; its modules moved (see {__name__})."
            return
        new = importlib.import_module(new_name)
        module.__doc__ = f"Moved to {new_name}; this alias keeps old run configs loadable."

        def __getattr__(name: str, _new: ModuleType = new) -> object:
            return getattr(_new, name)

        module.__getattr__ = __getattr__  # type: ignore[method-assign]


_FINDER = _MovedModuleFinder()


def install() -> None:
    """Add the finder to ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _FINDER)
