"""Training the latent prior p(Z) on the latents of a trained ``triplane-latent`` run (what
``prob3d-train-latent-prior`` runs).

The loop is the one both priors share (:class:`~prob3d_plugins.common.prior_trainer.PriorTrainer`); this module
supplies the latent prior's data (each step a batch of the auto-decoder's latents drawn with replacement from the
step's seed), its network (the run's latent shape and per-channel normalisation), its run folder (``run.json``,
``latest.pt``, ``final/``) and the rendered unconditional samples (``samples.png``, ``samples.pt``).
"""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.files import atomic_save, atomic_write_json, save_png
from prob3d_plugins.common.prior_trainer import (
    LATEST,
    PriorTrainer,
    distributed_env,
    finish_distributed,
    init_distributed,
)
from prob3d_plugins.triplane.autodecoder import AutoDecoder, load_autodecoder
from prob3d_plugins.triplane.dataparser import load_instance_views
from prob3d_plugins.triplane.latent_prior import LatentPrior, fit_normalisation, prior_preset
from prob3d_plugins.triplane.model import render_latent

__all__ = ["FINAL", "LATEST", "RUN_FILE", "TOOL", "TrainLatentPrior", "render_samples", "train"]

TOOL = "prob3d-train-latent-prior"
"""The command (``run.json``'s ``tool``)."""
FINAL, RUN_FILE = "final", "run.json"
SEED_SALT = 0x1A7E
"""Fourth word of the per-step seeds of the latent prior's runs."""


@dataclass
class TrainLatentPrior:
    """Train the latent diffusion prior on the latents of a triplane-latent run."""

    load_config: Path
    """``config.yml`` of the trained triplane-latent run."""
    output_dir: Path = Path("runs/latent_prior")
    """Output folder."""
    steps: int = 3000
    """Optimiser steps (a resumed run continues up to this)."""
    batch_size: int = 32
    """Latents per step and process (drawn with replacement)."""
    lr: float = 2e-4
    """Adam learning rate."""
    model: Literal["tiny", "small", "base"] = "small"
    """U-Net preset (``tiny`` for tests, ``small`` for CPU, ``base`` for GPU)."""
    prediction_type: Literal["v_prediction", "epsilon"] = "v_prediction"
    """v- (SSDNeRF) or epsilon-prediction."""
    collection: Optional[Path] = None
    """Collection folder (default: the one recorded in the run's config)."""
    resume: bool = False
    """Continue from ``--output-dir``/latest.pt."""
    overwrite: bool = False
    """Start over in an ``--output-dir`` that holds files."""
    checkpoint_every: int = 500
    """Write ``latest.pt`` every this many steps (and at the end)."""
    num_samples: int = 4
    """Unconditional samples rendered to ``samples.png`` at the end (0: none)."""
    num_views: int = 3
    """Cameras per rendered sample (evaluation views of the first training instance)."""
    sample_steps: int = 50
    """DDIM steps of the rendered samples."""
    seed: int = 0
    """Seed of the weights, the batches and the samples."""
    device: Optional[str] = None
    """Torch device (default: CUDA if available, else cpu)."""
    threads: Optional[int] = None
    """torch CPU threads."""
    progress: bool = True
    """Show a progress bar."""
    write_state_hash: bool = False
    """Diagnostics: every rank writes ``state_hash_rank{r}.txt`` (SHA-256 of its weights) at the end."""


