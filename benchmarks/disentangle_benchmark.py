"""Volumetric disentanglement benchmarks on a toy ``object-removal`` scene (exact background ground truth).

- ``evaluate``: the object-removal table. Trains ``disentangled-nerf-small`` (``ns-train``), inpaints every training
  frame in 2D with ``cv2.inpaint`` (Telea and Navier-Stokes) and scikit-image's biharmonic inpainting, and fits the same single-volume model
  (``--pipeline.model.background-volume False``, same field, sampler and steps) to each inpainted set, so every
  method can be compared on novel views. Scores, against the exact background renders:
  (a) PSNR / SSIM (LPIPS when its backbone is on disk) inside the object's mask, on the training and on the novel
  (evaluation) cameras; (b) the same for the 2D baselines (the inpainted frames themselves on training views, and
  their NeRF on both); (c) the reprojection error of the removed region between neighbouring views.
- ``cost``: seconds per ``Trainer.train_iteration`` of the two-volume model against the single-volume one at the
  same rays per step, for the k-planes and the nerfacto field (iterations interleaved, so load hits all alike).
- ``camouflage-score``: the two-part camouflage score (``prob3d_plugins/disentangle/edit_scores.py``) of the
  identity, removal and camouflage with a position-only and a view-dependent colour field: colour match (in-mask
  PSNR against the background render), in-mask PSNR against the exact background (removal's ground truth), and
  shape kept (accumulation and depth against the unedited foreground's).
- ``foreground-only``: Fig. 6.9 (b), a NeRF trained on the masked foreground region alone (the background volume
  of a run on the inverted-mask copy) beside ours, against the exact foreground (the photo inside the mask, nothing
  outside it).
- ``summary``: mean and spread (sample std) over scenes of the ``removal_table.json`` / ``camouflage_table.json``
  files of several scenes.
- ``render-time``: seconds per rendered frame of each ``prob3d-manipulate`` task on a trained run.
- ``noisy-masks``: a copy of a scene whose training masks are dilated, eroded or jittered (train on it, then score
  its removal with ``edits``: removal against mask noise, thesis Fig. 6.9d).
- ``edits``: against the exact renders of toy object-removal scenes: the scene's own transform (signed vs occlusion
  composite, with and without the edited proposal sampling) inside the union of the old and new masks; camouflage
  (ours and the pre-issue-15 signed-colour composite) against the background inside the mask; removal of several
  runs (shadows on/off, noisy training masks) inside the mask and in the object's shadow.

Examples::

    python benchmarks/disentangle_benchmark.py evaluate --out /tmp/dn_bench --steps 1000
    python benchmarks/disentangle_benchmark.py cost --steps 20
    python benchmarks/disentangle_benchmark.py edits --runs RUN_A/config.yml RUN_B/config.yml
    python benchmarks/disentangle_benchmark.py render-time --config /tmp/dn_bench/runs/ours/disentangled-nerf-small/run/config.yml
"""

from __future__ import annotations

import copy
import json
import math
import shlex
import statistics
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional, Union

import numpy as np
import tyro

from prob3d_plugins.common.image_metrics import psnr_from_mse
from prob3d_plugins.disentangle.dataparser import read_mask
from prob3d_plugins.disentangle.scene_copies import make_inpainted_scene, make_noisy_mask_scene, read_rgb, scene_frames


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
    backgrounds: tuple[int, ...] = (1, 0)
    """Background volumes of the timed models: 0 = the single-volume model, 1 = one object, K = K objects (the
    scene then has K objects: ``prob3d-make-scene object-removal --num-objects K``; fewer backgrounds train on its
    first objects' masks)."""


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


@dataclass
class Edits:
    """Transform, camouflage and removal against the exact ground truth of toy object-removal scenes."""

    runs: tuple[Path, ...] = ()
    """config.yml of trained disentangled-nerf runs. The first is scored on every edit; all on removal (with the
    shadow region and, for runs trained on noisy masks, the noise named by their experiment)."""
    train_stride: int = 4
    """Score every N-th training camera (all evaluation cameras are scored)."""
    camouflage_steps: int = 200
    """Optimisation steps of camouflage (eq 6.4), ours and the old signed-colour composite."""
    out: Path = Path("/tmp/dn_edits")
    """Where the table (edits_table.md / .json) goes."""
    truth_scene: Optional[Path] = None
    """Score the transform against another object-removal scene made with the same options but another
    ``--edit-*`` (same training images, checked): its edit and edited renders replace the run's own."""
    only_transform: bool = False
    """Score the transform variants only (no removal, camouflage)."""
    only_removal: bool = False
    """Score removal only (every run; e.g. runs trained on noisy masks)."""
    only_composition: bool = False
    """Score the composition ablation only (Fig. 6.9 c1-c4: eq 6.3, its alternatives and our occlusion
    composite, all with added samples in the mask-hull box), for every run."""
    edit_samples: int = 32
    """Samples added across the moved box per ray (``prob3d-manipulate transform --edit-samples``)."""
    box_margins: tuple[float, ...] = ()
    """Also score the occlusion composite with added samples, confined and not, with the mask-hull box grown by
    each of these shares of its size on every side."""
    mask_scene: Optional[Path] = None
    """Take the scoring masks from this scene (matched by image name): the clean scene, for runs trained on
    noisy masks, so that every run is scored inside the true object mask."""


