"""Volumetric disentanglement benchmarks on a toy ``object-removal`` scene (exact background ground truth).

- ``evaluate``: the object-removal table. Trains ``disentangled-nerf-small`` (``ns-train``), inpaints every training
  frame in 2D with ``cv2.inpaint`` (Telea and Navier-Stokes) and fits the same single-volume model
  (``--pipeline.model.background-volume False``, same field, sampler and steps) to each inpainted set, so every
  method can be compared on novel views. Scores, against the exact background renders:
  (a) PSNR / SSIM (LPIPS when its backbone is on disk) inside the object's mask, on the training and on the novel
  (evaluation) cameras; (b) the same for the 2D baselines (the inpainted frames themselves on training views, and
  their NeRF on both); (c) the reprojection error of the removed region between neighbouring views.
- ``cost``: seconds per ``Trainer.train_iteration`` of the two-volume model against the single-volume one at the
  same rays per step, for the k-planes and the nerfacto field (iterations interleaved, so load hits all alike).
- ``render-time``: seconds per rendered frame of each ``prob3d-manipulate`` task on a trained run.

Examples::

    python benchmarks/disentangle_benchmark.py evaluate --out /tmp/dn_bench --steps 1000
    python benchmarks/disentangle_benchmark.py cost --steps 20
    python benchmarks/disentangle_benchmark.py render-time --config /tmp/dn_bench/runs/ours/disentangled-nerf-small/run/config.yml
"""

from __future__ import annotations

import copy
import json
import math
import shlex
import shutil
import statistics
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional, Union

import numpy as np
import tyro


@dataclass
class Evaluate:
    """The object-removal table."""

    out: Path = Path("/tmp/dn_bench")
    """Working folder (scene, runs, tables); finished steps are skipped."""
    scene: Optional[Path] = None
    """An existing object-removal scene (default: render one into OUT/scene)."""
    resolution: int = 64
    """Image size of the rendered scene."""
    num_train: int = 20
    """Training views."""
    num_eval: int = 8
    """Novel (evaluation) views."""
    steps: int = 1000
    """Training steps of every NeRF."""
    rays: int = 1024
    """Rays per step."""
    threads: int = 2
    """torch threads of the training processes."""


@dataclass
class Cost:
    """Training cost of two volumes against one."""

    steps: int = 20
    """Timed iterations per model (after 3 warm-up ones)."""
    rays: int = 1024
    """Rays per step (same for every model)."""
    field_types: tuple[str, ...] = ("kplanes", "nerfacto")
    """Field types to time."""


@dataclass
class RenderTime:
    """Seconds per frame of each manipulation task."""

    config: Path = Path()
    """config.yml of a trained disentangled-nerf run."""
    frames: int = 4
    """Frames rendered per task."""
    out: Path = Path("/tmp/dn_render_time")
    """Where the renders go."""
    edit_steps: int = 50
    """Optimisation steps of the optimised edits (camouflage, non-negative, semantic with the tiny encoder)."""


Command = Union[
    Annotated[Evaluate, tyro.conf.subcommand("evaluate")],
    Annotated[Cost, tyro.conf.subcommand("cost")],
    Annotated[RenderTime, tyro.conf.subcommand("render-time")],
]


def _sh(cmd: list[str], env: Optional[dict] = None) -> None:
    import os

    print("+ " + shlex.join(cmd), flush=True)
    subprocess.run(cmd, check=True, env=None if env is None else {**os.environ, **env})


