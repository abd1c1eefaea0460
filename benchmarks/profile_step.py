"""Where one training step's time goes, per method: a ``torch.profiler`` trace of real nerfstudio ``Trainer`` steps.

For each method (``--methods``) a registered preset is trained on a small generated scene (``prob3d-make-scene``
kinds, ``--resolution`` px) through nerfstudio's own ``Trainer``/pipeline: ``--warmup`` steps unprofiled from the step
index of ``step_profile.default_start`` (the K-Planes presets' steady state after their proposal warm-up), ``--timed`` steps timed without the profiler (the median is the
step time), then ``--steps`` steps under ``torch.profiler``. The grouped table (forward + backward milliseconds per
step and the share of the profiled total) is printed and written to ``--out`` (markdown) and its ``.json``; the
grouping is :mod:`prob3d_plugins.common.step_profile`.

    python benchmarks/profile_step.py --out benchmarks/results/profile_step_cpu_2026-12-24.md

``nerfbusters-small`` is profiled from a fresh field (no ``--pipeline.init-checkpoint``): a fine-tune step does the
same work from any weights. ``--variant before`` profiles the code before issue 31 (see ``throughput_benchmark.py``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

import torch

from prob3d_plugins.common.optimizers import use_fused_adam
from prob3d_plugins.common.step_profile import (
    METHODS,
    SCENE_OF,
    default_start,
    default_warmup,
    markdown_fine,
    markdown_shares,
    method_config,
    profile_steps,
    set_up,
    time_steps,
    train_step,
)
from prob3d_plugins.scenes.small import small_scene


def profile_method(method: str, args: argparse.Namespace) -> Any:
    """Warm up, time and profile one method; its :class:`StepProfile`."""
    data = small_scene(SCENE_OF[method], Path(args.work) / "scenes", args.resolution)
    config = method_config(method, data, Path(args.work), rays=args.rays)
    if args.variant == "after":
        use_fused_adam(config)
    trainer = set_up(config)
    warmup = args.warmup if args.warmup is not None else default_warmup(method)
    start = default_start(method)
    for step in range(start, start + warmup):
        train_step(trainer, step)
    times = time_steps(trainer, start + warmup, args.timed)
    prof = profile_steps(trainer, method, start + warmup + args.timed, args.steps)
    prof.unprofiled_ms_per_step = 1000 * statistics.median(times)
    return prof


def write(profiles: list, args: argparse.Namespace, argv: Optional[Sequence[str]]) -> None:
    """Print the tables and write them to ``args.out`` (and its ``.json``)."""
    command = " ".join(argv if argv is not None else sys.argv[1:])
    text = [
        f"Training-step profile, torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"variant {args.variant}, {args.resolution} px scenes, presets' rays per batch; ms per step forward + backward (share of the "
        f"profiled total). `python benchmarks/profile_step.py {command}`",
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


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(SCENE_OF))
    p.add_argument("--resolution", type=int, default=64, help="scene image size in pixels")
    p.add_argument("--rays", type=int, default=None, help="rays per batch (default: the preset's)")
    p.add_argument(
        "--warmup", type=int, default=None, help="unprofiled steps first (default: 12, from step_profile.default_start)"
    )
    p.add_argument("--timed", type=int, default=10, help="unprofiled timed steps (the median is reported)")
    p.add_argument("--steps", type=int, default=10, help="profiled steps")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    p.add_argument(
        "--variant",
        choices=["before", "after"],
        default="after",
        help="before: the code paths before issue 31 (set_fast_path(False)), default allocator and Adam; after: the "
        "fast paths, common.cpu_tuning.keep_freed_memory and fused Adam",
    )
    p.add_argument("--work", default="/tmp/profile_step", help="scenes and run folders")
    p.add_argument("--out", default=None, help="markdown file for the tables (and the .json beside it)")
    args = p.parse_args(argv)
    from prob3d_plugins.common.cpu_tuning import keep_freed_memory
    from prob3d_plugins.common.fast_paths import set_fast_path

    if args.threads:
        torch.set_num_threads(args.threads)
    set_fast_path(args.variant == "after")
    if args.variant == "after":
        keep_freed_memory()
    profiles = []
    for method in args.methods:
        print(f"profiling {method} ...", file=sys.stderr, flush=True)
        profiles.append(profile_method(method, args))
        write(profiles, args, argv)  # after every method, so a long run keeps what it has
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
