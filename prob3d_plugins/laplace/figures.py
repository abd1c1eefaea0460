"""Figures of the deduced uncertainty's benchmark (``benchmarks/uncertainty_benchmark.py``): its headline, depth AUSE
and Spearman of every uncertainty on every scene/method, as grouped bars (:func:`summary_figure`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prob3d_plugins.common import figures
from prob3d_plugins.common.errors import DataError
from prob3d_plugins.common.figures import new_figure


class NothingToDrawError(DataError):
    """A results document with no scene/method to draw."""


SUMMARY_PANELS = (
    ("ause", "depth AUSE (RMSE, scene units) ↓"),
    ("spearman", "Spearman(uncertainty, |depth error|) ↑"),
)
"""(metric, axis label) of the panels of :func:`summary_figure`."""


def summary_figure(results: dict, path: Path) -> Path:
    """The headline of ``uncertainty.json`` as grouped bars: per panel (:data:`SUMMARY_PANELS`), one group per
    scene/method and one bar per depth uncertainty (ours first, then the baselines; ``ensembleN`` as ``ensemble``)."""
    if not results:
        raise NothingToDrawError("no results to draw")
    groups = list(results)

    def kind(name: str) -> str:
        return "ensemble" if name.startswith("ensemble") else name

    kinds: list[str] = []
    for r in results.values():
        kinds += [kind(n) for n in r["depth"] if kind(n) not in kinds]
    fig = new_figure(4.5 * len(SUMMARY_PANELS) + 1.5, 3.6)
    axes = fig.subplots(1, len(SUMMARY_PANELS))
    width = 0.8 / len(kinds)
    for ax, (metric, label) in zip(axes, SUMMARY_PANELS, strict=True):
        for j, k in enumerate(kinds):
            values = []
            for g in groups:
                rows = {kind(n): row for n, row in results[g]["depth"].items()}
                values.append(float(rows[k][metric]) if k in rows and metric in rows[k] else float("nan"))
            x = np.arange(len(groups)) + (j - (len(kinds) - 1) / 2) * width
            ax.bar(x, values, width, label=k, color=f"C{j % 10}")
        ax.set_xticks(np.arange(len(groups)), groups, fontsize=7, rotation=15)
        ax.set_title(label, fontsize=9)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(axis="y", labelsize=7)
    axes[-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle("Deduced (Laplace) depth uncertainty against exact GT, scored eval views", fontsize=9)
    return figures.save_figure(fig, path)
