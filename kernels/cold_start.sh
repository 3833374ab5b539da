#!/usr/bin/env bash
# Cold vs warm start (device machine): seconds to the world built, its first step and the first
# training iteration, first with an empty Warp kernel cache, then with the one that run filled.
# Usage: bash kernels/cold_start.sh [DEVICE] [NUM_ENVS]  (defaults cuda:0 4096); about 3-5 min
# on an H100. Results under $OUT: cold_start.txt (summary), cold_start_{cold,warm}.log, and
# cold_modules.txt (the slowest modules compiled in the cold run, from Warp's own log). With
# RACON_PRELOAD set (0: no preload) the files are named after it: cold_start_0.txt.
set -uo pipefail
out=${OUT:-gpu_out}; mkdir -p "$out"
dev=${1:-cuda:0}; n=${2:-4096}
tag=${RACON_PRELOAD:+_$RACON_PRELOAD}  # one set of files per preload mode
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null | tee "$out/cold_start$tag.txt"
# databases first, with the default kernel cache, so that the timed runs start from an empty one
python -m racon_warp.cli db build locomotion --out /tmp/racon_locomotion.npz --quiet &&
python -m racon_warp.cli db build cartwheel --out /tmp/racon_cartwheel.npz --quiet || exit 1
export WARP_CACHE_PATH=$(mktemp -d)
for run in cold warm; do
  rm -rf "/tmp/racon_cold_start_$run"
  debug=""; [ $run = cold ] && debug=1  # RACON_DEBUG: Warp logs every module load, "(compiled)" or "(cached)"
  t0=$(date +%s.%N)
  RACON_DEBUG=$debug timeout 560 python -m racon_warp.cli train --config racon --num-envs "$n" --device "$dev" \
    --iterations 1 --out "/tmp/racon_cold_start_$run" --databases /tmp/racon_locomotion.npz /tmp/racon_cartwheel.npz \
    --checkpoint-every 1000 > "$out/cold_start${tag}_$run.log" 2>&1
  rc=$?; t1=$(date +%s.%N)
  echo "$run (rc $rc): first training iteration done after $(python -c "print(f'{$t1 - $t0:.1f}')") s in all" | tee -a "$out/cold_start$tag.txt"
  grep -E "world of|set up in|first iteration done|compiled [0-9]+ Warp" "$out/cold_start${tag}_$run.log" | sed 's/^/  /' | tee -a "$out/cold_start$tag.txt"
done
grep "(compiled)" "$out/cold_start${tag}_cold.log" | sed -E 's/.*Module (.*) load on device .* took ([0-9.]+) ms.*/\2 \1/' |
  sort -rn > "$out/cold_modules$tag.txt"
awk '{s += $1; c++} END {printf "  %d modules compiled, %.1f s in all\n", c, s / 1000}' "$out/cold_modules$tag.txt" | tee -a "$out/cold_start$tag.txt"
head -15 "$out/cold_modules$tag.txt" | sed 's/^/  ms /' | tee -a "$out/cold_start$tag.txt"
