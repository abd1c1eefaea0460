#!/usr/bin/env bash
# Issue 32: the temperature-1 samplers on the VALIDATION instances under one likelihood noise model, one process per
# sampler (no baselines; the sample renders kept for rescore). The models are those of
# benchmarks/triplane_collection_run.sh steps 1-2 (AD_STEPS=1000 PRIOR_STEPS=1500).
# Usage: bash benchmarks/triplane_t1_validation.sh WORK NOISE_MODEL SAMPLER [SAMPLER ...]
#   WORK: the collection run's folder (runs/col112s); NOISE_MODEL: channel | opacity (--noise-model);
#   N (8 samples), LEVELS (views:k=1 views:k=3 views:k=12 pixels:frac=0.01,views=3 depth:n=50,views=3),
#   SCENES (all 6 validation instances), TAG (file-name tag, default the noise model).
set -euo pipefail
cd "$(dirname "$0")/.."
work="$1"; model="$2"; shift 2
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
cfg="$work/runs/col112s/triplane-latent-small/ad/config.yml"
N="${N:-8}"
read -r -a levels <<< "${LEVELS:-views:k=1 views:k=3 views:k=12 pixels:frac=0.01,views=3 depth:n=50,views=3}"
scenes=()
if [ -n "${SCENES:-}" ]; then read -r -a s <<< "$SCENES"; scenes=(--scenes "${s[@]}"); fi
tag="${TAG:-$model}"
for sampler in "$@"; do
    python benchmarks/triplane_benchmark.py "$cfg" "$work/prior/final" --split validation "${scenes[@]}" \
        --sampler "$sampler" --noise-model "$model" --num-samples "$N" --steps 25 --rays-per-step 512 \
        --baselines --levels "${levels[@]}" --no-progress --keep-existing \
        --save-samples "$work/samples_val_t1_$tag/$sampler" \
        --out "$work/val_t1_${tag}_$sampler.json" --markdown "$work/val_t1_${tag}_$sampler.md"
done
