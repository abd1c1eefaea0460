"""Triplane-latent posterior benchmark: every observation kind at increasing information on the held-out instances of
a collection; posterior mean / best-of-N against the MAP, single-scene NeRF and unconditional-prior baselines, plus
the uncertainty scores of the sample std (AUSE, normalised AUSE, NLL, Spearman), the calibration of the samples
(fraction of true values inside their 50% / 90% central intervals, on all pixels, on the object and for depth) and
the time per posterior sample, for one ``--sampler``.

    OMP_NUM_THREADS=1 python benchmarks/triplane_benchmark.py CONFIG PRIOR --out benchmarks/results/triplane.json \
        --markdown benchmarks/results/triplane_cpu_2026-12-12.md

``CONFIG``: ``config.yml`` of a ``triplane-latent`` run; ``PRIOR``: its ``prob3d-train-latent-prior`` ``final`` folder`.
The run also writes ``<out>.png``: object std, depth std, PSNR (posterior mean, maximum likelihood, single-scene
NeRF) and the object's 50% / 90% interval coverage against the amount of information, one row per observation kind. ``python benchmarks/triplane_benchmark.py figure A.json
[B.json ...] --out FIG.png`` draws it from earlier result files (levels merged in order).
Scores are averaged over the held-out instances (``--scenes``, default all). Levels (``--levels``) are observation
specs; a level may combine specs with ``+``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Literal, Optional, Tuple

import numpy as np
import torch
import tyro

from prob3d_plugins import compat
from prob3d_plugins.dataparsers.collection import instance_names
from prob3d_plugins.diffusion.latent_prior import LatentPrior
from prob3d_plugins.posterior.autodecoder import load_autodecoder
from prob3d_plugins.posterior.observations import parse_observation
from prob3d_plugins.posterior.run import run_posterior
from prob3d_plugins.posterior.samplers import SamplerName
from prob3d_plugins.scripts.posterior import posterior_settings

DEFAULT_LEVELS = (
    "views:k=1",
    "views:k=3",
    "views:k=12",
    "pixels:frac=0.01,views=3",
    "pixels:frac=0.1,views=3",
    "depth:n=50,views=3",
    "depth:n=300,views=3",
    "noisy:sigma=0.3,k=3",
    "noisy:sigma=0.1,k=3",
    "noisy:sigma=0.03,k=3",
)
COLUMNS = (
    ("psnr_mean", "post. mean PSNR"),
    ("ssim_mean", "post. mean SSIM"),
    ("psnr_best_of_n", "best-of-N PSNR"),
    ("max-likelihood", "max-lik. PSNR"),
    ("nerf", "NeRF PSNR"),
    ("prior", "prior PSNR"),
    ("mean_std", "mean std"),
    ("ause_rmse", "AUSE"),
    ("ause_rmse_norm", "AUSE (norm.)"),
    ("nll", "NLL"),
    ("spearman", "Spearman"),
    ("coverage50", "cov. 50%"),
    ("coverage90", "cov. 90%"),
    ("fg_mean_std", "object std"),
    ("fg_ause_rmse_norm", "object AUSE (norm.)"),
    ("fg_nll", "object NLL"),
    ("fg_spearman", "object Spearman"),
    ("fg_coverage50", "object cov. 50%"),
    ("fg_coverage90", "object cov. 90%"),
    ("depth_mean_std", "depth std"),
    ("depth_coverage50", "depth cov. 50%"),
    ("depth_coverage90", "depth cov. 90%"),
    ("seconds_per_sample", "s/sample"),
)

PRIOR_KEYS = tuple(
    k
    for k, _ in COLUMNS
    if k not in ("psnr_mean", "ssim_mean", "seconds_per_sample", "max-likelihood", "nerf", "prior")
) + ("fg_ause_rmse",)
"""Scores of the unconditional prior kept per level (its row of the table: the uncertainty and calibration of no
information)."""


@dataclass
class Benchmark:
    """Run the benchmark."""

    config: tyro.conf.Positional[Path]
    """``config.yml`` of the triplane-latent run."""
    prior: tyro.conf.Positional[Path]
    """Latent prior weights."""
    levels: Tuple[str, ...] = DEFAULT_LEVELS
    """Observation levels (specs; ``+`` combines several)."""
    scenes: Optional[Tuple[str, ...]] = None
    """Held-out instances (default all)."""
    num_samples: int = 4
    """Posterior samples per experiment."""
    steps: int = 50
    """DDIM steps."""
    guidance_scale: float = 10.0
    """Guidance scale."""
    rays_per_step: int = 1024
    """Observed rays per guidance step."""
    grad_through_unet: bool = True
    """Differentiate the likelihood through the U-Net (SSDNeRF) instead of with respect to x0 only."""
    finetune_steps: int = 40
    """Latent fine-tune steps after sampling (0: guidance only)."""
    finetune_lr: float = 1e-2
    """Latent fine-tune learning rate."""
    finetune_likelihood_power: float = 1.0
    """Exponent of the fine-tune's likelihood weight (1: exact product likelihood)."""
    likelihood_power: float = 1.0
    """Exponent of the guidance steps' likelihood weight."""
    step_rule: Literal["nll", "residual-norm", "dps"] = "nll"
    """Guidance step rule of the ``guided*`` samplers (see ``GuidanceConfig.step_rule``)."""
    sampler: SamplerName = "guided-finetune"
    """Sampler (:mod:`prob3d_plugins.posterior.samplers`)."""
    temperature: float = 1.0
    """Likelihood temperature of the ``tweedie*`` samplers."""
    corrector_steps: int = 2
    """``tweedie-langevin``: corrector steps per DDIM step."""
    corrector_delta: float = 0.1
    """``tweedie-langevin``: the corrector's delta."""
    ula_delta: float = 0.1
    """``tweedie-ula``: delta of the Langevin fine-tune."""
    ula_timestep: int = 20
    """``tweedie-ula``: timestep of the prior score."""
    ula_max_drift: float = 1.0
    """``tweedie-ula``: drift clip in units of the noise RMS (0: off)."""
    device: Optional[str] = None
    """Torch device (default: cuda when available)."""
    backtracks: int = 0
    """Backtracking line search: halve each guidance step up to this many times until it lowers the fit (0: off)."""
    max_noise_change: float = 0.5
    """Trust region: clip each guidance step so the implied DDIM noise changes by at most this RMS (0: off)."""
    map_steps: int = 200
    """Maximum-likelihood baseline steps."""
    nerf_steps: int = 200
    """Single-scene NeRF baseline steps."""
    baselines: Tuple[str, ...] = ("max-likelihood", "nerf", "prior")
    """Baselines (``map`` is an alias of ``max-likelihood``)."""
    seed: int = 0
    """Seed."""
    out: Path = Path("benchmarks/results/triplane.json")
    """All results (per scene and averaged)."""
    markdown: Optional[Path] = None
    """Also write the averaged table as markdown."""
    extra: List[str] = field(default_factory=list)
    """Notes appended to the markdown."""
    keep_existing: bool = False
    """Keep the levels already in ``--out`` (from an interrupted run) and run only the others."""


