"""Load a trained ``triplane-latent`` run (its ``config.yml``) without nerfstudio's datamanager: the model (D1, D2,
renderer), every training scene's latent and the collection it was trained on."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
import yaml
from nerfstudio.data.scene_box import SceneBox

from prob3d_plugins.common import compat
from prob3d_plugins.common.constants import SCENE_BOUND
from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.triplane.dataparser import CollectionError, instance_names, read_collection
from prob3d_plugins.triplane.model import TriplaneLatentModel, TriplaneLatentModelConfig


class AutoDecoderError(Prob3dError, ValueError):
    """A config that is not a finished triplane-latent run, or whose collection cannot be found."""


@dataclass
class AutoDecoder:
    """A trained auto-decoder."""

    model: TriplaneLatentModel
    """The model (eval mode, frozen); ``model.field`` is the :class:`LatentRenderer`."""
    latents: torch.Tensor
    """``[S, C, r, r]`` bounded latents of the training scenes."""
    scene_names: list[str]
    """Instance folder of each training scene."""
    collection: Path
    """The collection folder."""
    config_path: Path
    """The run's ``config.yml``."""
    step: int
    """Training step of the checkpoint."""


def _checkpoint(config_path: Path, relative_model_dir: Path) -> Path:
    folder = config_path.parent / relative_model_dir
    ckpts = sorted(folder.glob("step-*.ckpt"), key=lambda p: int(p.stem.split("-")[1]))
    if not ckpts:
        raise AutoDecoderError(f"no step-*.ckpt in {folder}; has the run saved a checkpoint?")
    return ckpts[-1]


def load_autodecoder(config_path: Path, collection: Optional[Path] = None) -> AutoDecoder:
    """Read ``config.yml`` of a triplane-latent run and its newest checkpoint (``collection`` overrides the data path
    recorded in the config, e.g. when the run was started from another working directory)."""
    compat.apply()
    config_path = Path(config_path)
    if not config_path.is_file():
        raise AutoDecoderError(f"config not found: {config_path}")
    try:
        config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    except Exception as err:  # yaml/import errors of many types
        raise AutoDecoderError(f"cannot read {config_path}: {type(err).__name__}: {str(err)[:200]}") from None
    model_config = getattr(getattr(config, "pipeline", None), "model", None)
    if not isinstance(model_config, TriplaneLatentModelConfig):
        raise AutoDecoderError(f"{config_path} is not a triplane-latent run")
    dm = config.pipeline.datamanager
    root = Path(collection or dm.data or dm.dataparser.data)
    if not (root / "collection.json").is_file() and not root.is_absolute():
        root = config_path.parent / root
    try:
        read_collection(root)
    except CollectionError as err:
        raise AutoDecoderError(f"{err} (pass --collection)") from None
    names = instance_names(root, "train")
    max_scenes = getattr(dm.dataparser, "max_scenes", None)
    names = names[:max_scenes] if max_scenes is not None else names
    ckpt_path = _checkpoint(config_path, config.relative_model_dir)
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    state = {}
    for key, value in ckpt["pipeline"].items():
        key = key.replace("module.", "", 1) if key.startswith("module.") else key
        if key.startswith("_model."):
            state[key[len("_model.") :].replace("module.", "", 1)] = value
    b = SCENE_BOUND
    model = model_config.setup(
        scene_box=SceneBox(aabb=torch.tensor([[-b, -b, -b], [b, b, b]])),
        num_train_data=0,
        metadata={"num_scenes": len(names), "scene_names": names, "scene_shard": (0, 1)},
        device="cpu",
    )
    rows = state.get("latents.weight")
    if rows is None:
        raise AutoDecoderError(f"{ckpt_path} holds no latent table")
    if rows.shape[0] != model.latents.weight.shape[0]:
        shards = sorted(ckpt_path.parent.glob("latents_shard*.pt"))
        if not shards:
            raise AutoDecoderError(f"{ckpt_path}: {rows.shape[0]} latents for {len(names)} scenes and no shard files")
        merged = torch.zeros_like(model.latents.weight)
        for path in shards:
            shard = torch.load(path, map_location="cpu", weights_only=True)
            merged[shard["scenes"]] = torch.atanh(
                shard["latents"].reshape(len(shard["scenes"]), -1).clamp(-0.999999, 0.999999)
            )
        state["latents.weight"] = merged
    model.load_state_dict(state)
    model.eval().requires_grad_(False)
    return AutoDecoder(model, model.latents.all_latents().detach(), names, root, config_path, int(ckpt.get("step", 0)))
