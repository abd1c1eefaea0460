"""Benchmark of the pip-only real-capture path on rendered two-video scenes with exact truth.

For each scene (``--scenes MESH:SEED ...``): ``prob3d-make-scene two-videos`` renders ``train.mp4``/``eval.mp4``
with their exact truth; ``prob3d-process-two-videos`` decodes them and estimates poses with pycolmap (once per
``--matching`` mode). Reported per video: registered fraction, and the pose error of the estimated cameras against
the exact ones after a similarity fit (rotation in degrees, position in % of the scene size = the largest distance
between two exact camera centres), mean and median; and the wall time of each stage.

With ``--protocol`` (the first matching mode's dataset), also, for the evaluation frames:

- the pseudo-GT: the protocol's nerfacto (``TOY_NERFACTO``: normals predicted, poses not refined) trained on both
  videos for ``--pgt-steps`` and rendered by ``prob3d-pseudo-gt``, against the exact depth and normals inside its
  visibility mask (depth brought to truth units with the fitted scale, normals rotated with the fitted rotation):
  depth absolute relative error and normal angle; and the same model scored by ``prob3d-eval-protocol`` against the
  exact GT;
- Table 5.3's ``--rows`` (default nerfacto, +vis, +vis+DSDS as ``nerfbusters_benchmark.py``'s fine-tunes of one
  nerfacto baseline, and kplanes-small) trained on the training video and scored three ways with
  ``prob3d-eval-protocol``: exact GT + exact poses (the decoded frames with their exact cameras), exact GT +
  estimated poses (exact depth/normals converted into the estimated frame), pseudo-GT + estimated poses. The table
  (``<result-name>_table53.md``) gives the mean over scenes, each step's change, and per metric whether the order
  of the rows survives each step (Spearman's rho against exact GT + exact poses).

Example::

    python benchmarks/real_capture_benchmark.py --out /tmp/rc --scenes bunny:0 cow:1 --resolution 96 \\
        --num-train 60 --num-eval 30 --matching sequential --protocol
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Sequence

import numpy as np
import tyro

# this script's folder is on sys.path when it runs: the Table 5.3 rows are the Nerfbusters benchmark's
from nerfbusters_benchmark import TOY_NERFACTO, VARIANTS, _sh, _stamp

from prob3d_plugins.protocol.pose_error import pose_errors

ROWS: tuple[str, ...] = ("nerfacto", "+vis", "+vis+DSDS", "kplanes-small")
"""Table 5.3 rows of the three-way table: the first three are ``nerfbusters_benchmark.py``'s fine-tunes of one nerfacto
baseline (:data:`nerfbusters_benchmark.VARIANTS`), ``kplanes-small`` is trained from scratch for ``--steps``."""


@dataclass
class Args:
    """Arguments of the real-capture benchmark."""

    out: Path = Path("/tmp/real_capture_benchmark")
    """Work and result folder."""
    scenes: tuple[str, ...] = ("bunny:0", "cow:1")
    """Scenes as MESH:SEED."""
    resolution: int = 128
    """Video resolution (square, even)."""
    num_train: int = 90
    """Frames of the training video (all are extracted)."""
    num_eval: int = 60
    """Frames of the evaluation video (all are extracted)."""
    matching: tuple[Literal["auto", "sequential", "exhaustive"], ...] = ("sequential", "exhaustive")
    """Matching modes to measure."""
    cross_video_stride: int = 5
    """Sequential matching's cross-video stride."""
    camera_model: str = "OPENCV"
    """COLMAP camera model (``prob3d-process-two-videos --camera-model``)."""
    protocol: bool = False
    """Also score the pseudo-GT and a three-way Table 5.3 (first matching mode)."""
    rows: tuple[str, ...] = ROWS
    """Table 5.3 rows: keys of ``nerfbusters_benchmark.VARIANTS`` (fine-tunes of one nerfacto baseline) or a method
    name trained from scratch for ``--steps``."""
    pgt_steps: int = 600
    """Iterations of the pseudo-GT nerfacto (both videos; ``TOY_NERFACTO``: normals predicted, poses not refined)."""
    baseline_steps: int = 300
    """Iterations of the nerfacto baseline the fine-tune rows start from."""
    finetune_steps: int = 30
    """Fine-tune iterations of each ``VARIANTS`` row."""
    steps: int = 300
    """Iterations of each row trained from scratch (``kplanes-small``)."""
    rays: int = 512
    """Rays per batch of the nerfacto runs (the Nerfbusters benchmark's)."""
    num_cubes: int = 4
    """Cubes per step of the DSDS rows."""
    downscale_factor: int = 2
    """Evaluation downscale (``prob3d-eval-protocol --downscale-factor``; the released renders use 2)."""
    reuse: bool = False
    """Keep a processed dataset that exists (``data_<mesh>_<seed>_<mode>``) instead of processing again; runs and
    metric JSONs that exist are always kept."""
    threads: int = 2
    """COLMAP threads."""
    result_name: str = field(default="real_capture")
    """Base name of the result files in ``out``."""


