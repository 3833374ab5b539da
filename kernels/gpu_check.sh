#!/usr/bin/env bash
# GPU checks in one go (device machine): CUDA test variants, sim bench vs bare Newton, knn bench.
# Usage: bash kernels/gpu_check.sh [sim|knn|tests|all]; results under $OUT (or ./gpu_out).
set -uo pipefail
out=${OUT:-gpu_out}; mkdir -p "$out"
what=${1:-all}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
if [[ $what == tests || $what == all ]]; then
  python -m pytest -q tests -k "cuda" -p no:cacheprovider 2>&1 | tee "$out/pytest_cuda.txt" | tail -5
fi
if [[ $what == sim || $what == all ]]; then
  python kernels/bench_sim.py --device cuda:0 --num-envs 1024 4096 16384 --frames 300 2>&1 | tee "$out/bench_sim.jsonl"
fi
if [[ $what == knn || $what == all ]]; then
  python kernels/bench_knn.py --device cuda:0 2>&1 | tee "$out/bench_knn.jsonl"
fi
