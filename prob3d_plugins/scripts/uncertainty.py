"""Deduced uncertainty of a trained run (post-hoc Laplace over a spatial perturbation grid, thesis sec. 2.3).

``prob3d-uncertainty --load-config RUN/config.yml --output-path laplace.pt`` fits the posterior: the diagonal GGN of
the training rays' colour likelihood with respect to the grid offsets, the noise variance, and the prior precision
(``--prior-precision`` or, by default, chosen on the even-indexed images of the run's eval split).
``prob3d-uncertainty-render --load-config RUN/config.yml --laplace laplace.pt --output-dir DIR`` renders per-camera
``depth_std`` / ``rgb_std`` (npz, and PNG maps with a labelled colour bar). Supported methods: nerfacto, kplanes(-small), nerfbusters(-small),
disentangled-nerf(-small). See :mod:`prob3d_plugins.laplace`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence, Tuple

import numpy as np
import tyro

from prob3d_plugins.common.progress import track
from prob3d_plugins.laplace.methods import UnsupportedRunError
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool


@dataclass
class FitArgs:
    """Arguments of ``prob3d-uncertainty``."""

    load_config: Path
    """The ``config.yml`` of a trained run."""
    output_path: Path = Path("laplace.pt")
    """Where to write the posterior (a torch file)."""
    resolution: int = 32
    """Cells per axis of the perturbation grid."""
    num_batches: int = 50
    """Batches of the run's training rays (its own batch size) accumulated into the curvature."""
    prior_precision: Optional[float] = None
    """Prior precision lambda (1 / scene-unit^2); None: choose it on held-out images (``--heldout-images``)."""
    heldout_images: Optional[Tuple[int, ...]] = None
    """Eval-split images used to choose the prior precision (default: the even-indexed ones)."""
    overwrite: bool = False
    """Replace an existing output file."""


@dataclass
class RenderArgs:
    """Arguments of ``prob3d-uncertainty-render``."""

    load_config: Path
    """The ``config.yml`` of the run the posterior was fitted for."""
    laplace: Path
    """The file written by ``prob3d-uncertainty``."""
    output_dir: Path = Path("uncertainty_renders")
    """Where to write ``<split>_<index>.npz`` (rgb, depth, depth_std, depth_std_linearised, depth_interval_50/90,
    rgb_std, ...) and PNGs (depth std, colour std, and the width of the 90% predictive depth interval: the default
    depth uncertainty, chosen on validation scenes)."""
    split: Literal["test", "train"] = "test"
    """Which cameras to render."""
    indices: Optional[Tuple[int, ...]] = None
    """Camera indices (default: all)."""
    chunk: int = 1024
    """Rays per forward/backward chunk."""
    progress: bool = True
    """Show a progress bar of the rendered cameras (``--no-progress`` for logs)."""


def fit_posterior(
    pipeline,
    resolution: int = 32,
    num_batches: int = 50,
    prior_precision: Optional[float] = None,
    heldout_images: Optional[Sequence[int]] = None,
):
    """:func:`~prob3d_plugins.laplace.posterior.fit_laplace` of a loaded pipeline with ``prob3d-uncertainty``'s
    checks and defaults (the prior precision chosen on the even-indexed eval images unless given)."""
    from prob3d_plugins.laplace.posterior import fit_laplace

    if resolution < 1 or num_batches < 1:
        raise UnsupportedRunError("--resolution and --num-batches must be positive")
    heldout: Sequence[int] = ()
    if prior_precision is None:
        n = len(pipeline.datamanager.eval_dataset)
        heldout = heldout_images if heldout_images is not None else tuple(range(0, n, 2))
        if not heldout or max(heldout) >= n or min(heldout) < 0:
            raise UnsupportedRunError(f"--heldout-images must index the {n} eval images")
    start = time.perf_counter()
    posterior = fit_laplace(pipeline, resolution, num_batches, prior_precision, heldout)
    posterior.info["total_seconds"] = time.perf_counter() - start
    return posterior


