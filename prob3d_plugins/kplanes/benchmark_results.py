"""The K-Planes benchmarks' results (``benchmarks/kplanes_benchmark.py`` runs the trainings): their Markdown tables
(:func:`training_table`, :func:`suite_table`), the held-out suite merged over processes and budgets
(:func:`merge_suites`), and the figures: test PSNR against training wall time (:func:`plot_suite`,
:func:`plot_budgets`) and PSNR and iterations at equal time (:func:`training_figure`, redrawn from a results
Markdown file by :func:`sections_from_markdown`).
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any, Sequence, Union

from prob3d_plugins.common import figures
from prob3d_plugins.common.errors import DataError
from prob3d_plugins.common.figures import cell_number, markdown_tables, new_figure
from prob3d_plugins.common.files import atomic_file


class BenchmarkResultsError(DataError):
    """Results that cannot be merged or drawn (a missing file, nothing to draw)."""


def markdown(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table; floats get 3 significant decimals where sensible."""

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4f}" if abs(v) < 1 else f"{v:.2f}" if abs(v) < 1e4 else f"{v:.3g}"
        if isinstance(v, int) and abs(v) >= 10**5:
            return f"{v:,}"
        return "-" if v is None else str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def training_table(results: Sequence[dict[str, Any]]) -> str:
    """The per-method table of a training benchmark."""
    headers = ["method", "PSNR", "SSIM", "iters", "it/s", "train s", "1st it s", "params", "peak RSS MB"]
    rows = [
        [
            r["run"],
            r["psnr"],
            r["ssim"],
            r["iterations"],
            r["it_per_s"],
            r["train_s"],
            r["first_iter_s"],
            r["params"],
            r["peak_rss_mb"],
        ]
        for r in results
    ]
    return markdown(headers, rows)


def suite_table(results: dict[str, dict[str, dict]], runs: Sequence[str]) -> str:
    """Scene x method PSNR / SSIM (and iterations), the mean over scenes and the number of scenes each method wins."""
    headers = ["scene"] + [f"{r} PSNR / SSIM (it)" for r in runs]
    rows, wins = [], {r: 0 for r in runs}
    for scene, by_run in results.items():
        if not all(r in by_run for r in runs):
            continue
        best = max(runs, key=lambda r: by_run[r]["psnr"])
        wins[best] += 1
        rows.append(
            [scene] + [f"{by_run[r]['psnr']:.2f} / {by_run[r]['ssim']:.3f} ({by_run[r]['iterations']})" for r in runs]
        )
    complete = [s for s, by_run in results.items() if all(r in by_run for r in runs)]
    if complete:
        means = [statistics.mean(results[s][r]["psnr"] for s in complete) for r in runs]
        ssims = [statistics.mean(results[s][r]["ssim"] for s in complete) for r in runs]
        rows.append(
            [f"**mean of {len(complete)}**"] + [f"{m:.2f} / {q:.3f}" for m, q in zip(means, ssims, strict=True)]
        )
        rows.append(["scenes won (PSNR)"] + [str(wins[r]) for r in runs])
    return markdown(headers, rows)


