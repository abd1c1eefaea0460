#!/usr/bin/env bash
# Issue 32: the full-size choice of the default sampler and likelihood noise model on the VALIDATION instances
# (N = 16, 25 steps, 512 rays, every level of the test table, the predictive = the samples plus the likelihood's own
# noise: every kernel grid empty). One process per half of the instances; merge the halves with
#   python benchmarks/triplane_benchmark.py rescore WORK/choose_t1_a.json WORK/choose_t1_samples \
#       --merge WORK/choose_t1_b.json --keep-scores --compact --out OUT.json --markdown OUT.md
# (--keep-scores: rows scored with the opacity-dependent noise are joined as written, not rebuilt)
# Usage: bash benchmarks/triplane_choose_default_t1.sh WORK a|b   (WORK: the collection run's folder, runs/col112s)
set -euo pipefail
cd "$(dirname "$0")/.."
work="$1"; half="$2"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
case "$half" in
    a) scenes=(instance_00100 instance_00101 instance_00102) ;;
    b) scenes=(instance_00103 instance_00104 instance_00105) ;;
    *) echo "half must be a or b" >&2; exit 2 ;;
esac
read -r -a candidates <<< "${CANDIDATES:-dps:noise=channel dps:noise=opacity-plugin guided-finetune:noise=opacity-plugin}"
python benchmarks/triplane_benchmark.py choose-default "$work/runs/col112s/triplane-latent-small/ad/config.yml" \
    "$work/prior/final" --split validation --scenes "${scenes[@]}" --candidates "${candidates[@]}" \
    --noise-model opacity-plugin --score predictive --num-samples 16 --steps 25 --rays-per-step 512 \
    --predictive-noise-grid --predictive-dof-grid --predictive-gain-grid --depth-noise-grid \
    --predictive-residual-grid --no-progress --keep-existing --save-samples "$work/choose_t1_samples" \
    --out "$work/choose_t1_$half.json" --markdown "$work/choose_t1_$half.md"
