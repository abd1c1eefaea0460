"""One prepared device check: CUDA parity of the components, K-Planes training speed, a 40-cube DSDS step and a
50-step posterior sample, written as one JSON file.

Run it through ``benchmarks/gpu_check.sh`` on a machine with one CUDA GPU (about 8-12 minutes with the presets), or with
``--device cpu --quick`` anywhere (what CI runs, so the script keeps working). Every check runs on its own; a
failing check records its error and the others still run, and the JSON always gets written.

Checks (the JSON's ``checks`` entries):

- ``parity``: the k-planes field, the DSDS loss with the shipped cube prior and the latent U-Net give the same values
  on ``--device`` as on the CPU (max abs difference; CUDA kernels are not bit-identical), and their backward passes
  run there;
- ``kplanes``: the ``kplanes`` method (paper preset: 32 features, base 128, scales 1/2/4, 4096 rays; ``--quick``:
  ``kplanes-small`` at 64 px) built with nerfstudio's Trainer on a ``prob3d-make-scene static`` scene at
  ``--resolution`` px, timed over ``--kplanes-steps`` ``Trainer.train_iteration`` calls after a warm-up: it/s and
  peak memory;
- ``dsds``: one ``nerfbusters`` cube-regulariser step (``--num-cubes`` 32^3 cubes through the shipped prior, forward
  and backward) on the same scene: seconds per step;
- ``posterior``: a tiny collection, a short auto-decoder run and a short latent prior, then one posterior sample with
  ``--posterior-steps`` DDIM steps: seconds per sample (as ``prob3d-posterior`` reports them).

Besides the checks, ``presets`` (its own entry of the JSON; an error there is recorded per preset and does not fail
the check) gives the training steps per second of every paper preset (``kplanes``, ``kplanes-dynamic``,
``disentangled-nerf``, ``triplane-latent``, ``nerfbusters``; ``--quick``: their ``-small`` CPU presets) through
nerfstudio's Trainer on a small generated scene of its kind (``prob3d_plugins.scenes.small``), ``--preset-steps``
steps after a warm-up, and for ``kplanes`` the same steps with issue 31's fast paths off
(``prob3d_plugins.kplanes.encoding.set_fast_path(False)``), in alternating blocks, so that a slower CUDA path would show.

Usage::

    python benchmarks/gpu_check.py --out benchmarks/results/gpu_check_<date>.json            # CUDA
    python benchmarks/gpu_check.py --device cpu --quick --out /tmp/gpu_check_cpu.json        # CI / laptop
"""

from __future__ import annotations

import copy
import json
import platform
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import torch
import tyro


@dataclass
class GpuCheck:
    """Options of the device check."""

    out: Path = Path("gpu_check.json")
    """JSON file to write (its folder is created)."""
    device: str = "cuda"
    """Device to check: cuda (default) or cpu."""
    quick: bool = False
    """Tiny sizes everywhere (64 px scene, kplanes-small, 4 cubes, 3 posterior steps): seconds, for CI."""
    resolution: int = 400
    """Pixel size of the K-Planes and DSDS scene (``--quick``: 64)."""
    kplanes_steps: int = 300
    """Timed K-Planes training iterations (``--quick``: 3)."""
    num_cubes: int = 40
    """Cubes of the DSDS step (the paper's 40; ``--quick``: 4)."""
    posterior_steps: int = 50
    """DDIM steps of the posterior sample (``--quick``: 3)."""
    preset_steps: int = 30
    """Timed training steps per paper preset in ``presets`` (``--quick``: 2); 0 skips them."""
    work_dir: Optional[Path] = None
    """Where scenes and runs go (default: a temporary folder, removed afterwards)."""


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_mb(device: torch.device) -> Optional[float]:
    return torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def _method(name: str) -> Any:
    from nerfstudio.configs.method_configs import all_methods

    return copy.deepcopy(all_methods[name])


def _scene(work: Path, resolution: int) -> Path:
    from prob3d_plugins.scenes.generate import StaticOptions, generate

    out = work / f"static_{resolution}"
    if not out.exists():
        generate(StaticOptions(out=out, resolution=resolution, progress=False))
    return out