def _truth(scene: Path) -> dict[str, dict]:
    meta = json.loads((scene / "truth" / "transforms.json").read_text())
    return {Path(f["file_path"]).stem: f for f in meta["frames"]}


def _picked(data: Path) -> dict[str, str]:
    manifest = json.loads((data / "prob3d_two_videos.json").read_text())
    return {
        p["file"]: f"frame_{split}_{p['video_frame']:05d}"
        for key, split in (("0", "train"), ("1", "eval"))
        for p in manifest["videos"][key]["frames"]
    }


def pose_report(scene: Path, data: Path) -> dict:
    """Registered fractions and pose errors per video of a processed dataset."""
    from prob3d_plugins.protocol.dataparser import video_index

    manifest = json.loads((data / "prob3d_two_videos.json").read_text())
    frames = json.loads((data / "transforms.json").read_text())["frames"]
    truth, picked = _truth(scene), _picked(data)
    names = [Path(f["file_path"]).name for f in frames]
    est = np.array([f["transform_matrix"] for f in frames])
    exact = np.array([truth[picked[n]]["transform_matrix"] for n in names])
    all_exact = np.array([f["transform_matrix"] for f in truth.values()])[:, :3, 3]
    size = float(np.linalg.norm(all_exact[:, None] - all_exact[None], axis=-1).max())
    errors = pose_errors(est, exact)
    videos = np.array([video_index(n) for n in names])
    report = {"scene_size": size, "scale": errors["scale"], "seconds": manifest["seconds"], "videos": {}}
    for v in (0, 1):
        sel = videos == v
        rot, pos = errors["rotation_deg"][sel], 100 * errors["position"][sel] / size
        rel = errors["relative_rotation_deg"][sel]
        report["videos"][v] = {
            "registered": int(sel.sum()),
            "frames": manifest["poses"]["frames"][v],
            "rotation_deg_mean": float(rot.mean()),
            "rotation_deg_median": float(np.median(rot)),
            "relative_rotation_deg_median": float(np.median(rel)),
            "position_pct_mean": float(pos.mean()),
            "position_pct_median": float(np.median(pos)),
        }
    return report


def _similarity(scene: Path, data: Path) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale, rotation, translation taking the estimated world (transforms.json) to the truth world."""
    from prob3d_plugins.protocol.pose_error import align_similarity

    frames = json.loads((data / "transforms.json").read_text())["frames"]
    truth, picked = _truth(scene), _picked(data)
    est = np.array([f["transform_matrix"] for f in frames])[:, :3, 3]
    exact = np.array([truth[picked[Path(f["file_path"]).name]]["transform_matrix"] for f in frames])[:, :3, 3]
    return align_similarity(est, exact)


def exact_pose_dataset(scene: Path, data: Path, out: Path) -> None:
    """The decoded frames with their exact cameras, intrinsics, depth and normals (exact GT + exact poses)."""
    truth, picked = _truth(scene), _picked(data)
    frames = []
    for f in json.loads((data / "transforms.json").read_text())["frames"]:
        name = Path(f["file_path"]).name
        t = truth[picked[name]]
        entry = {k: t[k] for k in ("transform_matrix", "fl_x", "fl_y", "cx", "cy", "w", "h")}
        entry["file_path"] = f"images/{name}"
        entry["depth_file_path"] = str((scene / "truth" / t["depth_file_path"]).resolve())
        entry["normal_file_path"] = str((scene / "truth" / t["normal_file_path"]).resolve())
        frames.append(entry)
    out.mkdir(parents=True)
    (out / "images").symlink_to((data / "images").resolve(), target_is_directory=True)
    meta = {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    (out / "transforms.json").write_text(json.dumps(meta, indent=1))


def add_exact_gt(scene: Path, data: Path) -> None:
    """Exact depth/normals converted into the estimated frame, as ``depth_file_path``/``normal_file_path`` of
    ``data``'s frames (exact GT + estimated poses; the pseudo-GT stays in ``data/pseudo_gt``)."""
    scale, rotation, _ = _similarity(scene, data)
    truth, picked = _truth(scene), _picked(data)
    meta = json.loads((data / "transforms.json").read_text())
    for sub in ("exact_depths", "exact_normals"):
        (data / sub).mkdir(exist_ok=True)
    for f in meta["frames"]:
        name = Path(f["file_path"]).stem
        t = truth[picked[Path(f["file_path"]).name]]
        depth = np.load(scene / "truth" / t["depth_file_path"]) / scale  # truth units -> estimated units
        normals = np.load(scene / "truth" / t["normal_file_path"]) @ rotation  # truth world -> estimated world
        np.save(data / "exact_depths" / f"{name}.npy", depth.astype(np.float32))
        np.save(data / "exact_normals" / f"{name}.npy", normals.astype(np.float32))
        f["depth_file_path"], f["normal_file_path"] = f"exact_depths/{name}.npy", f"exact_normals/{name}.npy"
    (data / "transforms.json").write_text(json.dumps(meta, indent=1))


