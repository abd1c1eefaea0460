"""Nerfbusters benchmarks: DSDS overhead per fine-tune step, and the Table 5.3 reproduction on a toy scene.

- ``prior-activity``: how far the shipped cube prior moves a nerfacto run's binarised density cubes in one DSDS step
  (fraction of voxels flipped, occupied voxels deleted, loss), for the released, thesis and our noised DSDS forms;
- ``overhead``: seconds per training iteration of ``nerfbusters-small`` (nerfstudio's Trainer, CPU) with no
  regulariser, with the visibility loss, and with visibility + DSDS at several cube counts; reports DSDS's extra time
  as a ratio to the base step.
- ``reproduce``: the paper's post-processing experiment (Table 5.3) with exact ground truth on several toy scenes
  (one per mesh). For each, renders a two-trajectory scene whose training capture is sparse and one-sided, trains
  nerfstudio's ``nerfacto`` on it (``ns-train``), fine-tunes that checkpoint with each row (``ns-train
  nerfbusters-small``: plain, +vis, +vis+DSDS (released form), our noised DSDS, released TV and sparsity, RegNeRF,
  our TV and sparsity; same steps, same settings), scores each with ``prob3d-eval-protocol`` and builds the table
  with ``prob3d-eval-table`` (averaged per frame, then over scenes), and draws it as bars (``OUT/table.png``, see
  ``figure``). With ``--pseudo-gt-steps N`` it also trains the protocol's pseudo-GT (nerfacto on both videos), scores
  every row against it too, and scores the pseudo-GT model against the exact GT. Every command is printed before it
  runs.
- ``compare-priors``: cube priors side by side on held-out cubes: one-step denoising IoU at t = 10 and 50, and one
  released DSDS step on cubes with isolated floaters (floaters deleted, surface kept); the test a retrained prior
  must pass before it replaces the shipped one.
- ``prior-on-floaters``: what one released DSDS step of each of several priors would do to a trained run's own
  density cubes (a ``prob3d-make-scene`` scene, so the exact mesh is known): of the occupied voxels farther than a
  band from the true surface (floaters), the share the prior calls empty, and of those near it, the share it keeps.
  Answers whether a prior, e.g. one trained longer, would make DSDS act on that run.
- ``figure``: Table 5.3's bars (masked PSNR, SSIM, depth MSE, mean normal error, coverage; one bar per row) from a
  table that ``reproduce`` / ``prob3d-eval-table`` wrote (``.md``, e.g. one in ``benchmarks/results/``, or ``.csv``).

Examples::

    python benchmarks/nerfbusters_benchmark.py overhead --cubes 1 4 40
    python benchmarks/nerfbusters_benchmark.py reproduce --out runs/nerfbusters_toy --meshes bunny cow airplane
    python benchmarks/nerfbusters_benchmark.py reproduce --out runs/nerfbusters_toy --pseudo-gt-steps 600 --eval-only
    python benchmarks/nerfbusters_benchmark.py prior-activity --load-config runs/nerfbusters_toy/bunny/runs/toy/nerfacto/baseline/config.yml
    python benchmarks/nerfbusters_benchmark.py compare-priors --priors prob3d_plugins/data/cube_prior runs/prior/final
    python benchmarks/nerfbusters_benchmark.py prior-on-floaters --load-config RUN/config.yml --priors data/cube_prior runs/prior/final
    python benchmarks/nerfbusters_benchmark.py figure --table benchmarks/results/nerfbusters_cpu_2026-12-12.md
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

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.protocol.tables import table53_figure, table_rows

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


def _reg(kind: str, *extra: str) -> list[str]:
    return [*VIS_ON, "--pipeline.model.cube-regulariser", kind, *extra]


VARIANTS = {
    "nerfacto": ["--pipeline.model.use-visibility-loss", "False", "--pipeline.model.cube-regulariser", "none"],
    "+vis": _reg("none"),
    "+vis+DSDS": _reg("dsds"),
    "+vis+DSDS (noised, ours)": _reg("dsds", "--pipeline.model.dsds-form", "noised"),
    "+vis+TV (released)": _reg("tv-released"),
    "+vis+sparsity (released)": _reg("sparsity-released"),
    "+vis+RegNeRF": _reg("regnerf"),
    "+vis+TV (ours)": _reg("tv"),
    "+vis+sparsity (ours)": _reg("sparsity"),
    "+vis+DSDS (thesis w 0.01)": _reg("dsds", "--pipeline.model.dsds-form", "thesis"),
}
"""Table 5.3's rows as switches of ``nerfbusters-small`` (``nerfacto`` = the same fine-tune with both losses off). Every
regulariser runs at its default weight (:data:`prob3d_plugins.nerfbusters.model.RELEASED_WEIGHTS`: the released
pipeline's for DSDS 0.1, sparsity 1e-2, TV 1e-7, RegNeRF 1e-7) times the CPU preset's ``regulariser_weight_scale``
10; the visibility loss at the released 1e-6."""
DEFAULT_ROWS = tuple(k for k in VARIANTS if not k.startswith("+vis+DSDS (thesis"))
"""Rows run by default, in priority order (the thesis-worded DSDS differs from the released one only in w)."""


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
    """Table 5.3 on toy scenes (one per mesh) with exact ground truth, averaged per frame and then over scenes."""

    out: Path = Path("runs/nerfbusters_toy")
    """Working folder: ``OUT/<mesh>/{scene,runs}``, per-run JSONs, ``OUT/table.{md,csv}``."""
    meshes: tuple[str, ...] = ("bunny", "cow", "airplane")
    """One scene per mesh (``prob3d-make-scene static --mesh``)."""
    resolution: int = 64
    """Image size of the toy scenes."""
    num_train: int = 10
    """Training views (sparse, on a one-sided arc)."""
    num_eval: int = 8
    """Evaluation views (a different path)."""
    baseline_steps: int = 300
    """nerfacto iterations."""
    finetune_steps: int = 60
    """Fine-tune iterations per row."""
    num_cubes: int = 4
    """Cubes per step for the cube regularisers (4: DSDS costs ~0.9x a base step on 2 CPU cores)."""
    variants: tuple[str, ...] = DEFAULT_ROWS
    """Which rows to run (keys of :data:`VARIANTS`)."""
    rays: int = 512
    """Rays per batch, baseline and fine-tunes."""
    train_only: bool = False
    """Train every run and stop (evaluate later with a second call)."""
    eval_only: bool = False
    """Train nothing: evaluate the runs that exist and build the table."""
    re_eval: bool = False
    """Evaluate again even where a JSON exists."""
    downscale_factor: int = 1
    """Evaluation downscale (``prob3d-eval-protocol --downscale-factor``; the released renders use 2)."""
    pseudo_gt_steps: int = 0
    """Iterations of the pseudo-GT nerfacto, trained on both videos with the toy settings (normals on, poses not
    refined); every row is then also scored against its pseudo-GT (``OUT/table_pseudo.md``) and the pseudo-GT model
    itself against the exact GT (``OUT/pseudo_gt_vs_exact.md``). 0: exact GT only."""


@dataclass
class PriorActivity:
    """How much the cube prior changes a binarised density cube in one DSDS step, per DSDS form."""

    load_config: Path = Path("runs/nerfbusters_toy/bunny/runs/toy/nerfacto/baseline/config.yml")
    """A nerfacto run on ``nerfbusters-data`` whose density cubes are denoised."""
    num_cubes: int = 32
    """Cubes, centred uniformly in the scene box, 1-10% of the cube box (the model's sizes)."""
    seed: int = 0
    """Seed of the cube placement and of the noised form's noise."""
    held_out_cubes: int = 16
    """Also: held-out prior cubes (``evaluation_cubes``) with 1% of their empty voxels made isolated floaters."""


@dataclass
class ComparePriors:
    """Cube priors side by side on held-out cubes (item 8's criteria for shipping a retrained prior)."""

    priors: tuple[Path, ...] = (Path("prob3d_plugins/data/cube_prior"),)
    """Prior folders (``final/`` of ``prob3d-train-cube-prior``, or the shipped ``data/cube_prior``)."""
    cubes: int = 128
    """Held-out cubes (``evaluation_cubes`` at ``--seed``: a stream no training step draws from)."""
    seed: int = 4321
    """Seed of the held-out set, its noise and its floaters (not the trainer's validation seed 1234)."""
    timesteps: tuple[int, ...] = (10, 50, 200)
    """Noise levels of the one-step denoising IoU (x_t from the clean cube plus noise; at t = 10 the noisy input is
    already exact, so 50 and 200 tell priors apart)."""
    floater_fraction: float = 0.01
    """Fraction of each cube's empty voxels turned into isolated floaters for the DSDS test."""
    blob_radius: float = 5.0
    """Radius (voxels) of the one solid ball of floater per cube in the second DSDS test (``blob_*`` scores): a
    connected floater, like the haze of a NeRF, against the isolated voxels of the first."""
    output_path: Optional[Path] = None
    """Also write the results as JSON here."""


@dataclass
class PriorOnFloaters:
    """One released DSDS step of each prior on a trained run's density cubes, scored against the exact mesh."""

    load_config: Path = Path("runs/nb_kplanes/bunny/runs/toy/kplanes-small/base/config.yml")
    """A run on a ``prob3d-make-scene`` static scene (any model with ``field.density_fn``)."""
    priors: tuple[Path, ...] = (Path("data/cube_prior"),)
    """Prior folders to compare (``final/`` of ``prob3d-train-cube-prior``, or the shipped ``data/cube_prior``)."""
    num_cubes: int = 64
    """Cubes: half centred by the run's density (clamped to [0, 1], over uniform candidates; the occupancy grid's
    ``density`` rule), half uniform in the cube box (``NerfbustersTermsConfig``'s box and sizes)."""
    band: float = 0.1
    """Floater band in world units (as ``prob3d-eval-protocol --floater-band``)."""
    seed: int = 0
    """Seed of the cube placement (and of the ``noised`` form's noise)."""
    forms: tuple[str, ...] = ("released", "noised")
    """DSDS forms (``DSDS_FORMS``: ``released``, ``thesis``, ``noised``); the binarisation is the released one."""
    output_path: Optional[Path] = None
    """Also write the results as JSON here."""


@dataclass
class Figure:
    """Table 5.3's bars from a table written by ``reproduce`` / ``prob3d-eval-table``."""

    table: Path = Path("benchmarks/results/nerfbusters_cpu_2026-12-12.md")
    """A ``.md`` file holding the table (its first table with a ``Method`` column, see ``--index``) or a ``.csv``."""
    index: int = 0
    """Which of the file's ``Method`` tables to draw (0: the first)."""
    output_path: Optional[Path] = None
    """The PNG (default: the table's path with ``.png``)."""
    title: Optional[str] = None
    """Figure title (default: the heading above the table)."""


Command = Union[
    Annotated[Overhead, tyro.conf.subcommand("overhead")],
    Annotated[Reproduce, tyro.conf.subcommand("reproduce")],
    Annotated[PriorActivity, tyro.conf.subcommand("prior-activity")],
    Annotated[ComparePriors, tyro.conf.subcommand("compare-priors")],
    Annotated[PriorOnFloaters, tyro.conf.subcommand("prior-on-floaters")],
    Annotated[Figure, tyro.conf.subcommand("figure")],
]


def _sh(cmd: list[str]) -> None:
    print("+ " + shlex.join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def _rays(cfg: Reproduce) -> list[str]:
    return ["--pipeline.datamanager.train-num-rays-per-batch", str(cfg.rays)]


def _stamp(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.replace("+", "plus_")).strip("_")


def run_reproduce(cfg: Reproduce) -> str:
    """Run every step (skipping finished ones) and return the Markdown table."""
    unknown = [v for v in cfg.variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; choose from {list(VARIANTS)}")
    out = cfg.out.resolve()
    timings_path = out / "timings.json"
    timings: dict[str, float] = json.loads(timings_path.read_text()) if timings_path.exists() else {}
    for mesh in cfg.meshes if not cfg.eval_only else ():
        scene, runs = out / mesh / "scene", out / mesh / "runs"
        _sh(
            [
                "prob3d-make-scene",
                "static",
                "--output-dir",
                str(scene),
                "--mesh",
                mesh,
                "--resolution",
                str(cfg.resolution),
            ]
            + ["--num-train", str(cfg.num_train), "--num-eval", str(cfg.num_eval), "--no-progress"]
        )
        base = runs / "toy" / "nerfacto" / "baseline"
        if not (base / "nerfstudio_models").is_dir():
            timings[f"{mesh}/baseline_train_s"] = _train_nerfacto(cfg, scene, runs, "baseline", cfg.baseline_steps)
        if cfg.pseudo_gt_steps > 0:
            make_pseudo_gt(cfg, scene, runs, timings, mesh)
        timings_path.parent.mkdir(parents=True, exist_ok=True)
        timings_path.write_text(json.dumps(timings, indent=2))
    # rows outermost: a run cut short still has complete rows over every scene
    for name in cfg.variants if not cfg.eval_only else ():
        for mesh in cfg.meshes:
            scene, runs = out / mesh / "scene", out / mesh / "runs"
            base = runs / "toy" / "nerfacto" / "baseline"
            run = runs / "toy" / "nerfbusters-small" / _stamp(name)
            if not (run / "nerfstudio_models").is_dir():
                start = time.time()
                _sh(
                    ["ns-train", "nerfbusters-small", "--output-dir", str(runs), "--experiment-name", "toy"]
                    + ["--timestamp", _stamp(name), "--max-num-iterations", str(cfg.finetune_steps)]
                    + ["--pipeline.init-checkpoint", str(base), "--pipeline.model.num-cubes", str(cfg.num_cubes)]
                    + [*TOY_NERFACTO, *_rays(cfg), *VARIANTS[name], "nerfbusters-data", "--data", str(scene)]
                )
                timings[f"{mesh}/{name}_train_s"] = time.time() - start
                timings_path.parent.mkdir(parents=True, exist_ok=True)
                timings_path.write_text(json.dumps(timings, indent=2))
    if cfg.train_only:
        return "trained every run (--train-only)\n"
    pseudo = cfg.pseudo_gt_steps > 0
    specs: dict[str, list[str]] = {"exact": [], "pseudo": []}
    for name in cfg.variants:
        for mesh in cfg.meshes:
            run = out / mesh / "runs" / "toy" / "nerfbusters-small" / _stamp(name)
            if not list((run / "nerfstudio_models").glob("step-*.ckpt")):
                print(f"skipping {mesh} / {name}: not trained", flush=True)
                continue
            for gt in ("exact", "pseudo") if pseudo else ("exact",):
                metrics = out / mesh / (f"{_stamp(name)}.json" if gt == "exact" else f"{_stamp(name)}.pseudo.json")
                _evaluate(cfg, run / "config.yml", metrics, gt)
                specs[gt].append(f"{name}={metrics}")
    _sh(["prob3d-eval-table", *specs["exact"], "--output-path", str(out / "table.md")])
    text = (out / "table.md").read_text()
    if pseudo:
        _sh(["prob3d-eval-table", *specs["pseudo"], "--output-path", str(out / "table_pseudo.md")])
        own = []
        for mesh in cfg.meshes:
            metrics = out / mesh / "pseudo_gt_vs_exact.json"
            _evaluate(cfg, out / mesh / "runs" / "toy" / "nerfacto" / "pseudo_gt" / "config.yml", metrics, "exact")
            own.append(f"pseudo-GT nerfacto={metrics}")
        _sh(["prob3d-eval-table", *own, "--output-path", str(out / "pseudo_gt_vs_exact.md")])
        text += "\n## Against the pseudo-GT\n\n" + (out / "table_pseudo.md").read_text()
        text += "\n## The pseudo-GT model against the exact GT\n\n" + (out / "pseudo_gt_vs_exact.md").read_text()
    return text


def _train_nerfacto(cfg: Reproduce, scene: Path, runs: Path, timestamp: str, steps: int, *parser_args: str) -> float:
    """``ns-train nerfacto`` with the toy settings into ``runs/toy/nerfacto/<timestamp>``; returns its wall time."""
    start = time.time()
    _sh(
        ["ns-train", "nerfacto", "--output-dir", str(runs), "--experiment-name", "toy"]
        + ["--timestamp", timestamp, "--max-num-iterations", str(steps), *TOY_NERFACTO]
        + [*_rays(cfg), "nerfbusters-data", "--data", str(scene), *parser_args]
    )
    return time.time() - start


def _evaluate(cfg: Reproduce, config: Path, metrics: Path, ground_truth: str) -> None:
    """``prob3d-eval-protocol`` of one run against ``ground_truth`` (skipped when ``metrics`` exists)."""
    if cfg.re_eval or not metrics.exists():
        _sh(
            ["prob3d-eval-protocol", "--load-config", str(config), "--output-path", str(metrics)]
            + ["--downscale-factor", str(cfg.downscale_factor), "--ground-truth", ground_truth]
        )


def make_pseudo_gt(cfg: Reproduce, scene: Path, runs: Path, timings: dict[str, float], mesh: str) -> None:
    """The protocol's pseudo-GT for ``scene``: nerfacto trained on both videos (``TOY_NERFACTO``: normals predicted,
    poses not refined, as the paper's), rendered by ``prob3d-pseudo-gt`` into ``scene/pseudo_gt``."""
    run = runs / "toy" / "nerfacto" / "pseudo_gt"
    if not (run / "nerfstudio_models").is_dir():
        timings[f"{mesh}/pseudo_gt_train_s"] = _train_nerfacto(
            cfg, scene, runs, "pseudo_gt", cfg.pseudo_gt_steps, "--train-videos", "0", "1"
        )
    if not (scene / "pseudo_gt" / "pseudo_gt.json").exists():
        start = time.time()
        _sh(["prob3d-pseudo-gt", "--data", str(scene), "--load-config", str(run / "config.yml")]
            + ["--ground-truth", "pseudo", "--no-progress"])  # fmt: skip
        timings[f"{mesh}/pseudo_gt_render_s"] = time.time() - start


def run_overhead(cfg: Overhead) -> dict:
    """Median seconds per Trainer iteration of each setting, on a 64 px toy scene."""
    import statistics

    import torch
    from nerfstudio.configs.method_configs import all_methods

    from prob3d_plugins.nerfbusters.cube_prior import CubePrior, prior_preset
    from prob3d_plugins.nerfbusters.model import DEFAULT_PRIOR
    from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig
    from prob3d_plugins.scenes.generate import StaticOptions, generate

    tmp = Path(tempfile.mkdtemp(prefix="nb_overhead_"))
    scene = tmp / "scene"
    generate(StaticOptions(out=scene, resolution=64, num_train=10, progress=False))
    prior = DEFAULT_PRIOR if DEFAULT_PRIOR.exists() else CubePrior(prior_preset("small")).save(tmp / "prior")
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


def run_prior_activity(cfg: PriorActivity) -> dict:
    """Fraction of voxels whose sign the one-step x0 flips, voxels deleted (occupied -> empty), and the unweighted
    DSDS loss, for the released, thesis and noised forms, on a nerfacto run's density cubes (shipped prior)."""
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.common import compat
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior
    from prob3d_plugins.nerfbusters.cube_sampling import cube_points, cube_sizes, uniform_points
    from prob3d_plugins.nerfbusters.losses import DSDS_FORMS, density_to_cube, dsds_loss, dsds_targets
    from prob3d_plugins.nerfbusters.model import DEFAULT_PRIOR

    compat.apply()
    torch.manual_seed(cfg.seed)
    _, pipeline, _, _ = eval_setup(cfg.load_config, test_mode="inference")
    model = pipeline.model
    box = model.scene_box.aabb.float()
    centre, half = box.mean(dim=0), (box[1] - box[0]) / 2
    cube_box = torch.stack([centre - 1.5 * half, centre + 1.5 * half])
    gen = torch.Generator().manual_seed(cfg.seed)
    centres = uniform_points(box, cfg.num_cubes, gen)
    sizes = cube_sizes(cube_box, cfg.num_cubes, (0.01, 0.10), gen)
    points = cube_points(centres, sizes, 32, cube_box)
    with torch.no_grad():
        density = torch.cat([model.field.density_fn(p.reshape(-1, 3)).reshape(1, 32, 32, 32) for p in points])
    prior = CubePrior.load(DEFAULT_PRIOR)
    scales = sizes / float((cube_box[1] - cube_box[0]).max())
    out: dict = {"cubes": cfg.num_cubes, "occupied_fraction": float((density > 0.01).float().mean()), "forms": {}}
    for name, form in DSDS_FORMS.items():
        kwargs = {k: v for k, v in form.items() if k != "w"}
        x = density_to_cube(density, form["tau"], form["occupied_at_tau"])
        x0 = dsds_targets(prior, density, generator=torch.Generator().manual_seed(cfg.seed), scale=scales, **kwargs)
        out["forms"][name] = {
            "flipped_fraction": float(((x0 < 0) != (x < 0)).float().mean()),
            "deleted_fraction_of_occupied": float(
                ((x0 < 0) & (x > 0)).float().sum() / (x > 0).float().sum().clamp_min(1)
            ),
            "dsds_loss": float(dsds_loss(density, x0, form["w"])),
            "mean_density_of_occupied": float(density[x > 0].mean()) if bool((x > 0).any()) else 0.0,
        }
    # held-out prior cubes (never trained on) with 1% of their empty voxels turned into isolated floaters
    from prob3d_plugins.nerfbusters.cube_data import evaluation_cubes

    cubes, cube_scales = evaluation_cubes(cfg.held_out_cubes, seed=1234)
    clean, floaters, held = _with_floaters(cubes, cfg.seed, 0.01)
    out["held_out"] = {"cubes": cfg.held_out_cubes, "floaters": int(floaters.sum()), "forms": {}}
    for name, form in DSDS_FORMS.items():
        kwargs = {k: v for k, v in form.items() if k != "w"}
        x0 = dsds_targets(prior, held, generator=torch.Generator().manual_seed(cfg.seed), scale=cube_scales, **kwargs)
        scores = _floater_scores(x0, clean, floaters)
        out["held_out"]["forms"][name] = {**scores, "dsds_loss": float(dsds_loss(held, x0, form["w"]))}
    return out


def _with_floaters(cubes, seed: int, fraction: float):
    """``(clean, floaters, held)`` of binary cubes ``(N, 1, R, R, R)``: the occupied voxels, ``fraction`` of the empty
    ones drawn (``seed``) as isolated floaters, and the density cube with both at 1 (the DSDS input)."""
    import torch

    clean = cubes[:, 0] > 0
    floaters = (torch.rand(clean.shape, generator=torch.Generator().manual_seed(seed)) < fraction) & ~clean
    return clean, floaters, torch.where(clean | floaters, 1.0, 0.0)


def _with_blob(cubes, seed: int, radius: float):
    """``(clean, floaters, held)`` as :func:`_with_floaters`, the floater being one solid ball of ``radius`` voxels
    per cube, centred on a random voxel (its occupied voxels stay surface)."""
    import torch

    clean = cubes[:, 0] > 0
    n, r = clean.shape[0], clean.shape[-1]
    gen = torch.Generator().manual_seed(seed)
    centres = torch.randint(0, r, (n, 3), generator=gen).float()
    grid = torch.stack(torch.meshgrid(*[torch.arange(r, dtype=torch.float32)] * 3, indexing="ij"), dim=-1)
    inside = ((grid[None] - centres[:, None, None, None]) ** 2).sum(-1) <= radius**2
    floaters = inside & ~clean
    return clean, floaters, torch.where(clean | floaters, 1.0, 0.0)


def _floater_scores(x0, clean, floaters) -> dict[str, float]:
    """What one DSDS step's ``x0`` does to :func:`_with_floaters` cubes: voxels whose occupancy it flips, floaters it
    calls empty, surface voxels it keeps."""
    return {
        "flipped_fraction": float(((x0 > 0) != (clean | floaters)).float().mean()),
        "floaters_deleted": float((x0[floaters] < 0).float().mean()),
        "surface_kept": float((x0[clean] > 0).float().mean()),
    }


def _dsds_x0(prior, cubes, scales, seed: int, kwargs: dict, chunk: int = 16):
    """``dsds_targets`` of ``cubes`` ``(N, R, R, R)`` in chunks of ``chunk`` cubes, each chunk's noise from a
    generator seeded ``seed``."""
    import torch

    from prob3d_plugins.nerfbusters.losses import dsds_targets

    return torch.cat(
        [
            dsds_targets(prior, cubes[i : i + chunk], generator=torch.Generator().manual_seed(seed),
                         scale=scales[i : i + chunk], **kwargs)
            for i in range(0, len(cubes), chunk)
        ]
    )  # fmt: skip


def run_compare_priors(cfg: ComparePriors) -> dict:
    """Per prior, on the same held-out cubes: one-step denoising IoU/F1 at each t (and the noisy input's), and one
    released DSDS step (un-noised binary cube at t = 10) on the cubes with isolated floaters added: floaters deleted,
    surface voxels kept, voxels flipped; the same with one solid ball of floater per cube (``blob_*``)."""
    import torch

    from prob3d_plugins.nerfbusters.cube_data import evaluation_cubes
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior
    from prob3d_plugins.nerfbusters.losses import RELEASED_DSDS
    from prob3d_plugins.nerfbusters.prior_training import validate

    cubes, scales = evaluation_cubes(cfg.cubes, seed=cfg.seed)
    clean, floaters, held = _with_floaters(cubes, cfg.seed, cfg.floater_fraction)
    _, blobs, held_blob = _with_blob(cubes, cfg.seed, cfg.blob_radius)
    kwargs = {k: v for k, v in RELEASED_DSDS.items() if k != "w"}
    out: dict = {"cubes": cfg.cubes, "seed": cfg.seed, "floaters": int(floaters.sum()), "priors": {}}
    for path in cfg.priors:
        prior, meta = CubePrior.from_pretrained(path)
        prior.eval()
        with torch.no_grad():
            scores, _ = validate(prior, cubes, scales, cfg.timesteps, cfg.seed)
            x0, x0_blob = (_dsds_x0(prior, cubes_in, scales, cfg.seed, kwargs) for cubes_in in (held, held_blob))
        out["priors"][str(path)] = {
            "step": meta.get("step"),
            "cubes_seen": (meta.get("step") or 0) * (meta.get("batch_size") or 8) * (meta.get("world_size") or 1),
            **scores,
            **_floater_scores(x0, clean, floaters),
            **{f"blob_{k}": v for k, v in _floater_scores(x0_blob, clean, blobs).items()},
        }
    if cfg.output_path is not None:
        cfg.output_path.parent.mkdir(parents=True, exist_ok=True)
        cfg.output_path.write_text(json.dumps(out, indent=2))
    return out


def run_prior_on_floaters(cfg: PriorOnFloaters) -> dict:
    """Per prior, on the same cubes of the run's densities (binarised as the released DSDS, tau = 0.01): the occupied
    voxels split by their distance to the true surface (floaters: farther than ``band``), and the share of each that
    the prior's one-step x0 calls empty (``floaters_deleted``, ``surface_deleted``); also the share of the empty voxels
    it calls occupied."""
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.common import compat
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior
    from prob3d_plugins.nerfbusters.cube_sampling import cube_points, cube_sizes, uniform_points
    from prob3d_plugins.nerfbusters.losses import DSDS_FORMS, RELEASED_DSDS, density_to_cube
    from prob3d_plugins.nerfbusters.terms import NerfbustersTermsConfig
    from prob3d_plugins.protocol.floaters import SurfaceDistance, truth_of_pipeline

    compat.apply()
    _, pipeline, _, _ = eval_setup(cfg.load_config, test_mode="inference")
    model = pipeline.model
    truth = truth_of_pipeline(pipeline)
    terms = NerfbustersTermsConfig()
    box = model.scene_box.aabb.float().cpu()
    centre, half = box.mean(dim=0), (box[1] - box[0]) / 2
    cube_box = torch.stack([centre - half * terms.cube_box_scale, centre + half * terms.cube_box_scale])
    gen = torch.Generator().manual_seed(cfg.seed)
    density_fn = model.field.density_fn
    with torch.no_grad():
        candidates = uniform_points(cube_box, 20_000, gen)
        weight = density_fn(candidates.to(model.device)).reshape(-1).float().cpu().clamp(0, 1)
        n_imp = cfg.num_cubes // 2
        picked = candidates[torch.multinomial(weight + 1e-12, n_imp, replacement=True, generator=gen)]
        centres = torch.cat([picked, uniform_points(cube_box, cfg.num_cubes - n_imp, gen)])
        sizes = cube_sizes(cube_box, cfg.num_cubes, terms.cube_scale_range, gen)
        r = terms.cube_resolution
        points = cube_points(centres, sizes, r, cube_box)
        density = torch.cat([density_fn(p.reshape(-1, 3).to(model.device)).reshape(1, r, r, r).float().cpu()
                             for p in points])  # fmt: skip
    x = density_to_cube(density, RELEASED_DSDS["tau"], RELEASED_DSDS["occupied_at_tau"])
    occupied = x > 0
    band_m = cfg.band * truth.scale
    distance = SurfaceDistance(truth.mesh, spacing=band_m / 4)
    far = torch.zeros_like(occupied)
    idx = torch.nonzero(occupied.reshape(-1)).reshape(-1)
    if len(idx):
        d = distance(points.reshape(-1, 3)[idx].double().numpy(), upper=2 * band_m)
        far.view(-1)[idx] = torch.from_numpy(d > band_m)
    floaters, surface = occupied & far, occupied & ~far
    out: dict = {
        "load_config": str(cfg.load_config),
        "cubes": cfg.num_cubes,
        "band": cfg.band,
        "occupied_fraction": float(occupied.float().mean()),
        "floater_share_of_occupied": float(floaters.sum() / occupied.sum().clamp_min(1)),
        "density_quantiles_10_50_90": {
            name: [float(q) for q in torch.quantile(density[mask][:1_000_000], torch.tensor([0.1, 0.5, 0.9]))]
            if bool(mask.any())
            else []
            for name, mask in (("floaters", floaters), ("surface", surface))
        },
        "priors": {},
    }
    scales = sizes / float((cube_box[1] - cube_box[0]).max())
    for path in cfg.priors:
        prior, meta = CubePrior.from_pretrained(path)
        prior.eval()
        row: dict = {
            "step": meta.get("step"),
            "cubes_seen": (meta.get("step") or 0) * (meta.get("batch_size") or 8) * (meta.get("world_size") or 1),
        }
        for form in cfg.forms:
            kwargs = {k: v for k, v in DSDS_FORMS[form].items() if k != "w"}
            with torch.no_grad():
                x0 = _dsds_x0(prior, density, scales, cfg.seed, kwargs).reshape(density.shape)
            empty = x0 < 0
            row[form] = {
                "floaters_deleted": float(empty[floaters].float().mean()) if bool(floaters.any()) else float("nan"),
                "surface_deleted": float(empty[surface].float().mean()) if bool(surface.any()) else float("nan"),
                "empty_filled": float((~empty[~occupied]).float().mean()),
            }
        out["priors"][str(path)] = row
    if cfg.output_path is not None:
        cfg.output_path.parent.mkdir(parents=True, exist_ok=True)
        cfg.output_path.write_text(json.dumps(out, indent=2))
    return out


def run_figure(cfg: Figure) -> Path:
    """Draw :func:`table53_figure` from ``cfg.table``."""
    rows, heading = table_rows(cfg.table, cfg.index)
    out = cfg.output_path if cfg.output_path is not None else cfg.table.with_suffix(".png")
    return table53_figure(rows, out, cfg.title if cfg.title is not None else (heading or "").replace("`", ""))


def main(command: Optional[Command] = None) -> None:
    """Run one benchmark and print its result."""
    cfg = command if command is not None else tyro.cli(Command)  # type: ignore[arg-type]
    if isinstance(cfg, Overhead):
        print(json.dumps(run_overhead(cfg), indent=2))
    elif isinstance(cfg, PriorActivity):
        print(json.dumps(run_prior_activity(cfg), indent=2))
    elif isinstance(cfg, ComparePriors):
        print(json.dumps(run_compare_priors(cfg), indent=2))
    elif isinstance(cfg, PriorOnFloaters):
        print(json.dumps(run_prior_on_floaters(cfg), indent=2))
    elif isinstance(cfg, Figure):
        print(f"wrote {run_figure(cfg)}")
    else:
        print(run_reproduce(cfg))
        if not cfg.train_only:  # the table's bars next to it
            rows, _ = table_rows(cfg.out / "table.csv")
            title = f"Table 5.3, toy scenes {', '.join(cfg.meshes)} (exact GT), {cfg.finetune_steps} fine-tune steps"
            print(f"figure: {table53_figure(rows, cfg.out / 'table.png', title)}")


if __name__ == "__main__":
    try:
        main()
    except Prob3dError as error:
        raise SystemExit(f"error: {error}") from None