def _read_rgb(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(np.float32) / 255.0


def _read_mask(path: Path) -> np.ndarray:
    from prob3d_plugins.dataparsers.masked_scene import read_mask

    return read_mask(path)


def _frames(scene: Path) -> dict:
    meta = json.loads((scene / "transforms.json").read_text())
    return {Path(f["file_path"]).name: {**meta, **f} for f in meta["frames"]}


def make_inpainted_scene(scene: Path, out: Path, method: str) -> Path:
    """A copy of ``scene`` whose *training* images are inpainted in 2D (evaluation images untouched)."""
    from PIL import Image

    from prob3d_plugins.evaluation.removal import inpaint_frames

    if (out / "transforms.json").exists():
        return out
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(scene, tmp)
    frames = _frames(scene)
    train = [f for f in frames.values() if f.get("split") == "train"]
    images = [_read_rgb(scene / f["file_path"]) for f in train]
    masks = [_read_mask(scene / f["foreground_mask_path"]) for f in train]
    for f, img in zip(train, inpaint_frames(images, masks, method), strict=True):
        Image.fromarray((img * 255 + 0.5).astype(np.uint8)).save(tmp / f["file_path"])
    (tmp / "prob3d_scene.json").unlink(missing_ok=True)
    tmp.rename(out)
    return out


def _render_split(config: Path, what: str) -> dict:
    """Render every train and eval camera of a run: ``what`` = ``background`` (our removal) or ``full``."""
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins import compat
    from prob3d_plugins.manipulation.tasks import removal_renderer, render_image

    compat.apply()
    _, pipeline, _, _ = eval_setup(config, test_mode="test")
    model = pipeline.model
    out = {}
    for split, dataset in (("train", pipeline.datamanager.train_dataset), ("eval", pipeline.datamanager.eval_dataset)):
        cams = dataset.cameras.to(model.device)
        names = [p.name for p in dataset._dataparser_outputs.image_filenames]
        imgs = []
        for i in range(len(cams)):
            with torch.no_grad():
                if what == "background":
                    img = render_image(removal_renderer(model), model, cams, i)["rgb"]
                else:
                    img = model.get_outputs_for_camera(cams[i : i + 1])["rgb"]
            imgs.append(img.cpu().numpy())
        out[split] = dict(zip(names, imgs, strict=True))
    return out


def _train(data: Path, runs: Path, name: str, cfg: Evaluate, extra: list[str]) -> Path:
    run = runs / name / "disentangled-nerf-small" / "run"
    if not (run / "nerfstudio_models").is_dir():
        _sh(
            ["ns-train", "disentangled-nerf-small", "--data", str(data), "--output-dir", str(runs)]
            + ["--experiment-name", name, "--timestamp", "run", "--max-num-iterations", str(cfg.steps)]
            + ["--pipeline.datamanager.train-num-rays-per-batch", str(cfg.rays), *extra],
            env={"OMP_NUM_THREADS": str(cfg.threads)},
        )
    return run / "config.yml"


def run_evaluate(cfg: Evaluate) -> str:
    """Run every step (skipping finished ones) and return the Markdown table."""
    from prob3d_plugins.evaluation.removal import region_metrics, sequence_reprojection_error

    out = cfg.out.resolve()
    scene = cfg.scene.resolve() if cfg.scene is not None else out / "scene"
    if cfg.scene is None:
        _sh(
            ["prob3d-make-scene", "object-removal", "--out", str(scene), "--resolution", str(cfg.resolution)]
            + ["--num-train", str(cfg.num_train), "--num-eval", str(cfg.num_eval), "--no-progress"]
        )
    runs = out / "runs"
    timings = {}
    start = time.time()
    ours = _train(scene, runs, "ours", cfg, [])
    timings["ours_train_s"] = time.time() - start
    baselines = {}
    for method in ("telea", "ns"):
        data = make_inpainted_scene(scene, out / f"inpainted_{method}", method)
        start = time.time()
        baselines[method] = (data, _train(data, runs, f"inpaint_{method}", cfg, ["--pipeline.model.background-volume", "False"]))
        timings[f"inpaint_{method}_train_s"] = time.time() - start

    frames = _frames(scene)

    def gt(name: str) -> tuple:
        f = frames[name]
        c2w = np.asarray(f["transform_matrix"], dtype=np.float64)
        intr = (f["fl_x"], f["fl_y"], f["cx"], f["cy"])
        return (
            _read_rgb(scene / f["background_file_path"]),
            _read_mask(scene / f["foreground_mask_path"]),
            np.load(scene / f["background_depth_file_path"]),
            c2w,
            intr,
        )

    results: dict[str, dict[str, dict[str, np.ndarray]]] = {"ours (background volume)": _render_split(ours, "background")}
    for method, (data, config) in baselines.items():
        label = {"telea": "Telea", "ns": "Navier-Stokes"}[method]
        inpainted = {
            n: _read_rgb(data / f["file_path"]) for n, f in _frames(data).items() if f.get("split") == "train"
        }
        results[f"cv2.inpaint {label} (2D, per frame)"] = {"train": inpainted, "eval": {}}
        results[f"cv2.inpaint {label} + NeRF"] = _render_split(config, "full")
    results["ground truth"] = {
        split: {n: gt(n)[0] for n, f in frames.items() if f.get("split") == split} for split in ("train", "eval")
    }
    from prob3d_plugins.evaluation.protocol import spatial_lpips

    lp = spatial_lpips("cpu")  # None (with one warning) when the AlexNet backbone is not on disk

    rows = []
    for label, by_split in results.items():
        row = {"method": label}
        for split in ("train", "eval"):
            imgs = by_split.get(split, {})
            names = sorted(imgs)
            if not names:
                continue
            ms = [region_metrics(imgs[n], gt(n)[0], gt(n)[1], lp) for n in names]
            for key in ms[0]:
                row[f"{split}_{key}"] = float(np.nanmean([m[key] for m in ms]))
            g = [gt(n) for n in names]
            row[f"{split}_reproj"] = sequence_reprojection_error(
                [imgs[n] for n in names], [x[1] for x in g], [x[2] for x in g], [x[3] for x in g], [x[4] for x in g]
            )
        rows.append(row)
    (out / "removal_table.json").write_text(json.dumps({"rows": rows, "timings": timings}, indent=2))

    def fmt(v: Optional[float], digits: int = 2) -> str:
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"

    has_lpips = any("train_lpips" in r for r in rows)
    head = ["method", "PSNR in mask, train", "SSIM, train"] + (["LPIPS, train"] if has_lpips else [])
    head += ["PSNR in mask, novel", "SSIM, novel"] + (["LPIPS, novel"] if has_lpips else [])
    head += ["reproj. error, train", "reproj. error, novel"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["method"], fmt(r.get("train_psnr")), fmt(r.get("train_ssim"), 3)]
        cells += [fmt(r.get("train_lpips"), 3)] if has_lpips else []
        cells += [fmt(r.get("eval_psnr")), fmt(r.get("eval_ssim"), 3)]
        cells += [fmt(r.get("eval_lpips"), 3)] if has_lpips else []
        cells += [fmt(r.get("train_reproj"), 4), fmt(r.get("eval_reproj"), 4)]
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    (out / "removal_table.md").write_text(table + "\n")
    return table


def run_cost(cfg: Cost) -> dict:
    """Median seconds per Trainer iteration: two volumes vs one (same field, sampler and rays), per field type."""
    import torch
    from nerfstudio.configs.method_configs import all_methods

    from prob3d_plugins.scripts.make_scene import main as make_scene

    tmp = Path(tempfile.mkdtemp(prefix="dn_cost_"))
    scene = tmp / "scene"
    make_scene(["object-removal", "--out", str(scene), "--resolution", "64", "--num-train", "10", "--no-progress"])
    result: dict = {"rays": cfg.rays, "seconds_per_iteration": {}}
    settings = []
    for ft in cfg.field_types:
        for two in (True, False):
            settings.append((f"{ft}, {'two volumes' if two else 'one volume'}", ft, two))
    trainers = {}
    for name, ft, two in settings:
        config = copy.deepcopy(all_methods["disentangled-nerf-small"])
        config.pipeline.datamanager.data = scene
        config.pipeline.datamanager.train_num_rays_per_batch = cfg.rays
        config.pipeline.model.field_type = ft
        config.pipeline.model.background_volume = two
        if ft == "nerfacto":
            config.pipeline.model.implementation = "torch"
            config.pipeline.model.hash_log2_size = 17
            config.pipeline.model.hash_max_res = 512
        config.output_dir, config.vis, config.machine.device_type = tmp / "runs", "tensorboard", "cpu"
        config.experiment_name = name.replace(" ", "_").replace(",", "")
        config.set_timestamp()
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        trainers[name] = trainer
    # round-robin, so that a busy machine slows every model alike and the ratios stay fair
    times: dict[str, list[float]] = {name: [] for name in trainers}
    for step in range(cfg.steps + 3):
        for name, trainer in trainers.items():
            start = time.perf_counter()
            trainer.train_iteration(step)
            times[name].append(time.perf_counter() - start)
    for name in trainers:
        result["seconds_per_iteration"][name] = statistics.median(times[name][3:])
    torch.cuda.empty_cache() if torch.cuda.is_available() else None
    secs = result["seconds_per_iteration"]
    result["two_over_one"] = {
        ft: secs[f"{ft}, two volumes"] / secs[f"{ft}, one volume"] for ft in cfg.field_types
    }
    return result


def run_render_time(cfg: RenderTime) -> dict:
    """Run ``prob3d-manipulate`` for every task and collect its seconds per frame."""
    tasks = {
        "remove": [],
        "transform": ["--translation", "0.1", "0", "0"],
        "transform (occlusion)": ["--translation", "0.1", "0", "0", "--composite", "occlusion"],
        "camouflage": ["--steps", str(cfg.edit_steps)],
        "non-negative": ["--steps", str(cfg.edit_steps)],
        "semantic": ["--prompt", "a strawberry", "--clip-model", "tiny-random", "--steps", str(cfg.edit_steps)],
    }
    out = {}
    for name, extra in tasks.items():
        task = name.split(" ")[0]
        folder = cfg.out / name.replace(" ", "_").replace("(", "").replace(")", "")
        _sh(
            ["prob3d-manipulate", str(cfg.config), task, *extra, "--max-frames", str(cfg.frames)]
            + ["--output", str(folder), "--overwrite", "--no-progress"]
        )
        rep = json.loads((folder / "manipulation.json").read_text())
        out[name] = {"seconds_per_frame": rep["seconds_per_frame"], "optimise_seconds": rep["optimise_seconds"]}
    return out


def main(command: Optional[Command] = None) -> None:
    """Run one benchmark and print its result."""
    cfg = command if command is not None else tyro.cli(Command)  # type: ignore[arg-type]
    if isinstance(cfg, Evaluate):
        print(run_evaluate(cfg))
    elif isinstance(cfg, Cost):
        print(json.dumps(run_cost(cfg), indent=2))
    else:
        print(json.dumps(run_render_time(cfg), indent=2))


if __name__ == "__main__":
    main()
