"""One markdown table of several ``triplane_benchmark.py`` result files (issue 32): per level and file, the samples'
own and the predictive object coverage, both 90% widths, the predictive NLL, the posterior-mean PSNR, the seconds
per sample and the samplers' own diagnostics, each the mean over the file's instances; and, for two files given as
``--pair A B`` (same instances and levels), the paired per-instance difference of the predictive coverage and PSNR
with a 95% t-interval.

Example::

    python benchmarks/triplane_t1_table.py runs/col112s/val_t1_channel_dps.json runs/col112s/val_t1_opacity_dps.json \\
        --pair runs/col112s/val_t1_channel_dps.json runs/col112s/val_t1_opacity_dps.json
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
import tyro

from prob3d_plugins.common.stats import format_interval, paired_difference

COLUMNS = (
    ("fg_coverage50", "own 50%", 2),
    ("fg_coverage90", "own 90%", 2),
    ("fg_rank_coverage50", "own rank 50%", 2),
    ("fg_rank_coverage90", "own rank 90%", 2),
    ("fg_pred_coverage50", "pred. 50%", 2),
    ("fg_pred_coverage90", "pred. 90%", 2),
    ("fg_width90", "own 90% width", 3),
    ("fg_pred_width90", "pred. 90% width", 3),
    ("fg_pred_noise_mean", "pred. noise (object RMS)", 3),
    ("fg_pred_mixture_nll", "pred. NLL", 2),
    ("depth_pred_coverage50", "depth pred. 50%", 2),
    ("depth_pred_coverage90", "depth pred. 90%", 2),
    ("psnr_mean", "PSNR", 2),
    ("max-likelihood", "max-lik. PSNR", 2),
    ("nerf", "NeRF PSNR", 2),
    ("seconds_per_sample", "s/sample", 1),
    ("langevin_acceptance", "MALA acc.", 2),
    ("smc_min_ess", "SMC min ESS / N", 2),
    ("guidance_clipped_fraction", "trust region binds", 2),
)
"""Key, header and digits of each column (a column no file reports is left out)."""
PAIRED = ("fg_pred_coverage50", "fg_pred_coverage90", "fg_coverage90", "psnr_mean")
"""Scores of the paired comparison."""


@dataclass
class Args:
    files: tyro.conf.Positional[Tuple[Path, ...]]
    """Result files of ``triplane_benchmark.py`` (``--out``)."""
    pair: Tuple[Path, ...] = ()
    """Two of them to compare instance by instance (B minus A)."""
    out: Optional[Path] = None
    """Write the markdown here too."""
    names: List[str] = field(default_factory=list)
    """Row names of the files (default: each file's stem)."""
    samples: List[Path] = field(default_factory=list)
    """The files' ``--save-samples`` folders of the sampler (``<folder>/<level>/<scene>.pt``), in the files' order:
    adds the mean rendered opacity of the samples on the true object pixels and on the background."""


def opacity_means(folder: Path, level: str) -> tuple[float, float]:
    """Mean rendered opacity (accumulation) of the saved samples of ``level`` on the true object pixels (true depth
    > 0) and on the others, averaged over the instances (NaN when the renders hold no accumulation)."""
    import torch

    obj, bg = [], []
    for f in sorted((folder / level.replace("/", "_").replace("+", "_")).glob("*.pt")):
        data = torch.load(f)
        if "accumulation" not in data:
            continue
        fg = data["truth_depth"] > 0
        obj.append(float(data["accumulation"][:, fg].mean()))
        bg.append(float(data["accumulation"][:, ~fg].mean()))
    return (float(np.mean(obj)), float(np.mean(bg))) if obj else (float("nan"), float("nan"))


def _cell(value: Optional[float], digits: int) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def table(args: Args) -> str:
    docs = [json.loads(p.read_text()) for p in args.files]
    names = args.names or [p.stem for p in args.files]
    levels: List[str] = []
    for doc in docs:
        levels += [lv for lv in doc["levels"] if lv not in levels]
    used = [c for c in COLUMNS if any(c[0] in d["levels"][lv]["mean"] for d in docs for lv in d["levels"])]
    folders = list(args.samples) + [None] * (len(docs) - len(args.samples))
    extra = ["object opacity", "background opacity"] if args.samples else []
    lines = []
    for level in levels:
        header = [h for _, h, _ in used] + extra
        lines += [f"### `{level}`", "", "| run | n | " + " | ".join(header) + " |"]
        lines.append("|---|---|" + "---|" * len(header))
        for name, doc, folder in zip(names, docs, folders, strict=True):
            if level not in doc["levels"]:
                continue
            mean = doc["levels"][level]["mean"]
            n = len(doc["levels"][level]["per_scene"])
            cells = [_cell(mean.get(k), d) for k, _, d in used]
            if extra:
                cells += [_cell(v, 3) for v in (opacity_means(folder, level) if folder else (None, None))]
            lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
        lines.append("")
    if len(args.pair) == 2:
        a, b = (json.loads(p.read_text()) for p in args.pair)
        lines += [
            f"Paired differences, `{args.pair[1].stem}` minus `{args.pair[0].stem}`, over instances: mean "
            "[95% t-interval] (`*`: the interval excludes 0).",
            "",
            "| level | pairs | " + " | ".join(PAIRED) + " |",
            "|---|---|" + "---|" * len(PAIRED),
        ]
        for level in levels:
            if level not in a["levels"] or level not in b["levels"]:
                continue
            ra = {r["scene"]: r for r in a["levels"][level]["per_scene"]}
            rb = {r["scene"]: r for r in b["levels"][level]["per_scene"]}
            common = sorted(set(ra) & set(rb))
            cells = []
            for key in PAIRED:
                xa = np.array([ra[s].get(key, np.nan) for s in common], dtype=float)
                xb = np.array([rb[s].get(key, np.nan) for s in common], dtype=float)
                diff, half, _ = paired_difference(xb, xa)
                cells.append(format_interval(diff, half))
            lines.append(f"| `{level}` | {len(common)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> None:
    args = tyro.cli(Args, args=argv)
    text = table(args)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