def pseudo_gt_error(scene: Path, data: Path) -> dict:
    """Pseudo-GT depth (abs. rel. error) and normals (angle) against the exact ones, inside its visibility mask."""
    scale, rotation, _ = _similarity(scene, data)
    truth, picked = _truth(scene), _picked(data)
    rel, ang, frac = [], [], []
    for path in sorted((data / "pseudo_gt" / "depths").glob("*.npy")):
        t = truth[picked[path.stem + ".png"]]
        gt_d = np.load(scene / "truth" / t["depth_file_path"])
        gt_n = np.load(scene / "truth" / t["normal_file_path"])
        d = np.load(path) * scale
        n = np.load(data / "pseudo_gt" / "normals" / path.name) @ rotation.T
        vis = np.load(data / "pseudo_gt" / "visibility" / path.name) >= 1
        mask = vis & (gt_d > 0) & np.isfinite(d)
        frac.append(mask.mean())
        rel.append(np.abs(d[mask] - gt_d[mask]) / gt_d[mask])
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
        ang.append(np.degrees(np.arccos(np.clip(np.abs((n[mask] * gt_n[mask]).sum(-1)), -1, 1))))
    rel, ang = np.concatenate(rel), np.concatenate(ang)
    return {
        "frames": len(frac),
        "visible_fraction": float(np.mean(frac)),
        "depth_abs_rel_mean": float(rel.mean()),
        "depth_abs_rel_median": float(np.median(rel)),
        "normal_deg_mean": float(ang.mean()),
        "normal_deg_median": float(np.median(ang)),
    }


WAYS: tuple[tuple[str, str, str], ...] = (
    ("exact GT + exact poses", "exact_poses", "exact"),
    ("exact GT + estimated poses", "estimated_poses", "exact"),
    ("pseudo-GT + estimated poses", "estimated_poses", "pseudo"),
)
"""(column, pose source = dataset the row is trained on, ground truth it is scored against)."""

METRICS: tuple[tuple[str, str, bool], ...] = (
    ("psnr", "PSNR in mask (dB)", True),
    ("ssim", "SSIM in mask", True),
    ("depth_mse", "depth MSE", False),
    ("normals_mean", "mean normal error (deg)", False),
    ("coverage", "coverage", True),
)
"""(result key, label, higher is better) of the three-way table's blocks."""


NO_TRAIN_EVAL = ["--steps-per-eval-batch", "100000", "--steps-per-eval-image", "100000"]
NO_TRAIN_EVAL += ["--steps-per-eval-all-images", "100000"]
"""Trainer switches that keep ns-train from evaluating during the short runs."""


def _trained(run: Path) -> bool:
    return bool(list((run / "nerfstudio_models").glob("step-*.ckpt")))


