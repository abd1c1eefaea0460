"""``prob3d-train-cube-prior``: train the Nerfbusters local 3D diffusion prior on occupancy cubes cut from meshes.

Training: ``prob3d-train-cube-prior --output-dir runs/prior --steps 20000 --batch-size 32`` writes into ``--output-dir``:
``run.json`` (marks the folder as a run of this tool; arguments, step, latest validation metrics),
``latest.pt`` (model, optimizer and step; every ``--checkpoint-every`` steps, written atomically), ``final/``
(the trained prior in diffusers' format, at the end: ``unet/`` + ``scheduler/`` + ``prob3d_cube_prior.json``, see
:mod:`prob3d_plugins.nerfbusters.cube_prior`) and TensorBoard logs in ``tb/`` (loss, validation IoU/F1, sample slices).
``--resume`` continues from ``latest.pt``. Validation noises a fixed set of cubes to each ``--eval-timesteps``
value, predicts x0 in one step, thresholds at 0 and compares with the clean cubes (voxel IoU and F1; the same
scores of the thresholded noisy input are logged as ``*_input`` for reference).

Sampling: ``prob3d-train-cube-prior --output-dir samples --sample 8 --checkpoint runs/prior/final`` writes
``samples.png`` (one row of z-slices per sample) and ``sample_XXX.ply`` (marching cubes at 0).

Several processes: launch with ``torchrun --nproc-per-node K`` (any ``WORLD_SIZE > 1``): DistributedDataParallel
(NCCL on CUDA, Gloo on CPU), per-rank data streams, rank 0 alone writes logs and checkpoints. The batch size is
per process. Every random draw of step ``s`` on rank ``r`` is seeded from ``(seed, r, s)``, so a resumed run
continues exactly as an uninterrupted one would.

Converting: ``prob3d-train-cube-prior --convert OLD.pt --output-dir NEW`` writes the single-file prior ``OLD.pt`` of an
earlier version (or a ``latest.pt``) as the diffusers-format folder ``NEW``, with the same weights.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence, Tuple

import numpy as np
import torch
import tyro
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from prob3d_plugins.common.files import save_png
from prob3d_plugins.nerfbusters.cube_data import CubeDataConfig, CubeStream, evaluation_cubes
from prob3d_plugins.nerfbusters.cube_data import occupancy_slices as _slices
from prob3d_plugins.nerfbusters.cube_prior import (
    CheckpointError,
    CubePrior,
    atomic_save,
    config_to_dict,
    convert_checkpoint,
    prior_preset,
    read_weights,
)
from prob3d_plugins.scripts.cli import CLIError, entrypoint_for, run_tool

TOOL = "prob3d-train-cube-prior"
RUN_FILE = "run.json"
LATEST = "latest.pt"
FINAL = "final"
TB_DIR = "tb"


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
# helpers


def state_hash(module: torch.nn.Module) -> str:
    """SHA-256 of a module's state (keys and tensor bytes, in key order)."""
    h = hashlib.sha256()
    for key, value in sorted(module.state_dict().items()):
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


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


# ----------------------------------------------------------------------------------------------------------------
# output folder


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
        raise CLIError(f"--output-dir {out} exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        return None
    run = _read_run(out)
    if run is None:
        if args.overwrite:
            return None
        raise CLIError(f"{out} is not empty and holds no {TOOL} run; choose another --output-dir (or --overwrite)")
    if args.resume:
        if run.get("model") != args.model:
            raise CLIError(f"{out} holds a --model {run.get('model')} run; resume it with --model {run.get('model')}")
        return run if (out / LATEST).is_file() else None
    if args.overwrite:
        return None
    raise CLIError(f"{out} holds a previous run (step {run.get('step', 0)}); pass --resume to continue or --overwrite")


def _clear_run(out: Path) -> None:
    for name in (LATEST, RUN_FILE):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / FINAL, ignore_errors=True)
    shutil.rmtree(out / TB_DIR, ignore_errors=True)
    for stale in out.glob("state_hash_rank*.txt"):
        stale.unlink()


def _write_run(out: Path, record: dict) -> None:
    tmp = out / f".{RUN_FILE}.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(record, indent=2, sort_keys=True))
    os.replace(tmp, out / RUN_FILE)


# ----------------------------------------------------------------------------------------------------------------
# training


def _check_args(args: TrainCubePrior) -> None:
    for name in ("steps", "batch_size", "checkpoint_every", "eval_every", "log_every", "eval_cubes"):
        if getattr(args, name) < 1:
            raise CLIError(f"--{name.replace('_', '-')} must be at least 1")
    if args.seed < 0 or args.eval_seed < 0:
        raise CLIError("--seed and --eval-seed must be >= 0")
    if args.lr <= 0:
        raise CLIError("--lr must be positive")
    if args.num_workers < 0 or args.eval_samples < 0:
        raise CLIError("--num-workers and --eval-samples must be >= 0")
    if any(not 0 <= t < 1000 for t in args.eval_timesteps):
        raise CLIError("--eval-timesteps must lie in 0..999")


