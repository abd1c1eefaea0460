"""Table 5.3 where its effect can show: Nerfbusters fine-tunes of *converged* K-Planes bases, seeds, null controls,
and floaters measured in 3D against the exact mesh (issue 30).

For each mesh: a ``prob3d-make-scene static`` scene with a sparse one-sided training capture (``--num-train``), a
``kplanes-small`` base trained to its plateau (``--base-steps``; its eval-batch PSNR curve is reported), then every
row of :data:`ROWS` fine-tuned from that base with ``nerfbusters-kplanes-small`` for ``--finetune-steps`` steps
under each seed (same budget for every row), each scored with ``prob3d-eval-protocol --ground-truth exact
--floaters``. The DSDS activity of every fine-tune step (share of cube voxels below tau, pushed down, deleted) is read
from the run's TensorBoard events.

The table: per row the mean over scenes and seeds; paired differences (same mesh, same seed) against the base and
against ``+vis`` with 95% Student-t intervals (``*``: the interval excludes 0). ``+vis+sparsity (released)`` has no
gradient (the released sparsity acts on the binarised, detached cube) and ``fine-tune, no terms`` has neither term:
they are the null controls that show the noise of a fine-tune.

Example (about 75 minutes on an idle 2-core CPU)::

    python benchmarks/nerfbusters_kplanes_table.py --out runs/nb_kplanes --meshes bunny cow airplane
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import tyro

from prob3d_plugins.common.stats import format_interval, mean_interval, paired_difference

ROWS: dict[str, list[str]] = {
    "fine-tune, no terms (null)": ["--pipeline.model.use-visibility-loss", "False"]
    + ["--pipeline.model.cube-regulariser", "none"],
    "+vis": ["--pipeline.model.use-visibility-loss", "True", "--pipeline.model.cube-regulariser", "none"],
    "+vis+DSDS": ["--pipeline.model.use-visibility-loss", "True", "--pipeline.model.cube-regulariser", "dsds"],
    "+vis+sparsity (released, no gradient: null)": ["--pipeline.model.use-visibility-loss", "True"]
    + ["--pipeline.model.cube-regulariser", "sparsity-released"],
    "+vis+SDS (sigmoid)": ["--pipeline.model.use-visibility-loss", "True", "--pipeline.model.cube-regulariser", "sds"]
    + ["--pipeline.model.sds-activation", "sigmoid"],
    "+vis+SDS (clamp)": ["--pipeline.model.use-visibility-loss", "True", "--pipeline.model.cube-regulariser", "sds"]
    + ["--pipeline.model.sds-activation", "clamp"],
}
"""The fine-tune rows (switches of ``nerfbusters-kplanes-small``); the base itself is the first row of the table."""
BASE = "kplanes-small (base)"
METRICS: tuple[tuple[str, str, str], ...] = (
    ("psnr", "PSNR (masked)", "{:.2f}"),
    ("psnr_unmasked", "PSNR (all)", "{:.2f}"),
    ("ssim", "SSIM", "{:.3f}"),
    ("depth_mse", "Depth MSE", "{:.4f}"),
    ("disparity", "Disp.", "{:.4f}"),
    ("normals_mean", "Normal°", "{:.1f}"),
    ("coverage", "Coverage", "{:.3f}"),
    ("floater_weight_seen", "Floater wt.", "{:.4f}"),
    ("floater_volume", "Floater vol.", "{:.4f}"),
    ("surface_kept", "Surface kept", "{:.3f}"),
    ("surface_kept_object", "Object kept", "{:.3f}"),
)
"""(result key, header, format) of the table's columns."""
DIFF_METRICS = ("psnr", "floater_weight_seen", "floater_volume", "surface_kept", "coverage")
"""Columns of the paired-difference tables."""
ACTIVITY = ("dsds_below_tau", "dsds_pushed_down", "dsds_occupied_deleted")


