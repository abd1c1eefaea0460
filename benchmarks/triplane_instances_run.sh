#!/usr/bin/env bash
# Issue 16 item 4: the auto-decoder's reconstruction and the posterior's lead over maximum likelihood and the
# single-scene NeRF against the number of training instances. One collection (benchmarks/triplane_collection_run.sh
# makes it: 100 training instances, 6 validation, 6 test); for each N in SIZES an auto-decoder on its first N
# training instances (the collection parser's --max-scenes), its latent prior, ns-eval of the auto-decoder, and the
# benchmark on the TEST instances with the default sampler. Same step counts for every N.
# Usage: bash benchmarks/triplane_instances_run.sh WORK_DIR   (WORK_DIR/col112 must exist)
# Sizes by environment: SIZES ("25 50 100"), AD_STEPS (1000), PRIOR_STEPS (1500), N (16), DDIM (25),
# LEVELS ("views:k=1 pixels:frac=0.01,views=3"), SCENES (the test instances to run; default all).
set -euo pipefail
cd "$(dirname "$0")/.."
work="$1"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
SIZES="${SIZES:-25 50 100}"
AD_STEPS="${AD_STEPS:-1000}"
PRIOR_STEPS="${PRIOR_STEPS:-1500}"
N="${N:-16}"
DDIM="${DDIM:-25}"
LEVELS="${LEVELS:-views:k=1 pixels:frac=0.01,views=3}"
col="$work/col112"
specs=()
for n in $SIZES; do
    cfg="$work/runs/col112/triplane-latent-small/ad_n$n/config.yml"
    if [ ! -f "$work/ad_n${n}_done" ]; then
        ns-train triplane-latent-small --output-dir "$work/runs" --experiment-name col112 \
            --timestamp "ad_n$n" --max-num-iterations "$AD_STEPS" --steps-per-save 500 --vis tensorboard \
            --logging.steps-per-log 50 prob3d-collection --data "$col" --max-scenes "$n"
        touch "$work/ad_n${n}_done"
    fi
    if [ ! -d "$work/prior_n$n/final" ]; then
        prob3d-train-latent-prior --load-config "$cfg" --output-dir "$work/prior_n$n" --steps "$PRIOR_STEPS" \
            --batch-size 16 --no-progress
    fi
    [ -f "$work/ad_n${n}_eval.json" ] || ns-eval --load-config "$cfg" --output-path "$work/ad_n${n}_eval.json"
    # shellcheck disable=SC2086
    python benchmarks/triplane_benchmark.py "$cfg" "$work/prior_n$n/final" --split test ${SCENES:+--scenes $SCENES} \
        --num-samples "$N" --steps "$DDIM" --rays-per-step 512 --map-steps 100 --nerf-steps 100 --levels $LEVELS \
        --no-progress --keep-existing --out "$work/test_n$n.json" --markdown "$work/test_n$n.md"
    specs+=("$n:$work/ad_n${n}_eval.json:$work/test_n$n.json")
done
python benchmarks/triplane_benchmark.py instances-curve "${specs[@]}" --out "$work/instances.md"
