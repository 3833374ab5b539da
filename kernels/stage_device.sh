#!/usr/bin/env bash
# Stage what a GPU machine lacks for training in as few device calls as one call's 64 MiB allow.
#
#   bash kernels/stage_device.sh            # here, before asking for a machine (about 3 minutes)
#
# The GPU machine has Python 3.12, torch and numpy but no warp-lang, newton, mujoco(-warp),
# rsl-rl-lib, tensordict or tensorboard, and nothing can be fetched there. Their wheels are 190 MB
# (warp-lang alone 149 MB), four calls of ~50 MiB as wheels. This script unpacks them here into
# the tree that `pip install --target` would make (none of these wheels has a .data folder or
# needs an entry point for training), drops what training never imports (Warp's and Newton's
# examples and tests, MuJoCo's studio: 60 MB), and packs the rest as one xz stream: 434 MB of
# files in 111 MB, in as many parts as fit beside the checkout (two beside 7 MB, three beside the
# 25 MB that the campaign's checkpoint makes it). USD and the test packages are not in
# it: pxr is imported by Newton only inside a try (training uses MJCF), and the CUDA test suite
# takes `.devsite/t` (plain wheels, 2 MB) in a later call.
#
# It writes, ignored by git:
#   .devsite/p1/part.00 ... pK/part.NN   the xz-compressed tar in K parts
#   .devsite/t/*.whl                      pytest and hypothesis, for the CUDA test suite
# and prints the calls: every part but the last is copied to /tmp/ds; the last call also runs
# `bash kernels/gpu_train.sh install` (join, unpack into /tmp/site, snapshot the code into
# /tmp/racon) and the training start, so the first iteration comes in call K.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
out=.devsite
train=(warp-lang==1.19.0 newton==1.8.0 mujoco-warp==3.17.0 mujoco==3.17.0 rsl-rl-lib==5.5.1
       tensordict==0.15.3 pyvers==0.2.3 tensorboard==2.22.0 absl-py==2.5.1 glfw==2.11.1
       tqdm==4.70.2 cloudpickle==3.1.3)
tests=(pytest==9.2.0 pluggy==1.7.0 iniconfig==2.3.1 hypothesis==6.177.3 sortedcontainers==2.4.0
       attrs==26.1.0)
plat=(--python-version 3.12 --implementation cp --only-binary=:all: --no-deps)
for n in 17 24 27 28 31 34 35; do plat+=(--platform "manylinux_2_${n}_x86_64"); done
plat+=(--platform manylinux2014_x86_64 --platform manylinux1_x86_64)

grep -qxF "/$out/" .git/info/exclude 2>/dev/null || echo "/$out/" >> .git/info/exclude
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
rm -rf "$out"; mkdir -p "$out/t" "$work/dl" "$work/site"
# (a sandbox's pip configuration may name index folders that do not exist: those warnings go)
python3 -m pip download -q "${plat[@]}" -d "$work/dl" "${train[@]}" 2> >(grep -v '^WARNING: Location' >&2)
python3 -m pip download -q "${plat[@]}" -d "$out/t" "${tests[@]}" 2> >(grep -v '^WARNING: Location' >&2)
for w in "$work"/dl/*.whl; do unzip -q -o "$w" -d "$work/site"; done
# Training imports none of these (checked by tracing the imports of a CPU training run).
rm -rf "$work"/site/{warp/examples,warp/tests,newton/tests,newton/examples/assets,mujoco/experimental}
find "$work/site" -name __pycache__ -prune -exec rm -rf {} +
echo "packing $(du -sh "$work/site" | cut -f1) with xz -9e (about 2 minutes on 2 cores)"
tar -C "$work/site" -cf - . | xz -9e -T0 > "$work/site.tar.xz"

# Each call carries the checkout (tracked and untracked files git does not ignore) besides a part.
checkout=$(git ls-files -co --exclude-standard -z | xargs -0 du -cb 2>/dev/null | tail -n 1 | cut -f1)
limit=$(( 64 * 1024 * 1024 - checkout - 512 * 1024 ))
total=$(stat -c %s "$work/site.tar.xz")
parts=$(( (total + limit - 1) / limit ))
split -n "$parts" -d -a 2 "$work/site.tar.xz" "$work/part."
i=0
for f in "$work"/part.*; do i=$((i + 1)); mkdir -p "$out/p$i"; mv "$f" "$out/p$i/"; done
echo "staged $(( total / 1000000 )) MB in $parts part(s) beside a $(( checkout / 1000000 )) MB checkout:"
for k in $(seq 1 $((parts - 1))); do
  echo "  $k. carry [\"$out/p$k\"]  mkdir -p /tmp/ds && cp $out/p$k/part.* /tmp/ds/"
done
echo "  $parts. carry [\"$out/p$parts\"]  mkdir -p /tmp/ds && cp $out/p$parts/part.* /tmp/ds/ && bash kernels/gpu_train.sh install && cd /tmp/racon && RESUME=\$OLDPWD/checkpoints/locomotion/model.pt bash kernels/gpu_train.sh start loco MINUTES && bash kernels/gpu_train.sh poll 150"
echo "later calls: cd /tmp/racon && bash kernels/gpu_train.sh poll 220"
