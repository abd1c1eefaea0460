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

The work is done by :mod:`prob3d_plugins.triplane.prior_training` (the loop shared with the cube prior:
:mod:`prob3d_plugins.common.prior_trainer`).
"""

from __future__ import annotations

from typing import Optional, Sequence

import tyro

from prob3d_plugins.common.device import resolve_device
from prob3d_plugins.common.prior_trainer import distributed_env
from prob3d_plugins.scripts.cli import check_load_config, entrypoint_for, run_tool
from prob3d_plugins.triplane.prior_training import TOOL, TrainLatentPrior, train

__all__ = ["TrainLatentPrior", "entrypoint", "main"]


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments and train; returns the exit status (2 on bad input)."""
    args = tyro.cli(TrainLatentPrior, args=argv, prog=TOOL, description=__doc__)

    def work() -> None:
        config = check_load_config(args.load_config)
        record = train(args, resolve_device(args.device, distributed_env().local_rank), config)
        if record:
            print(
                f"{args.output_dir}: step {record['step']}, loss {record['loss']:.4f} on {record['num_latents']} latents "
                f"of shape {tuple(record['latent_shape'])}"
            )

    return run_tool(TOOL, work)


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
