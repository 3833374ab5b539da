#!/usr/bin/env bash
# Training on a GPU machine that may be taken back at any time: start runs detached, then poll
# with short calls that each bring the newest checkpoint back, so that a lost machine loses at
# most one poll interval. Results go under $OUT (default gpu_out/); a call returns at most 8 files.
#
#   bash kernels/gpu_train.sh install
#       join the parts of kernels/stage_device.sh that earlier calls copied to /tmp/ds (and the
#       one this call carries), unpack them into /tmp/site, and snapshot this checkout's code into
#       /tmp/racon, where the later verbs run: a later call re-sends the checkout, which must not
#       change the code under a detached run.
#   bash kernels/gpu_train.sh start NAME MINUTES [racon train flags...]
#       detached `racon train` in /tmp/runs/NAME (log /tmp/runs/NAME.log) for MINUTES of training,
#       on --databases locomotion unless the flags say otherwise. It resumes from /tmp/runs/NAME
#       when that holds checkpoints, else from $RESUME when set (a checkpoint file or run folder,
#       e.g. the campaign's checkpoints/locomotion/resume.pt carried with the checkout).
#   bash kernels/gpu_train.sh poll SECONDS [NAME]
#       wait SECONDS (or until no run is left), then copy back every run's metrics.jsonl and log
#       tail, and NAME's newest checkpoint (default: the first run started) in its compact form
#       (`racon export checkpoint`: weights and normalisers, 14 MB, under the 16 MiB a file may
#       have) as $OUT/NAME.model.pt.
#   bash kernels/gpu_train.sh stop NAME
#       end a run after its iteration in progress, model_last.pt saved (SIGTERM: a run started
#       with '&' from this script has SIGINT ignored, so Ctrl-C's signal would not reach it)
set -uo pipefail
out=${OUT:-gpu_out}; mkdir -p "$out"
runs=/tmp/runs; mkdir -p "$runs"
export PYTHONUNBUFFERED=1
[ -d /tmp/site ] && export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
running() { [ -f "$runs/$1.pid" ] && kill -0 "$(cat "$runs/$1.pid")" 2>/dev/null; }
case ${1:-} in
  install)
    t0=$(date +%s.%N)
    ls /tmp/ds/part.* >/dev/null 2>&1 || { echo "no parts in /tmp/ds: copy them there first (kernels/stage_device.sh)" >&2; exit 2; }
    rm -rf /tmp/site.new && mkdir -p /tmp/site.new
    cat /tmp/ds/part.* | xz -d | tar -x -C /tmp/site.new || { echo "the parts in /tmp/ds do not make a whole archive" >&2; exit 1; }
    rm -rf /tmp/site /tmp/ds && mv /tmp/site.new /tmp/site
    rm -rf /tmp/racon && mkdir -p /tmp/racon && cp -r racon_warp kernels pyproject.toml /tmp/racon/
    cd /tmp/racon && PYTHONPATH=/tmp/site:/tmp/racon python -c "import warp, newton, mujoco_warp, rsl_rl, tensordict, torch.utils.tensorboard, racon_warp.cli" || exit 1
    echo "installed into /tmp/site and /tmp/racon in $(python3 -c "import time; print(round(time.time() - $t0, 1))") s; $(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null)" ;;
  start)
    [ $# -ge 3 ] || { echo "usage: $0 start NAME MINUTES [racon train flags]" >&2; exit 2; }
    name=$2; minutes=$3; shift 3
    dir=$runs/$name
    resume=()
    if ls "$dir"/model_*.pt >/dev/null 2>&1; then resume=(--resume "$dir")
    else
      # a run that died before its first checkpoint left only logs: the new one replaces them
      [ -d "$dir" ] && resume=(--overwrite)
      if [ -n "${RESUME:-}" ] && [ -e "$RESUME" ]; then resume+=(--resume "$RESUME")
      elif [ -n "${RESUME:-}" ]; then echo "RESUME=$RESUME does not exist: $name starts from scratch"; fi
    fi
    rm -f "$runs/$name.stopping"
    setsid nohup python -m racon_warp.cli train --config racon --num-envs 4096 --device cuda:0 --iterations 1000000 \
      --databases locomotion --time-limit-min "$minutes" --out "$dir" --checkpoint-every 50 --quiet \
      "${resume[@]}" "$@" > "$runs/$name.log" 2>&1 &
    echo $! > "$runs/$name.pid"; echo "$name" >> "$runs/names"
    echo "started $name: $minutes min ${resume[*]:-from scratch}, log $runs/$name.log" ;;
  poll)
    wait_s=${2:-240}; first=$(head -n 1 "$runs/names" 2>/dev/null); name=${3:-$first}
    for _ in $(seq 1 $(( wait_s / 5 ))); do
      alive=0; while read -r n; do running "$n" && alive=1; done < "$runs/names"
      [ $alive = 1 ] || break; sleep 5
    done
    while read -r n; do
      cp "$runs/$n/metrics.jsonl" "$out/$n.metrics.jsonl" 2>/dev/null
      echo "== $n: $(running "$n" && echo running || echo exited)"; tail -c 300 "$runs/$n.log"; echo
      tail -n 1 "$runs/$n/metrics.jsonl" 2>/dev/null | python3 -c 'import json,sys
for l in sys.stdin:
    d=json.loads(l); print({k: round(v, 4) if isinstance(v, float) else v for k, v in d.items() if k in ("iteration", "reward/r_g", "reward/r_ref", "reward/r_prior", "episode/mean_length_s", "episode/fall_share", "episode/reference_far_share", "disc/accuracy_demo", "disc/accuracy_policy", "perf/env_steps_per_s", "perf/iteration_s", "learning_rate/controller")})' 2>/dev/null
    done < "$runs/names"
    cat "$runs"/*.log > "$out/logs.txt" 2>/dev/null
    newest=$(ls -t "$runs/$name"/model_[0-9]*.pt 2>/dev/null | head -1)
    [ -f "$runs/$name/model_last.pt" ] && [ "$runs/$name/model_last.pt" -nt "${newest:-/}" ] && newest=$runs/$name/model_last.pt
    if [ -n "$newest" ]; then
      python -m racon_warp.cli export checkpoint "$newest" --out "$out/$name.model.pt" --overwrite 2>&1 | tail -n 1
    fi ;;
  stop)
    # once: a second SIGTERM more than a second later would stop the run at once, unsaved
    if ! running "$2"; then echo "$2 is not running"
    elif [ -f "$runs/$2.stopping" ]; then echo "$2 is already stopping (since $(cat "$runs/$2.stopping")); kill -TERM -- -$(cat "$runs/$2.pid") stops it unsaved"
    else kill -TERM -- -"$(cat "$runs/$2.pid")" && date -u +%H:%M:%S > "$runs/$2.stopping" && echo "stopping $2 after its iteration in progress"; fi ;;
  *) echo "usage: $0 install | start NAME MINUTES [flags] | poll SECONDS [NAME] | stop NAME" >&2; exit 2 ;;
esac