def _train(run: Path, cmd: list[str], seconds: dict[str, float], key: str) -> None:
    """``ns-train`` ``cmd`` unless ``run`` holds a checkpoint already; its wall time goes to ``seconds[key]``."""
    if _trained(run):
        return
    start = time.perf_counter()
    _sh(cmd)
    seconds[key] = time.perf_counter() - start


def _nerfacto_cmd(args: Args, method: str, runs: Path, experiment: str, timestamp: str, steps: int) -> list[str]:
    return (
        ["ns-train", method, "--output-dir", str(runs), "--experiment-name", experiment, "--timestamp", timestamp]
        + ["--max-num-iterations", str(steps), *TOY_NERFACTO]
        + ["--pipeline.datamanager.train-num-rays-per-batch", str(args.rays)]
    )


def _evaluate(args: Args, config: Path, ground_truth: str, metrics: Path) -> None:
    """``prob3d-eval-protocol`` of one run against ``ground_truth`` (skipped when ``metrics`` exists)."""
    if metrics.exists():
        return
    _sh(
        ["prob3d-eval-protocol", "--load-config", str(config), "--output-path", str(metrics), "--no-lpips"]
        + ["--downscale-factor", str(args.downscale_factor), "--ground-truth", ground_truth]
    )


def train_rows(args: Args, dataset: Path, runs: Path, label: str, seconds: dict[str, float]) -> dict[str, Path]:
    """Every row of ``args.rows`` trained on ``dataset``'s training video; returns {row: config.yml}."""
    configs: dict[str, Path] = {}
    base = runs / label / "nerfacto" / "baseline"
    parser = ["nerfbusters-data", "--data", str(dataset)]
    if any(row in VARIANTS for row in args.rows):
        cmd = _nerfacto_cmd(args, "nerfacto", runs, label, "baseline", args.baseline_steps) + parser
        _train(base, cmd, seconds, f"train_{label}_nerfacto_baseline")
    for row in args.rows:
        if row in VARIANTS:
            run = runs / label / "nerfbusters-small" / _stamp(row)
            cmd = _nerfacto_cmd(args, "nerfbusters-small", runs, label, _stamp(row), args.finetune_steps)
            cmd += ["--pipeline.init-checkpoint", str(base), "--pipeline.model.num-cubes", str(args.num_cubes)]
            _train(run, cmd + [*VARIANTS[row], *parser], seconds, f"train_{label}_{row}")
        else:
            run = runs / label / row / "run"
            cmd = ["ns-train", row, "--output-dir", str(runs), "--experiment-name", label, "--timestamp", "run"]
            cmd += ["--max-num-iterations", str(args.steps), "--vis", "tensorboard", *NO_TRAIN_EVAL, *parser]
            _train(run, cmd, seconds, f"train_{label}_{row}")
        configs[row] = run / "config.yml"
    return configs


def protocol_report(args: Args, scene: Path, data: Path, work: Path) -> dict:
    """Pseudo-GT error and the three-way Table 5.3 (``args.rows`` x :data:`WAYS`) for one scene; the metric JSONs
    are ``work/<pose source>/<row>.<gt>.json``, kept so that a second call only runs what is missing."""
    seconds: dict[str, float] = {}
    runs = work / "runs"
    pgt_run = runs / "pseudo_gt" / "nerfacto" / "run"
    cmd = _nerfacto_cmd(args, "nerfacto", runs, "pseudo_gt", "run", args.pgt_steps)
    cmd += ["nerfbusters-data", "--data", str(data), "--train-videos", "0", "1"]
    _train(pgt_run, cmd, seconds, "train_pseudo_gt_model")
    if not (data / "pseudo_gt" / "pseudo_gt.json").exists():
        start = time.perf_counter()
        _sh(["prob3d-pseudo-gt", "--data", str(data), "--load-config", str(pgt_run / "config.yml")]
            + ["--ground-truth", "pseudo", "--no-progress"])  # fmt: skip
        seconds["render_pseudo_gt"] = time.perf_counter() - start
    report: dict = {"pseudo_gt_error": pseudo_gt_error(scene, data), "seconds": seconds}
    add_exact_gt(scene, data)
    exact_data = work / "exact_poses"
    if not (exact_data / "transforms.json").exists():
        exact_pose_dataset(scene, data, exact_data)
    datasets = {"exact_poses": exact_data, "estimated_poses": data}
    configs = {label: train_rows(args, dataset, runs, label, seconds) for label, dataset in datasets.items()}
    # the pseudo-GT model itself against the exact GT (how far the protocol's reference is from the truth)
    _evaluate(args, pgt_run / "config.yml", "exact", work / "pseudo_gt_model.exact.json")
    report["pseudo_gt_model_vs_exact"] = str(work / "pseudo_gt_model.exact.json")
    report["metrics"] = {}
    for way, label, gt in WAYS:
        report["metrics"][way] = {}
        for row in args.rows:
            metrics = work / label / f"{_stamp(row)}.{gt}.json"
            metrics.parent.mkdir(parents=True, exist_ok=True)
            start = time.perf_counter()
            _evaluate(args, configs[label][row], gt, metrics)
            seconds[f"eval_{label}_{gt}_{row}"] = time.perf_counter() - start
            report["metrics"][way][row] = str(metrics)
    return report


