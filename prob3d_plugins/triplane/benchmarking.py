"""The posterior benchmark of the triplane-latent method (``benchmarks/triplane_benchmark.py`` is its command
line): every observation kind at increasing information on the held-out instances of a collection, scored against
the maximum-likelihood, single-scene NeRF and unconditional-prior baselines (:func:`main`); the choice of the default
sampler and predictive noise on the validation instances by the object pixels' interval coverage error
(:func:`choose_default`, :func:`coverage_error`, :func:`rank_candidates`); rescoring saved samples under other
predictive noise models and joining result files (:func:`rescore`, :func:`merge_into`); the tables and figures
(:func:`markdown`, :func:`choice_markdown`, :func:`figure`, :func:`instances_curve`).

Rows are per instance; every summary is the mean over instances with their standard deviation, min and max
(:func:`summarise`). Saved samples live at :func:`sample_file`.
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Dict, Iterable, List, Literal, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import tyro
from torch import Tensor

import prob3d_plugins.triplane.posterior_run as posterior_run
from prob3d_plugins.common import compat
from prob3d_plugins.common.errors import ConfigError
from prob3d_plugins.triplane.autodecoder import load_autodecoder
from prob3d_plugins.triplane.dataparser import load_instance_views, resolve_scene
from prob3d_plugins.triplane.decoder_noise import DecoderNoise
from prob3d_plugins.triplane.latent_prior import LatentPrior
from prob3d_plugins.triplane.observations import NOISE_MODELS, NoiseModelName, build_observation, parse_observation
from prob3d_plugins.triplane.posterior_run import (
    RESIDUAL_NAMES,
    PosteriorSettings,
    grid_suffix,
    noise_grid,
    observed_residuals,
    predictive_arguments,
    run_posterior,
    score_samples,
)
from prob3d_plugins.triplane.samplers import (
    KERNEL_PREDICTIVE_NOISE,
    SAMPLERS,
    finetune_kind,
)
from prob3d_plugins.triplane.splits import HeldoutSplit, check_scenes_in_split, heldout_instances


class BenchmarkError(ConfigError):
    """A benchmark request that cannot run: a bad candidate, a result file that does not join another, samples that
    were not saved, the test split for ``choose-default``. One line, naming the file or option."""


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
    ("fg_rank_coverage50", "object rank cov. 50%"),
    ("fg_rank_coverage90", "object rank cov. 90%"),
    ("fg_pred_coverage50", "object pred. cov. 50%"),
    ("fg_pred_coverage90", "object pred. cov. 90%"),
    ("fg_pred_mixture_nll", "object pred. NLL"),
    ("fg_width90", "object own 90% width"),
    ("fg_pred_width90", "object pred. 90% width"),
    ("depth_mean_std", "depth std"),
    ("depth_coverage50", "depth cov. 50%"),
    ("depth_coverage90", "depth cov. 90%"),
    ("depth_pred_coverage50", "depth pred. cov. 50%"),
    ("depth_pred_coverage90", "depth pred. cov. 90%"),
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
class Benchmark(PosteriorSettings):
    """Run the benchmark: the sampling options of :class:`~prob3d_plugins.triplane.posterior_run.PosteriorSettings`
    (its fields and defaults, none declared again here) on every level and instance."""

    config: tyro.conf.Positional[Path]
    """``config.yml`` of the triplane-latent run."""
    prior: tyro.conf.Positional[Path]
    """Latent prior weights."""
    levels: Tuple[str, ...] = DEFAULT_LEVELS
    """Observation levels (specs; ``+`` combines several)."""
    split: HeldoutSplit = "test"
    """Held-out instances to run: ``test`` (reported only), ``validation`` (for choosing defaults) or ``heldout``
    (all of them; for collections without validation/test roles)."""
    scenes: Optional[Tuple[str, ...]] = None
    """Instances of ``--split`` (default all of them)."""
    out: Path = Path("benchmarks/results/triplane.json")
    """All results (per scene and averaged)."""
    markdown: Optional[Path] = None
    """Also write the averaged table as markdown."""
    extra: List[str] = field(default_factory=list)
    """Notes appended to the markdown."""
    keep_existing: bool = False
    """Keep the levels already in ``--out`` (from an interrupted run, or one run with other ``--levels``: levels not
    asked for are kept too) and run only the missing ones."""
    save_samples: Optional[Path] = None
    """Keep every row's sample renders and ground truth under this folder (``<level>/<scene>.pt``), so that
    ``rescore`` can score them again under other predictive noise models without sampling again."""
    heldout_collection: Optional[Path] = None
    """Score the held-out instances of this collection instead of the run's own: one made from the run's collection
    with ``prob3d-make-scene collection ... --heldout-seed K`` (same options otherwise), whose training instances are
    the run's (checked) and whose held-out ones nobody has looked at (a fresh test split)."""


RECORDED_SETTINGS = ("steps", "guidance_scale", "rays_per_step", "finetune_steps", "map_steps", "nerf_steps")
"""Sizes a result file records (``settings``), so that ``rescore`` can write the same table notes."""


def _finite(rows: List[dict], key: str) -> List[float]:
    return [float(r[key]) for r in rows if isinstance(r.get(key), (int, float)) and np.isfinite(r[key])]


def _mean(rows: List[dict], key: str) -> float:
    vals = _finite(rows, key)
    return float(np.mean(vals)) if vals else float("nan")


def summarise(rows: List[dict]) -> dict:
    """Per score: the mean over instances, their standard deviation (``ddof`` 1; 0 for one instance), min and max."""
    keys = sorted({k for r in rows for k in r if k != "scene" and isinstance(r[k], (int, float))})
    out: dict = {"mean": {}, "std": {}, "min": {}, "max": {}}
    for k in keys:
        vals = _finite(rows, k)
        out["mean"][k] = float(np.mean(vals)) if vals else float("nan")
        out["std"][k] = float(np.std(vals, ddof=1)) if len(vals) > 1 else (0.0 if vals else float("nan"))
        out["min"][k] = float(np.min(vals)) if vals else float("nan")
        out["max"][k] = float(np.max(vals)) if vals else float("nan")
    return out


def with_heldout_collection(ad, collection: Path):
    """``ad`` reading its held-out instances from ``collection``, whose training instances must be ``ad``'s own
    (:class:`BenchmarkError` otherwise: the run would be scored against instances of another collection)."""
    from prob3d_plugins.triplane.dataparser import CollectionError, read_collection

    def training(root: Path) -> list:
        return [i for i in read_collection(root)["instances"] if i.get("split", "train") == "train"]

    try:
        theirs = training(Path(collection))
    except CollectionError as err:
        raise BenchmarkError(f"--heldout-collection: {err}") from None
    if theirs != training(ad.collection):
        raise BenchmarkError(
            f"--heldout-collection {collection}: its training instances are not those of the run's collection "
            f"{ad.collection}; make it with the run's prob3d-make-scene options plus --heldout-seed K"
        )
    return dataclasses.replace(ad, collection=Path(collection))


def resolve_scenes(ad, split: HeldoutSplit, scenes: Optional[Tuple[str, ...]]) -> List[str]:
    """The instances to run: ``scenes`` (each checked to be in ``split``) or every instance of ``split``."""
    if scenes:
        return check_scenes_in_split(ad.collection, list(scenes), split)
    return heldout_instances(ad.collection, split)


def sample_file(folder: Path, level: str, scene: str) -> Path:
    """Where ``--save-samples`` keeps one row's renders: ``folder/<level>/<scene>.pt`` (the level spec with its
    ``:``, ``=`` and ``,`` kept; ``+`` and ``/`` replaced by ``_``)."""
    return folder / level.replace("/", "_").replace("+", "_") / f"{scene}.pt"