def _check(args: TrainLatentPrior) -> None:
    for name in ("steps", "batch_size", "checkpoint_every", "sample_steps", "num_views"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be at least 1")
    if args.lr <= 0:
        raise ConfigError("--lr must be positive")
    if args.num_samples < 0 or args.seed < 0:
        raise ConfigError("--num-samples and --seed must be >= 0")


def _prepare_out(args: TrainLatentPrior) -> bool:
    """True when resuming."""
    out = args.output_dir
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--output-dir {out} exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        return False
    if args.resume and (out / LATEST).is_file():
        return True
    if args.overwrite:
        for name in (LATEST, RUN_FILE, "samples.png", "samples.pt"):
            (out / name).unlink(missing_ok=True)
        if (out / FINAL).is_dir():
            shutil.rmtree(out / FINAL)
        return False
    raise ConfigError(f"{out} is not empty; pass --resume to continue or --overwrite to start over")


def render_samples(ad: AutoDecoder, latents: torch.Tensor, num_views: int) -> np.ndarray:
    """One row per latent, ``num_views`` evaluation views of the first training instance: ``[n*H, V*W, 3]``."""
    views = load_instance_views(ad.collection, ad.scene_names[0], "test")
    cams = views.cameras[: min(num_views, len(views.cameras))]
    rows = []
    with torch.no_grad():
        for z in latents:
            row = [
                render_latent(ad.model.field, z, cams.generate_rays(camera_indices=i))["rgb"] for i in range(len(cams))
            ]
            rows.append(torch.cat(row, dim=1))
    return torch.cat(rows, dim=0).clamp(0, 1).numpy()


def train(args: TrainLatentPrior, device: torch.device, load_config: Optional[Path] = None) -> dict:
    """Train on ``device`` (this process's, under ``torchrun``) from the run ``load_config`` (default
    ``args.load_config``, a checked ``config.yml``); returns the run record (rank 0) or {}."""
    _check(args)
    env = distributed_env()
    if args.threads:
        torch.set_num_threads(args.threads)
    ad = load_autodecoder(load_config or args.load_config, args.collection)
    resuming = _prepare_out(args) if env.rank == 0 else (args.resume and (args.output_dir / LATEST).is_file())
    init_distributed(env, device)
    latents = ad.latents.to(device)
    shape = tuple(latents.shape[1:])
    torch.manual_seed(args.seed)
    config = fit_normalisation(prior_preset(args.model, shape), ad.latents)
    config = dataclasses.replace(config, prediction_type=args.prediction_type)
    prior = LatentPrior(config)

    def loss(step: int, seed: int, net: torch.nn.Module) -> torch.Tensor:
        gen = torch.Generator().manual_seed(seed)
        batch = latents[torch.randint(0, len(latents), (args.batch_size,), generator=gen).to(device)]
        return prior.training_loss(batch, generator=gen, net=net)

    trainer = PriorTrainer(
        prior,
        loss=loss,
        output_dir=args.output_dir,
        steps=args.steps,
        lr=args.lr,
        seed=args.seed,
        seed_salt=SEED_SALT,
        checkpoint_every=args.checkpoint_every,
        device=device,
        env=env,
        progress=args.progress,
        label="prior",
    )
    if resuming:
        trainer.resume(mismatch="another prior or other latents")
    record = {
        "tool": TOOL,
        "config": str(args.load_config),
        "model": args.model,
        "latent_shape": list(shape),
        "num_latents": len(latents),
        "world_size": env.world,
        "batch_size": args.batch_size,
        "lr": args.lr,
    }
    if env.rank == 0:
        args.output_dir.mkdir(parents=True, exist_ok=True)
    result = trainer.run()
    if env.rank == 0:
        record.update(step=result.step, loss=result.loss)
        meta = {"step": result.step, "loss": result.loss, "autodecoder": str(args.load_config)}
        prior.save(args.output_dir / FINAL, meta)
        if args.num_samples:
            prior.eval()
            gen = torch.Generator().manual_seed(args.seed)
            samples = prior.sample(args.num_samples, steps=args.sample_steps, generator=gen).cpu()
            atomic_save(samples, args.output_dir / "samples.pt")
            save_png(args.output_dir / "samples.png", render_samples(ad, samples, args.num_views))
        atomic_write_json(args.output_dir / RUN_FILE, record)
    if args.write_state_hash:
        trainer.write_state_hash()
    finish_distributed(env)
    return record if env.rank == 0 else {}
