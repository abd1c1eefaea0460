#!/usr/bin/env bash
# The triplane-latent study on the bigger collection (issue 16), every step regenerated (nothing large is committed):
#   1. a collection of 100 training instances of three shape families (the shipped meshes, trimesh primitives,
#      composed primitives; random colours and patterns) plus 6 validation and 6 test instances;
#   2. the auto-decoder (ns-train triplane-latent-small) and the latent prior on the 100 training instances;
#   3. the sampler default chosen on the VALIDATION instances (object-pixel interval coverage);
#   4. the benchmark on the TEST instances with the chosen sampler and with the fine-tuned and guidance-only ones;
#   5. the figure (std, calibration, PSNR against information).
# Usage: bash benchmarks/triplane_collection_run.sh [WORK_DIR]   (default runs/triplane_collection)
# Sizes by environment: AD_STEPS (2000), PRIOR_STEPS (2000), N (16 samples), DDIM (25 steps), LEVELS (the
# benchmark's defaults), CHOOSE_ARGS (extra options of choose-default), DEVICE (cpu|cuda, default cuda when there).
# One CPU thread on a 2-core machine shared with other jobs: ~1.2-2.5 s per auto-decoder step.
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-runs/triplane_collection}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
AD_STEPS="${AD_STEPS:-2000}"
PRIOR_STEPS="${PRIOR_STEPS:-2000}"
N="${N:-16}"
DDIM="${DDIM:-25}"
device=()
if [ -n "${DEVICE:-}" ]; then device=(--device "$DEVICE"); fi
col="$work/col112"
cfg="$work/runs/col112/triplane-latent-small/ad/config.yml"
prob3d-make-scene collection --output-dir "$col" --num-instances 112 --num-heldout 12 --num-validation 6 \
    --families mesh primitive composed --num-train 12 --num-eval 3 --resolution 64 --seed 0 --no-progress
if [ ! -f "$work/ad_done_$AD_STEPS" ]; then  # the auto-decoder once per size
    ns-train triplane-latent-small --data "$col" --output-dir "$work/runs" --experiment-name col112 --timestamp ad \
        --max-num-iterations "$AD_STEPS" --steps-per-save 500 --vis tensorboard --logging.steps-per-log 50
    touch "$work/ad_done_$AD_STEPS"
fi
prob3d-train-latent-prior --load-config "$cfg" --output-dir "$work/prior" --steps "$PRIOR_STEPS" --batch-size 16 \
    --no-progress
common=(--num-samples "$N" --steps "$DDIM" --rays-per-step 512 "${device[@]}")
# shellcheck disable=SC2086
python benchmarks/triplane_benchmark.py choose-default "$cfg" "$work/prior/final" "${common[@]}" \
    --out "$work/choose_default.json" --markdown "$work/choose_default.md" ${CHOOSE_ARGS:-}
read -r sampler temperature < <(python -c "import json,sys; c=json.load(open(sys.argv[1]))['chosen']; \
print(c['sampler'], c['temperature'])" "$work/choose_default.json")
for run in "$sampler:$temperature" "guided-finetune:1" "guided:1"; do
    s="${run%%:*}"; t="${run##*:}"
    # shellcheck disable=SC2086
    python benchmarks/triplane_benchmark.py "$cfg" "$work/prior/final" --split test "${common[@]}" \
        --sampler "$s" --temperature "$t" --map-steps 100 --nerf-steps 100 ${LEVELS:+--levels $LEVELS} \
        --out "$work/test_${s}_T${t}.json" --markdown "$work/test_${s}_T${t}.md" --keep-existing
done
echo "results in $work (choose_default.md, test_*.md, test_*.png)"