def save_row_samples(path: Path, res) -> None:
    """One row's sample renders (``rgb [N, V, H, W, 3]``, ``z_depth [N, V, H, W]``, ``accumulation``), the query views' truth
    (``truth_rgb``, ``truth_depth``) and the samples themselves (``latents [N, C, r, r]``, to render other views
    later), for :func:`rescore` (float32; a few MB per row)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "rgb": res.renders["rgb"].float(),
            "z_depth": res.renders["z_depth"].float(),
            "accumulation": res.renders["accumulation"].float(),
            "truth_rgb": res.query.images.float(),
            "truth_depth": res.query.depths.float(),
            "latents": res.latents.float(),
            "scene": res.scene,
        },
        path,
    )


def run_level(
    ad, prior, scenes: List[str], level: str, settings, started: float, save_dir: Optional[Path] = None
) -> List[dict]:
    """One level on every scene: a row of scores per scene (baselines' PSNR/SSIM and the prior's scores merged).
    ``save_dir``: also keep each row's sample renders and truth (:func:`save_row_samples`)."""
    specs = [parse_observation(s) for s in level.split("+")]
    rows = []
    for scene in scenes:
        res = run_posterior(ad, prior, scene, specs, settings)
        if save_dir is not None:
            save_row_samples(sample_file(save_dir, level, scene), res)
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
            f"[{time.perf_counter() - started:6.0f} s] {settings.sampler} T={settings.guidance.temperature:g} "
            f"{level} {scene}: post {row['psnr_mean']:.2f} best {row['psnr_best_of_n']:.2f} "
            f"max-lik {row.get('max-likelihood', float('nan')):.2f} nerf {row.get('nerf', float('nan')):.2f} "
            f"prior {row.get('prior', float('nan')):.2f} std {row.get('mean_std', float('nan')):.4f} "
            f"object cov50/90 {row.get('fg_coverage50', float('nan')):.2f}/"
            f"{row.get('fg_coverage90', float('nan')):.2f} predictive "
            f"{row.get('fg_pred_coverage50', float('nan')):.2f}/{row.get('fg_pred_coverage90', float('nan')):.2f}",
            flush=True,
        )
    return rows


def main(args: Benchmark) -> dict:
    """Run every level on every scene; returns the results document."""
    compat.apply()
    torch.set_num_threads(1)
    ad = load_autodecoder(args.config)
    if args.heldout_collection is not None:
        ad = with_heldout_collection(ad, args.heldout_collection)
    prior = LatentPrior.load(args.prior, expected_shape=tuple(ad.latents.shape[1:]))
    scenes = resolve_scenes(ad, args.split, args.scenes)
    settings = PosteriorSettings.of(args)
    results = {
        "config": str(args.config),
        "prior": str(args.prior),
        "split": args.split,
        "collection": str(ad.collection),
        "scenes": scenes,
        "num_samples": args.num_samples,
        "sampler": args.sampler,
        "temperature": args.temperature,
        "settings": {k: getattr(args, k) for k in RECORDED_SETTINGS},
        "predictive": noise_settings(args),
        "levels": {},
    }
    if args.keep_existing and args.out.is_file():
        previous = json.loads(args.out.read_text())
        if previous.get("split", "heldout") != args.split or previous.get("scenes") != scenes:
            raise BenchmarkError(f"--keep-existing: {args.out} holds other instances ({previous.get('split')})")
        results["levels"] = dict(previous["levels"])  # every level, also those not asked for this time
        earlier = earlier_rescoring(previous)  # every level is kept, so every record of its rescoring too
        kept_noise = [{k: r.get(k) for k in results["predictive"]} for r in earlier if r["levels"]]
        kept_noise += [previous["predictive"]] if "predictive" in previous and "rescored" not in previous else []
        other = next((n for n in kept_noise if n != results["predictive"]), None)
        if other is not None:
            raise BenchmarkError(
                f"--keep-existing: {args.out}'s levels were scored with other predictive noise ({other}); "
                "pass the same noise options, or rescore them first"
            )
        if any(r["levels"] for r in earlier):
            results["rescored_levels"] = [r for r in earlier if r["levels"]]
        results["previous_seconds"] = previous.get("total_seconds", previous.get("previous_seconds", 0.0))
    started = time.perf_counter()
    for level in args.levels:
        if level in results["levels"]:
            continue
        rows = run_level(ad, prior, scenes, level, settings, started, args.save_samples)
        results["levels"][level] = {"per_scene": rows, **summarise(rows)}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))
    results["total_seconds"] = time.perf_counter() - started + results.get("previous_seconds", 0.0)
    results["levels"] = {k: results["levels"][k] for k in level_order(results["levels"], args.levels)}
    args.out.write_text(json.dumps(results, indent=2))
    if args.markdown:
        args.markdown.write_text(markdown(results, args))
    figure(results["levels"], args.out.with_suffix(".png"))
    return results


def level_order(levels: Iterable[str], asked: Sequence[str] = ()) -> List[str]:
    """``levels`` in the table's order: those of :data:`DEFAULT_LEVELS` first, in its order, then the others as
    ``asked``, then the rest as given."""
    levels = list(levels)
    rank: Dict[str, int] = {}
    for i, lv in enumerate([*DEFAULT_LEVELS, *asked, *levels]):
        rank.setdefault(lv, i)
    return sorted(set(levels), key=rank.__getitem__)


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
    "fg_pred_coverage50": "50%, predictive (samples + noise)",
    "fg_pred_coverage90": "90%, predictive (samples + noise)",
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
                (
                    ("fg_coverage50", "fg_coverage90", "fg_pred_coverage50", "fg_pred_coverage90"),
                    "object interval coverage",
                ),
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


@dataclass
class InstancesCurve:
    """How the auto-decoder's reconstruction and the posterior's lead change with the number of training instances."""

    runs: tyro.conf.Positional[Tuple[str, ...]]
    """One per collection size: ``N:AD_EVAL.json:TEST.json`` (N training instances; ``ns-eval``'s JSON of that
    auto-decoder; this benchmark's test-split result with that auto-decoder and its prior)."""
    out: Path = Path("benchmarks/results/triplane_instances.md")
    """Markdown table (the PNG beside it, same stem)."""


