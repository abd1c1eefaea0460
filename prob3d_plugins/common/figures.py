"""Figures with colour bars (matplotlib, drawn off-screen with Agg): a value map with a labelled colour bar, and the
helpers the per-image panels and the benchmark figures share.

Figures are :class:`matplotlib.figure.Figure` objects built without ``pyplot`` (no global backend switch, nothing
left open), and written atomically as PNG.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Union

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.colors import Colormap
    from matplotlib.figure import Figure

__all__ = ["DPI", "MAP_HEIGHT_PX", "figure_array", "map_figure", "new_figure", "save_figure", "save_map", "show_map"]

DPI = 100
"""Dots per inch of the written PNGs."""
MAP_HEIGHT_PX = 256
"""Displayed height of an image map (small renders are enlarged to it, nearest neighbour)."""


def new_figure(width_in: float, height_in: float) -> Figure:
    """A pyplot-free matplotlib figure (Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_array(fig: Figure) -> np.ndarray:
    """The figure drawn at :data:`DPI` as a uint8 ``[H, W, 3]`` RGB image (for :func:`prob3d_plugins.common.files.save_png`)."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def show_map(
    fig: Figure,
    ax: Axes,
    image: np.ndarray,
    label: Optional[str] = None,
    cmap: Union[str, Colormap] = "inferno",
    vmin: float = 0.0,
    vmax: Optional[float] = None,
    title: Optional[str] = None,
) -> Any:
    """Draw an image on ``ax``; a 2D ``image`` gets ``cmap`` on ``[vmin, vmax]`` and, with ``label``, a colour bar
    labelled with it (name and unit). Returns the colour bar (or None)."""
    image = np.asanyarray(image)  # keeps a masked array's mask (drawn in the colour map's "bad" colour)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    if image.ndim == 3:
        ax.imshow(image, interpolation="nearest")
        return None
    values = image.astype(np.float64)
    finite = values[np.isfinite(values)]
    top = float(finite.max()) if vmax is None and finite.size else (1.0 if vmax is None else float(vmax))
    top = top if top > vmin else vmin + 1e-12
    shown = ax.imshow(values, cmap=cmap, vmin=vmin, vmax=top, interpolation="nearest")
    if label is None:
        return None
    bar = fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.04)
    bar.set_label(label, fontsize=8)
    bar.ax.tick_params(labelsize=7)
    return bar


def map_figure(
    image: np.ndarray,
    label: str,
    cmap: str = "inferno",
    vmin: float = 0.0,
    vmax: Optional[float] = None,
    title: Optional[str] = None,
) -> Figure:
    """A 2D map with a labelled colour bar on ``[vmin, vmax]`` (default: its finite maximum)."""
    height, width = np.asarray(image).shape[:2]
    h_in = max(MAP_HEIGHT_PX, height) / DPI
    fig = new_figure(h_in * width / max(height, 1) + 1.1, h_in + (0.3 if title else 0.0))
    ax = fig.add_subplot(1, 1, 1)
    show_map(fig, ax, image, label=label, cmap=cmap, vmin=vmin, vmax=vmax, title=title)
    return fig


def save_figure(fig: Figure, path: Union[str, Path]) -> Path:
    """Write a figure as PNG (the project's one PNG writer), atomically: a temporary file renamed over ``path``."""
    from prob3d_plugins.common.files import atomic_file, save_png

    path = Path(path)
    with atomic_file(path, suffix=".png") as tmp:
        save_png(tmp, figure_array(fig))
    return path


def save_map(
    path: Union[str, Path],
    image: np.ndarray,
    label: str,
    cmap: str = "inferno",
    vmin: float = 0.0,
    vmax: Optional[float] = None,
    title: Optional[str] = None,
) -> Path:
    """:func:`map_figure` written to ``path``."""
    return save_figure(map_figure(image, label, cmap=cmap, vmin=vmin, vmax=vmax, title=title), path)


def markdown_tables(text: str) -> list[tuple[Optional[str], list[dict[str, str]]]]:
    """Every pipe table of a Markdown text (the tables the benchmarks and ``prob3d-eval-table`` write), with the
    nearest ``#`` heading above it: ``(heading, rows)``, each row ``{header: cell}`` (cells stripped of ``**``)."""
    tables: list[tuple[Optional[str], list[dict[str, str]]]] = []
    heading: Optional[str] = None
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
        is_rule = i + 1 < len(lines) and set(lines[i + 1].strip()) <= set("|-: ") and "-" in lines[i + 1]
        if line.startswith("|") and is_rule:
            headers = [c.strip() for c in line.strip("|").split("|")]
            rows, i = [], i + 2
            while i < len(lines) and lines[i].strip().startswith("|"):
                cells = [c.strip().replace("**", "") for c in lines[i].strip().strip("|").split("|")]
                rows.append(dict(zip(headers, cells, strict=False)))
                i += 1
            tables.append((heading, rows))
            continue
        i += 1
    return tables


def cell_number(cell: Optional[str]) -> Optional[float]:
    """The number in a table cell (``1,234``, ``13.05``, ``9.38e+04``); None for ``-``, empty or text."""
    if cell is None:
        return None
    try:
        return float(cell.replace(",", "").strip())
    except ValueError:
        return None
