#!/usr/bin/env bash
# Issue 32 item 5: score the FRESH test instances once, after every default is fixed and committed. The instances are
# the held-out ones of a collection made from the run's with a new held-out seed (never looked at before):
#   prob3d-make-scene collection --output-dir WORK/col112_heldout1 ... --heldout-seed 1   (benchmarks/README.md)
# One process per run and half of the test instances (instance_00106-108: a, 109-111: b):
#   default      the library's default (prob3d-posterior's), with the max-likelihood, NeRF and prior baselines;
#   old-default  the default until 2026-12-25: guided-finetune under the per-channel noise with the kernel fitted
#                for coverage (Student t 3 dof, scale sqrt((0.7 r)^2 + Var_k), depth sqrt(0.075^2 + Var_k));
#   dps-channel  the default sampler under the per-channel noise; smc, annealed-langevin: the other
#                temperature-1 samplers under the default noise model.
# Usage: bash benchmarks/triplane_test_t1.sh WORK a|b RUN [RUN ...]   (env N: samples, 16; LEVELS: every level)
set -euo pipefail
cd "$(dirname "$0")/.."
work="$1"; half="$2"; shift 2
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
case "$half" in
    a) scenes=(instance_00106 instance_00107 instance_00108) ;;
    b) scenes=(instance_00109 instance_00110 instance_00111) ;;
    *) echo "half must be a or b" >&2; exit 2 ;;
esac
levels=()
if [ -n "${LEVELS:-}" ]; then read -r -a l <<< "$LEVELS"; levels=(--levels "${l[@]}"); fi
common=(--split test --heldout-collection "$work/col112_heldout1" --scenes "${scenes[@]}" --num-samples "${N:-16}"
    --steps 25 --rays-per-step 512 --no-progress --keep-existing "${levels[@]}")
for run in "$@"; do
    case "$run" in
        default) opts=(--map-steps 100 --nerf-steps 100) ;;
        old-default) opts=(--baselines --sampler guided-finetune --noise-model channel --predictive-noise 0.2
            --predictive-dof 3 --predictive-std-gain 1 --predictive-residual-scale 0.7
            --depth-predictive-noise 0.075 --depth-predictive-std-gain 1) ;;
        dps-channel) opts=(--baselines --sampler dps --noise-model channel) ;;
        smc|annealed-langevin) opts=(--baselines --sampler "$run") ;;
        *) echo "unknown run $run" >&2; exit 2 ;;
    esac
    python benchmarks/triplane_benchmark.py "$work/runs/col112s/triplane-latent-small/ad/config.yml" \
        "$work/prior/final" "${common[@]}" "${opts[@]}" --save-samples "$work/samples_test1/$run" \
        --out "$work/test1_${run}_$half.json" --markdown "$work/test1_${run}_$half.md"
done