def _distributed() -> Tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    return int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0"))


def _device(args: TrainCubePrior, local_rank: int) -> torch.device:
    if args.device:
        try:
            return torch.device(args.device)
        except RuntimeError as err:
            raise CLIError(f"bad --device {args.device!r}: {err}") from None
    return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")


def _init_from(prior: CubePrior, path: Path) -> Tuple[int, float]:
    """Load ``path``'s weights into ``prior``; returns the step and training seconds its meta data records."""
    path = Path(path)
    if not path.exists():
        raise CLIError(f"--init-weights {path}: not found (give a prior folder such as data/cube_prior, or a .pt file)")
    source, meta = CubePrior.load_with_meta(path)
    if config_to_dict(source.config) != config_to_dict(prior.config):
        raise CLIError(
            f"--init-weights {path}: its U-Net is not the --model preset's; pass the --model it was trained as"
        )
    prior.load_state_dict(source.state_dict())
    return int(meta.get("step", 0)), float(meta.get("train_seconds", 0.0))


def _step_seed(seed: int, rank: int, step: int) -> int:
    return int(np.random.SeedSequence([seed, rank, step, 0x7EA1]).generate_state(1, dtype=np.uint64)[0] >> 1)


def train(args: TrainCubePrior) -> dict:
    """Train; returns the final run record."""
    import torch.distributed as dist
    from torch.utils.tensorboard import SummaryWriter

    _check_args(args)
    rank, world, local_rank = _distributed()
    device = _device(args, local_rank)
    if args.threads:
        torch.set_num_threads(args.threads)
    data_config = CubeDataConfig(mesh_dirs=(args.mesh_dir,) if args.mesh_dir is not None else ())
    source = data_config.setup()  # loads (and checks) every mesh before anything is written
    previous = prepare_out(args)
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        if device.type == "cuda":
            torch.cuda.set_device(device)

    torch.manual_seed(args.seed)
    prior = CubePrior(prior_preset(args.model))
    optimizer = torch.optim.Adam(prior.parameters(), lr=args.lr)
    step, seconds = 0, 0.0
    if previous is None and args.init_weights is not None:
        step, seconds = _init_from(prior, args.init_weights)
    if previous is not None:
        state = read_weights(args.output_dir / LATEST)
        if state["config"] != config_to_dict(prior.config):
            raise CheckpointError(f"{args.output_dir / LATEST} was written for another model configuration")
        prior.load_state_dict(state["state_dict"])
        optimizer.load_state_dict(state["optimizer"])
        for group in optimizer.param_groups:
            group["lr"] = args.lr
        step, seconds = int(state["meta"]["step"]), float(state["meta"].get("train_seconds", 0.0))
    prior.to(device)
    for s in optimizer.state.values():
        for k, v in s.items():
            if torch.is_tensor(v) and k != "step":
                s[k] = v.to(device)
    net: torch.nn.Module = prior
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(prior, device_ids=[device.index] if device.type == "cuda" else None)

    writer = None
    record = {}
    if rank == 0:
        if args.resume and previous is None:
            print(f"nothing to resume in {args.output_dir}; starting a new run")
        args.output_dir.mkdir(parents=True, exist_ok=True)
        if previous is None and _read_run(args.output_dir) is not None:
            _clear_run(args.output_dir)
        record = dict(previous or {})
        record.update(
            tool=TOOL, model=args.model, seed=args.seed, batch_size=args.batch_size, world_size=world, lr=args.lr
        )
        record.update(mesh_dir=str(args.mesh_dir) if args.mesh_dir else None, step=step, train_seconds=seconds)
        if previous is None and args.init_weights is not None:
            record.update(init_weights=str(args.init_weights), init_step=step)
        _write_run(args.output_dir, record)
        writer = SummaryWriter(str(args.output_dir / TB_DIR))
    eval_set = evaluation_cubes(args.eval_cubes, args.eval_seed, data_config) if rank == 0 else None
    del source

    loader = torch.utils.data.DataLoader(
        CubeStream(data_config, args.batch_size, seed=args.seed, rank=rank, start_step=step),
        batch_size=None,
        num_workers=args.num_workers,
    )
    batches = iter(loader)
    conditioned = prior.config.unet.condition_on_scale
    metrics: dict = dict(record.get("metrics", {}))
    start_step, started = step, time.perf_counter()
    with Progress(
        TextColumn("[bold]training"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.description}"),
        TimeRemainingColumn(),
        disable=not (args.progress and rank == 0),
    ) as bar:
        task = bar.add_task("", total=args.steps, completed=step)
        busy = 0.0  # seconds spent making batches and taking optimiser steps (no validation or checkpoints)
        while step < args.steps:
            tick = time.perf_counter()
            batch = next(batches)
            assert batch["step"] == step, (batch["step"], step)
            x0 = batch["cubes"].to(device, non_blocking=True)
            scale = batch["scales"].to(device) if conditioned else None
            seed = _step_seed(args.seed, rank, step)
            torch.manual_seed(seed)
            prior.train()
            loss = prior.training_loss(x0, scale, torch.Generator().manual_seed(seed), net=net)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            busy += time.perf_counter() - tick
            step += 1
            last = step == args.steps
            if args.max_minutes is not None:
                stop = torch.tensor(float(time.perf_counter() - started > 60 * args.max_minutes))
                if world > 1:
                    dist.all_reduce(stop, op=dist.ReduceOp.MAX)  # every rank stops at the same step
                last = last or bool(stop)
            if step % args.log_every == 0 or last:
                value = loss.detach()
                if world > 1:
                    dist.all_reduce(value)
                    value = value / world
                if writer is not None:
                    writer.add_scalar("train/loss", float(value), step)
                bar.update(task, description=f"loss {float(value):.4f}")
            bar.advance(task)
            if rank != 0:
                if last:
                    break
                continue
            elapsed = seconds + time.perf_counter() - started
            if step % args.eval_every == 0 or last:
                metrics = _evaluate(prior, eval_set, args, writer, step)
                metrics["train_cubes_per_second"] = (step - start_step) * args.batch_size * world / max(busy, 1e-9)
            if step % args.checkpoint_every == 0 or last:
                meta = {"step": step, "train_seconds": elapsed, "metrics": metrics}
                atomic_save({**prior.weights(meta), "optimizer": optimizer.state_dict()}, args.output_dir / LATEST)
                record.update(step=step, train_seconds=elapsed, metrics=metrics)
                _write_run(args.output_dir, record)
            if last:
                break

    elapsed = seconds + time.perf_counter() - started
    if rank == 0:
        meta = {"step": step, "train_seconds": elapsed, "metrics": metrics, "model": args.model, "seed": args.seed}
        meta.update(batch_size=args.batch_size, world_size=world, lr=args.lr)
        if "init_weights" in record:
            meta.update(init_weights=record["init_weights"], init_step=record["init_step"])
        prior.save(args.output_dir / FINAL, meta)
        record.update(step=step, train_seconds=elapsed, metrics=metrics)
        _write_run(args.output_dir, record)
        writer.close()
    if args.write_state_hash:
        args.output_dir.mkdir(parents=True, exist_ok=True)
        (args.output_dir / f"state_hash_rank{rank}.txt").write_text(state_hash(prior) + "\n")
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return record


