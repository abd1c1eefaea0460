"""``prob3d-eval-protocol``: the two-video protocol metrics for any nerfstudio method trained on ``nerfbusters-data``.

Example: ``prob3d-eval-protocol --load-config outputs/scene/nerfacto/run/config.yml --output-path out.json``.
It loads the run as ``ns-eval`` does (newest checkpoint, test split = the evaluation video), renders every
evaluation camera itself, and writes ``ns-eval``'s JSON layout with the keys psnr, ssim, lpips (when the LPIPS
backbone is on disk), coverage, depth_mse, disparity, normals_mean, normals_median, normals_11.25, normals_22.5,
normals_30, psnr_unmasked, ssim_in_context, lpips_in_context (each with ``_std``), plus a ``protocol`` section.
``ssim``/``lpips`` are the released definitions (images zeroed outside the mask first), the ``*_in_context`` keys
ours. Metrics that no covered pixel defines are ``null``, with a ``protocol.note`` saying so. ``--downscale-factor 2``
evaluates at half resolution, as the released renders. Our own methods give the same numbers through ``ns-eval``
(at full resolution). ``--ground-truth exact|pseudo`` scores the run against that ground truth instead of the one its
dataparser chose (``auto``: exact where the frames have it, else pseudo-GT), so one run can be scored both ways.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Optional, Sequence

import tyro

from prob3d_plugins.common import compat
from prob3d_plugins.scripts.cli import CLIError, check_load_config, entrypoint_for, run_tool


@dataclass
class EvalProtocolArgs:
    """Arguments of ``prob3d-eval-protocol``."""

    load_config: Path
    """The ``config.yml`` of a run trained with ``nerfbusters-data``."""
    output_path: Path = Path("protocol.json")
    """Where to write the metrics JSON."""
    render_output_path: Optional[Path] = None
    """Also save per-image arrays (render, GT, visibility, mask, depths) in this folder, for
    ``prob3d-eval-table --panels`` (``ns-eval``'s option of that name)."""
    lpips: bool = True
    """Compute LPIPS (needs the AlexNet weights on disk; skipped with a warning otherwise)."""
    downscale_factor: int = 1
    """Evaluate at 1/f resolution (the released renders use ``--downscale-factor 2``)."""
    ground_truth: Literal["config", "exact", "pseudo"] = "config"
    """Ground truth to score against: the run's own ``nerfbusters-data --ground-truth`` choice (``config``), the
    frames' exact depth/normals (``exact``), or the ``prob3d-pseudo-gt`` folder of the dataset (``pseudo``)."""


def _ground_truth_callback(choice: str) -> Callable[[Any], Any]:
    """An ``eval_setup`` callback that sets the run's two-video parser to ``choice`` ground truth."""

    def update(config: Any) -> Any:
        if choice == "config":
            return config
        parser = config.pipeline.datamanager.dataparser
        if not hasattr(parser, "ground_truth"):
            raise CLIError(
                f"--ground-truth {choice}: the run's dataparser ({type(parser).__name__}) has no ground-truth choice; "
                "train on nerfbusters-data"
            )
        parser.ground_truth = choice
        return config

    return update


def run(args: EvalProtocolArgs) -> dict:
    """Load the run, evaluate it, write the JSON, and return the results."""
    compat.apply()
    from nerfstudio.utils.eval_utils import eval_setup

    from prob3d_plugins.protocol.evaluate import RENDERS_DIR_NAME, evaluate_pipeline, write_eval_json

    config, pipeline, checkpoint, _ = eval_setup(
        check_load_config(args.load_config),
        test_mode="test",
        update_config_callback=_ground_truth_callback(args.ground_truth),
    )
    results = evaluate_pipeline(
        pipeline,
        output_path=args.render_output_path,
        get_std=True,
        use_lpips=args.lpips,
        downscale_factor=args.downscale_factor,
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
        "renders_dir": None if args.render_output_path is None else str(args.render_output_path / RENDERS_DIR_NAME),
    }
    write_eval_json(args.output_path, config.experiment_name, config.method_name, checkpoint, results, extra)
    return results


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, evaluate, and return the exit status (2 on bad input)."""
    args = tyro.cli(EvalProtocolArgs, args=argv, prog="prob3d-eval-protocol", description=__doc__)

    def work() -> None:
        results = run(args)
        shown = ", ".join(f"{k} {results[k]:.4g}" for k in ("psnr", "ssim", "coverage", "depth_mse") if k in results)
        print(f"{shown}; wrote {args.output_path}")

    return run_tool("prob3d-eval-protocol", work)


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