def instances_curve(args: InstancesCurve) -> str:
    """Table and figure of :class:`InstancesCurve`: per size, the auto-decoder's ``ns-eval`` PSNR and, per level,
    the posterior mean's PSNR, its lead over maximum likelihood and over the single-scene NeRF, and the object's
    predictive 50% / 90% coverage (means over the test instances)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for spec in args.runs:
        n, ad_eval, test = spec.split(":")
        ad = json.loads(Path(ad_eval).read_text())["results"]
        res = json.loads(Path(test).read_text())
        rows.append((int(n), float(ad["psnr"]), res))
    rows.sort(key=lambda r: r[0])
    levels = list(rows[0][2]["levels"])
    head = "| training instances | auto-decoder PSNR (ns-eval) | " + " | ".join(
        f"`{lv}` post. mean / lead over max-lik. / over NeRF / object pred. cov. 50, 90" for lv in levels
    )
    lines = [head + " |", "|" + "---|" * (len(levels) + 2)]
    for n, ad_psnr, res in rows:
        cells = []
        for lv in levels:
            m = res["levels"][lv]["mean"]
            cells.append(
                f"{m['psnr_mean']:.2f} / {m['psnr_mean'] - m['max-likelihood']:+.2f} / "
                f"{m['psnr_mean'] - m['nerf']:+.2f} / {m.get('fg_pred_coverage50', float('nan')):.2f}, "
                f"{m.get('fg_pred_coverage90', float('nan')):.2f}"
            )
        lines.append(f"| {n} | {ad_psnr:.2f} | " + " | ".join(cells) + " |")
    scenes = rows[0][2]["scenes"]
    lines += ["", f"- Test instances {', '.join(scenes)} (reported only); mean over them."]
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    ns = [r[0] for r in rows]
    axes[0].plot(ns, [r[1] for r in rows], "ko-", label="auto-decoder (ns-eval)")
    for lv in levels:
        axes[0].plot(ns, [r[2]["levels"][lv]["mean"]["psnr_mean"] for r in rows], "o-", label=f"posterior, {lv}")
        lead = [r[2]["levels"][lv]["mean"] for r in rows]
        axes[1].plot(ns, [m["psnr_mean"] - m["max-likelihood"] for m in lead], "o-", label=f"over max-lik., {lv}")
        axes[1].plot(ns, [m["psnr_mean"] - m["nerf"] for m in lead], "s--", label=f"over NeRF, {lv}")
    axes[0].set_title("PSNR (dB)")
    axes[1].set_title("posterior mean's lead (dB)")
    axes[1].axhline(0, color="k", lw=0.5)
    for ax in axes:
        ax.set_xlabel("training instances")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out.with_suffix(".png"), dpi=110)
    plt.close(fig)
    return text


SPLIT_NOTES = {
    "test": "test instances (reported only; no default was chosen on them)",
    "validation": "validation instances (the instances defaults are chosen on; not a test result)",
    "heldout": "all held-out instances of a collection without validation/test roles (not a test result: "
    "earlier defaults were chosen on them)",
}


def _cell(data: dict, key: str, digits: int = 3) -> str:
    mean = data["mean"].get(key, float("nan"))
    spread = data.get("std", {}).get(key)
    if spread is None or not np.isfinite(mean):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {spread:.{digits}f}"


def noise_settings(args: Union[Benchmark, Rescore]) -> Dict[str, Optional[float]]:
    """The predictive noise options a result file's ``pred_*`` scores follow (``predictive`` of a run,
    ``rescored`` of a rescore)."""
    keys = ("predictive_noise", "predictive_dof", "predictive_std_gain", "depth_predictive_noise")
    keys += ("depth_predictive_dof", "depth_predictive_std_gain", "predictive_residual_scale")
    return {k: getattr(args, k) for k in keys}


def markdown(results: dict, args: Benchmark) -> str:
    """The table: mean over instances +- their standard deviation."""
    head = "| observation | observed rays | " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    first = next(iter(results["levels"].values()), {"mean": {}})
    if "prior" in first["mean"]:  # no information: the unconditional prior, the same for every level
        prior_row = {"mean": {}, "std": {}}
        for stat in ("mean", "std"):
            part = first.get(stat, {})
            prior_row[stat] = {
                "psnr_mean": part.get("prior"),
                "ssim_mean": part.get("prior_ssim"),
                **{k: part.get(f"prior_{k}") for k in PRIOR_KEYS},
            }
        cells = [_cell(prior_row, k) if prior_row["mean"].get(k) is not None else "-" for k, _ in COLUMNS]
        lines.append("| none (unconditional prior) | 0 | " + " | ".join(cells) + " |")
    for level, data in results["levels"].items():
        cells = [_cell(data, k, 1 if k == "seconds_per_sample" else 3) for k, _ in COLUMNS]
        rays = data["mean"].get("observed_rays", float("nan"))
        lines.append(f"| `{level}` | {rays:.0f} | " + " | ".join(cells) + " |")
    split = results.get("split", "heldout")
    rescored_levels = {lv for r in results.get("rescored_levels", []) for lv in r["levels"]}
    notes = [
        f"Instances: {SPLIT_NOTES[split]}: {', '.join(results['scenes'])}. Cells: mean over the instances ± their "
        f"standard deviation.",
        f"Sampler {args.sampler} (temperature {args.temperature}); "
        f"N = {args.num_samples} samples, {args.steps} DDIM steps, "
        f"guidance scale {args.guidance_scale}, {args.rays_per_step} rays per guidance step, "
        + (f"fine-tune {args.finetune_steps} steps" if finetune_kind(args.sampler) else "no fine-tune")
        + f"; max-likelihood {args.map_steps} "
        f"steps; single-scene NeRF {args.nerf_steps} steps; total {results.get('total_seconds', float('nan')):.0f} s.",
        *(
            [
                ("The other levels' predictive" if rescored_levels else "Predictive")
                + f" scores as the run wrote them, with {_noise_text(results['predictive'])}."
            ]
            if "predictive" in results and "rescored" not in results and set(results["levels"]) - rescored_levels
            else []
        ),
        *(
            f"Levels {', '.join(r['levels'])}: predictive scores recomputed from the saved samples ({r['samples']}) "
            f"by an earlier rescore, with {_noise_text(r)}."
            for r in results.get("rescored_levels", [])
        ),
        *args.extra,
    ]
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n"


DEFAULT_CANDIDATES = (
    "guided",
    "tweedie:T=1",
    "tweedie:T=100",
    "tweedie:T=1000",
    "tweedie:T=10000",
    "tweedie-langevin:T=1000",
    "guided-finetune",
)
"""Samplers compared by ``choose-default``. The temperatures span 1 to 1e4 because with the default trust region
(``--max-noise-change 0.5``) the ``tweedie`` step at T = 1 to 16 is clipped at every step on the 64^2 collection
(clipped fraction 1.0 with one view: T = 1 and T = 4 gave identical samples, 2026-12-16), so only T of order 1e2 and
more lets the temperature matter; ``guided``'s tempered step is about that of T ~ 400 at mid-schedule."""
SELECTION_LEVELS = DEFAULT_LEVELS
"""Levels ``choose-default`` averages over: every level the test table reports (before 2026-12-17: views:k=1,
views:k=3 and 1% of the pixels)."""
SELECTION_CANDIDATES = ("guided-finetune", "guided", "tweedie-langevin:T=1000")
"""The samplers the 2026-12-17 choice compared (the fine-tuned, guidance-only and corrected ones)."""
NOISE_GRID = (0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2, 0.225, 0.25, 0.3, 0.35, 0.4, 0.5)
DOF_GRID = (2.0, 3.0, 5.0, 10.0)
GAIN_GRID = (1.0, 2.0, 3.0)
DEPTH_NOISE_GRID = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2)
RESIDUAL_GRID = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2)
"""Factors ``a`` of the instance-adaptive RGB noise ``a`` x the observed residual that ``choose-default`` ranks."""
"""The predictive-noise grids of the 2026-12-17 choice (RGB scales, Student-t dof, spread gains, depth scales)."""


class Candidate(NamedTuple):
    """A ``choose-default`` candidate: the sampler, its likelihood temperature, and the RGB noise model of its
    likelihood and predictive (None: the command's ``--noise-model``)."""

    sampler: str
    temperature: float = 1.0
    noise_model: Optional[NoiseModelName] = None


def parse_candidate(text: str) -> Candidate:
    """``sampler`` or ``sampler:key=value[,key=value]`` with keys ``T`` (the temperature, positive) and ``noise``
    (a :data:`~prob3d_plugins.triplane.observations.NOISE_MODELS` entry) -> :class:`Candidate`;
    :class:`BenchmarkError` with a one-line message."""
    name, _, rest = text.partition(":")
    if name not in SAMPLERS:
        raise BenchmarkError(f"unknown sampler {name!r} in candidate {text!r}; choose from {', '.join(SAMPLERS)}")
    temperature, noise_model = 1.0, None
    for item in rest.split(",") if rest else []:
        key, _, value = item.partition("=")
        if key == "T":
            try:
                temperature = float(value)
            except ValueError:
                temperature = float("nan")
            if not temperature > 0:
                raise BenchmarkError(f"candidate {text!r}: T must be a positive temperature, e.g. tweedie:T=4")
        elif key == "noise":
            if value not in NOISE_MODELS:
                raise BenchmarkError(f"candidate {text!r}: noise must be one of {', '.join(NOISE_MODELS)}")
            noise_model = value
        else:
            raise BenchmarkError(f"candidate {text!r}: write sampler:T=<temperature>,noise=<model>, e.g. dps:T=1")
    return Candidate(name, temperature, noise_model)


def coverage_error(metrics: dict, prefix: str = "fg_", suffix: str = "") -> float:
    """The object pixels' interval coverage error ``|coverage50 - 0.5| + |coverage90 - 0.9|`` (0: calibrated; NaN
    when the query views show no object pixel). ``prefix``: ``fg_`` scores the samples' own intervals,
    ``fg_pred_`` those of the predictive distribution (the samples convolved with the likelihood noise); ``suffix``
    ``_s<level>`` the predictive at one level of the noise grid."""
    keys = (f"{prefix}coverage50{suffix}", f"{prefix}coverage90{suffix}")
    if any(k not in metrics for k in keys):
        return float("nan")
    return abs(metrics[keys[0]] - 0.5) + abs(metrics[keys[1]] - 0.9)


