"""Deduced (Laplace) uncertainty scored against exact ground truth, with baselines and costs.

Runs: ``<runs>/<scene>/<method>/seed<k>/config.yml`` (``ns-train <method> --data <scene> --machine.seed k
--output-dir <runs> --experiment-name <scene> --timestamp seed<k> nerfbusters-data``). For each scene and method:

1. ``fit_posterior`` on seed 0 (``--resolution``; the curvature of the whole training set, estimated from
   ``--num-batches`` random training batches scaled to it, or over every training ray with ``--num-batches 0``), the
   prior precision chosen on held-out *training* views (about one in eight, left out of the curvature it is scored
   with); the chosen lambda, whether it lies at an end of the widened grid, and the held-out scores are in the JSON.
2. Scored on every evaluation image (none is used for the choice), on pixels with a GT surface: depth
   error ``|depth - gt|`` (ray distance, the model's own depth output) and RGB error (RMSE over channels), against
   - ours: ``depth_std`` (spatial std along the ray: the Laplace term alone, no ray-termination term),
     ``depth_std_linearised``, ``depth_std_predictive`` and ``ours_mixture`` (the predictive mixture's
     ``depth_interval_50/90``; ordered by the 90% width); for RGB the linearised ``rgb_std``;
   - ablations: ``mixture_no_laplace`` (the same mixture without the Laplace term), ``bayes_rays`` (Bayes' Rays' own
     render of the curvature, a clipped log10 std: ranking only), ``random`` (a random ranking, seed 0);
   - baselines: the std of the sample distances under the rendering weights, ``1 - accumulation``, and the std over
     an ensemble of the seeds' renders (seed 0 and whichever of seeds 1, 2 have a checkpoint; ``ensembleN`` in the
     table) - the error is always that of seed 0.
   AUSE (RMSE, :func:`prob3d_plugins.common.uncertainty_metrics.ause`; also Ilg's normalised AUSE), Spearman, and the
   fraction of GT depths inside the predicted 50% / 90% intervals (Gaussian ones for std-valued uncertainties, the
   mixture's own for ``ours_mixture``).
   With ``--validation-scenes``, :func:`choose_depth_uncertainty` picks the default among ours on those scenes
   only and :func:`selection_report` checks it against the targets on the others (``selection.json``, appended to
   ``uncertainty.md``)::

       python benchmarks/uncertainty_benchmark.py --runs RUNS --scenes bone cube demo cow airplane \
           --methods kplanes-small nerfacto --validation-scenes bone cube --out benchmarks/results/uncertainty
3. Costs: the Hessian pass per training batch and in all, one training step (loss forward + backward on one batch,
   no optimiser step), one ordinary render (``get_outputs_for_camera``) and one uncertainty render of an image.

Writes ``<out>/uncertainty.json``, ``<out>/uncertainty.md`` and per scene/method ``<out>/<scene>_<method>.png``
(sparsification curves of the depth error: ours, baselines, oracle; and the depth-error map next to the depth-std
map of the scored view with the most unseen surface).

Also ``<out>/uncertainty_summary.png``, the headline as bars: depth AUSE and Spearman of every uncertainty on every
scene/method (:func:`summary_figure`); ``--figure-only`` redraws it from ``<out>/uncertainty.json`` without running.

``python benchmarks/uncertainty_benchmark.py --runs outputs/bench/runs --scenes demo cow airplane
--methods kplanes-small --out benchmarks/results/uncertainty``

``python benchmarks/uncertainty_benchmark.py --figure-only --out benchmarks/results/uncertainty``

Clean-up against Nerfbusters (``--cleanup-runs``): on the runs of ``nerfbusters_benchmark.py reproduce`` (``NB``,
one-sided training capture, exact GT), fits ``prob3d-uncertainty`` on each scene's untouched nerfacto checkpoint,
writes ``prob3d-uncertainty-clean`` runs at each ``--thresholds`` value, scores them and the untouched checkpoint
with ``prob3d-eval-protocol`` (``--downscale-factor`` as the reproduce table), and puts them beside that benchmark's
``+vis+DSDS`` fine-tune of the same checkpoint, with the time each took (fit + clean against the fine-tune's
``ns-train``): ``<out>/cleanup.md``, ``<out>/cleanup.json``.

``python benchmarks/uncertainty_benchmark.py --cleanup-runs runs/nb --meshes bunny cow airplane --out DIR``

The fair race (issue 33 item 5, :func:`race`): on converged K-Planes bases with floaters and their 1000-step
``+vis+DSDS`` fine-tunes (``nerfbusters_kplanes_table.py --rows +vis+DSDS --seeds 0 --finetune-steps 1000``, one
folder of validation meshes, one of test meshes), the clean-up threshold matched to the fine-tune's coverage and the
best-PSNR one are chosen on the validation meshes; the test meshes are then scored once at those and the default,
with the 3D floater mass and surface kept, and the wall time of each row's commands::

    python benchmarks/uncertainty_benchmark.py --race-validation runs/race/val --validation-meshes bone cube \
        --race-test runs/race/test --meshes bunny cow airplane \
        --thresholds 0.05 0.1 0.2 0.3 0.5 0.7 0.9 0.95 --out DIR

``--side-by-side THRESHOLD`` (with ``--cleanup-runs``) times, back to back per scene, the ``+vis+DSDS`` fine-tune and
one ``prob3d-uncertainty-clean`` process that fits the posterior itself (:func:`side_by_side`).

With ``--validation-runs VAL`` (the same benchmark's runs on other meshes, ``--validation-meshes``), every
``--thresholds`` value is run on the validation scenes only, the one with the best mean unmasked PSNR there is chosen,
and only it is scored on the test scenes (``<out>/cleanup_validated.md``)::

    python benchmarks/uncertainty_benchmark.py --validation-runs runs/nbval --validation-meshes bone cube \
        --cleanup-runs runs/nb --meshes bunny cow airplane \
        --thresholds 0.05 0.1 0.2 0.3 0.4 0.5 0.6 0.7 0.8 0.9 0.95 --out DIR
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from prob3d_plugins.common import uncertainty_metrics as U
from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.laplace.figures import summary_figure


def _time(fn, repeat: int = 1) -> float:
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


def _train_step_seconds(pipeline, repeat: int = 3) -> float:
    pipeline.train()

    def step():
        _, loss_dict, _ = pipeline.get_train_loss_dict(0)
        sum(loss_dict.values()).backward()
        pipeline.zero_grad(set_to_none=True)

    step()  # warm-up
    seconds = _time(step, repeat)
    pipeline.eval()
    return seconds


def _score(err, mean_pred, truth, stds: dict, others: dict, intervals: dict | None = None) -> dict:
    """Per uncertainty: AUSE, Ilg's normalised AUSE, Spearman; for std-valued ones the fraction of ``truth`` inside
    the Gaussian 50% / 90% intervals around ``mean_pred``, or, for a name in ``intervals`` (``{name: {level:
    (lo, hi)}}``), inside those intervals."""
    intervals = intervals or {}
    out = {}
    for name, s in {**stds, **others}.items():
        row = {"ause": U.ause(err, s), "ause_norm": U.ause_normalised(err, s), "spearman": U.spearman(s, err)}
        if name in intervals and truth is not None:
            for level, (lo, hi) in intervals[name].items():
                row[f"cover{round(100 * level)}"] = float(np.mean((truth >= lo) & (truth <= hi)))
        elif name in stds and truth is not None:
            row["cover50"] = U.interval_coverage(truth, mean_pred, s, 0.5)
            row["cover90"] = U.interval_coverage(truth, mean_pred, s, 0.9)
        out[name] = row
    return out


def evaluate(run_dir: Path, resolution: int, num_batches: int) -> dict:
    from prob3d_plugins.laplace.methods import load_pipeline
    from prob3d_plugins.laplace.posterior import fit_posterior
    from prob3d_plugins.laplace.render import render_uncertainty
    from prob3d_plugins.protocol.evaluate import ProtocolEvaluator

    _, pipeline, _ = load_pipeline(run_dir / "seed0" / "config.yml")
    model = pipeline.model
    dataset = pipeline.datamanager.eval_dataset
    n_eval = len(dataset)
    scored = tuple(range(n_eval))
    start = time.perf_counter()
    posterior = fit_posterior(pipeline, resolution, num_batches or None)
    batch_size = pipeline.datamanager.config.train_num_rays_per_batch
    fit_seconds = time.perf_counter() - start
    evaluator = ProtocolEvaluator(dataset, "cpu", use_lpips=False)
    n_train = len(evaluator.training_cameras.w2c)
    costs = {
        "hessian_pass_s": posterior.info["hessian_seconds"],
        "hessian_per_batch_s": posterior.info["hessian_seconds"] * batch_size / posterior.num_rays,
        "prior_selection_s": posterior.info["selection_seconds"],
        "fit_total_s": fit_seconds,
        "train_step_s": _train_step_seconds(pipeline),
    }
    cam0 = dataset.cameras[scored[0] : scored[0] + 1].to(model.device)
    model.eval()
    costs["render_s"] = _time(lambda: model.get_outputs_for_camera(cam0), 2)
    renders, gts = {}, {}
    for i in scored:
        renders[i] = render_uncertainty(model, dataset.cameras[i : i + 1].to(model.device), posterior)
        gts[i] = (evaluator.ground_truth(i), dataset.get_image_float32(i)[..., :3])
    costs["uncertainty_render_s"] = float(np.mean([float(r["seconds"]) for r in renders.values()]))
    ensemble = {}
    seeds = [run_dir / f"seed{k}" / "config.yml" for k in (1, 2)]
    seeds = [p for p in seeds if p.is_file() and any((p.parent / "nerfstudio_models").glob("*.ckpt"))]
    if seeds:
        for k, path in enumerate(seeds, start=1):
            _, other, _ = load_pipeline(path)
            other.model.eval()
            with torch.no_grad():
                ensemble[k] = {
                    i: other.model.get_outputs_for_camera(dataset.cameras[i : i + 1].to(other.model.device))
                    for i in scored
                }
            del other
    cols: dict[str, list] = {
        k: []
        for k in (
            "derr",
            "depth",
            "gt",
            "rgb_err",
            "ours",
            "ours_lin",
            "rgb_std",
            "ours_pred",
            "ours_mix",
            "lo50",
            "hi50",
            "lo90",
            "hi90",
            "lo50n",
            "hi50n",
            "lo90n",
            "hi90n",
            "mix_nolap",
            "br",
            "wstd",
            "acc",
            "ens",
            "ens_rgb",
            "vis",
        )
    }
    for i in scored:
        r, (gt, image) = renders[i], gts[i]
        surface = gt["depth"][..., 0] > 0
        depth = r["depth"][..., 0]
        cols["depth"].append(depth[surface])
        cols["gt"].append(gt["depth"][..., 0][surface])
        cols["derr"].append((depth - gt["depth"][..., 0]).abs()[surface])
        cols["rgb_err"].append(((r["rgb"] - image) ** 2).mean(-1).sqrt()[surface])
        cols["ours"].append(r["depth_std"][..., 0][surface])
        cols["ours_lin"].append(r["depth_std_linearised"][..., 0][surface])
        cols["rgb_std"].append(r["rgb_std"].mean(-1)[surface])
        cols["ours_pred"].append(r["depth_std_predictive"][..., 0][surface])
        for level in (50, 90):
            cols[f"lo{level}"].append(r[f"depth_interval_{level}"][..., 0][surface])
            cols[f"hi{level}"].append(r[f"depth_interval_{level}"][..., 1][surface])
            iv = r[f"depth_interval_{level}_no_laplace"]
            cols[f"lo{level}n"].append(iv[..., 0][surface])
            cols[f"hi{level}n"].append(iv[..., 1][surface])
        nolap = r["depth_interval_90_no_laplace"]
        cols["mix_nolap"].append(((nolap[..., 1] - nolap[..., 0]) / 3.29)[surface])
        cols["br"].append(r["bayes_rays_log_std"][..., 0][surface])
        # std-equivalent width of the mixture's 90% interval (a Gaussian's is 2 * 1.645 std)
        cols["ours_mix"].append(((r["depth_interval_90"][..., 1] - r["depth_interval_90"][..., 0]) / 3.29)[surface])
        cols["wstd"].append(r["weight_std"][..., 0][surface])
        cols["acc"].append(1.0 - r["accumulation"][..., 0][surface])
        cols["vis"].append(gt["visibility"][surface])
        if ensemble:
            d = torch.stack([depth] + [ensemble[k][i]["depth"].cpu()[..., 0] for k in ensemble])
            c = torch.stack([r["rgb"]] + [ensemble[k][i]["rgb"].cpu()[..., :3] for k in ensemble])
            cols["ens"].append(d.std(0)[surface])
            cols["ens_rgb"].append(c.std(0).mean(-1)[surface])
    a = {k: torch.cat(v).numpy() for k, v in cols.items() if v}
    depth_stds = {
        "ours": a["ours"],
        "ours_linearised": a["ours_lin"],
        "ours_predictive": a["ours_pred"],
        "ours_mixture": a["ours_mix"],
        "weight_std": a["wstd"],
    }
    depth_stds["mixture_no_laplace"] = a["mix_nolap"]  # ablation: the mixture without the Laplace term
    mixture_intervals = {
        "ours_mixture": {0.5: (a["lo50"], a["hi50"]), 0.9: (a["lo90"], a["hi90"])},
        "mixture_no_laplace": {0.5: (a["lo50n"], a["hi50n"]), 0.9: (a["lo90n"], a["hi90n"])},
    }
    random_u = np.random.default_rng(0).uniform(size=len(a["derr"]))  # baseline: a random ranking
    ens_name = f"ensemble{len(ensemble) + 1}"
    if "ens" in a:
        depth_stds[ens_name] = a["ens"]
    others = {"one_minus_acc": a["acc"], "random": random_u, "bayes_rays": a["br"]}
    depth_scores = _score(a["derr"], a["depth"], a["gt"], depth_stds, others, mixture_intervals)
    rgb_u = {"ours": a["rgb_std"], "weight_std": a["wstd"], "one_minus_acc": a["acc"]}
    if "ens_rgb" in a:
        rgb_u[ens_name] = a["ens_rgb"]
    rgb_scores = {
        k: {"ause": U.ause(a["rgb_err"], u), "spearman": U.spearman(u, a["rgb_err"])} for k, u in rgb_u.items()
    }
    unseen, seen = a["vis"] == 0, a["vis"] >= n_train
    result = {
        "run": str(run_dir),
        "prior_precision": posterior.prior_precision,
        "noise_var": posterior.noise_var,
        "num_rays": posterior.num_rays,
        "prior_precision_at_edge": posterior.info["prior_precision_at_edge"],
        "prior_candidates": posterior.info["candidates"],
        "prior_heldout_scores": posterior.info["heldout_scores"],
        "heldout_train_images": posterior.info["heldout_train_images"],
        "curvature": posterior.info["curvature"],
        "num_train_rays": posterior.info["num_train_rays"],
        "h_median_relative_stderr": posterior.info["h_median_relative_stderr"],
        **{k: v for k, v in posterior.info.items() if k.startswith("map_")},  # the MAP check
        "scored_images": scored,
        "num_pixels": int(len(a["derr"])),
        "depth_rmse": float(np.sqrt(np.mean(a["derr"] ** 2))),
        "depth": depth_scores,
        "rgb": rgb_scores,
        "ours_std_unseen_over_seen": float(a["ours"][unseen].mean() / a["ours"][seen].mean())
        if unseen.any() and seen.any()
        else None,
        "costs": costs,
    }
    # for the figure
    worst = max(scored, key=lambda i: int((gts[i][0]["visibility"] == 0).sum()))
    result["_figure"] = {
        "curves": U.sparsification_curves(a["derr"], {**depth_stds, "one_minus_acc": a["acc"]}),
        "err_map": (renders[worst]["depth"][..., 0] - gts[worst][0]["depth"][..., 0]).abs().numpy(),
        "std_map": renders[worst]["depth_std"][..., 0].numpy(),
        "rgb": gts[worst][1].numpy(),
        "index": worst,
    }
    return result


def figure(path: Path, title: str, fig_data: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    curves = fig_data["curves"]
    for name, curve in curves.items():
        if name == "fractions":
            continue
        style = {"oracle": "k--", "ours": "r-", "ours_linearised": "r:"}.get(name, "-")
        axes[0].plot(curves["fractions"], curve, style, label=name)
    axes[0].set_xlabel("fraction of pixels removed (most uncertain first)")
    axes[0].set_ylabel("depth RMSE of the rest")
    axes[0].legend(fontsize=7)
    axes[0].set_title(title, fontsize=9)
    axes[1].imshow(fig_data["rgb"])
    axes[1].set_title(f"ground truth, eval view {fig_data['index']}", fontsize=9)
    im = axes[2].imshow(fig_data["err_map"], cmap="inferno")
    axes[2].set_title("|depth error|", fontsize=9)
    fig.colorbar(im, ax=axes[2], fraction=0.046, label="scene units")
    im = axes[3].imshow(fig_data["std_map"], cmap="inferno")
    axes[3].set_title("Laplace depth std (ours)", fontsize=9)
    fig.colorbar(im, ax=axes[3], fraction=0.046, label="scene units")
    for ax in axes[1:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(results: dict) -> str:
    lines = [
        "| scene / method | uncertainty | depth AUSE | Spearman | in 50% | in 90% | RGB AUSE | RGB Spearman |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, r in results.items():
        for name, row in r["depth"].items():
            rgb = r["rgb"].get(name if name != "ours_linearised" else "", {})
            cover = [f"{row[c]:.2f}" if c in row else "-" for c in ("cover50", "cover90")]
            rgb_cells = [f"{rgb['ause']:.4f}", f"{rgb['spearman']:.2f}"] if rgb else ["-", "-"]
            lines.append(
                f"| {key} | {name} | {row['ause']:.4f} | {row['spearman']:.2f} | {cover[0]} | {cover[1]} | "
                f"{rgb_cells[0]} | {rgb_cells[1]} |"
            )
    lines += [
        "",
        "| scene / method | lambda | sigma_n^2 | Hessian pass s (per batch) | train step s | render s | "
        "uncertainty render s | depth RMSE | ours std unseen/seen |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, r in results.items():
        c = r["costs"]
        ratio = r["ours_std_unseen_over_seen"]
        lines.append(
            f"| {key} | {r['prior_precision']:.3g} | {r['noise_var']:.2g} | {c['hessian_pass_s']:.1f} "
            f"({c['hessian_per_batch_s']:.2f}) | {c['train_step_s']:.2f} | {c['render_s']:.2f} | "
            f"{c['uncertainty_render_s']:.2f} | {r['depth_rmse']:.3f} | "
            f"{'-' if ratio is None else f'{ratio:.2f}'} |"
        )
    return "\n".join(lines)


OURS = ("ours", "ours_linearised", "ours_predictive", "ours_mixture")
"""Our depth uncertainties: the candidates for the default (:func:`choose_depth_uncertainty`)."""
COVERAGE_TOLERANCE = 0.15
"""How far from nominal (50% / 90%) an interval's coverage may be (the issue's target)."""


def choose_depth_uncertainty(results: dict, validation_scenes: list[str]) -> dict:
    """Choose the default depth uncertainty among :data:`OURS` on the validation scenes only.

    Rule: of the candidates whose 50% and 90% coverage is within :data:`COVERAGE_TOLERANCE` of nominal on every
    validation scene/method, the one with the lowest mean normalised AUSE (Ilg et al.; comparable across scenes); if
    none qualifies, the one with the smallest worst coverage error. Returns ``{"chosen", "validation": {name:
    {"max_coverage_error", "mean_ause_norm"}}, "validation_keys"}``."""
    val = {k: r for k, r in results.items() if k.split(" / ")[0] in validation_scenes}
    if not val:
        raise SystemExit(f"no results on the validation scenes {validation_scenes}")
    summary = {}
    for name in OURS:
        rows = [r["depth"][name] for r in val.values() if name in r["depth"]]
        if len(rows) != len(val):
            continue
        summary[name] = {
            "max_coverage_error": max(max(abs(w["cover50"] - 0.5), abs(w["cover90"] - 0.9)) for w in rows),
            "mean_ause_norm": float(np.mean([w["ause_norm"] for w in rows])),
        }
    ok = [n for n, v in summary.items() if v["max_coverage_error"] <= COVERAGE_TOLERANCE]
    if ok:
        chosen = min(ok, key=lambda n: summary[n]["mean_ause_norm"])
    else:
        chosen = min(summary, key=lambda n: summary[n]["max_coverage_error"])
    return {"chosen": chosen, "validation": summary, "validation_keys": list(val)}


def selection_report(results: dict, validation_scenes: list[str], choice: dict) -> str:
    """Markdown: the validation ``choice`` (of :func:`choose_depth_uncertainty`) and, on the other (test) scenes, the
    chosen uncertainty against the targets (depth AUSE below the weight std and ``1 - accumulation``; coverage within
    :data:`COVERAGE_TOLERANCE` of nominal)."""
    chosen = choice["chosen"]
    lines = [
        f"## Default depth uncertainty, chosen on the validation scenes ({', '.join(validation_scenes)})",
        "",
        "| candidate | worst coverage error | mean normalised depth AUSE |",
        "| --- | --- | --- |",
    ]
    for name, v in choice["validation"].items():
        lines.append(f"| {name} | {v['max_coverage_error']:.2f} | {v['mean_ause_norm']:.4f} |")
    lines += [
        "",
        f"Chosen: **{chosen}**.",
        "",
        f"## Test scenes: {chosen} against the targets",
        "",
        "| scene / method | depth AUSE | weight std | 1 - acc | in 50% | in 90% | AUSE target | coverage target |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, r in results.items():
        if key in choice["validation_keys"]:
            continue
        d = r["depth"]
        ours = d[chosen]
        beats = ours["ause"] < d["weight_std"]["ause"] and ours["ause"] < d["one_minus_acc"]["ause"]
        covered = abs(ours["cover50"] - 0.5) <= COVERAGE_TOLERANCE and abs(ours["cover90"] - 0.9) <= COVERAGE_TOLERANCE
        lines.append(
            f"| {key} | {ours['ause']:.4f} | {d['weight_std']['ause']:.4f} | {d['one_minus_acc']['ause']:.4f} | "
            f"{ours['cover50']:.2f} | {ours['cover90']:.2f} | {'met' if beats else 'missed'} | "
            f"{'met' if covered else 'missed'} |"
        )
    return "\n".join(lines)


def write_selection(results: dict, validation_scenes: list[str], out: Path) -> str:
    """Choose on ``validation_scenes``, write ``out/selection.json`` and the table with the report
    (``out/uncertainty.md``); returns the report."""
    choice = choose_depth_uncertainty(results, validation_scenes)
    report = selection_report(results, validation_scenes, choice)
    (out / "uncertainty.md").write_text(table(results) + "\n\n" + report + "\n")
    (out / "selection.json").write_text(json.dumps(choice, indent=1))
    return report


def _sh(cmd: list[str]) -> float:
    """Run ``cmd`` (printed first); returns its wall time in seconds."""
    import shlex
    import subprocess

    print("+ " + shlex.join(cmd), flush=True)
    start = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - start


def cleanup_vs_dsds(
    nb: Path, meshes: list[str], out: Path, thresholds: list[float], num_batches: int, downscale: int
) -> str:
    """The clean-up comparison of ``--cleanup-runs`` (see the module docstring); returns the Markdown table."""
    out = out.resolve()
    nb = nb.resolve()
    timings = json.loads((nb / "timings.json").read_text()) if (nb / "timings.json").is_file() else {}
    rows: dict[str, list[str]] = {}
    seconds: dict[str, dict[str, float]] = {}
    record_path = out / "cleanup.json"
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    for mesh in meshes:
        base = nb / mesh / "runs" / "toy" / "nerfacto" / "baseline" / "config.yml"
        dsds = nb / mesh / "plus_visplus_DSDS.json"  # nerfbusters_benchmark._stamp("+vis+DSDS")
        if not base.is_file():
            print(f"skip {mesh}: no nerfacto baseline in {nb / mesh}")
            continue
        mine = out / mesh
        mine.mkdir(parents=True, exist_ok=True)
        laplace = mine / "laplace.pt"
        fit_key = f"{mesh}/fit_s"
        if not laplace.is_file():
            record[fit_key] = _sh(
                ["prob3d-uncertainty", "--load-config", str(base), "--output-path", str(laplace)]
                + ["--num-batches", str(num_batches) if num_batches else "None"]
            )
        untouched = mine / "untouched.json"
        if not untouched.is_file():
            _sh(["prob3d-eval-protocol", "--load-config", str(base), "--output-path", str(untouched)]
                + ["--downscale-factor", str(downscale)])  # fmt: skip
        rows.setdefault("nerfacto (untouched)", []).append(str(untouched))
        for thr in thresholds:
            name = f"cleaned_t{thr:g}"
            configs = list((mine / "runs").rglob(f"{name}/config.yml"))
            if not configs:
                record[f"{mesh}/{name}_s"] = _sh(
                    ["prob3d-uncertainty-clean", "--load-config", str(base), "--laplace", str(laplace)]
                    + ["--output-dir", str(mine / "runs"), "--name", name, "--threshold", f"{thr:g}"]
                )
                configs = list((mine / "runs").rglob(f"{name}/config.yml"))
            metrics = mine / f"{name}.json"
            if not metrics.is_file():
                _sh(["prob3d-eval-protocol", "--load-config", str(configs[0]), "--output-path", str(metrics)]
                    + ["--downscale-factor", str(downscale)])  # fmt: skip
            rows.setdefault(f"Laplace clean-up (threshold {thr:g})", []).append(str(metrics))
            seconds.setdefault(f"Laplace clean-up (threshold {thr:g})", {})[mesh] = record.get(
                fit_key, 0.0
            ) + record.get(f"{mesh}/{name}_s", 0.0)
        if dsds.is_file():
            rows.setdefault("+vis+DSDS fine-tune", []).append(str(dsds))
            if f"{mesh}/+vis+DSDS_train_s" in timings:
                seconds.setdefault("+vis+DSDS fine-tune", {})[mesh] = timings[f"{mesh}/+vis+DSDS_train_s"]
        record_path.write_text(json.dumps(record, indent=2))
    specs = [f"{row}={path}" for row, paths in rows.items() for path in paths]
    _sh(["prob3d-eval-table", *specs, "--output-path", str(out / "cleanup.md")])
    lines = ["", "| row | wall time per scene, s (" + ", ".join(meshes) + ") |", "| --- | --- |"]
    for row, per in seconds.items():
        lines.append(f"| {row} | " + " / ".join(f"{per[m]:.0f}" if m in per else "-" for m in meshes) + " |")
    record["seconds"] = seconds
    record_path.write_text(json.dumps(record, indent=2))
    text = (out / "cleanup.md").read_text() + "\n".join(lines) + "\n"
    (out / "cleanup.md").write_text(text)
    return text


def side_by_side(nb: Path, meshes: list[str], out: Path, threshold: float, finetune_steps: int, downscale: int) -> str:
    """Clean-up and DSDS fine-tune timed back to back on the same machine and load, from the same nerfacto checkpoint.

    Per mesh of ``nb`` (``nerfbusters_benchmark.py reproduce``'s runs): the ``+vis+DSDS`` fine-tune exactly as that
    benchmark runs it (``finetune_steps`` iterations, its ``nerfbusters-small`` switches), then one
    ``prob3d-uncertainty-clean`` process without ``--laplace`` (it fits the posterior itself: what a user runs), each
    timed as a whole command; both scored with ``prob3d-eval-protocol``. Writes ``<out>/side_by_side.{md,json}``."""
    from nerfbusters_benchmark import TOY_NERFACTO, VARIANTS, Reproduce, _rays, _stamp

    out, nb = out.resolve(), nb.resolve()
    record_path = out / "side_by_side.json"
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    rows: dict[str, list[str]] = {}
    cfg = Reproduce(finetune_steps=finetune_steps)
    name = f"cleaned_t{threshold:g}"
    for mesh in meshes:
        scene, base = nb / mesh / "scene", nb / mesh / "runs" / "toy" / "nerfacto" / "baseline"
        mine = out / mesh
        mine.mkdir(parents=True, exist_ok=True)
        dsds_run = mine / "runs" / "toy" / "nerfbusters-small" / _stamp("+vis+DSDS")
        if not (dsds_run / "nerfstudio_models").is_dir():
            record[f"{mesh}/dsds_s"] = _sh(
                ["ns-train", "nerfbusters-small", "--output-dir", str(mine / "runs"), "--experiment-name", "toy"]
                + ["--timestamp", _stamp("+vis+DSDS"), "--max-num-iterations", str(cfg.finetune_steps)]
                + ["--pipeline.init-checkpoint", str(base), "--pipeline.model.num-cubes", str(cfg.num_cubes)]
                + [*TOY_NERFACTO, *_rays(cfg), *VARIANTS["+vis+DSDS"], "nerfbusters-data", "--data", str(scene)]
            )
            record_path.write_text(json.dumps(record, indent=2))
        configs = list((mine / "cleaned").rglob(f"{name}/config.yml"))
        if not configs:
            record[f"{mesh}/clean_s"] = _sh(
                [
                    "prob3d-uncertainty-clean",
                    "--load-config",
                    str(base / "config.yml"),
                    "--output-dir",
                    str(mine / "cleaned"),
                ]
                + ["--name", name, "--threshold", f"{threshold:g}"]
            )
            configs = list((mine / "cleaned").rglob(f"{name}/config.yml"))
        record_path.write_text(json.dumps(record, indent=2))
        for row, config, stem in (
            ("nerfacto (untouched)", base / "config.yml", "untouched"),
            (f"Laplace clean-up (threshold {threshold:g})", configs[0], name),
            ("+vis+DSDS fine-tune", dsds_run / "config.yml", "dsds"),
        ):
            metrics = mine / f"{stem}.json"
            if not metrics.is_file():
                _sh(["prob3d-eval-protocol", "--load-config", str(config), "--output-path", str(metrics)]
                    + ["--downscale-factor", str(downscale)])  # fmt: skip
            rows.setdefault(row, []).append(str(metrics))
    specs = [f"{row}={path}" for row, paths in rows.items() for path in paths]
    _sh(["prob3d-eval-table", *specs, "--output-path", str(out / "side_by_side.md")])
    lines = [
        "",
        "| command | wall time per scene, s (" + ", ".join(meshes) + ") |",
        "| --- | --- |",
        f"| prob3d-uncertainty-clean --threshold {threshold:g} (fit included) | "
        + " / ".join(f"{record.get(f'{m}/clean_s', float('nan')):.0f}" for m in meshes)
        + " |",
        f"| ns-train nerfbusters-small (+vis+DSDS, {cfg.finetune_steps} steps) | "
        + " / ".join(f"{record.get(f'{m}/dsds_s', float('nan')):.0f}" for m in meshes)
        + " |",
    ]
    text = (out / "side_by_side.md").read_text() + "\n".join(lines) + "\n"
    (out / "side_by_side.md").write_text(text)
    return text


def validated_cleanup(
    val_nb: Path,
    val_meshes: list[str],
    nb: Path,
    meshes: list[str],
    out: Path,
    thresholds: list[float],
    num_batches: int,
    downscale: int,
) -> str:
    """The clean-up threshold chosen on validation scenes, then scored on the test scenes.

    ``cleanup_vs_dsds`` runs every ``thresholds`` value on ``val_meshes`` (``out/validation``); the threshold with the
    highest *unmasked* PSNR, averaged over the validation scenes, is then the only one run on ``meshes``
    (``out/test``), beside the untouched checkpoint and the DSDS fine-tune. Returns the Markdown of both.

    Unmasked, because the protocol's masked PSNR is taken over the pixels the model covers: removing true surface
    shrinks that mask and can raise it, while over the whole image a removed surface costs what a removed floater
    gains."""
    val_text = cleanup_vs_dsds(val_nb, val_meshes, out / "validation", thresholds, num_batches, downscale)
    mean_unmasked: dict[float, float] = {}
    for thr in thresholds:
        values = [
            json.loads((out / "validation" / m / f"cleaned_t{thr:g}.json").read_text())["results"]["psnr_unmasked"]
            for m in val_meshes
        ]
        mean_unmasked[thr] = float(np.mean([v for v in values if v is not None]))
    chosen = max(thresholds, key=lambda t: (mean_unmasked[t], t))  # ties: the larger threshold (removes less)
    test_text = cleanup_vs_dsds(nb, meshes, out / "test", [chosen], num_batches, downscale)
    lines = [
        f"## Validation ({', '.join(val_meshes)}): unmasked PSNR per threshold, mean over scenes",
        "",
        "| threshold | " + " | ".join(f"{t:g}" for t in thresholds) + " |",
        "| --- | " + " | ".join("---" for _ in thresholds) + " |",
        "| PSNR | " + " | ".join(f"{mean_unmasked[t]:.3f}" for t in thresholds) + " |",
        "",
        f"Chosen: **{chosen:g}**.",
        "",
        val_text,
        f"## Test ({', '.join(meshes)}), threshold {chosen:g}",
        "",
        test_text,
    ]
    text = "\n".join(lines)
    (out / "cleanup_validated.md").write_text(text)
    (out / "cleanup_validated.json").write_text(
        json.dumps(
            {"validation_psnr_unmasked": {f"{t:g}": v for t, v in mean_unmasked.items()}, "chosen": chosen}, indent=2
        )
    )
    return text


RACE_METRICS: tuple[tuple[str, str, str], ...] = (
    ("psnr", "PSNR (masked)", "{:.2f}"),
    ("psnr_unmasked", "PSNR (all)", "{:.2f}"),
    ("depth_mse", "Depth MSE", "{:.4f}"),
    ("coverage", "Coverage", "{:.3f}"),
    ("floater_weight_seen", "Floater wt.", "{:.4f}"),
    ("floater_volume", "Floater vol.", "{:.3f}"),
    ("surface_kept", "Surface kept", "{:.3f}"),
    ("seconds", "s per scene", "{:.0f}"),
)
"""(result key, header, format) of the race's columns; ``seconds`` is the wall time of the command(s) that made the
row from the base (the fine-tune's ``ns-train``; the clean-up's ``prob3d-uncertainty`` fit plus its
``prob3d-uncertainty-clean``)."""
RACE_DIFFS = ("psnr", "psnr_unmasked", "coverage", "floater_weight_seen", "floater_volume", "surface_kept")
RACE_FINETUNE = "plus_visplus_DSDS_s0"  # nerfbusters_kplanes_table._stamp("+vis+DSDS") + "_s0"


def _race_eval(config: Path, metrics: Path, band: float) -> dict:
    """``prob3d-eval-protocol`` with the exact GT and the 3D floater metrics, as ``nerfbusters_kplanes_table.py``."""
    if not metrics.is_file():
        _sh(["prob3d-eval-protocol", "--load-config", str(config), "--output-path", str(metrics)]
            + ["--ground-truth", "exact", "--floaters", "--floater-band", f"{band:g}", "--no-lpips"])  # fmt: skip
    return json.loads(metrics.read_text())["results"]


def _race_scene(table_dir: Path, mesh: str, out: Path, thresholds: list[float], band: float, record: dict) -> dict:
    """One scene of the race: the base, its +vis+DSDS fine-tune and the Laplace clean-up at each threshold.

    Returns ``{row: results}`` with ``seconds`` added to each made row; fits and cleans only what is missing."""
    base = table_dir / mesh / "runs" / "toy" / "kplanes-small" / "base"
    finetune = table_dir / mesh / "runs" / "toy" / "nerfbusters-kplanes-small" / RACE_FINETUNE
    if not (base / "config.yml").is_file() or not list((finetune / "nerfstudio_models").glob("*.ckpt")):
        raise Prob3dError(f"{table_dir / mesh}: no kplanes-small base or no +vis+DSDS seed-0 fine-tune; run "
                          "nerfbusters_kplanes_table.py --rows +vis+DSDS --seeds 0 there first")  # fmt: skip
    mine = out / mesh
    mine.mkdir(parents=True, exist_ok=True)
    rows = {"base": _race_eval(base / "config.yml", mine / "base.json", band)}
    timings_path = table_dir / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.is_file() else {}
    ft = dict(_race_eval(finetune / "config.yml", mine / "finetune.json", band))
    key = f"{mesh}/{RACE_FINETUNE}_s"
    if key in timings:
        record[f"{mesh}/finetune_s"] = timings[key]
    ft["seconds"] = record.get(f"{mesh}/finetune_s", float("nan"))
    rows["finetune"] = ft
    laplace = mine / "laplace.pt"
    if not laplace.is_file():
        record[f"{mesh}/fit_s"] = _sh(["prob3d-uncertainty", "--load-config", str(base / "config.yml"),
                                       "--output-path", str(laplace)])  # fmt: skip
    for thr in thresholds:
        name = f"cleaned_t{thr:g}"
        found = list((mine / "runs").rglob(f"{name}/config.yml"))
        if not found:
            record[f"{mesh}/{name}_s"] = _sh(
                ["prob3d-uncertainty-clean", "--load-config", str(base / "config.yml"), "--laplace", str(laplace)]
                + ["--output-dir", str(mine / "runs"), "--name", name, "--threshold", f"{thr:g}"]
            )
            found = list((mine / "runs").rglob(f"{name}/config.yml"))
        config = found[0]
        row = dict(_race_eval(config, mine / f"{name}.json", band))
        row["seconds"] = record.get(f"{mesh}/fit_s", float("nan")) + record.get(f"{mesh}/{name}_s", float("nan"))
        rows[f"clean {thr:g}"] = row
    return rows


def _race_table(per_scene: dict[str, dict[str, dict]], rows: list[tuple[str, str]], refs: list[tuple[str, str]]) -> str:
    """Means over scenes and paired differences (same scene) with 95% t-intervals, for ``rows`` = [(key, label)]."""
    from prob3d_plugins.common.stats import format_interval, mean_interval, paired_difference

    scenes = list(per_scene)
    lines = [
        "| Row | n | " + " | ".join(h for _, h, _ in RACE_METRICS) + " |",
        "|---|---|" + "---|" * len(RACE_METRICS),
    ]
    for key, label in rows:
        runs = [per_scene[s][key] for s in scenes if key in per_scene[s]]
        cells = []
        for metric, _, fmt in RACE_METRICS:
            mean, _ = mean_interval([r.get(metric) for r in runs])
            cells.append("n/a" if mean != mean else fmt.format(mean))
        lines.append(f"| {label} | {len(runs)} | " + " | ".join(cells) + " |")
    for ref, ref_label in refs:
        lines += ["", f"Paired differences against {ref_label} (same scene), mean [95% t-interval]:", ""]
        lines += ["| Row | pairs | " + " | ".join(RACE_DIFFS) + " |", "|---|---|" + "---|" * len(RACE_DIFFS)]
        for key, label in rows:
            if key == ref:
                continue
            pairs = [(per_scene[s][key], per_scene[s][ref]) for s in scenes if key in per_scene[s]]
            cells, n = [], 0
            for metric in RACE_DIFFS:
                mean, half, k = paired_difference([a.get(metric) for a, _ in pairs], [b.get(metric) for _, b in pairs])
                n = max(n, k)
                cells.append(format_interval(mean, half, "{:+.4f}" if "floater" in metric else "{:+.3f}"))
            lines.append(f"| {label} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def race(
    val_dir: Path,
    val_meshes: list[str],
    test_dir: Path,
    test_meshes: list[str],
    out: Path,
    thresholds: list[float],
    default_threshold: float,
    band: float,
) -> str:
    """The fair clean-up race of issue 33 item 5, on converged K-Planes bases with floaters (issue 30's scenes).

    ``val_dir`` / ``test_dir``: ``nerfbusters_kplanes_table.py --rows +vis+DSDS --seeds 0 --finetune-steps 1000``
    folders (a ``kplanes-small`` base per mesh and its Nerfbusters fine-tune). On the validation meshes every
    ``thresholds`` value is run; the *matched* threshold is the one whose mean coverage is nearest the fine-tunes'
    mean coverage there, and the *best-PSNR* one the highest mean unmasked PSNR (the rule that chose the default on
    nerfacto). Only then are the test meshes run, at the default, matched and best-PSNR thresholds, beside their base
    and fine-tune; every row scored with the exact GT, the floater mass and the surface kept. Writes
    ``<out>/race.{md,json}``."""
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    record_path = out / "race.json"
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    val: dict[str, dict[str, dict]] = {}
    for mesh in val_meshes:
        val[mesh] = _race_scene(val_dir.resolve(), mesh, out / "validation", thresholds, band, record)
        record_path.write_text(json.dumps(record, indent=2))
    target = float(np.mean([val[m]["finetune"]["coverage"] for m in val_meshes]))
    coverage = {t: float(np.mean([val[m][f"clean {t:g}"]["coverage"] for m in val_meshes])) for t in thresholds}
    unmasked = {t: float(np.mean([val[m][f"clean {t:g}"]["psnr_unmasked"] for m in val_meshes])) for t in thresholds}
    matched = min(thresholds, key=lambda t: (abs(coverage[t] - target), -t))
    best = max(thresholds, key=lambda t: (unmasked[t], t))
    chosen = sorted({default_threshold, matched, best})
    test: dict[str, dict[str, dict]] = {}
    for mesh in test_meshes:
        test[mesh] = _race_scene(test_dir.resolve(), mesh, out / "test", chosen, band, record)
        record_path.write_text(json.dumps(record, indent=2))

    def label(t: float) -> str:
        tags = [
            n for n, v in (("default", default_threshold), ("matched coverage", matched), ("best PSNR", best)) if v == t
        ]
        return f"Laplace clean-up, threshold {t:g} ({', '.join(tags)})"

    rows = [("base", "kplanes-small base"), ("finetune", "+vis+DSDS fine-tune")]
    rows += [(f"clean {t:g}", label(t)) for t in chosen]
    val_rows = rows[:2] + [(f"clean {t:g}", f"Laplace clean-up, threshold {t:g}") for t in thresholds]
    lines = [
        f"Validation ({', '.join(val_meshes)}): fine-tune coverage {target:.3f}; per threshold the mean coverage / "
        "unmasked PSNR:",
        "",
        "| threshold | " + " | ".join(f"{t:g}" for t in thresholds) + " |",
        "|---|" + "---|" * len(thresholds),
        "| coverage | " + " | ".join(f"{coverage[t]:.3f}" for t in thresholds) + " |",
        "| PSNR (all) | " + " | ".join(f"{unmasked[t]:.2f}" for t in thresholds) + " |",
        "",
        f"Matched coverage: **{matched:g}**; best unmasked PSNR: **{best:g}**; default: {default_threshold:g}.",
        "",
        _race_table(val, val_rows, [("base", "the base")]),
        "",
        f"## Test ({', '.join(test_meshes)}), scored once after the thresholds were fixed",
        "",
        _race_table(test, rows, [("base", "the base"), ("finetune", "the +vis+DSDS fine-tune")]),
        "",
    ]
    text = "\n".join(lines)
    record.update(matched=matched, best_psnr=best, default=default_threshold, target_coverage=target,
                  validation_coverage={f"{t:g}": v for t, v in coverage.items()},
                  validation_psnr_unmasked={f"{t:g}": v for t, v in unmasked.items()},
                  test={m: {k: {q: r.get(q) for q, _, _ in RACE_METRICS} for k, r in rs.items()} for m, rs in test.items()})  # fmt: skip
    record_path.write_text(json.dumps(record, indent=2, default=float))
    (out / "race.md").write_text(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=Path)
    parser.add_argument("--scenes", nargs="+")
    parser.add_argument("--methods", nargs="+", default=["kplanes-small"])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--resolution", type=int, default=32)
    parser.add_argument(
        "--num-batches",
        type=int,
        default=50,
        help="random training batches whose curvature, scaled to the training set, estimates it (0: every ray)",
    )
    parser.add_argument(
        "--figure-only",
        action="store_true",
        help="redraw the summary figure (and, with --validation-scenes, the table and choice) from <out>/uncertainty.json",
    )
    parser.add_argument("--cleanup-runs", type=Path, help="runs of nerfbusters_benchmark.py reproduce (--out)")
    parser.add_argument("--meshes", nargs="+", default=["bunny", "cow", "airplane"])
    parser.add_argument("--thresholds", nargs="+", type=float, default=[0.9, 0.7])
    parser.add_argument("--downscale-factor", type=int, default=2)
    parser.add_argument(
        "--validation-runs",
        type=Path,
        help="runs of nerfbusters_benchmark.py reproduce on other meshes: choose the threshold there, report on --meshes",
    )
    parser.add_argument("--validation-meshes", nargs="+", default=["bone", "cube"])
    parser.add_argument(
        "--validation-scenes",
        nargs="+",
        default=[],
        help="scenes (of --scenes) on which the default depth uncertainty is chosen; the others are test scenes",
    )
    parser.add_argument(
        "--side-by-side",
        type=float,
        metavar="THRESHOLD",
        help="with --cleanup-runs: time the one-process clean-up at THRESHOLD and the DSDS fine-tune back to back",
    )
    parser.add_argument("--finetune-steps", type=int, default=30, help="DSDS fine-tune iterations (--side-by-side)")
    parser.add_argument(
        "--race-validation", type=Path, help="race: nerfbusters_kplanes_table.py folder of the validation meshes"
    )
    parser.add_argument("--race-test", type=Path, help="race: nerfbusters_kplanes_table.py folder of the test meshes")
    parser.add_argument("--default-threshold", type=float, default=0.1, help="race: prob3d-uncertainty-clean's default")
    parser.add_argument("--floater-band", type=float, default=0.1, help="race: floater band (world units)")
    args = parser.parse_args()
    if args.race_validation is not None and args.race_test is not None:
        print(race(args.race_validation, args.validation_meshes, args.race_test, args.meshes, args.out,
                   args.thresholds, args.default_threshold, args.floater_band))  # fmt: skip
        return
    if args.cleanup_runs is not None and args.side_by_side is not None:
        print(side_by_side(args.cleanup_runs, args.meshes, args.out, args.side_by_side, args.finetune_steps,
                           args.downscale_factor))  # fmt: skip
        return
    if args.cleanup_runs is not None and args.validation_runs is not None:
        print(validated_cleanup(args.validation_runs, args.validation_meshes, args.cleanup_runs, args.meshes, args.out,
                                args.thresholds, args.num_batches, args.downscale_factor))  # fmt: skip
        return
    if args.cleanup_runs is not None:
        print(cleanup_vs_dsds(args.cleanup_runs, args.meshes, args.out, args.thresholds, args.num_batches,
                              args.downscale_factor))  # fmt: skip
        return
    if args.figure_only:
        results = json.loads((args.out / "uncertainty.json").read_text())
        print(f"wrote {summary_figure(results, args.out / 'uncertainty_summary.png')}")
        if args.validation_scenes:
            print(write_selection(results, args.validation_scenes, args.out))
        return
    if args.runs is None or not args.scenes:
        parser.error("--runs and --scenes are required (unless --figure-only)")
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "uncertainty.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    for scene in args.scenes:
        for method in args.methods:
            run_dir = args.runs / scene / method
            if not (run_dir / "seed0" / "config.yml").is_file():
                print(f"skip {run_dir}: no seed0 run")
                continue
            r = evaluate(run_dir, args.resolution, args.num_batches)
            key = f"{scene} / {method}"
            figure(args.out / f"{scene}_{method}.png", key, r.pop("_figure"))
            results[key] = r
            path.write_text(json.dumps(results, indent=1, default=float))
            (args.out / "uncertainty.md").write_text(table(results) + "\n")
            summary_figure(results, args.out / "uncertainty_summary.png")
            print(table({key: r}), flush=True)
    if args.validation_scenes:
        print(write_selection(results, args.validation_scenes, args.out))


if __name__ == "__main__":
    try:
        main()
    except Prob3dError as error:
        raise SystemExit(f"error: {error}") from None
