"""A small 3D U-Net for epsilon prediction on occupancy cubes (Nerfbusters' local prior, thesis sec. 5.6), as a
diffusers model (``ModelMixin`` + ``ConfigMixin``: ``save_pretrained`` / ``from_pretrained``, safetensors).

Layout (our own implementation of the architecture described in ``../shared/ANCHORS.md``):

- timestep ``t`` -> sinusoidal embedding (``base_channels`` wide, [cos, sin]) -> Linear, SiLU, Linear
  (``4 * base_channels``); optionally the cube scale gets its own sinusoid + MLP, added to it;
- ``conv_in`` (3^3), then per level ``num_res_blocks`` ResBlocks (GroupNorm, SiLU, conv3d, + Linear(SiLU(emb)),
  GroupNorm, SiLU, dropout, zero-initialised conv3d, 1x1 skip conv when the width changes) and a strided-conv
  downsample between levels; single-head self-attention after the ResBlocks of the levels whose spatial size is in
  ``attention_resolutions`` (8^3 by default);
- middle: ResBlock, attention, ResBlock;
- decoder: per level ``num_res_blocks + 1`` ResBlocks on [features, skip] (plus attention at the same sizes),
  nearest-neighbour upsampling followed by a 3^3 conv between levels;
- GroupNorm, SiLU, zero-initialised 3^3 output conv (so an untrained model predicts eps = 0).

Presets: ``paper`` (base 32, multipliers (1, 2, 4), 1 ResBlock per level, attention at 8^3, scale conditioning:
about 7.2 M parameters like the released model) and ``small`` (base 16, multipliers (1, 2, 2): about 0.7 M
parameters, trainable on a CPU); ``tiny`` (base 4) exists for tests and smoke runs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Optional, Tuple, Type, Union

import torch
import torch.nn.functional as F
from diffusers import ConfigMixin, ModelMixin
from diffusers.configuration_utils import register_to_config
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor, nn

from prob3d_plugins.common.errors import ConfigError


@dataclass
class UNet3DConfig(InstantiateConfig):
    """Configuration of :class:`UNet3D` (defaults: the ``small`` preset)."""

    _target: Type = field(default_factory=lambda: UNet3D)
    """Target class to instantiate."""
    resolution: int = 32
    """Cube side in voxels (a multiple of ``2 ** (len(channel_mults) - 1)``)."""
    in_channels: int = 1
    """Channels of the cube (1: occupancy in {-1, 1})."""
    base_channels: int = 16
    """Width of the first level; also the width of the sinusoidal time embedding (its MLP is 4x wider)."""
    channel_mults: Tuple[int, ...] = (1, 2, 2)
    """Width multiplier per level; the spatial size halves between levels."""
    num_res_blocks: int = 1
    """ResBlocks per level in the encoder (the decoder has one more per level)."""
    attention_resolutions: Tuple[int, ...] = (8,)
    """Spatial sizes (voxels per side) at which single-head self-attention follows the ResBlocks."""
    dropout: float = 0.0
    """Dropout inside the ResBlocks."""
    norm_groups: int = 32
    """GroupNorm groups (reduced to the largest divisor of a layer's width when it does not divide it)."""
    condition_on_scale: bool = False
    """Add an embedding of the cube scale (side as a fraction of the scene extent) to the time embedding."""
    scale_embedding_factor: float = 1000.0
    """The scale is multiplied by this before its sinusoidal embedding (so 1-10 % map to 10-100, like timesteps).
    The released model embeds the raw scale with max_period=1, which makes every frequency 1; we do not copy that."""

    def setup(self, **kwargs) -> UNet3D:
        """The network, built from this config's fields (``kwargs`` override them)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "_target"}
        return self._target(**{**fields, **kwargs})


PRESETS = ("tiny", "small", "paper")
"""Names accepted by :func:`unet_preset`."""


def unet_preset(name: str) -> UNet3DConfig:
    """U-Net configuration: ``small`` (CPU, ~0.7 M parameters), ``paper`` (~7.2 M) or ``tiny`` (tests, ~0.1 M)."""
    if name == "tiny":
        return UNet3DConfig(base_channels=4, channel_mults=(1, 2, 4))
    if name == "small":
        return UNet3DConfig()
    if name == "paper":
        return UNet3DConfig(base_channels=32, channel_mults=(1, 2, 4), condition_on_scale=True)
    raise ConfigError(f"unknown U-Net preset {name!r}; choose one of {', '.join(PRESETS)}")


def timestep_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding ``[cos(t f_k), sin(t f_k)]`` with ``f_k = max_period^(-k / (dim/2))``; shape (N, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


def _groups(channels: int, wanted: int) -> int:
    return math.gcd(channels, wanted)


def _zero(module: nn.Module) -> nn.Module:
    for p in module.parameters():
        nn.init.zeros_(p)
    return module


class ResBlock(nn.Module):
    """GroupNorm-SiLU-conv, plus the projected embedding, GroupNorm-SiLU-dropout-zero conv, residual."""

    def __init__(self, in_ch: int, out_ch: int, emb_ch: int, groups: int, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.GroupNorm(_groups(in_ch, groups), in_ch)
        self.conv1 = nn.Conv3d(in_ch, out_ch, 3, padding=1)
        self.emb = nn.Linear(emb_ch, out_ch)
        self.norm2 = nn.GroupNorm(_groups(out_ch, groups), out_ch)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = _zero(nn.Conv3d(out_ch, out_ch, 3, padding=1))
        self.skip = nn.Identity() if in_ch == out_ch else nn.Conv3d(in_ch, out_ch, 1)

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + self.emb(F.silu(emb))[:, :, None, None, None]
        h = self.conv2(self.dropout(F.silu(self.norm2(h))))
        return self.skip(x) + h


class SelfAttention3D(nn.Module):
    """Single-head self-attention over all voxels of a feature volume, with a zero-initialised output projection."""

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(_groups(channels, groups), channels)
        self.qkv = nn.Conv1d(channels, 3 * channels, 1)
        self.proj = _zero(nn.Conv1d(channels, channels, 1))

    def forward(self, x: Tensor) -> Tensor:
        n, c = x.shape[:2]
        h = self.qkv(self.norm(x).reshape(n, c, -1))  # (N, 3C, L)
        q, k, v = h.transpose(1, 2).unsqueeze(1).chunk(3, dim=-1)  # (N, 1, L, C) each
        out = F.scaled_dot_product_attention(q, k, v).squeeze(1).transpose(1, 2)  # (N, C, L)
        return x + self.proj(out).reshape(x.shape)


class Downsample(nn.Module):
    """Strided 3^3 convolution halving the spatial size."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(channels, channels, 3, stride=2, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class Upsample(nn.Module):
    """Nearest-neighbour upsampling by 2 followed by a 3^3 convolution."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(F.interpolate(x, scale_factor=2, mode="nearest"))


class _Stage(nn.Module):
    """ResBlock, optional attention, optional resampling: one entry of the encoder or decoder."""

    def __init__(self, res: ResBlock, attn: Optional[nn.Module] = None, resample: Optional[nn.Module] = None) -> None:
        super().__init__()
        self.res = res
        self.attn = attn if attn is not None else nn.Identity()
        self.resample = resample if resample is not None else nn.Identity()

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        return self.resample(self.attn(self.res(x, emb)))


class UNet3D(ModelMixin, ConfigMixin):
    """3D U-Net predicting the noise of a noised cube ``x_t`` (N, C, R, R, R) at timesteps ``t`` (N,).

    A diffusers model: the constructor's arguments (the fields of :class:`UNet3DConfig`) are its ``config``, so
    ``save_pretrained(folder)`` writes ``config.json`` + ``diffusion_pytorch_model.safetensors`` and
    ``UNet3D.from_pretrained(folder)`` rebuilds it (no pickle involved).
    """

    @register_to_config
    def __init__(
        self,
        resolution: int = 32,
        in_channels: int = 1,
        base_channels: int = 16,
        channel_mults: Tuple[int, ...] = (1, 2, 2),
        num_res_blocks: int = 1,
        attention_resolutions: Tuple[int, ...] = (8,),
        dropout: float = 0.0,
        norm_groups: int = 32,
        condition_on_scale: bool = False,
        scale_embedding_factor: float = 1000.0,
    ) -> None:
        super().__init__()
        channel_mults, attention_resolutions = tuple(channel_mults), tuple(attention_resolutions)
        levels = len(channel_mults)
        if resolution % (2 ** (levels - 1)):
            raise ConfigError(f"resolution {resolution} is not divisible by 2^{levels - 1}")
        base, groups, drop = base_channels, norm_groups, dropout
        emb_ch = 4 * base
        self.time_mlp = nn.Sequential(nn.Linear(base, emb_ch), nn.SiLU(), nn.Linear(emb_ch, emb_ch))
        self.scale_mlp = (
            nn.Sequential(nn.Linear(base, emb_ch), nn.SiLU(), nn.Linear(emb_ch, emb_ch)) if condition_on_scale else None
        )
        self.conv_in = nn.Conv3d(in_channels, base, 3, padding=1)

        skip_channels = [base]
        ch, size = base, resolution
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        for level, mult in enumerate(channel_mults):
            for _ in range(num_res_blocks):
                attn = SelfAttention3D(mult * base, groups) if size in attention_resolutions else None
                self.down.append(_Stage(ResBlock(ch, mult * base, emb_ch, groups, drop), attn))
                ch = mult * base
                skip_channels.append(ch)
            if level < levels - 1:
                self.downsample.append(Downsample(ch))
                skip_channels.append(ch)
                size //= 2
        self.mid1 = ResBlock(ch, ch, emb_ch, groups, drop)
        self.mid_attn = SelfAttention3D(ch, groups)
        self.mid2 = ResBlock(ch, ch, emb_ch, groups, drop)

        self.up = nn.ModuleList()
        for level, mult in reversed(list(enumerate(channel_mults))):
            for i in range(num_res_blocks + 1):
                attn = SelfAttention3D(mult * base, groups) if size in attention_resolutions else None
                upsample = Upsample(mult * base) if level > 0 and i == num_res_blocks else None
                self.up.append(
                    _Stage(ResBlock(ch + skip_channels.pop(), mult * base, emb_ch, groups, drop), attn, upsample)
                )
                ch = mult * base
            size *= 2
        self.norm_out = nn.GroupNorm(_groups(ch, groups), ch)
        self.conv_out = _zero(nn.Conv3d(ch, in_channels, 3, padding=1))

    def embed(self, t: Tensor, scale: Optional[Tensor] = None) -> Tensor:
        """Time (and scale) embedding, (N, 4 * base_channels)."""
        emb = self.time_mlp(timestep_embedding(t, self.config.base_channels))
        if self.scale_mlp is not None:
            if scale is None:
                raise ValueError(
                    "this prior is conditioned on the cube scale; pass scale (N,) in fractions of the scene"
                )
            s = torch.as_tensor(scale, dtype=torch.float32, device=t.device).reshape(-1).expand(t.shape[0])
            emb = emb + self.scale_mlp(
                timestep_embedding(s * self.config.scale_embedding_factor, self.config.base_channels)
            )
        return emb

    def forward(self, x: Tensor, t: Union[Tensor, int], scale: Optional[Tensor] = None) -> Tensor:
        """Predicted noise, same shape as ``x``; ``t`` is a scalar or (N,) timesteps, ``scale`` (N,) or a scalar."""
        t = torch.as_tensor(t, device=x.device).reshape(-1).expand(x.shape[0])
        emb = self.embed(t, scale)
        h = self.conv_in(x)
        skips = [h]
        stages = iter(self.down)
        for level in range(len(self.config.channel_mults)):
            for _ in range(self.config.num_res_blocks):
                h = next(stages)(h, emb)
                skips.append(h)
            if level < len(self.downsample):
                h = self.downsample[level](h)
                skips.append(h)
        h = self.mid2(self.mid_attn(self.mid1(h, emb)), emb)
        for stage in self.up:
            h = stage(torch.cat([h, skips.pop()], dim=1), emb)
        return self.conv_out(F.silu(self.norm_out(h)))


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
