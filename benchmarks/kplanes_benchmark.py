"""K-Planes benchmarks at equal wall-clock time, through nerfstudio's own Trainer and Pipeline.

Subcommands (each prints a markdown table and writes ``<out>/<name>.json`` and ``<out>/<name>.md``):

- ``suite``: kplanes-small (explicit, hybrid) vs tensorf and nerfacto at equal time on held-out scenes (``SUITE``:
  validation scenes for tuning, test scenes for reporting), with a PSNR-vs-wall-time PNG.
- ``peers``: kplanes-small (explicit, hybrid) vs nerfstudio's tensorf and nerfacto (torch) on a toy Blender scene.
- ``ablation``: product vs sum plane reduction for both decoders (thesis Table 5.1).
- ``dynamic``: kplanes-dynamic-small vs nerfstudio's dnerf, plus the static/dynamic decomposition of k-planes
  (mean squared ``rgb_dynamic_residual`` inside vs outside the moving object's mask).
- ``throughput``: points/s of forward+backward of our KPlanesEncoding, nerfstudio's KPlanesEncoding and our
  KPlanesField.
- ``all``: everything, in sequence (``ablation`` reuses the product runs of ``peers``).
- ``figure``: redraw the equal-time figure (:func:`training_figure`) of ``peers`` / ``ablation`` / ``dynamic`` from a
  results Markdown file (``benchmarks/results/kplanes_cpu_2026-12-16.md``); no training.

``peers``, ``ablation`` and ``dynamic`` also write ``<out>/<name>.png``: test PSNR and iterations reached per method at
the equal wall-clock budget.

Every training run happens in a fresh child process (``run-one``), so peak RSS and timings are not polluted by the
previous runs. A training callback (AFTER_TRAIN_ITERATION) stops the Trainer once ``--budget-s`` seconds of training
have elapsed (``trainer.stop_training``, which the loop checks before each step); the test split is then evaluated
in memory with ``pipeline.get_average_eval_image_metrics()``.

Example: ``python benchmarks/kplanes_benchmark.py all --budget-s 120 --out /tmp/bench``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.kplanes.benchmark_results import (
    TRAINING_FIGURES,
    BenchmarkResultsError,
    markdown,
    merge_suites,
    plot_suite,
    sections_from_markdown,
    suite_table,
    training_figure,
    training_table,
)

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

STATIC_RUNS = ("kplanes-explicit", "kplanes-hybrid", "tensorf", "nerfacto")
ABLATION_RUNS = ("kplanes-explicit-product", "kplanes-explicit-sum", "kplanes-hybrid-product", "kplanes-hybrid-sum")
DYNAMIC_RUNS = ("kplanes-dynamic", "dnerf")
ALIASES = {"kplanes-explicit-product": "kplanes-explicit", "kplanes-hybrid-product": "kplanes-hybrid"}
BEFORE_RUNS = ("kplanes-explicit@before", "kplanes-hybrid@before")
"""The k-planes runs on the code paths before issue 31 (``set_fast_path(False)``): the suite's before/after PSNR
against wall time (``suite --methods kplanes-hybrid@before kplanes-hybrid``)."""
BIG = 10**9


# --- scenes ----------------------------------------------------------------------------------------------------------
def make_scenes(args: argparse.Namespace) -> dict[str, Path]:
    """Generate (or reuse, if identical) the static Blender scene and the dynamic D-NeRF scene under ``out/scenes``."""
    from prob3d_plugins.scenes.generate import CollectionOptions, DynamicOptions, generate

    root = Path(args.out) / "scenes"
    static = CollectionOptions(
        out=root / "static",
        num_instances=1,
        num_heldout=0,
        resolution=args.resolution,
        num_train=args.static_train,
        num_eval=args.static_eval,
        seed=args.seed,
        progress=False,
        overwrite=True,
    )
    dynamic = DynamicOptions(
        out=root / "dynamic",
        resolution=args.resolution,
        num_train=args.dynamic_train,
        num_eval=args.dynamic_eval,
        seed=args.seed,
        progress=False,
        overwrite=True,
    )
    generate(static)
    generate(dynamic)
    return {"static": root / "static" / "instance_00000", "dynamic": root / "dynamic"}


# --- the held-out suite ----------------------------------------------------------------------------------------------
# Scenes that no default was tuned on, made in different ways (meshes and materials, floor or transparent background,
# full or half orbit, 64 or 128 px, nerfstudio transforms.json or Blender RGBA layout). ``validation`` scenes are for
# tuning defaults; ``test`` scenes are only for reporting (``suite --split test``).
SUITE: dict[str, dict[str, Any]] = {
    # validation: the scene (textured bunny on a floor) and two more
    "val-bunny-floor-64": {"split": "validation", "mesh": "bunny", "layout": "nerfstudio"},
    "val-solidbunny-floor-64": {"split": "validation", "mesh": "bunny", "material": "solid", "layout": "nerfstudio"},
    "val-cow-rgba-64": {"split": "validation", "mesh": "cow", "layout": "blender", "floor": False},
    # test
    "test-airplane-floor-64": {"split": "test", "mesh": "airplane", "layout": "nerfstudio"},
    "test-bone-rgba-64": {"split": "test", "mesh": "bone", "layout": "blender", "floor": False, "seed": 1},
    "test-cow-floor-half-64": {
        "split": "test",
        "mesh": "cow",
        "layout": "nerfstudio",
        "azimuth_range_deg": (0.0, 180.0),
        "seed": 2,
    },
    "test-plane-procedural-rgba-half-64": {
        "split": "test",
        "mesh": "airplane-plain",
        "material": "procedural",
        "color": (0.3, 0.5, 0.8),
        "layout": "blender",
        "floor": False,
        "azimuth_range_deg": (0.0, 180.0),
        "seed": 3,
    },
    "test-hiresbunny-floor-128": {
        "split": "test",
        "mesh": "bunny-hires",
        "material": "procedural",
        "color": (0.8, 0.4, 0.3),
        "layout": "nerfstudio",
        "resolution": 128,
        "seed": 4,
    },
    "test-cow-solid-rgba-128": {
        "split": "test",
        "mesh": "cow",
        "material": "solid",
        "color": (0.55, 0.7, 0.4),
        "layout": "blender",
        "floor": False,
        "resolution": 128,
        "seed": 5,
    },
}


def make_suite_scene(name: str, root: Path) -> tuple[Path, str]:
    """Render (or reuse) one suite scene under ``root``; returns its folder and layout."""
    from prob3d_plugins.scenes.orbit import OrbitOptions, make_orbit_scene

    spec = {k: v for k, v in SUITE[name].items() if k != "split"}
    make_orbit_scene(OrbitOptions(out=root / name, **spec))
    return root / name, spec.get("layout", "nerfstudio")


# --- configs ---------------------------------------------------------------------------------------------------------
def build_config(run: str, data: Path, rays: int, device: str, out: Path, layout: str = "blender") -> Any:
    """The TrainerConfig of one benchmark run: a deep copy of a registered method with benchmark-wide settings.

    ``layout`` picks the parser a user would name: ``blender`` (RGBA Blender folders: ``kplanes-blender-data``'s RGBA
    for k-planes, as the ``kplanes`` method and the reference; stock ``blender-data`` for nerfstudio's methods) or
    ``nerfstudio`` (``transforms.json`` read by stock ``nerfstudio-data --eval-mode filename`` for every method).
    """
    from nerfstudio.configs.method_configs import all_methods
    from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig
    from nerfstudio.data.dataparsers.blender_dataparser import BlenderDataParserConfig
    from nerfstudio.data.dataparsers.dnerf_dataparser import DNeRFDataParserConfig
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    from prob3d_plugins.kplanes.dataparsers import KPlanesBlenderDataParserConfig

    if layout not in ("blender", "nerfstudio"):
        raise ValueError(f"layout must be blender or nerfstudio, got {layout!r}")

    def stock_parser(kplanes: bool):
        if layout == "nerfstudio":
            return NerfstudioDataParserConfig(eval_mode="filename")
        # nerfstudio's blender box (+-1.5) for everyone; k-planes keeps the alpha channel (random backgrounds)
        return KPlanesBlenderDataParserConfig(scene_bound=1.5) if kplanes else BlenderDataParserConfig()

    run = ALIASES.get(run, run)
    if run.startswith("kplanes-dynamic"):
        from prob3d_plugins.kplanes.dataparsers import KPlanesDNeRFDataParserConfig

        config = copy.deepcopy(all_methods["kplanes-dynamic-small"])
        config.pipeline.datamanager.dataparser = KPlanesDNeRFDataParserConfig(scene_bound=1.5)  # dnerf's box
    elif run.startswith("kplanes-"):
        _, decoder, *rest = run.split("-")
        config = copy.deepcopy(all_methods["kplanes-small"])
        config.pipeline.datamanager.dataparser = stock_parser(kplanes=True)
        config.pipeline.model.decoder = decoder
        config.pipeline.model.reduce = rest[0] if rest else "product"
    elif run in ("tensorf", "nerfacto"):
        config = copy.deepcopy(all_methods[run])
        # nerfstudio's ParallelDataManager forks data workers: use the plain one (same ray sampling, in-process)
        config.pipeline.datamanager = VanillaDataManagerConfig(dataparser=stock_parser(kplanes=False))
        model = config.pipeline.model
        if run == "nerfacto":
            model.implementation = "torch"
            model.camera_optimizer.mode = "off"  # synthetic poses are exact
    elif run == "dnerf":
        config = copy.deepcopy(all_methods["dnerf"])
        config.pipeline.datamanager.dataparser = DNeRFDataParserConfig()
    else:
        raise ValueError(f"unknown run {run!r}")
    dm = config.pipeline.datamanager
    dm.data = data
    dm.train_num_rays_per_batch = rays
    dm.eval_num_rays_per_batch = rays
    config.machine.device_type = device
    if device == "cpu":
        config.mixed_precision = False
    config.vis = "tensorboard"
    config.output_dir = out / "runs"
    config.experiment_name = run
    config.max_num_iterations = BIG  # the time budget stops training
    if hasattr(config, "schedules_follow_max_iterations"):
        config.schedules_follow_max_iterations = False  # BudgetCallback ties the schedules to the budget instead
    config.steps_per_save = BIG
    config.steps_per_eval_batch = BIG
    config.steps_per_eval_image = BIG
    config.steps_per_eval_all_images = BIG
    config.logging.local_writer.enable = False
    config.set_timestamp()
    return config


# --- one training run (child process) -------------------------------------------------------------------------------
class BudgetCallback:
    """Times training, samples the process RSS and stops the trainer after ``budget_s`` seconds, or after exactly
    ``max_iterations`` iterations when that is given (equal work instead of equal time: immune to machine load).

    The first iteration (lazy initialisation, first-batch data loading) is done by every method but is not charged
    to the budget: the clock starts when it ends. Its duration is reported separately.
    """

    def __init__(
        self,
        trainer: Any,
        budget_s: float,
        curve_points: int = 1,
        tie_schedules: bool = True,
        max_iterations: int = 0,
    ) -> None:
        import psutil

        self.trainer = trainer
        self.max_iterations = int(max_iterations)
        self.budget_s = math.inf if self.max_iterations else budget_s
        if self.max_iterations:
            curve_points = 1  # curve points are placed in time
        self.tie_schedules = tie_schedules
        self.curve_at = [budget_s * (i + 1) / curve_points for i in range(curve_points - 1)]
        self.curve: list[dict[str, float]] = []
        self.process = psutil.Process()
        self.t_first: Optional[float] = None
        self.t0: Optional[float] = None
        self.first_iter_s = 0.0
        self.elapsed = 0.0
        self.iterations = 0
        self.peak_rss = self.process.memory_info().rss

    def before(self, step: int) -> None:
        """BEFORE_TRAIN_ITERATION: note the start of the first iteration."""
        if self.t_first is None:
            self.t_first = time.perf_counter()

    def after(self, step: int) -> None:
        """AFTER_TRAIN_ITERATION: count, sample RSS, and ask the loop to stop once the budget is spent."""
        now = time.perf_counter()
        self.iterations += 1
        self.peak_rss = max(self.peak_rss, self.process.memory_info().rss)
        if self.t0 is None:
            assert self.t_first is not None
            self.first_iter_s = now - self.t_first
            self.t0 = now
            return
        self.elapsed = now - self.t0
        if self.tie_schedules and self.timed_iterations % 25 == 0:
            self.retime_schedules()
        if self.max_iterations and self.iterations >= self.max_iterations:
            self.trainer.stop_training = True
            return
        if self.curve_at and self.elapsed >= self.curve_at[0]:
            self.curve_at.pop(0)
            self.curve.append(self.evaluate())
            self.t0 += time.perf_counter() - now  # evaluation is not charged to the budget
        if self.elapsed >= self.budget_s:
            self.trainer.stop_training = True  # checked at the top of the next step; then _after_train() runs

    def retime_schedules(self) -> None:
        """Let every learning-rate schedule with a ``max_steps`` end when the budget does (at the measured speed).

        Registered presets decay over their iteration count; under a time budget that count is unknown, so the
        estimate ``iterations + speed x remaining seconds`` is refreshed every 25 iterations, for every method alike.
        """
        if self.max_iterations:
            total = self.max_iterations
        else:
            rate = self.timed_iterations / max(self.elapsed, 1e-9)
            total = int(self.iterations + rate * max(self.budget_s - self.elapsed, 0.0)) + 1
        for group in self.trainer.optimizers.config.values():
            sched = group.get("scheduler")
            if sched is not None and hasattr(sched, "max_steps"):
                sched.max_steps = max(total, getattr(sched, "warm_up_end", 0) + 1)

    def evaluate(self) -> dict[str, float]:
        """PSNR/SSIM of the test split now (for the PSNR-vs-time curve)."""
        metrics = self.trainer.pipeline.get_average_eval_image_metrics(step=self.trainer.step, get_std=False)
        self.trainer.pipeline.train()
        return {
            "train_s": self.elapsed,
            "iterations": self.iterations,
            "psnr": float(metrics["psnr"]),
            "ssim": float(metrics.get("ssim", float("nan"))),
        }

    @property
    def timed_iterations(self) -> int:
        """Iterations inside the budget (all but the first)."""
        return max(self.iterations - 1, 0)


def _sync(device: str) -> None:
    """Wait for queued kernels (CUDA only)."""
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def dynamic_decomposition(pipeline: Any, data: Path) -> dict[str, float]:
    """Mean squared ``rgb_dynamic_residual`` inside vs outside the moving object's masks of the test frames."""
    import numpy as np
    import torch
    from PIL import Image

    from prob3d_plugins.common.image_metrics import psnr_from_mse

    frames = json.loads((data / "transforms_test.json").read_text())["frames"]
    model = pipeline.model
    model.eval()
    cameras = pipeline.datamanager.eval_dataset.cameras.to(model.device)
    assert len(cameras) == len(frames), (len(cameras), len(frames))
    inside_sum = outside_sum = 0.0
    inside_n = outside_n = 0
    static_err_out = 0.0
    for i, frame in enumerate(frames):
        mask = np.asarray(Image.open(data / frame["foreground_mask_path"])) > 127
        if mask.ndim == 3:
            mask = mask[..., 0]
        with torch.no_grad():
            outputs = model.get_outputs_for_camera(cameras[i : i + 1])
        res = outputs["rgb_dynamic_residual"].float().cpu().numpy()  # [H, W, 3]
        assert res.shape[:2] == mask.shape, (res.shape, mask.shape)
        energy = (res**2).mean(axis=-1)
        inside_sum += float(energy[mask].sum())
        outside_sum += float(energy[~mask].sum())
        inside_n += int(mask.sum())
        outside_n += int((~mask).sum())
        gt = pipeline.datamanager.eval_dataset.get_image_float32(i)[..., :3].numpy()
        static_err_out += float(((outputs["rgb_static"].float().cpu().numpy() - gt) ** 2).mean(-1)[~mask].sum())
    inside = inside_sum / max(inside_n, 1)
    outside = outside_sum / max(outside_n, 1)
    return {
        "residual_mse_inside": inside,
        "residual_mse_outside": outside,
        "inside_outside_ratio": inside / max(outside, 1e-12),
        "residual_energy_fraction_inside": inside_sum / max(inside_sum + outside_sum, 1e-12),
        "mask_fraction": inside_n / max(inside_n + outside_n, 1),
        "static_psnr_outside_mask": psnr_from_mse(static_err_out / max(outside_n, 1), min_mse=1e-12),
    }


def run_one(args: argparse.Namespace) -> dict[str, Any]:
    """Train one run for ``budget_s`` seconds, evaluate the test split and write the result JSON."""
    import prob3d_plugins.method_configs.kplanes  # noqa: F401  (applies prob3d_plugins.common.compat: offline LPIPS, CPU defaults)
    import psutil
    import torch
    from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation

    torch.manual_seed(args.seed)
    data = Path(args.scene)
    out = Path(args.out)
    rss0 = psutil.Process().memory_info().rss
    load_before = os.getloadavg()[0]
    run_name, _, code = args.run.partition("@")
    if code == "before":
        from prob3d_plugins.common.fast_paths import set_fast_path

        set_fast_path(False)
    config = build_config(run_name, data, args.rays, args.device, out, getattr(args, "layout", "blender"))
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup(test_mode="test")  # eval dataset = the test split (transforms_test.json)
    config.save_config()
    budget = BudgetCallback(
        trainer,
        args.budget_s,
        getattr(args, "curve_points", 1),
        not args.fixed_schedules,
        getattr(args, "iterations", 0),
    )
    trainer.callbacks.append(
        TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], budget.before, update_every_num_iters=1)
    )
    trainer.callbacks.append(
        TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], budget.after, update_every_num_iters=1)
    )
    trainer.train()
    _sync(args.device)
    pipeline = trainer.pipeline
    pipeline.eval()
    t_eval = time.perf_counter()
    metrics = pipeline.get_average_eval_image_metrics(step=trainer.step, get_std=False)
    result: dict[str, Any] = {
        "run": args.run,
        "scene": str(data),
        "device": args.device,
        "budget_s": args.budget_s,
        "rays": args.rays,
        "train_s": budget.elapsed,
        "iterations": budget.iterations,
        "it_per_s": budget.timed_iterations / max(budget.elapsed, 1e-9),
        "first_iter_s": budget.first_iter_s,
        "params": int(sum(p.numel() for p in pipeline.model.parameters())),
        "peak_rss_mb": budget.peak_rss / 2**20,
        "rss_before_setup_mb": rss0 / 2**20,
        "psnr": float(metrics["psnr"]),
        "ssim": float(metrics["ssim"]) if "ssim" in metrics else None,
        "lpips": float(metrics["lpips"]) if "lpips" in metrics else None,
        "loadavg_1min_before": load_before,
        "loadavg_1min_after_train": os.getloadavg()[0],
        "eval_images": len(pipeline.datamanager.eval_dataset),
        "config": str(config.get_base_dir() / "config.yml"),
        "layout": getattr(args, "layout", "blender"),
    }
    result["curve"] = [
        *budget.curve,
        {"train_s": budget.elapsed, "iterations": budget.iterations, "psnr": result["psnr"], "ssim": result["ssim"]},
    ]
    if args.run.startswith("kplanes-dynamic"):
        result["decomposition"] = dynamic_decomposition(pipeline, data)
    result["eval_s"] = time.perf_counter() - t_eval
    Path(args.result).write_text(json.dumps(result, indent=2))
    return result


