"""The samples' own object coverage read two ways from saved sample renders (``triplane_benchmark.py
--save-samples``; issue 32): the empirical-quantile interval (``fg_coverage*`` of the result files), beside what
calibrated samples would score with it at that N (``level (N - 1) / (N + 1)``), and the randomised rank's coverage
(``fg_rank_coverage*``, :func:`prob3d_plugins.common.uncertainty_metrics.sample_rank_coverage`), which is nominal for
calibrated samples at any N. Each is the mean over the instances of a level. No sampling; the renders are read only.

Example::

    python benchmarks/triplane_rank_coverage.py runs/col112s/samples_test1/default runs/col112s/samples_test1/smc \\
        --names "dps (default)" smc --out benchmarks/results/triplane_rank_coverage.md
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import tyro

from prob3d_plugins.common import uncertainty_metrics as U
from prob3d_plugins.common.errors import ConfigError, MissingFileError
from prob3d_plugins.triplane.benchmarking import level_order


@dataclass
class Args:
    samples: tyro.conf.Positional[Tuple[Path, ...]]
    """``--save-samples`` folders (one per run: ``<level>/<instance>.pt``)."""
    names: List[str] = field(default_factory=list)
    """Row names of the folders (default: each folder's name)."""
    out: Optional[Path] = None
    """Write the markdown here too."""


def scores(path: Path) -> Dict[str, float]:
    """One instance's object-pixel coverages (quantile and rank, 50% / 90%) and its number of samples."""
    saved = torch.load(path, map_location="cpu", weights_only=True)
    rgb, truth = saved["rgb"], saved["truth_rgb"]
    fg = (saved["truth_depth"] > 0)[..., None]
    out = {"n": float(rgb.shape[0])}
    for level in (0.5, 0.9):
        pct = int(round(level * 100))
        out[f"quantile{pct}"] = U.sample_interval_coverage(rgb, truth, level, fg)
        out[f"rank{pct}"] = U.sample_rank_coverage(rgb, truth, level, fg)
    return out


def main(args: Args) -> str:
    names = args.names or [p.name for p in args.samples]
    if len(names) != len(args.samples):
        raise ConfigError(f"--names gives {len(names)} names for {len(args.samples)} samples folders")
    runs: List[Dict[str, Dict[str, float]]] = []
    for folder in args.samples:
        if not folder.is_dir():
            raise MissingFileError(f"{folder}: no such samples folder (triplane_benchmark.py --save-samples)")
        per_level = {}
        for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
            rows = [scores(f) for f in sorted(sub.glob("*.pt"))]
            if rows:
                per_level[sub.name] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} | {"m": len(rows)}
        runs.append(per_level)
    levels = level_order(sorted({lv for r in runs for lv in r}))
    lines = [
        "| level | run | N | instances | own 50 / 90 (quantile) | calibrated samples would score | own 50 / 90 (rank) |",
        "|---|---|---|---|---|---|---|",
    ]
    for lv in levels:
        for name, run in zip(names, runs, strict=True):
            if lv not in run:
                continue
            r = run[lv]
            n = r["n"]
            ref = f"{0.5 * (n - 1) / (n + 1):.2f} / {0.9 * (n - 1) / (n + 1):.2f}"
            lines.append(
                f"| `{lv}` | {name} | {n:.0f} | {r['m']:.0f} | {r['quantile50']:.2f} / {r['quantile90']:.2f} | {ref} | "
                f"{r['rank50']:.2f} / {r['rank90']:.2f} |"
            )
    text = "\n".join(lines) + "\n"
    if args.out is not None:
        args.out.write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main(tyro.cli(Args))
