"""Join ``uncertainty_benchmark.py`` result folders (run per method or per scene in parallel) into one, and write the
wide table of issue 33: per test pair, depth AUSE / 50% / 90% coverage of every depth uncertainty and ablation, RGB
AUSE, the chosen lambda with the MAP check, and the count of pairs where the Laplace term alone beats the weight std
and ``1 - accumulation``. The validation choice and the summary figure come from ``uncertainty_benchmark.py
--figure-only --validation-scenes ... --out OUT`` on the joined folder.

    python benchmarks/uncertainty_merge.py runs/unc33/out_kp runs/unc33/out_na_val runs/unc33/out_na_test \\
        --validation-scenes bone cube --out benchmarks/results/uncertainty_2026-12-25
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

DEPTH_COLUMNS = (
    ("ours", "Laplace alone (`depth_std`)"),
    ("ours_linearised", "linearised"),
    ("ours_predictive", "predictive"),
    ("ours_mixture", "**mixture (default)**"),
    ("mixture_no_laplace", "mixture without Laplace"),
    ("weight_std", "weight std along the ray"),
    ("one_minus_acc", "1 - accumulation"),
    ("bayes_rays", "Bayes' Rays render"),
    ("random", "random"),
    ("ensemble", "ensemble of 3 seeds"),
)
"""Depth uncertainties in the table's order: (key in the result file, column title)."""


def _cell(row: dict | None) -> str:
    if row is None:
        return "-"
    parts = [f"{row['ause']:.4f}"] + [f"{row[c]:.2f}" for c in ("cover50", "cover90") if c in row]
    return " / ".join(parts)


def _row(scores: dict, key: str) -> dict | None:
    """``scores[key]``; ``ensemble`` finds the ensemble's row whatever its size (``ensemble3``)."""
    if key == "ensemble":
        return next((v for k, v in scores.items() if k.startswith("ensemble")), None)
    return scores.get(key)


def wide_tables(results: dict, validation: list[str]) -> str:
    """Markdown: the depth table (test pairs, then validation pairs), the RGB table and the lambda / MAP table."""
    test = {k: r for k, r in results.items() if k.split(" / ")[0] not in validation}
    val = {k: r for k, r in results.items() if k.split(" / ")[0] in validation}
    head = "| pair | " + " | ".join(t for _, t in DEPTH_COLUMNS) + " |"
    rule = "|" + " --- |" * (len(DEPTH_COLUMNS) + 1)
    out = [
        "Depth: AUSE (lower is better) / share of GT depths inside the 50% / 90% intervals (Gaussian ones for stds, "
        "the mixture's own for the mixtures). Test pairs (scored once, after the choice):",
        "",
        head,
        rule,
    ]
    for group, rows in ((None, test), ("Validation pairs (the choice only):", val)):
        if group:
            out += ["", group, "", head, rule]
        for key, r in rows.items():
            out.append(f"| {key} | " + " | ".join(_cell(_row(r["depth"], k)) for k, _ in DEPTH_COLUMNS) + " |")
    wins = [
        k
        for k, r in test.items()
        if r["depth"]["ours"]["ause"] < min(r["depth"]["weight_std"]["ause"], r["depth"]["one_minus_acc"]["ause"])
    ]
    out += [
        "",
        f"The Laplace term alone beats the weight std and 1 - accumulation in depth AUSE on {len(wins)} of "
        f"{len(test)} test pairs ({', '.join(wins) or 'none'}).",
        "",
        "RGB AUSE (Spearman):",
        "",
        "| pair | Laplace (`rgb_std`) | weight std | 1 - accumulation | ensemble of 3 seeds |",
        "| --- | --- | --- | --- | --- |",
    ]
    for key, r in {**test, **val}.items():
        cells = [_row(r["rgb"], k) for k in ("ours", "weight_std", "one_minus_acc", "ensemble")]
        out.append(
            f"| {key} | "
            + " | ".join("-" if c is None else f"{c['ause']:.4f} ({c['spearman']:.2f})" for c in cells)
            + " |"
        )
    out += [
        "",
        "Prior precision (chosen on held-out training views) and the MAP check (the Newton step `H^-1 g` at the "
        "trained model in posterior stds: median, max, and the noise floor of a gradient from random batches):",
        "",
        "| pair | lambda | at an edge | curvature | MAP step median / max (stds) | noise floor (stds) | depth RMSE |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, r in {**test, **val}.items():
        out.append(
            f"| {key} | {r['prior_precision']:.3g} | {'yes' if r.get('prior_precision_at_edge') else 'no'} | "
            f"{r.get('curvature', '-')} | {r.get('map_newton_step_in_stds_median', float('nan')):.2f} / "
            f"{r.get('map_newton_step_in_stds_max', float('nan')):.1f} | "
            f"{r.get('map_noise_floor_in_stds', float('nan')):.2f} | {r['depth_rmse']:.3f} |"
        )
    return "\n".join(out) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("folders", nargs="+", type=Path, help="uncertainty_benchmark.py --out folders")
    parser.add_argument("--validation-scenes", nargs="+", default=["bone", "cube"])
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    results: dict = {}
    for folder in args.folders:
        part = json.loads((folder / "uncertainty.json").read_text())
        if set(part) & set(results):
            raise SystemExit(f"error: {folder} repeats {sorted(set(part) & set(results))}")
        results.update(part)
    order = {s: i for i, s in enumerate(args.validation_scenes)}
    results = dict(
        sorted(results.items(), key=lambda kv: (kv[0].split(" / ")[1], order.get(kv[0].split(" / ")[0], 99)))
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "uncertainty.json").write_text(json.dumps(results, indent=1, default=float))
    for folder in args.folders:
        for png in folder.glob("*_*.png"):
            if png.name != "uncertainty_summary.png":
                (args.out / png.name).write_bytes(png.read_bytes())
    (args.out / "uncertainty_wide.md").write_text(wide_tables(results, args.validation_scenes))
    print((args.out / "uncertainty_wide.md").read_text())


if __name__ == "__main__":
    main()