@dataclass
class Args:
    """Table 5.3 on converged K-Planes bases (see the module docstring)."""

    out: Path = Path("runs/nb_kplanes")
    """Working folder: ``OUT/<mesh>/{scene,runs,*.json}``, ``OUT/table.md``."""
    meshes: tuple[str, ...] = ("bunny", "cow", "airplane")
    """One scene per mesh."""
    resolution: int = 64
    """Image size."""
    num_train: int = 6
    """Training views (a sparse, one-sided arc)."""
    num_eval: int = 8
    """Evaluation views (the other video)."""
    scene_seed: int = 0
    """Seed of the scenes' camera paths."""
    base_steps: int = 1500
    """Steps of the kplanes-small bases."""
    finetune_steps: int = 200
    """Steps of every fine-tune row."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds of the fine-tunes (``--machine.seed``)."""
    rows: tuple[str, ...] = (
        "+vis",
        "+vis+DSDS",
        "fine-tune, no terms (null)",
        "+vis+sparsity (released, no gradient: null)",
    )
    """Fine-tune rows (keys of :data:`ROWS`)."""
    num_cubes: int = 4
    """Cubes per step of the cube regularisers."""
    band: float = 0.1
    """Floater band (world units) of the 3D metrics."""
    threads: int = 1
    """Torch threads per training process (1 is fastest when other work shares the 2 cores)."""
    eval_only: bool = False
    """Train nothing; score what exists and build the table."""


def _sh(cmd: list[str], threads: int) -> None:
    print("+ " + shlex.join(cmd), flush=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)


def _stamp(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.replace("+", "plus_")).strip("_")[:40]


