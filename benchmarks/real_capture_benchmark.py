"""Benchmark of the pip-only real-capture path on rendered two-video scenes with exact truth.

For each scene (``--scenes MESH:SEED ...``): ``prob3d-make-scene two-videos`` renders ``train.mp4``/``eval.mp4``
with their exact truth; ``prob3d-process-two-videos`` decodes them and estimates poses with pycolmap (once per
``--matching`` mode). Reported per video: registered fraction, and the pose error of the estimated cameras against
the exact ones after a similarity fit (rotation in degrees, position in % of the scene size = the largest distance
between two exact camera centres), mean and median; and the wall time of each stage.

With ``--protocol`` (the first matching mode's dataset), also, for the evaluation frames:

- the pseudo-GT (``prob3d-pseudo-gt`` on a ``--method`` run trained on both videos for ``--pgt-steps``) against the
  exact depth and normals, inside the pseudo-GT's visibility mask (depth brought to truth units with the fitted
  scale, normals rotated with the fitted rotation): depth absolute relative error and normal angle;
- Table 5.3 for ``--method`` trained ``--steps`` on the training video, scored three ways with
  ``prob3d-eval-protocol``: exact GT + exact poses (the decoded frames with their exact cameras), exact GT +
  estimated poses (exact depth/normals converted into the estimated frame), pseudo-GT + estimated poses.

Example::

    python benchmarks/real_capture_benchmark.py --out /tmp/rc --scenes bunny:0 cow:1 --resolution 128 \\
        --num-train 90 --num-eval 60 --protocol
"""

from __future__ import annotations

import copy
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
import yaml

from prob3d_plugins.evaluation.pose_error import pose_errors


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
    protocol: bool = False
    """Also score pseudo-GT and a three-way Table 5.3 (first matching mode)."""
    method: str = "kplanes-small"
    """Method for the pseudo-GT model and the table row."""
    pgt_steps: int = 300
    """Training steps of the pseudo-GT model (both videos)."""
    steps: int = 300
    """Training steps of the evaluated method (training video)."""
    threads: int = 2
    """COLMAP threads."""
    result_name: str = field(default="real_capture")
    """Base name of the result files in ``out``."""


def _ns_train(argv: list[str]) -> None:
    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion
    from nerfstudio.scripts.train import main as train

    train(tyro.cli(AnnotatedBaseConfigUnion, args=argv))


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
    from prob3d_plugins.dataparsers.nerfbusters_data import video_index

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
        report["videos"][v] = {
            "registered": int(sel.sum()),
            "frames": manifest["poses"]["frames"][v],
            "rotation_deg_mean": float(rot.mean()),
            "rotation_deg_median": float(np.median(rot)),
            "position_pct_mean": float(pos.mean()),
            "position_pct_median": float(np.median(pos)),
        }
    return report


def _similarity(scene: Path, data: Path) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale, rotation, translation taking the estimated world (transforms.json) to the truth world."""
    from prob3d_plugins.evaluation.pose_error import align_similarity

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


def _eval(config: Path, ground_truth: str, out: Path) -> dict:
    """prob3d-eval-protocol on ``config`` with the parser's ground truth forced to ``ground_truth``."""
    from prob3d_plugins.scripts.eval_protocol import main as eval_protocol

    cfg = yaml.load(config.read_text(), Loader=yaml.Loader)
    cfg = copy.deepcopy(cfg)
    cfg.pipeline.datamanager.dataparser.ground_truth = ground_truth
    forced = config.parent / f"config_{ground_truth}.yml"
    forced.write_text(yaml.dump(cfg), "utf8")
    assert eval_protocol(["--load-config", str(forced), "--output-path", str(out), "--no-lpips"]) == 0
    return json.loads(out.read_text())["results"]


