"""``prob3d-eval-table``: several ``ns-eval`` / ``prob3d-eval-protocol`` JSONs as one table shaped like Table 5.3.

Example: ``prob3d-eval-table nerfacto=runs/a.json nerfbusters=runs/b.json --output-path table.md`` writes ``table.md``
and ``table.csv`` (rows = methods, columns = PSNR, SSIM, LPIPS, depth, disparity, normal angles, coverage). A row is
named ``NAME=`` or, without it, by the JSON's ``method_name``. Several JSONs with one name (one per scene:
``dsds=a/dsds.json dsds=b/dsds.json``) make one row as Table 5.3 does: each JSON already holds the mean over its
frames, and the row is the mean of those over the scenes (its ``_std`` in the CSV is the spread over scenes, and
``scenes`` the count). ``null`` (undefined) values are left out of the mean. ``--panels DIR`` also writes, per evaluation image,
``render | GT | visibility | error`` PNG panels from the per-image arrays that ``prob3d-eval-protocol --render-output-path`` or
``ns-eval --render-output-path`` saved (``renders_dir`` in the JSON, or ``--renders NAME=DIR``).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import tyro

from prob3d_plugins.common.files import save_png
from prob3d_plugins.protocol.evaluate import RENDERS_DIR_NAME
from prob3d_plugins.protocol.results import load_rows, parse_run
from prob3d_plugins.protocol.tables import COLUMNS, TableError
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool


@dataclass
class EvalTableArgs:
    """Arguments of ``prob3d-eval-table``."""

    runs: tyro.conf.Positional[tuple[str, ...]]
    """Metric JSONs, each ``PATH`` or ``NAME=PATH``."""
    output_path: Path = Path("protocol_table.md")
    """The Markdown table (``.md`` is added when the name has another suffix or none); the CSV is written beside it
    with the suffix ``.csv``."""
    panels: Optional[Path] = None
    """Write per-image ``render | GT | visibility | error`` panels into this folder (one sub-folder per row)."""
    renders: tuple[str, ...] = field(default_factory=tuple)
    """Per-image arrays for rows whose JSON has no ``renders_dir``: ``NAME=DIR``."""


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


def table_paths(output_path: Path) -> tuple[Path, Path]:
    """The Markdown and CSV files of ``--output-path`` (``table`` or ``table.md``: ``table.md``, ``table.csv``)."""
    base = output_path.with_suffix("") if output_path.suffix in (".md", ".csv") else output_path
    return base.with_name(base.name + ".md"), base.with_name(base.name + ".csv")


def run(args: EvalTableArgs) -> str:
    """Build the table (and panels); returns the Markdown."""
    if not args.runs:
        raise TableError("give at least one metrics JSON")
    rows = load_rows(args.runs)
    table = markdown_table(rows)
    markdown, table_csv = table_paths(args.output_path)
    markdown.parent.mkdir(parents=True, exist_ok=True)
    markdown.write_text(table, "utf8")
    write_csv(rows, table_csv)
    if args.panels is not None:
        renders = {n: Path(p) for n, p in (parse_run(s) for s in args.renders) if n is not None}
        write_panels(rows, args.panels, renders)
    return table


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, write the table, and return the exit status (2 on bad input)."""
    args = tyro.cli(EvalTableArgs, args=argv, prog="prob3d-eval-table", description=__doc__)

    def work() -> None:
        print(run(args), end="")

    return run_tool("prob3d-eval-table", work)


entrypoint = entrypoint_for(main)