@dataclass
class NoisyMasks:
    """A copy of an object-removal scene with corrupted *training* masks (removal against mask noise)."""

    scene: Path = Path()
    """The object-removal scene."""
    out: Path = Path()
    """The copy to write (skipped when it exists)."""
    kind: str = "dilate"
    """``dilate``, ``erode`` or ``jitter`` (a random shift by ``pixels`` per mask)."""
    pixels: int = 2
    """Size of the corruption, in pixels."""
    seed: int = 0
    """Seed of the jitter."""


@dataclass
class CamouflageScore:
    """The two-part camouflage score of the identity, removal and camouflage (position-only and view-dependent)."""

    config: Path = Path()
    """config.yml of a trained disentangled-nerf run on an object-removal scene."""
    steps: int = 200
    """Optimisation steps of each camouflage."""
    rays: int = 1024
    """Rays per camouflage step."""
    train_stride: int = 4
    """Score every N-th training camera (all evaluation cameras are scored)."""
    opacity: float = 0.5
    """Shape kept scores the pixels of the mask where the unedited foreground's accumulation exceeds this."""
    out: Path = Path("/tmp/dn_camouflage")
    """Where camouflage_table.md / .json go."""


@dataclass
class ForegroundOnly:
    """Fig. 6.9 (b): a NeRF trained on the masked foreground region alone, beside ours (eq 6.2's foreground)."""

    out: Path = Path("/tmp/dn_bench")
    """The ``evaluate`` working folder of one scene (its scene and ``runs/ours`` are reused)."""
    scene: Optional[Path] = None
    """The object-removal scene (default: OUT/scene)."""
    steps: int = 1000
    """Training steps (as ``evaluate``'s)."""
    rays: int = 1024
    """Rays per step."""
    threads: int = 2
    """torch threads of the training process."""


@dataclass
class Summary:
    """Mean and spread over scenes of the benchmark's JSON tables."""

    tables: tuple[Path, ...] = ()
    """``removal_table.json`` or ``camouflage_table.json`` files, one per scene (all of one kind)."""
    out: Optional[Path] = None
    """Also write the Markdown table here."""


Command = Union[
    Annotated[NoisyMasks, tyro.conf.subcommand("noisy-masks")],
    Annotated[CamouflageScore, tyro.conf.subcommand("camouflage-score")],
    Annotated[ForegroundOnly, tyro.conf.subcommand("foreground-only")],
    Annotated[Summary, tyro.conf.subcommand("summary")],
    Annotated[Evaluate, tyro.conf.subcommand("evaluate")],
    Annotated[Edits, tyro.conf.subcommand("edits")],
    Annotated[Cost, tyro.conf.subcommand("cost")],
    Annotated[RenderTime, tyro.conf.subcommand("render-time")],
]


def _sh(cmd: list[str], env: Optional[dict] = None) -> None:
    import os

    print("+ " + shlex.join(cmd), flush=True)
    subprocess.run(cmd, check=True, env=None if env is None else {**os.environ, **env})


