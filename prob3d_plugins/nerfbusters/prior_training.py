"""Training, validating and sampling the cube prior (what ``prob3d-train-cube-prior`` runs).

The loop is the one both priors share (:class:`~prob3d_plugins.common.prior_trainer.PriorTrainer`); this module
supplies the cube prior's data (a :class:`~prob3d_plugins.nerfbusters.cube_data.CubeStream` of occupancy cubes cut
from meshes, indexed by step), its validation (:func:`validate`: noise a fixed set of cubes to each
``--eval-timesteps`` value, predict x0 in one step, threshold at 0 and compare with the clean cubes by voxel IoU and
F1; the same scores of the thresholded noisy input are logged as ``*_input``), its run folder (``run.json``,
``latest.pt``, ``final/``, ``tb/``) and the sampling mode (slice images and marching-cubes meshes).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence, Tuple

import numpy as np
import torch

from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.common.files import atomic_write_json, save_png
from prob3d_plugins.common.prior_trainer import (
    LATEST,
    PriorTrainer,
    TrainResult,
    distributed_env,
    finish_distributed,
    init_distributed,
    state_hash,
)
from prob3d_plugins.nerfbusters.cube_data import CubeDataConfig, CubeStream, evaluation_cubes
from prob3d_plugins.nerfbusters.cube_data import occupancy_slices as _slices
from prob3d_plugins.nerfbusters.cube_prior import CubePrior, prior_preset

__all__ = [
    "FINAL",
    "LATEST",
    "RUN_FILE",
    "TB_DIR",
    "TOOL",
    "TrainCubePrior",
    "cube_mesh",
    "prepare_out",
    "sample",
    "state_hash",
    "train",
    "validate",
    "voxel_scores",
]

TOOL = "prob3d-train-cube-prior"
"""The command whose runs :func:`prepare_out` recognises (``run.json``'s ``tool``)."""
RUN_FILE = "run.json"
FINAL = "final"
TB_DIR = "tb"
SEED_SALT = 0x7EA1
"""Fourth word of the per-step seeds of the cube prior's runs."""


@dataclass
class TrainCubePrior:
    """Train (or, with ``--sample N``, sample from) the cube diffusion prior."""

    output_dir: Path
    """Run folder (training) or output folder (sampling)."""
    steps: int = 20000
    """Total optimiser steps (a resumed run continues up to this)."""
    batch_size: int = 32
    """Cubes per step and process."""
    lr: float = 1e-4
    """Adam learning rate (the released model: 1e-4)."""
    model: Literal["small", "paper", "tiny"] = "small"
    """U-Net preset: ``small`` (~0.7 M parameters, CPU), ``paper`` (~7.2 M, as the released model) or ``tiny``
    (~0.1 M, for tests and smoke runs)."""
    mesh_dir: Optional[Path] = None
    """Extra folder of meshes (.obj/.ply/.off/.stl, searched recursively) added to the built-in sources."""
    max_minutes: Optional[float] = None
    """Also stop (validate, checkpoint, write ``final/``) after this much training time in this invocation."""
    resume: bool = False
    """Continue the run in ``--output-dir`` from its ``latest.pt``."""
    init_weights: Optional[Path] = None
    """Start a new run from a saved prior's weights (a ``final/`` folder such as the shipped ``data/cube_prior``, or a
    weights file) and its step, with a fresh optimiser: a prior whose ``latest.pt`` is gone goes on with the cubes
    it has not seen (the data stream is indexed by step). Its U-Net must be the ``--model`` preset."""
    overwrite: bool = False
    """Start over in an ``--output-dir`` that holds a previous run (its checkpoints and logs are deleted) or other files."""
    checkpoint_every: int = 500
    """Write ``latest.pt`` every this many steps (and at the end)."""
    eval_every: int = 500
    """Validate every this many steps (and at the end)."""
    eval_cubes: int = 64
    """Size of the fixed validation set."""
    eval_seed: int = 1234
    """Seed of the validation set and of its noise."""
    eval_timesteps: Tuple[int, ...] = (50, 200)
    """Noise levels t of the one-step denoising validation."""
    eval_samples: int = 4
    """Unconditional samples logged to TensorBoard at each validation (0: none)."""
    log_every: int = 10
    """Log the training loss every this many steps."""
    seed: int = 0
    """Seed of the initial weights, the data streams and the noise."""
    device: Optional[str] = None
    """Torch device (default: this process's CUDA device if there is one, else cpu)."""
    num_workers: int = 0
    """DataLoader worker processes cutting cubes (0: in the training process)."""
    threads: Optional[int] = None
    """torch CPU threads (default: torch's choice)."""
    sample: int = 0
    """Sampling mode: write this many unconditional samples instead of training."""
    checkpoint: Optional[Path] = None
    """Sampling mode: weights file (default: ``final/``, else ``latest.pt``, in ``--output-dir``)."""
    sample_steps: int = 50
    """Sampling mode: reverse-diffusion steps."""
    sampler: Literal["ddim", "ddpm"] = "ddim"
    """Sampling mode: DDIM (deterministic) or ancestral DDPM."""
    sample_scale: float = 0.05
    """Sampling mode: cube scale for priors conditioned on it."""
    progress: bool = True
    """Show a progress bar."""
    convert: Optional[Path] = None
    """Conversion mode: write this single-file prior of an earlier version as a diffusers-format folder ``--output-dir``."""
    write_state_hash: bool = False
    """Diagnostics: at the end every rank writes ``state_hash_rank{r}.txt`` (SHA-256 of its weights)."""


# ----------------------------------------------------------------------------------------------------------------
# validation


def voxel_scores(pred: torch.Tensor, target: torch.Tensor) -> Tuple[float, float]:
    """Voxel IoU and F1 of boolean occupancies, pooled over all voxels (1.0 when both are empty)."""
    tp = float((pred & target).sum())
    fp = float((pred & ~target).sum())
    fn = float((~pred & target).sum())
    denom = tp + fp + fn
    return (tp / denom, 2 * tp / (2 * tp + fp + fn)) if denom else (1.0, 1.0)


@torch.no_grad()
def validate(
    prior: CubePrior, cubes: torch.Tensor, scales: torch.Tensor, timesteps: Sequence[int], seed: int, chunk: int = 16
) -> Tuple[dict, dict]:
    """One-step denoising scores per timestep, and the denoised cubes per timestep (for images)."""
    device = prior.alphas_cumprod.device
    gen = torch.Generator().manual_seed(seed)
    conditioned = prior.config.unet.condition_on_scale
    metrics, denoised = {}, {}
    target = cubes > 0
    for t in timesteps:
        noise = torch.randn(cubes.shape, generator=gen)
        x_t = prior.add_noise(cubes, noise, torch.full((len(cubes),), int(t)))
        outs = []
        for i in range(0, len(cubes), chunk):
            s = scales[i : i + chunk].to(device) if conditioned else None
            outs.append(prior.single_step_denoise(x_t[i : i + chunk].to(device), int(t), s).cpu())
        x0 = torch.cat(outs)
        metrics[f"iou_t{t}"], metrics[f"f1_t{t}"] = voxel_scores(x0 > 0, target)
        metrics[f"iou_t{t}_input"], metrics[f"f1_t{t}_input"] = voxel_scores(x_t > 0, target)
        denoised[t] = x0
    return metrics, denoised


def cube_mesh(cube: np.ndarray):
    """Marching-cubes surface (level 0) of a cube in [-1, 1] as a trimesh in cube units [-0.5, 0.5]^3, or None."""
    import trimesh
    from skimage.measure import marching_cubes

    vol = np.pad(np.asarray(cube, dtype=np.float32), 1, constant_values=-1.0)
    if vol.max() <= 0:
        return None
    verts, faces, normals, _ = marching_cubes(vol, level=0.0)
    res = cube.shape[-1]
    verts = (verts - 1 + 0.5) / res - 0.5
    return trimesh.Trimesh(verts, faces[:, ::-1], vertex_normals=normals, process=False)  # outward-facing


def _log_validation(prior: CubePrior, eval_set, args: TrainCubePrior, writer, step: int) -> dict:
    prior.eval()
    cubes, scales = eval_set
    metrics, denoised = validate(prior, cubes, scales, args.eval_timesteps, args.eval_seed)
    for key, value in metrics.items():
        writer.add_scalar(f"val/{key}", value, step)
    shown = cubes[:4]
    for t, x0 in denoised.items():
        image = np.concatenate([_slices(shown), _slices(x0[:4])], axis=0)
        writer.add_image(f"val/clean_vs_denoised_t{t}", image[None], step, dataformats="CHW")
    if args.eval_samples:
        scale = torch.full((args.eval_samples,), 0.05) if prior.config.unet.condition_on_scale else None
        samples = prior.sample(args.eval_samples, steps=20, scale=scale, generator=torch.Generator().manual_seed(0))
        writer.add_image("val/samples", _slices(samples)[None], step, dataformats="CHW")
    writer.flush()
    return metrics


# ----------------------------------------------------------------------------------------------------------------
# the run folder


def _read_run(out: Path) -> Optional[dict]:
    path = out / RUN_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) and data.get("tool") == TOOL else None