def protocol_report(args: Args, scene: Path, data: Path, work: Path) -> dict:
    """Pseudo-GT error and the three-way table for one scene."""
    from prob3d_plugins.scripts.pseudo_gt import main as pseudo_gt

    seconds: dict[str, float] = {}
    common = ["--vis", "tensorboard", "--steps-per-eval-batch", "100000", "--steps-per-eval-image", "100000"]
    common += ["--steps-per-eval-all-images", "100000"]
    runs = work / "runs"
    start = time.perf_counter()
    _ns_train(
        [args.method, "--output-dir", str(runs), "--experiment-name", "pgt", "--timestamp", "run"]
        + ["--max-num-iterations", str(args.pgt_steps), *common, "nerfbusters-data", "--data", str(data)]
        + ["--train-videos", "0", "1"]
    )
    seconds["train_pseudo_gt_model"] = time.perf_counter() - start
    start = time.perf_counter()
    assert (
        pseudo_gt(["--data", str(data), "--load-config", str(runs / "pgt" / args.method / "run" / "config.yml")]) == 0
    )
    seconds["render_pseudo_gt"] = time.perf_counter() - start
    report: dict = {"pseudo_gt_error": pseudo_gt_error(scene, data), "seconds": seconds}
    add_exact_gt(scene, data)
    exact_data = work / "exact_poses"
    exact_pose_dataset(scene, data, exact_data)
    table = {}
    for label, dataset in (("exact_poses", exact_data), ("estimated_poses", data)):
        start = time.perf_counter()
        _ns_train(
            [args.method, "--output-dir", str(runs), "--experiment-name", label, "--timestamp", "run"]
            + ["--max-num-iterations", str(args.steps), *common, "nerfbusters-data", "--data", str(dataset)]
        )
        seconds[f"train_{label}"] = time.perf_counter() - start
        config = runs / label / args.method / "run" / "config.yml"
        start = time.perf_counter()
        table[f"exact GT + {label.replace('_', ' ')}"] = _eval(config, "exact", work / f"{label}_exact.json")
        if label == "estimated_poses":
            table["pseudo-GT + estimated poses"] = _eval(config, "pseudo", work / f"{label}_pseudo.json")
        seconds[f"eval_{label}"] = time.perf_counter() - start
    report["table"] = table
    return report


def main(args: Args) -> None:
    from prob3d_plugins.scripts.make_scene import main as make_scene
    from prob3d_plugins.scripts.process_two_videos import main as process

    args.out.mkdir(parents=True, exist_ok=True)
    results: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "scenes": {}}
    for spec in args.scenes:
        mesh, seed = spec.split(":")
        scene = args.out / f"scene_{mesh}_{seed}"
        start = time.perf_counter()
        argv = [
            "two-videos",
            "--output-dir",
            str(scene),
            "--mesh",
            mesh,
            "--seed",
            seed,
            "--resolution",
            str(args.resolution),
        ]
        assert (
            make_scene([*argv, "--num-train", str(args.num_train), "--num-eval", str(args.num_eval), "--no-progress"])
            == 0
        )
        entry: dict = {"render_s": time.perf_counter() - start, "matching": {}}
        for mode in args.matching:
            data = args.out / f"data_{mesh}_{seed}_{mode}"
            shutil.rmtree(data, ignore_errors=True)
            start = time.perf_counter()
            code = process(
                [str(scene / "train.mp4"), str(scene / "eval.mp4"), "--output-dir", str(data), "--matching", mode]
                + ["--num-frames-target", str(args.num_train), "--eval-num-frames-target", str(args.num_eval)]
                + ["--cross-video-stride", str(args.cross_video_stride), "--num-threads", str(args.threads)]
                + ["--min-registered-fraction", "0"]
            )
            wall = time.perf_counter() - start
            entry["matching"][mode] = pose_report(scene, data) if code == 0 else {"failed": True}
            entry["matching"][mode]["process_s"] = wall
            print(json.dumps({spec: {mode: entry["matching"][mode]}}, indent=1), flush=True)
        ok = [m for m in args.matching if not entry["matching"][m].get("failed")]
        if args.protocol and ok:
            data = args.out / f"data_{mesh}_{seed}_{ok[0]}"
            entry["protocol"] = protocol_report(args, scene, data, args.out / f"work_{mesh}_{seed}")
            print(json.dumps({spec: entry["protocol"]}, indent=1), flush=True)
        results["scenes"][spec] = entry
        (args.out / f"{args.result_name}.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out / (args.result_name + '.json')}")


if __name__ == "__main__":
    main(tyro.cli(Args))
