#!/usr/bin/env bash
# Issue 33 "Measure": the deduced-uncertainty table with its ablation columns, from scratch. Makes the five toy scenes
# (validation: bone, cube; test: demo, cow, airplane), trains kplanes-small (600 steps) and nerfacto (300 steps) with
# seeds 0, 1, 2 on each (seeds 1, 2 are the ensembles' members), then scores them with uncertainty_benchmark.py: the
# curvature over the training set, lambda on held-out training views, every evaluation image scored, the default
# chosen on the validation scenes only.
# Usage: bash benchmarks/uncertainty_table.sh WORK OUT [train|score|all]   (env SCENES, METHODS, SEEDS to restrict;
#        one `train` process per method can run in parallel, then one `score`)
set -euo pipefail
cd "$(dirname "$0")/.."
work="$1"; out="$2"; what="${3:-all}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
read -r -a scenes <<< "${SCENES:-bone cube demo cow airplane}"
read -r -a methods <<< "${METHODS:-kplanes-small nerfacto}"
read -r -a seeds <<< "${SEEDS:-0 1 2}"
declare -A mesh=([cow]="cow 1" [airplane]="airplane 2" [bone]="bone 3" [cube]="cube 4")
mkdir -p "$work/scenes" "$work/runs"
scene_dir() { if [ "$1" = demo ]; then echo data/demo; else echo "$work/scenes/$1"; fi; }
if [ "$what" != score ]; then
    for s in "${scenes[@]}"; do
        [ "$s" = demo ] && continue
        read -r m seed <<< "${mesh[$s]}"
        [ -f "$work/scenes/$s/transforms.json" ] || prob3d-make-scene static --output-dir "$work/scenes/$s" --mesh "$m" \
            --resolution 64 --num-train 32 --num-eval 8 --seed "$seed" --no-progress
    done
    for method in "${methods[@]}"; do
        # nerfacto: 512 rays per batch, as in the 2026-12-16 table (its posteriors saw 10240 rays in 20 batches)
        case "$method" in nerfacto) opts=(--max-num-iterations 300 --pipeline.datamanager.train-num-rays-per-batch 512) ;;
            *) opts=(--max-num-iterations 600) ;; esac
        for s in "${scenes[@]}"; do
            for k in "${seeds[@]}"; do
                run="$work/runs/$s/$method/seed$k"
                if ls "$run"/nerfstudio_models/*.ckpt > /dev/null 2>&1; then continue; fi
                ns-train "$method" --data "$(scene_dir "$s")" --output-dir "$work/runs" --experiment-name "$s" \
                    --timestamp "seed$k" --machine.seed "$k" "${opts[@]}" --vis tensorboard \
                    nerfbusters-data
            done
        done
    done
fi
if [ "$what" != train ]; then
    python benchmarks/uncertainty_benchmark.py --runs "$work/runs" --scenes "${scenes[@]}" --methods "${methods[@]}" \
        --validation-scenes bone cube --out "$out"
fi