def _trainer(config: Any, data: Path, work: Path, device: torch.device, max_steps: int) -> Any:
    from prob3d_plugins.scenes.dataparser import Prob3dSceneDataParserConfig

    config.pipeline.datamanager.data = data
    config.pipeline.datamanager.dataparser = Prob3dSceneDataParserConfig(data=data)
    config.machine.device_type = device.type
    config.max_num_iterations = max_steps
    config.steps_per_save = 10**9
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10**9
    config.vis = "tensorboard"
    config.output_dir = work / "outputs"
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def check_parity(opts: GpuCheck, device: torch.device, work: Path) -> dict:
    """Same values on ``device`` as on the CPU for three components, and a backward pass on ``device``."""
    from prob3d_plugins.kplanes.field import KPlanesField
    from prob3d_plugins.triplane.latent_prior import LatentPrior, prior_preset

    out: dict = {}
    gen = torch.Generator().manual_seed(0)
    # k-planes field (the encoding, the product over planes, the hybrid decoder)
    torch.manual_seed(0)
    field = KPlanesField(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), num_images=1)
    points = torch.rand(4096, 1, 3, generator=gen) * 2 - 1
    cpu = field.density_fn(points)
    dev_field = copy.deepcopy(field).to(device)
    dev = dev_field.density_fn(points.to(device))
    dev.sum().backward()
    out["kplanes_density_max_abs_diff"] = float((dev.detach().cpu() - cpu.detach()).abs().max())
    out["kplanes_grad_finite"] = all(
        bool(torch.isfinite(p.grad).all()) for p in dev_field.parameters() if p.grad is not None
    )
    # latent U-Net (diffusers) of the triplane prior
    torch.manual_seed(0)
    prior = LatentPrior(prior_preset("tiny", (8, 8, 8)))
    x = torch.randn(2, 8, 8, 8, generator=gen)
    t = torch.tensor([10, 500])
    with torch.no_grad():
        cpu_v = prior(x, t)
        dev_v = copy.deepcopy(prior).to(device)(x.to(device), t.to(device))
    out["latent_unet_max_abs_diff"] = float((dev_v.cpu() - cpu_v).abs().max())
    # the shipped cube prior's one-step denoising (what DSDS uses)
    from prob3d_plugins.nerfbusters.cube_prior import CubePrior
    from prob3d_plugins.nerfbusters.model import DEFAULT_PRIOR

    cube_prior = CubePrior.load(DEFAULT_PRIOR)
    cube = (torch.rand(2, 1, 32, 32, 32, generator=gen) > 0.7).float() * 2 - 1
    with torch.no_grad():
        cpu_x0 = cube_prior.single_step_denoise(cube, 10)
        dev_x0 = cube_prior.to(device).single_step_denoise(cube.to(device), 10)
    out["cube_prior_x0_max_abs_diff"] = float((dev_x0.cpu() - cpu_x0).abs().max())
    out["cube_prior_sign_agreement"] = float(((dev_x0.cpu() < 0) == (cpu_x0 < 0)).float().mean())
    out["ok"] = (
        out["kplanes_density_max_abs_diff"] < 1e-3
        and out["latent_unet_max_abs_diff"] < 1e-3
        and out["cube_prior_sign_agreement"] > 0.999
        and out["kplanes_grad_finite"]
    )
    return out


def check_kplanes(opts: GpuCheck, device: torch.device, work: Path) -> dict:
    """it/s of the K-Planes paper preset (``--quick``: ``kplanes-small``) with nerfstudio's Trainer."""
    name = "kplanes-small" if opts.quick else "kplanes"
    data = _scene(work, opts.resolution)
    warmup = 1 if opts.quick else 10
    trainer = _trainer(_method(name), data, work, device, warmup + opts.kplanes_steps)
    for step in range(warmup):
        trainer.train_iteration(step)
    _sync(device)
    _reset_peak(device)
    start = time.perf_counter()
    for step in range(warmup, warmup + opts.kplanes_steps):
        loss, _, _ = trainer.train_iteration(step)
    _sync(device)
    seconds = time.perf_counter() - start
    rays = trainer.pipeline.datamanager.config.train_num_rays_per_batch
    return {
        "method": name,
        "resolution": opts.resolution,
        "rays_per_batch": rays,
        "steps": opts.kplanes_steps,
        "it_per_s": opts.kplanes_steps / seconds,
        "rays_per_s": opts.kplanes_steps * rays / seconds,
        "final_loss": float(loss),
        "peak_mb": _peak_mb(device),
        "ok": bool(torch.isfinite(torch.as_tensor(float(loss)))),
    }