def candidate_name(
    text: str,
    noise: float,
    dof: Optional[float] = None,
    gain: float = 0.0,
    residual: bool = False,
    fallback: Optional[float] = None,
) -> str:
    """Name of a noise-grid candidate: ``sampler@noise=<s>`` (Gaussian of one scale; ``sampler@residual=<a>``: the
    scale is ``a`` times the observed residual, with ``,noise=<s>`` the ``fallback`` scale where no RGB is
    observed), with ``,dof=<nu>`` for Student's t and ``,gain=<g>`` for a scale that grows with the samples'
    spread."""
    return (
        f"{text}@{'residual' if residual else 'noise'}={noise:g}"
        + (f",noise={fallback:g}" if fallback is not None else "")
        + (f",dof={dof:g}" if dof is not None else "")
        + (f",gain={gain:g}" if gain else "")
    )


def _candidate(
    sampler: str,
    temperature: float,
    noise: Optional[float],
    per_level: dict,
    suffix: Union[str, Dict[str, str]] = "",
    dof: Optional[float] = None,
    prefix: str = "fg_pred_",
    error_key: str = "coverage_error",
    gain: float = 0.0,
    residual: Optional[float] = None,
    noise_model: Optional[str] = None,
) -> dict:
    """A ranked entry of :func:`choose_default`: the rows' ``<error_key><suffix>`` summarised over levels and
    instances (``suffix`` ``_s<level>[_t<dof>]``: the same samples' predictive with that noise, :func:`grid_suffix`;
    ``prefix`` ``depth_pred_`` with ``error_key`` ``depth_coverage_error`` for the depth noise; a dict: each level's
    own suffix)."""
    sfx = suffix if isinstance(suffix, dict) else dict.fromkeys(per_level, suffix)
    rows = [(lv, r) for lv, v in per_level.items() for r in v["per_scene"]]
    errors = [r.get(f"{error_key}{sfx[lv]}", float("nan")) for lv, r in rows]
    errors = [e for e in errors if np.isfinite(e)] or [float("inf")]
    levels = per_level
    if any(sfx.values()) or error_key != "coverage_error":  # only the coverage columns differ from the plain levels
        levels = {
            lv: {"mean": {f"{prefix}coverage{n}": v["mean"].get(f"{prefix}coverage{n}{sfx[lv]}") for n in (50, 90)}}
            for lv, v in per_level.items()
        }
    worst = [v["mean"].get(f"{error_key}{sfx[lv]}", float("nan")) for lv, v in per_level.items()]
    return {
        "sampler": sampler,
        "temperature": temperature,
        "noise_model": noise_model,
        "predictive_noise": noise,
        "predictive_dof": dof,
        "predictive_std_gain": gain,
        "predictive_residual_scale": residual,
        "coverage_error": float(np.mean(errors)),
        "coverage_error_std": float(np.std(errors, ddof=1)) if len(errors) > 1 else 0.0,
        "worst_level_coverage_error": float(np.nanmax(worst)) if np.isfinite(worst).any() else float("inf"),
        "psnr_mean": float(np.mean([r["psnr_mean"] for _, r in rows])),
        "seconds_per_sample": float(np.mean([v["mean"]["seconds_per_sample"] for v in per_level.values()])),
        "levels": levels,
    }


def add_coverage_errors(row: dict, score: str, grids: dict) -> None:
    """Put the coverage errors :func:`choose_default` ranks by into a row: ``coverage_error`` (of the samples'
    intervals or the plain predictive, by ``score``), ``coverage_error<suffix>`` for each RGB grid noise,
    ``depth_coverage_error`` and ``depth_coverage_error<suffix>`` for each depth grid noise."""
    row["coverage_error"] = coverage_error(row, "fg_pred_" if score == "predictive" else "fg_")
    dofs, gains = grids.get("dof_grid", []), grids.get("gain_grid", [])
    for noise, dof, gain in noise_grid(grids["noise_grid"], dofs, gains):
        sfx = grid_suffix(noise, dof, gain)
        row[f"coverage_error{sfx}"] = coverage_error(row, "fg_pred_", sfx)
    for scale, dof, gain in noise_grid(grids.get("residual_grid", []), dofs, gains):
        sfx = grid_suffix(scale, dof, gain, residual=True)
        row[f"coverage_error{sfx}"] = coverage_error(row, "fg_pred_", sfx)
    row["depth_coverage_error"] = coverage_error(row, "depth_pred_")
    for noise, dof, gain in noise_grid(grids.get("depth_noise_grid", []), dofs, gains):
        sfx = grid_suffix(noise, dof, gain)
        row[f"depth_coverage_error{sfx}"] = coverage_error(row, "depth_pred_", sfx)


def rgb_observed_levels(per_level: dict) -> set:
    """The levels whose rows have an observed RGB residual (``run.RESIDUAL_KEY``, read when called): where an
    instance-adaptive noise applies. The others (depth alone) score the fallback scale ``predictive_noise``."""
    key = posterior_run.RESIDUAL_KEY
    return {lv for lv, v in per_level.items() if any(np.isfinite(r.get(key, float("nan"))) for r in v["per_scene"])}


def fallback_noise(per_level: dict, noises: Sequence[float], dof: Optional[float], gain: float) -> Optional[float]:
    """The residual candidates' RGB scale for the levels without RGB observations (:func:`rgb_observed_levels`):
    the ``noises`` entry of the lowest coverage error on those levels' rows at the same kernel and gain (the two
    parts of a residual candidate's score share no rows, so choosing them apart is choosing them together); None
    when every level observes RGB or no grid scale was scored."""
    observed = rgb_observed_levels(per_level)
    rows = [r for lv, v in per_level.items() if lv not in observed for r in v["per_scene"]]
    best, best_error = None, float("inf")
    for noise in noises:
        errors = [r.get(f"coverage_error{grid_suffix(noise, dof, gain)}", float("nan")) for r in rows]
        errors = [e for e in errors if np.isfinite(e)]
        if errors and float(np.mean(errors)) < best_error:
            best, best_error = noise, float(np.mean(errors))
    return best


def rank_candidates(doc: dict) -> None:
    """From the plain candidates' rows in ``doc["candidates"]``: add the noise-grid candidates (the same samples'
    predictive at each RGB noise, dof and gain of ``doc``'s grids), rank all by coverage error (ties: posterior-mean
    PSNR), choose; then rank the depth grid on the chosen sampler's rows (``depth_ranking``) and choose the depth
    noise the same way. Fills ``ranking``, ``chosen``, ``depth_candidates``, ``depth_ranking``."""
    plain = {k: v for k, v in doc["candidates"].items() if "@" not in k}
    dofs, gains = doc.get("dof_grid", []), doc.get("gain_grid", [])
    candidates = {}
    for text, c in plain.items():
        candidates[text] = c
        for noise, dof, gain in noise_grid(doc["noise_grid"], dofs, gains):
            candidates[candidate_name(text, noise, dof, gain)] = _candidate(
                c["sampler"],
                c["temperature"],
                noise,
                c["levels"],
                grid_suffix(noise, dof, gain),
                dof,
                gain=gain,
                noise_model=c.get("noise_model"),
            )
        observed = rgb_observed_levels(c["levels"])
        fallbacks = {  # one per kernel and gain, whatever the residual factor
            (dof, gain): fallback_noise(c["levels"], doc["noise_grid"], dof, gain)
            for _, dof, gain in noise_grid([0.0], dofs, gains)
        }
        for scale, dof, gain in noise_grid(doc.get("residual_grid", []), dofs, gains):
            fallback = fallbacks[dof, gain]
            suffix = {lv: grid_suffix(scale, dof, gain, residual=True) for lv in c["levels"]}
            if fallback is not None:  # depth alone: the fallback scale's predictive
                suffix.update({lv: grid_suffix(fallback, dof, gain) for lv in c["levels"] if lv not in observed})
            noise = fallback if fallback is not None else KERNEL_PREDICTIVE_NOISE
            entry = _candidate(
                c["sampler"],
                c["temperature"],
                noise,
                c["levels"],
                suffix,
                dof,
                gain=gain,
                residual=scale,
                noise_model=c.get("noise_model"),
            )
            if np.isfinite(entry["coverage_error"]):  # not when the candidate's samples had no latents
                candidates[candidate_name(text, scale, dof, gain, residual=True, fallback=fallback)] = entry
    doc["candidates"] = candidates
    ranking = sorted(candidates, key=lambda c: (candidates[c]["coverage_error"], -candidates[c]["psnr_mean"]))
    doc["ranking"] = ranking
    keys = (
        "sampler",
        "temperature",
        "noise_model",
        "predictive_noise",
        "predictive_dof",
        "predictive_std_gain",
        "predictive_residual_scale",
    )
    doc["chosen"] = {k: candidates[ranking[0]].get(k) for k in keys}
    best_plain = plain[ranking[0].split("@")[0]]
    depth = {}
    for noise, dof, gain in noise_grid(doc.get("depth_noise_grid", []), dofs, gains):
        entry = _candidate(
            best_plain["sampler"],
            best_plain["temperature"],
            noise,
            best_plain["levels"],
            grid_suffix(noise, dof, gain),
            dof,
            prefix="depth_pred_",
            error_key="depth_coverage_error",
            gain=gain,
        )
        depth[candidate_name("depth", noise, dof, gain)] = entry
    doc["depth_candidates"] = depth
    doc["depth_ranking"] = sorted(depth, key=lambda c: depth[c]["coverage_error"])
    top = depth[doc["depth_ranking"][0]] if depth else {}
    doc["chosen"]["depth_predictive_noise"] = top.get("predictive_noise")
    doc["chosen"]["depth_predictive_dof"] = top.get("predictive_dof")
    doc["chosen"]["depth_predictive_std_gain"] = top.get("predictive_std_gain", 0.0)