def _events(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Scalars of a run's TensorBoard events: tag -> [(step, value)]."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags().get("scalars", [])}


def _tag(events: dict, suffix: str) -> list[tuple[int, float]]:
    for tag, values in events.items():
        if tag.endswith(suffix):
            return values
    return []


def _evaluate(config: Path, metrics: Path, args: Args) -> dict:
    if not metrics.exists():
        _sh(
            ["prob3d-eval-protocol", "--load-config", str(config), "--output-path", str(metrics)]
            + ["--ground-truth", "exact", "--floaters", "--floater-band", str(args.band), "--no-lpips"],
            args.threads,
        )
    return json.loads(metrics.read_text())["results"]


def run(args: Args) -> str:
    out = args.out.resolve()
    timings: dict[str, float] = {}
    results: dict[tuple[str, str, int], dict] = {}
    curves: dict[str, list[tuple[int, float]]] = {}
    activity: dict[tuple[str, str, int], dict[str, float]] = {}
    for mesh in args.meshes:
        scene, runs = out / mesh / "scene", out / mesh / "runs"
        if not args.eval_only:
            _sh(
                ["prob3d-make-scene", "static", "--output-dir", str(scene), "--mesh", mesh]
                + ["--resolution", str(args.resolution), "--num-train", str(args.num_train)]
                + ["--num-eval", str(args.num_eval), "--seed", str(args.scene_seed), "--no-progress"],
                args.threads,
            )
        base = runs / "toy" / "kplanes-small" / "base"
        if not args.eval_only and not list((base / "nerfstudio_models").glob("*.ckpt")):
            start = time.time()
            _sh(
                ["ns-train", "kplanes-small", "--output-dir", str(runs), "--experiment-name", "toy"]
                + ["--timestamp", "base", "--max-num-iterations", str(args.base_steps)]
                + ["--machine.device-type", "cpu", "--vis", "tensorboard"]
                + ["nerfbusters-data", "--data", str(scene)],
                args.threads,
            )
            timings[f"{mesh}/base_s"] = time.time() - start
        curves[mesh] = _tag(_events(base), "Train Metrics Dict/psnr")
        results[(BASE, mesh, -1)] = _evaluate(base / "config.yml", out / mesh / "base.json", args)
    # seeds outermost: a run cut short still has every row paired on the seeds it finished
    for seed in args.seeds:
        for name in args.rows:
            for mesh in args.meshes:
                runs = out / mesh / "runs"
                base = runs / "toy" / "kplanes-small" / "base"
                stamp = f"{_stamp(name)}_s{seed}"
                run_dir = runs / "toy" / "nerfbusters-kplanes-small" / stamp
                if not args.eval_only and not list((run_dir / "nerfstudio_models").glob("*.ckpt")):
                    start = time.time()
                    _sh(
                        ["ns-train", "nerfbusters-kplanes-small", "--output-dir", str(runs)]
                        + ["--experiment-name", "toy", "--timestamp", stamp]
                        + ["--max-num-iterations", str(args.finetune_steps), "--machine.seed", str(seed)]
                        + ["--machine.device-type", "cpu", "--vis", "tensorboard"]
                        + ["--pipeline.init-checkpoint", str(base)]
                        + ["--pipeline.model.num-cubes", str(args.num_cubes), *ROWS[name]]
                        + ["nerfbusters-data", "--data", str(out / mesh / "scene")],
                        args.threads,
                    )
                    timings[f"{mesh}/{stamp}_s"] = time.time() - start
                if not list((run_dir / "nerfstudio_models").glob("*.ckpt")):
                    continue  # not trained (or cut short)
                results[(name, mesh, seed)] = _evaluate(run_dir / "config.yml", out / mesh / f"{stamp}.json", args)
                events = _events(run_dir)
                activity[(name, mesh, seed)] = {
                    key: sum(v for _, v in _tag(events, key)) / max(1, len(_tag(events, key))) for key in ACTIVITY
                }
    (out / "timings.json").write_text(json.dumps(timings, indent=2))
    text = table(args, results, curves, activity)
    (out / "table.md").write_text(text)
    return text


def table(args: Args, results: dict, curves: dict, activity: dict) -> str:
    """The Markdown tables (means, paired differences, DSDS activity, base curves)."""
    lines = [
        f"Scenes: {', '.join(args.meshes)} ({args.resolution} px, {args.num_train} one-sided training views, "
        f"{args.num_eval} evaluation views); bases: kplanes-small, {args.base_steps} steps; fine-tunes: "
        f"nerfbusters-kplanes-small, {args.finetune_steps} steps, seeds {list(args.seeds)}, {args.num_cubes} cubes; "
        f"floater band {args.band} world units. Exact ground truth.",
        "",
        "| Row | n | " + " | ".join(h for _, h, _ in METRICS) + " |",
        "|---|---|" + "---|" * len(METRICS),
    ]
    for name in (BASE, *args.rows):
        runs = [r for (row, _, _), r in results.items() if row == name]
        if not runs:
            continue
        cells = []
        for key, _, fmt in METRICS:
            mean, half = mean_interval([r.get(key) for r in runs])
            cells.append("n/a" if mean != mean else fmt.format(mean))
        lines.append(f"| {name} | {len(runs)} | " + " | ".join(cells) + " |")
    for ref_name, ref_of in (
        (BASE, lambda mesh, seed: results.get((BASE, mesh, -1))),
        ("+vis", lambda mesh, seed: results.get(("+vis", mesh, seed))),
    ):
        lines += ["", f"Paired differences against `{ref_name}` (same scene, same seed), mean [95% t-interval]:", ""]
        lines += ["| Row | pairs | " + " | ".join(DIFF_METRICS) + " |", "|---|---|" + "---|" * len(DIFF_METRICS)]
        for name in args.rows:
            if name == ref_name:
                continue
            keys = [(mesh, seed) for (row, mesh, seed) in results if row == name]
            pairs = [(results[(name, m, s)], ref_of(m, s)) for m, s in keys if ref_of(m, s) is not None]
            cells, n = [], 0
            for key in DIFF_METRICS:
                mean, half, n = paired_difference([a.get(key) for a, _ in pairs], [b.get(key) for _, b in pairs])
                cells.append(format_interval(mean, half, "{:+.4f}" if "floater" in key else "{:+.3f}"))
            lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
    lines += ["", "DSDS activity (mean over the fine-tune's steps and runs; shares of all cube voxels):", ""]
    lines += ["| Row | " + " | ".join(ACTIVITY) + " |", "|---|" + "---|" * len(ACTIVITY)]
    for name in args.rows:
        acts = [a for (row, _, _), a in activity.items() if row == name]
        if acts and any(a[k] for a in acts for k in ACTIVITY):
            lines.append(
                f"| {name} | " + " | ".join(f"{sum(a[k] for a in acts) / len(acts):.4g}" for k in ACTIVITY) + " |"
            )
    lines += ["", "Base curves (training-batch PSNR, mean over windows of a tenth of the run):", ""]
    for mesh, curve in curves.items():
        width = max(1, len(curve) // 10)
        windows = [curve[i : i + width] for i in range(0, len(curve), width)]
        cells = ", ".join(f"{w[-1][0]}: {sum(v for _, v in w) / len(w):.2f}" for w in windows if w)
        lines.append(f"- {mesh}: {cells}")
    return "\n".join(lines) + "\n"


def main(argv: Optional[list[str]] = None) -> None:
    print(run(tyro.cli(Args, args=argv)))


if __name__ == "__main__":
    main()