def _render_split(config: Path, what: str) -> dict:
    """Render every train and eval camera of a run: ``what`` = ``background`` (our removal) or ``full``."""
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.common import compat
    from prob3d_plugins.disentangle.tasks import removal_renderer, render_image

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
    from prob3d_plugins.disentangle.removal_metrics import region_metrics, sequence_reprojection_error

    out = cfg.out.resolve()
    scene = cfg.scene.resolve() if cfg.scene is not None else out / "scene"
    if cfg.scene is None:
        _sh(
            ["prob3d-make-scene", "object-removal", "--output-dir", str(scene), "--resolution", str(cfg.resolution)]
            + ["--num-train", str(cfg.num_train), "--num-eval", str(cfg.num_eval), "--no-progress"]
        )
    runs = out / "runs"
    timings = {}
    start = time.time()
    ours = _train(scene, runs, "ours", cfg, [])
    timings["ours_train_s"] = time.time() - start
    baselines = {}
    for method in ("telea", "ns", "biharmonic"):
        data = make_inpainted_scene(scene, out / f"inpainted_{method}", method)
        start = time.time()
        baselines[method] = (
            data,
            _train(data, runs, f"inpaint_{method}", cfg, ["--pipeline.model.background-volume", "False"]),
        )
        timings[f"inpaint_{method}_train_s"] = time.time() - start

    frames = scene_frames(scene)

    def gt(name: str) -> tuple:
        f = frames[name]
        c2w = np.asarray(f["transform_matrix"], dtype=np.float64)
        intr = (f["fl_x"], f["fl_y"], f["cx"], f["cy"])
        return (
            read_rgb(scene / f["background_file_path"]),
            read_mask(scene / f["foreground_mask_path"]),
            np.load(scene / f["background_depth_file_path"]),
            c2w,
            intr,
        )

    results: dict[str, dict[str, dict[str, np.ndarray]]] = {
        "ours (background volume)": _render_split(ours, "background")
    }
    for method, (data, config) in baselines.items():
        label = {"telea": "cv2.inpaint Telea", "ns": "cv2.inpaint Navier-Stokes", "biharmonic": "skimage biharmonic"}
        inpainted = {
            n: read_rgb(data / f["file_path"]) for n, f in scene_frames(data).items() if f.get("split") == "train"
        }
        results[f"{label[method]} (2D, per frame)"] = {"train": inpainted, "eval": {}}
        results[f"{label[method]} + NeRF"] = _render_split(config, "full")
    results["ground truth"] = {
        split: {n: gt(n)[0] for n, f in frames.items() if f.get("split") == split} for split in ("train", "eval")
    }
    from prob3d_plugins.protocol.evaluate import spatial_lpips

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

    from prob3d_plugins.scenes.generate import ObjectRemovalOptions, generate

    tmp = Path(tempfile.mkdtemp(prefix="dn_cost_"))
    scene = tmp / "scene"
    objects = max(1, *cfg.backgrounds)
    generate(ObjectRemovalOptions(out=scene, resolution=64, num_train=10, num_objects=objects, progress=False))
    result: dict = {"rays": cfg.rays, "seconds_per_iteration": {}}

    def label(k: int) -> str:
        return {0: "one volume", 1: "two volumes"}.get(k, f"{k + 1} volumes ({k} objects)")

    settings = [(f"{ft}, {label(k)}", ft, k) for ft in cfg.field_types for k in cfg.backgrounds]
    trainers = {}
    for name, ft, k in settings:
        config = copy.deepcopy(all_methods["disentangled-nerf-small"])
        config.pipeline.datamanager.data = scene
        config.pipeline.datamanager.train_num_rays_per_batch = cfg.rays
        config.pipeline.model.field_type = ft
        config.pipeline.model.background_volume = k > 0
        config.pipeline.model.num_objects = max(k, 1)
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
    if {0, 1} <= set(cfg.backgrounds):
        result["two_over_one"] = {ft: secs[f"{ft}, {label(1)}"] / secs[f"{ft}, {label(0)}"] for ft in cfg.field_types}
    for k in cfg.backgrounds:
        if k > 1 and 1 in cfg.backgrounds:
            result[f"{k}_objects_over_1"] = {
                ft: secs[f"{ft}, {label(k)}"] / secs[f"{ft}, {label(1)}"] for ft in cfg.field_types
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
            ["prob3d-manipulate", task, "--load-config", str(cfg.config), *extra, "--max-frames", str(cfg.frames)]
            + ["--output-dir", str(folder), "--overwrite", "--no-progress"]
        )
        rep = json.loads((folder / "manipulation.json").read_text())
        out[name] = {"seconds_per_frame": rep["seconds_per_frame"], "optimise_seconds": rep["optimise_seconds"]}
    return out


def _legacy_camouflage_colours(colours, sv):
    """The camouflage composite before issue 15 (for comparison only): new colours times the *signed* foreground
    weights, so the hidden background is removed with the new colours instead of its own."""
    from prob3d_plugins.disentangle.volume_mixing import recombine

    fg_w = sv.foreground.weights.detach()
    light = fg_w * colours(sv.ray_samples.frustums.get_positions())
    bg = sv.background
    return recombine(type(bg)(bg.weights.detach(), bg.colours.detach()), fg_w, light, "signed")


def _other_edit(scene: Path, image_filenames) -> dict:
    """The edit metadata (``scene_edit``, ``edited_filenames``, ``edited_mask_filenames``) of another scene for the
    given images, after checking that its images are the same files' content."""
    meta = json.loads((scene / "transforms.json").read_text())
    frames = {Path(f["file_path"]).name: f for f in meta["frames"]}
    first = Path(image_filenames[0])
    if first.read_bytes() != (scene / frames[first.name]["file_path"]).read_bytes():
        raise SystemExit(f"--truth-scene {scene}: its images differ from the run's ({first.name})")
    return {
        "scene_edit": meta["prob3d"]["edit"],
        "edited_filenames": [scene / frames[Path(p).name]["edited_file_path"] for p in image_filenames],
        "edited_mask_filenames": [scene / frames[Path(p).name]["edited_mask_path"] for p in image_filenames],
    }


def _legacy_camouflage(model, train_cams, steps: int):
    """Camouflage fitted and rendered with :func:`_legacy_camouflage_colours`: (renderer, losses)."""
    import torch

    from prob3d_plugins.disentangle import tasks as T

    colours = T.ColourField(model.scene_box.aabb).to(model.device)
    gen = torch.Generator().manual_seed(0)

    def legacy_loss(step: int):
        rays = model.collider(T.random_rays(train_cams, 1024, gen, model.device))
        with torch.no_grad():
            sv = T.sample_volumes(model, rays)
        return T.camouflage_loss(_legacy_camouflage_colours(colours, sv), sv.background.light.sum(dim=-2))

    losses = T.optimise(colours, legacy_loss, steps, 1e-2)

    def legacy_render(ray_bundle):
        sv = T.sample_volumes(model, ray_bundle)
        rgb = _legacy_camouflage_colours(colours, sv)
        return T._finish(model, rgb, sv.background.weights + sv.foreground.weights, sv.ray_samples)

    return legacy_render, losses


