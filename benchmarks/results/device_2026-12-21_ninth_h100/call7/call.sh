#!/usr/bin/env bash
# compute-sanitizer memcheck on main's kernels: the CUDA cases of the four op test files, then the
# cover-replay and merge-fold kernel tests of test_inference.py.
set -uo pipefail
L=/tmp/msecnet_logs
bash scripts/device_run.sh build || exit 1
MEMCHECK_SECONDS=170 bash scripts/device_run.sh memcheck
(cd tests && PYTHONPATH=$PWD/.. timeout 75 compute-sanitizer --tool memcheck --error-exitcode 9 python -m pytest -q -rfE \
   -p no:cacheprovider -k "cuda and (cover_replay or merge_fold)" test_inference.py > $L/memcheck_inference.log 2>&1; \
 echo "memcheck inference exit $?"; grep -E "^(FAILED|ERROR)|passed|failed|ERROR SUMMARY" $L/memcheck_inference.log | tail -8)
tar czf $OUT/logs.tgz -C $L .
