#!/usr/bin/env bash
# A/B: eval products with K zero-padded to 16 bytes on CUDA (working tree) vs without (ab_nopad).
set -uo pipefail
L=/tmp/msecnet_logs
bash scripts/device_run.sh build || exit 1
export MSECNET_SHARED=$PWD/.carry/shared PYTHONUNBUFFERED=1
(cd tests && PYTHONPATH=$PWD/.. timeout 70 python -m pytest -q -p no:cacheprovider -k "cuda" test_model.py 2>&1 | tail -2)
v=ab_nopad; rm -rf /tmp/$v && mkdir -p /tmp/$v && cp -r msecnet benchmarks /tmp/$v/ && cp -r .carry/$v/. /tmp/$v/
for round in 1 2; do
for side in pad:$PWD nopad:/tmp/ab_nopad; do
  name=${side%%:*} dir=${side#*:}
  (cd $dir && PYTHONPATH=$dir timeout 50 python benchmarks/bench_inference.py --device cuda --d-fused 256 1024 \
    --precisions bf16 --backends native --repeats 7 --no-accuracy --json $L/r${round}_${name}.json \
    2>&1 | grep -E "^\| +[0-9]" | sed "s/^/$name r$round /")
done
done
tar czf $OUT/logs.tgz -C $L .
