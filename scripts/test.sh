#!/usr/bin/env bash
# Set up and pass the tests on a fresh machine (the README's test command; CI runs it).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Run from the tests folder so the installed package (with its compiled kernels) is imported.
cd tests && python -m pytest -q -p no:cacheprovider .