@dataclass
class ChooseDefault(Benchmark):
    """Score sampler candidates on the validation instances by object-pixel interval coverage; name the best."""

    split: HeldoutSplit = "validation"
    """Must be ``validation`` (or ``heldout`` for a collection without roles, saying so); never ``test``."""
    candidates: Tuple[str, ...] = SELECTION_CANDIDATES
    """Samplers to compare, ``name`` or ``name:T=temperature,noise=model`` (``noise``: the candidate's RGB noise
    model instead of ``--noise-model``; :data:`DEFAULT_CANDIDATES` has more)."""
    levels: Tuple[str, ...] = SELECTION_LEVELS
    """Observation levels the score is averaged over."""
    out: Path = Path("benchmarks/results/triplane_choose_default.json")
    """All results (per candidate, level and scene) and the choice."""
    score: Literal["samples", "predictive"] = "predictive"
    """Which intervals the coverage error scores: ``predictive`` (the samples convolved with the likelihood noise,
    ``fg_pred_coverage*``: the distribution of a pixel) or ``samples`` (the samples' own, ``fg_coverage*``: the
    distribution of ``render(z)``)."""
    top: Optional[int] = 25
    """Rows of the ranking's markdown (None: all; the JSON has every candidate)."""
    _: KW_ONLY
    baselines: Tuple[str, ...] = ()
    """Baselines (none by default: the choice uses only the samples' own scores)."""
    predictive_noise: Optional[float] = None
    """Noise of the plain candidates' predictive score: None, the observations' likelihood ``sigma`` (the calibrated
    levels are the ``--predictive-noise-grid`` entries)."""
    predictive_noise_grid: Tuple[float, ...] = NOISE_GRID
    """RGB noise scales ranked with each sampler (``sampler@noise=s``)."""
    predictive_dof_grid: Tuple[float, ...] = DOF_GRID
    """Student-t degrees of freedom ranked at every scale (``,dof=nu``)."""
    predictive_gain_grid: Tuple[float, ...] = GAIN_GRID
    """Spread gains ranked at every scale and kernel (``,gain=g``)."""
    depth_noise_grid: Tuple[float, ...] = DEPTH_NOISE_GRID
    """Depth noise scales ranked on the chosen sampler's samples."""
    predictive_residual_grid: Tuple[float, ...] = RESIDUAL_GRID
    """Factors of the instance-adaptive RGB noise ranked with each sampler (``sampler@residual=a``: the scale is
    ``a`` times the samples' RMS residual on the observed object rays; the rows without RGB observations score
    the ``--predictive-noise-grid`` scale that is best on them, :func:`fallback_noise`, named ``,noise=s``)."""


def choose_default(args: ChooseDefault) -> dict:
    """Run every candidate at every level on the validation instances; rank them by :func:`coverage_error` (mean
    over levels and instances; ties broken by posterior-mean PSNR). Returns and writes the results document."""
    if args.split == "test":
        raise BenchmarkError("choose-default: defaults are chosen on validation instances, never on --split test")
    candidates = [parse_candidate(c) for c in args.candidates]
    compat.apply()
    torch.set_num_threads(1)
    ad = load_autodecoder(args.config)
    prior = LatentPrior.load(args.prior, expected_shape=tuple(ad.latents.shape[1:]))
    scenes = resolve_scenes(ad, args.split, args.scenes)
    doc: dict = {
        "config": str(args.config),
        "prior": str(args.prior),
        "split": args.split,
        "scenes": scenes,
        "levels": list(args.levels),
        "num_samples": args.num_samples,
        "steps": args.steps,
        "noise_model": args.noise_model,
        "score": "mean over levels and instances of |{0}coverage50 - 0.5| + |{0}coverage90 - 0.9|".format(
            "fg_pred_" if args.score == "predictive" else "fg_"
        ),
        "noise_grid": list(args.predictive_noise_grid),
        "dof_grid": list(args.predictive_dof_grid),
        "gain_grid": list(args.predictive_gain_grid),
        "depth_noise_grid": list(args.depth_noise_grid),
        "residual_grid": list(args.predictive_residual_grid),
        "candidates": {},
    }
    if args.keep_existing and args.out.is_file():  # candidates already scored with the same instances and sizes
        previous = json.loads(args.out.read_text())
        same = ("split", "scenes", "levels", "num_samples", "steps", "score", "noise_grid")
        if (
            any(previous.get(k) != doc[k] for k in same)
            or previous.get("noise_model", "channel") != doc["noise_model"]
            or any(
                previous.get(k, []) != doc[k] for k in ("dof_grid", "gain_grid", "depth_noise_grid", "residual_grid")
            )
        ):
            raise BenchmarkError(
                f"--keep-existing: {args.out} was run with other {', '.join(same)}, noise_model or grids"
            )
        doc["candidates"] = {k: v for k, v in previous["candidates"].items() if k in args.candidates}
    started = time.perf_counter()
    for text, (sampler, temperature, noise_model) in zip(args.candidates, candidates, strict=True):
        if text in doc["candidates"]:
            continue
        noise_model = noise_model or args.noise_model
        settings = dataclasses.replace(
            PosteriorSettings.of(args), sampler=sampler, temperature=temperature, noise_model=noise_model
        )
        settings.check()
        per_level = {}
        for level_name in args.levels:
            save = args.save_samples / text if args.save_samples is not None else None
            rows = run_level(ad, prior, scenes, level_name, settings, started, save)
            for row in rows:
                add_coverage_errors(row, args.score, doc)
            per_level[level_name] = {"per_scene": rows, **summarise(rows)}
        doc["candidates"][text] = _candidate(sampler, temperature, None, per_level, noise_model=noise_model)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=2))
    doc["candidates"] = {c: doc["candidates"][c] for c in args.candidates if c in doc["candidates"]}
    rank_candidates(doc)
    doc["total_seconds"] = time.perf_counter() - started
    args.out.write_text(json.dumps(doc, indent=2))
    if args.markdown:
        args.markdown.write_text(choice_markdown(doc, args.top))
    print(f"chosen on {args.split} instances {', '.join(scenes)}: {doc['ranking'][0]}", flush=True)
    return doc


