#!/usr/bin/env bash
# Fills the git-ignored .carry/ here with what scripts/device_run.sh reads on the device machine
# (name .carry in the run's carry list): the genuine netsuke100k.xyz that bench_inference.py times,
# and, given a BASE commit, base.tar.xz for the kernel A/B steps: this checkout's HEAD with BASE's
# csrc/cuda, so both sides of the A/B run the same benchmark scripts. OVERLAYS="NAME=COMMIT:PATH,PATH ..."
# also writes each PATH as it was at COMMIT under .carry/NAME/ (what bench-infer-baseline and the ab
# step put over the working tree: a Python A/B on one build), e.g.
#   OVERLAYS="main_py=9430b82:msecnet/inference/cover.py,msecnet/inference/estimate.py"
# Usage: [OVERLAYS=...] bash scripts/device_carry.sh [BASE]
set -euo pipefail
shared=${MSECNET_SHARED:-../shared}
mkdir -p .carry/shared/data/pcpnet
cp "$shared/data/pcpnet/netsuke100k.xyz" .carry/shared/data/pcpnet/
for overlay in ${OVERLAYS:-}; do
  name=${overlay%%=*} spec=${overlay#*=}
  commit=${spec%%:*} paths=${spec#*:}
  rm -rf ".carry/$name"
  for path in ${paths//,/ }; do
    mkdir -p ".carry/$name/$(dirname "$path")"
    git show "$commit:$path" > ".carry/$name/$path"
  done
done
if [ -n "${1:-}" ]; then
  tree=$(mktemp -d)
  git archive HEAD | tar x -C "$tree"
  rm -rf "$tree/csrc/cuda" && git archive "$1" csrc/cuda | tar x -C "$tree"
  tar cJf .carry/base.tar.xz -C "$tree" . && rm -rf "$tree"
fi
du -sh .carry