def fit(args: FitArgs) -> dict:
    """Fit and save the posterior; return a summary."""
    from prob3d_plugins.laplace.methods import load_pipeline

    if args.output_path.exists() and not args.overwrite:
        raise UnsupportedRunError(f"{args.output_path} exists (pass --overwrite to replace it)")
    if args.resolution < 1 or args.num_batches < 1:
        raise UnsupportedRunError("--resolution and --num-batches must be positive")
    _, pipeline, _ = load_pipeline(args.load_config)
    posterior = fit_posterior(pipeline, args.resolution, args.num_batches, args.prior_precision, args.heldout_images)
    posterior.info["config"] = str(args.load_config)
    posterior.save(args.output_path, overwrite=args.overwrite)
    return {
        "prior_precision": posterior.prior_precision,
        "noise_var": posterior.noise_var,
        "num_rays": posterior.num_rays,
        **{k: posterior.info[k] for k in ("hessian_seconds", "total_seconds")},
    }


def render(args: RenderArgs) -> list[Path]:
    """Render the chosen cameras with their uncertainty; return the npz files."""
    from prob3d_plugins.common.figures import save_map
    from prob3d_plugins.laplace.methods import load_pipeline
    from prob3d_plugins.laplace.posterior import LaplacePosterior
    from prob3d_plugins.laplace.render import (
        DEPTH_INTERVAL_LABEL,
        DEPTH_STD_LABEL,
        RGB_STD_LABEL,
        render_uncertainty,
    )

    _, pipeline, _ = load_pipeline(args.load_config)
    model = pipeline.model
    try:
        posterior = LaplacePosterior.load(args.laplace, model)
    except (FileNotFoundError, ValueError) as err:
        raise UnsupportedRunError(str(err)) from err
    dataset = pipeline.datamanager.eval_dataset if args.split == "test" else pipeline.datamanager.train_dataset
    indices = args.indices if args.indices is not None else tuple(range(len(dataset)))
    if indices and (max(indices) >= len(dataset) or min(indices) < 0):
        raise UnsupportedRunError(f"--indices must index the {len(dataset)} {args.split} cameras")
    args.output_dir.mkdir(parents=True, exist_ok=True)
    written = []
    seconds = 0.0
    for i in track(indices, f"uncertainty ({args.split} cameras)", enabled=args.progress):
        out = render_uncertainty(model, dataset.cameras[i : i + 1].to(model.device), posterior, chunk=args.chunk)
        arrays = {k: v.numpy() for k, v in out.items()}
        path = args.output_dir / f"{args.split}_{i:04d}.npz"
        np.savez_compressed(path, **arrays)
        save_map(args.output_dir / f"{args.split}_{i:04d}_depth_std.png", arrays["depth_std"][..., 0], DEPTH_STD_LABEL)
        save_map(args.output_dir / f"{args.split}_{i:04d}_rgb_std.png", arrays["rgb_std"].mean(-1), RGB_STD_LABEL)
        width = arrays["depth_interval_90"][..., 1] - arrays["depth_interval_90"][..., 0]
        save_map(args.output_dir / f"{args.split}_{i:04d}_depth_interval90.png", width, DEPTH_INTERVAL_LABEL)
        written.append(path)
        seconds += float(out["seconds"])
    print(f"wrote {len(written)} cameras to {args.output_dir} ({seconds / max(len(written), 1):.1f} s per camera)")
    return written


def _run(fn, args, prog: str) -> int:
    def work() -> None:
        result = fn(args)
        if isinstance(result, dict):
            print(", ".join(f"{k} {v:.4g}" for k, v in result.items()))

    return run_tool(prog, work, bad_input=(FileExistsError,))


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``prob3d-uncertainty``: fit the posterior (exit status 2 on bad input)."""
    args = tyro.cli(FitArgs, args=argv, prog="prob3d-uncertainty", description=__doc__)
    return _run(fit, args, "prob3d-uncertainty")


def main_render(argv: Optional[Sequence[str]] = None) -> int:
    """``prob3d-uncertainty-render``: per-camera depth/colour std (exit status 2 on bad input)."""
    args = tyro.cli(RenderArgs, args=argv, prog="prob3d-uncertainty-render", description=__doc__)
    return _run(render, args, "prob3d-uncertainty-render")


entrypoint = entrypoint_for(main)
entrypoint_render = entrypoint_for(main_render)


if __name__ == "__main__":
    entrypoint()
