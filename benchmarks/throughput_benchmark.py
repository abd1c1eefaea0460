"""Training steps per second before and after issue 31, side by side in one run, per method.

Each (method, variant, repeat) trains in a fresh child process (``run-one``) through nerfstudio's own ``Trainer`` on
the small generated scene of :func:`prob3d_plugins.scenes.small.small_scene`: ``--warmup`` untimed steps from the
step index of ``step_profile.default_start`` (the K-Planes presets' steady state after their 200-step proposal
warm-up), then ``--steps`` timed steps. The variants run interleaved (repeat 1 of every variant, then repeat 2, ...), so a changing machine load hits them alike; the table gives medians and, per repeat,
the after/before ratio of the same repeat (median and min-max over repeats).

Variants (``--variants``):

- ``before``: the code paths before issue 31 (``prob3d_plugins.kplanes.encoding.set_fast_path(False)``), glibc's
  default allocator settings, the presets' optimisers.
- ``after``: the fast paths, :func:`prob3d_plugins.common.cpu_tuning.keep_freed_memory`, fused Adam
  (:class:`prob3d_plugins.common.optimizers.FastAdamOptimizerConfig`).
- ``nerfstudio-encoding``: ``after`` with nerfstudio's own ``KPlanesEncoding`` (one per scale, one ``grid_sample``
  per plane) in our field and proposal networks (K-Planes methods only).
- ``compiled``: ``after`` with ``torch.compile`` (inductor) of the k-planes encoding's forward and the decoder MLPs'
  layers (a probe of issue 31's ``torch.compile`` item; compiling ``KPlanesDensityField.density_at`` whole stops
  in dynamo's guard builder on torch 2.14). Needs ``before`` in ``--variants`` for the ratio columns.

Every variant of a run uses ``--threads`` torch threads (0: torch's default, one per core). Besides wall time it
reports CPU time per step (``time.process_time``: all threads, user + system; with one thread less sensitive to other
jobs than wall time) and page faults per step. The training losses of every step are kept, so the numerics of
the variants can be compared step by step (same seed, same rays).

    python benchmarks/throughput_benchmark.py --repeats 3 --out benchmarks/results/throughput_cpu_2026-12-24.md
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Optional, Sequence

import torch
from torch import Tensor, nn

from prob3d_plugins.common.step_profile import METHODS

VARIANTS = ("before", "after", "nerfstudio-encoding", "compiled")


class NerfstudioKPlanes(nn.Module):
    """Our ``KPlanesEncoding``'s interface over nerfstudio's ``KPlanesEncoding`` (one per scale, concatenated)."""

    def __init__(
        self,
        resolution: Sequence[int],
        num_components: int = 32,
        multiscale: Sequence[int] = (1, 2, 4),
        reduce: str = "product",
        space_init: tuple[float, float] = (0.1, 0.5),
    ) -> None:
        super().__init__()
        from nerfstudio.field_components.encodings import KPlanesEncoding as NsKPlanes

        self.dims = len(resolution)
        self.num_components = num_components
        self.multiscale = tuple(multiscale)
        self.scales = nn.ModuleList()
        for s in self.multiscale:
            res = [r * s for r in resolution[:3]] + list(resolution[3:])
            self.scales.append(NsKPlanes(res, num_components, space_init[0], space_init[1], reduce))  # type: ignore[arg-type]
        pairs = self.scales[0].coo_combs
        self.space_idx = [i for i, p in enumerate(pairs) if 3 not in p]
        self.time_idx = [i for i, p in enumerate(pairs) if 3 in p]

    @property
    def out_dim(self) -> int:
        return self.num_components * len(self.multiscale)

    def space_planes(self) -> list[Tensor]:
        return [torch.stack([enc.plane_coefs[i] for i in self.space_idx]) for enc in self.scales]

    def time_planes(self) -> list[Tensor]:
        if not self.time_idx:
            return []
        return [torch.stack([enc.plane_coefs[i] for i in self.time_idx]) for enc in self.scales]

    def forward(self, x: Tensor, static_only: bool = False) -> Tensor:
        if static_only:
            raise NotImplementedError("nerfstudio's KPlanesEncoding has no static-only mode")
        return torch.cat([enc(x) for enc in self.scales], dim=-1)


def apply_variant(variant: str, threads: int) -> None:
    """Process-wide settings of a variant (before the trainer is built)."""
    from prob3d_plugins.common.cpu_tuning import keep_freed_memory
    from prob3d_plugins.kplanes import encoding

    if threads:
        torch.set_num_threads(threads)
    if variant == "before":
        encoding.set_fast_path(False)
        return
    encoding.set_fast_path(True)
    keep_freed_memory()
    if variant == "nerfstudio-encoding":
        from prob3d_plugins.kplanes import field

        field.KPlanesEncoding = NerfstudioKPlanes  # type: ignore[misc,assignment]
    if variant == "compiled":
        from prob3d_plugins.kplanes import field

        encoding.KPlanesEncoding.forward = torch.compile(encoding.KPlanesEncoding.forward)  # type: ignore[method-assign]
        field.BiasFreeMLP._layers = torch.compile(field.BiasFreeMLP._layers)  # type: ignore[method-assign]


def run_one(args: argparse.Namespace) -> dict[str, Any]:
    """Child: build, warm up and time one (method, variant); write the result JSON."""
    from prob3d_plugins.common.optimizers import use_fused_adam
    from prob3d_plugins.common.step_profile import (
        SCENE_OF,
        default_start,
        default_warmup,
        method_config,
        set_up,
        train_step,
    )
    from prob3d_plugins.scenes.small import small_scene

    apply_variant(args.variant, args.threads)
    data = small_scene(SCENE_OF[args.method], Path(args.work) / "scenes", args.resolution)
    config = method_config(args.method, data, Path(args.work) / "runs" / args.variant, device=args.device)
    if args.variant != "before":
        use_fused_adam(config)
    trainer = set_up(config)
    warmup = args.warmup if args.warmup is not None else default_warmup(args.method)
    first = default_start(args.method)
    losses = [train_step(trainer, s) for s in range(first, first + warmup)]
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else None
    wall = []
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    c0 = time.process_time()
    for s in range(first + warmup, first + warmup + args.steps):
        t0 = time.perf_counter()
        losses.append(train_step(trainer, s))
        if sync is not None:
            sync()
        wall.append(time.perf_counter() - t0)
    cpu = time.process_time() - c0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    result = {
        "method": args.method,
        "variant": args.variant,
        "repeat": args.repeat,
        "threads": torch.get_num_threads(),
        "warmup": warmup,
        "steps": args.steps,
        "wall_ms_median": 1000 * statistics.median(wall),
        "wall_ms_mean": 1000 * statistics.fmean(wall),
        "cpu_ms_per_step": 1000 * cpu / args.steps,
        "page_faults_per_step": (r1.ru_minflt - r0.ru_minflt) / args.steps,
        "losses": losses,
        "loadavg_1min": os.getloadavg()[0],
        "rays": config.pipeline.datamanager.train_num_rays_per_batch,
    }
    Path(args.result).write_text(json.dumps(result))
    return result


def _ratio_cell(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{statistics.median(values):.2f} ({min(values):.2f}-{max(values):.2f})"


def table(rows: list[dict[str, Any]], variants: Sequence[str]) -> str:
    """Markdown: per method and variant, median wall and CPU ms per step, steps/s, and the speed-up over ``before``
    (steps/s ratio of the same repeat: median and min-max over repeats)."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    lines = [
        "| method | variant | wall ms/step | steps/s | speed-up (wall) | CPU ms/step | speed-up (CPU) | page faults/step "
        "| max |loss - before's| |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for m in methods:
        base = {r["repeat"]: r for r in rows if r["method"] == m and r["variant"] == "before"}
        for v in variants:
            rs = [r for r in rows if r["method"] == m and r["variant"] == v]
            if not rs:
                continue
            wall = statistics.median(r["wall_ms_median"] for r in rs)
            cpu = statistics.median(r["cpu_ms_per_step"] for r in rs)
            pf = statistics.median(r["page_faults_per_step"] for r in rs)
            wr = [base[r["repeat"]]["wall_ms_median"] / r["wall_ms_median"] for r in rs if r["repeat"] in base]
            cr = [base[r["repeat"]]["cpu_ms_per_step"] / r["cpu_ms_per_step"] for r in rs if r["repeat"] in base]
            dl = [
                max(abs(a - b) for a, b in zip(r["losses"], base[r["repeat"]]["losses"], strict=True))
                for r in rs
                if r["repeat"] in base
            ]
            lines.append(
                f"| {m} | {v} ({rs[0]['threads']} thr.) | {wall:.1f} | {1000 / wall:.1f} | {_ratio_cell(wr)} | "
                f"{cpu:.1f} | {_ratio_cell(cr)} | {pf:.0f} | {max(dl):.1e} |"
            )
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd")
    one = sub.add_parser("run-one")
    for sp in (p, one):
        sp.add_argument("--resolution", type=int, default=64, help="scene image size in pixels")
        sp.add_argument("--warmup", type=int, default=None, help="steps before timing (default: see profile_step)")
        sp.add_argument("--steps", type=int, default=30, help="timed steps")
        sp.add_argument("--threads", type=int, default=0, help="torch threads of every variant (0: torch's default)")
        sp.add_argument("--device", default="cpu")
        sp.add_argument("--work", default="/tmp/throughput_benchmark", help="scenes, runs and child results")
    one.add_argument("--method", required=True)
    one.add_argument("--variant", required=True, choices=VARIANTS)
    one.add_argument("--repeat", type=int, default=0)
    one.add_argument("--result", required=True)
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument("--variants", nargs="+", default=["before", "after"], choices=VARIANTS)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=None, help="markdown file (and .json beside it)")
    args = p.parse_args(argv)
    if args.cmd == "run-one":
        run_one(args)
        return 0
    work = Path(args.work)
    (work / "results").mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    for rep in range(args.repeats):
        for method in args.methods:
            for variant in args.variants:
                if variant == "nerfstudio-encoding" and not method.startswith("kplanes"):
                    continue
                res = work / "results" / f"{method}_{variant}_{rep}.json"
                cmd = [sys.executable, __file__, "run-one", "--method", method, "--variant", variant]
                cmd += ["--repeat", str(rep), "--result", str(res), "--resolution", str(args.resolution)]
                cmd += ["--steps", str(args.steps), "--threads", str(args.threads)]
                cmd += ["--device", args.device, "--work", str(work)]
                if args.warmup is not None:
                    cmd += ["--warmup", str(args.warmup)]
                print(f"[{rep}] {method} {variant} ...", file=sys.stderr, flush=True)
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    print(proc.stderr[-3000:], file=sys.stderr)
                    continue
                rows.append(json.loads(res.read_text()))
                r = rows[-1]
                print(f"    wall {r['wall_ms_median']:.1f} ms, cpu {r['cpu_ms_per_step']:.1f} ms", file=sys.stderr)
    text = "\n".join(
        [
            f"Training steps per second, before and after issue 31 (torch {torch.__version__}, device {args.device}, "
            f"{args.resolution} px scenes, the presets' rays per batch, {args.repeats} interleaved repeats, "
            f"{args.steps} timed steps each). `python benchmarks/throughput_benchmark.py "
            f"{' '.join(argv if argv is not None else sys.argv[1:])}`",
            "",
            table(rows, args.variants),
            "",
        ]
    )
    print(text)
    if args.out:
        Path(args.out).write_text(text)
        Path(args.out).with_suffix(".json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