def launch(run: str, scene: Path, args: argparse.Namespace, layout: str = "blender", tag: str = "") -> dict[str, Any]:
    """Run ``run-one`` in a fresh Python process (log in ``out/logs``) and return its result."""
    out = Path(args.out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "results").mkdir(parents=True, exist_ok=True)
    name = f"{tag}{run}"
    result = out / "results" / f"{name}.json"
    result.unlink(missing_ok=True)
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "run-one",
        "--run",
        run,
        "--scene",
        str(scene),
        "--result",
        str(result),
        "--budget-s",
        str(args.budget_s),
        "--rays",
        str(args.rays),
        "--device",
        args.device,
        "--out",
        str(out),
        "--seed",
        str(args.seed),
        "--layout",
        layout,
        "--curve-points",
        str(getattr(args, "curve_points", 1)),
    ]
    if getattr(args, "fixed_schedules", False):
        cmd.append("--fixed-schedules")
    iterations = int(getattr(args, "iterations", 0) or 0)
    if iterations:
        cmd += ["--iterations", str(iterations)]
    amount = f"{iterations} iterations" if iterations else f"{args.budget_s:g} s"
    print(f"[bench] {name}: training {amount} on {scene.name} ...", flush=True)
    t0 = time.perf_counter()
    with open(out / "logs" / f"{name}.log", "w") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, check=False)
    if proc.returncode != 0 or not result.is_file():
        tail = (out / "logs" / f"{name}.log").read_text().splitlines()[-30:]
        raise RuntimeError(f"run {run} failed (rc {proc.returncode}):\n" + "\n".join(tail))
    res = json.loads(result.read_text())
    res["process_wall_s"] = time.perf_counter() - t0
    print(f"[bench] {name}: {res['iterations']} it, PSNR {res['psnr']:.2f} ({res['process_wall_s']:.0f} s)", flush=True)
    return res


