"""Table 5.3 (the protocol's table, thesis sec. 5.7): its columns, writing it as Markdown and CSV
(:func:`markdown_table`, :func:`write_csv`, :func:`table_paths`), per-image ``render | GT | visibility | error``
panels of its rows (:func:`panel_figure`, :func:`write_panels`), reading back a table ``prob3d-eval-table`` wrote
(:func:`table_rows`) and its headline columns as bars (:func:`table53_figure`, drawn by
``benchmarks/nerfbusters_benchmark.py figure`` and after ``reproduce``). The rows come from
:func:`prob3d_plugins.protocol.results.load_rows`.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Optional

import numpy as np

from prob3d_plugins.common import figures
from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.common.figures import cell_number, markdown_tables, new_figure
from prob3d_plugins.common.files import save_png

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
    ("floater_weight_seen", "Floater wt. ↓", "{:.4f}"),
    ("floater_volume", "Floater vol. ↓", "{:.4g}"),
    ("surface_kept", "Surface kept ↑", "{:.3f}"),
    ("surface_kept_object", "Object kept ↑", "{:.3f}"),
)
"""(key, header, format) of the table's columns, in Table 5.3's order, then the 3D floater metrics of
:mod:`prob3d_plugins.protocol.floaters` (``prob3d-eval-protocol --floaters``; exact-mesh scenes only)."""


class TableError(Prob3dError, ValueError):
    """Bad input to the table builder (its message is the CLI's one-line error)."""


def _cell(results: dict, key: str, fmt: str) -> str:
    value = results.get(key)
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return fmt.format(value)


def markdown_table(rows: list[tuple[str, dict]]) -> str:
    """Table 5.3-shaped Markdown (columns absent from every run are dropped)."""
    cols = [c for c in COLUMNS if any(c[0] in data["results"] for _, data in rows)]
    lines = ["| Method | " + " | ".join(c[1] for c in cols) + " |", "| --- |" + " ---: |" * len(cols)]
    for name, data in rows:
        lines.append(f"| {name} | " + " | ".join(_cell(data["results"], k, f) for k, _, f in cols) + " |")
    return "\n".join(lines) + "\n"


def write_csv(rows: list[tuple[str, dict]], path: Path) -> None:
    """One row per method, the metric keys (and their ``_std``) as columns."""
    keys = [c[0] for c in COLUMNS if any(c[0] in data["results"] for _, data in rows)]
    header = ["method"] + [x for k in keys for x in (k, f"{k}_std")] + ["scenes", "json"]
    with open(path, "w", newline="", encoding="utf8") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for name, data in rows:
            res = data["results"]
            cells = ["" if res.get(x) is None else res.get(x) for k in keys for x in (k, f"{k}_std")]
            writer.writerow([name] + cells + [data.get("scenes", 1), data["_path"]])


def table_paths(output_path: Path) -> tuple[Path, Path]:
    """The Markdown and CSV files of ``--output-path`` (``table`` or ``table.md``: ``table.md``, ``table.csv``)."""
    base = output_path.with_suffix("") if output_path.suffix in (".md", ".csv") else output_path
    return base.with_name(base.name + ".md"), base.with_name(base.name + ".csv")


VISIBILITY_LABEL = "training views seeing the pixel"
"""Colour-bar label of a panel's visibility map."""
ERROR_LABEL = "|render - GT| (RGB mean, 0-1)"
"""Colour-bar label of a panel's error map (grey: outside the evaluation mask)."""
ERROR_VMAX = 0.5
"""Top of the error colour bar (an absolute colour difference of half the range)."""


def panel_figure(arrays: dict[str, np.ndarray]):  # -> matplotlib.figure.Figure (matplotlib imported lazily)
    """``render | GT | visibility | error`` side by side, the two maps with labelled colour bars (a matplotlib figure);
    error outside the evaluation mask is grey."""
    import matplotlib

    from prob3d_plugins.common.figures import MAP_HEIGHT_PX, new_figure, show_map

    rgb, gt, vis, mask = arrays["rgb"], arrays["gt_rgb"], arrays["visibility"], arrays["mask"].astype(bool)
    err = np.abs(rgb.astype(np.float32) - gt.astype(np.float32)).mean(axis=-1) / 255.0
    height, width = rgb.shape[:2]
    h_in = max(MAP_HEIGHT_PX, height) / 100
    w_in = h_in * width / max(height, 1)
    fig = new_figure(4 * w_in + 2 * 1.3, h_in + 0.4)
    axes = fig.subplots(1, 4)
    show_map(fig, axes[0], rgb, title="render")
    show_map(fig, axes[1], gt, title="ground truth")
    vmax = float(max(vis.max(), 1))
    show_map(fig, axes[2], vis.astype(np.float32), VISIBILITY_LABEL, "viridis", 0.0, vmax, "visibility")
    cmap = matplotlib.colormaps["inferno"].with_extremes(bad="0.5")
    show_map(fig, axes[3], np.ma.masked_array(err, ~mask), ERROR_LABEL, cmap, 0.0, ERROR_VMAX, "error (in mask)")
    return fig


def write_panels(rows: list[tuple[str, dict]], out: Path, renders: dict[str, Path]) -> int:
    """Panels for every row that has per-image arrays; returns how many were written."""
    from prob3d_plugins.common.figures import figure_array
    from prob3d_plugins.protocol.evaluate import RENDERS_DIR_NAME  # imported here: evaluate imports nerfstudio

    written = 0
    for name, data in rows:
        if "_group" in data:
            print(f"prob3d-eval-table: '{name}' averages several scenes; no panels for it")
            continue
        source = renders.get(name) or (data.get("protocol") or {}).get("renders_dir")
        if source is None:
            print(f"prob3d-eval-table: no per-image arrays for '{name}' (use --renders {name}=DIR); no panels")
            continue
        source = Path(source)
        if (source / RENDERS_DIR_NAME).is_dir():
            source = source / RENDERS_DIR_NAME
        files = sorted(source.glob("*.npz"))
        if not files:
            raise TableError(f"{source}: no per-image arrays (*.npz)")
        target = out / name.replace("/", "_").replace(" ", "_")
        target.mkdir(parents=True, exist_ok=True)
        for f in files:
            with np.load(f) as arrays:
                save_png(target / f"{f.stem}.png", figure_array(panel_figure(dict(arrays))))
            written += 1
    return written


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
