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

from typing import Optional, Sequence

import tyro

from prob3d_plugins.protocol.evaluate import EvalProtocolArgs, evaluate_run
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, evaluate, and return the exit status (2 on bad input)."""
    args = tyro.cli(EvalProtocolArgs, args=argv, prog="prob3d-eval-protocol", description=__doc__)

    def work() -> None:
        results = evaluate_run(args)
        shown = ", ".join(f"{k} {results[k]:.4g}" for k in ("psnr", "ssim", "coverage", "depth_mse") if k in results)
        print(f"{shown}; wrote {args.output_path}")

    return run_tool("prob3d-eval-protocol", work)


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