# --- tables ----------------------------------------------------------------------------------------------------------
def emit(name: str, args: argparse.Namespace, tables: Sequence[str], payload: dict[str, Any]) -> None:
    """Print the tables and write ``<out>/<name>.md`` and ``<out>/<name>.json``."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    amount = (
        f"{args.iterations} iterations" if getattr(args, "iterations", 0) else f"{getattr(args, 'budget_s', '-')} s"
    )
    header = f"## {name} (device {args.device}, budget {amount}, rays {args.rays})"
    text = header + "\n\n" + "\n\n".join(tables) + "\n"
    print(text, flush=True)
    (out / f"{name}.md").write_text(text)
    payload = {"settings": {k: str(v) for k, v in vars(args).items() if k != "func"}, **payload}
    (out / f"{name}.json").write_text(json.dumps(payload, indent=2))
    if name in TRAINING_FIGURES:
        training_figure({name: list(payload["results"].values())}, out / f"{name}.png", header.lstrip("# "))


# --- subcommands -----------------------------------------------------------------------------------------------------
def cmd_peers(args: argparse.Namespace, cache: Optional[dict[str, dict]] = None) -> dict[str, dict]:
    """K-Planes (explicit, hybrid) vs tensorf and nerfacto on the static Blender toy scene at equal time."""
    scene = make_scenes(args)["static"]
    results = {run: launch(run, scene, args) for run in STATIC_RUNS}
    emit("peers", args, [training_table(list(results.values()))], {"results": results})
    if cache is not None:
        cache.update(results)
    return results


def cmd_ablation(args: argparse.Namespace, cache: Optional[dict[str, dict]] = None) -> dict[str, dict]:
    """Product vs sum reduction for both decoders (thesis Table 5.1); reuses the product runs of ``peers``."""
    scene = make_scenes(args)["static"]
    results = {}
    for run in ABLATION_RUNS:
        reused = (cache or {}).get(ALIASES.get(run, run))
        results[run] = dict(reused, run=run) if reused else launch(run, scene, args)
    rows = []
    for decoder in ("explicit", "hybrid"):
        p, s = results[f"kplanes-{decoder}-product"], results[f"kplanes-{decoder}-sum"]
        rows.append([decoder, p["psnr"], s["psnr"], p["psnr"] - s["psnr"], p["iterations"], s["iterations"]])
    gap = markdown(["decoder", "PSNR product", "PSNR sum", "gap (dB)", "iters product", "iters sum"], rows)
    emit("ablation", args, [training_table(list(results.values())), gap], {"results": results})
    return results


def cmd_dynamic(args: argparse.Namespace, cache: Optional[dict[str, dict]] = None) -> dict[str, dict]:
    """kplanes-dynamic-small vs dnerf at equal time, plus the k-planes static/dynamic decomposition."""
    scene = make_scenes(args)["dynamic"]
    results = {run: launch(run, scene, args) for run in DYNAMIC_RUNS}
    d = results["kplanes-dynamic"]["decomposition"]
    deco = markdown(
        [
            "residual MSE in mask",
            "outside mask",
            "ratio in/out",
            "energy share in mask",
            "mask area",
            "static PSNR out",
        ],
        [
            [
                d["residual_mse_inside"],
                d["residual_mse_outside"],
                d["inside_outside_ratio"],
                d["residual_energy_fraction_inside"],
                d["mask_fraction"],
                d["static_psnr_outside_mask"],
            ]
        ],
    )
    emit("dynamic", args, [training_table(list(results.values())), deco], {"results": results})
    return results


def _time_fwd_bwd(
    module: Any, fn: Callable[[], Any], device: str, warmup: int, repeats: int
) -> tuple[float, list[float]]:
    """Median seconds of ``fn()`` (returns a scalar loss) + backward, after ``warmup`` untimed runs."""
    times = []
    for i in range(warmup + repeats):
        module.zero_grad(set_to_none=True)
        _sync(device)
        t0 = time.perf_counter()
        fn().backward()
        _sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def cmd_throughput(args: argparse.Namespace, cache: Optional[dict[str, dict]] = None) -> dict[str, Any]:
    """Points/s of forward+backward: our encoding, nerfstudio's encoding (per scale and multiscale), our field."""
    import prob3d_plugins.method_configs.kplanes  # noqa: F401
    import torch
    from nerfstudio.cameras.rays import Frustums, RaySamples
    from nerfstudio.field_components.encodings import KPlanesEncoding as NSKPlanesEncoding
    from nerfstudio.field_components.field_heads import FieldHeadNames
    from torch import nn

    from prob3d_plugins.kplanes.encoding import KPlanesEncoding
    from prob3d_plugins.kplanes.field import KPlanesField

    torch.manual_seed(args.seed)
    dev = torch.device(args.device)
    n, res, feat, scales = args.points, args.grid_res, args.features, tuple(args.scales)
    x = torch.rand(n, 3, device=dev) * 2 - 1
    rows: list[dict[str, Any]] = []

    def bench(name: str, module: nn.Module, fn: Callable[[], Any], kind: str) -> float:
        module.to(dev)
        med, times = _time_fwd_bwd(module, fn, args.device, args.warmup, args.repeats)
        rows.append(
            {
                "name": name,
                "kind": kind,
                "median_s": med,
                "points_per_s": n / med,
                "params": sum(p.numel() for p in module.parameters()),
                "times_s": times,
            }
        )
        print(f"[bench] {name}: {n / med:,.0f} points/s", flush=True)
        return med

    ours = KPlanesEncoding((res,) * 3, feat, scales)
    t_ours = bench(f"ours encoding {list(scales)}", ours, lambda: ours(x).sum(), "encoding")
    ns_multi = nn.ModuleList([NSKPlanesEncoding((res * s,) * 3, feat) for s in scales])
    t_ns = bench(
        f"nerfstudio encoding {list(scales)} (concat)",
        ns_multi,
        lambda: torch.cat([e(x) for e in ns_multi], dim=-1).sum(),
        "encoding",
    )
    per_scale = {}
    for s in scales:
        o = KPlanesEncoding((res * s,) * 3, feat, (1,))
        e = NSKPlanesEncoding((res * s,) * 3, feat)
        t_o = bench(f"ours encoding x{s} ({res * s}^2)", o, lambda o=o: o(x).sum(), "per-scale")
        t_e = bench(f"nerfstudio encoding x{s} ({res * s}^2)", e, lambda e=e: e(x).sum(), "per-scale")
        per_scale[s] = t_e / t_o
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], device=dev)
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, device=dev), dim=-1)
    zeros = torch.zeros(n, 1, device=dev)
    samples = RaySamples(
        frustums=Frustums(origins=x, directions=dirs, starts=zeros, ends=zeros, pixel_area=torch.ones_like(zeros))
    )
    field_ratio = {}
    for decoder in ("hybrid", "explicit"):
        field = KPlanesField(aabb, 1, (res,) * 3, feat, scales, decoder=decoder).to(dev)

        def loss(field: KPlanesField = field) -> Any:
            outs = field(samples)
            return outs[FieldHeadNames.DENSITY].sum() + outs[FieldHeadNames.RGB].sum()

        t_f = bench(f"ours KPlanesField {decoder}", field, loss, "field")
        field_ratio[decoder] = t_ours / t_f
    table = markdown(
        ["what", "points/s", "median ms", "params"],
        [[r["name"], float(r["points_per_s"]), 1e3 * r["median_s"], r["params"]] for r in rows],
    )
    summary = markdown(
        ["comparison", "value"],
        [["ours / nerfstudio multiscale speed-up", t_ns / t_ours]]
        + [[f"ours / nerfstudio speed-up at x{s}", v] for s, v in per_scale.items()]
        + [[f"field {d} speed / encoding speed (time share of look-ups)", v] for d, v in field_ratio.items()],
    )
    payload = {
        "points": n,
        "resolution": res,
        "features": feat,
        "scales": list(scales),
        "threads": torch.get_num_threads(),
        "rows": rows,
        "speedup_multiscale": t_ns / t_ours,
        "speedup_per_scale": per_scale,
        "field_over_encoding_speed": field_ratio,
    }
    emit("throughput", args, [table, summary], payload)
    return payload