def prepare_out(args: TrainCubePrior) -> Optional[dict]:
    """Check ``--output-dir``; returns the previous run record when resuming, else None (a fresh start)."""
    out = args.output_dir
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--output-dir {out} exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        return None
    run = _read_run(out)
    if run is None:
        if args.overwrite:
            return None
        raise ConfigError(f"{out} is not empty and holds no {TOOL} run; choose another --output-dir (or --overwrite)")
    if args.resume:
        if run.get("model") != args.model:
            raise ConfigError(
                f"{out} holds a --model {run.get('model')} run; resume it with --model {run.get('model')}"
            )
        return run if (out / LATEST).is_file() else None
    if args.overwrite:
        return None
    raise ConfigError(
        f"{out} holds a previous run (step {run.get('step', 0)}); pass --resume to continue or --overwrite"
    )


def _clear_run(out: Path) -> None:
    for name in (LATEST, RUN_FILE):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / FINAL, ignore_errors=True)
    shutil.rmtree(out / TB_DIR, ignore_errors=True)
    for stale in out.glob("state_hash_rank*.txt"):
        stale.unlink()


def _write_run(out: Path, record: dict) -> None:
    atomic_write_json(out / RUN_FILE, record, sort_keys=True)


# ----------------------------------------------------------------------------------------------------------------
# training