def _rank_agreement(a: list[Optional[float]], b: list[Optional[float]]) -> Optional[float]:
    """Spearman's rho between two columns of one metric (None when fewer than 3 rows have both)."""
    from scipy.stats import spearmanr

    pairs = [(x, y) for x, y in zip(a, b, strict=True) if x is not None and y is not None]
    if len(pairs) < 3:
        return None
    return float(spearmanr([p[0] for p in pairs], [p[1] for p in pairs]).statistic)


def three_way_table(protocols: dict[str, dict], rows: Sequence[str]) -> tuple[str, dict]:
    """The three-way table over scenes (each scene's value is its per-frame mean, as ``prob3d-eval-table``), its
    per-metric ranking agreement and the mean change of each step; returns (Markdown, values)."""
    from prob3d_plugins.protocol.results import load_rows

    values: dict = {"mean": {}, "spread": {}, "per_scene": {}, "spearman": {}, "same_order": {}}
    for way, _, _ in WAYS:
        specs = [f"{row}={p['metrics'][way][row]}" for p in protocols.values() for row in rows]
        loaded = dict(load_rows(specs))
        values["mean"][way] = {r: {k: loaded[r]["results"].get(k) for k, _, _ in METRICS} for r in rows}
        values["spread"][way] = {r: {k: loaded[r]["results"].get(f"{k}_std") for k, _, _ in METRICS} for r in rows}
        for scene, p in protocols.items():
            per = values["per_scene"].setdefault(scene, {}).setdefault(way, {})
            for row in rows:
                res = json.loads(Path(p["metrics"][way][row]).read_text())["results"]
                per[row] = {k: res.get(k) for k, _, _ in METRICS}
    lines = ["## Pseudo-GT against the exact truth (evaluation frames, inside its visibility mask)", ""]
    lines += ["| scene | visible | depth abs. rel. mean / median | normal deg mean / median | protocol PSNR / depth MSE "
              "/ normals deg |", "| --- | --- | --- | --- | --- |"]  # fmt: skip
    for scene, p in protocols.items():
        e = p["pseudo_gt_error"]
        own = json.loads(Path(p["pseudo_gt_model_vs_exact"]).read_text())["results"]
        cells = [
            f"{own.get(k):.4g}" if own.get(k) is not None else "n/a" for k in ("psnr", "depth_mse", "normals_mean")
        ]
        lines.append(
            f"| {scene} | {e['visible_fraction']:.3f} | {e['depth_abs_rel_mean']:.3f} / {e['depth_abs_rel_median']:.3f} "
            f"| {e['normal_deg_mean']:.1f} / {e['normal_deg_median']:.1f} | {' / '.join(cells)} |"
        )
    lines += ["", "## Table 5.3 three ways", ""]
    spread = "spread over scenes" if len(protocols) > 1 else "spread over frames"
    lines += [f"Mean over {len(protocols)} scene(s) ({', '.join(protocols)}); ± = {spread}.", ""]
    for key, label, higher in METRICS:
        ref = WAYS[0][0]
        lines += [f"### {label} ({'higher' if higher else 'lower'} is better)", ""]
        head = ["row", *(w for w, _, _ in WAYS), "Δ estimated poses", "Δ pseudo-GT"]
        lines += ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
        for row in rows:
            cells, vals = [row], []
            for way, _, _ in WAYS:
                v, s = values["mean"][way][row][key], values["spread"][way][row][key]
                vals.append(v)
                cells.append("n/a" if v is None else f"{v:.4g}" + ("" if s is None else f" ± {s:.2g}"))
            for a, b in ((vals[0], vals[1]), (vals[1], vals[2])):
                cells.append("n/a" if a is None or b is None else f"{b - a:+.3g}")
            lines.append("| " + " | ".join(cells) + " |")
        column = {way: [values["mean"][way][r][key] for r in rows] for way, _, _ in WAYS}
        for way, _, _ in WAYS[1:]:
            rho = _rank_agreement(column[ref], column[way])
            sign = 1 if higher else -1
            order = [sorted(rows, key=lambda r, w=w: -sign * (values["mean"][w][r][key] or 0.0)) for w in (ref, way)]
            values["spearman"].setdefault(key, {})[way] = rho
            values["same_order"].setdefault(key, {})[way] = order[0] == order[1]
            if rho is None or not np.isfinite(rho):
                verdict = "n/a (fewer than 3 defined, or tied, values)"
            elif order[0] == order[1]:
                verdict = f"{rho:.2f}; order kept ({' > '.join(order[0])})"
            else:
                verdict = f"{rho:.2f}; order changed ({' > '.join(order[0])} -> {' > '.join(order[1])})"
            lines += ["", f"- {way}: Spearman ρ against {ref} = {verdict}"]
        lines.append("")
    return "\n".join(lines), values