def cmd_suite(args: argparse.Namespace) -> dict[str, Any]:
    """kplanes-small (explicit, hybrid) vs tensorf and nerfacto at equal time on the held-out suite's scenes.

    Methods are interleaved scene by scene (one after another on each scene), so that machine contention hits them
    alike; each run records a PSNR-vs-time curve (``--curve-points`` evaluations, not charged to the budget).
    """
    names = [n for n, spec in SUITE.items() if args.split in ("all", spec["split"])]
    if args.scenes:
        unknown = sorted(set(args.scenes) - set(SUITE))
        if unknown:
            raise SystemExit(f"unknown suite scene(s) {unknown}; known: {sorted(SUITE)}")
        names = [n for n in names if n in args.scenes]
    root = Path(args.out) / "scenes"
    runs = list(args.methods)
    tag = f"b{args.budget_s:g}-"
    results: dict[str, dict[str, dict]] = {}
    for name in names:
        scene, layout = make_suite_scene(name, root)
        results[name] = {}
        for run in runs:
            results[name][run] = launch(run, scene, args, layout, tag=f"{tag}{name}-")
            partial = {"results": results, "split": args.split}
            (Path(args.out) / f"suite-{tag}partial.json").write_text(json.dumps(partial, indent=2))
    tables = [suite_table(results, runs)]
    png = Path(args.out) / f"suite-{tag.rstrip('-')}.png"
    plot_suite(results, runs, png, f"{args.split} scenes, budget {args.budget_s:g} s, {args.rays} rays, {args.device}")
    tables.append(f"PSNR against training wall time: `{png}`")
    emit(f"suite-{tag.rstrip('-')}", args, tables, {"results": results, "split": args.split, "png": str(png)})
    return results