def choice_markdown(doc: dict, top: Optional[int] = None) -> str:
    """The ranking table of :func:`choose_default` (the first ``top`` candidates; default all), and the depth
    noise's ranking when a depth grid was scored."""
    levels = doc["levels"]
    prefix = "fg_pred_" if "fg_pred_" in doc["score"] else "fg_"
    head = "| candidate | coverage error (mean ± sd) | worst level | " + " | ".join(
        f"`{lv}` cov50 / cov90" for lv in levels
    )
    lines = [head + " | post. mean PSNR | s/sample |", "|" + "---|" * (len(levels) + 5)]

    def cells(c: dict, pre: str) -> list:
        return [
            f"{c['levels'][lv]['mean'][pre + 'coverage50']:.2f} / {c['levels'][lv]['mean'][pre + 'coverage90']:.2f}"
            for lv in levels
        ]

    for name in doc["ranking"][:top]:
        c = doc["candidates"][name]
        pre = prefix if "@" not in name else "fg_pred_"
        lines.append(
            f"| `{name}` | {c['coverage_error']:.3f} ± {c['coverage_error_std']:.3f} | "
            f"{c.get('worst_level_coverage_error', float('nan')):.3f} | "
            + " | ".join(cells(c, pre))
            + f" | {c['psnr_mean']:.2f} | {c['seconds_per_sample']:.1f} |"
        )
    shown = f" (the best {top} of {len(doc['ranking'])})" if top is not None and top < len(doc["ranking"]) else ""
    notes = [
        f"Instances: {SPLIT_NOTES[doc['split']]}: {', '.join(doc['scenes'])}.",
        f"Score: {doc['score']} (object pixels: true z-depth > 0); N = {doc['num_samples']} samples, "
        f"{doc['steps']} DDIM steps; total {doc.get('total_seconds', float('nan')):.0f} s{shown}.",
        f"Chosen: `{doc['ranking'][0]}`.",
    ]
    text = "\n".join(lines) + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n"
    if doc.get("depth_ranking"):
        best = doc["ranking"][0].split("@")[0]
        lines = [
            f"\nDepth noise, scored on `{best}`'s samples (object pixels' z-depth):\n",
            "| depth noise | coverage error (mean ± sd) | worst level | "
            + " | ".join(f"`{lv}` cov50 / cov90" for lv in levels)
            + " |",
            "|" + "---|" * (len(levels) + 3),
        ]
        for name in doc["depth_ranking"][:top]:
            c = doc["depth_candidates"][name]
            lines.append(
                f"| `{name}` | {c['coverage_error']:.3f} ± {c['coverage_error_std']:.3f} | "
                f"{c['worst_level_coverage_error']:.3f} | " + " | ".join(cells(c, "depth_pred_")) + " |"
            )
        text += "\n".join(lines) + f"\n\n- Chosen depth noise: `{doc['depth_ranking'][0]}`.\n"
    return text + diagnostics_markdown(doc)


DIAGNOSTICS = (
    ("fg_coverage50", "samples' own object cov. 50%", 2),
    ("fg_coverage90", "own 90%", 2),
    ("fg_pred_coverage50", "predictive (samples + likelihood noise) 50%", 2),
    ("fg_pred_coverage90", "pred. 90%", 2),
    ("fg_mean_std", "object std", 3),
    ("fg_width90", "own 90% width", 3),
    ("langevin_acceptance", "MALA acceptance (last level)", 2),
    ("langevin_step_size", "MALA step", 4),
    ("corrector_acceptance", "corrector acceptance", 2),
    ("smc_min_ess", "SMC min ESS / N", 2),
    ("smc_resamples", "SMC resamplings", 1),
    ("smc_distinct", "SMC distinct / N", 2),
    ("guidance_clipped_fraction", "trust region binds (guidance)", 2),
    ("finetune_clipped_fraction", "drift clipped (fine-tune)", 2),
)
"""Columns of :func:`diagnostics_markdown`: key of the rows, header, digits."""