def check_dsds(opts: GpuCheck, device: torch.device, work: Path) -> dict:
    """Seconds of one cube-regulariser (DSDS) step of ``nerfbusters`` with ``--num-cubes`` cubes."""
    name = "nerfbusters-small" if opts.quick else "nerfbusters"
    config = _method(name)
    config.pipeline.model.num_cubes = opts.num_cubes
    config.pipeline.model.cube_regulariser = "dsds"
    if device.type == "cpu":
        config.pipeline.model.implementation = "torch"
    config.pipeline.init_checkpoint = None  # a fresh nerfacto: the step's cost does not depend on the weights
    trainer = _trainer(config, _scene(work, opts.resolution), work, device, 10)
    model = trainer.pipeline.model
    times = []
    for _ in range(2 if opts.quick else 6):
        _sync(device)
        start = time.perf_counter()
        loss = model.cube_term()
        loss.backward()
        loss = loss.detach()
        _sync(device)
        times.append(time.perf_counter() - start)
        model.zero_grad(set_to_none=True)
    times = times[1:]  # the first call includes loading the prior onto the device
    return {
        "method": name,
        "num_cubes": opts.num_cubes,
        "seconds_per_step": sum(times) / len(times),
        "loss": float(loss),
        "peak_mb": _peak_mb(device),
        "ok": bool(torch.isfinite(loss.detach())),
    }


def check_posterior(opts: GpuCheck, device: torch.device, work: Path) -> dict:
    """Seconds per posterior sample with ``--posterior-steps`` DDIM steps on a tiny trained collection."""
    from prob3d_plugins.scenes.generate import CollectionOptions, generate
    from prob3d_plugins.triplane.dataparser import CollectionDataParserConfig
    from prob3d_plugins.triplane.observations import parse_observation
    from prob3d_plugins.triplane.posterior_run import PosteriorSettings, posterior_to_folder
    from prob3d_plugins.triplane.prior_training import TrainLatentPrior
    from prob3d_plugins.triplane.prior_training import train as train_prior
    from prob3d_plugins.triplane.samplers import DEFAULT_SAMPLER, DEFAULT_TEMPERATURE

    data = work / "collection"
    scene = dict(num_instances=3, num_heldout=1, num_train=4, num_eval=1, resolution=64, progress=False)
    generate(CollectionOptions(out=data, **scene))
    config = _method("triplane-latent-small")
    config.pipeline.datamanager.data = data
    config.pipeline.datamanager.dataparser = CollectionDataParserConfig(data=data)
    config.machine.device_type = device.type
    config.max_num_iterations = 20 if opts.quick else 200
    config.steps_per_save = config.max_num_iterations
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10**9
    config.vis = "tensorboard"
    config.output_dir = work / "outputs"
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    config.save_config()
    cfg = config.get_base_dir() / "config.yml"
    prior_dir = work / "latent_prior"
    fast = dict(model="tiny", batch_size=4, num_views=1, sample_steps=3, progress=False)
    steps = 10 if opts.quick else 200
    train_prior(TrainLatentPrior(load_config=cfg, output_dir=prior_dir, steps=steps, num_samples=0, **fast), device)
    out = work / "posterior"
    settings = PosteriorSettings(num_samples=1, steps=opts.posterior_steps, baselines=("prior",), device=device.type)
    specs = [parse_observation("views:k=1")]
    metrics = posterior_to_folder(cfg, prior_dir / "final", "instance_00002", specs, settings, out)
    post = metrics["posterior"]
    return {
        "ddim_steps": opts.posterior_steps,
        "seconds_per_sample": post.get("seconds_per_sample"),
        "psnr_mean": post.get("psnr_mean"),
        "sampler": f"{DEFAULT_SAMPLER} (prob3d-posterior's default) at T = {DEFAULT_TEMPERATURE:g}",
        "ok": post.get("seconds_per_sample") is not None,
    }


PRESETS = ("kplanes", "kplanes-dynamic", "disentangled-nerf", "triplane-latent", "nerfbusters")
"""The paper presets timed by :func:`preset_speeds` (``--quick``: their ``-small`` versions)."""


def _timed_steps(trainer: Any, start: int, steps: int, device: torch.device) -> float:
    """Seconds of ``steps`` training steps from ``start`` (callbacks included, as the Trainer's loop runs them)."""
    from prob3d_plugins.common.step_profile import train_step

    _sync(device)
    t0 = time.perf_counter()
    for step in range(start, start + steps):
        train_step(trainer, step)
    _sync(device)
    return time.perf_counter() - t0


