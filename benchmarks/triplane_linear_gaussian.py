"""Every posterior sampler on the linear-Gaussian problem with a known answer
(:mod:`prob3d_plugins.triplane.linear_gaussian`): how far its samples' mean and covariance are from the closed-form
posterior (whitened by the posterior covariance: Monte-Carlo error O(1 / sqrt(N))), the trust region's bind rate
where it has one, and the seconds per sample (one CPU thread; the stand-in prior costs nothing, so these are the
samplers' own overheads and step counts, not the U-Net's cost).

    OMP_NUM_THREADS=1 python benchmarks/triplane_linear_gaussian.py --out benchmarks/results/triplane_linear_gaussian_2026-12-24.md
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import tyro

from prob3d_plugins.triplane.guidance import GuidanceConfig, finetune_latent
from prob3d_plugins.triplane.linear_gaussian import linear_gaussian_problem
from prob3d_plugins.triplane.samplers import ChainConfig, langevin_finetune, sample_posterior, sampler_guidance


@dataclass
class Args:
    """Options."""

    samples: int = 600
    """Samples per sampler."""
    seed: int = 0
    """Seed of the problem and of the samplers."""
    out: Optional[Path] = None
    """Markdown table to write (a JSON beside it)."""


RUNS = (
    # (label, sampler, diffusion steps, guidance options, fine-tune steps)
    ("guided-finetune (today's default)", "guided-finetune", 25, {}, 40),
    ("guided", "guided", 25, {}, 0),
    ("tweedie T=1 (trust region 0.5)", "tweedie", 25, {}, 0),
    ("tweedie T=1 (no trust region)", "tweedie", 25, {"max_noise_change": 0.0}, 0),
    ("tweedie-ula (400 ULA steps, e = 0.01)", "tweedie-ula", 20, {"max_noise_change": 0.0}, 400),
    ("dps (zeta 0.3, 100 DDPM steps)", "dps", 100, {"scale": 0.3}, 0),
    ("annealed-langevin (20 + 60 MALA)", "annealed-langevin", 20, {"corrector_steps": 2}, 0),
    ("smc (100 DDPM steps)", "smc", 100, {}, 0),
)


def main(args: Args) -> list:
    torch.set_num_threads(1)
    problem = linear_gaussian_problem(args.seed)
    prior, renderer, obs = problem.prior, problem.renderer, problem.observation
    tol = (4.5 / np.sqrt(args.samples), 4.5 * np.sqrt(2.0 / args.samples))
    rows = []
    for label, sampler, steps, options, tune in RUNS:
        cfg = sampler_guidance(sampler, dataclasses.replace(GuidanceConfig(rays_per_step=10**6), **options))
        started = time.perf_counter()
        z, history = sample_posterior(
            prior, renderer, [obs], args.samples, steps, cfg, torch.Generator().manual_seed(args.seed),
            sampler=sampler, chain=ChainConfig(final_steps=60),
        )  # fmt: skip
        if sampler == "guided-finetune":
            gen = torch.Generator().manual_seed(args.seed + 2)
            z = torch.stack([finetune_latent(renderer, zi, [obs], tune, 1e-2, prior, generator=gen) for zi in z])
        if sampler == "tweedie-ula":
            delta = 0.02 / float(1 - prior.alphas_cumprod[20])
            z = langevin_finetune(
                prior, renderer, z, [obs], tune, torch.Generator().manual_seed(1), 1.0, delta, 20, 10**6, 0.0
            )
        seconds = (time.perf_counter() - started) / args.samples
        err_mean, err_cov = problem.moment_errors(z)
        clipped = [h["clipped"] for h in history if "clipped" in h]
        rows.append(
            {
                "sampler": label,
                "mean_error": err_mean,
                "cov_error": err_cov,
                "within_tolerance": bool(err_mean < tol[0] and err_cov < tol[1]),
                "trust_region_bind_rate": float(np.mean(clipped)) if clipped and cfg.max_noise_change > 0 else None,
                "seconds_per_sample": seconds,
            }
        )
        print(json.dumps(rows[-1]))
    if args.out is not None:
        lines = [
            f"# Samplers on the linear-Gaussian problem ({args.samples} samples, seed {args.seed})",
            "",
            "Whitened errors of the samples' mean and covariance against the closed-form posterior "
            f"(tolerance {tol[0]:.3f} / {tol[1]:.3f}: 4.5 Monte-Carlo standard errors); "
            "`python benchmarks/triplane_linear_gaussian.py`.",
            "",
            "| sampler | mean error | cov. error | within tolerance | trust region binds | s/sample |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for r in rows:
            bind = "-" if r["trust_region_bind_rate"] is None else f"{r['trust_region_bind_rate']:.2f}"
            lines.append(
                f"| {r['sampler']} | {r['mean_error']:.3f} | {r['cov_error']:.3f} | "
                f"{'yes' if r['within_tolerance'] else 'no'} | {bind} | {r['seconds_per_sample'] * 1e3:.1f} ms |"
            )
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(lines) + "\n")
        args.out.with_suffix(".json").write_text(json.dumps({"samples": args.samples, "rows": rows}, indent=2))
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
