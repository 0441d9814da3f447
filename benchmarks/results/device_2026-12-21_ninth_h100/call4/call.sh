#!/usr/bin/env bash
# A/B of the eval-mode multi-scale products on CUDA: the working tree (concatenation for MSF and
# Upsample) vs ab_main (main: products before interpolation) vs ab_msf (concatenation for MSF only).
set -uo pipefail
L=/tmp/msecnet_logs
TEST_FILES="test_model.py test_inference.py" TESTS_SECONDS=200 bash scripts/device_run.sh build tests || exit 1
export MSECNET_SHARED=$PWD/.carry/shared PYTHONUNBUFFERED=1
for v in ab_main ab_msf; do
  rm -rf /tmp/$v && mkdir -p /tmp/$v && cp -r msecnet benchmarks /tmp/$v/ && cp -r .carry/$v/. /tmp/$v/
  cp msecnet/_C*.so /tmp/$v/msecnet/
done
for round in 1 2; do
for side in concat:$PWD ab_main:/tmp/ab_main ab_msf:/tmp/ab_msf; do
  name=${side%%:*} dir=${side#*:}
  (cd $dir && PYTHONPATH=$dir timeout 100 python benchmarks/bench_inference.py --device cuda --d-fused 256 1024 \
    --precisions bf16 --backends native --repeats 7 --no-accuracy --json $L/r${round}_${name}.json \
    $([ $round = 1 ] && echo --profile $L/profile_${name}.txt) 2>&1 | grep -E "^\| +[0-9]" | sed "s/^/$name r$round /")
done
done
(PYTHONPATH=$PWD timeout 100 python benchmarks/bench_inference.py --device cuda --d-fused 512 --precisions fp32 bf16 \
  --backends native --repeats 3 --json $L/accuracy_concat.json 2>&1 | tail -4)
tar czf $OUT/logs.tgz -C $L .
