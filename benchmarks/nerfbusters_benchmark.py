"""Nerfbusters benchmarks: DSDS overhead per fine-tune step, and the Table 5.3 reproduction on a toy scene.

- ``overhead``: seconds per training iteration of ``nerfbusters-small`` (nerfstudio's Trainer, CPU) with no
  regulariser, with the visibility loss, and with visibility + DSDS at several cube counts; reports DSDS's extra time
  as a ratio to the base step.
- ``reproduce``: the paper's post-processing experiment (Table 5.3) with exact ground truth. Renders a toy
  two-trajectory scene whose training capture is sparse and one-sided, trains nerfstudio's ``nerfacto`` on it
  (``ns-train``), fine-tunes that checkpoint with each variant (``ns-train nerfbusters-small``: plain, +vis,
  +vis+sparsity, +vis+TV, +vis+DSDS; same steps, same settings), scores each with ``prob3d-eval-protocol`` and builds
  the table with ``prob3d-eval-table``. Every command is printed before it runs.

Examples::

    python benchmarks/nerfbusters_benchmark.py overhead --cubes 1 4 40
    python benchmarks/nerfbusters_benchmark.py reproduce --out runs/nerfbusters_toy
"""

from __future__ import annotations

import copy
import json
import shlex
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional, Union

import tyro

# A nerfacto small enough for a 2-core CPU; the fine-tune must use the same field settings.
TOY_NERFACTO = [
    "--pipeline.model.implementation", "torch",
    "--pipeline.model.predict-normals", "True",
    "--pipeline.model.camera-optimizer.mode", "off",
    "--pipeline.model.num-proposal-samples-per-ray", "64", "32",
    "--pipeline.model.num-nerf-samples-per-ray", "32",
    "--pipeline.model.log2-hashmap-size", "17",
    "--pipeline.model.max-res", "512",
    "--pipeline.model.eval-num-rays-per-chunk", "4096",
    "--machine.device-type", "cpu",
    "--vis", "tensorboard",
]  # fmt: skip

VIS_ON = ["--pipeline.model.use-visibility-loss", "True"]
VARIANTS = {
    "nerfacto": ["--pipeline.model.use-visibility-loss", "False", "--pipeline.model.cube-regulariser", "none"],
    "+vis": [*VIS_ON, "--pipeline.model.cube-regulariser", "none"],
    "+vis+sparsity": [
        *VIS_ON,
        "--pipeline.model.cube-regulariser",
        "sparsity",
        "--pipeline.model.cube-loss-mult",
        "0.01",
    ],
    "+vis+TV": [*VIS_ON, "--pipeline.model.cube-regulariser", "tv", "--pipeline.model.cube-loss-mult", "0.001"],
    "+vis+DSDS": [*VIS_ON, "--pipeline.model.cube-regulariser", "dsds", "--pipeline.model.cube-loss-mult", "1.0"],
}
"""Table 5.3's rows as switches of ``nerfbusters-small`` (``nerfacto`` = the same fine-tune with both losses off).
Weights: sparsity 1e-2 (the released code's), TV 1e-3 (ours: the released 1e-7 multiplies a sum, our TV is a mean),
DSDS 1.0 (10x the released 0.1: a CPU run sees ~4 cubes x 150 steps instead of 40 x 5000)."""


@dataclass
class Overhead:
    """Seconds per fine-tune iteration with and without DSDS."""

    cubes: tuple[int, ...] = (1, 40)
    """Cube counts to time (1 = the CPU preset, 40 = the paper's)."""
    steps: int = 6
    """Timed iterations per setting (after 2 warm-up iterations)."""
    rays: int = 1024
    """Rays per batch (the CPU preset's)."""


@dataclass
class Reproduce:
    """Table 5.3 on a toy scene with exact ground truth."""

    out: Path = Path("runs/nerfbusters_toy")
    """Working folder (scene, runs, JSONs, table)."""
    resolution: int = 64
    """Image size of the toy scene."""
    num_train: int = 10
    """Training views (sparse, on a one-sided arc)."""
    num_eval: int = 8
    """Evaluation views (a different path)."""
    baseline_steps: int = 600
    """nerfacto iterations."""
    finetune_steps: int = 300
    """Fine-tune iterations per variant."""
    num_cubes: int = 4
    """Cubes per step for the cube regularisers (4: DSDS costs ~0.9x a base step on 2 CPU cores)."""
    variants: tuple[str, ...] = tuple(VARIANTS)
    """Which rows to run."""
    rays: int = 1024
    """Rays per batch, baseline and fine-tunes."""


Command = Union[
    Annotated[Overhead, tyro.conf.subcommand("overhead")],
    Annotated[Reproduce, tyro.conf.subcommand("reproduce")],
]