def _mean(rows: List[dict], key: str) -> float:
    vals = [r[key] for r in rows if key in r and r[key] is not None and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else float("nan")


def main(args: Benchmark) -> dict:
    """Run every level on every scene; returns the results document."""
    compat.apply()
    torch.set_num_threads(1)
    ad = load_autodecoder(args.config)
    prior = LatentPrior.load(args.prior, expected_shape=tuple(ad.latents.shape[1:]))
    scenes = list(args.scenes or instance_names(ad.collection, "heldout"))
    settings = posterior_settings(args)
    results = {"config": str(args.config), "prior": str(args.prior), "scenes": scenes, "levels": {}}
    if args.keep_existing and args.out.is_file():
        previous = json.loads(args.out.read_text())
        results["levels"] = {k: v for k, v in previous["levels"].items() if k in args.levels}
        results["previous_seconds"] = previous.get("total_seconds", previous.get("previous_seconds", 0.0))
    started = time.perf_counter()
    for level in args.levels:
        if level in results["levels"]:
            continue
        specs = [parse_observation(s) for s in level.split("+")]
        rows = []
        for scene in scenes:
            res = run_posterior(ad, prior, scene, specs, settings)
            row = {k: v for k, v in res.metrics.items() if isinstance(v, (int, float))}
            for base, data in res.baselines.items():
                row[base] = data["metrics"]["psnr_mean"]
                row[f"{base}_ssim"] = data["metrics"]["ssim_mean"]
                if base == "prior":
                    for key in PRIOR_KEYS:
                        row[f"prior_{key}"] = data["metrics"].get(key, float("nan"))
            row["scene"] = res.scene
            rows.append(row)
            print(
                f"[{time.perf_counter() - started:6.0f} s] {level} {scene}: post {row['psnr_mean']:.2f} "
                f"best {row['psnr_best_of_n']:.2f} max-lik {row.get('max-likelihood', float('nan')):.2f} "
                f"nerf {row.get('nerf', float('nan')):.2f} prior {row.get('prior', float('nan')):.2f} "
                f"std {row.get('mean_std', float('nan')):.4f} ause {row.get('ause_rmse', float('nan')):.4f} "
                f"object cov50/90 {row.get('fg_coverage50', float('nan')):.2f}/"
                f"{row.get('fg_coverage90', float('nan')):.2f}",
                flush=True,
            )
        keys = sorted({k for r in rows for k in r if k != "scene"})
        results["levels"][level] = {"per_scene": rows, "mean": {k: _mean(rows, k) for k in keys}}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))
    results["total_seconds"] = time.perf_counter() - started + results.get("previous_seconds", 0.0)
    results["levels"] = {k: results["levels"][k] for k in args.levels if k in results["levels"]}
    args.out.write_text(json.dumps(results, indent=2))
    if args.markdown:
        args.markdown.write_text(markdown(results, args))
    figure(results["levels"], args.out.with_suffix(".png"))
    return results


KIND_AXES = {
    "views": ("views", "observed views"),
    "pixels": ("frac", "fraction of pixels"),
    "depth": ("n", "depth points"),
    "noisy": ("noise", "image noise sigma (falling = more information)"),
}


