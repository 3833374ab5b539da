#!/usr/bin/env bash
# GPU checks (device machine): CUDA test variants, sim bench vs bare Newton, environment step vs
# world step (eager and captured), knn bench, training smoke, learner bench (baseline vs optimised
# updates), cold vs warm start. Usage: bash kernels/gpu_check.sh [tests] [sim] [env] [knn] [train]
# [learner] [cold] [profile] [imports]; results under $OUT. `profile` reads the tiled nearest-clip
# scan's hardware counters with Nsight Compute (kernels/profile_knn.py); `imports` times the
# imports that precede `racon train`'s set-up (python -X importtime).
# The tests and the training databases use the repository's motion set (racon_warp/assets/motions).
# Packages: kernels/stage_device.sh (what training imports, two calls) and its .devsite/t (pytest,
# hypothesis) for `tests`; ../shared/device/wheels.sh for everything, USD included.
set -uo pipefail
out=${OUT:-gpu_out}; mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
steps=("$@"); [ ${#steps[@]} -gt 0 ] || steps=(tests sim knn)
for what in "${steps[@]}"; do
  case $what in
    tests) timeout 300 python -m pytest -q tests -k cuda -p no:cacheprovider 2>&1 | tee "$out/pytest_cuda.txt" | tail -3 ;;
    sim) timeout 300 python kernels/bench_sim.py --device cuda:0 --num-envs 1024 4096 16384 --frames 300 2>&1 | grep '^{' | tee "$out/bench_sim.jsonl" ;;
    knn) timeout 290 python kernels/bench_knn.py --device cuda:0 2>&1 | grep '^{' | tee "$out/bench_knn.jsonl" ;;
    train) python -m racon_warp.cli db build locomotion --out /tmp/racon_locomotion.npz --quiet &&
           python -m racon_warp.cli db build cartwheel --out /tmp/racon_cartwheel.npz --quiet &&
           timeout 400 python -m racon_warp.cli train --config racon --num-envs 4096 --device cuda:0 --iterations 5 \
             --out /tmp/racon_train --databases /tmp/racon_locomotion.npz /tmp/racon_cartwheel.npz --quiet --checkpoint-every 1000 \
             --time-env 2>&1 | tail -8 | tee "$out/train.txt" ;;
    env) timeout 300 python kernels/bench_env.py --device cuda:0 --num-envs 4096 16384 --capture-step 2>&1 |
         tee "$out/bench_env.txt" | grep -v '^{' ;;
    cold) bash kernels/cold_start.sh cuda:0 4096
          RACON_PRELOAD=0 bash kernels/cold_start.sh cuda:0 4096
          # at most 8 files come back from a call: the four run logs travel as one archive
          tar -czf "$out/cold_logs.tgz" -C "$out" $(cd "$out" && ls cold_start_*_*.log) && rm -f "$out"/cold_start_*_*.log ;;
    profile) for run in "4096 1000000 32 8x8/16x16" "4096 1000000 32 8x8/8x16" "4096 50000 32 4x4/16x16" "1024 50000 128 4x4/16x16"; do
               set -- $run
               timeout 200 ncu --clock-control none -k regex:nearest_clip_tiled -s 2 -c 1 --section SpeedOfLight \
                 --section Occupancy --section LaunchStats --section WarpStateStats --section SchedulerStats \
                 --section ComputeWorkloadAnalysis --section InstructionStats \
                 python kernels/profile_knn.py --size $1 $2 $3 --tile $4 2>&1 | tee "$out/ncu_${1}x${2}x${3}_${4//\//-}.txt" | grep -E 'median|Duration|Registers|Achieved Occupancy|Theoretical Occupancy|Issue Slots Busy|Compute \(SM\) Throughput|Stall|Warp Cycles Per Issued' | head -20
             done ;;
    imports) python -X importtime -c "import racon_warp.learning.configs, racon_warp.cli" 2> "$out/importtime.txt"
             sort -t'|' -k2 -n -r "$out/importtime.txt" | head -25 ;;
    learner) timeout 420 python kernels/bench_learner.py --device cuda:0 --num-envs 4096 16384 --iterations 2 --capture-step --profile "$out" 2>&1 |
             tee "$out/bench_learner.txt" | grep -v '^{' ;;
  esac
done
