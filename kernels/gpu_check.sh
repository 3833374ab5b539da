#!/usr/bin/env bash
# GPU checks (device machine): CUDA test variants, sim bench vs bare Newton, knn bench, training
# smoke. Usage: bash kernels/gpu_check.sh [tests] [sim] [knn] [train]; results under $OUT.
# Motion data for the tests and databases for training come from $RACON_TEST_MOTIONS (default
# .gpudata/, which the call carries; never commit it). Prepare it here first:
#   echo /.gpudata/ >> .git/info/exclude; S=../shared/data/motions
#   mkdir -p .gpudata/deepmimic/_characters .gpudata/pybullet_walker
#   cp $S/deepmimic/humanoid3d_{walk,run,cartwheel,zombie_walk,jog}.txt .gpudata/deepmimic/
#   cp $S/deepmimic/_characters/humanoid3d.txt .gpudata/deepmimic/_characters/
#   cp $S/pybullet_walker/{turn_left0,turn_right0,0walk_forward}.txt .gpudata/pybullet_walker/
#   racon db build locomotion --from $S --out .gpudata/locomotion.npz
#   racon db build cartwheel --from $S/deepmimic/humanoid3d_cartwheel.txt --out .gpudata/cartwheel.npz
# Wheels: ../shared/device/wheels.sh (all of them; the knn step alone needs only warp-lang).
set -uo pipefail
out=${OUT:-gpu_out}; mkdir -p "$out"
data=${RACON_TEST_MOTIONS:-$PWD/.gpudata}
export RACON_TEST_MOTIONS=$data PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
steps=("$@"); [ ${#steps[@]} -gt 0 ] || steps=(tests sim knn)
for what in "${steps[@]}"; do
  case $what in
    tests) timeout 300 python -m pytest -q tests -k cuda -p no:cacheprovider 2>&1 | tee "$out/pytest_cuda.txt" | tail -3 ;;
    sim) timeout 300 python kernels/bench_sim.py --device cuda:0 --num-envs 1024 4096 16384 --frames 300 2>&1 | grep '^{' | tee "$out/bench_sim.jsonl" ;;
    knn) timeout 240 python kernels/bench_knn.py --device cuda:0 2>&1 | grep '^{' | tee "$out/bench_knn.jsonl" ;;
    train) timeout 400 python -m racon_warp.cli train --config racon --num-envs 4096 --device cuda:0 --iterations 5 \
             --out /tmp/racon_train --databases "$data/locomotion.npz" "$data/cartwheel.npz" --quiet --checkpoint-every 1000 \
             --time-env 2>&1 | tail -8 | tee "$out/train.txt" ;;
  esac
done
