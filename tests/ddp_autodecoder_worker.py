"""One rank of ``test_auto_decoder_trains_with_two_gloo_processes``: the ``triplane-latent-small`` auto-decoder
trained by nerfstudio's own Trainer with ``world_size`` processes (gloo on the CPU standing in for NCCL).

    python -m torch.distributed.run --standalone --nproc-per-node 2 tests/ddp_autodecoder_worker.py DATA OUT

Each rank writes ``OUT/rank{r}.json``: the scenes it owns, its latents' change and a hash of the shared decoders."""

from __future__ import annotations

import copy
import hashlib
import json
import sys
from pathlib import Path

import torch
import torch.distributed as dist
from nerfstudio.pipelines import base_pipeline
from prob3d_plugins.method_configs import triplane_latent as tl
from torch.nn.parallel import DistributedDataParallel

from prob3d_plugins.triplane.dataparser import CollectionDataParserConfig


def main(data: Path, out: Path) -> None:
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    config = copy.deepcopy(tl.triplane_latent_small_method.config)
    config.pipeline.datamanager.data = data
    config.pipeline.datamanager.dataparser = CollectionDataParserConfig(data=data)
    config.pipeline.datamanager.train_num_rays_per_batch = 128
    config.pipeline.model.num_samples = 8
    config.max_num_iterations = 6
    config.steps_per_save = 6
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10_000
    config.machine.device_type = "cpu"
    config.machine.num_devices = world
    config.vis = "tensorboard"
    config.output_dir = out
    config.timestamp = "ddp"
    if rank == 0:
        config.save_config()
    torch.manual_seed(0)
    trainer = config.setup(local_rank=rank, world_size=world)
    trainer.setup()
    model = trainer.pipeline.model
    before = model.latents.weight.detach().clone()
    trainer.train()
    decoders = torch.cat([p.detach().flatten() for p in model.field.parameters()])
    doc = {
        "rank": rank,
        "world_size": world,
        "owned": model.latents.owned_scenes().tolist(),
        "rows": int(model.latents.weight.shape[0]),
        "latent_change": float((model.latents.weight.detach() - before).abs().max()),
        "decoder_sha": hashlib.sha256(decoders.numpy().tobytes()).hexdigest(),
        "wrapped_in": type(trainer.pipeline._model).__name__,
        "module_ddp_untouched": base_pipeline.DDP is DistributedDataParallel,
    }
    (out / f"rank{rank}.json").write_text(json.dumps(doc))
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