def _check_args(args: TrainCubePrior) -> None:
    for name in ("steps", "batch_size", "checkpoint_every", "eval_every", "log_every", "eval_cubes"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be at least 1")
    if args.seed < 0 or args.eval_seed < 0:
        raise ConfigError("--seed and --eval-seed must be >= 0")
    if args.lr <= 0:
        raise ConfigError("--lr must be positive")
    if args.num_workers < 0 or args.eval_samples < 0:
        raise ConfigError("--num-workers and --eval-samples must be >= 0")
    if any(not 0 <= t < 1000 for t in args.eval_timesteps):
        raise ConfigError("--eval-timesteps must lie in 0..999")


def _init_from(prior: CubePrior, path: Path) -> Tuple[int, float]:
    """Load ``path``'s weights into ``prior``; returns the step and training seconds its meta data records."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(
            f"--init-weights {path}: not found (give a prior folder such as data/cube_prior, or a .pt file)"
        )
    source, meta = CubePrior.load_with_meta(path)
    if source.config_dict() != prior.config_dict():
        raise ConfigError(
            f"--init-weights {path}: its U-Net is not the --model preset's; pass the --model it was trained as"
        )
    prior.load_state_dict(source.state_dict())
    return int(meta.get("step", 0)), float(meta.get("train_seconds", 0.0))


def train(args: TrainCubePrior, device: torch.device) -> dict:
    """Train on ``device`` (this process's, under ``torchrun``); returns the final run record (rank 0) or {}."""
    _check_args(args)
    env = distributed_env()
    if args.threads:
        torch.set_num_threads(args.threads)
    data_config = CubeDataConfig(mesh_dirs=(args.mesh_dir,) if args.mesh_dir is not None else ())
    source = data_config.setup()  # loads (and checks) every mesh before anything is written
    previous = prepare_out(args)
    init_distributed(env, device)

    torch.manual_seed(args.seed)
    prior = CubePrior(prior_preset(args.model))
    step, seconds = 0, 0.0
    if previous is None and args.init_weights is not None:
        step, seconds = _init_from(prior, args.init_weights)
    trainer = PriorTrainer(
        prior,
        loss=lambda s, seed, net: _loss(prior, next(batches), s, seed, device, net),
        output_dir=args.output_dir,
        steps=args.steps,
        lr=args.lr,
        seed=args.seed,
        seed_salt=SEED_SALT,
        checkpoint_every=args.checkpoint_every,
        device=device,
        env=env,
        log_every=args.log_every,
        eval_every=args.eval_every,
        throughput_key="train_cubes_per_second",
        examples_per_step=args.batch_size,
        max_minutes=args.max_minutes,
        tb_dir=args.output_dir / TB_DIR if env.rank == 0 else None,
        progress=args.progress,
        label="training",
        start_step=step,
        start_seconds=seconds,
    )
    if previous is not None:
        trainer.resume(mismatch="another model configuration")
        step, seconds = trainer.start_step, trainer.start_seconds

    record: dict = {}
    if env.rank == 0:
        if args.resume and previous is None:
            print(f"nothing to resume in {args.output_dir}; starting a new run")
        args.output_dir.mkdir(parents=True, exist_ok=True)
        if previous is None and _read_run(args.output_dir) is not None:
            _clear_run(args.output_dir)
        record = dict(previous or {})
        record.update(
            tool=TOOL, model=args.model, seed=args.seed, batch_size=args.batch_size, world_size=env.world, lr=args.lr
        )
        record.update(mesh_dir=str(args.mesh_dir) if args.mesh_dir else None, step=step, train_seconds=seconds)
        if previous is None and args.init_weights is not None:
            record.update(init_weights=str(args.init_weights), init_step=step)
        _write_run(args.output_dir, record)
        eval_set = evaluation_cubes(args.eval_cubes, args.eval_seed, data_config)
        trainer.evaluate = lambda s, writer: _log_validation(prior, eval_set, args, writer, s)
        trainer.metrics = dict(record.get("metrics", {}))

        def on_checkpoint(result: TrainResult) -> None:
            record.update(step=result.step, train_seconds=result.train_seconds, metrics=result.metrics)
            _write_run(args.output_dir, record)

        trainer.on_checkpoint = on_checkpoint
    del source

    loader = torch.utils.data.DataLoader(
        CubeStream(data_config, args.batch_size, seed=args.seed, rank=env.rank, start_step=step),
        batch_size=None,
        num_workers=args.num_workers,
    )
    batches = iter(loader)
    result = trainer.run()

    if env.rank == 0:
        meta = {"step": result.step, "train_seconds": result.train_seconds, "metrics": result.metrics}
        meta.update(model=args.model, seed=args.seed, batch_size=args.batch_size, world_size=env.world, lr=args.lr)
        if "init_weights" in record:
            meta.update(init_weights=record["init_weights"], init_step=record["init_step"])
        prior.save(args.output_dir / FINAL, meta)
        record.update(step=result.step, train_seconds=result.train_seconds, metrics=result.metrics)
        _write_run(args.output_dir, record)
    if args.write_state_hash:
        trainer.write_state_hash()
    finish_distributed(env)
    return record


def _loss(prior: CubePrior, batch: dict, step: int, seed: int, device: torch.device, net: torch.nn.Module):
    """The diffusion loss of one :class:`CubeStream` batch (its noise and timesteps drawn from ``seed``)."""
    assert batch["step"] == step, (batch["step"], step)
    x0 = batch["cubes"].to(device, non_blocking=True)
    scale = batch["scales"].to(device) if prior.config.unet.condition_on_scale else None
    return prior.training_loss(x0, scale, torch.Generator().manual_seed(seed), net=net)


# ----------------------------------------------------------------------------------------------------------------
# sampling


def sample(args: TrainCubePrior, device: torch.device) -> list[Path]:
    """Write ``args.sample`` samples as slice images and meshes; returns the written paths."""
    path = args.checkpoint
    if path is None:
        path = next((args.output_dir / name for name in (FINAL, LATEST) if (args.output_dir / name).exists()), None)
        if path is None:
            raise ConfigError(f"no --checkpoint given and no {FINAL} or {LATEST} in {args.output_dir}")
    prior = CubePrior.load(path, map_location=device)
    if args.output_dir.exists() and not args.output_dir.is_dir():
        raise ConfigError(f"--output-dir {args.output_dir} exists and is not a folder")
    args.output_dir.mkdir(parents=True, exist_ok=True)
    scale = torch.full((args.sample,), args.sample_scale) if prior.config.unet.condition_on_scale else None
    gen = torch.Generator().manual_seed(args.seed)
    samples = prior.sample(args.sample, steps=args.sample_steps, method=args.sampler, scale=scale, generator=gen).cpu()
    written = [args.output_dir / "samples.png"]
    save_png(written[0], _slices(samples), upscale=4)
    for i, cube in enumerate(samples[:, 0].numpy()):
        mesh = cube_mesh(cube)
        if mesh is not None:
            written.append(args.output_dir / f"sample_{i:03d}.ply")
            mesh.export(written[-1])
    return written
