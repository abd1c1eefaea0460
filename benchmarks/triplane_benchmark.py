"""Triplane-latent posterior benchmark: every observation kind at increasing information on the held-out instances of
a collection; posterior mean / best-of-N against the MAP, single-scene NeRF and unconditional-prior baselines, plus
the uncertainty scores of the sample std (AUSE, normalised AUSE, NLL, Spearman), the calibration of the samples
(fraction of true values inside their 50% / 90% central intervals, on all pixels, on the object and for depth) and
the time per posterior sample, for one ``--sampler``.

    OMP_NUM_THREADS=1 python benchmarks/triplane_benchmark.py CONFIG PRIOR --out benchmarks/results/triplane.json \
        --markdown benchmarks/results/triplane_cpu_2026-12-12.md

``CONFIG``: ``config.yml`` of a ``triplane-latent`` run; ``PRIOR``: its ``prob3d-train-latent-prior`` ``final`` folder`.
The run also writes ``<out>.png``: object std, depth std, PSNR (posterior mean, maximum likelihood, single-scene
NeRF) and the object's 50% / 90% interval coverage against the amount of information, one row per observation kind. ``python benchmarks/triplane_benchmark.py figure A.json
[B.json ...] --out FIG.png`` draws it from earlier result files (levels merged in order).
Instances: ``--split test`` (default: the collection's test instances, reported only), ``validation`` (the instances
every default is chosen on) or ``heldout`` (all held-out instances, for collections made without
``--num-validation``; then nothing in the table is a test result); ``--scenes`` picks some of the split. Every table
cell is the mean over the instances +- their standard deviation (the JSON has min, max and every instance's row).
Levels (``--levels``) are observation specs; a level may combine specs with ``+``.

``python benchmarks/triplane_benchmark.py choose-default CONFIG PRIOR --candidates guided-finetune guided tweedie:T=1
...`` scores samplers on the **validation** instances only (it refuses the test split) by the object pixels'
interval coverage error ``|coverage50 - 0.5| + |coverage90 - 0.9|`` averaged over levels and instances, and names
the best; that result sets the ``--sampler`` / ``--temperature`` defaults of ``prob3d-posterior`` and this
benchmark. ``--score predictive`` (the default) scores the predictive distribution's intervals (the
samples convolved with the likelihood noise, ``fg_pred_coverage*``), ``--score samples`` the samples' own.

``python benchmarks/triplane_benchmark.py instances-curve 25:AD25.json:TEST25.json 50:... 100:... --out MD``: the
auto-decoder's ``ns-eval`` PSNR and the posterior's lead over maximum likelihood and the single-scene NeRF against the
number of training instances (``benchmarks/triplane_instances_run.sh`` makes the inputs).

The logic is :mod:`prob3d_plugins.triplane.benchmarking`; this file is its command line.
"""

from __future__ import annotations

import json
import sys

import tyro

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.triplane.benchmarking import (
    Benchmark,
    ChooseDefault,
    Figure,
    InstancesCurve,
    Rescore,
    choose_default,
    figure,
    instances_curve,
    main,
    rescore,
)


def cli(argv: list[str]) -> None:
    """Dispatch ``choose-default``, ``rescore``, ``instances-curve``, ``figure`` or (no subcommand) the benchmark."""
    if argv[:1] == ["choose-default"]:
        choose_default(tyro.cli(ChooseDefault, args=argv[1:]))
    elif argv[:1] == ["rescore"]:
        rescore(tyro.cli(Rescore, args=argv[1:]))
    elif argv[:1] == ["instances-curve"]:
        print(instances_curve(tyro.cli(InstancesCurve, args=argv[1:])))
    elif argv[:1] == ["figure"]:
        fig_args = tyro.cli(Figure, args=argv[1:])
        merged: dict = {}
        for result in fig_args.results:
            merged.update(json.loads(result.read_text())["levels"])
        print(f"wrote {figure(merged, fig_args.out)}")
    else:
        main(tyro.cli(Benchmark, args=argv))


if __name__ == "__main__":
    try:
        cli(sys.argv[1:])
    except Prob3dError as error:
        raise SystemExit(f"error: {error}") from None
