"""Where one training step's time goes, per method: a ``torch.profiler`` trace of real nerfstudio ``Trainer`` steps.

For each method (``--methods``) a registered preset is trained on a small generated scene (``prob3d-make-scene``
kinds, ``--resolution`` px) through nerfstudio's own ``Trainer``/pipeline: ``--warmup`` steps unprofiled (past the
proposal networks' always-update first 10 steps), ``--timed`` steps timed without the profiler (the median is the
step time), then ``--steps`` steps under ``torch.profiler``. The grouped table (forward + backward milliseconds per
step and the share of the profiled total) is printed and written to ``--out`` (markdown) and its ``.json``; the
grouping is :mod:`prob3d_plugins.common.step_profile`.

    python benchmarks/profile_step.py --out benchmarks/results/profile_step_cpu_2026-12-24.md

``nerfbusters-small`` is profiled from a fresh field (no ``--pipeline.init-checkpoint``): a fine-tune step does the
same work from any weights. ``--old-path`` uses the pre-issue-31 plane sampling (one ``grid_sample`` per plane).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

import torch

METHODS = (
    "kplanes-small-hybrid",
    "kplanes-small-explicit",
    "kplanes-dynamic-small",
    "disentangled-nerf-small",
    "triplane-latent-small",
    "nerfbusters-small",
)
BIG = 10**9


def make_scene(kind: str, root: Path, resolution: int) -> Path:
    """Generate (or reuse) the scene a method trains on: ``static``, ``dynamic``, ``object-removal``, ``collection``."""
    from prob3d_plugins.scenes.generate import (
        CollectionOptions,
        DynamicOptions,
        ObjectRemovalOptions,
        StaticOptions,
        generate,
    )

    out = root / f"{kind}_{resolution}"
    common = dict(out=out, resolution=resolution, progress=False)
    options = {
        "static": lambda: StaticOptions(num_train=20, num_eval=4, **common),
        "dynamic": lambda: DynamicOptions(num_train=20, num_eval=4, **common),
        "object-removal": lambda: ObjectRemovalOptions(num_train=10, num_eval=4, **common),
        "collection": lambda: CollectionOptions(num_instances=4, num_heldout=1, num_train=6, num_eval=2, **common),
    }[kind]()
    generate(options)
    return out


SCENE_OF = {
    "kplanes-small-hybrid": "static",
    "kplanes-small-explicit": "static",
    "kplanes-dynamic-small": "dynamic",
    "disentangled-nerf-small": "object-removal",
    "triplane-latent-small": "collection",
    "nerfbusters-small": "static",
    "kplanes": "static",
    "kplanes-dynamic": "dynamic",
}
"""The scene kind each method trains on."""


def method_config(method: str, data: Path, out: Path, device: str = "cpu", rays: Optional[int] = None) -> Any:
    """A deep copy of the registered preset of ``method`` (``kplanes-small-<decoder>`` picks the decoder), reading
    ``data``, on ``device``, without saving, evaluation or mixed precision on the CPU."""
    import prob3d_plugins.method_configs.kplanes  # noqa: F401  (compat: offline LPIPS, CPU defaults)
    from nerfstudio.configs.method_configs import all_methods

    name, decoder = method, None
    if method.startswith("kplanes-small-"):
        name, decoder = "kplanes-small", method.rsplit("-", 1)[1]
    config = copy.deepcopy(all_methods[name])
    if decoder is not None:
        config.pipeline.model.decoder = decoder
    dm = config.pipeline.datamanager
    dm.data = data
    if rays is not None:
        dm.train_num_rays_per_batch = rays
    if hasattr(dm, "dataparser") and name.startswith("kplanes") and "dynamic" in name:
        dm.dataparser.data = data
    config.machine.device_type = device
    if device == "cpu":
        config.mixed_precision = False
    config.vis = "tensorboard"
    config.output_dir = out / "runs"
    config.experiment_name = method
    config.max_num_iterations = BIG
    config.steps_per_save = BIG
    config.steps_per_eval_batch = BIG
    config.steps_per_eval_image = BIG
    config.steps_per_eval_all_images = BIG
    config.logging.local_writer.enable = False
    config.set_timestamp()
    return config


def default_warmup(method: str) -> int:
    """Steps before timing: past the 200-step proposal warm-up of the K-Planes presets (after it the proposal
    networks get gradients every 5th step only), else past the always-update first 10 steps."""
    return 210 if method.startswith("kplanes") or method.startswith("disentangled") else 12


def set_up(config: Any) -> Any:
    """A set-up Trainer of ``config`` (training split)."""
    import random

    import numpy as np

    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def profile_method(method: str, args: argparse.Namespace) -> Any:
    """Warm up, time and profile one method; its :class:`StepProfile`."""
    from prob3d_plugins.common.step_profile import profile_steps, time_steps, train_step

    data = make_scene(SCENE_OF[method], Path(args.work) / "scenes", args.resolution)
    trainer = set_up(method_config(method, data, Path(args.work), rays=args.rays))
    warmup = args.warmup if args.warmup is not None else default_warmup(method)
    for step in range(warmup):
        train_step(trainer, step)
    times = time_steps(trainer, warmup, args.timed)
    prof = profile_steps(trainer, method, warmup + args.timed, args.steps)
    prof.unprofiled_ms_per_step = 1000 * statistics.median(times)
    return prof


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(SCENE_OF))
    p.add_argument("--resolution", type=int, default=64, help="scene image size in pixels")
    p.add_argument("--rays", type=int, default=None, help="rays per batch (default: the preset's)")
    p.add_argument(
        "--warmup", type=int, default=None, help="unprofiled steps first (default: 210 for K-Planes fields, else 12)"
    )
    p.add_argument("--timed", type=int, default=10, help="unprofiled timed steps (the median is reported)")
    p.add_argument("--steps", type=int, default=10, help="profiled steps")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    p.add_argument("--old-path", action="store_true", help="the pre-issue-31 plane sampling (one call per plane)")
    p.add_argument("--work", default="/tmp/profile_step", help="scenes and run folders")
    p.add_argument("--out", default=None, help="markdown file for the tables (and the .json beside it)")
    args = p.parse_args(argv)
    from prob3d_plugins.common.step_profile import markdown_fine, markdown_shares
    from prob3d_plugins.kplanes import encoding

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.old_path:
        encoding.set_fast_path(False)
    profiles = []
    for method in args.methods:
        print(f"profiling {method} ...", file=sys.stderr, flush=True)
        profiles.append(profile_method(method, args))
    text = [
        f"Training-step profile, torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{args.resolution} px scenes, presets' rays per batch; ms per step forward + backward (share of the "
        f"profiled total). `python benchmarks/profile_step.py {' '.join(argv if argv is not None else sys.argv[1:])}`",
        "",
        markdown_shares(profiles),
        "",
    ]
    for prof in profiles:
        text += [markdown_fine(prof), ""]
    print("\n".join(text))
    if args.out:
        out = Path(args.out)
        out.write_text("\n".join(text))
        payload = [
            {
                "method": pr.method,
                "steps": pr.steps,
                "unprofiled_ms_per_step": pr.unprofiled_ms_per_step,
                "ms": {f"{k[0]}|{k[1]}": v for k, v in pr.ms.items()},
                "grid_sample_ms": pr.grid_sample_ms,
            }
            for pr in profiles
        ]
        out.with_suffix(".json").write_text(json.dumps(payload, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
