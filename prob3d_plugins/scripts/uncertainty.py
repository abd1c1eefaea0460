"""Deduced uncertainty of a trained run (post-hoc Laplace over a spatial perturbation grid, thesis sec. 2.3).

``prob3d-uncertainty --load-config RUN/config.yml --output-path laplace.pt`` fits the posterior: the diagonal GGN of
the whole training set's colour likelihood with respect to the grid offsets (estimated from ``--num-batches`` random
training batches scaled to the training set, or summed over every training ray with ``--num-batches None``), the noise
variance, and the prior precision (``--prior-precision`` or, by default, chosen on held-out training views, never on
the eval split); ``laplace.json`` beside the posterior reports the chosen prior precision and its held-out scores.
``prob3d-uncertainty-render --load-config RUN/config.yml --laplace laplace.pt --output-dir DIR`` renders per-camera
``depth_std`` / ``rgb_std`` (npz, and PNG maps with a labelled colour bar). Supported methods: nerfacto(-big, -huge), mipnerf,
kplanes(-small), nerfbusters(-small), disentangled-nerf(-small); instant-ngp is refused (its packed samples). See :mod:`prob3d_plugins.laplace`.
"""

from __future__ import annotations

from typing import Optional, Sequence

import tyro

from prob3d_plugins.laplace.posterior import FitArgs, fit_to_file
from prob3d_plugins.laplace.render import RenderArgs, render_to_folder
from prob3d_plugins.scripts.cli import entrypoint_for, run_tool


def _run(fn, args, prog: str) -> int:
    def work() -> None:
        result = fn(args)
        if isinstance(result, dict):
            print(", ".join(f"{k} {v:.4g}" for k, v in result.items()))

    return run_tool(prog, work, bad_input=(FileExistsError,))


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``prob3d-uncertainty``: fit the posterior (exit status 2 on bad input)."""
    args = tyro.cli(FitArgs, args=argv, prog="prob3d-uncertainty", description=__doc__)
    return _run(fit_to_file, args, "prob3d-uncertainty")


def main_render(argv: Optional[Sequence[str]] = None) -> int:
    """``prob3d-uncertainty-render``: per-camera depth/colour std (exit status 2 on bad input)."""
    args = tyro.cli(RenderArgs, args=argv, prog="prob3d-uncertainty-render", description=__doc__)
    return _run(render_to_folder, args, "prob3d-uncertainty-render")


entrypoint = entrypoint_for(main)
entrypoint_render = entrypoint_for(main_render)


if __name__ == "__main__":
    entrypoint()