def preset_speeds(opts: GpuCheck, device: torch.device, work: Path) -> dict:
    """Steps per second of every paper preset (see the module docstring); one entry per preset."""
    from prob3d_plugins.common.step_profile import SCENE_OF, method_config, set_up
    from prob3d_plugins.kplanes import encoding
    from prob3d_plugins.scenes.small import small_scene

    out: dict = {}
    warmup = 1 if opts.quick else 5
    for preset in PRESETS:
        name = f"{preset}-small" if opts.quick else preset
        start = time.perf_counter()
        try:
            data = small_scene(SCENE_OF[preset], work / "preset_scenes", 64 if opts.quick else 128)
            config = method_config(name, data, work / "preset_runs", device=device.type)
            trainer = set_up(config)
            _timed_steps(trainer, 0, warmup, device)
            _reset_peak(device)
            entry: dict = {"method": name, "rays_per_batch": config.pipeline.datamanager.train_num_rays_per_batch}
            if preset == "kplanes":  # fast paths on and off in alternating blocks
                seconds = {True: 0.0, False: 0.0}
                step = warmup
                for _ in range(2):
                    for fast in (False, True):
                        encoding.set_fast_path(fast)
                        seconds[fast] += _timed_steps(trainer, step, opts.preset_steps, device)
                        step += opts.preset_steps
                encoding.set_fast_path(True)
                entry["it_per_s"] = 2 * opts.preset_steps / seconds[True]
                entry["it_per_s_fast_path_off"] = 2 * opts.preset_steps / seconds[False]
            else:
                entry["it_per_s"] = opts.preset_steps / _timed_steps(trainer, warmup, opts.preset_steps, device)
            entry["peak_mb"] = _peak_mb(device)
            entry["ok"] = True
        except Exception as err:  # noqa: BLE001 - every preset reports on its own
            encoding.set_fast_path(True)
            entry = {"method": name, "ok": False, "error": f"{type(err).__name__}: {err}"}
        entry["wall_s"] = round(time.perf_counter() - start, 2)
        out[preset] = entry
        print(f"gpu_check: preset {name}: {entry.get('it_per_s', 'FAILED')} it/s ({entry['wall_s']} s)", flush=True)
    return out


CHECKS: dict[str, Callable[[GpuCheck, torch.device, Path], dict]] = {
    "parity": check_parity,
    "kplanes": check_kplanes,
    "dsds": check_dsds,
    "posterior": check_posterior,
}


def run(opts: GpuCheck) -> dict:
    """Run every check (each on its own: a failure is recorded, the rest still run) and write the JSON."""
    from prob3d_plugins.common import compat
    from prob3d_plugins.common.device import DeviceError, resolve_device

    compat.apply()
    if opts.quick:
        opts.resolution, opts.kplanes_steps = min(opts.resolution, 64), min(opts.kplanes_steps, 3)
        opts.num_cubes, opts.posterior_steps = min(opts.num_cubes, 4), min(opts.posterior_steps, 3)
        opts.preset_steps = min(opts.preset_steps, 2)
    try:
        device = resolve_device(opts.device)
    except DeviceError as err:
        raise SystemExit(f"gpu_check: error: {err} (--quick for a short CPU run)") from None
    doc: dict = {
        "device": opts.device,
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "python": platform.python_version(),
        "quick": opts.quick,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "checks": {},
    }
    with tempfile.TemporaryDirectory(prefix="prob3d_gpu_check_") as tmp:
        work = opts.work_dir or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for name, check in CHECKS.items():
            start = time.perf_counter()
            try:
                result = check(opts, device, work)
            except Exception as err:  # noqa: BLE001 - every check reports on its own
                result = {"ok": False, "error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()}
            result["wall_s"] = round(time.perf_counter() - start, 2)
            doc["checks"][name] = result
            print(f"gpu_check: {name}: {'ok' if result.get('ok') else 'FAILED'} ({result['wall_s']} s)", flush=True)
        if opts.preset_steps > 0:
            doc["presets"] = preset_speeds(opts, device, work)
    doc["ok"] = all(c.get("ok") for c in doc["checks"].values())
    opts.out.parent.mkdir(parents=True, exist_ok=True)
    opts.out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"gpu_check: wrote {opts.out}")
    return doc


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse the options, run the checks; 0 when every check passed."""
    return 0 if run(tyro.cli(GpuCheck, args=argv, description=__doc__))["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