def diagnostics_markdown(doc: dict) -> str:
    """Per plain candidate of a ``choose-default`` document (its samples, no grid noise), by level: the samples'
    own and the predictive object coverage, the spread, and the sampler's own diagnostics (MALA acceptance and
    step, SMC effective sample size and resamplings, how often a trust region or drift clip bound), each the mean
    over the level's instances; a column no candidate reports is left out. Empty when no plain candidate is there."""
    plain = [n for n in doc["ranking"] if "@" not in n and "levels" in doc["candidates"][n]]
    means = {
        (n, lv): doc["candidates"][n]["levels"][lv].get("mean", {})
        for n in plain
        for lv in doc["candidates"][n]["levels"]
    }
    cols = [c for c in DIAGNOSTICS if any(np.isfinite(m.get(c[0], float("nan"))) for m in means.values())]
    if not plain or not cols:
        return ""
    lines = [
        "\nSamplers' own diagnostics (mean over the level's instances; `-`: not reported by that sampler):\n",
        "| candidate | level | " + " | ".join(h for _, h, _ in cols) + " |",
        "|" + "---|" * (len(cols) + 2),
    ]
    for (name, lv), m in means.items():
        vals = [m.get(k, float("nan")) for k, _, _ in cols]
        cells = [f"{v:.{d}f}" if np.isfinite(v) else "-" for v, (_, _, d) in zip(vals, cols, strict=True)]
        lines.append(f"| `{name}` | `{lv}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


@dataclass
class Rescore:
    """Score saved sample renders again (``--save-samples``) under other predictive noise models, without sampling
    again: rewrites a benchmark or ``choose-default`` result file's rows (their predictive scores; everything else,
    baselines and timings included, is kept) and re-ranks a ``choose-default`` file."""

    results: tyro.conf.Positional[Path]
    """Result JSON of the benchmark or of ``choose-default``."""
    samples: tyro.conf.Positional[Path]
    """Its ``--save-samples`` folder (for ``choose-default``: the folder holding one sub-folder per candidate)."""
    out: Path = Path("benchmarks/results/triplane_rescored.json")
    """Result JSON to write (may be ``results`` itself)."""
    markdown: Optional[Path] = None
    """Also write the table (benchmark) or the ranking (``choose-default``) as markdown."""
    top: Optional[int] = None
    """``choose-default``: rows of the ranking's markdown (default all)."""
    extra: List[str] = field(default_factory=list)
    """Notes appended to the markdown (benchmark files)."""
    merge: Tuple[Path, ...] = ()
    """More result files of the same kind on other instances, their samples in the same ``samples`` folder: for
    ``choose-default``, of the same candidates and levels (the ranking is then over all the instances), or of the
    same instances and levels with other candidates (added to the ranking); for a
    benchmark, of the same sampler, levels and sizes (the table is then over all the instances), or of the same
    instances at other levels (added to the table). Their rows join the first file's before rescoring, in order."""
    baselines_from: Tuple[Path, ...] = ()
    """Benchmark files (merged as ``--merge`` merges) whose baseline columns (max-likelihood, NeRF, prior: PSNR,
    SSIM and the prior's sample scores) replace a benchmark file's, row by row (same level and instance; every row
    must have one). The baselines depend on the observations and the seed, not on the samples, so a run without
    ``--baselines`` can show those of another sampler's run on the same instances; the table says so."""
    keep_scores: bool = False
    """Keep every row's scores as written (no samples are read, ``samples`` is not used): only ``--merge`` and
    ``--baselines-from`` apply (``choose-default`` files are ranked again over the merged rows, with their own
    grids). For joining levels or instances of which some have no saved samples (e.g. an interrupted run continued
    with ``--keep-existing``), or rows scored with the opacity-dependent noise; the rows must already be scored with
    the same noise."""
    compact: bool = False
    """``choose-default``: leave the per-row and per-level scores of every grid entry out of the written file (the
    ranking, the choice and every candidate's summary and per-level coverage are kept): a file to commit."""
    predictive_noise: Optional[float] = None
    """RGB noise scale of a benchmark file's ``pred_*`` scores (None: each row's likelihood noise, the auto-decoder's
    as the row recorded it, else the level's likelihood ``sigma``). This and
    the five options below do not apply to a ``choose-default`` file, whose plain candidates score the likelihood's
    own Gaussian noise; its noises are the grids."""
    predictive_dof: Optional[float] = None
    """Its degrees of freedom (None: Gaussian)."""
    depth_predictive_noise: Optional[float] = None
    """Depth noise scale of the rows' ``depth_pred_*`` scores (None: as for RGB; 0.02 when nothing says)."""
    depth_predictive_dof: Optional[float] = None
    """Its degrees of freedom (None: Gaussian)."""
    predictive_noise_grid: Tuple[float, ...] = ()
    """RGB noise levels scored per row (``choose-default`` ranks them)."""
    predictive_dof_grid: Tuple[float, ...] = ()
    """Student-t degrees of freedom scored at every level of both grids besides the Gaussian."""
    depth_noise_grid: Tuple[float, ...] = ()
    """Depth noise levels scored per row (``choose-default`` ranks them on the chosen sampler)."""
    predictive_std_gain: float = 0.0
    """Growth of the rows' RGB noise scale with the samples' spread."""
    depth_predictive_std_gain: float = 0.0
    """The same for depth."""
    predictive_gain_grid: Tuple[float, ...] = ()
    """Spread gains scored at every level and kernel of both grids besides 0."""
    predictive_residual_scale: Optional[float] = None
    """Instance-adaptive RGB noise of a benchmark file's rows: with RGB observed, this times the samples' observed
    residual instead of ``--predictive-noise`` (None: one scale)."""
    predictive_residual_grid: Tuple[float, ...] = ()
    """Residual factors scored at every kernel and gain of the grids (``choose-default`` ranks them). A row without
    its ``observed_*`` residuals gets them from its saved latents, rendered with the file's auto-decoder at the
    level's observations (rebuilt from the seed); samples saved without latents cannot."""


def _level_observations(level: str) -> list:
    """Stand-ins for a level's observations with the channel and likelihood ``sigma`` :func:`predictive_noises`
    reads."""
    from types import SimpleNamespace

    out = []
    for spec in (parse_observation(s) for s in level.split("+")):
        out.append(SimpleNamespace(channel="z_depth" if spec.kind == "depth" else "rgb", sigma=spec.sigma))
    return out


def row_noise(row: dict) -> Optional[DecoderNoise]:
    """The auto-decoder noise a row was sampled with (its ``decoder_noise_rgb`` (RMS over the channels) and
    ``decoder_noise_depth``), or None."""
    if "decoder_noise_rgb" not in row:
        return None
    rgb = (float(row["decoder_noise_rgb"]),) * 3
    return DecoderNoise(rgb, float(row.get("decoder_noise_depth", float("nan"))), rgb, 0, 0, 0, 0)  # type: ignore[arg-type]


def row_residuals(ad, level: str, scene: str, latents: Tensor, seed: int = 0) -> Dict[str, float]:
    """:func:`observed_residuals` of one saved row: its level's observations rebuilt from ``seed`` (as the
    benchmark built them) on the instance's training capture, rendered from ``latents`` with ``ad``'s decoder."""
    captured = load_instance_views(ad.collection, resolve_scene(ad.collection, scene, "heldout"), "train")
    gen = torch.Generator().manual_seed(seed)
    observations = [build_observation(parse_observation(s), captured, gen) for s in level.split("+")]
    return observed_residuals(ad.model.field, latents, observations)


def rescore_rows(rows: List[dict], folder: Path, level: str, args: Rescore, plain: bool = False, ad=None) -> List[dict]:
    """Each row with its predictive scores recomputed from the saved renders (:func:`score_samples`) at the noise
    and grids of ``args``; ``plain``: the main predictive at the likelihood's own sigma, Gaussian, no gain (what a
    ``choose-default`` file's plain candidates score). The prior baseline's predictive scores are dropped (its
    samples are not saved). ``ad``: a callable returning the file's auto-decoder, for rows whose observed
    residuals (:func:`row_residuals`) are needed and not yet in the row; a ``plain`` row saved without latents
    scores no residual grid (its candidate gets no ``@residual`` entries), any other is an error."""
    main = {
        "predictive_noise": args.predictive_noise,
        "predictive_dof": args.predictive_dof,
        "predictive_std_gain": args.predictive_std_gain,
        "depth_predictive_noise": args.depth_predictive_noise,
        "depth_predictive_dof": args.depth_predictive_dof,
        "depth_predictive_std_gain": args.depth_predictive_std_gain,
        "predictive_residual_scale": args.predictive_residual_scale,
    }
    if plain:
        main = {k: 0.0 if k.endswith("gain") else None for k in main}
    settings = PosteriorSettings(
        **main,
        predictive_noise_grid=args.predictive_noise_grid,
        predictive_dof_grid=args.predictive_dof_grid,
        predictive_gain_grid=args.predictive_gain_grid,
        depth_noise_grid=args.depth_noise_grid,
        predictive_residual_grid=args.predictive_residual_grid,
    )
    needs_residuals = settings.predictive_residual_scale is not None or bool(settings.predictive_residual_grid)
    out = []
    for row in rows:
        path = sample_file(folder, level, row["scene"])
        if "fg_pred_noise_mean" in row:  # scored with one std per sample (the opacity-dependent noise)
            raise BenchmarkError(
                f"rescore: {row['scene']} at {level} was scored with the opacity-dependent noise (--noise-model "
                "opacity*), which rescore does not rebuild; run the benchmark again"
            )
        if not path.is_file():
            raise BenchmarkError(f"rescore: no saved samples {path} (run the benchmark with --save-samples)")
        saved = torch.load(path, weights_only=True)
        residuals = {k: v for k, v in row.items() if k in RESIDUAL_NAMES}
        row_settings = settings
        if needs_residuals and not residuals:  # never computed (a row without RGB, or object rays, has others)
            if "latents" in saved and ad is not None:
                residuals = row_residuals(ad(), level, row["scene"], saved["latents"])
            elif plain and settings.predictive_residual_scale is None:
                row_settings = dataclasses.replace(settings, predictive_residual_grid=())  # this candidate: no grid
            else:
                raise BenchmarkError(
                    f"rescore: {path} has no latents for the observed residuals (saved before 2026-12-17; "
                    "sample again with --save-samples)"
                )
        scores = score_samples(
            saved["rgb"],
            saved["truth_rgb"],
            saved["z_depth"],
            saved["truth_depth"],
            **predictive_arguments(_level_observations(level), row_settings, residuals, row_noise(row)),
        )
        kept = {k: v for k, v in row.items() if "pred_" not in k and not k.startswith(("coverage_error", "depth_cov"))}
        out.append({**kept, **residuals, **scores})
    return out


MERGE_SAME = ("config", "prior", "split", "sampler", "temperature", "num_samples", "settings")
"""What a benchmark file merged into another must share besides its levels."""
CHOICE_MERGE_SAME = ("config", "prior", "split", "levels", "num_samples", "steps", "score")
"""What a ``choose-default`` file merged into another must share."""


def merge_into(doc: dict, other: dict, name: str, into: str) -> None:
    """Join result file ``other`` into ``doc``, in place. Both are ``choose-default`` files (sharing
    :data:`CHOICE_MERGE_SAME`) or both benchmark files (sharing :data:`MERGE_SAME`). Of the same instances, ``other``
    adds its candidates (``choose-default``) or levels (benchmark), which ``doc`` must lack; of other instances, its
    rows are appended to ``doc``'s at every level of every candidate, which ``other`` must have. ``name``/``into``
    name the files in the one-line error."""
    choice = "candidates" in doc
    if choice != ("candidates" in other):
        raise BenchmarkError(f"{name} is a {'choose-default' if not choice else 'benchmark'} file; {into} is not")
    differ = [k for k in (CHOICE_MERGE_SAME if choice else MERGE_SAME) if other.get(k) != doc.get(k)]
    part = "candidates" if choice else "levels"
    if other["scenes"] == doc["scenes"]:  # the same instances: other candidates or levels
        if differ or set(other[part]) & set(doc[part]):
            raise BenchmarkError(f"{name} repeats {part} of {into} or differs in its {', '.join(differ) or part}")
        doc[part].update(other[part])
    else:
        if set(other["scenes"]) & set(doc["scenes"]):
            raise BenchmarkError(f"{name} repeats instances of {into}")
        if not choice and list(other["levels"]) != list(doc["levels"]):
            differ.append("levels")
        if differ:
            raise BenchmarkError(f"{name} differs from {into} in its {', '.join(differ)}")
        pairs = (
            [(t, c["levels"], other["candidates"].get(t)) for t, c in doc["candidates"].items() if "@" not in t]
            if choice
            else [("", doc["levels"], other)]
        )
        for text, levels, theirs in pairs:
            if theirs is None:
                raise BenchmarkError(f"{name} has no candidate {text}")
            for level, data in levels.items():
                data["per_scene"] = [*data["per_scene"], *theirs["levels"][level]["per_scene"]]
        doc["scenes"] = [*doc["scenes"], *other["scenes"]]
    doc["total_seconds"] = doc.get("total_seconds", 0.0) + other.get("total_seconds", 0.0)


BASELINE_COLUMNS = ("max-likelihood", "nerf", "prior")
"""The baselines whose columns ``rescore --baselines-from`` copies (PSNR, ``_ssim`` and the prior's ``prior_*``)."""


def copy_baselines(doc: dict, sources: Tuple[Path, ...]) -> None:
    """Replace the baseline columns of benchmark document ``doc``'s rows by those of the same (level, instance) rows
    of ``sources`` (benchmark files, joined as :func:`merge_into` joins them), in place; the prior's predictive
    scores are left out (:func:`rescore_rows` drops them)."""
    other = json.loads(sources[0].read_text())
    for path in sources[1:]:
        merge_into(other, json.loads(path.read_text()), f"rescore --baselines-from: {path}", str(sources[0]))
    if "candidates" in other:
        raise BenchmarkError(f"rescore --baselines-from: {sources[0]} is a choose-default file, not a benchmark file")
    found = {(lv, r["scene"]): r for lv, data in other["levels"].items() for r in data["per_scene"]}

    def is_baseline(key: str) -> bool:
        return (
            key in BASELINE_COLUMNS
            or key.endswith("_ssim")
            and key[:-5] in BASELINE_COLUMNS
            or (key.startswith("prior_") and "pred_" not in key)
        )

    for level, data in doc["levels"].items():
        for row in data["per_scene"]:
            source = found.get((level, row["scene"]))
            if source is None:
                raise BenchmarkError(f"rescore --baselines-from: no row for {level} {row['scene']}")
            for key in [k for k in row if is_baseline(k)]:
                del row[key]
            row.update({k: v for k, v in source.items() if is_baseline(k)})
    doc["baselines_from"] = [str(p) for p in sources]


def earlier_rescoring(doc: dict) -> List[dict]:
    """A benchmark file's records of earlier ``rescore`` runs, each with the levels it covers: its
    ``rescored_levels`` as they are, and its ``rescored`` entry with the file's levels (none for a choose-default
    file). ``--keep-scores`` keeps these records per level instead of one record for the joined file, whose other
    levels were scored by the runs themselves."""
    if "candidates" in doc:
        return []
    records = [dict(r) for r in doc.get("rescored_levels", [])]
    if "rescored" in doc:
        records.append({**doc["rescored"], "levels": list(doc["rescored"].get("levels", doc["levels"]))})
    return records


def rescore(args: Rescore) -> dict:
    """Rescore a result file (:class:`Rescore`); returns and writes the new document."""
    doc = json.loads(args.results.read_text())
    earlier_records = earlier_rescoring(doc)  # benchmark files' own rescoring records, with the levels each covers
    for path in args.merge:
        other = json.loads(path.read_text())
        earlier_records += earlier_rescoring(other)
        merge_into(doc, other, f"rescore --merge: {path}", str(args.results))
    if "candidates" not in doc:  # a benchmark file: merged levels in the table's order
        doc["levels"] = {lv: doc["levels"][lv] for lv in level_order(doc["levels"])}
    noise = noise_settings(args)
    loaded: list = []

    def ad():
        if not loaded:
            compat.apply()
            loaded.append(load_autodecoder(Path(doc["config"])))
        return loaded[0]

    if "candidates" in doc:  # choose-default
        if not args.keep_scores:  # the grids are the ones given here; with --keep-scores the files' own
            doc.update(
                residual_grid=list(args.predictive_residual_grid),
                noise_grid=list(args.predictive_noise_grid),
                dof_grid=list(args.predictive_dof_grid),
                gain_grid=list(args.predictive_gain_grid),
                depth_noise_grid=list(args.depth_noise_grid),
            )
        score = "predictive" if "fg_pred_" in doc["score"] else "samples"
        plain = {k: v for k, v in doc["candidates"].items() if "@" not in k}
        for text, c in plain.items():
            for level, data in c["levels"].items():
                rows = data["per_scene"]
                if not args.keep_scores:
                    rows = rescore_rows(rows, args.samples / text, level, args, plain=True, ad=ad)
                for row in rows:
                    add_coverage_errors(row, score, doc)
                c["levels"][level] = {"per_scene": rows, **summarise(rows)}
            plain[text] = _candidate(
                c["sampler"], c["temperature"], None, c["levels"], noise_model=c.get("noise_model")
            )
        doc["candidates"] = plain
        if not args.keep_scores:
            doc["rescored"] = {"samples": str(args.samples), **noise}
        rank_candidates(doc)
        text = choice_markdown(doc, args.top)
        if args.compact:
            grid_key = re.compile(r"_[sr][0-9.]+(_t[0-9.]+)?(_g[0-9.]+)?$")
            for c in plain.values():
                for data in c["levels"].values():
                    data["per_scene"] = [
                        {k: v for k, v in r.items() if not grid_key.search(k)} for r in data["per_scene"]
                    ]
                    for stat in ("mean", "std", "min", "max"):
                        data[stat] = {k: v for k, v in data[stat].items() if not grid_key.search(k)}
    else:  # benchmark
        if args.baselines_from:
            copy_baselines(doc, args.baselines_from)
        for level, data in doc["levels"].items():
            rows = (
                data["per_scene"]
                if args.keep_scores
                else rescore_rows(data["per_scene"], args.samples, level, args, ad=ad)
            )
            doc["levels"][level] = {"per_scene": rows, **summarise(rows)}
        if args.keep_scores:  # the inputs' records move to one list that says which levels each covers
            doc.pop("rescored", None)
            if earlier_records:
                doc["rescored_levels"] = earlier_records
        else:
            doc["rescored"] = {"samples": str(args.samples), **noise}
            doc.pop("rescored_levels", None)
        settings = doc.get("settings", {})
        bench = Benchmark(
            Path(doc["config"]),
            Path(doc["prior"]),
            sampler=doc["sampler"],
            temperature=doc["temperature"],
            num_samples=doc["num_samples"],
            **settings,
            extra=[
                *(
                    []
                    if args.keep_scores
                    else [
                        f"Predictive scores recomputed from the saved samples ({args.samples}) with RGB noise "
                        f"{_kernel_text(args.predictive_noise, args.predictive_dof, args.predictive_std_gain, args.predictive_residual_scale)} and depth "
                        f"noise {_kernel_text(args.depth_predictive_noise, args.depth_predictive_dof, args.depth_predictive_std_gain)}; the prior row's "
                        "predictive scores are not (its samples are not saved)."
                    ]
                ),
                *(
                    [
                        "Baseline columns (max-likelihood, NeRF, prior) from "
                        f"{', '.join(str(p) for p in args.baselines_from)}: the same observations and seed, another "
                        "sampler's run."
                    ]
                    if args.baselines_from
                    else []
                ),
                *args.extra,
            ],
        )
        text = markdown(doc, bench)
        figure(doc["levels"], args.out.with_suffix(".png"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2))
    if args.markdown:
        args.markdown.write_text(text)
    return doc


def _noise_text(noise: dict) -> str:
    """The RGB and depth noise of a ``predictive`` or ``rescored`` record, in words."""
    rgb = _kernel_text(
        noise.get("predictive_noise"),
        noise.get("predictive_dof"),
        noise.get("predictive_std_gain", 0.0),
        noise.get("predictive_residual_scale"),
    )
    depth = _kernel_text(
        noise.get("depth_predictive_noise"),
        noise.get("depth_predictive_dof"),
        noise.get("depth_predictive_std_gain", 0.0),
    )
    return f"RGB noise {rgb} and depth noise {depth}"


def _kernel_text(
    scale: Optional[float], dof: Optional[float], gain: float = 0.0, residual: Optional[float] = None
) -> str:
    kind = "Gaussian" if dof is None else f"Student t ({dof:g} dof)"
    size = "at the likelihood's sigma" if scale is None else f"scale {scale:g}"
    if residual is not None:
        size = f"scale {residual:g} x the samples' RMS residual on the observed object rays ({size} without RGB)"
    grows = f", growing with the samples' spread (gain {gain:g})" if gain else ""
    return f"{kind}, {size}{grows}"
