"""The metric JSONs of ``ns-eval`` and ``prob3d-eval-protocol`` as rows of Table 5.3 (:func:`load_rows`), what
``prob3d-eval-table`` (:func:`write_table`, its settings :class:`EvalTableArgs`) and
``benchmarks/real_capture_benchmark.py`` build their tables from.

A row is named ``NAME=`` or, without it, by the JSON's ``method_name``. Several JSONs with one name (one per scene)
make one row, as Table 5.3 does: each JSON already holds the mean over its frames, and the row is the mean of those
over the scenes (its ``_std`` is the spread over scenes, and ``scenes`` the count). ``null`` (undefined) values are
left out of the mean.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import tyro

from prob3d_plugins.protocol.tables import COLUMNS, TableError, markdown_table, table_paths, write_csv, write_panels

__all__ = ["EvalTableArgs", "load_rows", "parse_run", "scene_mean", "write_table"]


def parse_run(spec: str) -> tuple[Optional[str], Path]:
    """(name or None, path) of a ``PATH`` or ``NAME=PATH`` argument."""
    name, sep, path = spec.partition("=")
    return (name, Path(path)) if sep else (None, Path(spec))


def scene_mean(datas: list[dict]) -> dict:
    """Mean over scenes of each metric (each scene's value is its per-frame mean); ``_std`` = spread over scenes."""
    keys: list[str] = []
    for data in datas:
        keys += [k for k in data["results"] if k not in keys and not k.endswith("_std")]
    results: dict = {}
    for key in keys:
        values = [
            float(v)
            for v in (d["results"].get(key) for d in datas)
            if isinstance(v, (int, float)) and not math.isnan(float(v))
        ]
        results[key] = sum(values) / len(values) if values else None
        if len(datas) > 1:
            mean = results[key]
            spread = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1)) if len(values) > 1 else None
            results[f"{key}_std"] = spread
        else:
            results[f"{key}_std"] = datas[0]["results"].get(f"{key}_std")
    return results


def _read_result(path: Path) -> dict:
    """The JSON at ``path`` if it is an ``ns-eval`` / ``prob3d-eval-protocol`` result (a ``results`` mapping with at
    least one of the table's metrics); otherwise a one-line :class:`TableError` naming the file."""
    if not path.is_file():
        raise TableError(f"{path}: not found")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise TableError(f"{path}: not a JSON file ({err})") from err
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict):
        raise TableError(f"{path}: no 'results' (is it an ns-eval or prob3d-eval-protocol output?)")
    if not any(key in data["results"] for key, _, _ in COLUMNS):
        names = ", ".join(key for key, _, _ in COLUMNS[:3])
        raise TableError(
            f"{path}: its 'results' hold none of the table's metrics ({names}, ...): not an ns-eval or "
            "prob3d-eval-protocol output"
        )
    return data


def load_rows(runs: Sequence[str]) -> list[tuple[str, dict]]:
    """(row name, JSON) for each row of ``runs`` (``PATH`` or ``NAME=PATH``); JSONs sharing a name are averaged over
    scenes (:func:`scene_mean`). A file that is not a protocol result is a :class:`TableError` naming it."""
    groups: dict[str, list[dict]] = {}
    for spec in runs:
        name, path = parse_run(spec)
        data = _read_result(path)
        base = name or data.get("method_name") or path.stem
        groups.setdefault(base, []).append({**data, "_path": str(path)})
    rows: list[tuple[str, dict]] = []
    for base, datas in groups.items():
        if len(datas) == 1:
            rows.append((base, {**datas[0], "scenes": 1}))
        else:
            paths = ";".join(d["_path"] for d in datas)
            rows.append((base, {"results": scene_mean(datas), "_path": paths, "scenes": len(datas), "_group": datas}))
    return rows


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


def write_table(args: EvalTableArgs) -> str:
    """``prob3d-eval-table``'s work: the table of ``args.runs`` as Markdown and CSV (and the panels); returns the
    Markdown."""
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
