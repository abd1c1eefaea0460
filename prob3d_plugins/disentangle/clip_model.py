"""CLIP for semantic editing (eqs 6.6-6.8), through open_clip, with weights from a local file only.

Nothing is downloaded. The weights come from ``--clip-weights FILE`` or the environment variable
``PROB3D_CLIP_WEIGHTS``: an open_clip checkpoint of the chosen architecture (e.g. ``open_clip_pytorch_model.bin``
of ``laion/CLIP-ViT-B-32-laion2B-s34B-b79K``, or OpenAI's ``ViT-B-32.pt``), copied from a machine with network
access. ``tiny-random`` builds a tiny randomly initialised CLIP for tests and smoke runs (its guidance is
meaningless).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Callable, Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from prob3d_plugins.common.errors import ConfigError, Prob3dError

CLIP_WEIGHTS_ENV = "PROB3D_CLIP_WEIGHTS"
"""Environment variable naming a local CLIP checkpoint."""
TINY = "tiny-random"
"""Architecture name of the tiny random test encoder."""
OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)


class ClipUnavailableError(Prob3dError, ImportError):
    """open_clip is not installed: CLIP is the optional extra ``prob3d[clip]``."""


def import_open_clip() -> ModuleType:
    """Import open_clip, or raise :class:`ClipUnavailableError` naming the extra that provides it."""
    try:
        import open_clip
    except ImportError as err:
        raise ClipUnavailableError(
            f"semantic editing needs CLIP (open_clip, not installed: {err}); install the extra: pip install 'prob3d[clip]'"
        ) from err
    return open_clip


class ClipWeightsMissing(Prob3dError, FileNotFoundError):
    """No local CLIP weights were given or found; the message says how to provide them."""


@dataclass
class ClipEncoder:
    """Image and text encoders of one CLIP model."""

    model: torch.nn.Module
    """The open_clip model (frozen, eval mode)."""
    tokenizer: Callable
    """Text -> token ids."""
    image_size: int
    """Square input size of the image encoder."""
    mean: tuple
    """Input normalisation mean."""
    std: tuple
    """Input normalisation std."""
    context_length: int = 77
    """Text context length."""

    def encode_image(self, images: Tensor) -> Tensor:
        """``[B, 3, H, W]`` images in [0, 1] -> unit embeddings (resized bilinearly, normalised as in CLIP)."""
        x = F.interpolate(images, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        mean = torch.tensor(self.mean, device=x.device, dtype=x.dtype)[None, :, None, None]
        std = torch.tensor(self.std, device=x.device, dtype=x.dtype)[None, :, None, None]
        return F.normalize(self.model.encode_image((x - mean) / std), dim=-1)

    def encode_text(self, prompts: list[str]) -> Tensor:
        """Prompts -> unit embeddings."""
        device = next(self.model.parameters()).device
        tokens = self.tokenizer(prompts, context_length=self.context_length).to(device)
        return F.normalize(self.model.encode_text(tokens), dim=-1)


def tiny_clip(seed: int = 0) -> ClipEncoder:
    """A tiny randomly initialised CLIP (16-d embeddings, 32 px images, one transformer layer each)."""
    open_clip = import_open_clip()

    torch.manual_seed(seed)
    model = open_clip.model.CLIP(
        embed_dim=16,
        vision_cfg={"image_size": 32, "layers": 1, "width": 32, "patch_size": 8, "head_width": 16},
        text_cfg={"context_length": 16, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
    )
    return _frozen(ClipEncoder(model, open_clip.get_tokenizer("ViT-B-32"), 32, OPENAI_MEAN, OPENAI_STD, 16))


def resolve_weights(weights: Optional[Path], model_name: str) -> Path:
    """The local checkpoint to load: ``weights``, else ``$PROB3D_CLIP_WEIGHTS``; raises :class:`ClipWeightsMissing`."""
    candidate = weights if weights is not None else os.environ.get(CLIP_WEIGHTS_ENV)
    how = (
        f"pass --clip-weights FILE or set {CLIP_WEIGHTS_ENV}=FILE, where FILE is an open_clip checkpoint of "
        f"{model_name} (e.g. open_clip_pytorch_model.bin from laion/CLIP-ViT-B-32-laion2B-s34B-b79K, downloaded on a "
        "machine with network access); nothing is downloaded here"
    )
    if candidate is None or str(candidate) == "":
        raise ClipWeightsMissing(f"no CLIP weights given: {how}")
    path = Path(candidate).expanduser()
    if not path.is_file():
        raise ClipWeightsMissing(f"CLIP weights {path} do not exist: {how}")
    return path


def load_clip(model_name: str = "ViT-B-32", weights: Optional[Path] = None, device: str = "cpu") -> ClipEncoder:
    """Load CLIP ``model_name`` (an open_clip architecture) from a local checkpoint, or ``tiny-random``."""
    if model_name == TINY:
        return _to(tiny_clip(), device)
    open_clip = import_open_clip()

    if model_name not in open_clip.list_models():
        raise ConfigError(
            f"unknown CLIP architecture {model_name!r}; open_clip knows e.g. ViT-B-32, ViT-B-16, ViT-L-14"
        )
    path = resolve_weights(weights, model_name)
    model = open_clip.create_model(model_name, pretrained=str(path), device=device)
    size = model.visual.image_size
    size = size[0] if isinstance(size, (tuple, list)) else int(size)
    mean = getattr(model.visual, "image_mean", None) or OPENAI_MEAN
    std = getattr(model.visual, "image_std", None) or OPENAI_STD
    return _frozen(ClipEncoder(model, open_clip.get_tokenizer(model_name), size, tuple(mean), tuple(std)))


def _frozen(enc: ClipEncoder) -> ClipEncoder:
    enc.model.eval()
    for p in enc.model.parameters():
        p.requires_grad_(False)
    return enc


def _to(enc: ClipEncoder, device: str) -> ClipEncoder:
    enc.model.to(device)
    return enc
