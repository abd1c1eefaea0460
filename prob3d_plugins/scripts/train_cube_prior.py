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

The work is done by :mod:`prob3d_plugins.nerfbusters.prior_training` (the loop shared with the latent prior:
:mod:`prob3d_plugins.common.prior_trainer`).
"""

from __future__ import annotations

from typing import Optional, Sequence

import tyro

from prob3d_plugins.common.device import resolve_device
from prob3d_plugins.common.prior_trainer import distributed_env, state_hash
from prob3d_plugins.nerfbusters.cube_prior import convert_checkpoint
from prob3d_plugins.nerfbusters.prior_training import TOOL, TrainCubePrior, sample, train, validate
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool

__all__ = ["TrainCubePrior", "entrypoint", "main", "state_hash", "validate"]


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, train or sample, and return the exit status (2 on bad input)."""
    args = tyro.cli(TrainCubePrior, args=argv, prog=TOOL, description=__doc__)

    def work() -> None:
        if args.convert is not None:
            print(f"wrote {convert_checkpoint(args.convert, args.output_dir, overwrite=args.overwrite)}")
        elif args.sample > 0:
            paths = sample(args, resolve_device(args.device))
            meshes = sum(p.suffix == ".ply" for p in paths)
            empty = args.sample - meshes
            print(f"wrote {paths[0]} and {meshes} meshes ({empty} samples were empty) to {args.output_dir}")
        else:
            record = train(args, resolve_device(args.device, distributed_env().local_rank))
            if record:
                scores = ", ".join(f"{k} {v:.3f}" for k, v in sorted(record.get("metrics", {}).items()))
                print(f"{args.output_dir}: step {record['step']} in {record['train_seconds']:.0f} s; {scores}")

    return run_tool(TOOL, work)


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
