"""``prob3d-train-latent-prior --load-config CONFIG``: train the DDPM prior p(Z) on the latents of a trained ``triplane-latent`` run.

``prob3d-train-latent-prior --load-config outputs/.../config.yml --output-dir runs/prior --steps 3000`` writes into
``--output-dir``:
``run.json`` (arguments, step, loss), ``latest.pt`` (model + optimizer + step, every ``--checkpoint-every`` steps,
atomically), ``final/`` (the trained prior in diffusers' format: ``unet/`` + ``scheduler/`` +
``prob3d_latent_prior.json``), ``samples.png`` (``--num-samples`` unconditional samples rendered by the auto-decoder at ``--num-views`` cameras of the collection: one row per sample) and ``samples.pt`` (their latents).
``--resume`` continues from ``latest.pt``. The prior's latent shape and per-channel normalisation come from the run.

Several processes: ``torchrun --nproc-per-node K -m prob3d_plugins.scripts.train_latent_prior --load-config CONFIG ...``
(``WORLD_SIZE > 1``): DistributedDataParallel (NCCL on CUDA, Gloo on CPU); each rank draws its own batch of latents
seeded from ``(seed, rank, step)``; rank 0 alone writes files. The batch size is per process.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence

import numpy as np
import torch
import tyro
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from prob3d_plugins.common.files import CheckpointError, atomic_save, save_png
from prob3d_plugins.scripts.cli import CLIError, check_load_config, entrypoint_for, run_tool
from prob3d_plugins.triplane.autodecoder import AutoDecoder, load_autodecoder
from prob3d_plugins.triplane.dataparser import load_instance_views
from prob3d_plugins.triplane.latent_prior import (
    LatentPrior,
    config_to_dict,
    fit_normalisation,
    prior_preset,
    read_weights,
)
from prob3d_plugins.triplane.model import render_latent

TOOL = "prob3d-train-latent-prior"
LATEST, FINAL, RUN_FILE = "latest.pt", "final", "run.json"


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


def state_hash(module: torch.nn.Module) -> str:
    """SHA-256 of a module's state."""
    h = hashlib.sha256()
    for key, value in sorted(module.state_dict().items()):
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _step_seed(seed: int, rank: int, step: int) -> int:
    return int(np.random.SeedSequence([seed, rank, step, 0x1A7E]).generate_state(1, dtype=np.uint64)[0] >> 1)


def _check(args: TrainLatentPrior) -> None:
    for name in ("steps", "batch_size", "checkpoint_every", "sample_steps", "num_views"):
        if getattr(args, name) < 1:
            raise CLIError(f"--{name.replace('_', '-')} must be at least 1")
    if args.lr <= 0:
        raise CLIError("--lr must be positive")
    if args.num_samples < 0 or args.seed < 0:
        raise CLIError("--num-samples and --seed must be >= 0")


def _prepare_out(args: TrainLatentPrior) -> bool:
    """True when resuming."""
    out = args.output_dir
    if out.exists() and not out.is_dir():
        raise CLIError(f"--output-dir {out} exists and is not a folder")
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
    raise CLIError(f"{out} is not empty; pass --resume to continue or --overwrite to start over")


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


def train(args: TrainLatentPrior) -> dict:
    """Train; returns the run record (rank 0) or {}."""
    import torch.distributed as dist

    _check(args)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0")) if world > 1 else 0
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(args.device or (f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"))
    if args.threads:
        torch.set_num_threads(args.threads)
    ad = load_autodecoder(check_load_config(args.load_config), args.collection)
    resuming = _prepare_out(args) if rank == 0 else (args.resume and (args.output_dir / LATEST).is_file())
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    latents = ad.latents.to(device)
    shape = tuple(latents.shape[1:])
    torch.manual_seed(args.seed)
    config = fit_normalisation(prior_preset(args.model, shape), ad.latents)
    config.prediction_type = args.prediction_type
    prior = LatentPrior(config).to(device)
    optimizer = torch.optim.Adam(prior.parameters(), lr=args.lr)
    step = 0
    if resuming:
        state = read_weights(args.output_dir / LATEST)
        if state["config"] != config_to_dict(config):
            raise CheckpointError(f"{args.output_dir / LATEST} was written for another prior or other latents")
        prior.load_state_dict(state["state_dict"])
        optimizer.load_state_dict(state["optimizer"])
        step = int(state["meta"]["step"])
    net: torch.nn.Module = prior
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(prior, device_ids=[device.index] if device.type == "cuda" else None)
    record = {
        "tool": TOOL,
        "config": str(args.load_config),
        "model": args.model,
        "latent_shape": list(shape),
        "num_latents": len(latents),
        "world_size": world,
        "batch_size": args.batch_size,
        "lr": args.lr,
    }
    if rank == 0:
        args.output_dir.mkdir(parents=True, exist_ok=True)
    loss_value = float("nan")
    with Progress(
        TextColumn("[bold]prior"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.description}"),
        TimeRemainingColumn(),
        disable=not (args.progress and rank == 0),
    ) as bar:
        task = bar.add_task("", total=args.steps, completed=step)
        while step < args.steps:
            gen = torch.Generator().manual_seed(_step_seed(args.seed, rank, step))
            batch = latents[torch.randint(0, len(latents), (args.batch_size,), generator=gen).to(device)]
            prior.train()
            loss = prior.training_loss(batch, generator=gen, net=net)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            loss_value = float(loss.detach())
            bar.update(task, advance=1, description=f"loss {loss_value:.4f}")
            if rank == 0 and (step % args.checkpoint_every == 0 or step == args.steps):
                meta = {"step": step, "loss": loss_value}
                atomic_save({**prior.weights(meta), "optimizer": optimizer.state_dict()}, args.output_dir / LATEST)
    if rank == 0:
        record.update(step=step, loss=loss_value)
        prior.save(args.output_dir / FINAL, {"step": step, "loss": loss_value, "autodecoder": str(args.load_config)})
        if args.num_samples:
            prior.eval()
            gen = torch.Generator().manual_seed(args.seed)
            samples = prior.sample(args.num_samples, steps=args.sample_steps, generator=gen).cpu()
            torch.save(samples, args.output_dir / "samples.pt")
            save_png(args.output_dir / "samples.png", render_samples(ad, samples, args.num_views))
        (args.output_dir / RUN_FILE).write_text(json.dumps(record, indent=2))
    if args.write_state_hash:
        args.output_dir.mkdir(parents=True, exist_ok=True)
        (args.output_dir / f"state_hash_rank{rank}.txt").write_text(state_hash(prior) + "\n")
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return record if rank == 0 else {}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments and train; returns the exit status (2 on bad input)."""
    args = tyro.cli(TrainLatentPrior, args=argv, prog=TOOL, description=__doc__)

    def work() -> None:
        record = train(args)
        if record:
            print(
                f"{args.output_dir}: step {record['step']}, loss {record['loss']:.4f} on {record['num_latents']} latents "
                f"of shape {tuple(record['latent_shape'])}"
            )

    return run_tool(TOOL, work)


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
