#!/usr/bin/env bash
# A/B main vs 47e96f9 (whole tree, .carry/base.tar.xz = git archive 47e96f9) on one machine: d256 and
# d1024 bf16, profiled in round 1.
set -uo pipefail
export MSECNET_COMMIT=${MSECNET_COMMIT:-unknown}
bash scripts/device_run.sh build build-base || exit 1
L=/tmp/msecnet_logs; export MSECNET_SHARED=$PWD/.carry/shared PYTHONUNBUFFERED=1
for round in 1 2; do
for side in main:$PWD base:/tmp/msecnet_base; do
  name=${side%%:*} dir=${side#*:}
  for d in 256 1024; do
    (cd $dir && PYTHONPATH=$dir timeout 100 python benchmarks/bench_inference.py --device cuda --d-fused $d \
      --precisions bf16 --backends native --repeats 7 --no-accuracy --json $L/r${round}_${name}_d$d.json \
      $([ $round = 1 ] && echo --profile $L/profile_${name}_d$d.txt) 2>&1 | grep -E "^\|  *$d")
    echo "^ round $round $name d$d"
  done
done
done
tar czf $OUT/logs.tgz -C $L .