def _evaluate(prior: CubePrior, eval_set, args: TrainCubePrior, writer, step: int) -> dict:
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
# sampling


def sample(args: TrainCubePrior) -> list[Path]:
    """Write ``args.sample`` samples as slice images and meshes; returns the written paths."""
    path = args.checkpoint
    if path is None:
        path = next((args.output_dir / name for name in (FINAL, LATEST) if (args.output_dir / name).exists()), None)
        if path is None:
            raise CLIError(f"no --checkpoint given and no {FINAL} or {LATEST} in {args.output_dir}")
    device = _device(args, 0)
    prior = CubePrior.load(path, map_location=device)
    if args.output_dir.exists() and not args.output_dir.is_dir():
        raise CLIError(f"--output-dir {args.output_dir} exists and is not a folder")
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


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, train or sample, and return the exit status (2 on bad input)."""
    args = tyro.cli(TrainCubePrior, args=argv, prog=TOOL, description=__doc__)

    def work() -> None:
        if args.convert is not None:
            print(f"wrote {convert_checkpoint(args.convert, args.output_dir, overwrite=args.overwrite)}")
        elif args.sample > 0:
            paths = sample(args)
            meshes = sum(p.suffix == ".ply" for p in paths)
            empty = args.sample - meshes
            print(f"wrote {paths[0]} and {meshes} meshes ({empty} samples were empty) to {args.output_dir}")
        else:
            record = train(args)
            if record:
                scores = ", ".join(f"{k} {v:.3f}" for k, v in sorted(record.get("metrics", {}).items()))
                print(f"{args.output_dir}: step {record['step']} in {record['train_seconds']:.0f} s; {scores}")

    return run_tool(TOOL, work)


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
