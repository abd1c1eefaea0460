"""``prob3d-eval-protocol``: the two-video protocol metrics for any nerfstudio method trained on ``nerfbusters-data``.

Example: ``prob3d-eval-protocol --load-config outputs/scene/nerfacto/run/config.yml --output-path out.json``.
It loads the run as ``ns-eval`` does (newest checkpoint, test split = the evaluation video), renders every
evaluation camera itself, and writes ``ns-eval``'s JSON layout with the keys psnr, ssim, lpips (when the LPIPS
backbone is on disk), coverage, depth_mse, disparity, normals_mean, normals_median, normals_11.25, normals_22.5,
normals_30, psnr_unmasked, ssim_in_context, lpips_in_context (each with ``_std``), plus a ``protocol`` section.
``ssim``/``lpips`` are the released definitions (images zeroed outside the mask first), the ``*_in_context`` keys
ours. Metrics that no covered pixel defines are ``null``, with a ``protocol.note`` saying so. ``--downscale-factor 2``
evaluates at half resolution, as the released renders. Our own methods give the same numbers through ``ns-eval``
(at full resolution).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import tyro

from prob3d_plugins import compat
from prob3d_plugins.errors import TwoVideoDataError


@dataclass
class EvalProtocolArgs:
    """Arguments of ``prob3d-eval-protocol``."""

    load_config: Path
    """The ``config.yml`` of a run trained with ``nerfbusters-data``."""
    output_path: Path = Path("protocol.json")
    """Where to write the metrics JSON."""
    renders: Optional[Path] = None
    """Also save per-image arrays (render, GT, visibility, mask, depths) here, for ``prob3d-eval-table --panels``."""
    lpips: bool = True
    """Compute LPIPS (needs the AlexNet weights on disk; skipped with a warning otherwise)."""
    downscale_factor: int = 1
    """Evaluate at 1/f resolution (the released renders use ``--downscale-factor 2``)."""


def run(args: EvalProtocolArgs) -> dict:
    """Load the run, evaluate it, write the JSON, and return the results."""
    compat.apply()
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.evaluation.protocol import RENDERS_DIR_NAME, evaluate_pipeline, write_eval_json

    if not args.load_config.exists():
        raise TwoVideoDataError(f"{args.load_config}: not found")
    config, pipeline, checkpoint, _ = eval_setup(args.load_config, test_mode="test")
    results = evaluate_pipeline(
        pipeline, output_path=args.renders, get_std=True, use_lpips=args.lpips, downscale_factor=args.downscale_factor
    )
    meta = pipeline.datamanager.eval_dataset.metadata["two_video_protocol"]
    extra = {
        "ground_truth": meta["source"],
        "depth_threshold": meta["depth_threshold"],
        "min_views": meta["min_views"],
        "occlusion_aware": bool(meta.get("occlusion_aware")),
        "num_images": len(pipeline.datamanager.eval_dataset),
        "downscale_factor": args.downscale_factor,
        "metric_definitions": "ssim/lpips: released (images zeroed outside the mask, maps averaged over the mask); "
        "*_in_context: maps of the unmasked images averaged over the mask",
        "renders_dir": None if args.renders is None else str(args.renders / RENDERS_DIR_NAME),
    }
    write_eval_json(args.output_path, config.experiment_name, config.method_name, checkpoint, results, extra)
    return results


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, evaluate, and return the exit status (2 on bad input)."""
    args = tyro.cli(EvalProtocolArgs, args=argv, prog="prob3d-eval-protocol", description=__doc__)
    try:
        results = run(args)
    except TwoVideoDataError as err:
        print(f"prob3d-eval-protocol: error: {err}", file=sys.stderr)
        return 2
    shown = ", ".join(f"{k} {results[k]:.4g}" for k in ("psnr", "ssim", "coverage", "depth_mse") if k in results)
    print(f"{shown}; wrote {args.output_path}")
    return 0


def entrypoint() -> None:
    """Console-script entry point."""
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
