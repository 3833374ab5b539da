#!/usr/bin/env bash
# A long training run on a GPU machine that may be taken back at any time: start it detached,
# then poll with short calls that each bring the newest checkpoint back, so that a lost machine
# loses at most one checkpoint interval. Results go under $OUT (default gpu_out/).
#
#   bash kernels/gpu_train.sh start [MINUTES] [extra racon train flags...]   # detached run in /tmp/run
#   bash kernels/gpu_train.sh poll [SECONDS]   # wait up to SECONDS (default 480), then copy back
#                                               # metrics.jsonl, the log and the newest checkpoint
#                                               # split into 15 MiB parts: join with cat PARTS > model.pt
# Databases come from $RACON_DATA (default /tmp/gd: copy the carried .npz files there first).
set -uo pipefail
out=${OUT:-gpu_out}; mkdir -p "$out"
run=/tmp/run
data=${RACON_DATA:-/tmp/gd}
export PYTHONUNBUFFERED=1
case ${1:-} in
  start)
    minutes=${2:-25}; shift $(( $# >= 2 ? 2 : $# ))
    resume=(); [ -d "$run" ] && ls "$run"/model_*.pt >/dev/null 2>&1 && resume=(--resume "$run")
    setsid nohup python -m racon_warp.cli train --config racon --num-envs 4096 --device cuda:0 --iterations 1000000 \
      --time-limit-min "$minutes" --out "$run" --databases "$data/locomotion.npz" --checkpoint-every 50 --quiet \
      "${resume[@]}" "$@" > /tmp/train.log 2>&1 &
    echo "started: $minutes min, log /tmp/train.log, checkpoints $run" ;;
  poll)
    wait_s=${2:-480}
    for _ in $(seq 1 $(( wait_s / 5 ))); do [ -f "$run/model_last.pt" ] && break; sleep 5; done
    tail -c 400 /tmp/train.log
    newest=$(ls -t "$run"/model_*.pt 2>/dev/null | head -1)
    cp "$run/metrics.jsonl" /tmp/train.log "$out/" 2>/dev/null
    if [ -n "$newest" ]; then
      mkdir -p "$out/ck"; split -b 15m "$newest" "$out/ck/$(basename "$newest").part."
      echo "brought back $(basename "$newest") ($(md5sum < "$newest" | cut -c1-32))"
    fi
    tail -n 1 "$run/metrics.jsonl" 2>/dev/null | head -c 1500; echo ;;
  *) echo "usage: $0 start [MINUTES] [racon train flags] | poll [SECONDS]" >&2; exit 2 ;;
esac