CURVE_LABELS = {
    "psnr_mean": "posterior mean",
    "fg_mean_std": "posterior samples",
    "depth_mean_std": "posterior samples",
    "max-likelihood": "max. likelihood (no prior)",
    "fg_coverage50": "50% interval (nominal 0.5)",
    "fg_coverage90": "90% interval (nominal 0.9)",
    "nerf": "single-scene NeRF",
}


def _kind_and_amount(level: str) -> Tuple[str, float]:
    spec = parse_observation(level.split("+")[0])
    return spec.kind, float(getattr(spec, KIND_AXES[spec.kind][0]))


def figure(levels: dict, path: Path) -> Path:
    """Object std, depth std, PSNR and the object's interval coverage (with the nominal 0.5 / 0.9 dotted) against
    information, one row per observation kind (matplotlib PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_kind: dict = {}
    for level, data in levels.items():
        kind, amount = _kind_and_amount(level)
        by_kind.setdefault(kind, []).append((amount, data["mean"]))
    kinds = [k for k in KIND_AXES if k in by_kind]
    fig, axes = plt.subplots(len(kinds), 4, figsize=(14.5, 2.6 * len(kinds)), squeeze=False)
    for row, kind in zip(axes, kinds, strict=True):
        points = sorted(by_kind[kind], key=lambda p: p[0], reverse=kind == "noisy")
        x = np.arange(len(points))
        labels = [f"{a:g}" for a, _ in points]
        for ax, (keys, title) in zip(
            row,
            [
                (("fg_mean_std", "prior_fg_mean_std"), "object std"),
                (("depth_mean_std",), "depth std"),
                (("psnr_mean", "max-likelihood", "nerf"), "PSNR (dB)"),
                (("fg_coverage50", "fg_coverage90"), "object interval coverage"),
            ],
            strict=True,
        ):
            for key in keys:
                # results written before 2026-12-16 file the maximum-likelihood baseline under "map"
                ys = [
                    m.get(key, m.get("map", float("nan")) if key == "max-likelihood" else float("nan"))
                    for _, m in points
                ]
                if key.startswith("prior_"):
                    ax.axhline(np.nanmean(ys), color="grey", ls="--", label="prior (no observation)")
                else:
                    ax.plot(x, ys, "o-", label=CURVE_LABELS.get(key, key))
            if "fg_coverage50" in keys:
                for nominal in (0.5, 0.9):
                    ax.axhline(nominal, color="grey", ls=":", lw=1)
                ax.set_ylim(0, 1)
            ax.set_xticks(x, labels)
            ax.set_xlabel(KIND_AXES[kind][1])
            ax.set_title(f"{kind}: {title}")
            ax.grid(alpha=0.3)
            if len(keys) > 1:
                ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@dataclass
class Figure:
    """Draw the benchmark figure from result files."""

    results: tyro.conf.Positional[Tuple[Path, ...]]
    """Result JSON files of this benchmark (their levels are merged in order)."""
    out: Path = Path("benchmarks/results/triplane.png")
    """PNG to write."""


def markdown(results: dict, args: Benchmark) -> str:
    """The averaged table."""
    head = "| observation | observed rays | " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    first = next(iter(results["levels"].values()), {"mean": {}})["mean"]
    if "prior" in first:  # no information: the unconditional prior, the same for every level
        prior_row = {
            "psnr_mean": first["prior"],
            "ssim_mean": first.get("prior_ssim"),
            **{k: first.get(f"prior_{k}") for k in PRIOR_KEYS},
        }
        cells = [f"{prior_row[k]:.3f}" if prior_row.get(k) is not None else "-" for k, _ in COLUMNS]
        lines.append("| none (unconditional prior) | 0 | " + " | ".join(cells) + " |")
    for level, data in results["levels"].items():
        m = data["mean"]
        cells = [
            f"{m.get(k, float('nan')):.3f}" if k not in ("seconds_per_sample",) else f"{m.get(k, float('nan')):.1f}"
            for k, _ in COLUMNS
        ]
        lines.append(f"| `{level}` | {m.get('observed_rays', float('nan')):.0f} | " + " | ".join(cells) + " |")
    notes = [
        f"Held-out scenes: {', '.join(results['scenes'])}; sampler {args.sampler} (temperature {args.temperature}); "
        f"N = {args.num_samples} samples, {args.steps} DDIM steps, "
        f"guidance scale {args.guidance_scale}, {args.rays_per_step} rays per guidance step, fine-tune "
        f"{args.finetune_steps} steps; max-likelihood {args.map_steps} "
        f"steps; single-scene NeRF {args.nerf_steps} steps; total {results['total_seconds']:.0f} s.",
        *args.extra,
    ]
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n"


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["figure"]:
        fig_args = tyro.cli(Figure, args=sys.argv[2:])
        merged: dict = {}
        for result in fig_args.results:
            merged.update(json.loads(result.read_text())["levels"])
        print(f"wrote {figure(merged, fig_args.out)}")
    else:
        main(tyro.cli(Benchmark))
