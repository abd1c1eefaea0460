"""The Nerfbusters pipeline: fine-tune a trained run (sec. 5.6, "post-processing"): nerfacto (the paper's base) or
K-Planes.

``--pipeline.init-checkpoint PATH`` (a ``step-*.ckpt`` of ``ns-train nerfacto`` for ``nerfbusters``, of ``ns-train
kplanes(-small)`` for ``nerfbusters-kplanes(-small)``, or its run folder / config.yml) loads that run's model weights
into the Nerfbusters model before training; the step, optimiser and scheduler start afresh (as the reference). A
checkpoint of another method, or of the base with other field settings, is a clear error. The pipeline also hands the model the training video's cameras for the visibility loss
(``training_video_mask`` of ``nerfbusters-data``; every training camera on other data parsers). ``ns-eval`` reports
the two-video protocol (:class:`~prob3d_plugins.protocol.pipeline.ProtocolPipeline`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Type

import torch
from nerfstudio.utils.rich_utils import CONSOLE

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.protocol.pipeline import ProtocolPipeline, ProtocolPipelineConfig
from prob3d_plugins.protocol.visibility import FrustumCameras

COMPATIBLE_METHODS = ("nerfacto", "nerfacto-big", "nerfacto-huge", "nerfbusters", "nerfbusters-small")
"""Methods whose checkpoints hold a nerfacto model (the default when the model names none)."""


class InitCheckpointError(Prob3dError, ValueError):
    """The fine-tuning checkpoint is missing or not a run of the model's base (one-line message)."""


def resolve_checkpoint(path: Path) -> Path:
    """A ``.ckpt`` file from a checkpoint, a ``nerfstudio_models`` folder, a run folder or its ``config.yml``."""
    path = Path(path)
    if path.name == "config.yml":
        path = path.parent
    if path.is_dir():
        folder = path / "nerfstudio_models" if (path / "nerfstudio_models").is_dir() else path
        ckpts = sorted(folder.glob("step-*.ckpt"))
        if not ckpts:
            raise InitCheckpointError(f"{path}: no step-*.ckpt checkpoint in it")
        return ckpts[-1]
    if not path.is_file():
        raise InitCheckpointError(f"{path}: checkpoint not found (train one with `ns-train nerfacto ...`)")
    return path


def checkpoint_method(ckpt: Path) -> Optional[str]:
    """The ``method_name`` in the run's ``config.yml`` next to ``nerfstudio_models/`` (None when absent)."""
    config = ckpt.parent.parent / "config.yml"
    if not config.is_file():
        return None
    match = re.search(r"^method_name: *(\S+)", config.read_text(), flags=re.MULTILINE)
    return match.group(1) if match else None


@dataclass
class NerfbustersPipelineConfig(ProtocolPipelineConfig):
    """Config of :class:`NerfbustersPipeline`."""

    _target: Type = field(default_factory=lambda: NerfbustersPipeline)
    """Target class to instantiate."""
    init_checkpoint: Optional[Path] = None
    """The run to fine-tune (checkpoint, run folder or config.yml; nerfacto for ``nerfbusters``, K-Planes for
    ``nerfbusters-kplanes``); None trains from scratch."""


class NerfbustersPipeline(ProtocolPipeline):
    """ProtocolPipeline + initialisation from the base run + the training cameras for the visibility loss."""

    config: NerfbustersPipelineConfig

    def __init__(
        self,
        config: NerfbustersPipelineConfig,
        device: str,
        test_mode: Literal["test", "val", "inference"] = "val",
        world_size: int = 1,
        local_rank: int = 0,
        grad_scaler=None,
    ) -> None:
        super().__init__(config, device, test_mode, world_size, local_rank, grad_scaler)
        dataset = self.datamanager.train_dataset
        if dataset is not None and hasattr(self.model, "set_training_cameras"):
            cameras = dataset.cameras
            mask = (dataset.metadata or {}).get("training_video_mask")
            if mask is not None:
                cameras = cameras[torch.tensor(mask, dtype=torch.bool)]
            self.model.set_training_cameras(FrustumCameras.from_cameras(cameras).to(self.device))
        if test_mode == "val" and config.init_checkpoint is not None:
            self.load_base(config.init_checkpoint)

    def load_base(self, path: Path) -> None:
        """Load the base run's model weights (its field and proposal networks must match ours)."""
        ckpt_path = resolve_checkpoint(path)
        method = checkpoint_method(ckpt_path)
        compatible = tuple(getattr(self.model, "compatible_methods", COMPATIBLE_METHODS))
        base = getattr(self.model, "base_name", "nerfacto")
        if method is not None and method not in compatible:
            raise InitCheckpointError(
                f"{ckpt_path}: a '{method}' checkpoint; this Nerfbusters model fine-tunes {base} runs "
                f"({', '.join(compatible)})"
            )
        loaded = torch.load(ckpt_path, map_location="cpu")
        if not isinstance(loaded, dict) or "pipeline" not in loaded:
            raise InitCheckpointError(f"{ckpt_path}: not a nerfstudio checkpoint")
        state = {k.removeprefix("module."): v for k, v in loaded["pipeline"].items()}
        own = self.state_dict()
        needed = [k for k in own if k.startswith("_model.field.") or k.startswith("_model.proposal_networks.")]
        missing = [k for k in needed if k not in state]
        if missing:
            raise InitCheckpointError(
                f"{ckpt_path}: not a {base} model (missing {len(missing)} field weights, e.g. {missing[0]})"
            )
        mismatched = [k for k in needed if tuple(state[k].shape) != tuple(own[k].shape)]
        if mismatched:
            k = mismatched[0]
            raise InitCheckpointError(
                f"{ckpt_path}: {base} with other field settings ({k}: {tuple(state[k].shape)} vs {tuple(own[k].shape)})"
            )
        usable = {k: v for k, v in state.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
        self.load_state_dict(usable, strict=False)
        CONSOLE.print(f"Nerfbusters: initialised from {ckpt_path} ({len(usable)} tensors)")
