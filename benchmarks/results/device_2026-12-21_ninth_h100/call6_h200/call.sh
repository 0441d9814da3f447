#!/usr/bin/env bash
# main after the CUDA fusion change: model tests on CUDA, the full bench-infer (with the bf16 accuracy),
# a batch-size sweep at d256/d1024 bf16, ten million points, and ours vs the reference backend.
set -uo pipefail
L=/tmp/msecnet_logs
export INFER_SECONDS=150 INFER_WIDTHS="256 512 1024" INFER_ARGS="--precisions fp32 bf16 --repeats 7"
TEST_FILES="test_model.py" TESTS_SECONDS=130 bash scripts/device_run.sh build tests bench-infer || exit 1
export MSECNET_SHARED=$PWD/.carry/shared PYTHONUNBUFFERED=1 PYTHONPATH=$PWD
for b in 64 96 128 192; do
  timeout 60 python benchmarks/bench_inference.py --device cuda --d-fused 256 1024 --precisions bf16 --backends native \
    --repeats 7 --no-accuracy --batch-size $b --json $L/sweep_b$b.json 2>&1 | grep -E "^\| +[0-9]" | sed "s/^/batch $b /"
done
bash scripts/device_run.sh infer-10m bench-infer-ref 2>&1 | grep -vE "^\s*$" | tail -16
tar czf $OUT/logs.tgz -C $L .