def cmd_suite_merge(args: argparse.Namespace) -> dict[str, Any]:
    """Merge suite result JSONs (runs of one budget split over several processes, and several budgets) into one table
    per budget and one PNG of mean test PSNR against training time over every budget (no training)."""
    return merge_suites(args.inputs, Path(args.output_path), args.title)


def cmd_figure(args: argparse.Namespace) -> Path:
    """Redraw :func:`training_figure` from a results Markdown file (no training)."""
    table = Path(args.table)
    if not table.is_file():
        raise BenchmarkResultsError(f"{table}: no such file")
    sections = sections_from_markdown(table.read_text())
    out = Path(args.output_path) if args.output_path else table.with_suffix(".png")
    title = args.title if args.title is not None else f"K-Planes at equal training wall time ({table.name})"
    print(f"wrote {training_figure(sections, out, title)}", flush=True)
    return out


def cmd_all(args: argparse.Namespace) -> None:
    """Everything in sequence; writes ``<out>/all.md`` with every table and the total wall time."""
    t0 = time.perf_counter()
    cache: dict[str, dict] = {}
    cmd_peers(args, cache)
    cmd_ablation(args, cache)
    cmd_dynamic(args, cache)
    cmd_throughput(args, cache)
    wall = time.perf_counter() - t0
    out = Path(args.out)
    parts = [(out / f"{n}.md").read_text() for n in ("peers", "ablation", "dynamic", "throughput")]
    text = "\n".join(parts) + f"\nTotal wall time: {wall:.0f} s\n"
    (out / "all.md").write_text(text)
    print(f"[bench] all done in {wall:.0f} s", flush=True)