def _sh(cmd: list[str]) -> None:
    print("+ " + shlex.join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def _rays(cfg: Reproduce) -> list[str]:
    return ["--pipeline.datamanager.train-num-rays-per-batch", str(cfg.rays)]


def run_reproduce(cfg: Reproduce) -> str:
    """Run every step (skipping finished ones) and return the Markdown table."""
    out = cfg.out.resolve()
    scene, runs = out / "scene", out / "runs"
    _sh(
        ["prob3d-make-scene", "static", "--out", str(scene), "--resolution", str(cfg.resolution)]
        + ["--num-train", str(cfg.num_train), "--num-eval", str(cfg.num_eval), "--no-progress"]
    )
    timings: dict[str, float] = {}
    base = runs / "toy" / "nerfacto" / "baseline"
    if not (base / "nerfstudio_models").is_dir():
        start = time.time()
        _sh(
            ["ns-train", "nerfacto", "--output-dir", str(runs), "--experiment-name", "toy", "--timestamp", "baseline"]
            + ["--max-num-iterations", str(cfg.baseline_steps), *TOY_NERFACTO, *_rays(cfg)]
            + ["nerfbusters-data", "--data", str(scene)]
        )
        timings["baseline_train_s"] = time.time() - start
    jsons = []
    for name in cfg.variants:
        stamp = name.replace("+", "plus_")
        run = runs / "toy" / "nerfbusters-small" / stamp
        if not (run / "nerfstudio_models").is_dir():
            start = time.time()
            _sh(
                ["ns-train", "nerfbusters-small", "--output-dir", str(runs), "--experiment-name", "toy"]
                + ["--timestamp", stamp, "--max-num-iterations", str(cfg.finetune_steps)]
                + ["--pipeline.init-checkpoint", str(base), "--pipeline.model.num-cubes", str(cfg.num_cubes)]
                + [*TOY_NERFACTO, *_rays(cfg), *VARIANTS[name], "nerfbusters-data", "--data", str(scene)]
            )
            timings[f"{name}_train_s"] = time.time() - start
        metrics = out / f"{stamp}.json"
        _sh(["prob3d-eval-protocol", "--load-config", str(run / "config.yml"), "--output-path", str(metrics)])
        jsons.append(f"{name}={metrics}")
    _sh(["prob3d-eval-table", *jsons, "--out", str(out / "table")])
    (out / "timings.json").write_text(json.dumps(timings, indent=2))
    return (out / "table.md").read_text()


def run_overhead(cfg: Overhead) -> dict:
    """Median seconds per Trainer iteration of each setting, on a 64 px toy scene."""
    import statistics

    import torch
    from nerfstudio.configs.method_configs import all_methods

    from prob3d_plugins.dataparsers.nerfbusters_data import NerfbustersDataParserConfig
    from prob3d_plugins.diffusion.cube_prior import CubePrior, prior_preset
    from prob3d_plugins.models.nerfbusters import DEFAULT_PRIOR
    from prob3d_plugins.scripts.make_scene import main as make_scene

    tmp = Path(tempfile.mkdtemp(prefix="nb_overhead_"))
    scene = tmp / "scene"
    make_scene(["static", "--out", str(scene), "--resolution", "64", "--num-train", "10", "--no-progress"])
    prior = DEFAULT_PRIOR if DEFAULT_PRIOR.is_file() else CubePrior(prior_preset("small")).save(tmp / "prior.pt")
    settings = {"base": dict(use_visibility_loss=False, cube_regulariser="none", num_cubes=0)}
    settings["+vis"] = dict(use_visibility_loss=True, cube_regulariser="none", num_cubes=0)
    for n in cfg.cubes:
        settings[f"+vis+DSDS ({n} cubes)"] = dict(use_visibility_loss=True, cube_regulariser="dsds", num_cubes=n)
    result: dict = {"prior": str(prior), "rays": cfg.rays, "seconds_per_iteration": {}}
    for name, options in settings.items():
        config = copy.deepcopy(all_methods["nerfbusters-small"])
        config.pipeline.datamanager.dataparser = NerfbustersDataParserConfig()
        config.pipeline.datamanager.data = scene
        config.pipeline.datamanager.train_num_rays_per_batch = cfg.rays
        config.pipeline.model.prior_checkpoint = prior
        config.pipeline.model.cube_chunk = 8
        for key, value in options.items():
            setattr(config.pipeline.model, key, value)
        config.output_dir, config.vis, config.machine.device_type = tmp / "runs", "tensorboard", "cpu"
        config.set_timestamp()
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup()
        times = []
        for step in range(cfg.steps + 2):
            start = time.perf_counter()
            trainer.train_iteration(step)
            times.append(time.perf_counter() - start)
        result["seconds_per_iteration"][name] = statistics.median(times[2:])
        del trainer
        torch.cuda.empty_cache() if torch.cuda.is_available() else None
    secs = result["seconds_per_iteration"]
    result["dsds_overhead_vs_base"] = {
        k: (v - secs["+vis"]) / secs["base"] for k, v in secs.items() if k.startswith("+vis+DSDS")
    }
    return result


def main(command: Optional[Command] = None) -> None:
    """Run one benchmark and print its result."""
    cfg = command if command is not None else tyro.cli(Command)  # type: ignore[arg-type]
    if isinstance(cfg, Overhead):
        print(json.dumps(run_overhead(cfg), indent=2))
    else:
        print(run_reproduce(cfg))


if __name__ == "__main__":
    main()