def _legacy_max_density_renderer(model, transform, composite: str, bounds):
    """Transform rendered with the edit sampling before this benchmark's fix (for comparison only): every
    proposal level sees ``max(density(p), density(T^-1 p) / s)``, the moved part gated to ``bounds`` grown by 5 %,
    with the per-ray sample count unchanged (samples are moved, not added)."""
    import torch

    from prob3d_plugins.disentangle import tasks as T
    from prob3d_plugins.disentangle.volume_mixing import foreground_volume, recombine, recombine_weights
    from prob3d_plugins.disentangle.volume_mixing import transform_ray_samples as moved_samples

    pad = 0.05 * (bounds[1] - bounds[0]).clamp_min(1e-3)
    lo, hi = bounds[0] - pad, bounds[1] + pad

    def edited(fn):
        def density(x, *args, **kwargs):
            src = transform.inverse_apply(x)
            moved = fn(src, *args, **kwargs) / transform.scale
            inside = ((src >= lo.to(src)) & (src <= hi.to(src))).all(dim=-1, keepdim=True)
            return torch.maximum(fn(x, *args, **kwargs), torch.where(inside, moved, torch.zeros_like(moved)))

        return density

    def render(ray_bundle):
        fns = [edited(fn) for fn in model.proposal_density_fns(ray_bundle)]
        sv = T.sample_volumes(model, ray_bundle, fns)
        full_m, bg_m = model.volumes(moved_samples(sv.ray_samples, transform))
        fg = foreground_volume(full_m, bg_m)
        rgb = recombine(sv.background, fg.weights, fg.light, composite)
        return T._finish(model, rgb, recombine_weights(sv.background.weights, fg.weights, composite), sv.ray_samples)

    return render


