#!/usr/bin/env bash
# The prepared device check (see benchmarks/gpu_check.py): the four checks and the steps/s of the paper presets
# (the JSON's "presets"). On one CUDA GPU, about 8-12 minutes:
#   bash benchmarks/gpu_check.sh                      -> benchmarks/results/gpu_check_<date>.json
# Anywhere, in seconds (what CI runs so the script keeps working):
#   bash benchmarks/gpu_check.sh --device cpu --quick --out /tmp/gpu_check.json
set -euo pipefail
cd "$(dirname "$0")/.."
out="benchmarks/results/gpu_check_$(date +%Y-%m-%d).json"
for arg in "$@"; do [ "$arg" = "--out" ] && out=""; done
if [ -n "$out" ]; then set -- --out "$out" "$@"; fi
exec python benchmarks/gpu_check.py "$@"