# --- CLI -------------------------------------------------------------------------------------------------------------
def parser() -> argparse.ArgumentParser:
    """The command-line parser."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--out", default="/tmp/bench", help="output folder (tables, JSON, scenes, runs, logs)")
        sp.add_argument("--device", default="cpu", help="torch device type (cpu or cuda)")
        sp.add_argument("--rays", type=int, default=1024, help="training ray batch, the same for every method")
        sp.add_argument("--seed", type=int, default=0)

    def training(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--budget-s", type=float, default=100.0, help="training wall-clock seconds per method")
        sp.add_argument(
            "--iterations",
            type=int,
            default=0,
            help="train exactly this many iterations per method instead of the time budget (equal work, for "
            "ablations of one model on a machine whose load varies; 0 = the time budget)",
        )
        sp.add_argument(
            "--fixed-schedules",
            action="store_true",
            help="keep each preset's own learning-rate schedule length instead of ending it with the budget",
        )
        sp.add_argument("--resolution", type=int, default=64, help="scene image size in pixels")
        sp.add_argument("--static-train", type=int, default=40)
        sp.add_argument("--static-eval", type=int, default=8)
        sp.add_argument("--dynamic-train", type=int, default=50)
        sp.add_argument("--dynamic-eval", type=int, default=10)

    def throughput(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--points", type=int, default=1 << 16)
        sp.add_argument("--grid-res", type=int, default=128)
        sp.add_argument("--features", type=int, default=32)
        sp.add_argument("--scales", type=int, nargs="+", default=[1, 2, 4])
        sp.add_argument("--warmup", type=int, default=1)
        sp.add_argument("--repeats", type=int, default=3)

    def suite(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--split", default="test", choices=["test", "validation", "all"], help="which suite scenes")
        sp.add_argument("--scenes", nargs="*", default=None, help="only these suite scenes (names from SUITE)")
        sp.add_argument(
            "--methods",
            nargs="+",
            default=list(STATIC_RUNS),
            choices=sorted({*STATIC_RUNS, *ABLATION_RUNS, *BEFORE_RUNS}),
        )
        sp.add_argument("--curve-points", type=int, default=3, help="evaluations per run for the PSNR-vs-time curve")

    for name, func, kinds in (
        ("suite", cmd_suite, (training, suite)),
        ("peers", cmd_peers, (training,)),
        ("ablation", cmd_ablation, (training,)),
        ("dynamic", cmd_dynamic, (training,)),
        ("throughput", cmd_throughput, (throughput,)),
        ("all", cmd_all, (training, throughput)),
    ):
        sp = sub.add_parser(name, help=(func.__doc__ or "").splitlines()[0])
        common(sp)
        for k in kinds:
            k(sp)
        sp.set_defaults(func=func)
    merge = sub.add_parser("suite-merge", help=(cmd_suite_merge.__doc__ or "").splitlines()[0])
    merge.add_argument("--inputs", nargs="+", required=True, help="suite result JSONs (suite-b*.json or *partial.json)")
    merge.add_argument("--output-path", required=True, help="merged table path (.md; the .json and .png beside it)")
    merge.add_argument("--title", default="K-Planes held-out suite: mean test PSNR against training time")
    merge.set_defaults(func=cmd_suite_merge)
    fig = sub.add_parser("figure", help=(cmd_figure.__doc__ or "").splitlines()[0])
    fig.add_argument("--table", default="benchmarks/results/kplanes_cpu_2026-12-16.md", help="results Markdown")
    fig.add_argument("--output-path", default=None, help="the PNG (default: the table's path with .png)")
    fig.add_argument("--title", default=None, help="figure title")
    fig.set_defaults(func=cmd_figure)
    one = sub.add_parser("run-one", help="(internal) train and evaluate one run in this process")
    common(one)
    one.add_argument(
        "--run", required=True, choices=sorted({*STATIC_RUNS, *ABLATION_RUNS, *DYNAMIC_RUNS, *BEFORE_RUNS})
    )
    one.add_argument("--scene", required=True)
    one.add_argument("--result", required=True)
    one.add_argument("--budget-s", type=float, default=120.0)
    one.add_argument("--layout", default="blender", choices=["blender", "nerfstudio"])
    one.add_argument("--curve-points", type=int, default=1)
    one.add_argument("--fixed-schedules", action="store_true")
    one.add_argument("--iterations", type=int, default=0)
    one.set_defaults(func=run_one)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point."""
    args = parser().parse_args(argv)
    args.func(args)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except Prob3dError as error:
        raise SystemExit(f"error: {error}") from None
