"""``prob3d-uncertainty-clean``: remove what the training rays did not constrain (Bayes' Rays' floater filter).

``prob3d-uncertainty-clean --load-config RUN/config.yml --laplace laplace.pt --output-dir outputs --threshold 0.1``
writes ``outputs/<experiment>/<method>/cleaned/{config.yml,nerfstudio_models/}``: the run's model, unchanged, with
every density zeroed where the relative spatial std (posterior over prior, in [0, 1]) is at or above the threshold.
Evaluate it with ``ns-eval --load-config .../cleaned/config.yml``. Without ``--laplace`` the posterior is fitted first,
in the same process, with ``prob3d-uncertainty``'s defaults, and saved as ``laplace.pt`` beside the cleaned config.
See :mod:`prob3d_plugins.laplace.cleanup`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import tyro

from prob3d_plugins.scripts.cli import entrypoint_for, run_tool


@dataclass
class CleanArgs:
    """Arguments of ``prob3d-uncertainty-clean`` (those of :func:`prob3d_plugins.laplace.cleanup.clean_run`)."""

    load_config: Path
    """The ``config.yml`` of the run the posterior was fitted for."""
    laplace: Optional[Path] = None
    """The file written by ``prob3d-uncertainty``; None: fit it here (``prob3d-uncertainty``'s defaults: a 32^3 grid,
    the curvature from 50 training batches scaled to the training set, the prior precision chosen on held-out
    training views), saved beside the cleaned run."""
    output_dir: Path = Path("outputs")
    """Root of the cleaned run (nerfstudio's layout below it)."""
    name: str = "cleaned"
    """The cleaned run's timestamp folder."""
    threshold: float = 0.1
    """Relative spatial std at or above which densities are removed (in (0, 1]). 0.1 was chosen on validation scenes
    (``benchmarks/results/uncertainty_cleanup_validated_cpu_2026-12-16.md``: the best unmasked PSNR over 0.05-0.95, an
    interior maximum) and then raised masked and unmasked PSNR on every test scene."""
    overwrite: bool = False
    """Replace an existing cleaned run."""


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse arguments, clean, and return the exit status (2 on bad input)."""
    args = tyro.cli(CleanArgs, args=argv, prog="prob3d-uncertainty-clean", description=__doc__)

    def work() -> None:
        from prob3d_plugins.laplace.cleanup import clean_run  # imports nerfstudio: not needed for --help

        clean_run(args.load_config, args.laplace, args.threshold, args.output_dir, args.name, args.overwrite)

    return run_tool("prob3d-uncertainty-clean", work, bad_input=(FileExistsError,))


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