def run_edits(cfg: Edits) -> str:
    """Score transform variants, camouflage (ours and the old composite) and removal against exact renders."""
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.common import compat
    from prob3d_plugins.disentangle import tasks as T
    from prob3d_plugins.disentangle.bounds import mask_hull_bounds, training_masks
    from prob3d_plugins.disentangle.removal_metrics import (
        EditTruth,
        _load_mask,
        _load_rgb,
        region_metrics,
        scene_edit_in_model_frame,
    )
    from prob3d_plugins.disentangle.volume_mixing import ALTERNATIVES

    compat.apply()
    if not cfg.runs:
        raise SystemExit("edits: pass --runs CONFIG [CONFIG ...]")
    rows: list[dict] = []

    def cameras_of(pipeline):
        dm = pipeline.datamanager
        out = []
        for split, ds, stride in (("train", dm.train_dataset, cfg.train_stride), ("eval", dm.eval_dataset, 1)):
            md = dict(ds._dataparser_outputs.metadata)
            if cfg.truth_scene is not None:
                md.update(_other_edit(cfg.truth_scene, ds._dataparser_outputs.image_filenames))
            if cfg.mask_scene is not None:
                frames = scene_frames(cfg.mask_scene)
                md["foreground_mask_filenames"] = [
                    cfg.mask_scene / frames[Path(p).name]["foreground_mask_path"]
                    for p in ds._dataparser_outputs.image_filenames
                ]
            out.append((split, ds.cameras.to(pipeline.model.device), list(range(0, len(ds.cameras), stride)), md))
        return out

    def score(model, renderer, kind: str, cams, transform=None, box=None) -> dict:
        """Mean scores per split; with ``transform`` and ``box`` also the PSNR outside the scored region and the
        share of pixels whose rays cross the moved box (the only ones edit sampling may change)."""
        res = {}
        for split, cameras, idx, md in cams:
            truth = EditTruth.from_metadata(md, kind)  # type: ignore[arg-type]
            scores, crossed = [], []
            for i in idx:
                with torch.no_grad():
                    rgb = T.render_image(renderer, model, cameras, i)["rgb"].cpu().numpy()
                one = truth.score(i, rgb)
                region = np.zeros(rgb.shape[:2], dtype=bool)
                for m in truth.masks[i]:
                    region |= _load_mask(m)
                one["psnr_outside"] = region_metrics(rgb, _load_rgb(truth.images[i]), ~region)["psnr"]
                scores.append(one)
                if transform is not None and box is not None:
                    rays = model.collider(cameras.generate_rays(camera_indices=i).flatten().to(model.device))
                    t_in, t_out = T.box_intervals(rays, transform, box)
                    crossed.append(float((t_out > t_in).float().mean()))
            for key in ("psnr", "ssim", "psnr_image", "psnr_outside"):
                res[f"{split}_{key}"] = float(np.nanmean([s_[key] for s_ in scores]))
            if crossed:
                res[f"{split}_pixels_in_moved_box"] = float(np.mean(crossed))
        return res

    def shadow_score(model, cams) -> dict:
        """The background volume in the object's shadow: pixels outside the mask where the photo and the exact
        background differ by more than 0.05 (mean over channels)."""
        res = {}
        renderer = T.removal_renderer(model)
        for split, cameras, idx, md in cams:
            err_gt, err_photo, n = [], [], 0
            for i in idx:
                photo = _load_rgb(md_images[split][i])
                gt = _load_rgb(md["background_filenames"][i])
                mask = _load_mask(md["foreground_mask_filenames"][i])
                shadow = (~mask) & (np.abs(photo - gt).mean(axis=-1) > 0.05)
                if not shadow.any():
                    continue
                with torch.no_grad():
                    rgb = T.render_image(renderer, model, cameras, i)["rgb"].cpu().numpy()
                err_gt.append(np.mean((rgb[shadow] - gt[shadow]) ** 2) * shadow.sum())
                err_photo.append(np.mean((rgb[shadow] - photo[shadow]) ** 2) * shadow.sum())
                n += int(shadow.sum())
            if n:
                res[f"{split}_shadow_psnr_vs_truth"] = psnr_from_mse(sum(err_gt) / n)
                res[f"{split}_shadow_psnr_vs_photo"] = psnr_from_mse(sum(err_photo) / n)
                res[f"{split}_shadow_pixels"] = n
        return res

    for k, config in enumerate(cfg.runs):
        _, pipeline, _, _ = eval_setup(Path(config), test_mode="test")
        pipeline.eval()
        model = pipeline.model
        cams = cameras_of(pipeline)
        dm = pipeline.datamanager
        md_images = {
            "train": dm.train_dataset._dataparser_outputs.image_filenames,
            "eval": dm.eval_dataset._dataparser_outputs.image_filenames,
        }
        name = Path(config).parents[2].name
        if cfg.truth_scene is not None:
            name += f" vs {cfg.truth_scene.name}"
        start = time.perf_counter()
        if cfg.only_composition:
            dp = dm.train_dataparser_outputs
            edit = scene_edit_in_model_frame(dp)
            hull_box = mask_hull_bounds(
                dm.train_dataset.cameras, training_masks(dm.train_dataset, 1), model.scene_box.aabb.to(model.device)
            )
            variants = {
                "c1: eq 6.3 (signed)": T.transform_renderer(model, edit, "signed", hull_box, True, cfg.edit_samples),
                "occlusion (ours, default)": T.transform_renderer(
                    model, edit, "occlusion", hull_box, True, cfg.edit_samples
                ),
            }
            for kind in ALTERNATIVES:
                variants[f"{kind.split('-')[0]}: {kind[3:].replace('-', ' ')}"] = T.composition_alternative_renderer(
                    model, edit, kind, hull_box, cfg.edit_samples
                )
            for label, renderer in variants.items():
                rows.append({"run": name, "task": f"composition, {label}", **score(model, renderer, "edited", cams)})
                print(json.dumps(rows[-1]), flush=True)
            continue
        if not cfg.only_transform:
            rows.append(
                {
                    "run": name,
                    "task": "remove",
                    **score(model, T.removal_renderer(model), "background", cams),
                    **shadow_score(model, cams),
                    "seconds": time.perf_counter() - start,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
        if k > 0 or cfg.only_removal:
            continue
        dp = dm.train_dataparser_outputs
        if cfg.truth_scene is not None:
            dp = copy.copy(dp)
            dp.metadata = {**dp.metadata, **_other_edit(cfg.truth_scene, dp.image_filenames)}
        edit = scene_edit_in_model_frame(dp)
        fg_box = T.foreground_bounds(model)
        hull_box = mask_hull_bounds(
            dm.train_dataset.cameras, training_masks(dm.train_dataset, 1), model.scene_box.aabb.to(model.device)
        )
        boxes = {"foreground-density box": fg_box, "mask-hull box": hull_box}
        print(json.dumps({"run": name, **{k: None if b is None else b.tolist() for k, b in boxes.items()}}))
        ident = T.transform_renderer(model, T.Similarity.from_params(), "signed")
        rows.append(
            {"run": name, "task": "no edit (full render) vs edited truth", **score(model, ident, "edited", cams)}
        )
        print(json.dumps(rows[-1]), flush=True)
        for composite in ("signed", "occlusion"):
            boxes_of: dict = {}  # label -> the box whose moved copy the score's "pixels in moved box" counts
            variants = {
                "edit sampling off, whole foreground moved": T.transform_renderer(
                    model, edit, composite, hull_box, False, confine=False
                ),
                "max-density sampling, foreground-density box, whole foreground moved (before)": (
                    _legacy_max_density_renderer(model, edit, composite, fg_box)
                ),
                "max-density sampling, mask-hull box, whole foreground moved": _legacy_max_density_renderer(
                    model, edit, composite, hull_box
                ),
                "added samples, mask-hull box, whole foreground moved": T.transform_renderer(
                    model, edit, composite, hull_box, True, cfg.edit_samples, confine=False
                ),
                "edit sampling off, confined to the mask-hull box": T.transform_renderer(
                    model, edit, composite, hull_box, False
                ),
                "added samples, confined to the mask-hull box (now)": T.transform_renderer(
                    model, edit, composite, hull_box, True, cfg.edit_samples
                ),
            }
            for margin in cfg.box_margins if composite == "occlusion" and hull_box is not None else ():
                pad = margin * (hull_box[1] - hull_box[0])
                grown = torch.stack([hull_box[0] - pad, hull_box[1] + pad])
                for confine in (False, True):
                    how = "confined to" if confine else "whole foreground moved, with"
                    label = f"added samples, {how} the mask-hull box grown by {100 * margin:g} %"
                    variants[label] = T.transform_renderer(
                        model, edit, composite, grown, True, cfg.edit_samples, confine
                    )
                    boxes_of[label] = grown
            for label, renderer in variants.items():
                start = time.perf_counter()
                box = boxes_of.get(label, fg_box if "foreground-density" in label else hull_box)
                rows.append(
                    {
                        "run": name,
                        "task": f"transform, {composite}, {label}",
                        **score(model, renderer, "edited", cams, edit, box),
                        "seconds": time.perf_counter() - start,
                    }
                )
                print(json.dumps(rows[-1]), flush=True)
        if cfg.only_transform:
            continue
        train_cams = dm.train_dataset.cameras.to(model.device)
        start = time.perf_counter()
        res = T.camouflage(model, train_cams, steps=cfg.camouflage_steps, num_rays=1024, progress=False)
        rows.append(
            {
                "run": name,
                "task": "camouflage (ours)",
                **score(model, res.renderer, "background", cams),
                "loss_first": res.losses[0],
                "loss_last": res.losses[-1],
                "seconds": time.perf_counter() - start,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
        legacy_render, losses = _legacy_camouflage(model, train_cams, cfg.camouflage_steps)
        rows.append(
            {
                "run": name,
                "task": "camouflage (old signed-colour composite)",
                **score(model, legacy_render, "background", cams),
                "loss_first": losses[0],
                "loss_last": losses[-1],
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "edits_table.json").write_text(json.dumps(rows, indent=2))
    head = [
        "run",
        "task",
        "PSNR region, train",
        "SSIM, train",
        "PSNR image, train",
        "PSNR outside, train",
        "PSNR region, novel",
        "SSIM, novel",
        "PSNR image, novel",
        "PSNR outside, novel",
        "pixels in moved box, train / novel",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["run"], r["task"]]
        for split in ("train", "eval"):
            cells += [
                f"{r.get(f'{split}_psnr', float('nan')):.2f}",
                f"{r.get(f'{split}_ssim', float('nan')):.3f}",
                f"{r.get(f'{split}_psnr_image', float('nan')):.2f}",
                f"{r.get(f'{split}_psnr_outside', float('nan')):.2f}",
            ]
        crossed = [r.get(f"{split}_pixels_in_moved_box") for split in ("train", "eval")]
        cells.append(" / ".join("-" if c is None else f"{100 * c:.1f} %" for c in crossed))
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    (cfg.out / "edits_table.md").write_text(table + "\n")
    return table


def run_foreground_only(cfg: ForegroundOnly) -> str:
    """Train ``disentangled-nerf-small`` on the inverted-mask copy (its background volume sees only the object's
    pixels: the direct foreground NeRF) and score both foregrounds against the exact one, the photo inside the
    object's mask and nothing outside it (accumulation = the mask), shown on white."""
    import torch

    from prob3d_plugins.common.runs import load_pipeline
    from prob3d_plugins.disentangle.scene_copies import make_foreground_only_scene

    out = cfg.out.resolve()
    scene = cfg.scene.resolve() if cfg.scene is not None else out / "scene"
    data = make_foreground_only_scene(scene, out / "foreground_only_scene")
    ev = Evaluate(out=out, scene=scene, steps=cfg.steps, rays=cfg.rays, threads=cfg.threads)
    direct = _train(data, out / "runs", "foreground_only", ev, [])
    ours = out / "runs" / "ours" / "disentangled-nerf-small" / "run" / "config.yml"
    frames = scene_frames(scene)
    rows = []
    for label, config, prefix in (
        ("ours: eq 6.2 (full - background)", ours, "foreground"),
        ("NeRF on the masked foreground region alone", direct, "background"),
    ):
        pipeline = load_pipeline(config, "test")
        model = pipeline.model
        row: dict = {"method": label}
        for split, ds in (("train", pipeline.datamanager.train_dataset), ("eval", pipeline.datamanager.eval_dataset)):
            cams = ds.cameras.to(model.device)
            names = [p.name for p in ds._dataparser_outputs.image_filenames]
            scores = []
            for i, name in enumerate(names):
                f = frames[name]
                photo = read_rgb(scene / f["file_path"])
                mask = read_mask(scene / f["foreground_mask_path"])
                with torch.no_grad():
                    o = model.get_outputs_for_camera(cams[i : i + 1])
                acc = o[f"accumulation_{prefix}"].cpu().numpy()[..., 0].clip(0, 1)
                rgb = o[f"rgb_{prefix}"].cpu().numpy()
                if prefix == "foreground":  # premultiplied light: show it on white as the others are
                    rgb = rgb + (1.0 - acc[..., None])
                truth = np.where(mask[..., None], photo, 1.0)
                err = (np.clip(rgb, 0, 1) - truth) ** 2
                scores.append(
                    {
                        "psnr_image": float(np.mean([psnr_from_mse(float(err[..., c].mean())) for c in range(3)])),
                        "psnr_mask": float(np.mean([psnr_from_mse(float(err[..., c][mask].mean())) for c in range(3)])),
                        "accumulation_inside": float(acc[mask].mean()),
                        "accumulation_outside": float(acc[~mask].mean()),
                    }
                )
            for key in scores[0]:
                row[f"{split}_{key}"] = float(np.mean([s_[key] for s_ in scores]))
        rows.append(row)
    (out / "foreground_only_table.json").write_text(json.dumps({"rows": rows}, indent=2))
    return _foreground_markdown({r["method"]: {k: (v, None) for k, v in r.items() if k != "method"} for r in rows})


def _foreground_markdown(rows: dict) -> str:
    head = ["foreground"]
    for split in ("train", "novel"):
        head += [f"PSNR image, {split}", f"PSNR in mask, {split}", f"acc. in mask, {split}"]
        head += [f"acc. outside mask, {split}"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, vals in rows.items():
        cells = [name]
        for split in ("train", "eval"):
            for key, digits in (
                ("psnr_image", 2),
                ("psnr_mask", 2),
                ("accumulation_inside", 3),
                ("accumulation_outside", 3),
            ):
                cells.append(_cell(*vals.get(f"{split}_{key}", (None, None)), digits))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _camouflage_without_background(model, train_cams, steps: int, rays: int):
    """Camouflage fitted with the objective before issue 34 (for comparison only): eq 6.4 on the light alone, i.e.
    with a black background colour in the objective, rendered as every renderer does (evaluation colour)."""
    import torch

    from prob3d_plugins.disentangle import tasks as T

    colours = T.ColourField(model.scene_box.aabb).to(model.device)
    gen = torch.Generator().manual_seed(0)
    black = torch.zeros(3, device=model.device)

    def loss_fn(step: int):
        bundle = model.collider(T.random_rays(train_cams, rays, gen, model.device))
        with torch.no_grad():
            sv = T.sample_volumes(model, bundle)
        return T.camouflage_objective(colours, sv, black)

    T.optimise(colours, loss_fn, steps, 1e-2)
    return T.recoloured_renderer(model, colours)


CAMOUFLAGE_KEYS = ("colour_match", "psnr_truth", "shape_kept", "accumulation_kept", "depth_error")


def run_camouflage_score(cfg: CamouflageScore) -> str:
    """Score the identity, removal and both camouflages on a run's training (every ``train_stride``-th) and
    evaluation cameras; returns the Markdown table."""
    import torch

    from prob3d_plugins.common.runs import load_pipeline
    from prob3d_plugins.disentangle import tasks as T
    from prob3d_plugins.disentangle.edit_scores import camouflage_score
    from prob3d_plugins.disentangle.removal_metrics import _load_mask, _load_rgb, region_metrics

    pipeline = load_pipeline(cfg.config, "test")
    model = pipeline.model
    dm = pipeline.datamanager
    train_cams = dm.train_dataset.cameras.to(model.device)
    renderers: dict = {
        "identity (no edit)": T.transform_renderer(model, T.Similarity.identity()),
        "removal (background volume)": T.removal_renderer(model),
    }
    seconds: dict = {}
    for view_dependent in (False, True):
        label = f"camouflage, {'view-dependent' if view_dependent else 'position-only'} colours"
        start = time.perf_counter()
        res = T.camouflage(model, train_cams, cfg.steps, cfg.rays, progress=False, view_dependent=view_dependent)
        seconds[label] = time.perf_counter() - start
        renderers[label] = res.renderer
    start = time.perf_counter()
    before = "camouflage, position-only colours, objective without the background colour (before issue 34)"
    renderers[before] = _camouflage_without_background(model, train_cams, cfg.steps, cfg.rays)
    seconds[before] = time.perf_counter() - start
    per: dict = {label: {"train": [], "eval": []} for label in renderers}
    for split, ds, stride in (("train", dm.train_dataset, cfg.train_stride), ("eval", dm.eval_dataset, 1)):
        md = ds._dataparser_outputs.metadata
        cams = ds.cameras.to(model.device)
        for i in range(0, len(cams), stride):
            mask = torch.from_numpy(_load_mask(md["foreground_mask_filenames"][i]))
            truth = _load_rgb(md["background_filenames"][i])
            with torch.no_grad():
                images = {
                    k: {n: v.cpu() for n, v in T.render_image(r, model, cams, i).items()} for k, r in renderers.items()
                }
            unedited, background = images["identity (no edit)"], images["removal (background volume)"]["rgb"]
            for label, img in images.items():
                one = camouflage_score(img, unedited, background, mask, cfg.opacity)
                one["psnr_truth"] = region_metrics(img["rgb"].numpy(), truth, mask.numpy())["psnr"]
                per[label][split].append(one)
    rows = []
    for label, splits in per.items():
        row: dict = {"task": label, "seconds": seconds.get(label)}
        for split, scores in splits.items():
            for key in CAMOUFLAGE_KEYS:
                row[f"{split}_{key}"] = float(np.nanmean([sc[key] for sc in scores]))
        rows.append(row)
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "camouflage_table.json").write_text(
        json.dumps({"config": str(cfg.config), "opacity": cfg.opacity, "rows": rows}, indent=2)
    )
    table = _camouflage_markdown({r["task"]: {k: (v, None) for k, v in r.items() if k != "task"} for r in rows})
    (cfg.out / "camouflage_table.md").write_text(table + "\n")
    return table


def _cell(mean: Optional[float], std: Optional[float], digits: int) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    if mean >= 99.99 and digits == 2:
        return "identical"
    return f"{mean:.{digits}f}" + ("" if std is None or math.isnan(std) else f" ± {std:.{digits}f}")


def _camouflage_markdown(rows: dict) -> str:
    head = ["task"]
    for split in ("train", "novel"):
        head += [
            f"colour match (PSNR vs background render), {split}",
            f"PSNR vs exact background, {split}",
            f"shape kept, {split}",
            f"depth error, {split}",
        ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task, vals in rows.items():
        cells = [task]
        for split in ("train", "eval"):
            for key, digits in (("colour_match", 2), ("psnr_truth", 2), ("shape_kept", 3), ("depth_error", 3)):
                cells.append(_cell(*vals.get(f"{split}_{key}", (None, None)), digits))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _nanmean(values: list) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def run_summary(cfg: Summary) -> str:
    """Mean ± sample std over the tables (one per scene) of every numeric column, rows matched by name."""
    data = [json.loads(Path(t).read_text()) for t in cfg.tables]
    if not data:
        raise SystemExit("summary: pass --tables A.json B.json ...")
    data = [{"rows": d} if isinstance(d, list) else d for d in data]  # edits_table.json is a list of rows
    key = "task" if "task" in data[0]["rows"][0] else "method"
    foreground = "train_accumulation_outside" in data[0]["rows"][0]
    merged: dict = {}
    for table in data:
        for row in table["rows"]:
            for col, value in row.items():
                if col != key and isinstance(value, (int, float)) and value is not None:
                    merged.setdefault(row[key], {}).setdefault(col, []).append(float(value))
    stats = {
        name: {
            col: (_nanmean(v), float(np.nanstd(v, ddof=1)) if np.isfinite(v).sum() > 1 else float("nan"))
            for col, v in cols.items()
        }
        for name, cols in merged.items()
    }
    if key == "task" and "train_colour_match" not in data[0]["rows"][0]:  # edits rows (the composition ablation)
        head = ["task", "PSNR region, train", "SSIM, train", "PSNR image, train", "PSNR region, novel", "SSIM, novel"]
        head += ["PSNR image, novel"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for name, cols in stats.items():
            cells = [name]
            for split in ("train", "eval"):
                for col, digits in (("psnr", 2), ("ssim", 3), ("psnr_image", 2)):
                    cells.append(_cell(*cols.get(f"{split}_{col}", (None, None)), digits))
            lines.append("| " + " | ".join(cells) + " |")
        table = "\n".join(lines)
    elif key == "task":
        table = _camouflage_markdown(stats)
    elif foreground:
        table = _foreground_markdown(stats)
    else:
        head = ["method", "PSNR in mask, train", "SSIM, train", "PSNR in mask, novel", "SSIM, novel"]
        head += ["reproj. error, train", "reproj. error, novel"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for name, cols in stats.items():
            cells = [name]
            for col, digits in (
                ("train_psnr", 2),
                ("train_ssim", 3),
                ("eval_psnr", 2),
                ("eval_ssim", 3),
                ("train_reproj", 4),
                ("eval_reproj", 4),
            ):
                cells.append(_cell(*cols.get(col, (None, None)), digits))
            lines.append("| " + " | ".join(cells) + " |")
        table = "\n".join(lines)
    table += f"\n\n(mean ± sample std over {len(data)} scenes)"
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(table + "\n")
    return table


def main(command: Optional[Command] = None) -> None:
    """Run one benchmark and print its result."""
    cfg = command if command is not None else tyro.cli(Command)  # type: ignore[arg-type]
    if isinstance(cfg, Evaluate):
        print(run_evaluate(cfg))
    elif isinstance(cfg, NoisyMasks):
        print(make_noisy_mask_scene(cfg.scene, cfg.out, cfg.kind, cfg.pixels, cfg.seed))
    elif isinstance(cfg, Edits):
        print(run_edits(cfg))
    elif isinstance(cfg, CamouflageScore):
        print(run_camouflage_score(cfg))
    elif isinstance(cfg, Summary):
        print(run_summary(cfg))
    elif isinstance(cfg, ForegroundOnly):
        print(run_foreground_only(cfg))
    elif isinstance(cfg, Cost):
        print(json.dumps(run_cost(cfg), indent=2))
    else:
        print(json.dumps(run_render_time(cfg), indent=2))


if __name__ == "__main__":
    main()