def main(args: Args) -> None:
    from prob3d_plugins.common.errors import Prob3dError
    from prob3d_plugins.protocol.process_videos import ProcessTwoVideosArgs
    from prob3d_plugins.protocol.process_videos import run as process
    from prob3d_plugins.scenes.generate import TwoVideosOptions, generate

    args.out.mkdir(parents=True, exist_ok=True)
    results: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "scenes": {}}
    for spec in args.scenes:
        mesh, seed = spec.split(":")
        scene = args.out / f"scene_{mesh}_{seed}"
        start = time.perf_counter()
        size = dict(resolution=args.resolution, num_train=args.num_train, num_eval=args.num_eval)
        generate(TwoVideosOptions(out=scene, mesh=mesh, seed=int(seed), **size, progress=False))
        entry: dict = {"render_s": time.perf_counter() - start, "matching": {}}
        for mode in args.matching:
            data = args.out / f"data_{mesh}_{seed}_{mode}"
            if args.reuse and (data / "transforms.json").exists():
                entry["matching"][mode] = pose_report(scene, data)
                continue
            shutil.rmtree(data, ignore_errors=True)
            start = time.perf_counter()
            processing = ProcessTwoVideosArgs(
                scene / "train.mp4",
                scene / "eval.mp4",
                output_dir=data,
                matching=mode,
                num_frames_target=args.num_train,
                eval_num_frames_target=args.num_eval,
                cross_video_stride=args.cross_video_stride,
                num_threads=args.threads,
                camera_model=args.camera_model,
                min_registered_fraction=0.0,
            )
            try:
                process(processing)
                failed = False
            except Prob3dError as err:
                print(f"prob3d-process-two-videos ({mode}): {err}", flush=True)
                failed = True
            wall = time.perf_counter() - start
            entry["matching"][mode] = {"failed": True} if failed else pose_report(scene, data)
            entry["matching"][mode]["process_s"] = wall
            print(json.dumps({spec: {mode: entry["matching"][mode]}}, indent=1), flush=True)
        ok = [m for m in args.matching if not entry["matching"][m].get("failed")]
        if args.protocol and ok:
            data = args.out / f"data_{mesh}_{seed}_{ok[0]}"
            entry["protocol"] = protocol_report(args, scene, data, args.out / f"work_{mesh}_{seed}")
            print(json.dumps({spec: entry["protocol"]}, indent=1), flush=True)
        results["scenes"][spec] = entry
        (args.out / f"{args.result_name}.json").write_text(json.dumps(results, indent=2))
    protocols = {spec: e["protocol"] for spec, e in results["scenes"].items() if "protocol" in e}
    if protocols:
        text, values = three_way_table(protocols, args.rows)
        results["three_way"] = values
        (args.out / f"{args.result_name}.json").write_text(json.dumps(results, indent=2))
        (args.out / f"{args.result_name}_table53.md").write_text(text)
        print(text)
    print(f"wrote {args.out / (args.result_name + '.json')}")


if __name__ == "__main__":
    main(tyro.cli(Args))
