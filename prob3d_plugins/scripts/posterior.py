"""``prob3d-posterior --load-config CONFIG --prior CKPT --scene HELDOUT --observe SPEC [--observe SPEC ...] --num-samples N``:
sample the posterior p(Z | y) of a held-out collection instance and render the samples at its evaluation views.

``--load-config`` is the ``config.yml`` of a ``triplane-latent`` run, ``--prior`` a ``prob3d-train-latent-prior`` weights
folder (``final``), ``--scene`` a held-out instance (``instance_00014`` or ``14``). Observation specs
(:mod:`prob3d_plugins.triplane.observations`): ``views:k=3``, ``pixels:frac=0.01,views=2``, ``depth:n=200,views=2``,
``noisy:sigma=0.1,k=3``; each may set ``sigma=`` (the likelihood std; for ``noisy`` the noise level, with
``sigma_lik=`` for the likelihood). Guidance: :mod:`prob3d_plugins.triplane.guidance`.

Writes to ``--output-dir``: ``sampleII_VIEW.png`` and ``sampleII_VIEW_depth.png`` (every sample), ``mean_VIEW.png``,
``std_VIEW.png`` / ``.npy`` (per-pixel std over samples: the uncertainty map), ``truth_VIEW.png``,
``baseline_{max-likelihood,nerf,prior}_VIEW.png``, ``observationK.png``, ``latents.pt`` and ``metrics.json`` (PSNR/SSIM of the
mean and best-of-N, AUSE, NLL, Spearman, 50%/90% interval coverage, on all pixels and on the object, the same for
depth, mean std, seconds per sample, the baselines' scores); ``--rerun`` adds
``posterior.rrd`` (cameras, truth and every sample's coloured point cloud).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, List, Optional, Sequence

import torch
import tyro

from prob3d_plugins.scripts.cli import check_load_config, entrypoint_for, run_tool
from prob3d_plugins.triplane.observations import parse_observation
from prob3d_plugins.triplane.posterior_run import PosteriorSettings, posterior_to_folder

TOOL = "prob3d-posterior"


@dataclass
class Posterior:
    """Posterior sampling of a held-out instance: the run, the prior, the instance and its observations, where to
    write, and the sampling options (``posterior``)."""

    load_config: Path
    """``config.yml`` of the trained triplane-latent run."""
    prior: Path
    """Latent prior weights (``prob3d-train-latent-prior`` ``final`` folder, or an older single-file prior)."""
    scene: str
    """Held-out instance (folder name or instance number)."""
    observe: Annotated[List[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """Observation spec (required; repeat the option to combine several: ``--observe views:k=1 --observe depth:n=50``)."""
    posterior: Annotated[PosteriorSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=PosteriorSettings)
    """Sampling, baseline and scoring options (:class:`~prob3d_plugins.triplane.posterior_run.PosteriorSettings`;
    their flags carry no prefix: ``--num-samples``, ``--sampler``, ...)."""
    query_views: Optional[int] = None
    """Render only the first this many evaluation views (default all)."""
    output_dir: Path = Path("posterior")
    """Output folder."""
    overwrite: bool = False
    """Replace the results of an earlier run in ``--output-dir`` (without it an existing ``metrics.json`` is an error)."""
    collection: Optional[Path] = None
    """Collection folder (default: the one recorded in the run's config)."""
    rerun: bool = False
    """Also write ``posterior.rrd`` (rerun recording of the samples in 3D)."""
    threads: Optional[int] = None
    """torch CPU threads."""


def run(args: Posterior) -> dict:
    """Check the arguments, run and write; returns the metrics document."""
    args.posterior.check()
    specs = [parse_observation(s) for s in args.observe]
    if args.threads:
        torch.set_num_threads(args.threads)
    return posterior_to_folder(
        check_load_config(args.load_config),
        args.prior,
        args.scene,
        specs,
        args.posterior,
        args.output_dir,
        query_views=args.query_views,
        collection=args.collection,
        overwrite=args.overwrite,
        rerun=args.rerun,
    )


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Parse, run, print a summary; returns the exit status (2 on bad input)."""
    args = tyro.cli(Posterior, args=argv, prog=TOOL, description=__doc__)

    def work() -> None:
        doc = run(args)
        post = doc["posterior"]
        keys = ("psnr_mean", "psnr_best_of_n", "mean_std", "ause_rmse", "nll", "spearman", "fg_coverage50")
        keys += ("fg_coverage90", "fg_pred_coverage50", "fg_pred_coverage90", "seconds_per_sample")
        summary = {k: round(post[k], 4) for k in keys if k in post}
        summary.update({f"{b}_psnr": round(m["psnr_mean"], 3) for b, m in doc["baselines"].items()})
        print(json.dumps(summary))
        print(f"wrote {args.output_dir}")

    return run_tool(TOOL, work)


entrypoint = entrypoint_for(main)


if __name__ == "__main__":
    entrypoint()