def _save_psnr_time_axes(fig: Any, ax: Any, path: Path, ylabel: str, title: str) -> None:
    """Label a PSNR-against-training-time axes and write the figure to ``path`` atomically."""
    import matplotlib.pyplot as plt

    ax.set_xlabel("training wall time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_file(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def plot_suite(results: dict[str, dict[str, dict]], runs: Sequence[str], path: Path, title: str) -> None:
    """PSNR against training wall time: one thin curve per method and scene, a thick one for the mean over scenes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = dict(zip(runs, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    for run in runs:
        curves = [by_run[run]["curve"] for by_run in results.values() if run in by_run and by_run[run].get("curve")]
        for c in curves:
            ax.plot([p["train_s"] for p in c], [p["psnr"] for p in c], color=colors[run], alpha=0.25, lw=1)
        if curves and len({len(c) for c in curves}) == 1:
            t = np.mean([[p["train_s"] for p in c] for c in curves], axis=0)
            v = np.mean([[p["psnr"] for p in c] for c in curves], axis=0)
            ax.plot(t, v, "o-", color=colors[run], lw=2.5, label=f"{run} (mean of {len(curves)})")
    _save_psnr_time_axes(fig, ax, path, "test PSNR (dB)", title)


def plot_budgets(by_budget: dict[str, dict[str, dict[str, dict]]], runs: Sequence[str], path: Path, title: str) -> None:
    """Mean test PSNR over the scenes that every method completed at every budget (one set of scenes for the whole
    figure), against training wall time: each budget's curve points (dotted, one segment per budget) and its final
    point (thick line through the budgets)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = dict(zip(runs, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    common = set.intersection(
        *({s for s, by_run in results.items() if all(r in by_run for r in runs)} for results in by_budget.values())
    )
    for run in runs:
        finals = []
        for _budget, results in sorted(by_budget.items(), key=lambda kv: float(kv[0])):
            complete = sorted(common)
            curves = [results[s][run].get("curve") or [] for s in complete]
            if curves and all(curves) and len({len(c) for c in curves}) == 1:
                t = np.mean([[p["train_s"] for p in c] for c in curves], axis=0)
                v = np.mean([[p["psnr"] for p in c] for c in curves], axis=0)
                ax.plot(t, v, ":", color=colors[run], lw=1)
            if complete:
                t_end = float(np.mean([results[s][run]["train_s"] for s in complete]))
                finals.append((t_end, float(np.mean([results[s][run]["psnr"] for s in complete])), len(complete)))
        if finals:
            label = f"{run} (mean of the {finals[0][2]} scenes run at every budget)"
            ax.plot([f[0] for f in finals], [f[1] for f in finals], "o-", color=colors[run], lw=2.5, label=label)
    _save_psnr_time_axes(fig, ax, path, "mean test PSNR (dB)", title)


TRAINING_FIGURES = ("peers", "ablation", "dynamic")
"""Equal-time training benchmarks that :func:`emit` draws with :func:`training_figure`."""


def training_figure(sections: dict[str, Sequence[dict[str, Any]]], path: Path, title: str = "") -> Path:
    """Equal wall-clock time, per benchmark section (a column): test PSNR per method (top, annotated with SSIM) and
    the training iterations it reached in the budget (bottom). ``sections`` is ``{name: [result, ...]}`` with the
    ``run``, ``psnr``, ``ssim``, ``iterations`` and ``train_s`` of :func:`run_one`'s results."""
    sections = {k: list(v) for k, v in sections.items() if v}
    if not sections:
        raise BenchmarkResultsError("no results to draw")
    fig = new_figure(0.6 + sum(1.0 + 0.75 * len(v) for v in sections.values()), 6.0)
    axes = fig.subplots(2, len(sections), squeeze=False)
    for col, (name, results) in enumerate(sections.items()):
        runs = [r["run"] for r in results]
        x = range(len(runs))
        colours = [f"C{i % 10}" for i in x]
        psnr = [float("nan") if r.get("psnr") is None else float(r["psnr"]) for r in results]
        bars = axes[0, col].bar(x, psnr, color=colours)
        axes[0, col].bar_label(
            bars,
            labels=[
                f"{p:.1f}" + ("" if r.get("ssim") is None else f"\n{r['ssim']:.3f}")
                for p, r in zip(psnr, results, strict=True)
            ],
            fontsize=6,
        )
        seconds = [r.get("train_s") for r in results if r.get("train_s") is not None]
        budget = f", {min(seconds):.0f}+ s each" if seconds else ""
        axes[0, col].set_title(f"{name}{budget}", fontsize=9)
        axes[0, col].set_ylabel("test PSNR (dB); label: PSNR, SSIM", fontsize=7)
        axes[0, col].set_xticks(list(x), [])
        axes[0, col].margins(y=0.18)
        iters = [float("nan") if r.get("iterations") is None else float(r["iterations"]) for r in results]
        axes[1, col].bar(x, iters, color=colours)
        axes[1, col].set_ylabel("iterations in the budget", fontsize=7)
        axes[1, col].set_xticks(list(x), runs, rotation=45, ha="right", fontsize=7)
        for ax in axes[:, col]:
            ax.grid(axis="y", alpha=0.3)
            ax.tick_params(axis="y", labelsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return figures.save_figure(fig, path)


def sections_from_markdown(text: str) -> dict[str, list[dict[str, Any]]]:
    """The per-method training tables of a results Markdown file written by :func:`emit` (``## peers (...)`` etc.;
    the first table under each such heading), as :func:`training_figure`'s ``sections``."""
    columns = {"method": "run", "PSNR": "psnr", "SSIM": "ssim", "iters": "iterations", "train s": "train_s"}
    sections: dict[str, list[dict[str, Any]]] = {}
    for heading, rows in markdown_tables(text):
        name = (heading or "").split(" ")[0]
        if name not in TRAINING_FIGURES or name in sections or not rows or "method" not in rows[0]:
            continue
        sections[name] = [
            {key: (r[col] if key == "run" else cell_number(r.get(col))) for col, key in columns.items()} for r in rows
        ]
    return sections


def merge_suites(inputs: Sequence[Union[str, Path]], output_path: Path, title: str = "") -> dict[str, Any]:
    """Merge suite result JSONs (runs of one budget split over several processes, and several budgets) into one table
    per budget (``output_path`` with ``.md``), the merged results (``.json``) and one PNG of mean test PSNR against
    training time over every budget (``.png``, :func:`plot_budgets`); returns ``{"<scene> @ <budget> s": results}``."""
    by_budget: dict[str, dict[str, dict[str, dict]]] = {}
    runs: list[str] = []
    for name in inputs:
        path = Path(name)
        if not path.is_file():
            raise BenchmarkResultsError(f"{path}: no such file")
        payload = json.loads(path.read_text())
        budget_s = payload.get("settings", {}).get("budget_s")  # suite-b*.json; *partial.json: each run's own
        if budget_s is None:
            budget_s = next(r["budget_s"] for by_run in payload["results"].values() for r in by_run.values())
        budget = f"{float(budget_s):g}"
        for scene, by_run in payload["results"].items():
            by_budget.setdefault(budget, {}).setdefault(scene, {}).update(by_run)
            runs.extend(r for r in by_run if r not in runs)
    out = Path(output_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tables = []
    for budget, results in sorted(by_budget.items(), key=lambda kv: float(kv[0])):
        tables.append(f"## Budget {budget} s ({len(results)} scenes)\n\n{suite_table(results, runs)}")
    merged_results = {
        f"{scene} @ {budget} s": by_run for budget, results in by_budget.items() for scene, by_run in results.items()
    }
    png = out.with_suffix(".png")
    plot_budgets(by_budget, runs, png, title)
    tables.append(f"Mean test PSNR against training wall time, every budget: `{png}`")
    out.with_suffix(".md").write_text("\n\n".join(tables) + "\n")
    out.with_suffix(".json").write_text(
        json.dumps({"inputs": [str(i) for i in inputs], "by_budget": by_budget, "png": str(png)}, indent=2)
    )
    print(f"wrote {out.with_suffix('.md')}, {png}", flush=True)
    return merged_results
