#!/usr/bin/env bash
# The triplane-latent study on the bigger collection (issue 16), every step regenerated (nothing large is committed):
#   1. a collection of 100 training instances of three shape families (the shipped meshes, trimesh primitives,
#      composed primitives; random colours and patterns) plus 6 validation and 6 test instances, two of each family
#      in each (--stratify-heldout; without it the held-out families are drawn, as before 2026-12-17);
#   2. the auto-decoder (ns-train triplane-latent-small) and the latent prior on the 100 training instances;
#   3. the sampler default chosen on the VALIDATION instances (object-pixel interval coverage);
#   4. the benchmark on the TEST instances with the chosen sampler and with the fine-tuned and guidance-only ones;
#   5. the figure (std, calibration, PSNR against information).
# Usage: bash benchmarks/triplane_collection_run.sh [WORK_DIR]   (default runs/triplane_collection)
# Sizes by environment: AD_STEPS (2000), PRIOR_STEPS (2000), N (16 samples), DDIM (25 steps), LEVELS (the
# benchmark's defaults), CHOOSE_ARGS (extra options of choose-default), DEVICE (cpu|cuda, default cuda when there),
# STRATIFY (default --stratify-heldout; STRATIFY= draws the held-out families, the collection before 2026-12-17).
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
    --families mesh primitive composed --num-train 12 --num-eval 3 --resolution 64 --seed 0 --no-progress \
    ${STRATIFY---stratify-heldout}
if [ ! -f "$work/ad_done_$AD_STEPS" ]; then  # the auto-decoder once per size
    ns-train triplane-latent-small --data "$col" --output-dir "$work/runs" --experiment-name col112 --timestamp ad \
        --max-num-iterations "$AD_STEPS" --steps-per-save 500 --vis tensorboard --logging.steps-per-log 50
    touch "$work/ad_done_$AD_STEPS"
fi
prob3d-train-latent-prior --load-config "$cfg" --output-dir "$work/prior" --steps "$PRIOR_STEPS" --batch-size 16 \
    --no-progress
common=(--num-samples "$N" --steps "$DDIM" --rays-per-step 512 "${device[@]}")
# choose-default's defaults: every level the test table reports, the three samplers, and the RGB (scale x kernel x
# spread gain) and depth noise grids; the sample renders are kept so that other grids can be rescored
# (triplane_benchmark.py rescore) without sampling again
# shellcheck disable=SC2086
python benchmarks/triplane_benchmark.py choose-default "$cfg" "$work/prior/final" "${common[@]}" \
    --save-samples "$work/samples_validation" --out "$work/choose_default.json" --markdown "$work/choose_default.md" \
    --top 25 ${CHOOSE_ARGS:-}
read -r sampler temperature noise dof gain resid dnoise ddof dgain < <(python -c "import json,sys; \
c=json.load(open(sys.argv[1]))['chosen']; print(*(c.get(k) for k in ('sampler', 'temperature', 'predictive_noise', \
'predictive_dof', 'predictive_std_gain', 'predictive_residual_scale', 'depth_predictive_noise', 'depth_predictive_dof', \
'depth_predictive_std_gain')))" "$work/choose_default.json")
# the chosen predictive noise (None: a Gaussian kernel, or the likelihood's sigma for a scale; residual None: one
# RGB scale for every instance)
chosen=(--predictive-noise "$noise" --predictive-dof "$dof" --predictive-std-gain "$gain"
    --predictive-residual-scale "$resid"
    --depth-predictive-noise "$dnoise" --depth-predictive-dof "$ddof" --depth-predictive-std-gain "$dgain")
for run in "$sampler:$temperature" "guided-finetune:1" "guided:1" "tweedie-langevin:1000"; do
    s="${run%%:*}"; t="${run##*:}"
    # shellcheck disable=SC2086
    python benchmarks/triplane_benchmark.py "$cfg" "$work/prior/final" --split test "${common[@]}" "${chosen[@]}" \
        --sampler "$s" --temperature "$t" --map-steps 100 --nerf-steps 100 ${LEVELS:+--levels $LEVELS} \
        --save-samples "$work/samples_test/${s}_T${t}" \
        --out "$work/test_${s}_T${t}.json" --markdown "$work/test_${s}_T${t}.md" --keep-existing
done
echo "results in $work (choose_default.md, test_*.md, test_*.png)"
