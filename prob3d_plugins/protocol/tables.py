"""Table 5.3 (the protocol's table, thesis sec. 5.7): its columns, reading back a table ``prob3d-eval-table`` wrote
(:func:`table_rows`) and its headline columns as bars (:func:`table53_figure`, drawn by
``benchmarks/nerfbusters_benchmark.py figure`` and after ``reproduce``).
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Optional

from prob3d_plugins.common import figures
from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.common.figures import cell_number, markdown_tables, new_figure

COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("psnr", "PSNR ↑", "{:.2f}"),
    ("ssim", "SSIM ↑", "{:.4f}"),
    ("lpips", "LPIPS ↓", "{:.4f}"),
    ("depth_mse", "Depth ↓", "{:.4g}"),
    ("disparity", "Disp. ↓", "{:.4g}"),
    ("normals_mean", "Mean° ↓", "{:.2f}"),
    ("normals_median", "Median° ↓", "{:.2f}"),
    ("normals_11.25", "% 11.25° ↑", "{:.3f}"),
    ("normals_22.5", "% 22.5° ↑", "{:.3f}"),
    ("normals_30", "% 30° ↑", "{:.3f}"),
    ("coverage", "Coverage ↑", "{:.3f}"),
    ("psnr_unmasked", "PSNR (unmasked) ↑", "{:.2f}"),
)
"""(key, header, format) of the table's columns, in Table 5.3's order."""


class TableError(Prob3dError, ValueError):
    """Bad input to the table builder (its message is the CLI's one-line error)."""


TABLE53_PANELS: tuple[tuple[str, str, bool], ...] = (
    ("psnr", "PSNR in mask (dB) ↑", False),
    ("ssim", "SSIM in mask ↑", False),
    ("depth_mse", "depth MSE (normalised units²) ↓", True),
    ("normals_mean", "mean normal error (°) ↓", False),
    ("coverage", "coverage (fraction of visible pixels) ↑", False),
)
"""(result key, axis label, log scale) of the panels of :func:`table53_figure`, Table 5.3's headline columns."""


def table53_figure(rows: dict[str, dict[str, Optional[float]]], path: Path, title: str = "") -> Path:
    """Table 5.3 as bars: one panel per headline metric (:data:`TABLE53_PANELS`), one bar per row, the rows in the
    table's order; ``rows`` is ``{row name: results}`` (``ns-eval``'s result keys; None or missing: no bar)."""
    if not rows:
        raise TableError("no rows to draw")
    names = list(rows)
    fig = new_figure(3.0 * len(TABLE53_PANELS), 1.6 + 0.22 * max(len(n) for n in names))
    axes = fig.subplots(1, len(TABLE53_PANELS))
    colours = [f"C{i % 10}" for i in range(len(names))]
    for ax, (key, label, log) in zip(axes, TABLE53_PANELS, strict=True):
        values = [rows[n].get(key) for n in names]
        shown = [float("nan") if v is None else float(v) for v in values]
        bars = ax.bar(range(len(names)), shown, color=colours)
        ax.bar_label(bars, labels=["-" if v is None else f"{v:.3g}" for v in values], fontsize=6)
        ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=7)
        ax.set_title(label, fontsize=8)
        ax.tick_params(axis="y", which="both", labelsize=7)
        if log:
            ax.set_yscale("log")
        ax.grid(axis="y", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    return figures.save_figure(fig, path)


def table_rows(path: Path, index: int = 0) -> tuple[dict[str, dict[str, Optional[float]]], Optional[str]]:
    """``({row name: results}, heading)`` of a table that ``prob3d-eval-table`` wrote: its ``.csv``, or the
    ``index``-th table with a ``Method`` column of a Markdown file (headers mapped back to the result keys)."""
    if not path.is_file():
        raise TableError(f"{path}: no such table")
    if path.suffix == ".csv":
        with path.open(newline="") as f:
            return {r["method"]: {k: cell_number(v) for k, v in r.items()} for r in csv.DictReader(f)}, None
    keys = {header: key for key, header, _ in COLUMNS}
    tables = [(h, rows) for h, rows in markdown_tables(path.read_text()) if rows and "Method" in rows[0]]
    if index >= len(tables):
        raise TableError(f"{path}: has {len(tables)} table(s) with a 'Method' column, not {index + 1}")
    heading, rows = tables[index]
    return {r["Method"]: {keys[h]: cell_number(c) for h, c in r.items() if h in keys} for r in rows}, heading
